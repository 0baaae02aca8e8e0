"""Which LIBERO tasks the scripted expert can demonstrate, read from the tasks' BDDL files (no simulator).

:class:`~nowwam.demos.PickPlaceExpert` solves a task whose goal is one ``in`` / ``on`` predicate that
moves one of the task's movable objects (:func:`~nowwam.demos.parse_pick_place_goal`). These
functions apply the same test to the BDDL problem files, so a caller (``tutorials/train_libero.py``)
can refuse an unsupported ``--suite`` / ``--tasks`` by name, listing the tasks that would work,
before any rendering.
"""
from __future__ import annotations

from nowwam.demos.scripted_expert import UnsupportedTaskError, parse_pick_place_goal

__all__ = ["check_scripted_tasks", "scripted_tasks"]


def _movable_objects(problem: dict) -> set[str]:
    objects = problem.get("objects", {})
    names = objects.values() if isinstance(objects, dict) else [objects]
    return {str(n) for group in names for n in (group if isinstance(group, (list, tuple)) else [group])}


def scripted_tasks(suite: str) -> dict[int, str]:
    """The tasks of ``suite`` the scripted expert supports: ``{task_id: instruction}``.

    Examples:
        >>> sorted(scripted_tasks("libero_goal"))  # doctest: +SKIP
        [1, 2, 3, 4, 5, 6, 8, 9]
    """
    from torchrl.envs.libs.libero import _ensure_libero_config

    _ensure_libero_config()
    from libero.libero import benchmark
    from libero.libero.envs.bddl_utils import robosuite_parse_problem

    suites = benchmark.get_benchmark_dict()
    if suite not in suites:
        raise ValueError(f"unknown LIBERO suite {suite!r}; available: {sorted(suites)}")
    bench = suites[suite]()
    supported = {}
    for task_id in range(bench.n_tasks):
        problem = robosuite_parse_problem(bench.get_task_bddl_file_path(task_id))
        try:
            goal = parse_pick_place_goal(problem["goal_state"])
        except UnsupportedTaskError:
            continue
        if goal.obj in _movable_objects(problem):  # the expert's own check (PickPlaceExpert.__init__)
            supported[task_id] = str(bench.get_task(task_id).language)
    return supported


def check_scripted_tasks(suite: str, task_ids: list[int]) -> None:
    """Raise :class:`UnsupportedTaskError` naming the supported tasks if any of ``task_ids`` is not one."""
    supported = scripted_tasks(suite)
    bad = [t for t in task_ids if t not in supported]
    if not bad:
        return
    listing = "\n".join(f"  {t}: {text}" for t, text in supported.items()) or "  (none)"
    raise UnsupportedTaskError(
        f"the scripted expert only solves pick-and-place tasks; task(s) {bad} of {suite} are not such tasks. "
        f"The ones it supports in {suite}:\n{listing}\nPick --tasks among them, another --suite "
        "(libero_object and libero_spatial: all 10), or train on recorded demonstrations (--dataset)."
    )
