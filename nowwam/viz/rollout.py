"""Attention maps over a rollout: a policy wrapper that records one map per replanning step.

:class:`AttentionRolloutRecorder` wraps the chunk-emitting policy (encoders +
:class:`~nowwam.modules.NowWAMActor`) *inside* the harness's chunk execution,
so it is called once per replanning step; each call runs the policy under an
:class:`~nowwam.viz.attention.AttentionRecorder` and keeps the maps with the
observation the policy saw. Episodes are split on the ``is_init`` flag that
the harness's :class:`~torchrl.envs.InitTracker` sets, and
:meth:`AttentionRolloutRecorder.save` writes a strip PNG and a video per episode.
"""
from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from nowwam.keys import IMAGE_KEY, INSTRUCTION_KEY, WRIST_IMAGE_KEY
from nowwam.safe_write import atomic_write, refuse_folder_link
from nowwam.viz.attention import AttentionMaps, AttentionRecorder
from nowwam.viz.overlay import save_attention_strip, save_attention_video, to_uint8_frame

__all__ = ["AttentionRolloutRecorder", "EpisodeAttention", "record_attention"]


@dataclass
class EpisodeAttention:
    """The maps of one episode: one entry per replanning step."""

    instruction: str | None = None
    frames: list[torch.Tensor] = field(default_factory=list)  # uint8 [3, H, W], the (two-camera) observation
    maps: list[AttentionMaps] = field(default_factory=list)
    steps: list[int] = field(default_factory=list)  # env step of each replanning

    def rows(self, layers: Sequence[int] | None = None, head: int | None = None) -> dict[str, torch.Tensor]:
        """``{"action expert": [N, h, w], "backbone text->image": [N, h, w]}`` normalised maps."""
        rows = {"action expert": torch.stack([m.select("expert", layers, head)[0] for m in self.maps])}
        if all(m.backbone is not None for m in self.maps):
            rows["backbone text->image"] = torch.stack([m.select("backbone", None, head)[0] for m in self.maps])
        return rows


class AttentionRolloutRecorder(TensorDictModuleBase):
    """Record attention maps at every call of ``policy`` (bit-identical actions).

    Args:
        policy: the chunk-emitting policy (what :func:`nowwam.eval.evaluate` is given).
        model: the :class:`~nowwam.modules.NowWAM` inside it.
        image_size: per-camera side the latent encoder resizes to (the map's frame).
        execute: actions executed per call (the harness's ``execute``), to label env steps.
        backbone: also record the backbone's text -> image attention.
        image_key, wrist_image_key: where the cameras are read (``wrist_image_key=None``:
            ``image_key`` already holds the side-by-side frame).

    Use it as the harness's policy, e.g. ``evaluate(tasks, path, policy=AttentionRolloutRecorder(policy, model, 64))``,
    then ``recorder.save(out_dir)``. Only the first element of a batched call is kept.
    """

    def __init__(self, policy: TensorDictModuleBase, model, image_size: int, *, execute: int = 12,
                 backbone: bool = True, image_key=IMAGE_KEY, wrist_image_key=WRIST_IMAGE_KEY) -> None:
        super().__init__()
        self.execute = execute
        self.policy, self.model, self.image_size = policy, model, image_size
        self.record_backbone = backbone
        self.image_key, self.wrist_image_key = image_key, wrist_image_key
        self.in_keys, self.out_keys = list(policy.in_keys), list(policy.out_keys)
        self.episodes: list[EpisodeAttention] = []
        self._step = 0

    def _frame(self, td: TensorDictBase) -> torch.Tensor:
        from nowwam.modules.encoders.image import concat_cameras, to_signed_pixels

        agent = td.get(self.image_key, None)
        if agent is None:
            raise KeyError(f"AttentionRolloutRecorder: no camera image at {self.image_key!r} to draw the maps on.")
        agent = agent.reshape(-1, *agent.shape[-3:])[:1]
        if self.wrist_image_key is None:
            return to_uint8_frame(to_signed_pixels(agent)[0])
        wrist = td.get(self.wrist_image_key).reshape(-1, *agent.shape[-3:])[:1]
        return to_uint8_frame(concat_cameras(agent, wrist, self.image_size)[0])

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        is_init = tensordict.get("is_init", None)
        if not self.episodes or (is_init is not None and bool(is_init.reshape(-1)[0])):
            instruction = tensordict.get(INSTRUCTION_KEY, None)
            instruction = getattr(instruction, "data", instruction)
            if isinstance(instruction, (list, tuple)):
                instruction = instruction[0] if instruction else None
            self.episodes.append(EpisodeAttention(instruction=None if instruction is None else str(instruction)))
            self._step = 0
        frame = self._frame(tensordict)
        with AttentionRecorder(self.model, backbone=self.record_backbone) as recorder:
            tensordict = self.policy(tensordict)
        episode = self.episodes[-1]
        episode.frames.append(frame)
        episode.maps.append(recorder.maps())
        episode.steps.append(self._step)
        self._step += self.execute  # the harness executes this many actions before the next call
        return tensordict

    def save(self, out_dir: str | os.PathLike, *, layers: Sequence[int] | None = None, head: int | None = None,
             names: Sequence[str] | None = None) -> list[dict]:
        """Write ``<name>_strip.png`` and ``<name>_attention.{mp4,gif}`` per episode plus ``attention.json``.

        Returns one ``{"name", "instruction", "strip", "video", "calls"}`` entry per episode.
        """
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        index = []
        used: set[str] = set()
        for i, episode in enumerate(self.episodes):
            if not episode.maps:
                continue
            name = names[i] if names is not None and i < len(names) else f"episode_{i:03d}"
            name = re.sub(r"[^A-Za-z0-9_.-]+", "_", name)[:150]
            if name in used:  # two names alike once made safe: keep both episodes' files
                name = f"{name}_{i:03d}"
            used.add(name)
            frames = torch.stack(episode.frames)
            rows = episode.rows(layers, head)
            which = "all layers" if layers is None else f"layers {list(layers)}"
            title = f"{episode.instruction or name} ({which}, {'head ' + str(head) if head is not None else 'mean of heads'})"
            strip = save_attention_strip(frames, rows, out_dir / f"{name}_strip.png", title=title, steps=episode.steps)
            video = save_attention_video(frames, rows, out_dir / f"{name}_attention.mp4")
            mass = torch.stack([m.expert_mass[0].mean() for m in episode.maps])
            # share of each normalised map on the left half of the frame (the agent view of the two cameras)
            share = {name: [round(float(x), 4) for x in maps[..., : maps.shape[-1] // 2].sum((-2, -1))]
                     for name, maps in rows.items()}
            index.append({"name": name, "instruction": episode.instruction, "strip": strip.name, "video": video.name,
                          "calls": len(episode.maps), "steps": episode.steps, "grid": list(episode.maps[0].grid),
                          "expert_image_mass": [round(float(x), 4) for x in mass], "left_half_share": share})
        atomic_write(out_dir / "attention.json", json.dumps(index, indent=2))
        return index


def record_attention(
    run_dir: str | os.PathLike,
    tasks,
    out_dir: str | os.PathLike | None = None,
    *,
    env_fn=None,
    env_options: dict | None = None,
    execute: int = 12,
    layers: Sequence[int] | None = None,
    head: int | None = None,
) -> list[dict]:
    """Rebuild a run's policy from its folder, roll out ``tasks`` and save their attention maps.

    Args:
        run_dir: a training run folder (``policy.json`` + ``checkpoints/``).
        tasks: :class:`~nowwam.eval.EvalTask` episodes.
        out_dir: where strips, videos and ``attention_records.jsonl`` go (default ``RUN/attention_maps``).
        env_fn, env_options: as in :func:`nowwam.eval.evaluate` (default: the LIBERO env at the
            policy's image size).
        execute: actions executed per replanning.
        layers, head: which expert layers to average (None: all) and which head (None: mean).

    Returns:
        The entries of ``attention.json`` (one per episode).
    """
    from nowwam.eval import evaluate
    from nowwam.eval.tasks import episode_file_name, make_task_env
    from nowwam.modules.policy import NowWAMActor
    from nowwam.training.bundle import load_policy_bundle

    # the default folder too: a run someone sent you may hold RUN/attention_maps planted as a link elsewhere
    out_dir = refuse_folder_link(Path(run_dir) / "attention_maps" if out_dir is None else Path(out_dir),
                                 "attention output folder")
    policy, info = load_policy_bundle(run_dir)
    actor = next((m for m in policy.modules() if isinstance(m, NowWAMActor)), None)
    if actor is None:
        raise RuntimeError(f"the policy rebuilt from {run_dir} holds no NowWAMActor")
    size = info["encoders"].image_size
    recorder = AttentionRolloutRecorder(policy, actor.model, size, execute=execute)
    options = {"image_size": size, "render_size": size} if env_fn is None else {}
    records_path = out_dir / "attention_records.jsonl"
    if records_path.exists():  # the maps live in memory: every episode is re-run, not resumed
        records_path.unlink()
    records = evaluate(list(tasks), records_path, policy=recorder, env_fn=env_fn or make_task_env,
                       env_options={**options, **(env_options or {})}, chunk_size=actor.model.chunk_size,
                       execute=execute)
    names = [episode_file_name(r["key"]) for r in records]  # distinct keys, distinct files
    return recorder.save(out_dir, layers=layers, head=head, names=names)
