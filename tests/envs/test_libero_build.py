"""One construction path for LIBERO and LIBERO-Plus (nowwam/envs/_libero_build.py)."""
import inspect

import pytest

from nowwam.envs import make_libero_env, make_liberoplus_env

#: keywords only one benchmark has: LIBERO's init-state cycling and distractor BDDL rewrite, LIBERO-Plus's task
#: string, rollout and asset options
LIBERO_ONLY = {"init_state_mode", "distractors"}
LIBERO_PLUS_ONLY = {"check_assets", "task_string", "rollout", "stand_in_assets", "stand_in_cache"}


def _keywords(fn):
    return {n: p.default for n, p in inspect.signature(fn).parameters.items() if p.kind is p.KEYWORD_ONLY}


def test_both_builders_take_the_same_shared_keywords_with_the_same_defaults():
    libero, plus = _keywords(make_libero_env), _keywords(make_liberoplus_env)
    shared = set(libero) - LIBERO_ONLY
    assert shared - set(plus) == set(), "make_liberoplus_env lacks keywords of make_libero_env"
    assert set(plus) - shared == LIBERO_PLUS_ONLY
    assert {n: plus[n] for n in shared} == {n: libero[n] for n in shared}


@pytest.mark.slow
def test_both_build_the_same_base_env_and_leave_a_no_op_resize_out():
    pytest.importorskip("libero")
    from nowwam.envs._libero_build import HookedLiberoWrapper
    from nowwam.envs.image import ResizeImages

    same = make_libero_env("libero_object", 0, image_size=32, render_size=32, settle_steps=1, max_steps=3, chunked=True)
    other = make_libero_env("libero_object", 0, image_size=16, render_size=32, settle_steps=1, max_steps=3)
    try:
        assert isinstance(same.base_env, HookedLiberoWrapper)
        assert (same.base_env.task_suite, same.base_env.task_id) == ("libero_object", 0)
        assert not any(isinstance(t, ResizeImages) for t in same.transform)  # 32 -> 32 would only cost a call
        assert any(isinstance(t, ResizeImages) for t in other.transform)
        assert same.reset()["observation", "image"].shape == (1, 3, 32, 32)  # chunked: a batch of one
        assert other.reset()["observation", "image"].shape == (3, 16, 16)
    finally:
        same.close()
        other.close()
