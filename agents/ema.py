"""Exponential moving average of the weights, used at test time (§E.1: decay 0.999).

Built on `torch.optim.swa_utils.AveragedModel`, which keeps the averaged copy as an ordinary
module (`ema.module`: sample from it, `save_pretrained` it) and its state in a plain
state_dict. diffusers' `EMAModel` is not used because it holds shadow tensors outside any
module, so sampling from it means swapping weights in and out of the trained model.

The decay warms up as min(decay, (1 + n) / (10 + n)) after n updates (the schedule of
diffusers' EMAModel without `use_ema_warmup`), so that a short run's average is not dominated
by the random initial weights. Buffers (the action normaliser's statistics) are copied, not
averaged.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.optim.swa_utils import AveragedModel


def ema_decay(decay: float, num_updates: int, warmup: bool = True) -> float:
    """The decay used for the update after `num_updates` earlier ones."""
    return min(decay, (1 + num_updates) / (10 + num_updates)) if warmup else decay


def make_ema(model: nn.Module, decay: float = 0.999, warmup: bool = True) -> AveragedModel:
    """An EMA of `model`; call `ema.update_parameters(model)` after every optimiser step."""
    if not 0 <= decay < 1:
        raise ValueError(f"decay must be in [0, 1), got {decay}")

    @torch.no_grad()
    def update(ema_params, model_params, num_averaged):
        # AveragedModel counts its first call (a plain copy) as one update.
        beta = ema_decay(decay, int(num_averaged) - 1, warmup)
        for averaged, current in zip(ema_params, model_params):
            averaged.lerp_(current, 1 - beta)

    return AveragedModel(model, multi_avg_fn=update, use_buffers=False)


__all__ = ["ema_decay", "make_ema"]
