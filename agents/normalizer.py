"""Action normaliser of the low-level model, fitted from data and saved in its checkpoint
(as diffusion_policy's LinearNormalizer is): the statistics are buffers of the state_dict.

A primitive action is (pose0 x, y, yaw, pose1 x, y, yaw). Positions are scaled per dimension,
min-max to [-1, 1] (`minmax`) or to zero mean and unit deviation (`meanstd`); each yaw becomes
(sin, cos), so angles near -pi and +pi are neighbours for the network:

    (x0, y0, yaw0, x1, y1, yaw1) -> (x0', y0', sin yaw0, cos yaw0, x1', y1', sin yaw1, cos yaw1)

`denormalize` inverts it: positions are clamped to the fitted data range (a primitive far off
the workspace is never useful) and yaw = atan2(sin, cos) in (-pi, pi].
"""

from __future__ import annotations

import torch
from torch import nn

from agents.config import NORMALIZER_MODES as MODES


class ActionNormalizer(nn.Module):
    def __init__(self, action_dim: int = 6, angle_dims: tuple[int, ...] = (2, 5), mode: str = "minmax"):
        super().__init__()
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        if len(set(angle_dims)) != len(angle_dims) or not all(0 <= d < action_dim for d in angle_dims):
            raise ValueError(f"angle_dims must be distinct dims of 0..{action_dim - 1}, got {angle_dims}")
        self.mode = mode
        self.action_dim = action_dim
        self.angle_dims = tuple(angle_dims)
        self.linear_dims = tuple(d for d in range(action_dim) if d not in self.angle_dims)
        # Where each action dimension lands in the normalised vector (a yaw takes two slots).
        slot, self._linear_slots, self._sin_slots = 0, [], []
        for d in range(action_dim):
            (self._sin_slots if d in self.angle_dims else self._linear_slots).append(slot)
            slot += 2 if d in self.angle_dims else 1
        self._cos_slots = [s + 1 for s in self._sin_slots]
        n = len(self.linear_dims)
        self.register_buffer("low", torch.zeros(n))
        self.register_buffer("high", torch.ones(n))
        self.register_buffer("shift", torch.zeros(n))
        self.register_buffer("scale", torch.ones(n))
        self.register_buffer("fitted", torch.tensor(False))

    @property
    def normalized_dim(self) -> int:
        return self.action_dim + len(self.angle_dims)

    @torch.no_grad()
    def fit(self, actions: torch.Tensor) -> "ActionNormalizer":
        """Fit the position statistics on actions (N, action_dim). A constant dimension gets
        scale 1, so it normalises to 0 instead of dividing by zero."""
        actions = self._check(actions, self.action_dim)
        x = actions[:, list(self.linear_dims)].double()
        low, high = x.min(0).values, x.max(0).values
        if self.mode == "minmax":
            shift, scale = (high + low) / 2, (high - low) / 2
        else:
            shift, scale = x.mean(0), x.std(0, unbiased=False)
        scale = torch.where(scale > 1e-8, scale, torch.ones_like(scale))
        for name, value in (("low", low), ("high", high), ("shift", shift), ("scale", scale)):
            getattr(self, name).copy_(value.float())
        self.fitted.fill_(True)
        return self

    def normalize(self, actions: torch.Tensor) -> torch.Tensor:
        """(B, action_dim) -> (B, normalized_dim)."""
        actions = self._check(actions, self.action_dim)
        self._require_fitted()
        z = actions.new_empty(actions.shape[0], self.normalized_dim)
        z[:, self._linear_slots] = (actions[:, list(self.linear_dims)] - self.shift) / self.scale
        z[:, self._sin_slots] = torch.sin(actions[:, list(self.angle_dims)])
        z[:, self._cos_slots] = torch.cos(actions[:, list(self.angle_dims)])
        return z

    def denormalize(self, z: torch.Tensor) -> torch.Tensor:
        """(B, normalized_dim) -> (B, action_dim), positions clamped to the data range."""
        z = self._check(z, self.normalized_dim)
        positions = self.positions(z)
        actions = z.new_empty(z.shape[0], self.action_dim)
        actions[:, list(self.linear_dims)] = torch.maximum(torch.minimum(positions, self.high), self.low)
        actions[:, list(self.angle_dims)] = torch.atan2(z[:, self._sin_slots], z[:, self._cos_slots])
        return actions

    @property
    def linear_slots(self) -> list[int]:
        """Where the position dimensions sit in the normalised vector."""
        return list(self._linear_slots)

    def positions(self, z: torch.Tensor) -> torch.Tensor:
        """(B, normalized_dim) -> the position dimensions (B, len(linear_dims)) in world units,
        not clamped (a noisy sample may lie off the data range)."""
        self._require_fitted()
        return z[:, self._linear_slots] * self.scale + self.shift

    def normalize_positions(self, positions: torch.Tensor) -> torch.Tensor:
        """The inverse of `positions`: world positions (B, len(linear_dims)) -> normalised."""
        self._require_fitted()
        return (positions - self.shift) / self.scale

    def _require_fitted(self) -> None:
        if not bool(self.fitted):
            raise RuntimeError("ActionNormalizer is not fitted: call fit(actions) on training actions "
                               "or load a checkpoint")

    @staticmethod
    def _check(x: torch.Tensor, dim: int) -> torch.Tensor:
        if x.ndim != 2 or x.shape[1] != dim:
            raise ValueError(f"expected (B, {dim}), got {tuple(x.shape)}")
        return x.float()

    def extra_repr(self) -> str:
        return f"mode={self.mode}, action_dim={self.action_dim}, angle_dims={self.angle_dims}"


__all__ = ["ActionNormalizer", "MODES"]
