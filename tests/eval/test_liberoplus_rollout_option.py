"""The protocol picks the LIBERO-Plus rollout; only LIBERO-Plus envs get it."""
import pytest

from nowwam.eval.tasks import EvalTask, liberoplus_rollout, make_task_env


def test_long_protocol_is_the_authors_rollout():
    assert liberoplus_rollout("long") == "stored_state"
    assert liberoplus_rollout("standard") == "perturbed_robot"
    with pytest.warns(Warning):
        assert liberoplus_rollout("authors") == "stored_state"  # the old name of "long"
    with pytest.raises(ValueError, match="protocol"):
        liberoplus_rollout("nope")


def test_rollout_reaches_liberoplus_envs_only(monkeypatch):
    import nowwam.envs.libero as libero
    import nowwam.envs.liberoplus as liberoplus

    seen = {}
    monkeypatch.setattr(libero, "make_libero_env", lambda *a, **k: seen.setdefault("libero", k))
    monkeypatch.setattr(liberoplus, "make_liberoplus_env", lambda *a, **k: seen.setdefault("liberoplus", k))
    make_task_env(EvalTask("libero_goal", 0), rollout="stored_state", settle_steps=3)
    make_task_env(EvalTask("libero_goal", 0, benchmark="liberoplus", name="x", category="robot"), rollout="stored_state")
    assert "rollout" not in seen["libero"] and seen["libero"]["settle_steps"] == 3
    assert seen["liberoplus"]["rollout"] == "stored_state"
