"""The `top` camera's geometry without the simulator: its field of view, and the map between a
top-view pixel and a point of the table.

The camera looks straight down from `TOP_CAMERA_HEIGHT` above the workspace centre with image up
= +x (so image left = +y), and its field of view fits the workspace plus a `TOP_VIEW_MARGIN` into
the image. On the table plane the pinhole is exactly a scaled, flipped copy of the table:

    x = cx + (H / 2 - (row + 0.5)) * m        y = cy + (W / 2 - (col + 0.5)) * m

with m = `top_metres_per_pixel` and (row, col) = (0, 0) the centre of the top-left pixel at
(0.5, 0.5) in continuous pixel coordinates, i.e. integer (row, col) name pixel centres. Points
above the table (an object's top face 3 cm up) appear 1.5 % farther from the image centre; the
low-level heads use the map at the table plane, where picks and places are demonstrated.

Both `table_to_pixel` and `pixel_to_table` take numpy arrays or torch tensors (..., 2).
"""

from __future__ import annotations

import numpy as np

from cotd_maniskill.workspace import WORKSPACE, Workspace

#: The `top` camera looks straight down from this height (m) above the workspace centre.
TOP_CAMERA_HEIGHT = 2.0
#: Table (m) shown around the workspace on each side of the top view's larger extent.
TOP_VIEW_MARGIN = 0.04


def top_view_half_extent(height: int, width: int, workspace: Workspace = WORKSPACE) -> float:
    """Half the table length (m) that the top view's `height` pixels cover at the table plane."""
    return 0.5 * max(workspace.size[0] * width / height, workspace.size[1]) + TOP_VIEW_MARGIN


def top_camera_fov(height: int, width: int, workspace: Workspace = WORKSPACE) -> float:
    """The `top` camera's vertical field of view (radians) for `height` x `width` px images: the
    workspace plus a 4 cm margin fills the image."""
    return float(2 * np.arctan(top_view_half_extent(height, width, workspace) / TOP_CAMERA_HEIGHT))


def top_metres_per_pixel(height: int, width: int | None = None, workspace: Workspace = WORKSPACE,
                         z: float = 0.0) -> float:
    """Metres per pixel of the `top` camera's image on the horizontal plane at height `z` (the
    table top by default): the pinhole's extent there, 2 (TOP_CAMERA_HEIGHT - z) tan(fovy / 2),
    over `height` pixels (pixels are square). An object's top face 3 cm up is 1.5 % larger."""
    width = height if width is None else width
    fov = top_camera_fov(height, width, workspace)
    return float(2 * (TOP_CAMERA_HEIGHT - z) * np.tan(fov / 2) / height)


def table_to_pixel(xy, height: int, width: int | None = None, workspace: Workspace = WORKSPACE):
    """Table points (..., 2) = (x, y) metres -> continuous (row, col) of the top view, integer
    values at pixel centres."""
    width = height if width is None else width
    m = top_metres_per_pixel(height, width, workspace)
    cx, cy = (float(c) for c in workspace.center)
    row = height / 2 - 0.5 - (xy[..., 0] - cx) / m
    col = width / 2 - 0.5 - (xy[..., 1] - cy) / m
    return _stack(xy, row, col)


def pixel_to_table(rc, height: int, width: int | None = None, workspace: Workspace = WORKSPACE):
    """Continuous top-view (row, col) (..., 2) -> table points (x, y) metres; the inverse of
    `table_to_pixel`."""
    width = height if width is None else width
    m = top_metres_per_pixel(height, width, workspace)
    cx, cy = (float(c) for c in workspace.center)
    x = cx + (height / 2 - 0.5 - rc[..., 0]) * m
    y = cy + (width / 2 - 0.5 - rc[..., 1]) * m
    return _stack(rc, x, y)


def workspace_pixel_mask(height: int, width: int | None = None, workspace: Workspace = WORKSPACE) -> np.ndarray:
    """(height, width) bool: the pixels whose centre lies on the workspace."""
    width = height if width is None else width
    rows, cols = np.meshgrid(np.arange(height, dtype=np.float64), np.arange(width, dtype=np.float64), indexing="ij")
    xy = pixel_to_table(np.stack([rows, cols], axis=-1), height, width, workspace)
    return ((xy[..., 0] >= workspace.x_min) & (xy[..., 0] <= workspace.x_max)
            & (xy[..., 1] >= workspace.y_min) & (xy[..., 1] <= workspace.y_max))


def _stack(like, a, b):
    if isinstance(like, np.ndarray):
        return np.stack([a, b], axis=-1)
    import torch  # only torch inputs get here

    return torch.stack([a, b], dim=-1)
