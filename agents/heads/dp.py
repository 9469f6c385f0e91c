"""`dp`: a diffusion policy over the normalised action (x0, y0, sin, cos yaw0, x1, y1, sin, cos
yaw1), trained with DDPM's loss (`cfg.dp_prediction_type`: the noise, as diffusion_policy, or the
clean action) and sampled by DDIM in `cfg.dp_inference_steps` steps.

- On a feature vector (`cfg.encoder` "cross-attention" or "conv-keypoints"): the denoiser is an
  MLP on [a_k, feature, time embedding].
- On the top-view maps (`cfg.encoder` "top-view-maps"): the denoiser reads the dense features
  where the noisy action a_k currently puts its pick and its place (bilinear sampling), so it
  stays local and precise, beside a condition from the maps: the refined argmax pick and place
  (as normalised positions) and the features there. The maps are trained by their own
  cross-entropy (weight `cfg.map_loss_weight`), as the `gcbc` head's are; without it the
  denoiser would have to find the pick from features sampled at random places. With
  `dp_prediction_type="sample"` (the CPU presets) the denoiser's clean positions are the maps'
  estimate plus its own correction: an MLP that must first learn to copy its input positions
  stayed ~4 cm off after 150 steps where the maps were already exact. With `cfg.turn`
  "rotated-crops" the object's turn is read as `gcbc` reads it (`agents.rotated_crops.MapTurn`,
  trained beside the diffusion loss with weight `cfg.yaw_loss_weight`) at the sampled pick and
  place: yaw1 = the sampled yaw0 + the matched turn, so turns never demonstrated are reached;
  "bins" keeps the sampled yaw1.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from diffusers import DDIMScheduler, DDPMScheduler
from diffusers.models.embeddings import TimestepEmbedding, Timesteps
from torch import nn

from agents.config import LowLevelConfig
from agents.heads import HEADS
from agents.low_level_encoders import VectorFeature, check_end_effector, mlp
from agents.normalizer import ActionNormalizer
from agents.rotated_crops import MapTurn, wrap_angle
from agents.top_view_maps import TopViewMaps, refined_argmax, sample_features

PICK, PLACE = slice(0, 2), slice(3, 5)


class ActionDiffusion(nn.Module):
    """The noise schedule, the training loss and the DDIM sampling loop over action vectors; the
    denoiser is a callable (a_k, k) -> prediction."""

    def __init__(self, cfg: LowLevelConfig, action_dim: int):
        super().__init__()
        self.action_dim = action_dim
        self.inference_steps = cfg.dp_inference_steps
        self.prediction_type = cfg.dp_prediction_type
        schedule = dict(num_train_timesteps=cfg.dp_train_timesteps, beta_schedule=cfg.dp_beta_schedule,
                        prediction_type=cfg.dp_prediction_type,
                        # min-max actions live in [-1, 1]; mean-std ones have no fixed bound
                        clip_sample=cfg.normalizer == "minmax")
        self.noise_scheduler = DDPMScheduler(**schedule)
        self.sampling_scheduler = DDIMScheduler(**schedule)
        self.time_proj = Timesteps(cfg.dp_hidden, flip_sin_to_cos=True, downscale_freq_shift=0)
        self.time_embed = TimestepEmbedding(cfg.dp_hidden, cfg.dp_hidden)

    def time_embedding(self, k: torch.Tensor, batch: int, dtype) -> torch.Tensor:
        return self.time_embed(self.time_proj(k.expand(batch)).to(dtype))

    def loss(self, denoiser, target: torch.Tensor, generator=None) -> torch.Tensor:
        b, device = target.shape[0], target.device
        noise = torch.randn(target.shape, generator=generator, device=device)
        k = torch.randint(0, self.noise_scheduler.config.num_train_timesteps, (b,), generator=generator, device=device)
        a_k = self.noise_scheduler.add_noise(target, noise, k)
        return F.mse_loss(denoiser(a_k, k), noise if self.prediction_type == "epsilon" else target)

    def sample(self, denoiser, batch: int, device, generator=None) -> torch.Tensor:
        scheduler = self.sampling_scheduler
        scheduler.set_timesteps(self.inference_steps)
        a = torch.randn((batch, self.action_dim), generator=generator, device=device)
        for k in scheduler.timesteps:
            a = scheduler.step(denoiser(a, k.to(device)), k, a, generator=generator).prev_sample
        return a


class VectorDP(nn.Module):
    """eps(a_k, k | feature): an MLP on [a_k, feature, time embedding]."""

    def __init__(self, cfg: LowLevelConfig):
        super().__init__()
        self.feature = VectorFeature(cfg)
        out_dim = cfg.action_dim + len(cfg.angle_dims)
        self.diffusion = ActionDiffusion(cfg, out_dim)
        self.denoiser = mlp([out_dim + cfg.dim + cfg.dp_hidden] + [cfg.dp_hidden] * (cfg.dp_layers - 1) + [out_dim])

    def _denoiser(self, feature):
        def denoise(a_k, k):
            temb = self.diffusion.time_embedding(k, a_k.shape[0], a_k.dtype)
            return self.denoiser(torch.cat([a_k, feature, temb], dim=1))
        return denoise

    def loss(self, obs_rgb, goal_rgb, end_effector, action, normalizer: ActionNormalizer, generator=None):
        feature = self.feature(obs_rgb, goal_rgb, end_effector)
        loss = self.diffusion.loss(self._denoiser(feature), normalizer.normalize(action), generator)
        return loss, {"loss": loss.item()}

    def act(self, obs_rgb, goal_rgb, end_effector, normalizer: ActionNormalizer, generator=None, failed_picks=None):
        """`failed_picks` is not used: the vector feature has no map to mask."""
        feature = self.feature(obs_rgb, goal_rgb, end_effector)
        z = self.diffusion.sample(self._denoiser(feature), feature.shape[0], feature.device, generator)
        return normalizer.denormalize(z)


class MapDP(nn.Module):
    """A denoiser that samples the top-view features at the noisy action's pick and place."""

    def __init__(self, cfg: LowLevelConfig):
        super().__init__()
        self.cfg = cfg
        self.maps = TopViewMaps(cfg)
        c = self.maps.channels
        out_dim = cfg.action_dim + len(cfg.angle_dims)
        self.diffusion = ActionDiffusion(cfg, out_dim)
        # [a_k, features at a_k's pick and place, condition: map pick + place (4) and the features
        # there, end effector, time]
        inputs = out_dim + 2 * c + 4 + 2 * c + cfg.num_end_effectors + cfg.dp_hidden
        self.denoiser = mlp([inputs] + [cfg.dp_hidden] * (cfg.dp_layers - 1) + [out_dim])
        self.turn = MapTurn(cfg, self.maps) if cfg.turn == "rotated-crops" else None

    def _condition(self, pick_rc, place_rc, features, end_effector, normalizer: ActionNormalizer):
        grid = self.maps.grid
        points = torch.stack([pick_rc, place_rc], dim=1).detach()  # (B, 2, 2)
        positions = grid.to_table(points).flatten(1)  # x0, y0, x1, y1: the normaliser's linear dims
        at = sample_features(features, grid, points).flatten(1)
        one_hot = F.one_hot(end_effector, self.cfg.num_end_effectors).to(at.dtype)
        return torch.cat([normalizer.normalize_positions(positions), at, one_hot], dim=1)

    def _denoiser(self, features, condition, normalizer: ActionNormalizer):
        grid = self.maps.grid

        residual = self.cfg.dp_prediction_type == "sample"
        slots = normalizer.linear_slots

        def denoise(a_k, k):
            points = grid.to_pixel(normalizer.positions(a_k).reshape(-1, 2, 2))
            at = sample_features(features, grid, points).flatten(1)
            temb = self.diffusion.time_embedding(k, a_k.shape[0], a_k.dtype)
            out = self.denoiser(torch.cat([a_k, at, condition, temb], dim=1))
            if residual:  # the clean positions as the maps' estimate plus a learnt correction
                out = out.index_add(1, torch.tensor(slots, device=out.device), condition[:, :len(slots)])
            return out
        return denoise

    def loss(self, obs_rgb, goal_rgb, end_effector, action, normalizer: ActionNormalizer, generator=None):
        end_effector = check_end_effector(end_effector.to(obs_rgb.device), obs_rgb.shape[0], self.cfg.num_end_effectors)
        out, action, pick_rc, place_rc, map_loss, info = self.maps.training_forward(obs_rgb, goal_rgb, end_effector,
                                                                                     action, generator)
        turn_loss, turn_info = 0.0, {}
        if self.turn is not None:  # at the demonstrated pixels, before the condition replaces the pick
            turn = wrap_angle(action[:, 5] - action[:, 2])
            turn_loss, turn_deg = self.turn.loss(out, pick_rc, place_rc, turn, generator)
            turn_info = {"turn_loss": turn_loss.item(), "turn_deg": turn_deg}
        # the condition of acting: the maps' own picks and places (the place map was given the
        # demonstrated pick, as when acting it is given its own); or the demonstrated pixels plus
        # noise, a condition as reliable from the first step as the trained maps' are when acting
        sigma = self.cfg.dp_condition_noise_px
        if sigma is None:
            out.pick_rc, place_at = refined_argmax(out.pick_logits), refined_argmax(out.place_logits)
        else:
            def noisy(rc):
                device = generator.device if generator is not None else rc.device
                return rc + sigma * torch.randn(rc.shape, generator=generator, device=device).to(rc.device)
            out.pick_rc, place_at = noisy(pick_rc), noisy(place_rc)
        condition = self._condition(out.pick_rc, place_at, out.features, end_effector, normalizer)
        diffusion_loss = self.diffusion.loss(self._denoiser(out.features, condition, normalizer),
                                             normalizer.normalize(action), generator)
        loss = diffusion_loss + self.cfg.map_loss_weight * map_loss + self.cfg.yaw_loss_weight * turn_loss
        return loss, {"loss": loss.item(), "diffusion_loss": diffusion_loss.item(), **info, **turn_info}

    def act(self, obs_rgb, goal_rgb, end_effector, normalizer: ActionNormalizer, generator=None, failed_picks=None):
        end_effector = check_end_effector(end_effector.to(obs_rgb.device), obs_rgb.shape[0], self.cfg.num_end_effectors)
        out = self.maps(obs_rgb, goal_rgb, end_effector, failed_picks=failed_picks)
        pick_rc, place_rc = out.pick_rc, refined_argmax(out.place_logits)
        if self.cfg.reverse_check:
            pick_rc, place_rc = self.maps.reverse_checked(obs_rgb, goal_rgb, end_effector, out, place_rc)
        condition = self._condition(pick_rc, place_rc, out.features, end_effector, normalizer)
        z = self.diffusion.sample(self._denoiser(out.features, condition, normalizer), obs_rgb.shape[0],
                                  obs_rgb.device, generator)
        action = normalizer.denormalize(z)
        grid = self.maps.grid
        # positions stay on the workspace (the normaliser clamps to the data's range, which is on it)
        action[:, PICK] = grid.to_table(grid.to_pixel(action[:, PICK]))
        action[:, PLACE] = grid.to_table(grid.to_pixel(action[:, PLACE]))
        if self.turn is not None:
            turn = self.turn.read(out, grid.to_pixel(action[:, PICK]), grid.to_pixel(action[:, PLACE]))
            action[:, 5] = wrap_angle(action[:, 2] + turn)
        return action


@HEADS.register("dp")
def build(cfg: LowLevelConfig) -> nn.Module:
    return MapDP(cfg) if cfg.encoder == "top-view-maps" else VectorDP(cfg)
