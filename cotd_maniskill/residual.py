"""Which pixels changed between two frames: the one rule behind the dataset's residual masks,
the alignment stage's mask targets and the planner's change-weighted loss.

A pixel changed where some colour channel moved by more than `RESIDUAL_THRESHOLD` levels of
0..255 or, when segmentations are given, where its segmentation id changed. numpy and torch
only, so that `agents/` can use it without loading the simulator.
"""

from __future__ import annotations

import numpy as np
import torch

#: An rgb change (max over channels, 0..255) larger than this counts as a residual. Rendering
#: the same scene twice differs by at most 1-2 levels; a moved object by far more.
RESIDUAL_THRESHOLD = 8


def rgb_changed(rgb_a, rgb_b, threshold: int = RESIDUAL_THRESHOLD, levels_per_unit: float | None = None):
    """Where some colour channel (axis -3) of b differs from a by more than `threshold` levels:
    rgb (..., 3, H, W) -> bool (..., H, W), numpy or torch (the result is of the same kind).
    Integer images are in levels already; float images give how many levels one of their units
    is (`levels_per_unit`: 127.5 for [-1, 1]), and their difference is rounded to whole levels so
    that images made from uint8 ones give exactly the uint8 answer."""
    torch_input = isinstance(rgb_a, torch.Tensor)
    floating = rgb_a.is_floating_point() if torch_input else np.issubdtype(np.asarray(rgb_a).dtype, np.floating)
    if floating and levels_per_unit is None:
        raise ValueError("float images need levels_per_unit (how many of 0..255's levels one unit is)")
    if torch_input:
        if floating:
            diff = ((rgb_a - rgb_b).abs() * levels_per_unit).round()
        else:
            diff = (rgb_a.to(torch.int16) - rgb_b.to(torch.int16)).abs()
        return diff.amax(dim=-3) > threshold
    if floating:
        diff = np.round(np.abs(np.asarray(rgb_a) - np.asarray(rgb_b)) * levels_per_unit)
    else:
        diff = np.abs(np.asarray(rgb_a, dtype=np.int16) - np.asarray(rgb_b, dtype=np.int16))
    return diff.max(axis=-3) > threshold


def residual_mask(rgb_a, rgb_b, seg_a, seg_b, threshold: int = RESIDUAL_THRESHOLD):
    """Where frame b differs from frame a: the segmentation changed, or some rgb channel moved
    by more than `threshold` (`rgb_changed`). rgb (..., 3, H, W) uint8, segmentation (..., H, W);
    numpy or torch (the result is of the same kind), bool (..., H, W)."""
    changed = rgb_changed(rgb_a, rgb_b, threshold)
    if isinstance(changed, torch.Tensor):
        return changed | (seg_a != seg_b)
    return changed | (np.asarray(seg_a) != np.asarray(seg_b))
