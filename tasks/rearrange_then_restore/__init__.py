"""RearrangeThenRestore-v1 (VIMA-Bench "visual rearrangement"): `env` is the task (rules,
randomisation, success, the moves left to do), `oracle` how its oracle makes each move."""

from tasks.rearrange_then_restore.env import (  # noqa: F401
    POSITION_TOLERANCE,
    PROMPT_TEMPLATE,
    ROTATE_TEMPLATE,
    STACK_TEMPLATE,
    YAW_TOLERANCE,
    RearrangeThenRestoreEnv,
)
