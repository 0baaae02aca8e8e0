"""What a benchmark is, in one object: its suites, categories, init states, task list, env options, metric.

Each benchmark is one :class:`Benchmark` (``libero.py``, ``liberoplus.py``,
``robocasa.py`` beside this file) registered in :data:`nowwam.eval.benchmarks.BENCHMARKS`.
The command line (``python -m nowwam.eval``), the tables, the plots and the
tutorials read it, so that a benchmark's constants and the env options its
episodes are built with are written once.
"""
from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

__all__ = ["Benchmark", "EvalChoices", "METRICS", "no_init_states", "spell_ranges"]

#: how a benchmark's success is reported: one rate per suite x category (the paper's Table 2), or per task
METRICS = ("per_category", "per_task")


def spell_ranges(ranges: Iterable[range]) -> str:
    """``--init-states`` ranges as the user wrote them: ``"3 10-12"``.

    Examples:
        >>> spell_ranges([range(3, 4), range(10, 13)])
        '3 10-12'
    """
    return " ".join(str(r.start) if len(r) == 1 else f"{r.start}-{r.stop - 1}" for r in ranges)


def no_init_states(ranges: Sequence[range], name: str = "this benchmark") -> None:
    """The rule of a benchmark whose protocol fixes its episodes (LIBERO-Plus: one trial per task)."""
    raise ValueError(f"--init-states does not apply to --benchmark {name} (its protocol fixes the episodes)")


@dataclass(frozen=True)
class EvalChoices:
    """The evaluation setup a policy is scored under (a policy folder's ``config.json`` ``eval`` section records it).

    Args:
        image_size: side of the images the policy reads.
        render_size: side the simulator renders at (``None``: the benchmark's rule from ``image_size``).
        protocol: an :data:`~nowwam.envs.protocol.EVAL_PROTOCOLS` name (``None``: the benchmark's default).
        max_steps / settle_steps: overrides of the protocol's (``None``: the protocol's).
        reflections: render reflections and shadows (``False``: the flags a policy trained without them needs).
        rollout: LIBERO-Plus: how an episode starts (``None``: the protocol's).
        task_string: LIBERO-Plus instruction mode, ``"stripped"`` | ``"verbatim"`` (``None``: the benchmark's).
        crop_size: RoboCasa: centre crop of the render (``None``: the benchmark's rule).
    """

    image_size: int
    render_size: int | None = None
    protocol: str | None = None
    max_steps: str | int | None = None
    settle_steps: int | None = None
    reflections: bool = True
    rollout: str | None = None
    task_string: str | None = None
    crop_size: int | None = None


@dataclass(frozen=True)
class Benchmark:
    """One benchmark, defined once.

    Args:
        name: the ``--benchmark`` value and the records' ``benchmark`` field.
        suites: ``{suite: number of tasks}`` (RoboCasa: its one suite and its protocol's task count).
        default_suites: the suites an evaluation runs when none is named.
        init_states: episodes per task the protocol defines (LIBERO: its 50 stored init states;
            LIBERO-Plus: 1 trial per task; RoboCasa: 50 seeded episodes).
        categories: ``((label in records, column header), ...)`` in the paper's order (empty: none).
        metric: one of :data:`METRICS`.
        protocols: the episode protocols it takes (empty: it has its own, e.g. RoboCasa's).
        default_protocol: the protocol when neither the policy nor the user names one.
        task_strings: the instruction modes it takes (empty: the task's own instruction, no choice).
        default_task_string: the instruction mode when none is named.
        list_tasks: ``list_tasks(**selection) -> (tasks, skipped records)``, the task factory.
        check_selection: ``check_selection(**selection)`` raises ``ValueError`` naming a bad flag.
        render_rule: ``render_rule(image_size) -> render size`` when neither the policy nor the user names one.
        env_options_fn: ``env_options_fn(self, choices) -> env options`` of :func:`~nowwam.eval.tasks.make_task_env`.
        default_image_size: the image size of its envs when none is named (what a policy is checked against).
        libero_gripper: its simulator takes LIBERO's gripper command (exactly -1 / +1), so a policy must
            state its gripper convention; RoboCasa's GR1 hands take their own.
        render_flags: it renders with MuJoCo's flags a policy's training frames were rendered with
            (reflections); RoboCasa renders its own way.
        rollouts: how an episode may start (LIBERO-Plus's :data:`~nowwam.envs.liberoplus.ROLLOUTS`; empty: one way).
        init_state_rule: ``init_state_rule(ranges)`` raises ``ValueError`` naming the ``--init-states``
            ranges it cannot run (LIBERO: past its stored states; RoboCasa: seeds out of range, too many
            episodes), before any index is listed. Default: it takes none (:func:`no_init_states`).
    """

    name: str
    suites: Mapping[str, int]
    default_suites: tuple[str, ...]
    init_states: int
    categories: tuple[tuple[str, str], ...]
    metric: str
    protocols: tuple[str, ...]
    default_protocol: str | None
    task_strings: tuple[str, ...]
    default_task_string: str | None
    list_tasks: Callable[..., tuple[list, list]] = field(repr=False)
    check_selection: Callable[..., None] = field(repr=False)
    render_rule: Callable[[int], int] = field(repr=False)
    env_options_fn: Callable[[Benchmark, EvalChoices], dict[str, Any]] = field(repr=False)
    default_image_size: int = 224
    libero_gripper: bool = True
    render_flags: bool = True
    rollouts: tuple[str, ...] = ()
    init_state_rule: Callable[[Sequence[range]], None] | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if self.metric not in METRICS:
            raise ValueError(f"benchmark {self.name!r}: metric must be one of {METRICS}, got {self.metric!r}")

    @property
    def category_labels(self) -> tuple[str, ...]:
        """The categories' labels as records carry them (``("camera", "robot", ...)``)."""
        return tuple(label for label, _ in self.categories)

    def check_init_states(self, ranges: Sequence[range]) -> None:
        """Refuse ``--init-states`` ranges this benchmark cannot run (its :attr:`init_state_rule`)."""
        if self.init_state_rule is None:
            no_init_states(ranges, self.name)
        else:
            self.init_state_rule(ranges)

    def render_size(self, image_size: int, stated: int | None = None) -> int:
        """The render size: ``stated`` (a policy's ``eval.render_size`` or ``--render-size``), else the rule's."""
        return int(stated) if stated is not None else int(self.render_rule(int(image_size)))

    def protocol(self, stated: str | None = None) -> str | None:
        """The protocol: ``stated`` (checked), else the default; ``None`` for a benchmark with its own."""
        if not self.protocols:
            if stated is not None:
                raise ValueError(f"--protocol applies to LIBERO / LIBERO-Plus only (not {self.name})")
            return None
        protocol = self.default_protocol if stated is None else stated
        if protocol not in self.protocols:
            raise ValueError(f"unknown evaluation protocol {protocol!r} for {self.name}; expected one of "
                             f"{', '.join(self.protocols)}")
        return protocol

    def task_string(self, stated: str | None = None) -> str | None:
        """The instruction mode: ``stated`` (checked), else the default; ``None`` where there is no choice."""
        if not self.task_strings:
            return None
        mode = self.default_task_string if stated is None else stated
        if mode not in self.task_strings:
            raise ValueError(f"unknown instruction mode {mode!r} for {self.name}; expected one of "
                             f"{', '.join(self.task_strings)}")
        return mode

    def env_options(self, choices: EvalChoices) -> dict[str, Any]:
        """The env options of its episodes (what :func:`~nowwam.eval.tasks.make_task_env` gets) under ``choices``."""
        return self.env_options_fn(self, choices)
