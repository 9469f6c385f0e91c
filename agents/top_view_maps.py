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

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from agents.config import LowLevelConfig
from agents.low_level_encoders import check_end_effector, check_images
from agents.mirrors import MIRRORS, mirrored, mirrored_pixels
from agents.rotated_crops import crop_pixels, rotated_crops, wrap_angle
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


def random_object_colours(obs_rgb: torch.Tensor, goal_rgb: torch.Tensor, obs_seg: torch.Tensor, goal_seg: torch.Tensor,
                          object_ids, share: float, generator: torch.Generator | None = None):
    """Give every object of a `share` of the samples a new colour, the same in observation and
    subgoal (and every view): its pixels (where the segmentation `obs_seg` / `goal_seg`,
    (B, V, H, W), holds its id; `object_ids` one list per sample) become c + s (p - m), where m is
    the object's mean colour, c a random colour (a random grey level plus a random chroma, often
    small: greys as the table's are drawn too) and s in [0.5, 1.5] scales its texture's contrast.
    The L2 levels give objects textures never seen in their role (a gray or granite block on the
    gray table, a cyan one where only bases were cyan); the maps must find where an object left and
    appeared whatever it looks like, which `random_colours` (one change for the whole image) does
    not teach."""
    return tuple(recolour_objects([(obs_rgb, obs_seg), (goal_rgb, goal_seg)], object_ids, share, generator))


def recolour_objects(groups, object_ids, share: float, generator: torch.Generator | None = None) -> list[torch.Tensor]:
    """`random_object_colours` over any number of image groups of the same samples: `groups` a
    list of (rgb uint8 (B, N, 3, H, W), segmentation (B, N, H, W)); each chosen sample's objects
    get one new colour in every image of every group (m, the object's mean colour, pooled over
    all of them). Returns the recoloured rgb of each group."""
    first = groups[0][0]
    b = first.shape[0]
    device = generator.device if generator is not None else None

    def uniform(*shape):
        return torch.rand(*shape, generator=generator, device=device).to(first.device)

    outs = [rgb.clone() for rgb, _ in groups]
    grey_axis = torch.ones(3, device=first.device) / 3 ** 0.5
    for i in torch.nonzero(uniform(b) < share).flatten().tolist():
        for obj in object_ids[i]:
            where = [seg[i] == obj for _, seg in groups]  # (N, H, W) each
            pixels = torch.cat([rgb[i].permute(0, 2, 3, 1)[w] for (rgb, _), w in zip(groups, where)]).float()
            if not len(pixels):
                continue
            direction = uniform(3) - 0.5
            direction = direction - (direction @ grey_axis) * grey_axis  # chroma: orthogonal to the grey axis
            direction = direction / direction.norm().clamp(min=1e-6)
            colour = 255 * (0.1 + 0.8 * uniform(1)) + 128 * uniform(1) ** 2 * direction
            contrast = 0.5 + uniform(1)
            mean = pixels.mean(dim=0)
            for (images, _), out, w in zip(groups, outs, where):
                hwc = out[i].permute(0, 2, 3, 1)  # a view of out[i]
                new = colour + contrast * (images[i].permute(0, 2, 3, 1)[w].float() - mean)
                hwc[w] = new.round().clamp(0, 255).to(out.dtype)
    return outs


def random_stacks(obs_rgb: torch.Tensor, goal_rgb: torch.Tensor, obs_seg: torch.Tensor, goal_seg: torch.Tensor,
                  object_ids, end_effector: torch.Tensor, share: float, top_view: int,
                  generator: torch.Generator | None = None):
    """Turn a `share` of the pick-and-place samples into placements onto another object: a copy
    of another object of the scene (its pixels in the observation's top view) is laid where the
    moved object lands, in the observation and, under the moved object, in the subgoal; the
    primitive stays as it was. The moved object is the one whose segmentation centroid moves
    most. Without it every demonstrated place is on bare table in the observation, and the
    maps, shown a stack (rearrange's L3 "stack" demand), pick where the top of the stack changed
    (measured on held-out rearrange L3 demos). Only the top view (`top_view`) is changed; a
    sample whose copy would cover the moved object's start is left as it was."""
    b = obs_rgb.shape[0]
    device = generator.device if generator is not None else None
    draw = torch.rand(b, generator=generator, device=device).to(obs_rgb.device)
    pick = torch.rand(b, generator=generator, device=device).to(obs_rgb.device)
    obs_out, goal_out = obs_rgb.clone(), goal_rgb.clone()
    size = obs_rgb.shape[-1]
    for i in torch.nonzero((draw < share) & (end_effector.to(obs_rgb.device) == 0)).flatten().tolist():
        seg_o, seg_g = obs_seg[i, top_view], goal_seg[i, top_view]
        moved = _moved_object(seg_o, seg_g, object_ids[i])
        others = [o for o in object_ids[i] if o != moved and (seg_o == o).any()]
        if moved is None or not others:
            continue
        base = others[min(int(pick[i] * len(others)), len(others) - 1)]
        rc = torch.nonzero(seg_o == base)
        shift = (torch.nonzero(seg_g == moved).float().mean(dim=0) - rc.float().mean(dim=0)).round().long()
        to = rc + shift
        inside = ((to >= 0) & (to < size)).all(dim=1)
        rc, to = rc[inside], to[inside]
        if not len(to) or (seg_o[to[:, 0], to[:, 1]] == moved).any():
            continue
        pixels = obs_rgb[i, top_view][:, rc[:, 0], rc[:, 1]]  # (3, N)
        obs_out[i, top_view][:, to[:, 0], to[:, 1]] = pixels
        under = seg_g[to[:, 0], to[:, 1]] != moved
        goal_out[i, top_view][:, to[under, 0], to[under, 1]] = pixels[:, under]
    return obs_out, goal_out


def _moved_object(seg_o: torch.Tensor, seg_g: torch.Tensor, ids) -> int | None:
    """The object whose segmentation centroid moves most between two (H, W) segmentations."""
    moves = {}
    for obj in ids:
        on_o, on_g = torch.nonzero(seg_o == obj).float(), torch.nonzero(seg_g == obj).float()
        if len(on_o) and len(on_g):
            moves[obj] = float((on_g.mean(dim=0) - on_o.mean(dim=0)).norm())
    return max(moves, key=moves.get) if moves else None


def random_turns_in_place(obs_rgb: torch.Tensor, goal_rgb: torch.Tensor, obs_seg: torch.Tensor, goal_seg: torch.Tensor,
                          object_ids, action: torch.Tensor, end_effector: torch.Tensor, share: float,
                          grid: TopViewGrid, top_view: int, crop_m: float = 0.06,
                          generator: torch.Generator | None = None):
    """Replace a `share` of the pick-and-place samples by a turn in place: the subgoal's top view
    becomes the observation's with the moved object turned by a random angle about the pick
    pixel (its old pixels filled from the subgoal, where it has left), and the primitive picks
    and places at that pixel, yaw1 = yaw0 + the angle. Every demonstrated train-level place is
    away from the pick, so the place map learns never to place where it picked, and a turn in
    place (rearrange's L3 "rotate" demand) puts the place anywhere else (measured on held-out
    rearrange L3 demos). Only the top view (`top_view`) is changed; `grid` is the top view's
    pixel <-> table map. Returns (obs, goal, action)."""
    b = obs_rgb.shape[0]
    device = generator.device if generator is not None else None
    draw = torch.rand(b, generator=generator, device=device).to(obs_rgb.device)
    angles = (2 * torch.rand(b, generator=generator, device=device) - 1).to(obs_rgb.device) * math.pi
    goal_out, action_out = goal_rgb.clone(), action.clone()
    size = obs_rgb.shape[-1]
    side = crop_pixels(crop_m, grid.metres_per_pixel())
    half = side // 2
    for i in torch.nonzero((draw < share) & (end_effector.to(obs_rgb.device) == 0)).flatten().tolist():
        seg_o, seg_g = obs_seg[i, top_view], goal_seg[i, top_view]
        moved = _moved_object(seg_o, seg_g, object_ids[i])
        if moved is None:
            continue
        centre = grid.to_pixel(action[i:i + 1, 0:2].float())[0].round()
        r, c = int(centre[0]), int(centre[1])
        if not (half <= r < size - half and half <= c < size - half):
            continue
        obs_top = obs_rgb[i, top_view].float()
        mask = (seg_o == moved).float()
        turned = rotated_crops(torch.cat([obs_top, mask[None]])[None], centre[None], angles[i:i + 1, None], side)[0, 0]
        goal_top = torch.where(mask.bool(), goal_rgb[i, top_view].float(), obs_top)  # the object taken away
        window = goal_top[:, r - half:r + half + 1, c - half:c + half + 1]
        on = turned[3] > 0.5
        window[:, on] = turned[:3, on]
        goal_out[i, top_view] = goal_top.round().clamp(0, 255).to(goal_out.dtype)
        xy = grid.to_table(centre[None].to(action.dtype))[0]
        action_out[i, [0, 1, 3, 4]] = torch.stack([xy[0], xy[1], xy[0], xy[1]]).to(action.dtype)
        action_out[i, 5] = wrap_angle(action[i, 2] + angles[i]).to(action.dtype)
    return obs_rgb, goal_out, action_out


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

    def without_failed_picks(self, pick_logits: torch.Tensor, failed_picks: torch.Tensor | None) -> torch.Tensor:
        """`pick_logits` (B, H, W) masked within `cfg.failed_pick_radius_m` of each of `failed_picks`
        (B, K, 2) table x, y (NaN rows: none), the picks that failed on this very scene; a sample
        whose every workspace pixel would be masked keeps its logits."""
        radius = self.cfg.failed_pick_radius_m
        if failed_picks is None or failed_picks.shape[1] == 0 or radius <= 0:
            return pick_logits
        rc = self.grid.to_pixel(failed_picks.to(pick_logits.device, torch.float32))  # NaN stays NaN
        pixels = torch.arange(self.map_size, device=pick_logits.device, dtype=rc.dtype)
        d2 = ((pixels[:, None] - rc[..., 0, None, None]) ** 2 + (pixels[None, :] - rc[..., 1, None, None]) ** 2)
        near = (d2 <= (radius / self.grid.metres_per_pixel()) ** 2).any(dim=1)  # (B, H, W)
        keep = (self.grid.mask & ~near).flatten(1).any(dim=1)[:, None, None]
        return pick_logits.masked_fill(near & keep, MASKED)

    def forward(self, obs_rgb, goal_rgb, end_effector, pick_rc: torch.Tensor | None = None,
                failed_picks: torch.Tensor | None = None) -> MapOutput:
        """The maps; the place stream is given `pick_rc` (teacher forcing) or the predicted pick,
        the best away from `failed_picks` (`without_failed_picks`). With `cfg.test_flips`, when
        not training, the scene is read with its mirror images about the workspace's axes (the
        mirrors `random_flips` trains on, `MIRRORS`) in one batch, the place stream of each given
        the pick mirrored the same way, and each map is the mean of the readings' log-softmaxes
        brought back to the scene's frame (`mirror_mean`): a pick or place only one mirror image's
        reading favours is outvoted by the others. The features are those of the scene as it is."""
        mirrors = MIRRORS if self.cfg.test_flips and not self.training else ((),)
        b, n = obs_rgb.shape[0], len(mirrors)
        obs_m = torch.cat([mirrored(obs_rgb, dims) for dims in mirrors])
        goal_m = torch.cat([mirrored(goal_rgb, dims) for dims in mirrors])
        end_effector = check_end_effector(end_effector.to(obs_rgb.device), b, self.cfg.num_end_effectors)
        features = self.encode(obs_m, goal_m, end_effector.repeat(n))
        pick_logits = self.without_failed_picks(self.mirror_mean(self.pick(features)[:, 0], mirrors), failed_picks)
        if pick_rc is None:
            pick_rc = refined_argmax(pick_logits)
        pick_rc_m = torch.cat([mirrored_pixels(pick_rc, dims, self.map_size) for dims in mirrors])
        place_logits = self.mirror_mean(self.place_logits(features, pick_rc_m), mirrors)
        return MapOutput(features[:b], pick_logits, pick_rc, place_logits, self.top_view(obs_rgb),
                         self.top_view(goal_rgb) if self.goal_is_image else None)

    def mirror_mean(self, logits_m: torch.Tensor, mirrors: tuple[tuple[int, ...], ...]) -> torch.Tensor:
        """Maps (n B, H, W) read on the `mirrors` of a batch -> (B, H, W) in its frame, masked: the
        one reading as it is, or the mean of the readings' log-softmaxes, each flipped back."""
        if len(mirrors) == 1:
            return self._masked(logits_m)
        parts = [mirrored(part, dims) for part, dims in zip(logits_m.split(logits_m.shape[0] // len(mirrors)), mirrors)]
        logp = torch.stack([part.flatten(1).log_softmax(dim=-1) for part in parts]).mean(dim=0)
        return self._masked(logp.view_as(parts[0]))

    def reverse_checked(self, obs_rgb, goal_rgb, end_effector, out: MapOutput, place_rc: torch.Tensor):
        """(pick_rc, place_rc): the maps' pick and place, or the two swapped where the pick map read
        both ways prefers the swap: the pair (a, b) scores log P(pick a | x, g) + log P(pick b | g, x),
        the subgoal-to-observation reading (the pick-and-place played backwards, as
        `random_reversals` trains it) picking where the forward one places. A head that takes the
        object's new place for where it left (measured on held-out L3 demos, 3-8 % of primitives)
        is then overruled by the other reading. Pushes are kept as read (a push is not reversible)."""
        back = self(goal_rgb, obs_rgb, end_effector)

        def logp(logits, rc):
            lp = logits.flatten(1).log_softmax(dim=-1).view_as(logits)[:, None]
            return sample_features(lp, self.grid, rc[:, None])[:, 0, 0]

        pick_rc = out.pick_rc
        kept = logp(out.pick_logits, pick_rc) + logp(back.pick_logits, place_rc)
        swapped = logp(out.pick_logits, place_rc) + logp(back.pick_logits, pick_rc)
        swap = ((swapped > kept) & (end_effector.to(pick_rc.device) == 0))[:, None]
        return torch.where(swap, place_rc, pick_rc), torch.where(swap, pick_rc, place_rc)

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
    `vima.action_decoder="maps"`). Its config must turn flips, reversals and recolourings off
    (and `test_flips`): the condition could not follow them."""

    goal_is_image = False

    def __init__(self, cfg: LowLevelConfig, cond_dim: int):
        if cfg.test_flips:
            raise ValueError("low_level.test_flips mirrors the scene, which a vector condition cannot follow: "
                             "set it false for maps conditioned on a vector")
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
