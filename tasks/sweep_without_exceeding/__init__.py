"""SweepWithoutExceeding-v1 (VIMA-Bench "visual constraints"): `env` is the task (rules,
randomisation, success), `oracle` its stroke planner and oracle, `scene` the fixtures' geometry
both measure against."""

from tasks.sweep_without_exceeding.env import (  # noqa: F401
    LINE_UP_TOLERANCE,
    POSITION_TOLERANCE,
    PROMPT_TEMPLATE,
    PROMPT_TEMPLATE_L3,
    QUANTIFIERS,
    YAW_TOLERANCE,
    SweepWithoutExceeding,
)
