"""Datasets for nowwam: LeRobot / LIBERO readers, sample construction and caches.

Every reader converts its source into one memory-mapped
:class:`FrameDataset` (see :mod:`nowwam.data.dataset` for the frame layout),
which serves TorchRL replay buffers; :func:`load_datasets` converts several
sources (LeRobot v2.x / v3.0 folders, LIBERO HDF5 files) into one, recording
each source's gripper convention (:mod:`nowwam.data.gripper`). Frames are
stored at the size they are trained at (``image_size``, resized as the
evaluation resizes: :mod:`nowwam.data.frame_size`); conversions resume after a
kill and check the disk first (:mod:`nowwam.data.conversion_progress`); or the
cameras are not stored at all and are decoded from the dataset's mp4 files on
read (:mod:`nowwam.data.decode_on_read`). Sample construction (chunks,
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
    SOURCE_EPISODE_KEY,
    SOURCE_KEY,
    TASK_INDEX_KEY,
    DatasetMismatchError,
    FrameDataset,
    TaskToInstruction,
)
from nowwam.data.fingerprint import files_fingerprint
from nowwam.data.frame_writer import STATE_DIM_MASK_KEY, build_frame_dataset, remove_conversion
from nowwam.data.gripper import GRIPPER_CONVENTIONS, GripperToEnv, gripper_to_env, infer_gripper_convention
from nowwam.data.layouts import LAYOUTS, LEROBOT_LAYOUT, PHYSICAL_INTELLIGENCE_LAYOUT, parse_key_map
from nowwam.data.lerobot import LIBERO_LEROBOT_KEY_MAP, LeRobotFormatError, LeRobotWriter, load_lerobot, read_lerobot_episode
from nowwam.data.libero_hdf5 import LIBERO_HDF5_KEY_MAP, load_libero_hdf5, resolve_hdf5_files
from nowwam.data.sources import DatasetSpec, conversion_name, load_datasets, resolve_sources
from nowwam.data.normalize import BoundsNormalize, MinMaxNormalize, compute_min_max
from nowwam.data.offset_frames import offset_frame_index

__all__ = [
    "offset_frame_index",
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
    "SOURCE_KEY",
    "SOURCE_EPISODE_KEY",
    "DatasetMismatchError",
    "FrameDataset",
    "TaskToInstruction",
    "build_frame_dataset",
    "files_fingerprint",
    "remove_conversion",
    "STATE_DIM_MASK_KEY",
    "GRIPPER_CONVENTIONS",
    "GripperToEnv",
    "gripper_to_env",
    "infer_gripper_convention",
    "LAYOUTS",
    "LEROBOT_LAYOUT",
    "PHYSICAL_INTELLIGENCE_LAYOUT",
    "parse_key_map",
    "DatasetSpec",
    "conversion_name",
    "load_datasets",
    "resolve_sources",
    "resolve_hdf5_files",
    "LIBERO_LEROBOT_KEY_MAP",
    "LeRobotFormatError",
    "LeRobotWriter",
    "load_lerobot",
    "read_lerobot_episode",
    "LIBERO_HDF5_KEY_MAP",
    "load_libero_hdf5",
    "BoundsNormalize",
    "MinMaxNormalize",
    "compute_min_max",
]
