"""Datasets for nowwam: LeRobot / LIBERO readers, sample construction and caches.

Every reader converts its source into one memory-mapped
:class:`FrameDataset` (see :mod:`nowwam.data.dataset` for the frame layout),
which serves TorchRL replay buffers. Sample construction (chunks,
normalisation, delta actions, augmentations) are TorchRL transforms applied to
sampled batches.
"""
from nowwam.data.augment import ConcatCameras, ImageAugment
from nowwam.data.cache import CacheMismatchError, LatentCache, build_cache
from nowwam.data.chunking import DeltaActions, action_chunks
from nowwam.data.dataset import (
    DONE_KEY,
    EPISODE_KEY,
    FRAME_KEY,
    TASK_INDEX_KEY,
    DatasetMismatchError,
    FrameDataset,
    TaskToInstruction,
    build_frame_dataset,
    files_fingerprint,
)
from nowwam.data.lerobot import LIBERO_LEROBOT_KEY_MAP, LeRobotFormatError, LeRobotWriter, load_lerobot, read_lerobot_episode
from nowwam.data.libero_hdf5 import LIBERO_HDF5_KEY_MAP, load_libero_hdf5
from nowwam.data.normalize import MinMaxNormalize, compute_min_max

__all__ = [
    "ConcatCameras",
    "ImageAugment",
    "CacheMismatchError",
    "LatentCache",
    "build_cache",
    "DeltaActions",
    "action_chunks",
    "DONE_KEY",
    "EPISODE_KEY",
    "FRAME_KEY",
    "TASK_INDEX_KEY",
    "DatasetMismatchError",
    "FrameDataset",
    "TaskToInstruction",
    "build_frame_dataset",
    "files_fingerprint",
    "LIBERO_LEROBOT_KEY_MAP",
    "LeRobotFormatError",
    "LeRobotWriter",
    "load_lerobot",
    "read_lerobot_episode",
    "LIBERO_HDF5_KEY_MAP",
    "load_libero_hdf5",
    "MinMaxNormalize",
    "compute_min_max",
]
