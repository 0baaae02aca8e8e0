"""How a LIBERO-Plus episode starts: the stored init state the package's benchmark reads (fast: files only)."""
import numpy as np
import pytest

pytest.importorskip("liberoplus")

from nowwam.envs.liberoplus import ROLLOUTS, liberoplus_protocol, load_init_states, task_init_state  # noqa: E402
from nowwam.envs.liberoplus.tasks import _package_root  # noqa: E402


def _first(category, kind=None):
    return next(t for t in liberoplus_protocol(["libero_goal"], [category]) if kind is None or t.params.get("kind") == kind)


@pytest.mark.parametrize("kind", ["distractors", "moved"])
def test_layout_tasks_load_their_own_stored_state(kind):
    # the authors' rollout: Benchmark.get_task_init_states -> init_files/libero_newobj/<suite>/<task>.pruned_init
    task = _first("layout", kind)
    states, path = task_init_state(task)
    expected = _package_root() / "init_files" / "libero_newobj" / task.suite / f"{task.name}.pruned_init"
    assert path == expected
    np.testing.assert_array_equal(states, load_init_states(expected).reshape(1, -1))
    with pytest.raises(ValueError, match="out of range"):
        task_init_state(task, 1)  # one stored state per layout task


def test_every_layout_task_has_a_stored_state():
    tasks = liberoplus_protocol(categories=["layout"])
    root = _package_root() / "init_files" / "libero_newobj"
    assert len(tasks) == 1525 and all((root / t.suite / f"{t.name}.pruned_init").is_file() for t in tasks)


def test_other_categories_use_the_base_task_states():
    for category in ("robot", "camera", "light", "background", "language", "noise"):
        task = _first(category)
        states, path = task_init_state(task, 0)
        assert path == _package_root() / "init_files" / task.suite / f"{task.base}.pruned_init"
        assert states.shape[0] == 1


def test_rollout_names():
    assert set(ROLLOUTS) == {"stored_state", "perturbed_robot"}
