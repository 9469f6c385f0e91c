"""Dense goal-conditioned maps over the top view: where a primitive starts and where it ends.

A primitive is "pick where something left, place where it appeared" (or, for a push, "start
behind the block, end where it appeared"): a local comparison of two images. As in Transporter
Networks (Zeng et al. 2020) and their goal-conditioned variants (Seita et al. 2021,
Goal-Stack), a fully convolutional network reads it off as a map over the image instead of
regressing a coordinate:

    [top view of x, of the subgoal g, g - x, end-effector one-hot planes]   (Goal-Stack)
        --(small U-Net, `map_channels`)--> per-pixel features F  (B, C, H, W)
    pick logits  = 1x1 conv of F                                  (B, H, W)
    place logits = convs of [F, F * F(pick), a Gaussian at the pick]   -- conditioned on the pick:
                   which object was picked (its feature, correlated with every pixel, as
                   Transporter's place stream) and where
    logits outside the workspace are masked: no primitive ever starts or ends off it.

Trained by cross-entropy against the demonstrated pixel (a bilinear target over the four pixels
around the continuous position, so the sub-pixel position is learnt too), on samples mirrored at
random about the workspace's axes (`random_flips`, `cfg.flip_augment`) and played backwards
(`random_reversals`, `cfg.reverse_augment`) and recoloured (`random_colours`,
`cfg.colour_augment`); the place map is fed
the demonstrated pick (teacher forcing) in training and the predicted one when acting. A pixel
maps to table (x, y) through the camera's own geometry (`cotd_maniskill.top_view`): nothing
about that mapping is learnt. The action position is the argmax pixel refined by the
soft-argmax of the 3 x 3 window around it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from agents.config import LowLevelConfig
from agents.low_level_encoders import check_end_effector, check_images
from cotd_maniskill.top_view import pixel_to_table, table_to_pixel, workspace_pixel_mask
from cotd_maniskill.workspace import Workspace

MASKED = -1e4  # logit of a pixel off the workspace (finite: no NaN in a softmax over it)
PICK_SIGMA_PX = 1.5  # width of the Gaussian that tells the place stream where the pick is


def _conv(cin: int, cout: int, stride: int = 1) -> list[nn.Module]:
    return [nn.Conv2d(cin, cout, 3, stride=stride, padding=1), nn.GroupNorm(min(8, cout), cout), nn.Mish()]


class TopViewUNet(nn.Module):
    """(B, C_in, H, W) -> per-pixel features (B, map_channels[0], H, W): two convolutions per
    level, a stride-2 convolution down between levels, bilinear upsampling and a skip
    connection back up."""

    def __init__(self, in_channels: int, channels: tuple[int, ...]):
        super().__init__()
        self.down = nn.ModuleList()
        width = in_channels
        for i, c in enumerate(channels):
            self.down.append(nn.Sequential(*_conv(width, c, stride=1 if i == 0 else 2), *_conv(c, c)))
            width = c
        self.up = nn.ModuleList(nn.Sequential(*_conv(channels[i + 1] + channels[i], channels[i]), *_conv(channels[i], channels[i]))
                                for i in reversed(range(len(channels) - 1)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        skips = []
        for block in self.down:
            x = block(x)
            skips.append(x)
        for block, skip in zip(self.up, reversed(skips[:-1])):
            x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False)
            x = block(torch.cat([x, skip], dim=1))
        return x


class TopViewGrid(nn.Module):
    """The top view's pixel <-> table map of a head (`cotd_maniskill.top_view`) and its workspace
    mask, for a square top view of `size` px (default the head's image size) and the head's
    workspace (both saved in its config)."""

    def __init__(self, cfg: LowLevelConfig, size: int | None = None):
        super().__init__()
        self.size = cfg.image_size if size is None else size
        x_min, x_max, y_min, y_max = cfg.workspace
        self.workspace = Workspace(x_min, x_max, y_min, y_max)
        mask = workspace_pixel_mask(self.size, self.size, self.workspace)
        rows, cols = np.nonzero(mask)
        # the mask is a rectangle of pixels; demonstrated positions are clamped into its centres
        self.rc_low = (float(rows.min()), float(cols.min()))
        self.rc_high = (float(rows.max()), float(cols.max()))
        self.register_buffer("mask", torch.from_numpy(mask), persistent=False)

    def to_pixel(self, xy: torch.Tensor) -> torch.Tensor:
        """(..., 2) table x, y -> continuous (row, col), clamped to the workspace's pixel centres."""
        rc = table_to_pixel(xy.double(), self.size, self.size, self.workspace).to(xy.dtype)
        low = torch.tensor(self.rc_low, dtype=rc.dtype, device=rc.device)
        high = torch.tensor(self.rc_high, dtype=rc.dtype, device=rc.device)
        return torch.maximum(torch.minimum(rc, high), low)

    def to_table(self, rc: torch.Tensor) -> torch.Tensor:
        """(..., 2) continuous (row, col) -> table x, y, clamped to the workspace."""
        xy = pixel_to_table(rc.double(), self.size, self.size, self.workspace).to(rc.dtype)
        ws = self.workspace
        low = torch.tensor([ws.x_min, ws.y_min], dtype=xy.dtype, device=xy.device)
        high = torch.tensor([ws.x_max, ws.y_max], dtype=xy.dtype, device=xy.device)
        return torch.maximum(torch.minimum(xy, high), low)

    def to_sample_grid(self, rc: torch.Tensor) -> torch.Tensor:
        """(B, N, 2) continuous (row, col) -> `F.grid_sample` coordinates (B, N, 1, 2) (x = col)."""
        g = (rc + 0.5) / self.size * 2 - 1
        return g.flip(-1)[:, :, None, :]

    def metres_per_pixel(self) -> float:
        rc = torch.tensor([[0.0, 0.0], [1.0, 0.0]], dtype=torch.float64)
        xy = pixel_to_table(rc, self.size, self.size, self.workspace)
        return float((xy[0] - xy[1]).norm())


def sample_features(features: torch.Tensor, grid: TopViewGrid, rc: torch.Tensor) -> torch.Tensor:
    """Bilinear features (B, N, C) of `features` (B, C, H, W) at continuous pixels rc (B, N, 2)."""
    out = F.grid_sample(features, grid.to_sample_grid(rc).to(features.dtype), mode="bilinear",
                        padding_mode="border", align_corners=False)  # (B, C, N, 1)
    return out[..., 0].transpose(1, 2)


def bilinear_target(rc: torch.Tensor, size: int) -> torch.Tensor:
    """(B, 2) continuous pixels -> (B, size * size) target distributions: the position's mass
    split bilinearly between the four pixel centres around it."""
    b = rc.shape[0]
    r0, c0 = rc[:, 0].floor(), rc[:, 1].floor()
    fr, fc = rc[:, 0] - r0, rc[:, 1] - c0
    target = rc.new_zeros(b, size, size)
    idx = torch.arange(b, device=rc.device)
    for dr, wr in ((0, 1 - fr), (1, fr)):
        for dc, wc in ((0, 1 - fc), (1, fc)):
            r = (r0 + dr).long().clamp(0, size - 1)
            c = (c0 + dc).long().clamp(0, size - 1)
            target.index_put_((idx, r, c), wr * wc, accumulate=True)
    return target.flatten(1)


def soft_cross_entropy(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean over the batch of -sum target * log_softmax(logits), logits and target (B, N)."""
    return -(target * logits.log_softmax(dim=-1)).sum(dim=-1).mean()


def refined_argmax(logits: torch.Tensor) -> torch.Tensor:
    """(B, H, W) logits -> (B, 2) continuous (row, col): the argmax pixel moved to the
    softmax-weighted mean of the 3 x 3 window around it (masked pixels weigh nothing)."""
    b, h, w = logits.shape
    flat = logits.flatten(1).argmax(dim=1)
    r, c = flat // w, flat % w
    offsets = torch.tensor([-1, 0, 1], device=logits.device)
    rr = (r[:, None] + offsets[None]).clamp(0, h - 1)  # (B, 3)
    cc = (c[:, None] + offsets[None]).clamp(0, w - 1)
    window = logits[torch.arange(b, device=logits.device)[:, None, None], rr[:, :, None], cc[:, None, :]]  # (B, 3, 3)
    weights = (window - window.amax(dim=(1, 2), keepdim=True)).exp()
    weights = weights / weights.sum(dim=(1, 2), keepdim=True)
    row = (weights.sum(dim=2) * rr.to(weights.dtype)).sum(dim=1)
    col = (weights.sum(dim=1) * cc.to(weights.dtype)).sum(dim=1)
    return torch.stack([row, col], dim=1)


def gaussian_at(rc: torch.Tensor, size: int, sigma: float = PICK_SIGMA_PX) -> torch.Tensor:
    """(B, 2) continuous pixels -> (B, 1, size, size) Gaussian bumps of height 1."""
    ax = torch.arange(size, device=rc.device, dtype=rc.dtype)
    dr = (ax[None, :] - rc[:, :1]) ** 2  # (B, size)
    dc = (ax[None, :] - rc[:, 1:]) ** 2
    return torch.exp(-(dr[:, :, None] + dc[:, None, :]) / (2 * sigma ** 2))[:, None]


def random_flips(obs_rgb: torch.Tensor, goal_rgb: torch.Tensor, action: torch.Tensor, grid: TopViewGrid,
                 generator: torch.Generator | None = None):
    """Mirror each sample's images and primitive at random about the workspace's axes (each
    with probability 1/2). The top view is centred on the workspace centre (cx, cy), so flipping
    its columns is the mirror y -> 2 cy - y (yaw -> -yaw), flipping its rows x -> 2 cx - x
    (yaw -> pi - yaw): the same primitive in a mirrored scene. Every view is flipped; the map
    heads read only the top one."""
    b = action.shape[0]
    cx, cy = (float(c) for c in grid.workspace.center)
    flips = torch.rand(b, 2, generator=generator, device=generator.device if generator is not None else None)
    flips = (flips < 0.5).to(action.device)
    flip_cols, flip_rows = flips[:, 0], flips[:, 1]
    obs_rgb, goal_rgb, action = obs_rgb.clone(), goal_rgb.clone(), action.clone()
    for sel, dim in ((flip_cols, -1), (flip_rows, -2)):
        obs_rgb[sel] = obs_rgb[sel].flip(dim)
        goal_rgb[sel] = goal_rgb[sel].flip(dim)
    for x, y, yaw in ((0, 1, 2), (3, 4, 5)):
        action[flip_cols, y] = 2 * cy - action[flip_cols, y]
        action[flip_cols, yaw] = -action[flip_cols, yaw]
        action[flip_rows, x] = 2 * cx - action[flip_rows, x]
        action[flip_rows, yaw] = torch.pi - action[flip_rows, yaw]
    return obs_rgb, goal_rgb, action


def random_reversals(obs_rgb: torch.Tensor, goal_rgb: torch.Tensor, action: torch.Tensor, end_effector: torch.Tensor,
                     generator: torch.Generator | None = None):
    """Play each pick-and-place sample backwards with probability 1/2: the subgoal becomes the
    observation and the observation the subgoal, the place the pick and the pick the place
    (yaw0 and yaw1 swapped: the turn reversed). The reverse of a pick-and-place is one too, and
    the pair teaches the maps which of the two changed places the object left (measured on
    pick-in-order without it: one held-out primitive in ten picked where the object appeared).
    Pushes are kept as they are (a push start is behind the block, not where it was)."""
    b = action.shape[0]
    draw = torch.rand(b, generator=generator, device=generator.device if generator is not None else None)
    reverse = (draw < 0.5).to(action.device) & (end_effector.to(action.device) == 0)
    obs_rgb, goal_rgb, action = obs_rgb.clone(), goal_rgb.clone(), action.clone()
    obs_rgb[reverse], goal_rgb[reverse] = goal_rgb[reverse], obs_rgb[reverse]
    action[reverse] = action[reverse][:, [3, 4, 5, 0, 1, 2]]
    return obs_rgb, goal_rgb, action


def random_colours(obs_rgb: torch.Tensor, goal_rgb: torch.Tensor, generator: torch.Generator | None = None):
    """Recolour each sample's observation and subgoal alike: a random permutation of the RGB
    channels and a random brightness in [0.8, 1.2]. Where something left and where it appeared
    do not depend on the colours, and the L2 levels show objects in textures never seen with
    them (measured on pick-in-order without it: 76 % of L1 episodes solved on oracle subgoals,
    24 % of L2)."""
    b = obs_rgb.shape[0]
    device = generator.device if generator is not None else None
    order = torch.rand(b, 3, generator=generator, device=device).argsort(dim=1).to(obs_rgb.device)
    gain = (0.8 + 0.4 * torch.rand(b, generator=generator, device=device)).to(obs_rgb.device)

    def recolour(images):
        idx = order[:, None, :, None, None].expand(-1, images.shape[1], -1, *images.shape[-2:])
        out = images.gather(2, idx).float() * gain[:, None, None, None, None]
        return out.round().clamp(0, 255).to(torch.uint8)

    return recolour(obs_rgb), recolour(goal_rgb)


@dataclass
class MapOutput:
    """What `TopViewMaps` computes for a batch."""

    features: torch.Tensor  # (B, C, H, W)
    pick_logits: torch.Tensor  # (B, H, W), masked
    pick_rc: torch.Tensor  # (B, 2) the pick the place stream was given (demonstrated or predicted)
    place_logits: torch.Tensor  # (B, H, W), masked
    obs_top: torch.Tensor  # (B, 3, S, S) the top view of x as rendered (image_size), in [-1, 1]
    goal_top: torch.Tensor | None  # the same of the subgoal (None where the goal is a vector)


class TopViewMaps(nn.Module):
    """The Goal-Stack FCN and its pick and place streams (see the module docstring); `image_planes`
    is what the U-Net reads besides the end-effector planes (9: x, g and g - x). The maps are
    `cfg.map_size` px square: the rendered top view (`cfg.image_size`) averaged down to it where
    the two differ, so a head can read its maps at a coarse size (which generalises to unseen
    textures) and the crops of `agents.rotated_crops` at the rendered one (`image_grid`)."""

    def __init__(self, cfg: LowLevelConfig, image_planes: int = 9):
        super().__init__()
        self.cfg = cfg
        self.map_size = cfg.map_size or cfg.image_size
        self.grid = TopViewGrid(cfg, self.map_size)
        self.image_grid = TopViewGrid(cfg, cfg.image_size)
        width = cfg.map_channels[0]
        self.unet = TopViewUNet(image_planes + cfg.num_end_effectors, cfg.map_channels)
        self.pick = nn.Conv2d(width, 1, 1)
        self.place = nn.Sequential(*_conv(2 * width + 1, width), nn.Conv2d(width, width, 3, padding=1), nn.Mish(),
                                   nn.Conv2d(width, 1, 1))

    @property
    def channels(self) -> int:
        return self.cfg.map_channels[0]

    goal_is_image = True

    def top_view(self, rgb: torch.Tensor) -> torch.Tensor:
        """(B, V, 3, H, W) uint8 views -> the top one (B, 3, H, W) in [-1, 1]."""
        return rgb[:, self.cfg.top_view_index].float() / 127.5 - 1.0

    def at_map_size(self, top: torch.Tensor) -> torch.Tensor:
        """A top view (B, C, S, S) at the rendered size -> (B, C, map_size, map_size), area-averaged."""
        return top if self.map_size == top.shape[-1] else F.interpolate(top, size=self.map_size, mode="area")

    def image_pixels(self, rc: torch.Tensor) -> torch.Tensor:
        """Continuous map pixels (..., 2) -> the rendered top view's pixels of the same table point:
        the top view is a scaled copy of the table, (row + 0.5) / size fixed (`cotd_maniskill.top_view`)."""
        return rc if self.map_size == self.cfg.image_size else (rc + 0.5) * (self.cfg.image_size / self.map_size) - 0.5

    def encode(self, obs_rgb: torch.Tensor, goal_rgb: torch.Tensor, end_effector: torch.Tensor) -> torch.Tensor:
        check_images(self.cfg, obs_rgb=obs_rgb, goal_rgb=goal_rgb)
        obs, goal = self.at_map_size(self.top_view(obs_rgb)), self.at_map_size(self.top_view(goal_rgb))
        return self.unet(torch.cat([obs, goal, goal - obs, self.end_effector_planes(end_effector, obs)], dim=1))

    def end_effector_planes(self, end_effector: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        end_effector = check_end_effector(end_effector.to(like.device), like.shape[0], self.cfg.num_end_effectors)
        size = self.map_size
        planes = F.one_hot(end_effector, self.cfg.num_end_effectors).to(like.dtype)[:, :, None, None]
        return planes.expand(-1, -1, size, size)

    def _masked(self, logits: torch.Tensor) -> torch.Tensor:
        return logits.masked_fill(~self.grid.mask, MASKED)

    def place_logits(self, features: torch.Tensor, pick_rc: torch.Tensor) -> torch.Tensor:
        at_pick = sample_features(features, self.grid, pick_rc[:, None])[:, 0]  # (B, C)
        x = torch.cat([features, features * at_pick[:, :, None, None],
                       gaussian_at(pick_rc, self.map_size).to(features.dtype)], dim=1)
        return self._masked(self.place(x)[:, 0])

    def forward(self, obs_rgb, goal_rgb, end_effector, pick_rc: torch.Tensor | None = None) -> MapOutput:
        """The maps; the place stream is given `pick_rc` (teacher forcing) or the predicted pick."""
        features = self.encode(obs_rgb, goal_rgb, end_effector)
        pick_logits = self._masked(self.pick(features)[:, 0])
        if pick_rc is None:
            pick_rc = refined_argmax(pick_logits)
        return MapOutput(features, pick_logits, pick_rc, self.place_logits(features, pick_rc), self.top_view(obs_rgb),
                         self.top_view(goal_rgb) if self.goal_is_image else None)

    def training_forward(self, obs_rgb, goal_rgb, end_effector, action, generator=None):
        """The maps of a training batch: the samples augmented as the config says (in training
        mode), the place stream given the demonstrated pick. Returns (out, action, pick_rc,
        place_rc, map loss, info) with the augmented action and its pixels."""
        action = action.float()
        cfg = self.cfg
        if self.training and cfg.flip_augment:
            obs_rgb, goal_rgb, action = random_flips(obs_rgb, goal_rgb, action, self.grid, generator)
        if self.training and cfg.reverse_augment:
            obs_rgb, goal_rgb, action = random_reversals(obs_rgb, goal_rgb, action, end_effector, generator)
        if self.training and cfg.colour_augment:
            obs_rgb, goal_rgb = random_colours(obs_rgb, goal_rgb, generator)
        pick_rc, place_rc = self.grid.to_pixel(action[:, 0:2]), self.grid.to_pixel(action[:, 3:5])
        out = self(obs_rgb, goal_rgb, end_effector, pick_rc=pick_rc)
        map_loss, info = self.loss(out, pick_rc, place_rc)
        return out, action, pick_rc, place_rc, map_loss, info

    def loss(self, out: MapOutput, pick_rc: torch.Tensor, place_rc: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
        """Cross-entropy of both maps against the demonstrated pixels, and the argmax errors (cm)."""
        size = self.map_size
        pick_loss = soft_cross_entropy(out.pick_logits.flatten(1), bilinear_target(pick_rc, size))
        place_loss = soft_cross_entropy(out.place_logits.flatten(1), bilinear_target(place_rc, size))
        with torch.no_grad():
            cm = 100 * self.grid.metres_per_pixel()
            pick_cm = ((refined_argmax(out.pick_logits) - pick_rc).norm(dim=1) * cm).mean().item()
            place_cm = ((refined_argmax(out.place_logits) - place_rc).norm(dim=1) * cm).mean().item()
        return pick_loss + place_loss, {"pick_loss": pick_loss.item(), "place_loss": place_loss.item(),
                                        "pick_cm": pick_cm, "place_cm": place_cm}


class ConditionedTopViewMaps(TopViewMaps):
    """The same maps with a vector for a goal: the U-Net reads the top view of x alone, and its
    features are modulated per channel by the condition c (FiLM: F (1 + gamma(c)) + beta(c),
    zero-initialised), e.g. an end-to-end policy's action query (`agents.baselines.vima`,
    `vima.action_decoder="maps"`). Its config must turn flips, reversals and recolourings off:
    the condition could not follow them."""

    goal_is_image = False

    def __init__(self, cfg: LowLevelConfig, cond_dim: int):
        super().__init__(cfg, image_planes=3)
        self.film = nn.Linear(cond_dim, 2 * self.channels)
        nn.init.zeros_(self.film.weight)
        nn.init.zeros_(self.film.bias)

    def encode(self, obs_rgb: torch.Tensor, cond: torch.Tensor, end_effector: torch.Tensor) -> torch.Tensor:
        check_images(self.cfg, obs_rgb=obs_rgb)
        obs = self.at_map_size(self.top_view(obs_rgb))
        features = self.unet(torch.cat([obs, self.end_effector_planes(end_effector, obs)], dim=1))
        gamma, beta = self.film(cond.to(features.dtype)).chunk(2, dim=1)
        return features * (1 + gamma[:, :, None, None]) + beta[:, :, None, None]
