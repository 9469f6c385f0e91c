"""tasks.geometry: the 2-D helpers the task packs and their oracles share."""

from __future__ import annotations

import numpy as np

from cotd_maniskill.assets.shapes import SHAPES
from tasks.geometry import (
    boxes_overlap,
    grasps_to_world,
    perpendicular,
    rotation_matrix,
    segment_box,
    square_box,
    square_extent,
    unit_vector,
    wrap_angle,
    yaw_error,
)


def test_rotation_matrix_unit_vector_and_perpendicular_agree():
    for yaw in np.linspace(-4, 4, 17):
        np.testing.assert_allclose(rotation_matrix(yaw) @ [1.0, 0.0], unit_vector(yaw), atol=1e-15)
        np.testing.assert_allclose(rotation_matrix(yaw) @ [0.0, 1.0], perpendicular(unit_vector(yaw)), atol=1e-15)
    assert -np.pi <= wrap_angle(7.0) < np.pi and abs(wrap_angle(2 * np.pi + 0.5) - 0.5) < 1e-12


def test_grasps_to_world_matches_the_shapes_own_and_keeps_extra_fields():
    rng = np.random.default_rng(0)
    for name, spec in SHAPES.items():
        x, y, yaw = *rng.uniform(-0.2, 0.2, 2), rng.uniform(-3, 3)
        assert grasps_to_world(spec.grasps, (x, y), yaw) == spec.world_grasps(x, y, yaw), name
    (g,) = grasps_to_world([(0.01, 0.0, 0.0, "quality")], (0.1, 0.2), np.pi / 2)
    np.testing.assert_allclose(g[:3], (0.1, 0.21, np.pi / 2), atol=1e-12)
    assert g[3] == "quality"


def test_yaw_error_respects_symmetry():
    assert yaw_error(0.1, 0.0, 0) == 0.0
    assert abs(yaw_error(np.pi / 2 + 0.1, 0.0, 4) - 0.1) < 1e-12
    assert abs(yaw_error(-0.2, 0.1, 1) - 0.3) < 1e-12


def test_boxes_overlap():
    a = square_box((0.0, 0.0), 0.0, 0.01)
    assert boxes_overlap(a, square_box((0.019, 0.0), 0.0, 0.01))
    assert not boxes_overlap(a, square_box((0.021, 0.0), 0.0, 0.01))
    # a square turned by 45 degrees reaches sqrt(2) times as far along the axes
    assert abs(square_extent(np.pi / 4, 0.01) - 0.01 * np.sqrt(2)) < 1e-12
    assert boxes_overlap(a, square_box((0.0239, 0.0), np.pi / 4, 0.01))
    assert not boxes_overlap(a, square_box((0.0243, 0.0), np.pi / 4, 0.01))
    corridor = segment_box((0.0, 0.05), (0.1, 0.05), 0.01)
    assert not boxes_overlap(a, corridor) and boxes_overlap(a.grown(0.031), corridor)
