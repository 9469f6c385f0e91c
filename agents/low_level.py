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
from agents.top_view_maps import TopViewGrid, random_object_colours, random_stacks, random_turns_in_place
from cotd_maniskill.residual import rgb_changed


#: A top view with fewer changed pixels than this (the dataset's changed-pixel rule) is unchanged:
#: the primitive between the two moved nothing.
MOVED_MIN_PIXELS = 4


def top_view_changed(before: torch.Tensor, after: torch.Tensor, top_view_index: int) -> bool:
    """Whether the top view of two observations (..., V, 3, H, W) uint8 differs in at least
    `MOVED_MIN_PIXELS` pixels."""
    v = top_view_index
    return int(rgb_changed(before[..., v, :, :, :], after[..., v, :, :, :]).sum()) >= MOVED_MIN_PIXELS


class FailedPicks:
    """The picks that failed on the scene as it is, for a closed loop to retry elsewhere: a
    primitive after which the top view did not change (nothing at the pick, unreachable, a missed
    grasp) is added when the next observation arrives; any change of the scene clears the list.
    The same rule as the policies' "reached" count (`top_view_changed`).

        failed = FailedPicks(top_view_index=1)
        failed.observe(rgb)                                    # before each action
        action = low_level.act(rgb[None], goal[None], ee, failed_picks=failed.tensor())
        failed.acted(rgb, action[0])
    """

    def __init__(self, top_view_index: int):
        self.top_view_index = top_view_index
        self.reset()

    def reset(self):
        self.picks: list[torch.Tensor] = []
        self._last: tuple[torch.Tensor, torch.Tensor] | None = None

    def observe(self, rgb: torch.Tensor) -> None:
        """The observation (V, 3, H, W) uint8 the next action is for: the last action's pick is
        a failed one if it left this scene unchanged."""
        if self._last is not None:
            before, pick = self._last
            if top_view_changed(before, rgb, self.top_view_index):
                self.picks = []
            else:
                self.picks.append(pick)
        self._last = None

    def acted(self, rgb: torch.Tensor, action: torch.Tensor) -> None:
        """The action (6,) taken on the observation `rgb`."""
        self._last = (rgb, torch.as_tensor(action)[:2].detach().float().cpu())

    def tensor(self, device: str | torch.device = "cpu") -> torch.Tensor | None:
        """(1, K, 2) table x, y of the failed picks, or None where there are none."""
        return torch.stack(self.picks)[None].to(device) if self.picks else None


class LowLevelPolicy(nn.Module):
    """p_psi(a | x_{i,t}, g_i). Fit the normaliser on training actions (`normalizer.fit`) before
    training; it is saved and loaded with the weights."""

    def __init__(self, cfg: LowLevelConfig):
        super().__init__()
        self.cfg = cfg
        self.normalizer = ActionNormalizer(cfg.action_dim, cfg.angle_dims, cfg.normalizer)
        self.head = HEADS.get(cfg.head)(cfg)
        self.image_grid = TopViewGrid(cfg)  # the top view's pixels (the segmentation augmentations')

    def _check_pair(self, obs_rgb: torch.Tensor, goal_rgb: torch.Tensor):
        if obs_rgb.shape != goal_rgb.shape:
            raise ValueError(f"obs_rgb {tuple(obs_rgb.shape)} and goal_rgb {tuple(goal_rgb.shape)} differ in shape")

    def forward(self, obs_rgb: torch.Tensor, goal_rgb: torch.Tensor, end_effector: torch.Tensor,
                action: torch.Tensor, generator: torch.Generator | None = None,
                obs_seg: torch.Tensor | None = None, goal_seg: torch.Tensor | None = None, object_ids=None):
        """L_psi on a batch of (x_{i,t}, g_i, end effector, expert action a_{i,t}). Returns
        (loss, info). `obs_seg` / `goal_seg` (B, V, H, W) and `object_ids` (one list per sample)
        are the segmentation `cfg.object_colour_augment` recolours the objects by."""
        self._check_pair(obs_rgb, goal_rgb)
        cfg = self.cfg
        if self.training and (cfg.object_colour_augment > 0 or cfg.stack_augment > 0 or cfg.turn_in_place_augment > 0):
            if obs_seg is None or goal_seg is None or object_ids is None:
                raise ValueError("low_level.object_colour_augment, stack_augment and turn_in_place_augment need the "
                                 "segmentation of both images and the object ids (the KeyframeDataset's seg_prev, "
                                 "seg_cur and objects)")
            if cfg.object_colour_augment > 0:
                obs_rgb, goal_rgb = random_object_colours(obs_rgb, goal_rgb, obs_seg, goal_seg, object_ids,
                                                          cfg.object_colour_augment, generator)
            if cfg.stack_augment > 0:
                obs_rgb, goal_rgb = random_stacks(obs_rgb, goal_rgb, obs_seg, goal_seg, object_ids, end_effector,
                                                  cfg.stack_augment, cfg.top_view_index, generator)
            if cfg.turn_in_place_augment > 0:
                obs_rgb, goal_rgb, action = random_turns_in_place(
                    obs_rgb, goal_rgb, obs_seg, goal_seg, object_ids, action, end_effector, cfg.turn_in_place_augment,
                    self.image_grid, cfg.top_view_index, generator=generator)
        return self.head.loss(obs_rgb, goal_rgb, end_effector, action, self.normalizer, generator=generator)

    @torch.no_grad()
    def act(self, obs_rgb: torch.Tensor, goal_rgb: torch.Tensor, end_effector: torch.Tensor,
            generator: torch.Generator | None = None, failed_picks: torch.Tensor | None = None) -> torch.Tensor:
        """The primitive action (B, action_dim) in world units (positions on the workspace or
        the data range, yaw in [-pi, pi]). `generator` seeds the `dp` head's sampling.
        `failed_picks` (B, K, 2) table x, y (NaN rows: none; `FailedPicks.tensor`): picks that
        failed on this scene, which the heads on the top-view maps do not propose again (within
        `cfg.failed_pick_radius_m`); the vector heads have no next-best action and ignore them."""
        self._check_pair(obs_rgb, goal_rgb)
        return self.head.act(obs_rgb, goal_rgb, end_effector, self.normalizer, generator=generator,
                             failed_picks=failed_picks)

    def save_pretrained(self, path: str | Path) -> Path:
        return save_checkpoint(self, path)

    @classmethod
    def from_pretrained(cls, path: str | Path, device: str | torch.device = "cpu") -> "LowLevelPolicy":
        return load_checkpoint(cls, LowLevelConfig, path, device)


__all__ = ["HEADS", "FailedPicks", "LowLevelConfig", "LowLevelPolicy", "top_view_changed"]
