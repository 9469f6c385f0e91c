"""cotd_maniskill: the VIMA-style tabletop world for ManiSkill3 (envs register on import)."""

from cotd_maniskill import tabletop_env  # noqa: F401  (registers CotdTabletop-v1)
from cotd_maniskill.workspace import WORKSPACE  # noqa: F401
