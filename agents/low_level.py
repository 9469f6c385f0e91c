"""Low-level foundation model p_psi(a | x_{i,t}, g_i) of CoTDiffusion (reference: Algorithm 1,
"Training of Goal-conditioned Foundation Model"; §E.2): the action that takes the current
observation towards the (generated) subgoal image.

    obs, goal images --(one shared visual encoder)--> visual tokens
    [readout + end-effector one-hot, obs tokens] --(cross-attention to goal tokens)--> feature
    feature --> `gcbc` (an MLP regressing the normalised action; §E.2: 5 layers)
             or `dp`   (a diffusion policy: DDPM-trained MLP denoiser over the normalised
                        action, sampled by DDIM)

§E.2 fuses the two images by "treating the subgoal and observation tokens as keys and queries
into a cross-attention block": observation tokens query, subgoal tokens are keys and values
(3 blocks, 8 heads at the paper's size). The visual encoder is a small ViT (patchify conv,
position and view embeddings, transformer layers); both views' tokens are concatenated, front
then top.

`encoder="conv-keypoints"` (the CPU presets) replaces the ViT and the cross-attention by early
fusion: per view, [observation, subgoal, subgoal - observation] as 9 channels through a small
CNN, read out by spatial softmax (Levine et al. 2016; diffusion_policy's image encoder) as
keypoints (expected x, y of each of K maps) and the feature under each keypoint. A primitive is
"pick where something left, place where it appeared", a local comparison of the two images
that a CNN computes in its first layer and spatial softmax turns into coordinates. Measured on
the cpu-small pick-in-order data (901 samples), the cross-attention head's loss stayed flat for
600 steps (it predicted the mean action); see the README for both.

Actions are primitives (pose0 x, y, yaw, pose1 x, y, yaw), normalised by
`agents.normalizer.ActionNormalizer`, whose statistics are saved with the weights.
"""

from __future__ import annotations

from pathlib import Path

import torch
import torch.nn.functional as F
from diffusers import DDIMScheduler, DDPMScheduler
from diffusers.models.embeddings import TimestepEmbedding, Timesteps
from torch import nn

from agents.config import HEADS, LowLevelConfig
from agents.normalizer import ActionNormalizer
from agents.planner import load_checkpoint, save_checkpoint


def _transformer_layer(cfg: LowLevelConfig, decoder: bool) -> nn.Module:
    layer = nn.TransformerDecoderLayer if decoder else nn.TransformerEncoderLayer
    return layer(cfg.dim, cfg.heads, 4 * cfg.dim, cfg.dropout, activation="gelu", batch_first=True, norm_first=True)


class VisualEncoder(nn.Module):
    """V_psi: uint8 images (B, V, 3, H, W) -> visual tokens (B, V * (H/p) * (W/p), dim)."""

    def __init__(self, cfg: LowLevelConfig):
        super().__init__()
        self.cfg = cfg
        patches = (cfg.image_size // cfg.patch_size) ** 2
        self.patchify = nn.Conv2d(3, cfg.dim, cfg.patch_size, stride=cfg.patch_size)
        self.pos_embed = nn.Parameter(torch.randn(1, 1, patches, cfg.dim) * 0.02)
        self.view_embed = nn.Parameter(torch.randn(1, cfg.num_views, 1, cfg.dim) * 0.02)
        self.layers = nn.TransformerEncoder(_transformer_layer(cfg, decoder=False), cfg.encoder_layers,
                                            enable_nested_tensor=False)
        self.norm = nn.LayerNorm(cfg.dim)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        cfg = self.cfg
        expected = (cfg.num_views, 3, cfg.image_size, cfg.image_size)
        if images.dtype != torch.uint8 or images.ndim != 5 or tuple(images.shape[1:]) != expected:
            raise ValueError(f"expected uint8 images (B, {', '.join(map(str, expected))}), got "
                             f"{images.dtype} {tuple(images.shape)}")
        b, v = images.shape[:2]
        x = images.flatten(0, 1).float() / 127.5 - 1.0
        tokens = self.patchify(x).flatten(2).transpose(1, 2).reshape(b, v, -1, cfg.dim)
        tokens = (tokens + self.pos_embed + self.view_embed).flatten(1, 2)
        return self.norm(self.layers(tokens))


class CrossAttentionFusion(nn.Module):
    """Fuse observation and subgoal tokens: a readout token carrying the end-effector one-hot and
    the observation tokens attend to each other and, by cross-attention, to the subgoal tokens;
    the readout token's output is the feature."""

    def __init__(self, cfg: LowLevelConfig):
        super().__init__()
        self.num_end_effectors = cfg.num_end_effectors
        self.readout = nn.Parameter(torch.randn(1, 1, cfg.dim) * 0.02)
        self.end_effector = nn.Linear(cfg.num_end_effectors, cfg.dim, bias=False)
        self.blocks = nn.ModuleList(_transformer_layer(cfg, decoder=True) for _ in range(cfg.fusion_blocks))
        self.norm = nn.LayerNorm(cfg.dim)

    def forward(self, obs_tokens: torch.Tensor, goal_tokens: torch.Tensor, end_effector: torch.Tensor):
        end_effector = end_effector.long()
        if end_effector.shape != obs_tokens.shape[:1] or not bool(
                ((end_effector >= 0) & (end_effector < self.num_end_effectors)).all()):
            raise ValueError(f"end_effector must be (B,) ints in [0, {self.num_end_effectors}), got {end_effector}")
        one_hot = F.one_hot(end_effector, self.num_end_effectors).to(obs_tokens.dtype)
        readout = self.readout + self.end_effector(one_hot)[:, None]
        x = torch.cat([readout, obs_tokens], dim=1)
        for block in self.blocks:
            x = block(x, goal_tokens)
        return self.norm(x[:, 0])


class KeypointEncoder(nn.Module):
    """Early-fusion encoder: observation and subgoal (B, V, 3, H, W) uint8 + end effector ->
    feature (B, dim). Per view (one CNN for all views): the CNN's last map gives K spatial-softmax
    keypoints (x, y in [-1, 1]) and, under each, a softmax-weighted 8-channel feature; the views'
    keypoints, concatenated in view order, and the end-effector one-hot go through an MLP."""

    POINT_FEATURES = 8

    def __init__(self, cfg: LowLevelConfig):
        super().__init__()
        self.cfg = cfg
        layers, width = [], 9
        for i, c in enumerate(cfg.conv_channels):
            stride = 2 if 0 < i < len(cfg.conv_channels) - 1 else 1
            layers += [nn.Conv2d(width, c, 3, stride=stride, padding=1), nn.GroupNorm(8, c), nn.Mish()]
            width = c
        self.cnn = nn.Sequential(*layers)
        self.to_maps = nn.Conv2d(width, cfg.keypoints, 1)
        self.to_point_features = nn.Conv2d(width, self.POINT_FEATURES, 1)
        # sharp maps from the start: at temperature 1 every keypoint sat near the image centre and
        # the readout learnt the mean action before it learnt to look (measured: flat loss)
        self.log_temperature = nn.Parameter(torch.tensor(2.0))
        per_view = cfg.keypoints * (2 + self.POINT_FEATURES)
        # no closing LayerNorm: it scaled the small differences between samples away
        self.readout = nn.Sequential(nn.Linear(cfg.num_views * per_view + cfg.num_end_effectors, cfg.dim), nn.Mish(),
                                     nn.Linear(cfg.dim, cfg.dim))
        self.num_end_effectors = cfg.num_end_effectors

    def forward(self, obs_rgb: torch.Tensor, goal_rgb: torch.Tensor, end_effector: torch.Tensor) -> torch.Tensor:
        cfg = self.cfg
        expected = (cfg.num_views, 3, cfg.image_size, cfg.image_size)
        for name, images in (("obs_rgb", obs_rgb), ("goal_rgb", goal_rgb)):
            if images.dtype != torch.uint8 or images.ndim != 5 or tuple(images.shape[1:]) != expected:
                raise ValueError(f"{name}: expected uint8 images (B, {', '.join(map(str, expected))}), got "
                                 f"{images.dtype} {tuple(images.shape)}")
        end_effector = end_effector.long()
        if end_effector.shape != obs_rgb.shape[:1] or not bool(
                ((end_effector >= 0) & (end_effector < self.num_end_effectors)).all()):
            raise ValueError(f"end_effector must be (B,) ints in [0, {self.num_end_effectors}), got {end_effector}")
        b, v = obs_rgb.shape[:2]
        obs = obs_rgb.flatten(0, 1).float() / 127.5 - 1.0
        goal = goal_rgb.flatten(0, 1).float() / 127.5 - 1.0
        fmap = self.cnn(torch.cat([obs, goal, goal - obs], dim=1))
        h, w = fmap.shape[-2:]
        attention = (self.to_maps(fmap).flatten(2) * self.log_temperature.exp()).softmax(dim=-1)  # (BV, K, HW)
        ys, xs = torch.meshgrid(torch.linspace(-1, 1, h, device=fmap.device, dtype=attention.dtype),
                                torch.linspace(-1, 1, w, device=fmap.device, dtype=attention.dtype), indexing="ij")
        grid = torch.stack([xs.flatten(), ys.flatten()], dim=1)  # (HW, 2)
        points = attention @ grid  # (BV, K, 2)
        point_features = attention @ self.to_point_features(fmap).flatten(2).transpose(1, 2)  # (BV, K, 8)
        per_view = torch.cat([points, point_features], dim=2).reshape(b, -1)
        one_hot = F.one_hot(end_effector, self.num_end_effectors).to(per_view.dtype)
        return self.readout(torch.cat([per_view, one_hot], dim=1))


def _mlp(sizes: list[int]) -> nn.Sequential:
    layers = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(nn.Mish())
    return nn.Sequential(*layers)


class GCBCHead(nn.Module):
    """Goal-conditioned behaviour cloning: an MLP regressing the normalised action (MSE). It is
    deterministic; `generator` is there only to share `DiffusionHead`'s interface."""

    def __init__(self, cfg: LowLevelConfig, out_dim: int):
        super().__init__()
        self.mlp = _mlp([cfg.dim] + [cfg.mlp_hidden] * (cfg.mlp_layers - 1) + [out_dim])

    def loss(self, feature: torch.Tensor, target: torch.Tensor, generator=None) -> torch.Tensor:
        return F.mse_loss(self.mlp(feature), target)

    def predict(self, feature: torch.Tensor, generator=None) -> torch.Tensor:
        return self.mlp(feature)


class DiffusionHead(nn.Module):
    """Diffusion policy over the normalised action vector: eps_psi(a_k, k | feature), an MLP on
    [a_k, feature, time embedding], trained with DDPM's epsilon loss and sampled by DDIM."""

    def __init__(self, cfg: LowLevelConfig, out_dim: int):
        super().__init__()
        self.out_dim = out_dim
        self.inference_steps = cfg.dp_inference_steps
        self.time_proj = Timesteps(cfg.dp_hidden, flip_sin_to_cos=True, downscale_freq_shift=0)
        self.time_embed = TimestepEmbedding(cfg.dp_hidden, cfg.dp_hidden)
        self.denoiser = _mlp([out_dim + cfg.dim + cfg.dp_hidden] + [cfg.dp_hidden] * (cfg.dp_layers - 1) + [out_dim])
        schedule = dict(num_train_timesteps=cfg.dp_train_timesteps, beta_schedule=cfg.dp_beta_schedule,
                        prediction_type="epsilon",
                        # min-max actions live in [-1, 1]; mean-std ones have no fixed bound
                        clip_sample=cfg.normalizer == "minmax")
        self.noise_scheduler = DDPMScheduler(**schedule)
        self.sampling_scheduler = DDIMScheduler(**schedule)

    def predict_noise(self, a_k: torch.Tensor, k: torch.Tensor, feature: torch.Tensor) -> torch.Tensor:
        temb = self.time_embed(self.time_proj(k.expand(a_k.shape[0])).to(a_k.dtype))
        return self.denoiser(torch.cat([a_k, feature, temb], dim=1))

    def loss(self, feature: torch.Tensor, target: torch.Tensor, generator=None) -> torch.Tensor:
        b, device = target.shape[0], target.device
        noise = torch.randn(target.shape, generator=generator, device=device)
        k = torch.randint(0, self.noise_scheduler.config.num_train_timesteps, (b,), generator=generator,
                          device=device)
        a_k = self.noise_scheduler.add_noise(target, noise, k)
        return F.mse_loss(self.predict_noise(a_k, k, feature), noise)

    def predict(self, feature: torch.Tensor, generator=None) -> torch.Tensor:
        scheduler = self.sampling_scheduler
        scheduler.set_timesteps(self.inference_steps)
        a = torch.randn((feature.shape[0], self.out_dim), generator=generator, device=feature.device)
        for k in scheduler.timesteps:
            eps = self.predict_noise(a, k.to(feature.device), feature)
            a = scheduler.step(eps, k, a, generator=generator).prev_sample
        return a


class LowLevelPolicy(nn.Module):
    """p_psi(a | x_{i,t}, g_i). Fit the normaliser on training actions (`normalizer.fit`) before
    training; it is saved and loaded with the weights."""

    def __init__(self, cfg: LowLevelConfig):
        super().__init__()
        self.cfg = cfg
        if cfg.encoder == "cross-attention":
            self.encoder = VisualEncoder(cfg)
            self.fusion = CrossAttentionFusion(cfg)
        else:
            self.keypoints = KeypointEncoder(cfg)
        self.normalizer = ActionNormalizer(cfg.action_dim, cfg.angle_dims, cfg.normalizer)
        head = GCBCHead if cfg.head == "gcbc" else DiffusionHead
        self.head = head(cfg, self.normalizer.normalized_dim)

    def features(self, obs_rgb: torch.Tensor, goal_rgb: torch.Tensor, end_effector: torch.Tensor) -> torch.Tensor:
        """The fused feature (B, dim) of observation, subgoal and end effector."""
        if obs_rgb.shape != goal_rgb.shape:
            raise ValueError(f"obs_rgb {tuple(obs_rgb.shape)} and goal_rgb {tuple(goal_rgb.shape)} differ in shape")
        if self.cfg.encoder == "conv-keypoints":
            return self.keypoints(obs_rgb, goal_rgb, end_effector.to(obs_rgb.device))
        tokens = self.encoder(torch.cat([obs_rgb, goal_rgb]))
        obs_tokens, goal_tokens = tokens.chunk(2)
        return self.fusion(obs_tokens, goal_tokens, end_effector.to(tokens.device))

    def forward(self, obs_rgb: torch.Tensor, goal_rgb: torch.Tensor, end_effector: torch.Tensor,
                action: torch.Tensor, generator: torch.Generator | None = None):
        """L_psi on a batch of (x_{i,t}, g_i, end effector, expert action a_{i,t}): the head's loss
        in normalised action space. Returns (loss, info)."""
        target = self.normalizer.normalize(action)
        loss = self.head.loss(self.features(obs_rgb, goal_rgb, end_effector), target, generator=generator)
        return loss, {"loss": loss.item()}

    @torch.no_grad()
    def act(self, obs_rgb: torch.Tensor, goal_rgb: torch.Tensor, end_effector: torch.Tensor,
            generator: torch.Generator | None = None) -> torch.Tensor:
        """The primitive action (B, action_dim) in world units (positions clamped to the data
        range, yaw in (-pi, pi]). `generator` seeds the `dp` head's sampling."""
        z = self.head.predict(self.features(obs_rgb, goal_rgb, end_effector), generator=generator)
        return self.normalizer.denormalize(z)

    def save_pretrained(self, path: str | Path) -> Path:
        return save_checkpoint(self, path)

    @classmethod
    def from_pretrained(cls, path: str | Path, device: str | torch.device = "cpu") -> "LowLevelPolicy":
        return load_checkpoint(cls, LowLevelConfig, path, device)


__all__ = ["HEADS", "LowLevelConfig", "VisualEncoder", "CrossAttentionFusion", "KeypointEncoder", "GCBCHead",
           "DiffusionHead", "LowLevelPolicy"]
