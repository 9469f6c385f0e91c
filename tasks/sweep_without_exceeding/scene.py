"""The fixtures of SweepWithoutExceeding-v1 (from the asset library) and where an episode puts
them: what the task's rules and its stroke planner both measure against.

Rectangle frame: origin at the rectangle's centre, +x towards its closed back side; the
rectangle always stands at yaw 0 with its open side towards the robot, so this frame is the world
frame shifted.
"""

from __future__ import annotations

import numpy as np

from cotd_maniskill.assets.shapes import SWEEP_ASSETS
from tasks.geometry import Box, square_box, square_extent

BLOCK = SWEEP_ASSETS["small_block"]
RECTANGLE = SWEEP_ASSETS["three_sided_rectangle"]
LINE = SWEEP_ASSETS["constraint_line"]

BLOCK_HALF = float(BLOCK.footprint[0])  # 0.0125: half side of the cube
BARS = []  # (centre (2,), half extents (2,)) of the rectangle's bars, rectangle frame
for _part in RECTANGLE.part_arrays():
    _lo, _hi = _part[:, :2].min(0), _part[:, :2].max(0)
    BARS.append(((_lo + _hi) / 2, (_hi - _lo) / 2))
X_OPEN = float(min(c[0] - h[0] for c, h in BARS))  # -0.060: open side
X_BACK_OUTER = float(max(c[0] + h[0] for c, h in BARS))  # 0.060
Y_OUTER = float(RECTANGLE.footprint[1])  # 0.075
X_BACK_INNER, Y_INNER = (float(v) for v in RECTANGLE.inner_half_extents)  # 0.052, 0.067
LINE_HALF = float(LINE.footprint[0])  # 0.003: half the line's width
#: The zone's depth with the line against the back bar.
ZONE_DEPTH_MAX = X_BACK_INNER - 2 * LINE_HALF - X_OPEN  # 0.106


def block_extent(rel_yaw: float) -> float:
    """Half extent of a block along a direction at `rel_yaw` from its axes."""
    return square_extent(rel_yaw, BLOCK_HALF)


def block_box(xy, yaw: float) -> Box:
    """A block's footprint at (xy, yaw)."""
    return square_box(xy, yaw, BLOCK_HALF)


class Layout:
    """The fixtures of an episode: the rectangle's centre (yaw 0) and the line's position."""

    def __init__(self, center, line_x: float):
        self.center = np.asarray(center, float)
        self.line_x = float(line_x)
        self.line_near = self.line_x - LINE_HALF
        self.bars = [Box(self.center + c, np.array([1.0, 0.0]), tuple(h)) for c, h in BARS]

    def local(self, xy) -> np.ndarray:
        return np.asarray(xy, float) - self.center

    def world(self, xy) -> np.ndarray:
        return np.asarray(xy, float) + self.center

    @property
    def zone_depth(self) -> float:
        return self.line_near - X_OPEN
