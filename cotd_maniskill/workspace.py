"""The tabletop workspace: a rectangle on the table, in the world frame (metres).

The Panda base stands at (-0.615, 0, 0), the table top is z = 0. Every point of the
workspace is reachable top-down by the planner at every yaw, from the table surface up to
the transit height: `python -m cotd_maniskill.bench reach` measures this and
`tests/test_env.py` checks the corners.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Workspace:
    x_min: float
    x_max: float
    y_min: float
    y_max: float

    @property
    def center(self) -> np.ndarray:
        return np.array([(self.x_min + self.x_max) / 2, (self.y_min + self.y_max) / 2])

    @property
    def size(self) -> np.ndarray:
        return np.array([self.x_max - self.x_min, self.y_max - self.y_min])

    @property
    def low(self) -> np.ndarray:
        return np.array([self.x_min, self.y_min])

    @property
    def high(self) -> np.ndarray:
        return np.array([self.x_max, self.y_max])

    def contains(self, xy, margin: float = 0.0) -> bool:
        x, y = float(xy[0]), float(xy[1])
        return (
            self.x_min + margin <= x <= self.x_max - margin
            and self.y_min + margin <= y <= self.y_max - margin
        )


ROBOT_BASE_XY = np.array([-0.615, 0.0])
WORKSPACE = Workspace(x_min=-0.30, x_max=0.10, y_min=-0.30, y_max=0.30)
# Height (table frame) at which the gripper moves between primitives' end points.
TRANSIT_HEIGHT = 0.14
