"""Train NowWAM on LIBERO and evaluate it in the simulator.

With no arguments this runs the *embedded default*, offline, on a CPU:

1. scripted pick-and-place demonstrations of one LIBERO task are generated in the
   real simulator (once; cached under ``--cache``),
2. they are read back as a LeRobot dataset into a memory-mapped replay buffer,
3. VAE latents and text features are precomputed once (cached, verified) with
   the pocket-pretrained FLUX.2-shaped stack shipped in ``nowwam/pocket/shipped``
   (rebuilt by ``python tutorials/pretrain_pocket.py``; ``--no-pocket``: tiny
   *random* encoders),
4. a tiny FLUX.2-shaped NowWAM is trained (current-frame denoising + action
   regression, EMA), adapting the pocket DiT,
5. the EMA policy is evaluated for a few episodes in the simulator with chunk
   execution (16 planned, 12 executed) and a success table is printed,

and leaves a checkpoint, a loss-curve PNG, the evaluation records and a rollout
video under ``--out``.

With arguments it trains on your own data and weights, e.g.::

    python tutorials/train_libero.py --dataset /data/libero_object_no_noops_lerobot \\
        --preset libero_authors --pretrained /models/FLUX.2-klein-base-4B \\
        --vae /models/FLUX.2-klein-base-4B --text-encoder /models/FLUX.2-klein-base-4B \\
        --image-size 224 model.keep_double=5 model.keep_single=10

    torchrun --nproc_per_node 8 tutorials/train_libero.py --dataset ... --preset libero_authors ...

``--dataset`` takes several LeRobot folders (v2.x or v3.0) and/or HDF5 demo files or
folders, trained on together (e.g. the four LIBERO suites); ``--features`` names their
layout (``physical-intelligence``, ``lerobot``) or maps features (``action=action,...``);
``--gripper`` declares how they store the gripper (``pm1``: -1 open, ``unit``: 1 open;
default: inferred), which evaluation maps back to the simulator's -1 / +1.
``--hdf5`` reads raw LIBERO HDF5 demos instead of a LeRobot folder;
``--backbone zimage`` switches the backbone family (use a Z-Image VAE/text encoder).
Any ``section.field=value`` argument overrides the config (see
:mod:`nowwam.training.config`).
"""
from __future__ import annotations

import argparse
import copy
import json
import os
import shutil
import time
from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.envs.transforms import Compose
from torchrl.record.loggers import CSVLogger

from nowwam.data import (
    GRIPPER_CONVENTIONS,
    LAYOUTS,
    MinMaxNormalize,
    build_cache,
    conversion_name,
    load_datasets,
    offset_frame_index,
)
from nowwam.data.normalize import NORMALIZER_RULES, NORMALIZER_STATISTIC
from nowwam.data.cache import GatherFromTable, frame_pixels
from nowwam.data.frame_size import stored_frame_size
from nowwam.folder_lock import exclusive
from nowwam.keys import (
    ACTION_CHUNK_KEY,
    ACTION_DIM_MASK_KEY,
    ACTION_IS_PAD_KEY,
    ACTION_KEY,
    IMAGE_KEY,
    LATENT_KEY,
    STATE_DIM_MASK_KEY,
    STATE_KEY,
    TARGET_LATENT_KEY,
    TEXT_EMBEDS_KEY,
    TEXT_MASK_KEY,
    WRIST_IMAGE_KEY,
)
from nowwam.envs.protocol import EVAL_PROTOCOLS, RENAMED_PROTOCOLS
from nowwam.eval.cli import int_at_least
from nowwam.eval.metric import success_rate
from nowwam.modules.backbones import BACKBONES
from nowwam.modules.encoders import LatentEncoderModule, TextEncoderModule
from nowwam.modules.policy import NowWAMActor, make_nowwam_policy
from nowwam.pocket.build import TINY_TEXT, BUILD_COMMAND, pocket_weights_tag
from nowwam.pocket.shipped import SHIPPED_DIR, shipped_stack
from nowwam.renamed import renamed_value
from nowwam.training import PRESETS, EpochShuffleSampler, Trainer, apply_overrides, build_loss, build_model
from nowwam.training.bundle import EncoderSpec, write_policy_bundle
from nowwam.training.config import EvalConfig, field_options
from nowwam.training.export import export_policy
from nowwam.training.run_dir import LOCK_NAME, prepare_run_dir

DEFAULT_CACHE = Path(os.environ.get("NOWWAM_CACHE", Path.home() / ".cache" / "nowwam"))


def parse_args() -> tuple[argparse.Namespace, list[str]]:
    p = argparse.ArgumentParser(description="Train NowWAM on LIBERO, then evaluate it in the simulator.")
    src = p.add_argument_group("data (default: scripted demonstrations)")
    src.add_argument("--dataset", nargs="+", help="LeRobot dataset folders (v2.x / v3.0) and/or HDF5 demo files or folders")
    src.add_argument("--features", nargs="+", help=f"feature map 'feature=key,...' or a layout {sorted(LAYOUTS)}, one for all "
                     "datasets or one per dataset (default: guessed)")
    src.add_argument("--gripper", nargs="+", default=["auto"], choices=sorted(GRIPPER_CONVENTIONS) + ["auto", "none"],
                     help="gripper convention, one for all datasets or one per dataset (default: inferred from the values)")
    src.add_argument("--hdf5", nargs="+", help="raw LIBERO HDF5 demo files or folders")
    src.add_argument("--pad-state-dim", type=int_at_least(1), default=None,
                     help="mixed embodiments: zero-pad every dataset's state to this many dims (the padding is "
                          "masked in the loss); must equal model.state_dim (default 8)")
    src.add_argument("--pad-action-dim", type=int_at_least(1), default=None,
                     help="mixed embodiments: zero-pad every dataset's action to this many dims (masked in the "
                          "loss); must equal model.action_dim (default 7)")
    src.add_argument("--suite", default="libero_object")
    src.add_argument("--tasks", type=int, nargs="+", default=[0], help="task ids (scripted demos and evaluation)")
    src.add_argument("--demos", type=int, default=24, help="scripted demonstrations per task")
    src.add_argument("--demo-workers", type=int_at_least(0), default=None,
                     help="processes rendering the scripted demonstrations (default: one per CPU core, at most 8; "
                          "0: render in this process); the dataset is the same for any number")
    src.add_argument("--image-size", type=int, default=None,
                     help="side of each camera image (default: the preset's data.image_size: 64 cpu_default, 224 authors)")
    src.add_argument("--full-render", action=argparse.BooleanOptionalAction, default=None,
                     help="render reflections (about 2x slower on CPU); default: the preset's data.render_reflections "
                          "(off for cpu_default, on for the authors'), identically for demos and eval")
    src.add_argument("--augment", choices=field_options("data.augment"), default=None,
                     help="image augmentation (default: the preset's data.augment): online = augment + VAE-encode "
                          "every batch (the authors'), cached = data.augment_variants seeded variants per frame")
    src.add_argument("--chat-template", action=argparse.BooleanOptionalAction, default=None,
                     help="wrap prompts in the Qwen chat template (default: the preset's data.chat_template)")
    mdl = p.add_argument_group("model")
    mdl.add_argument("--preset", default="cpu_default", choices=sorted(PRESETS))
    mdl.add_argument("--backbone", choices=sorted(BACKBONES), help="backbone family (overrides the preset)")
    mdl.add_argument("--pretrained", help="diffusers folder / hub id of the backbone (default: tiny random)")
    mdl.add_argument("--vae", help="diffusers folder / hub id holding the VAE (default: tiny random)")
    mdl.add_argument("--text-encoder", help="folder / hub id with text_encoder/ and tokenizer/ (default: tiny random)")
    mdl.add_argument("--pocket", metavar="DIR", default=None,
                     help="pocket stack to adapt (default: the one shipped in nowwam/pocket/shipped; "
                          "tutorials/pretrain_pocket.py builds others)")
    mdl.add_argument("--no-pocket", action="store_true",
                     help="random tiny weights instead of the pocket-pretrained stack")
    mdl.add_argument("--random-backbone", action="store_true",
                     help="adapt the pocket stack's pretrained VAE and text encoder, but draw its backbone (the "
                          "same architecture) at random: the paper's random-initialisation ablation (--no-pocket "
                          "makes all three random)")
    ev = p.add_argument_group("evaluation")
    ev.add_argument("--eval-episodes", type=int, default=20, help="episodes per task (0 skips evaluation)")
    ev.add_argument("--eval-workers", type=int, default=0)
    ev.add_argument("--protocol", choices=list(EVAL_PROTOCOLS), default=None,
                    type=lambda v: renamed_value(v, RENAMED_PROTOCOLS, "--protocol"),
                    help="evaluation protocol (default: the preset's eval.protocol): standard = 10 settle steps, "
                         "220/280/300/520 steps; long = 30 settle, 400 (700 for libero_10)")
    ev.add_argument("--max-steps", default=None, help="override the protocol's step limit: 'standard', 'long' or an int")
    p.add_argument("--out", default="outputs/train_libero")
    p.add_argument("--cache", default=str(DEFAULT_CACHE))
    return p.parse_known_args()


def make_config(args, overrides):
    cfg = PRESETS[args.preset]()
    if args.preset == "cpu_default":
        # big enough to learn one pick-and-place task from ~20 demos, small enough for 2 CPU cores
        cfg.model.tiny_kwargs = {"num_attention_heads": 4, "attention_head_dim": 16, "num_layers": 2,
                                 "num_single_layers": 2}
        cfg.model.expert_width = 64
        cfg.train.steps, cfg.train.batch_size, cfg.train.ckpt_every = 5000, 16, 500
    cfg.train.out_dir = args.out
    if args.backbone:
        cfg.model.backbone = args.backbone
    if args.pretrained:
        cfg.model.pretrained = args.pretrained
    cfg = apply_overrides(cfg, overrides)
    # explicit flags win over the preset; the resolved values go back into args for the data/eval helpers
    for flag, field in (("image_size", "image_size"), ("full_render", "render_reflections"), ("augment", "augment"),
                        ("chat_template", "chat_template")):
        if getattr(args, flag) is not None:
            setattr(cfg.data, field, getattr(args, flag))
    if args.protocol is not None:
        cfg.eval.protocol = args.protocol
    asked = args.augment is not None or any(o.split("=", 1)[0] == "data.augment" for o in overrides)
    if cfg.loss.visual_target in ("future", "past") and cfg.data.augment != "none" and not asked:
        # a future/past target is read from un-augmented latents (training_buffer), so the preset's default
        # augmentation steps aside; an explicit --augment is still refused there, by name
        print(f"[data] loss.visual_target={cfg.loss.visual_target}: the preset's data.augment={cfg.data.augment} is "
              "turned off (the target frames are not augmented); pass --augment none to silence this")
        cfg.data.augment = "none"
    args.image_size, args.full_render = cfg.data.image_size, cfg.data.render_reflections
    return cfg


def check_args(args, cfg, image_downsample: int) -> None:
    """Refuse flags that cannot work, by name, before any data is generated, converted or written.

    ``image_downsample``: the side the image encoder needs images to be a multiple of.
    """
    if cfg.data.image_size % image_downsample:
        lower = cfg.data.image_size // image_downsample * image_downsample
        hint = f"{lower} or {lower + image_downsample}" if lower else str(image_downsample)
        raise SystemExit(f"--image-size {cfg.data.image_size}: the {cfg.model.backbone} image encoder needs a multiple "
                         f"of {image_downsample} (e.g. {hint})")
    for flag, value, field in (("--pad-state-dim", args.pad_state_dim, "state_dim"),
                               ("--pad-action-dim", args.pad_action_dim, "action_dim")):
        if value is not None and value != getattr(cfg.model, field):
            raise SystemExit(f"{flag} {value}: the model reads model.{field}={getattr(cfg.model, field)} dims; pass "
                             f"model.{field}={value} too, or pad to {getattr(cfg.model, field)}")
    if not (args.dataset or args.hdf5):  # the scripted expert: only the pick-and-place tasks it can solve
        from nowwam.demos.scripted_expert import UnsupportedTaskError
        from nowwam.demos.supported_tasks import check_scripted_tasks

        try:
            check_scripted_tasks(args.suite, list(args.tasks))
        except (UnsupportedTaskError, ValueError) as err:
            raise SystemExit(f"--suite {args.suite} --tasks {' '.join(map(str, args.tasks))}: {err}") from None


#: what the frame writer says when datasets disagree on a feature's shape (nowwam.data.frame_writer)
_SHAPE_MISMATCH = "but the first episode had"


def load_sources(args, cfg, sources, gripper, stored: int):
    """``load_datasets`` with the padding flags; datasets of other state/action sizes get an error naming them."""
    pads = {"pad_state_dim": args.pad_state_dim, "pad_action_dim": args.pad_action_dim}
    tag = "".join(f"_{k.split('_')[1]}{v}" for k, v in pads.items() if v is not None)  # another conversion
    try:
        return load_datasets(sources, Path(args.cache) / "frames" / f"{conversion_name(sources)}_{stored}px{tag}",
                             key_map=args.features, gripper=gripper, chunk_size=cfg.model.chunk_size,
                             image_size=stored, **pads)
    except ValueError as err:
        if _SHAPE_MISMATCH not in str(err):
            raise
        raise SystemExit(f"{err}\nThe datasets have different state or action sizes (mixed embodiments): pass "
                         f"--pad-state-dim N / --pad-action-dim N (N = the largest; with model.state_dim / "
                         f"model.action_dim = N if that is not {cfg.model.state_dim} / {cfg.model.action_dim}) to "
                         "zero-pad them, the padding masked in the loss") from None


def remove_if_left_empty(folder: Path) -> None:
    """After a failed run: remove ``folder`` (created by this run) if it holds no file but the run lock."""
    if folder.is_dir() and not any(f.is_file() and f.name != LOCK_NAME for f in folder.rglob("*")):
        shutil.rmtree(folder, ignore_errors=True)


def demo_attempt_states(args) -> list[int]:
    """Init states the scripted demonstrations may use: the tail of LIBERO's 50, disjoint from evaluation's head."""
    from nowwam.demos.generate import NUM_INIT_STATES, tail_init_states

    attempts = min(2 * args.demos + 3, NUM_INIT_STATES - args.eval_episodes)
    if attempts < args.demos:
        raise SystemExit(f"--demos {args.demos} + --eval-episodes {args.eval_episodes} do not fit in LIBERO's "
                         f"{NUM_INIT_STATES} init states without overlap")
    return tail_init_states(attempts)


def default_demo_workers(demos: int) -> int:
    """One render process per core this process may use (at most 8, at most one per demonstration).

    The simulation itself stays in this process (it is ~1/8 of the work), so on two
    cores two renderers and the simulator share the machine.
    """
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    workers = min(cores, 8, demos)
    return workers if workers > 1 else 0  # one renderer would only add its start-up to the in-process loop


def scripted_dataset(args) -> Path:
    """Generate (once) and return the folder of scripted LeRobot demonstrations."""
    from nowwam.demos.generate import generate_demos
    from nowwam.demos.scripted_expert import expert_fingerprint

    states = demo_attempt_states(args)
    tag = f"{args.suite}_t{'-'.join(map(str, args.tasks))}_n{args.demos}_s{args.image_size}"
    tag += ("_full" if args.full_render else "_fast") + f"_init{states[-1]}-{states[0]}_expert{expert_fingerprint()}"
    folder = Path(args.cache) / "demos" / tag
    done = folder / "generation_report.json"
    with exclusive(folder, "scripted demonstrations"):  # torchrun ranks: one generates, the others reuse
        if done.exists() and (folder / "meta" / "info.json").exists():
            print(f"[data] reusing scripted demonstrations in {folder}")
            return folder
        print(f"[data] generating {args.demos} scripted demonstrations per task of {args.suite} {args.tasks} -> {folder}")
        workers = default_demo_workers(args.demos) if args.demo_workers is None else args.demo_workers
        try:
            report = generate_demos(args.suite, args.tasks, args.demos, folder, image_size=args.image_size,
                                    init_states=states, fast_render=not args.full_render, mode="overwrite",
                                    workers=workers, verbose=True)
        except BaseException:
            # an unfinished dataset (no report) is rewritten from scratch next time: do not leave its empty meta/
            shutil.rmtree(folder, ignore_errors=True)
            raise
        print(report.summary())
    return folder


def use_pocket_stack(args) -> dict | None:
    """Adapt the pocket-pretrained stack (``--pocket``; default: the one shipped in the repository).

    Sets ``--pretrained/--vae/--text-encoder`` to its folder and returns its
    ``pocket.json``; ``--no-pocket`` (or another backbone, preset or weights) trains
    from random weights instead, and says so.
    """
    if args.random_backbone and (args.no_pocket or args.pretrained or args.vae or args.text_encoder):
        raise SystemExit("--random-backbone keeps the pocket stack's VAE and text encoder: it does not combine with "
                         "--no-pocket, --pretrained, --vae or --text-encoder")
    if args.random_backbone and (args.backbone == "zimage" or args.preset != "cpu_default"):
        raise SystemExit("--random-backbone applies to the pocket stack (--preset cpu_default, FLUX.2 backbone)")
    if args.pretrained or args.vae or args.text_encoder or args.backbone == "zimage" or args.preset != "cpu_default":
        return None
    if args.no_pocket:
        print("[model] --no-pocket: RANDOM weights for the backbone, VAE and text encoder (nothing pretrained is adapted)")
        return None
    folder = Path(args.pocket).expanduser() if args.pocket else SHIPPED_DIR
    found = shipped_stack(folder)
    if found is None:
        if args.pocket:  # asked for by name: an error, not a silent fallback
            raise SystemExit(f"--pocket {args.pocket}: not a pocket stack folder (it needs pocket.json, transformer/, "
                             f"vae/, text_encoder/ and tokenizer/); build one with: {BUILD_COMMAND}")
        print(f"[model] the shipped pocket stack is missing from {folder}: falling back to RANDOM weights. "
              f"Rebuild it with: {BUILD_COMMAND} --ship")
        return None
    folder, meta = found
    if meta.get("image_size") != args.image_size and not args.pocket and not args.random_backbone:
        # the shipped default does not fit this run's images (a user's own dataset, another --image-size):
        # training still works, from random weights, and the user is told why and how to get a prior
        print(f"[model] the shipped pocket stack is for {meta.get('image_size')} px images, this run's are "
              f"{args.image_size} px: RANDOM weights for the backbone, VAE and text encoder. Build a prior for "
              f"this size with: {BUILD_COMMAND} --image-size {args.image_size}, then pass --pocket <its folder>")
        return None
    if meta.get("image_size") != args.image_size:
        raise SystemExit(f"--image-size {args.image_size}: the pocket stack in {folder} is for {meta.get('image_size')} "
                         "px images; pass --no-pocket, or build a stack for this size with "
                         f"{BUILD_COMMAND} --image-size {args.image_size}")
    args.vae = args.text_encoder = str(folder)
    if args.random_backbone:  # the architecture travels, the weights do not
        meta = {**meta, "random_backbone": pocket_backbone_architecture(folder)}
        print(f"[model] --random-backbone: the pocket stack's pretrained VAE and text encoder from {folder}, a "
              "RANDOM backbone of its architecture")
        return meta
    args.pretrained = str(folder)
    print(f"[model] adapting the pocket-pretrained FLUX.2 stack in {folder} (VAE held-out PSNR "
          f"{meta['vae']['psnr_held_out']:.1f} dB); --no-pocket trains from random weights")
    return meta


def pocket_backbone_architecture(folder: Path) -> dict:
    """The pocket transformer's config (``transformer/config.json``) without diffusers' bookkeeping keys."""
    from diffusers import Flux2Transformer2DModel

    config = Flux2Transformer2DModel.load_config(str(Path(folder) / "transformer"))
    return {k: v for k, v in config.items() if not k.startswith("_")}


def encoder_spec(args, backbone: str, chat_template: bool = False, pocket: dict | None = None,
                 dtype: str = "fp32") -> EncoderSpec:
    """FLUX.2: Qwen3 layers 9/18/27 (1/2/3 of the tiny one); Z-Image: the second-to-last layer."""
    if pocket is not None:  # its tiny text encoder: the layers and context it was pretrained with
        return EncoderSpec(backbone=backbone, image_size=args.image_size, vae=args.vae, text_encoder=args.text_encoder,
                           text_hidden_layers=tuple(pocket["text_hidden_layers"]),
                           text_max_length=pocket["text_max_length"], use_chat_template=chat_template, dtype=dtype)
    if backbone == "flux2":
        layers = (9, 18, 27) if args.text_encoder else (1, 2, 3)
    else:
        layers = (-2,)
    return EncoderSpec(backbone=backbone, image_size=args.image_size, vae=args.vae, text_encoder=args.text_encoder,
                       text_hidden_layers=layers, tiny_text={k: TINY_TEXT[k] for k in ("hidden_size", "head_dim", "max_length")},
                       use_chat_template=chat_template, dtype=dtype)


def main() -> None:
    args, overrides = parse_args()
    t_start = time.perf_counter()
    cfg = make_config(args, overrides)  # resolves --image-size from the preset, which the pocket check needs
    pocket = use_pocket_stack(args)
    if pocket is not None and "random_backbone" in pocket:
        cfg.model.tiny_kwargs = pocket["random_backbone"]  # the pocket DiT's architecture, drawn at random
    elif pocket is not None:
        cfg.model.pretrained = args.pretrained
    # the encoders first: their image-size rule is checked with the other flags, before any data work
    spec = encoder_spec(args, cfg.model.backbone, cfg.data.chat_template, pocket, cfg.data.encoder_dtype)
    image_enc, text_enc = spec.build()
    check_args(args, cfg, image_enc.downsample)
    out = Path(args.out)
    out_existed = out.exists()
    try:
        run(args, cfg, pocket, spec, image_enc, text_enc, out, t_start)
    except BaseException:
        if not out_existed and int(os.environ.get("RANK", 0)) == 0:
            remove_if_left_empty(out)  # a failed first run leaves no empty --out behind
        raise


def run(args, cfg, pocket, spec, image_enc, text_enc, out: Path, t_start: float) -> None:
    """Steps 1-5 of the module docstring, once the flags are checked and the encoders built."""
    # writable? a fresh run in a used folder refused (or the old run moved aside) before anything is written
    if int(os.environ.get("RANK", 0)) == 0:  # torchrun: one process owns the folder
        prepare_run_dir(out, resume=cfg.train.resume, used_out_dir=cfg.train.used_out_dir)
    torch.manual_seed(cfg.train.seed)

    # 1-2. data -> memory-mapped frames (chunks of 16 with padding masks are built here)
    sources = (args.dataset or []) + (args.hdf5 or [])
    gripper = args.gripper  # one for all datasets, or one per dataset
    if not sources:  # the scripted expert commands the gripper as the simulator does: -1 open, +1 close
        folder = scripted_dataset(args)
        sources, gripper = [folder], "pm1"
        from nowwam.demos.generate import demo_init_states

        args.train_init_states = demo_init_states(folder)  # recorded in the run and checked by the evaluation
    # frames stored at the size they train at (resized as the env resizes); augmented recipes keep the 256 -> 224 margin
    stored = stored_frame_size(cfg.data.image_size, cfg.data.augment)
    ds = load_sources(args, cfg, sources, gripper, stored)
    print(f"[data] {len(ds)} frames from {len(sources)} dataset(s), {len(ds.tasks)} task(s): {ds.tasks}; "
          f"gripper {(ds.info.get('gripper') or {}).get('convention')}")

    # 3. cached latents and text features (re-used on the next run, rebuilt if the encoder changes)
    embeds, mask = text_enc.encode(list(ds.tasks))
    text_table = TensorDict({TEXT_EMBEDS_KEY: embeds, TEXT_MASK_KEY: mask}, [len(ds.tasks)])
    normalizer = MinMaxNormalize.from_dataset(ds, {ACTION_CHUNK_KEY: ACTION_KEY, STATE_KEY: STATE_KEY},
                                              statistic=NORMALIZER_STATISTIC[cfg.data.normalizer],
                                              dims={STATE_KEY: cfg.data.state_norm_dims},
                                              **NORMALIZER_RULES[cfg.data.normalizer])
    rb, batch_transform, rng_state = training_buffer(args, cfg, ds, image_enc, text_table, normalizer)

    # 4. model + objective + trainer
    model = build_model(cfg.model, text_dim=text_enc.embed_dim if cfg.model.pretrained is None else None)
    loss = build_loss(model, cfg.loss, apply_noiser=False)
    n_params = sum(p.numel() for p in model.parameters())
    print(f"[model] {cfg.model.backbone} backbone ({model.backbone.num_layers} attention layers), "
          f"{n_params / 1e6:.2f} M parameters, head={cfg.model.head}")
    logger = CSVLogger(exp_name="train", log_dir=str(out / "logs"))
    eval_fn = None
    if cfg.train.eval_every:  # periodic check in the simulator during training (train.eval_every=N)
        def eval_fn(ema_model, step):
            records = evaluate_policy(args, ema_model, image_enc, text_enc, normalizer, out / f"eval_step{step:08d}",
                                      episodes=2, gripper=ds.info.get("gripper"), cfg=cfg)
            rate = success_rate(records)  # the harness's one counter: an errored episode is no success
            return {"success_rate": rate["success"] / max(len(records), 1)}
    data_identity = {"dataset": ds.fingerprint, "encoders": spec.to_dict()}  # resume refuses other data or encoders
    trainer = Trainer(loss, rb, cfg, logger=logger, eval_fn=eval_fn, extra_state={"normalizer": normalizer, **rng_state},
                      batch_transform=batch_transform, data_identity=data_identity)
    trainer.start()  # resumes only if the folder's run has the same model, objective and data settings
    if trainer.rank == 0:  # written after that check, so the folder never claims weights it does not hold
        (out / "config.json").write_text(cfg.to_json())
        (out / "run_info.json").write_text(json.dumps({  # read by the run report (python -m nowwam.viz report)
            "parameters": n_params,
            "model": {"backbone": cfg.model.backbone, "attention layers": model.backbone.num_layers},
            "data": {"sources": [str(s) for s in sources], "frames": len(ds), "tasks": list(ds.tasks),
                     "gripper": (ds.info.get("gripper") or {}).get("convention")}}, indent=2))
        write_policy_bundle(out, cfg, spec, gripper=ds.info.get("gripper"))  # lets eval_libero_plus.py rebuild this exact policy
    if batch_transform is not None:
        image_enc.to(trainer.device)  # online augmentation: augment and encode on the training device
    trainer.train()
    ckpt = trainer.save()
    if trainer.rank != 0:
        return
    image_enc.to("cpu")
    print(f"[train] done in {time.perf_counter() - t_start:.0f} s; checkpoint {ckpt}")
    folder = export_policy(out / "policy", trainer.eval_model, cfg, spec, normalizer, gripper=ds.info.get("gripper"))
    print(f"[train] policy folder {folder} (NowWAMPolicy.from_pretrained)")
    plot_losses(trainer.metrics.read(), out / "loss_curve.png")  # the whole run, across resumes

    # 5. evaluation of the EMA weights in the simulator
    if args.eval_episodes > 0:
        evaluate_policy(args, trainer.eval_model, image_enc, text_enc, normalizer, out, gripper=ds.info.get("gripper"),
                        attention=True, cfg=cfg)
    from nowwam.viz import write_report

    print(f"[report] {write_report(out)}")
    print(f"[done] total {time.perf_counter() - t_start:.0f} s; outputs in {out}")


def _pad_zero(cfg):
    """After the normaliser: the authors' RoboCasa zeroing of padded chunk steps (data.pad_zero_dims), if set."""
    from nowwam.data.pad_zero import ZeroPaddedSteps

    return [ZeroPaddedSteps(cfg.data.pad_zero_dims)] if cfg.data.pad_zero_dims else []


def training_buffer(args, cfg, ds, image_enc, text_table, normalizer):
    """The replay buffer, the trainer's batch transform and the random state to checkpoint, for ``cfg.data.augment``."""
    from nowwam.data import ImageAugment
    from nowwam.data.online_augment import (
        LATENT_VARIANTS_KEY,
        AugmentAndEncode,
        PickAugmentedVariant,
        augmented_frame_pixels,
    )

    size, mode = cfg.data.image_size, cfg.data.augment
    if cfg.loss.visual_target in ("future", "past") and mode != "none":
        # the target table is gathered from the un-augmented latent cache; an augmented target would need the
        # other frame's pixels through the same augmentation, which this tutorial does not build
        raise SystemExit(f"loss.visual_target={cfg.loss.visual_target!r} needs data.augment=none in this tutorial "
                         f"(got {mode!r}): pass --augment none")
    keys = [STATE_KEY, ACTION_CHUNK_KEY, ACTION_IS_PAD_KEY, ACTION_DIM_MASK_KEY]
    if STATE_DIM_MASK_KEY in ds.data.keys(True, True):  # mixed embodiments: the loss zeroes padded state dims
        keys.append(STATE_DIM_MASK_KEY)
    rb_kw = dict(sampler=EpochShuffleSampler(seed=cfg.train.seed), attach_instruction=False)
    enc_id = f"{type(image_enc).__name__}:{args.vae or 'tiny-seed0'}{pocket_weights_tag(args.vae)}"
    enc_id += "" if image_enc.dtype == torch.float32 else f":{image_enc.dtype}"  # bf16 latents: another cache
    if mode != "none" and cfg.data.augment_recipe != "libero":  # no silent swap of the authors' RoboCasa recipe
        raise SystemExit(f"data.augment_recipe={cfg.data.augment_recipe!r}: this LIBERO tutorial builds the LIBERO "
                         "augmentation (ImageAugment); the RoboCasa one is nowwam.data.augment_robocasa.RoboCasaAugment")
    augment = ImageAugment(p=cfg.data.augment_p, generator=torch.Generator().manual_seed(cfg.train.seed + 17))
    lat_root = Path(args.cache) / "latents"
    print(f"[data] image augmentation: {mode}")
    if mode == "online":  # raw frames in the buffer; augment + encode each batch in the trainer
        rb = ds.replay_buffer(cfg.train.batch_size, keys=keys + [IMAGE_KEY, WRIST_IMAGE_KEY],
                              transform=Compose(GatherFromTable(text_table), normalizer, *_pad_zero(cfg)), **rb_kw)
        return rb, AugmentAndEncode(image_enc, augment, size=size), {"augment": augment}
    if mode == "cached":
        k = cfg.data.augment_variants
        cache = build_cache(lat_root, augmented_frame_pixels(ds, size, augment, k, seed=cfg.train.seed),
                            image_enc.encode, cache_id=f"{enc_id}:{augment.fingerprint()}:K{k}:seed{cfg.train.seed}",
                            dataset_fingerprint=ds.fingerprint, resolution=(size, 2 * size), num_items=len(ds) * k)
        lat = cache.data[LATENT_KEY]
        extra = TensorDict({LATENT_VARIANTS_KEY: lat.reshape(len(ds), k, *lat.shape[1:])}, [len(ds)])
        pick = PickAugmentedVariant(generator=torch.Generator().manual_seed(cfg.train.seed + 29))
        rb = ds.replay_buffer(cfg.train.batch_size, keys=keys, extra=extra,
                              transform=Compose(pick, GatherFromTable(text_table), normalizer, *_pad_zero(cfg)), **rb_kw)
        return rb, None, {"augment_variant": pick}
    if mode != "none":
        raise ValueError(f"data.augment must be 'none', 'online' or 'cached', got {mode!r}")
    latents = build_cache(lat_root, frame_pixels(ds, size), image_enc.encode, cache_id=enc_id,
                          dataset_fingerprint=ds.fingerprint, resolution=(size, 2 * size), num_items=len(ds))
    extra = latents.data
    if cfg.loss.visual_target in ("future", "past"):  # the other frame's latent, from the same cache
        offset = cfg.loss.target_offset if cfg.loss.visual_target == "future" else -cfg.loss.target_offset
        rows = offset_frame_index(ds.episodes, offset, len(ds))
        extra = TensorDict({LATENT_KEY: extra[LATENT_KEY], TARGET_LATENT_KEY: extra[LATENT_KEY][rows]}, [len(ds)])
        print(f"[data] visual target: the latent {abs(offset)} frames {'ahead' if offset > 0 else 'behind'} "
              "(clamped to the episode)")
    rb = ds.replay_buffer(cfg.train.batch_size, keys=keys, extra=extra,
                          transform=Compose(GatherFromTable(text_table), normalizer, *_pad_zero(cfg)), **rb_kw)
    return rb, None, {}


def plot_losses(history, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not history:
        return
    steps = [m["step"] for m in history]
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for key in ("action_mse", "denoise_mse"):
        if key in history[0]:
            ax.plot(steps, [m[key] for m in history], label=key, lw=1)
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.legend()
    ax.set_title("NowWAM training losses")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    print(f"[train] loss curve {path}")


#: the size LIBERO (and the LeRobot datasets, and the authors' rollout) renders at before downsampling to 224
def eval_render_size(image_size: int, render_size: int | None = None) -> int:
    """The side the evaluation renders at: ``render_size`` (``eval.render_size``) when set, else the LIBERO
    benchmark's rule (:meth:`nowwam.eval.benchmarks.LIBERO.render_size`)."""
    from nowwam.eval.benchmarks import LIBERO  # the LIBERO benchmark's rule, the one python -m nowwam.eval applies

    return LIBERO.render_size(image_size, render_size)


def evaluate_policy(args, model, image_enc, text_enc, normalizer, out: Path, episodes: int | None = None,
                    gripper: dict | None = None, attention: bool = False, cfg=None) -> list:
    from nowwam.eval.runner import evaluate
    from nowwam.viz import save_report
    from nowwam.eval.policies import with_gripper_convention
    from nowwam.eval.tasks import libero_tasks

    out.mkdir(parents=True, exist_ok=True)
    model.eval()
    # how to evaluate: the run's eval section, the one its config.json and policy folder record
    ev = cfg.eval if cfg is not None else EvalConfig()
    if ev.precision != "fp32":  # the actor casts its model in place: a copy, never the training run's EMA weights
        model = copy.deepcopy(model)
    actor = NowWAMActor(model, normalizer=normalizer, generator=torch.Generator().manual_seed(0), precision=ev.precision)
    policy = make_nowwam_policy(actor, LatentEncoderModule(image_enc, size=args.image_size), TextEncoderModule(text_enc))
    if gripper and gripper.get("convention"):  # map + binarise to the simulator's -1 / +1 before env.step
        policy = with_gripper_convention(policy, gripper["convention"], gripper["index"])
    recorder = None
    if attention:  # one attention map per replanning step, actions bit-identical (nowwam.viz)
        from nowwam.viz import AttentionRolloutRecorder

        policy = recorder = AttentionRolloutRecorder(policy, model, args.image_size, execute=ev.chunk_execute)
    tasks = libero_tasks([args.suite], task_ids=args.tasks, episodes=episodes or args.eval_episodes, seed=1000)
    train_states = getattr(args, "train_init_states", None)
    (out / "init_states.json").write_text(json.dumps({
        "demonstrations": train_states,  # None: not scripted here (--dataset / --hdf5), unknown
        "evaluation": {f"{t.suite}/{t.task_id}": sorted(x.episode for x in tasks if x.task_id == t.task_id)
                       for t in tasks},
    }, indent=1))
    max_steps = int(args.max_steps) if str(args.max_steps).isdigit() else args.max_steps
    protocol, render_size = ev.protocol, eval_render_size(args.image_size, ev.render_size)
    # the LIBERO object builds the env options, as python -m nowwam.eval does: both score the same pixels;
    # render flags: what the training frames were rendered with
    from nowwam.eval.benchmarks import LIBERO, EvalChoices

    options = LIBERO.env_options(EvalChoices(image_size=args.image_size, render_size=render_size, protocol=protocol,
                                             max_steps=max_steps, reflections=bool(args.full_render)))
    print(f"[eval] {len(tasks)} episodes of {args.suite} {args.tasks} in the simulator "
          f"(protocol {protocol}: {options['settle_steps']} settle steps, max_steps={options['max_steps']}, "
          f"reflections={'on' if args.full_render else 'off'}, rendered at {render_size} px "
          f"for {args.image_size} px images, precision {ev.precision})")
    records = evaluate(
        tasks,
        out / "eval_records.jsonl",
        policy=policy,
        env_options=options,
        setup={"precision": ev.precision},  # the table's header names it
        chunk_size=model.chunk_size,
        execute=ev.chunk_execute,
        video_dir=out / "videos",
        videos_per_task=1,  # one video per task; the other episodes render only the frames the policy reads
        verbose=True,
        train_init_states=train_states,  # warns if an evaluation episode starts from a demonstration's state
    )
    print(save_report(records, out)["txt"].read_text(), end="")  # the success table, the plots beside it
    if recorder is not None:
        recorder.save(out / "attention")
    ok = success_rate(records)["success"]  # the harness's one counter (errored episodes are no success)
    summary = {"episodes": len(records), "successes": ok, "protocol": protocol,
               "settle_steps": options["settle_steps"], "max_steps": options["max_steps"],
               "render_reflections": bool(args.full_render), "image_size": args.image_size,
               "render_size": render_size, "precision": ev.precision, "chunk_execute": ev.chunk_execute,
               # LIBERO's instructions carry no file-name suffix: recorded for a LIBERO-Plus evaluation of the folder
               "liberoplus_task_string": ev.liberoplus_task_string}
    (out / "eval_summary.json").write_text(json.dumps(summary, indent=2))
    print(f"[eval] success {ok}/{len(records)} = {ok / max(len(records), 1):.0%}")
    return records


if __name__ == "__main__":
    main()
