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
  each map (the pick away from the picks that failed on the same scene), the argmax bin of each
  yaw (the rotated-crops turn refined between bins).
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
from agents.rotated_crops import MapTurn, YawBins, wrap_angle
from agents.top_view_maps import MapOutput, TopViewMaps, refined_argmax, sample_features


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

    def act(self, obs_rgb, goal_rgb, end_effector, normalizer: ActionNormalizer, generator=None, failed_picks=None):
        """`failed_picks` is not used: a regressor has no next-best action."""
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
            self.turn_yaw = MapTurn(cfg, self.maps)
        else:
            self.turn_yaw = mlp([2 * c, cfg.mlp_hidden, cfg.yaw_bins])

    def _grasp_logits_and_at(self, out: MapOutput, pick_rc, place_rc):
        at = sample_features(out.features, self.maps.grid, torch.stack([pick_rc, place_rc], dim=1))  # (B, 2, C)
        return self.grasp_yaw(at[:, 0]), at

    def loss(self, obs_rgb, goal_rgb, end_effector, action, normalizer: ActionNormalizer = None, generator=None):
        out, action, pick_rc, place_rc, map_loss, info = self.maps.training_forward(obs_rgb, goal_rgb, end_effector,
                                                                                     action, generator)
        grasp_logits, at = self._grasp_logits_and_at(out, pick_rc, place_rc)
        yaw0, yaw1 = action[:, 2], action[:, 5]
        turn = wrap_angle(yaw1 - yaw0)
        if self.cfg.turn == "rotated-crops":
            turn_loss, turn_deg = self.turn_yaw.loss(out, pick_rc, place_rc, turn, generator)
        else:
            turn_logits = self.turn_yaw(at.flatten(1))
            turn_loss = F.cross_entropy(turn_logits, self.turn_bins.index(turn))
            turn_deg = self.turn_bins.mean_error_deg(turn_logits, turn)
        yaw_loss = F.cross_entropy(grasp_logits, self.grasp_bins.index(yaw0)) + turn_loss
        loss = map_loss + self.cfg.yaw_loss_weight * yaw_loss
        return loss, {"loss": loss.item(), **info, "yaw_loss": yaw_loss.item(), "turn_loss": turn_loss.item(),
                      "turn_deg": turn_deg}

    def act(self, obs_rgb, goal_rgb, end_effector, normalizer: ActionNormalizer = None, generator=None,
            failed_picks=None):
        grid = self.maps.grid
        out = self.maps(obs_rgb, goal_rgb, end_effector, failed_picks=failed_picks)
        pick_rc, place_rc = out.pick_rc, refined_argmax(out.place_logits)
        if self.cfg.reverse_check and self.maps.goal_is_image:
            pick_rc, place_rc = self.maps.reverse_checked(obs_rgb, goal_rgb, end_effector, out, place_rc)
        grasp_logits, at = self._grasp_logits_and_at(out, pick_rc, place_rc)
        yaw0 = self.grasp_bins.angle(grasp_logits.argmax(dim=1))
        if self.cfg.turn == "rotated-crops":
            turn = self.turn_yaw.read(out, pick_rc, place_rc)
        else:
            turn = self.turn_bins.angle(self.turn_yaw(at.flatten(1)).argmax(dim=1))
        yaw1 = wrap_angle(yaw0 + turn)
        p0, p1 = grid.to_table(pick_rc), grid.to_table(place_rc)
        return torch.cat([p0, yaw0[:, None], p1, yaw1[:, None]], dim=1)


@HEADS.register("gcbc")
def build(cfg: LowLevelConfig) -> nn.Module:
    return MapGCBC(cfg) if cfg.encoder == "top-view-maps" else VectorGCBC(cfg)
