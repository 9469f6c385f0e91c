"""`gcbc`: goal-conditioned behaviour cloning, deterministic.

- On a feature vector (`cfg.encoder` "cross-attention" or "conv-keypoints"): an MLP regressing
  the normalised action (MSE; the reference's §E.2, 5 layers).
- On the top-view maps (`cfg.encoder` "top-view-maps", `agents.top_view_maps`): pick / push-start
  and place / push-end pixels by cross-entropy over the maps, the yaws as bins read from the
  features at those pixels: the grasp yaw over [0, pi) (a parallel gripper grasps the same turned
  by pi, and the primitive tries other grasp yaws itself), the object's turn yaw1 - yaw0 over
  the full circle, classified from the features at both pixels (`cfg.turn` "bins") or by
  matching the observation's crop at the pick, turned by each bin's angle, with the subgoal's
  crop at the place ("rotated-crops", `agents.rotated_crops`). Acting: the refined argmax of
  each map, the argmax bin of each yaw (the rotated-crops turn refined between bins).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from agents.config import LowLevelConfig
from agents.heads import HEADS
from agents.low_level_encoders import VectorFeature, mlp
from agents.normalizer import ActionNormalizer
from agents.rotated_crops import RotatedCropTurn, crop_pixels, refined_bin
from agents.top_view_maps import MapOutput, TopViewMaps, refined_argmax, sample_features



def wrap_angle(a: torch.Tensor) -> torch.Tensor:
    """Angles to [-pi, pi)."""
    return torch.remainder(a + math.pi, 2 * math.pi) - math.pi


class YawBins:
    """`bins` equal bins around a circle of `period` (2 pi, or pi for a grasp), bin i centred on
    i * period / bins, so that no turn and quarter turns fall on a centre: the index of an angle,
    the angle of a bin (in [-period / 2, period / 2))."""

    def __init__(self, bins: int, period: float):
        self.bins, self.period = bins, period

    def index(self, angle: torch.Tensor) -> torch.Tensor:
        return torch.round(angle / (self.period / self.bins)).long().remainder(self.bins)

    def angle(self, index: torch.Tensor) -> torch.Tensor:
        a = index.to(torch.float32) * (self.period / self.bins)
        return torch.remainder(a + self.period / 2, self.period) - self.period / 2


class VectorGCBC(nn.Module):
    """An MLP on the fused feature regressing the normalised action."""

    def __init__(self, cfg: LowLevelConfig):
        super().__init__()
        self.feature = VectorFeature(cfg)
        out_dim = cfg.action_dim + len(cfg.angle_dims)
        self.mlp = mlp([cfg.dim] + [cfg.mlp_hidden] * (cfg.mlp_layers - 1) + [out_dim])

    def loss(self, obs_rgb, goal_rgb, end_effector, action, normalizer: ActionNormalizer, generator=None):
        loss = F.mse_loss(self.mlp(self.feature(obs_rgb, goal_rgb, end_effector)), normalizer.normalize(action))
        return loss, {"loss": loss.item()}

    def act(self, obs_rgb, goal_rgb, end_effector, normalizer: ActionNormalizer, generator=None):
        return normalizer.denormalize(self.mlp(self.feature(obs_rgb, goal_rgb, end_effector)))


class MapGCBC(nn.Module):
    """Pick and place maps over the top view and yaw bins at the chosen pixels. `maps`: the map
    network (default the Goal-Stack `TopViewMaps`; a `ConditionedTopViewMaps` takes a vector
    where the others take the subgoal image)."""

    def __init__(self, cfg: LowLevelConfig, maps: TopViewMaps | None = None):
        super().__init__()
        self.cfg = cfg
        self.maps = TopViewMaps(cfg) if maps is None else maps
        c = self.maps.channels
        self.grasp_bins = YawBins(cfg.yaw_bins, math.pi)
        self.turn_bins = YawBins(cfg.yaw_bins, 2 * math.pi)
        self.grasp_yaw = mlp([c, cfg.mlp_hidden, cfg.yaw_bins])
        if cfg.turn == "rotated-crops":
            if not self.maps.goal_is_image:
                raise ValueError("low_level.turn='rotated-crops' matches crops of the subgoal image; these maps "
                                 "are conditioned on a vector: use turn='bins'")
            angles = self.turn_bins.angle(torch.arange(cfg.yaw_bins))
            # crops are cut from the top view as rendered, which may be finer than the maps
            self.turn_yaw = RotatedCropTurn(angles, crop_pixels(cfg.turn_crop_m, self.maps.image_grid.metres_per_pixel()))
        else:
            self.turn_yaw = mlp([2 * c, cfg.mlp_hidden, cfg.yaw_bins])

    def _yaw_logits(self, out: MapOutput, pick_rc, place_rc, goal_turn=None):
        at = sample_features(out.features, self.maps.grid, torch.stack([pick_rc, place_rc], dim=1))  # (B, 2, C)
        if self.cfg.turn == "rotated-crops":
            pick_px, place_px = self.maps.image_pixels(pick_rc), self.maps.image_pixels(place_rc)
            return self.grasp_yaw(at[:, 0]), self.turn_yaw(out.obs_top, out.goal_top, pick_px, place_px, goal_turn)
        return self.grasp_yaw(at[:, 0]), self.turn_yaw(at.flatten(1))

    def _random_goal_turns(self, n: int, device, generator=None) -> torch.Tensor:
        """(n,) bin angles, each nonzero for a `turn_augment` share of the samples."""
        u = torch.rand(n, generator=generator).to(device)
        bins = torch.randint(0, self.cfg.yaw_bins, (n,), generator=generator).to(device)
        return torch.where(u < self.cfg.turn_augment, self.turn_bins.angle(bins), torch.zeros(n, device=device))

    def loss(self, obs_rgb, goal_rgb, end_effector, action, normalizer: ActionNormalizer = None, generator=None):
        out, action, pick_rc, place_rc, map_loss, info = self.maps.training_forward(obs_rgb, goal_rgb, end_effector,
                                                                                     action, generator)
        goal_turn = None
        if self.training and self.cfg.turn == "rotated-crops" and self.cfg.turn_augment > 0:
            goal_turn = self._random_goal_turns(len(action), action.device, generator)
        grasp_logits, turn_logits = self._yaw_logits(out, pick_rc, place_rc, goal_turn)
        yaw0, yaw1 = action[:, 2], action[:, 5]
        grasp_target = self.grasp_bins.index(yaw0)
        turn = wrap_angle(yaw1 - yaw0 + (0 if goal_turn is None else goal_turn))
        turn_target = self.turn_bins.index(turn)
        turn_loss = F.cross_entropy(turn_logits, turn_target)
        yaw_loss = F.cross_entropy(grasp_logits, grasp_target) + turn_loss
        loss = map_loss + self.cfg.yaw_loss_weight * yaw_loss
        with torch.no_grad():
            got = self.turn_bins.angle(turn_logits.argmax(dim=1))
            turn_deg = wrap_angle(got - turn).abs().mean().item() * 180 / math.pi
        return loss, {"loss": loss.item(), **info, "yaw_loss": yaw_loss.item(), "turn_loss": turn_loss.item(),
                      "turn_deg": turn_deg}

    def act(self, obs_rgb, goal_rgb, end_effector, normalizer: ActionNormalizer = None, generator=None):
        grid = self.maps.grid
        out = self.maps(obs_rgb, goal_rgb, end_effector)
        place_rc = refined_argmax(out.place_logits)
        grasp_logits, turn_logits = self._yaw_logits(out, out.pick_rc, place_rc)
        yaw0 = self.grasp_bins.angle(grasp_logits.argmax(dim=1))
        if self.cfg.turn == "rotated-crops":  # matching scores vary smoothly with the angle: refine the peak
            turn = self.turn_bins.angle(refined_bin(turn_logits))
        else:
            turn = self.turn_bins.angle(turn_logits.argmax(dim=1))
        yaw1 = wrap_angle(yaw0 + turn)
        p0, p1 = grid.to_table(out.pick_rc), grid.to_table(place_rc)
        return torch.cat([p0, yaw0[:, None], p1, yaw1[:, None]], dim=1)


@HEADS.register("gcbc")
def build(cfg: LowLevelConfig) -> nn.Module:
    return MapGCBC(cfg) if cfg.encoder == "top-view-maps" else VectorGCBC(cfg)
