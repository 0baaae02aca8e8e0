"""The tiny tokenizer knows every LIBERO / LIBERO-Plus word, so distinct instructions stay distinct."""
import importlib.util

import pytest
import torch

from nowwam.modules.encoders import Qwen3TextEncoder
from nowwam.modules.encoders.text import build_tiny_tokenizer

HAS_TASKS = all(importlib.util.find_spec(m) is not None for m in ("libero", "liberoplus"))
needs_tasks = pytest.mark.skipif(not HAS_TASKS, reason="needs the [libero] extra (LIBERO + LIBERO-Plus task lists)")


@pytest.fixture(scope="module")
def instructions():
    from nowwam.pocket.captions import all_instructions

    return all_instructions()


@needs_tasks
def test_no_libero_or_liberoplus_word_is_unknown(instructions):
    assert len(instructions) > 1000  # every registered LIBERO suite + the LIBERO-Plus rewrites
    tok = build_tiny_tokenizer()
    ids = tok(instructions)["input_ids"]
    unknown = [t for t, i in zip(instructions, ids) if tok.unk_token_id in i]
    assert not unknown, f"{len(unknown)} instructions have <unk> words, e.g. {unknown[:3]}"
    assert len({tuple(i) for i in ids}) == len(instructions)


@needs_tasks
def test_distinct_instructions_give_distinct_text_features(instructions):
    # the encoder the pocket stack and the tutorial really use: its context length truncates the longest prompts,
    # so both the vocabulary and the truncation could merge two of them
    from nowwam.pocket.build import TINY_TEXT

    enc = Qwen3TextEncoder.tiny(hidden_size=TINY_TEXT["hidden_size"], head_dim=TINY_TEXT["head_dim"],
                                max_length=TINY_TEXT["max_length"], cache=False)
    embeds, _ = enc.encode(instructions)
    distinct = torch.unique(embeds.flatten(1), dim=0)
    assert len(distinct) == len(instructions)


def test_words_that_used_to_be_unknown_are_known():
    # the previous 7-sentence corpus mapped these to <unk>: "put the ketchup ..." == "put the butter ..."
    tok = build_tiny_tokenizer()
    a, b = (tok(f"put the {w} in the basket")["input_ids"] for w in ("ketchup", "butter"))
    assert a != b and tok.unk_token_id not in a + b
    assert tok.name_or_path.startswith("nowwam-tiny-wordlevel-")  # names the vocabulary, for cache keys
