"""PickInOrderThenRestore-v1 (VIMA-Bench "visual reasoning"): `env` is the task (rules,
randomisation, success), `oracle` its oracle and the grasp / placement geometry it plans with."""

from tasks.pick_in_order_then_restore.env import (  # noqa: F401
    POSITION_TOLERANCE,
    YAW_TOLERANCE,
    PickInOrderThenRestoreEnv,
    prompt_template,
)
