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

__all__ = ["RecipeRow", "RECIPE", "POLICY_FIELDS", "resolve", "render_markdown", "check_recipe",
           "RecipeMismatchError"]


@dataclass(frozen=True)
class RecipeRow:
    """One detail of the recipe."""

    group: str  #: issue item: augmentation, expert, positions & prompt, optimiser, evaluation, ...
    item: str
    field: str  #: ``section.field`` of :class:`~nowwam.training.config.ExperimentConfig`
    authors: Any
    note: str = ""


RECIPE: tuple[RecipeRow, ...] = (
    RecipeRow("1 augmentation", "Image augmentation", "data.augment", "online",
              "authors: augment raw frames, VAE-encode every step; 'cached' = K seeded variants per frame (CPU)"),
    RecipeRow("1 augmentation", "Per-sample augmentation probability", "data.augment_p", 0.65,
              "one coin per sample; per camera one of {corruption, colour, both, both}; crop side U(0.92, 1), "
              "rotation +-8 deg (mean fill) always when augmenting"),
    RecipeRow("2 expert", "Action-expert style", "model.expert_style", "mirrored",
              "FLUX.2 block types 1:1 (5 double + 10 single), shared modulations, no biases; ~390 M"),
    RecipeRow("2 expert", "Action-expert initialisation", "model.expert_init", "backbone",
              "backbone tensors interpolated 3072->1024 (MLP 9216->4096), x sqrt(3) on resized inputs; "
              "action in/out seeded"),
    RecipeRow("2 expert", "Action-expert width", "model.expert_width", 1024, "Z-Image flavour: 1280"),
    RecipeRow("2 expert", "Backbone double blocks kept", "model.keep_double", 5, "klein-4B has 5"),
    RecipeRow("2 expert", "Backbone single blocks kept", "model.keep_single", 10, "klein-4B has 20"),
    RecipeRow("3 positions & prompt", "RoPE slots (FLUX.2)", "model.rope_slots", "edit_reference",
              "current image at T=10; action token k at (T=2, H=k, W=0, L=0)"),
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
              "min/max to [-1, 1], clamp [-5, 5], range < 1e-4 -> x - min"),
    RecipeRow("4 optimiser & normalisation", "Steps", "train.steps", 42210, ""),
    RecipeRow("4 optimiser & normalisation", "Global batch", "train.batch_size", 64, ""),
    RecipeRow("5 evaluation", "Evaluation protocol", "eval.protocol", "long",
              "long: 30 settle, 400 steps (700 libero_10); standard: 10 settle, 220/280/300/520"),
    RecipeRow("5 evaluation", "LIBERO-Plus task string", "eval.liberoplus_task_string", "verbatim",
              "verbatim = file-name suffix kept, as the authors passed it; recorded in the report"),
    RecipeRow("5 evaluation", "Actions executed per 16-step chunk", "eval.chunk_execute", 12, ""),
    RecipeRow("5 evaluation", "Render flags of the training frames", "data.render_reflections", True,
              "default MuJoCo flags (reflections on); evaluation renders like the training data"),
    RecipeRow("5 evaluation", "Camera image size", "data.image_size", 224, "each camera; 224 x 448 side by side"),
)

#: free-text notes rendered under the table
NOTES: tuple[str, ...] = (
    "- **Z-Image flavour.** The paper documents only the Z-Image expert's width (1280, 30 x 128 heads): "
    "`--preset libero_zimage_authors` uses the generic expert at that width. The mirrored style, its backbone "
    "initialisation and the authors' RoPE slots are FLUX.2-only (a Z-Image backbone with them is refused).",
    "- **Augmentation primitives.** Plain torch (`nowwam/data/augment_ops.py`), not `torchvision.transforms.v2`: "
    "`pip install torch==2.13.0 torchvision==0.28.0` resolves the CPU torch beside a CUDA-linked torchvision "
    "whose `import` fails (`operator torchvision::nms does not exist`); v2's ColorJitter also draws one order and "
    "one parameter set per call, not per sample, and rotates with a constant fill, not the image mean.",
    "- **CPU default.** `cpu_default` keeps `data.augment=none`: online augmentation re-encodes every batch "
    "(+~150 ms per step at 64 px on one core, about +8 min over the tutorial's 3,000 steps). "
    "`--augment cached` (K = `data.augment_variants` seeded variants per frame, cached like the latents) is the "
    "cheap alternative for CPU runs.",
    "- **`cpu_default` column.** The preset's values; `tutorials/train_libero.py` further shrinks the model for "
    "the CPU tutorial (expert width 64, 3,000 steps).",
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
        "| # | item | authors' value | library default | `cpu_default` | option | notes |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in RECIPE:
        assert resolve(authors, r.field) == r.authors, r.field
        lines.append(f"| {r.group.split()[0]} | {r.item} | {_fmt(r.authors)} | {_fmt(resolve(default, r.field))} | "
                     f"{_fmt(resolve(cpu, r.field))} | `{r.field}` | {r.note} |")
    lines += ["", "## Stored in the policy bundle and checked on load", "",
              "These fields change what a trained policy expects; `from_pretrained` / `load_policy_bundle` refuse",
              "a requested value that differs from the stored one:", "",
              ", ".join(f"`{f}`" for f in POLICY_FIELDS) + ", and the dataset's gripper convention.", "",
              "## Notes", "", *NOTES, ""]
    return "\n".join(lines)
