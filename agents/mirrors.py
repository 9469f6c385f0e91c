"""The top view's four mirror images, for reading a map head's outputs averaged over them
(`LowLevelConfig.test_flips`): the mirrors `agents.top_view_maps.random_flips` trains on. The top
view is centred on the workspace, so each is the same scene mirrored about the workspace's axes."""

from __future__ import annotations

import torch

MIRRORS = ((), (-1,), (-2,), (-2, -1))  # the image as it is, its columns, its rows, both flipped


def mirrored(x: torch.Tensor, dims: tuple[int, ...]) -> torch.Tensor:
    """`x` (..., H, W) flipped along `dims` (its own inverse)."""
    return x.flip(dims) if dims else x


def mirrored_pixels(rc: torch.Tensor, dims: tuple[int, ...], size: int) -> torch.Tensor:
    """Continuous (row, col) pixels (B, 2) of a `size` px image -> the same points in it flipped
    along `dims` (-2: rows, -1: columns, which index rc's last axis the same way): pixel centres
    are the integers, so r -> size - 1 - r."""
    rc = rc.clone()
    for dim in dims:
        rc[:, dim] = size - 1 - rc[:, dim]
    return rc
