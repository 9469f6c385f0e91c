"""`cotd_maniskill.residual`: the one changed-pixel rule, the same on numpy, torch and the models'
[-1, 1] range, and the rule the planner's change weights use."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from agents.config import DataConfig, PlannerConfig
from agents.planner import VisualPlanner, images_to_model
from cotd_maniskill.residual import RESIDUAL_THRESHOLD, residual_mask, rgb_changed


def frames():
    """Two 1-view 4x4 frames: one channel moved by exactly the threshold at (1, 1) (unchanged),
    by one level more at (2, 2) and (3, 0) (changed, up and down), the rest equal."""
    a = torch.full((1, 3, 4, 4), 100, dtype=torch.uint8)
    b = a.clone()
    b[0, 0, 1, 1] += RESIDUAL_THRESHOLD
    b[0, 1, 2, 2] += RESIDUAL_THRESHOLD + 1
    b[0, 2, 3, 0] -= RESIDUAL_THRESHOLD + 1
    return a, b


def test_rgb_change_counts_above_the_threshold_in_every_representation():
    a, b = frames()
    expected = [[0, 2, 2], [0, 3, 0]]
    assert rgb_changed(a, b).nonzero().tolist() == expected
    assert np.argwhere(rgb_changed(a.numpy(), b.numpy())).tolist() == expected
    in_model_range = a.float() / 127.5 - 1, b.float() / 127.5 - 1
    assert rgb_changed(*in_model_range, levels_per_unit=127.5).nonzero().tolist() == expected
    assert np.argwhere(rgb_changed(*(x.numpy() for x in in_model_range), levels_per_unit=127.5)).tolist() == expected
    with pytest.raises(ValueError, match="levels_per_unit"):
        rgb_changed(*in_model_range)


def test_residual_mask_adds_the_segmentation_change():
    a, b = frames()
    seg_a = torch.zeros(1, 4, 4, dtype=torch.int64)
    seg_b = seg_a.clone()
    seg_b[0, 0, 3] = 5
    assert residual_mask(a, b, seg_a, seg_b).nonzero().tolist() == [[0, 0, 3], [0, 2, 2], [0, 3, 0]]
    same = residual_mask(a.numpy(), a.numpy(), seg_a.numpy(), seg_a.numpy())
    assert isinstance(same, np.ndarray) and not same.any()


def test_planner_change_weights_follow_the_rule():
    """Both views of a (1, 2, 3, 16, 16) pair: the weights are 1 + w exactly where `rgb_changed`
    says the uint8 images changed, in all three colours of that view."""
    gen = torch.Generator().manual_seed(0)
    x_prev = torch.randint(0, 256, (1, 2, 3, 16, 16), dtype=torch.uint8, generator=gen)
    step = torch.randint(-2 * RESIDUAL_THRESHOLD, 2 * RESIDUAL_THRESHOLD + 1, x_prev.shape, generator=gen)
    x_next = (x_prev.to(torch.int16) + step).clamp(0, 255).to(torch.uint8)
    cfg = PlannerConfig.from_preset("cpu-tiny", image_size=16, change_weight=9.0)
    weights = VisualPlanner(cfg).change_weights(images_to_model(x_next), images_to_model(x_prev))
    changed = rgb_changed(x_next, x_prev)                      # (1, 2, 16, 16)
    assert 0 < changed.float().mean() < 1
    expected = (1 + 9.0 * changed.float())[:, :, None].expand(1, 2, 3, 16, 16).reshape(1, 6, 16, 16)
    assert torch.equal(weights, expected)


def test_data_config_default_is_the_rule():
    """`DataConfig.residual_threshold` states the rule's threshold as a literal (`agents.config`
    loads without torch); it must stay the rule's."""
    assert DataConfig().residual_threshold == RESIDUAL_THRESHOLD
