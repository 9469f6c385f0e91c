"""Low-level foundation model p_psi(a | x_{i,t}, g_i) of CoTDiffusion (reference: Algorithm 1,
"Training of Goal-conditioned Foundation Model"; §E.2): the primitive action that takes the
current observation towards the (generated) subgoal image.

The head (`cfg.head`, a name in `agents.heads.HEADS`: `gcbc` or `dp`) builds the encoder
`cfg.encoder` names:

- "top-view-maps" (the CPU presets; `agents.top_view_maps`): a fully convolutional network over
  the top views of observation and subgoal gives pick and place maps; a pixel maps to the table
  through the camera's own geometry;
- "cross-attention" (the `paper` preset; the reference's §E.2) or "conv-keypoints": one fused
  feature vector (`agents.low_level_encoders`).

Actions are primitives (pose0 x, y, yaw, pose1 x, y, yaw). `agents.normalizer.ActionNormalizer`,
fitted on the training actions and saved with the weights, normalises them for the heads that
regress or diffuse the action vector.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from agents.config import LowLevelConfig
from agents.heads import HEADS
from agents.normalizer import ActionNormalizer
from agents.planner import load_checkpoint, save_checkpoint


class LowLevelPolicy(nn.Module):
    """p_psi(a | x_{i,t}, g_i). Fit the normaliser on training actions (`normalizer.fit`) before
    training; it is saved and loaded with the weights."""

    def __init__(self, cfg: LowLevelConfig):
        super().__init__()
        self.cfg = cfg
        self.normalizer = ActionNormalizer(cfg.action_dim, cfg.angle_dims, cfg.normalizer)
        self.head = HEADS.get(cfg.head)(cfg)

    def _check_pair(self, obs_rgb: torch.Tensor, goal_rgb: torch.Tensor):
        if obs_rgb.shape != goal_rgb.shape:
            raise ValueError(f"obs_rgb {tuple(obs_rgb.shape)} and goal_rgb {tuple(goal_rgb.shape)} differ in shape")

    def forward(self, obs_rgb: torch.Tensor, goal_rgb: torch.Tensor, end_effector: torch.Tensor,
                action: torch.Tensor, generator: torch.Generator | None = None):
        """L_psi on a batch of (x_{i,t}, g_i, end effector, expert action a_{i,t}). Returns
        (loss, info)."""
        self._check_pair(obs_rgb, goal_rgb)
        return self.head.loss(obs_rgb, goal_rgb, end_effector, action, self.normalizer, generator=generator)

    @torch.no_grad()
    def act(self, obs_rgb: torch.Tensor, goal_rgb: torch.Tensor, end_effector: torch.Tensor,
            generator: torch.Generator | None = None) -> torch.Tensor:
        """The primitive action (B, action_dim) in world units (positions on the workspace or
        the data range, yaw in [-pi, pi]). `generator` seeds the `dp` head's sampling."""
        self._check_pair(obs_rgb, goal_rgb)
        return self.head.act(obs_rgb, goal_rgb, end_effector, self.normalizer, generator=generator)

    def save_pretrained(self, path: str | Path) -> Path:
        return save_checkpoint(self, path)

    @classmethod
    def from_pretrained(cls, path: str | Path, device: str | torch.device = "cpu") -> "LowLevelPolicy":
        return load_checkpoint(cls, LowLevelConfig, path, device)


__all__ = ["HEADS", "LowLevelConfig", "LowLevelPolicy"]
