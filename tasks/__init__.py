"""The task packs: importing this package registers every task with ManiSkill / gymnasium."""

from __future__ import annotations

import importlib

import cotd_maniskill.tabletop_env  # noqa: F401  (registers the base world)
from tasks.base import LongHorizonTask

# One module per task; add a new task's module here and the test sweep picks it up (a task that
# keeps actors in attributes names them in its SCENE_ATTRIBUTES, see TabletopEnv._clear).
TASK_MODULES = ("rearrange_then_restore", "pick_in_order_then_restore", "sweep_without_exceeding",
                "desk_instruction_chain")

TASKS: dict[str, type[LongHorizonTask]] = {}
for _module in TASK_MODULES:
    for _obj in vars(importlib.import_module(f"tasks.{_module}")).values():
        if isinstance(_obj, type) and issubclass(_obj, LongHorizonTask) and _obj.TASK_ID:
            TASKS[_obj.TASK_ID] = _obj


#: Short names (VIMA-Bench's task suites) accepted wherever a task id is.
TASK_ALIASES = {
    "rearrange": "RearrangeThenRestore-v1",
    "reasoning": "PickInOrderThenRestore-v1",
    "constraints": "SweepWithoutExceeding-v1",
    "chains": "DeskInstructionChain-v1",
}


def check_task_id(task_id: str) -> str:
    """The task id for an id or a short alias; unknown names list the valid ones."""
    task_id = TASK_ALIASES.get(task_id, task_id)
    if task_id not in TASKS:
        raise ValueError(f"unknown task {task_id!r}; valid tasks: {sorted(TASKS)} "
                         f"(or the aliases {sorted(TASK_ALIASES)})")
    return task_id
