"""The RoboCasa GR1 tabletop protocol: 24 tasks x 50 episodes (seeds 0-49), 720 steps.

Task names and ids are the 24 public ID tasks of RoboCasa GR1 Tabletop that the
NowWAM paper evaluates (Sec. 4.1; the task list of the authors' public code,
github.com/xmz111/NowWAM); the gym id of a task is
``gr1_unified/<Task>_GR1ArmsAndWaistFourierHands_Env``.
"""
from __future__ import annotations

from nowwam._hints import did_you_mean

__all__ = ["EPISODES", "MAX_STEPS", "ROBOCASA_TASKS", "ROBOT", "SUITE", "gym_id", "resolve_task"]

ROBOT = "GR1ArmsAndWaistFourierHands"
#: the suite name the evaluation harness files these tasks under
SUITE = "robocasa_gr1"
#: policy steps per episode (20 Hz: 36 s)
MAX_STEPS = 720
#: evaluation episodes per task; episode k resets with seed k
EPISODES = 50

_NOVEL = {
    "Cuttingboard": ("Basket", "Cardboardbox", "Pan", "Pot", "Tieredbasket"),
    "Placemat": ("Basket", "Bowl", "Plate", "Tieredshelf"),
    "Plate": ("Bowl", "Cardboardbox", "Pan", "Plate"),
    "Tray": ("Cardboardbox", "Plate", "Pot", "Tieredbasket", "Tieredshelf"),
}
#: the 24 tasks of the published protocol, in the authors' order
ROBOCASA_TASKS: tuple[str, ...] = (
    "PnPCupToDrawerClose", "PnPCanToDrawerClose", "PnPPotatoToMicrowaveClose", "PnPMilkToMicrowaveClose",
    "PnPBottleToCabinetClose", "PnPWineToCabinetClose",
    *(f"PosttrainPnPNovelFrom{src}To{dst}SplitA" for src, dsts in _NOVEL.items() for dst in dsts),
)
assert len(ROBOCASA_TASKS) == 24


def gym_id(task: str) -> str:
    """The registered gym id of a task.

    Examples:
        >>> gym_id("PnPCupToDrawerClose")
        'gr1_unified/PnPCupToDrawerClose_GR1ArmsAndWaistFourierHands_Env'
    """
    return f"gr1_unified/{resolve_task(task, strict=False)}_{ROBOT}_Env"


def resolve_task(task: str, *, strict: bool = True) -> str:
    """The RoboCasa env name of ``task`` (a name or a ``gr1_unified/...`` id).

    With ``strict=True`` a name must be one of the 24 protocol tasks; ids of
    the form ``gr1_unified/<Name>_GR1ArmsAndWaistFourierHands_Env`` always
    pass (the worker then checks that RoboCasa registers ``<Name>``).

    Examples:
        >>> resolve_task("gr1_unified/PosttrainPnPNovelFromTrayToPotSplitA_GR1ArmsAndWaistFourierHands_Env")
        'PosttrainPnPNovelFromTrayToPotSplitA'
        >>> resolve_task("PnPCupToDrawerClos")
        Traceback (most recent call last):
        ValueError: unknown RoboCasa GR1 task 'PnPCupToDrawerClos'; did you mean 'PnPCupToDrawerClose'? (the 24 protocol tasks are nowwam.envs.robocasa.ROBOCASA_TASKS; any other registered task works as 'gr1_unified/<Name>_GR1ArmsAndWaistFourierHands_Env')
    """
    if not isinstance(task, str) or not task:
        raise ValueError(f"task must be a non-empty string, got {task!r}")
    if task.startswith("gr1_unified/"):
        name = task.removeprefix("gr1_unified/")
        if not name.endswith(f"_{ROBOT}_Env") or name == f"_{ROBOT}_Env":
            raise ValueError(f"RoboCasa id {task!r} must look like 'gr1_unified/<Task>_{ROBOT}_Env'")
        return name.removesuffix(f"_{ROBOT}_Env")
    if strict and task not in ROBOCASA_TASKS:
        raise ValueError(f"unknown RoboCasa GR1 task {task!r}{did_you_mean(task, ROBOCASA_TASKS)} (the 24 protocol "
                         "tasks are nowwam.envs.robocasa.ROBOCASA_TASKS; any other registered task works as "
                         f"'gr1_unified/<Name>_{ROBOT}_Env')")
    return task
