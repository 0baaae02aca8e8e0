"""docs/recipe.md is generated from the RECIPE table, and libero_authors resolves to it."""
from __future__ import annotations

from pathlib import Path

import pytest

from nowwam.training import apply_overrides
from nowwam.training.config import PRESETS, ExperimentConfig
from nowwam.training.recipe import POLICY_FIELDS, RECIPE, RecipeMismatchError, check_recipe, render_markdown, resolve

ROOT = Path(__file__).resolve().parents[2]


def test_doc_is_generated_from_the_table():
    assert (ROOT / "docs" / "recipe.md").read_text() == render_markdown(), (
        "docs/recipe.md is out of date: run `python scripts/render_recipe.py`")


@pytest.mark.parametrize("row", RECIPE, ids=lambda r: r.field)
def test_libero_authors_resolves_to_the_table(row):
    assert resolve(PRESETS["libero_authors"](), row.field) == row.authors


def test_every_row_is_an_option_with_a_different_or_documented_default():
    default = ExperimentConfig()
    changed = [r.field for r in RECIPE if resolve(default, r.field) != r.authors]
    # the issue's six items are all switches away from the library default
    for f in ("data.augment", "model.expert_style", "model.expert_init", "model.rope_slots", "data.chat_template",
              "optim.betas", "optim.warmup_offset", "data.normalizer", "eval.protocol", "eval.liberoplus_task_string"):
        assert f in changed
    # each is settable from the command line
    cfg = apply_overrides(ExperimentConfig(), [f"{r.field}={_cli(r.authors)}" for r in RECIPE])
    assert all(resolve(cfg, r.field) == r.authors for r in RECIPE)


def _cli(v):
    import json

    return v if isinstance(v, str) else json.dumps(list(v) if isinstance(v, tuple) else v)


def test_policy_fields_exist_and_mismatch_is_named():
    cfg = ExperimentConfig()
    for f in POLICY_FIELDS:
        resolve(cfg, f)
    with pytest.raises(RecipeMismatchError, match=r"model.rope_slots='authors' but 'sequence'"):
        check_recipe({"model.rope_slots": "authors", "data.image_size": 224},
                     {"model.rope_slots": "sequence", "data.image_size": 224})


def test_robocasa_rows_resolve_and_no_row_is_an_assumption():
    from nowwam.training.recipe import ISSUE_ITEMS, ROBOCASA_RECIPE

    for row in ROBOCASA_RECIPE:
        assert resolve(PRESETS["robocasa_authors"](), row.field) == row.authors, row.field
    doc = render_markdown()
    assert "assumption" not in doc.lower()
    for item in ("25.2", "25.3", "25.6", "25.7"):
        assert any(i[0].startswith(item) and i[3] != "-" for i in ISSUE_ITEMS), item
    for row in (*RECIPE, *ROBOCASA_RECIPE):  # every named test file exists
        for path in row.test.split(", "):
            assert (ROOT / path.split("::")[0]).is_file(), path
