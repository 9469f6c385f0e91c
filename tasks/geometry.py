"""2-D geometry shared by the task packs and their oracles (table plane, metres and radians)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cotd_maniskill.primitives import wrap_angle  # noqa: F401  (one definition, the primitives')


def yaw_error(a: float, b: float, symmetry: int) -> float:
    """|a - b| modulo the shape's n-fold yaw symmetry (0 = any yaw is the same)."""
    if symmetry == 0:
        return 0.0
    period = 2 * np.pi / symmetry
    d = (a - b) % period
    return float(min(d, period - d))


def unit_vector(angle: float) -> np.ndarray:
    """The unit vector at `angle` from +x."""
    return np.array([np.cos(angle), np.sin(angle)])


def perpendicular(u: np.ndarray) -> np.ndarray:
    """`u` turned by +90 degrees (its left normal)."""
    return np.array([-u[1], u[0]])


def rotation_matrix(yaw: float) -> np.ndarray:
    """The 2x2 matrix that turns a vector by `yaw` (object frame -> world for an object at yaw)."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s], [s, c]])


def grasps_to_world(grasps, xy, yaw: float) -> list[tuple]:
    """Grasps (x, y, closing angle, *rest) in the frame of an object at (xy, yaw), as world
    (x, y, closing yaw wrapped to [-pi, pi), *rest)."""
    c, s = np.cos(yaw), np.sin(yaw)
    return [(float(xy[0] + c * gx - s * gy), float(xy[1] + s * gx + c * gy), wrap_angle(ga + yaw), *rest)
            for gx, gy, ga, *rest in grasps]


@dataclass(frozen=True)
class Box:
    """An oriented rectangle: centre, unit first axis, half extents along (axis, its normal)."""

    c: np.ndarray
    u: np.ndarray
    h: tuple[float, float]

    def grown(self, m: float) -> "Box":
        return Box(self.c, self.u, (self.h[0] + m, self.h[1] + m))


def boxes_overlap(a: Box, b: Box) -> bool:
    """Separating-axis test of two oriented rectangles (plain floats: called very often)."""
    aux, auy = float(a.u[0]), float(a.u[1])
    bux, buy = float(b.u[0]), float(b.u[1])
    dx, dy = float(b.c[0] - a.c[0]), float(b.c[1] - a.c[1])
    ah0, ah1, bh0, bh1 = a.h[0], a.h[1], b.h[0], b.h[1]
    cuu = abs(aux * bux + auy * buy)  # |a.u . b.u| = |a.v . b.v|
    cuv = abs(aux * -buy + auy * bux)  # |a.u . b.v| = |a.v . b.u|
    # axes a.u, a.v
    if abs(dx * aux + dy * auy) > ah0 + bh0 * cuu + bh1 * cuv:
        return False
    if abs(-dx * auy + dy * aux) > ah1 + bh0 * cuv + bh1 * cuu:
        return False
    # axes b.u, b.v
    if abs(dx * bux + dy * buy) > bh0 + ah0 * cuu + ah1 * cuv:
        return False
    if abs(-dx * buy + dy * bux) > bh1 + ah0 * cuv + ah1 * cuu:
        return False
    return True


def square_box(xy, yaw: float, half: float) -> Box:
    """A square of half side `half` at (xy, yaw)."""
    return Box(np.asarray(xy, float), unit_vector(yaw), (half, half))


def segment_box(p0, p1, half_width: float) -> Box:
    """The rectangle swept by a segment of `half_width` moved from p0 to p1 (p0 != p1)."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    d = p1 - p0
    length = float(np.linalg.norm(d))
    return Box((p0 + p1) / 2, d / length, (length / 2, half_width))


def square_extent(rel_yaw: float, half: float) -> float:
    """Half extent of a square of half side `half` along a direction at `rel_yaw` from its axes."""
    return half * (abs(np.cos(rel_yaw)) + abs(np.sin(rel_yaw)))
