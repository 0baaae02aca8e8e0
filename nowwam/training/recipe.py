"""The authors' recipe, detail by detail: one table, the single source of ``docs/recipe.md``.

Every :class:`RecipeRow` names a config field (``section.field``), the value
the authors ran (the NowWAM paper and their public training / evaluation code,
github.com/xmz111/NowWAM) and a short
description. ``docs/recipe.md`` is rendered from :data:`RECIPE` by
``python scripts/render_recipe.py``; a test checks that the file is up to
date, that the ``libero_authors`` preset resolves to every row's authors'
value and that the library defaults are what the table says.

:data:`POLICY_FIELDS` lists the fields that change what a *trained* policy
expects at inference; they are stored in the policy bundle and checked on
load (:func:`check_recipe`).

Examples:
    >>> from nowwam.training.config import PRESETS
    >>> resolve(PRESETS["libero_authors"](), "optim.betas")
    (0.9, 0.95)
    >>> [r.field for r in RECIPE if r.item.startswith("RoPE")]
    ['model.rope_slots']
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

# the policy fields and their check live with the policy format (loaders below training use them)
from nowwam.policy_folder.recipe import POLICY_FIELDS, RecipeMismatchError, check_recipe
from nowwam.training.config import PRESETS, ExperimentConfig

__all__ = ["RecipeRow", "RECIPE", "ROBOCASA_RECIPE", "ISSUE_ITEMS", "POLICY_FIELDS", "resolve", "render_markdown", "check_recipe",
           "RecipeMismatchError"]


@dataclass(frozen=True)
class RecipeRow:
    """One detail of the recipe."""

    group: str  #: issue item: augmentation, expert, positions & prompt, optimiser, evaluation, ...
    item: str
    field: str  #: ``section.field`` of :class:`~nowwam.training.config.ExperimentConfig`
    authors: Any
    note: str = ""
    test: str = "tests/training/test_recipe.py"  #: the test that checks the behaviour (beyond the preset's value)


RECIPE: tuple[RecipeRow, ...] = (
    RecipeRow("1 augmentation", "Image augmentation", "data.augment", "online",
              "each camera augmented after the resize to 224 (their VideoAugmentation), VAE-encoded every step; "
              "'cached' = K seeded variants per frame (CPU); noise std at the VAE 0.015 for 256 and 512 px sources",
              "tests/data/test_augment_at_224.py"),
    RecipeRow("1 augmentation", "Per-sample augmentation probability", "data.augment_p", 0.65,
              "one coin per sample; per camera one of {corruption, colour, both, both}; crop side U(0.92, 1), "
              "rotation +-8 deg always when augmenting, filled with one scalar mean (all channels, after the crop); "
              "one clamp at the end", "tests/data/test_augment.py, tests/data/test_augment_at_224.py"),
    RecipeRow("1 augmentation", "Augmentation recipe", "data.augment_recipe", "libero",
              "RoboCasa: 'robocasa' (table below)", "tests/data/test_augment_robocasa.py"),
    RecipeRow("2 expert", "Action-expert style", "model.expert_style", "mirrored",
              "FLUX.2 block types 1:1 (5 double + 10 single), shared modulations, no biases; 390,351,623 parameters",
              "tests/modules/test_action_expert_mirrored.py"),
    RecipeRow("2 expert", "Action-expert initialisation", "model.expert_init", "backbone",
              "their training/prepare.py: each differing dim resized as a whole (linear, align_corners), x "
              "sqrt(orig/new) of the input dim (sqrt 3; 1.5 for 9216->4096; 1.309 for 12288->7168); fused single "
              "linear1 resized over the whole dim; encoder and whole head (adaLN too) seeded uniform "
              "(training/initialization.py)", "tests/modules/test_expert_init_authors.py"),
    RecipeRow("2 expert", "Seed of the seeded draw", "model.expert_init_seed", 1234,
              "their training/initialization.py: one numpy draw for the action encoder, the whole head and then the "
              "proprio encoder (Linear(8, 7680), fan-in 8); with expert_init=backbone ours draws the state "
              "projection from it too", "tests/modules/test_expert_init_authors.py"),
    RecipeRow("2 expert", "Action-expert width", "model.expert_width", 1024, "Z-Image flavour: 1280 (expert_style=zimage)"),
    RecipeRow("2 expert", "Backbone double blocks kept", "model.keep_double", 5, "klein-4B has 5"),
    RecipeRow("2 expert", "Backbone single blocks kept", "model.keep_single", 10, "klein-4B has 20"),
    RecipeRow("3 positions & prompt", "RoPE slots (FLUX.2)", "model.rope_slots", "edit_reference",
              "current image at T=10; action token k at (T=2, H=k, W=0, L=0)",
              "tests/modules/test_action_expert_mirrored.py::test_authors_rope_slots"),
    RecipeRow("3 positions & prompt", "Qwen chat template", "data.chat_template", True,
              "one user message, generation prompt, thinking off; CLI --chat-template / --no-chat-template"),
    RecipeRow("4 optimiser & normalisation", "AdamW betas", "optim.betas", (0.9, 0.95), ""),
    RecipeRow("4 optimiser & normalisation", "Warm-up steps", "optim.warmup_steps", 2110, ""),
    RecipeRow("4 optimiser & normalisation", "Warm-up factor offset", "optim.warmup_offset", 0,
              "factor (step + offset) / warmup_steps: authors step / 2110"),
    RecipeRow("4 optimiser & normalisation", "Learning rate (constant after warm-up)", "optim.lr", 1e-4, ""),
    RecipeRow("4 optimiser & normalisation", "Weight decay", "optim.weight_decay", 0.0, ""),
    RecipeRow("4 optimiser & normalisation", "EMA decay (every step)", "optim.ema_decay", 0.9999, ""),
    RecipeRow("4 optimiser & normalisation", "Normaliser rules", "data.normalizer", "minmax_clamped",
              "min/max to [-1, 1], clamp [-5, 5], range < 1e-4 -> x - min",
              "tests/data/test_normalize.py::test_authors_rules_clamp_and_offset_constant_dims"),
    RecipeRow("4 optimiser & normalisation", "Steps", "train.steps", 42210, ""),
    RecipeRow("4 optimiser & normalisation", "Global batch", "train.batch_size", 64, ""),
    RecipeRow("5 evaluation", "Evaluation protocol", "eval.protocol", "long",
              "long: 30 settle, 400 steps (700 libero_10); standard: 10 settle, 220/280/300/520",
              "tests/envs/test_liberoplus_protocol.py"),
    RecipeRow("5 evaluation", "LIBERO-Plus rollout", "eval.liberoplus_rollout", "stored_state",
              "their eval/libero.py: reset(), then the stored init state (a robot-init task starts from the base pose); "
              "None = the protocol's own (long -> stored_state, standard -> perturbed_robot)",
              "tests/envs/test_liberoplus_rollout.py"),
    RecipeRow("5 evaluation", "Inference precision", "eval.precision", "bf16_fp32_residual",
              "bf16 weights, fp32 residual streams, attention scores and softmax in fp32 (their scored path); "
              "fp32 = everything in fp32 (CPU)", "tests/modules/test_policy_precision.py"),
    RecipeRow("5 evaluation", "Frozen encoders' weight dtype", "data.encoder_dtype", "bf16",
              "VAE and Qwen in bf16, as theirs; also for checkpoints imported with import_authors",
              "tests/policy_folder/test_import_authors_eval.py"),
    RecipeRow("5 evaluation", "LIBERO-Plus task string", "eval.liberoplus_task_string", "verbatim",
              "verbatim = file-name suffix kept, as the authors passed it; recorded in the report",
              "tests/envs/test_liberoplus_task_string.py"),
    RecipeRow("5 evaluation", "Actions executed per 16-step chunk", "eval.chunk_execute", 12, ""),
    RecipeRow("5 evaluation", "Render flags of the training frames", "data.render_reflections", True,
              "default MuJoCo flags (reflections on); evaluation renders like the training data"),
    RecipeRow("5 evaluation", "Camera image size", "data.image_size", 224, "each camera; 224 x 448 side by side"),
)

#: ``--preset robocasa_authors``: the authors' RoboCasa GR1 code (training/robocasa.py, robocasa_data.py)
ROBOCASA_RECIPE: tuple[RecipeRow, ...] = (
    RecipeRow("6 robocasa", "Single blocks kept (not pruned)", "model.keep_single", 20, "klein-4B: 5 + 20",
              "tests/training/test_robocasa_preset.py"),
    RecipeRow("6 robocasa", "Action head", "model.head", "flow", "4 Euler steps, shift 5",
              "tests/training/test_robocasa_preset.py"),
    RecipeRow("6 robocasa", "Flow-loss weight", "model.flow_loss_weighting", "bell",
              "their scheduler's training_weight: y = exp(-2((1000 sigma - 500)/1000)^2) over the shifted sigma, "
              "minus its minimum, mean 1 over their shift-5 grid; peaks at sigma = 0.5",
              "tests/modules/test_flow_loss_weighting.py"),
    RecipeRow("6 robocasa", "Normaliser rules", "data.normalizer", "zscore_clamped",
              "(x - mean) / (std + 1e-8), state on dims 0, 1, 2, 9, 10, 11 only, clipped to [-5, 5]",
              "tests/training/test_robocasa_preset.py::test_robocasa_zscore_is_clipped_at_five"),
    RecipeRow("6 robocasa", "Augmentation recipe", "data.augment_recipe", "robocasa",
              "always: 95 % crop of the stored ego view squashed to 224; brightness 0.3, contrast 0.4, "
              "saturation 0.5, hue 0.08 in random order; no coin, noise or rotation",
              "tests/data/test_augment_robocasa.py"),
    RecipeRow("6 robocasa", "Padded chunk steps: first dims zeroed", "data.pad_zero_dims", 6,
              "their action_chunk: last action repeated, then chunk[padding, :6] = 0 after normalising",
              "tests/data/test_pad_zero.py"),
    RecipeRow("6 robocasa", "Actions executed per chunk", "eval.chunk_execute", 16, "all 16 steps",
              "tests/training/test_robocasa_preset.py"),
)

#: issue 25's items: (item, the authors' value and its source, ours, the test that checks it)
ISSUE_ITEMS: tuple[tuple[str, str, str, str], ...] = (
    ("25.1 LIBERO-Plus rollout", "stored init states for layout tasks; reset() then set_init_state(base state) "
     "for robot-init tasks (their eval/libero.py)",
     "the same under `--protocol long` (rollout `stored_state`); `perturbed_robot` (ours) keeps the perturbed joints; "
     "records say which ran, tables count skipped tasks and stand-ins", "tests/envs/test_liberoplus_rollout.py"),
    ("25.2 expert init", "training/prepare.py resize_tensor + sqrt(orig/new) of the last dim; "
     "training/initialization.py seeded uniform encoder and head",
     "the same rule, tensor for tensor (`model.expert_init=backbone`)", "tests/modules/test_expert_init_authors.py"),
    ("25.3 augmentation at 224", "VideoAugmentation on the 224 x 224 frames; rotation fill float(frames.mean()); "
     "one clamp at the end", "the same (`AugmentAndEncode`, `augmented_frame_pixels`)",
     "tests/data/test_augment_at_224.py"),
    ("25.4 precision", "bf16 VAE / Qwen / MoT, fp32 residual and softmax at inference",
     "`data.encoder_dtype=bf16` in the authors' presets (fp32 default); `NowWAMActor(precision=...)`: fp32, bf16, "
     "bf16_fp32_residual; Qwen's dtype always explicit",
     "tests/modules/test_policy_precision.py, tests/policy_folder/test_encoder_spec_options.py, "
     "tests/modules/encoders/test_text_dtype.py"),
    ("25.5 tutorial LIBERO evaluation", "render 256, downsample to 224; their rollout protocol on the command line",
     "the tutorial renders at 256 for a 224-px policy; `python -m nowwam.eval --protocol long`",
     "tests/eval/test_tutorial_eval_render_size.py, tests/eval/test_cli_selection.py"),
    ("25.6 RoboCasa preset", "bell over the shifted sigma; z-score clipped to [-5, 5]; augment_image; padded steps "
     "zeroed in the first 6 dims", "bell, clipped z-score, augmentation and padded-step zeroing as theirs (table above)",
     "tests/modules/test_flow_loss_weighting.py, tests/training/test_robocasa_preset.py, "
     "tests/data/test_augment_robocasa.py, tests/data/test_pad_zero.py"),
    ("25.7 importer", "model.pth {mot, proprio_encoder}, dataset_stats.json, config.json (their nowwam/policy.py)",
     "`python -m nowwam.policy_folder.import_authors SRC DST --transformer-config ... --vae ... --text-encoder ...` writes a policy folder (without the encoders it refuses by name)",
     "tests/policy_folder/test_import_authors.py"),
    ("25.8 reset renders", "-", "a reset renders what the policy reads: 2 renders for two cameras (12 before)",
     "tests/eval/test_render_on_read.py"),
    ("25.9 Z-Image flavour", "their Z-Image inference code: image at raw_cap_len + 1, actions at "
     "axes_lens[0] - 16 - 1 + k, Z-Image blocks in the expert, refiner unmasked; no Z-Image backbone init",
     "`model.expert_style=zimage`, `model.rope_slots=table_end` in `libero_zimage_authors`; chat template with "
     "enable_thinking=True (diffusers' ZImagePipeline)", "tests/modules/test_action_expert_zimage.py"),
)

#: free-text notes rendered under the table
NOTES: tuple[str, ...] = (
    "- **Z-Image flavour.** `--preset libero_zimage_authors` follows the authors' public Z-Image inference code: "
    "`model.expert_style=zimage` (Z-Image blocks at width 1280, 30 x 128 heads) and `model.rope_slots=table_end` "
    "(image at raw_cap_len + 1, actions at axes_lens[0] - 16 - 1 + k, context refiner unmasked). Their public code "
    "has no Z-Image backbone initialisation, so that expert starts random.",
    "- **Augmentation primitives.** Plain torch (`nowwam/data/augment_ops.py`), not `torchvision.transforms.v2`: "
    "`pip install torch==2.13.0 torchvision==0.28.0` resolves the CPU torch beside a CUDA-linked torchvision "
    "whose `import` fails (`operator torchvision::nms does not exist`); v2's ColorJitter also draws one order and "
    "one parameter set per call, not per sample, and rotates with one fixed fill value, not each image's own mean.",
    "- **CPU default.** `cpu_default` augments with `data.augment=cached`: K = `data.augment_variants` (4) seeded "
    "variants per frame, drawn by the authors' LIBERO recipe and cached like the latents (12,988 frames for the "
    "tutorial's 24 demonstrations: 3.3 min through the shipped pocket VAE on two idle cores, 1 min through the "
    "tiny random one). Online augmentation re-encodes every batch (+~150 ms per step at 64 px on "
    "one core). Without augmentation a random-weights tutorial run scored 7/20 held-out episodes, with it 13/20; "
    "the default with the shipped prior scores 14, 14 and 18 of 20 over three seeds (docs/ablation.md).",
    "- **`cpu_default` column.** The preset's values; `tutorials/train_libero.py` further shrinks the model for "
    "the CPU tutorial (expert width 64, 5,000 steps).",
)


def resolve(cfg: ExperimentConfig, field: str) -> Any:
    """The value of ``section.field`` in ``cfg``."""
    section, name = field.split(".")
    return getattr(getattr(cfg, section), name)


def _fmt(v: Any) -> str:
    return f"`{v!r}`" if not isinstance(v, str) else f"`{v}`"


def render_markdown() -> str:
    """``docs/recipe.md``: the table with the authors', library-default and ``cpu_default`` values."""
    default, cpu, authors = ExperimentConfig(), PRESETS["cpu_default"](), PRESETS["libero_authors"]()
    lines = [
        "# The authors' recipe, detail by detail",
        "",
        "<!-- generated by `python scripts/render_recipe.py` from nowwam/training/recipe.py; do not edit -->",
        "",
        "`--preset libero_authors` (tutorials/train_libero.py) resolves to the authors' column; a test",
        "(tests/training/test_recipe.py) checks that, the library defaults, and that this file is up to date.",
        "Each option is a config field, set on the command line as `section.field=value`.",
        "Sources: the NowWAM paper (*Beyond Future Prediction: Denoising as Generative Adaptation for Robot "
        "Control*, https://xmz111.github.io/NowWAM) and the authors' public training and evaluation code "
        "(https://github.com/xmz111/NowWAM).",
        "",
        "| # | item | authors' value | library default | `cpu_default` | option | notes | test |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in RECIPE:
        assert resolve(authors, r.field) == r.authors, r.field
        lines.append(f"| {r.group.split()[0]} | {r.item} | {_fmt(r.authors)} | {_fmt(resolve(default, r.field))} | "
                     f"{_fmt(resolve(cpu, r.field))} | `{r.field}` | {r.note} | {r.test} |")
    robocasa = PRESETS["robocasa_authors"]()
    lines += ["", "## RoboCasa (`--preset robocasa_authors`)", "",
              "The rows where the RoboCasa preset differs from the LIBERO one; the authors' RoboCasa GR1 code "
              "(training/robocasa.py, training/robocasa_data.py).", "",
              "| item | authors' value | library default | option | notes | test |", "|---|---|---|---|---|---|"]
    for r in ROBOCASA_RECIPE:
        assert resolve(robocasa, r.field) == r.authors, r.field
        lines.append(f"| {r.item} | {_fmt(r.authors)} | {_fmt(resolve(default, r.field))} | `{r.field}` | "
                     f"{r.note} | {r.test} |")
    lines += ["", "## Issue 25 items", "", "| item | authors | ours | test |", "|---|---|---|---|",
              *(f"| {a} | {b} | {c} | {d} |" for a, b, c, d in ISSUE_ITEMS)]
    lines += ["", "## Stored in the policy bundle and checked on load", "",
              "These fields change what a trained policy expects; `from_pretrained` / `load_policy_bundle` refuse",
              "a requested value that differs from the stored one:", "",
              ", ".join(f"`{f}`" for f in POLICY_FIELDS) + ", and the dataset's gripper convention.", "",
              "## Notes", "", *NOTES, ""]
    return "\n".join(lines)
