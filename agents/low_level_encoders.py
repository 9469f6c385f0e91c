"""The encoders of the low-level heads that fuse observation and subgoal into one feature
vector (B, dim); the dense top-view encoder is `agents.top_view_maps`.

- "cross-attention" (`VectorFeature` over `VisualEncoder` + `CrossAttentionFusion`; the
  reference's §E.2): a ViT on each image (patchify conv, position and view embeddings,
  transformer layers; both views' tokens concatenated, front then top), observation tokens
  querying subgoal tokens ("treating the subgoal and observation tokens as keys and queries into
  a cross-attention block"; 3 blocks, 8 heads at the paper's size), a readout token carrying the
  end-effector one-hot.
- "conv-keypoints" (`KeypointEncoder`): early fusion, per view [observation, subgoal, subgoal -
  observation] as 9 channels through a small CNN, read out by spatial softmax (Levine et al.
  2016; diffusion_policy's image encoder) as keypoints and the feature under each keypoint.

Measured on the cpu-small pick-in-order data (901 samples): the cross-attention head's loss stayed
flat for 600 steps (it predicted the mean action); the keypoint encoder got held-out pick / place
to 2.4 / 2.8 cm after 600 steps (objects are 3 cm): see docs/results.md.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from agents.config import LowLevelConfig


def check_images(cfg: LowLevelConfig, **images: torch.Tensor) -> None:
    """Each image batch must be uint8 (B, num_views, 3, image_size, image_size): the format the
    head was trained on; the error names both."""
    expected = (cfg.num_views, 3, cfg.image_size, cfg.image_size)
    for name, x in images.items():
        if x.dtype != torch.uint8 or x.ndim != 5 or tuple(x.shape[1:]) != expected:
            raise ValueError(f"{name}: this low-level head was trained on uint8 images (B, {', '.join(map(str, expected))})"
                             f" ({cfg.num_views} views at {cfg.image_size} px), got {x.dtype} {tuple(x.shape)}")


def check_end_effector(end_effector: torch.Tensor, batch: int, num_end_effectors: int) -> torch.Tensor:
    end_effector = end_effector.long().reshape(-1)
    if end_effector.shape != (batch,) or not bool(((end_effector >= 0) & (end_effector < num_end_effectors)).all()):
        raise ValueError(f"end_effector must be ({batch},) ints in [0, {num_end_effectors}), got {end_effector}")
    return end_effector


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
        check_images(cfg, images=images)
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
        end_effector = check_end_effector(end_effector, obs_tokens.shape[0], self.num_end_effectors)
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
        check_images(self.cfg, obs_rgb=obs_rgb, goal_rgb=goal_rgb)
        end_effector = check_end_effector(end_effector, obs_rgb.shape[0], self.num_end_effectors)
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


class VectorFeature(nn.Module):
    """The fused feature (B, dim) of observation, subgoal and end effector by `cfg.encoder`
    ("cross-attention" or "conv-keypoints")."""

    def __init__(self, cfg: LowLevelConfig):
        super().__init__()
        self.cfg = cfg
        if cfg.encoder == "cross-attention":
            self.encoder = VisualEncoder(cfg)
            self.fusion = CrossAttentionFusion(cfg)
        elif cfg.encoder == "conv-keypoints":
            self.keypoints = KeypointEncoder(cfg)
        else:
            raise ValueError(f"VectorFeature: encoder {cfg.encoder!r} gives no feature vector; "
                             f"vector encoders: cross-attention, conv-keypoints")

    def forward(self, obs_rgb: torch.Tensor, goal_rgb: torch.Tensor, end_effector: torch.Tensor) -> torch.Tensor:
        check_images(self.cfg, obs_rgb=obs_rgb, goal_rgb=goal_rgb)
        if self.cfg.encoder == "conv-keypoints":
            return self.keypoints(obs_rgb, goal_rgb, end_effector.to(obs_rgb.device))
        tokens = self.encoder(torch.cat([obs_rgb, goal_rgb]))
        obs_tokens, goal_tokens = tokens.chunk(2)
        return self.fusion(obs_tokens, goal_tokens, end_effector.to(tokens.device))


def mlp(sizes: list[int]) -> nn.Sequential:
    """Linear layers through `sizes`, Mish between them."""
    layers = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(nn.Mish())
    return nn.Sequential(*layers)
