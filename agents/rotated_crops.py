"""The object's turn read by matching rotated crops, as Transporter Networks' place stream.

A turn-bin classifier on features (the `bins` turn of `agents.heads.gcbc`) can only predict the
turns its training set showed: a bin never demonstrated is never chosen, so the L3 levels' novel
"rotate it N degrees" demands fail however clearly the subgoal shows the turned object. Matching
is equivariant by construction instead (Zeng et al. 2020): the observation's crop around the pick
is turned by every candidate angle and compared with the subgoal's crop around the place,

    logit_k = < phi_q(turn_k(crop of x at the pick)), phi_k(crop of g at the place) >

so the network only has to learn features that tell an object's orientation apart; which angle
matches is geometry. Trained on turns near 0, every other angle is a negative, and the query
encoder sees the object at every turn; `MapTurn` also turns the subgoal's crop of a share of the
samples by a random angle (`LowLevelConfig.turn_augment`), so that the key encoder does too and
every turn is a target. Both crops show only the pixels that changed
between x and g (`cotd_maniskill.residual.rgb_changed`, the project's one rule), with the changed
mask as a fourth channel: what moved is the object, seen in its own colours at both ends, while
what stayed (a container's walls around it, which turn with the crop but not in the scene, and
the floors it left and reached, of different colours) is blanked; it would otherwise teach a
shortcut (walls aligned = no turn) that fails on every novel turn. (An object turned in place
keeps part of its core unchanged, which the mask blanks too; `LowLevelConfig.turn_mask_grow_px`
grows the mask by a few pixels to show it. And there the one changed mask both crops show is the
same region at both ends, which matches itself best unturned: `LowLevelConfig.turn_in_place_m`
shows instead, where the pick and place are that close, the disc the change spans around its
centroid, as both the pixels shown and the mask channel: the object entire at both ends, and a
mask that no turn changes.) A symmetric object matches at
each of its symmetries, which all solve the task. Crops are taken in table metres through the top
camera's map (`cotd_maniskill.top_view`: a pixel step is minus a table step along both axes, a
point reflection, which commutes with rotations), and a disc mask drops the corners a turn brings
in.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from agents.mirrors import MIRRORS, mirrored, mirrored_pixels
from cotd_maniskill.residual import rgb_changed


def wrap_angle(a: torch.Tensor) -> torch.Tensor:
    """Angles to [-pi, pi)."""
    return torch.remainder(a + math.pi, 2 * math.pi) - math.pi


class YawBins:
    """`bins` equal bins around a circle of `period` (2 pi, or pi for a grasp), bin i centred on
    i * period / bins, so that no turn and quarter turns fall on a centre: the index of an angle,
    the angle of a (possibly fractional) bin (in [-period / 2, period / 2))."""

    def __init__(self, bins: int, period: float):
        self.bins, self.period = bins, period

    def index(self, angle: torch.Tensor) -> torch.Tensor:
        return torch.round(angle / (self.period / self.bins)).long().remainder(self.bins)

    def angle(self, index: torch.Tensor) -> torch.Tensor:
        a = index.to(torch.float32) * (self.period / self.bins)
        return torch.remainder(a + self.period / 2, self.period) - self.period / 2

    @torch.no_grad()
    def mean_error_deg(self, logits: torch.Tensor, angle: torch.Tensor) -> float:
        """The mean |argmax bin's angle - angle| (degrees, wrapped) over a batch of logits (B, bins)."""
        return wrap_angle(self.angle(logits.argmax(dim=1)) - angle).abs().mean().item() * 180 / math.pi


def crop_pixels(radius_m: float, metres_per_pixel: float) -> int:
    """The odd side (pixels) of a crop reaching `radius_m` from its centre pixel."""
    return 2 * max(1, math.ceil(radius_m / metres_per_pixel)) + 1


def rotated_crops(images: torch.Tensor, centre_rc: torch.Tensor, angles: torch.Tensor, side: int) -> torch.Tensor:
    """Crops (B, K, C, side, side) of `images` (B, C, H, W) around the continuous pixels
    `centre_rc` (B, 2), the content turned counter-clockwise seen from above by each of `angles`
    radians, (K,) for every sample or (B, K) per sample: crop pixel offset d shows the source at
    centre + R(-angle) d (offsets in (row, col), which the top view maps to (x, y) by a point
    reflection), so an object at yaw `a` in the source appears at yaw `a + angle`. Bilinear;
    outside the image reads as zero."""
    b, c, h, w = images.shape
    angles = angles.expand(b, -1) if angles.dim() == 1 else angles
    k = angles.shape[1]
    half = side // 2
    steps = torch.arange(-half, half + 1, device=images.device, dtype=images.dtype)
    dr, dc = torch.meshgrid(steps, steps, indexing="ij")  # (S, S)
    cos, sin = angles.to(images.dtype).cos()[..., None, None], angles.to(images.dtype).sin()[..., None, None]
    src_r = dr * cos + dc * sin  # R(-angle) applied to (dr, dc) read as (x, y)
    src_c = -dr * sin + dc * cos  # (B, K, S, S)
    rows = centre_rc[:, 0, None, None, None].to(images.dtype) + src_r  # (B, K, S, S)
    cols = centre_rc[:, 1, None, None, None].to(images.dtype) + src_c
    grid = torch.stack([(cols + 0.5) / w * 2 - 1, (rows + 0.5) / h * 2 - 1], dim=-1)  # x = col, y = row
    out = F.grid_sample(images, grid.reshape(b, k * side, side, 2), mode="bilinear", padding_mode="zeros",
                        align_corners=False)  # (B, C, K * S, S)
    return out.reshape(b, c, k, side, side).transpose(1, 2)


def disc_mask(side: int) -> torch.Tensor:
    """(side, side) 1 inside the crop's inscribed disc, 0 in the corners a turn brings in."""
    steps = torch.arange(side, dtype=torch.float32) - side // 2
    return ((steps[:, None] ** 2 + steps[None, :] ** 2) <= (side / 2) ** 2).float()


def _encoder(cin: int, width: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, width, 3, padding=1), nn.Mish(), nn.Conv2d(width, width, 3, padding=1),
                         nn.Mish(), nn.Conv2d(width, width, 3, padding=1))


class RotatedCropTurn(nn.Module):
    """Turn logits (B, K) over the angles `angles` (K,) by matching the observation's crop at the
    pick, turned by each angle, with the subgoal's crop at the place (see the module docstring)."""

    def __init__(self, angles: torch.Tensor, side: int, width: int = 32, centre_on_change: bool = False,
                 mask_grow: int = 0, in_place_px: float = 0.0):
        super().__init__()
        self.side, self.centre_on_change, self.mask_grow = side, centre_on_change, mask_grow
        self.in_place_px = in_place_px
        self.register_buffer("angles", angles.float(), persistent=False)
        self.register_buffer("mask", disc_mask(side), persistent=False)
        self.query = _encoder(4, width)
        self.key = _encoder(4, width)
        self.scale = nn.Parameter(torch.tensor(1.0 / math.sqrt(width * side)))

    def forward(self, obs: torch.Tensor, goal: torch.Tensor, pick_rc: torch.Tensor, place_rc: torch.Tensor,
                goal_turn: torch.Tensor | None = None):
        """obs, goal: top views (B, 3, H, W) in [-1, 1]; pick_rc, place_rc: (B, 2) continuous
        pixels (moved to `changed_centroid`s with `centre_on_change`); `goal_turn` (B,) radians
        turns the subgoal's crop (training: a turn the data never showed, which adds to the target)."""
        b, k, s = obs.shape[0], self.angles.shape[0], self.side
        changed = rgb_changed(obs, goal, levels_per_unit=127.5)[:, None].to(obs.dtype)
        in_place = (pick_rc - place_rc).norm(dim=1) < self.in_place_px  # the maps' own pixels
        if self.centre_on_change:
            pick_rc, place_rc = (changed_centroid(changed[:, 0], rc, s // 2) for rc in (pick_rc, place_rc))
        changed = grown(changed, self.mask_grow)
        if in_place.any():  # both crops about one centre, the disc in the middle of both: no turn changes it
            place_rc = torch.where(in_place[:, None], pick_rc, place_rc)
            disc = change_disc(changed[:, 0], pick_rc, s // 2)[:, None].to(obs.dtype)
            changed = torch.where(in_place[:, None, None, None], disc, changed)
        q = rotated_crops(torch.cat([obs * changed, changed], dim=1), pick_rc, self.angles, s)  # what left the pick
        q = q.reshape(b * k, 4, s, s)
        goal_turn = torch.zeros(b, device=obs.device) if goal_turn is None else goal_turn
        key = rotated_crops(torch.cat([goal * changed, changed], dim=1), place_rc, goal_turn[:, None], s)[:, 0]
        fq = self.query(q * self.mask).reshape(b, k, -1, s, s) * self.mask
        fk = self.key(key * self.mask) * self.mask
        return self.scale * (fq * fk[:, None]).sum(dim=(2, 3, 4))


def grown(mask: torch.Tensor, pixels: int) -> torch.Tensor:
    """A (B, 1, H, W) 0/1 mask grown by `pixels` in every direction (a square neighbourhood): an
    object turned in place keeps part of its core unchanged; grown, the mask shows it too."""
    return mask if pixels <= 0 else F.max_pool2d(mask, 2 * pixels + 1, stride=1, padding=pixels)


def change_disc(changed: torch.Tensor, centre_rc: torch.Tensor, radius: float) -> torch.Tensor:
    """(B, H, W) bool: the disc around `centre_rc` (B, 2) out to the farthest pixel of `changed`
    (B, H, W) within `radius` pixels of it, plus half a pixel; empty where none changed. For an
    object turned in place, centred on the change's centroid: the whole object, its unchanged
    core too, and the table just around it."""
    h, w = changed.shape[-2:]
    rows = torch.arange(h, device=centre_rc.device, dtype=centre_rc.dtype)[None, :, None]
    cols = torch.arange(w, device=centre_rc.device, dtype=centre_rc.dtype)[None, None, :]
    dist = ((rows - centre_rc[:, 0, None, None]) ** 2 + (cols - centre_rc[:, 1, None, None]) ** 2).sqrt()
    reach = torch.where(changed.bool() & (dist <= radius), dist, torch.full_like(dist, -1.0)).amax(dim=(1, 2))
    return dist <= (reach + 0.5)[:, None, None]


def changed_centroid(changed: torch.Tensor, rc: torch.Tensor, radius: float) -> torch.Tensor:
    """The centroid (B, 2) of the changed pixels `changed` (B, H, W) within `radius` pixels of
    `rc` (B, 2): where an object left or appeared, it is the centre of its footprint, a point of
    the object itself, so both crops turn about the same body point; `rc` where none changed."""
    h, w = changed.shape[-2:]
    rows = torch.arange(h, device=rc.device, dtype=rc.dtype)[None, :, None]
    cols = torch.arange(w, device=rc.device, dtype=rc.dtype)[None, None, :]
    near = (rows - rc[:, 0, None, None]) ** 2 + (cols - rc[:, 1, None, None]) ** 2 <= radius ** 2
    weight = changed.to(rc.dtype) * near
    mass = weight.sum(dim=(1, 2))
    centre = torch.stack([(weight * rows).sum(dim=(1, 2)), (weight * cols).sum(dim=(1, 2))], dim=1)
    centre = centre / mass.clamp_min(1)[:, None]
    return torch.where(mass[:, None] > 0, centre, rc)


def refined_bin(logits: torch.Tensor) -> torch.Tensor:
    """The continuous bin (B,) of the peak of circular logits (B, K): the argmax moved by the
    vertex of the parabola through it and its two neighbours (at most half a bin)."""
    k = logits.shape[1]
    best = logits.argmax(dim=1)
    at = lambda i: logits.gather(1, (i % k)[:, None])[:, 0]
    left, mid, right = at(best - 1), at(best), at(best + 1)
    curvature = left - 2 * mid + right
    offset = torch.where(curvature < 0, 0.5 * (left - right) / curvature.clamp(max=-1e-12), torch.zeros_like(mid))
    return best.to(logits.dtype) + offset.clamp(-0.5, 0.5)


class MapTurn(RotatedCropTurn):
    """The turn reader of a map head (`agents.top_view_maps.TopViewMaps`, both `gcbc` and `dp`
    with `cfg.turn="rotated-crops"`): `RotatedCropTurn` over `cfg.yaw_bins` bins of the circle,
    on the maps' top views as rendered (`maps.image_grid`, which may be finer than the maps),
    crops of radius `cfg.turn_crop_m`; trained by cross-entropy, the subgoal's crop of a
    `cfg.turn_augment` share of the samples turned by a random bin; centred as `cfg.turn_centre`
    says."""

    def __init__(self, cfg, maps):
        if not maps.goal_is_image:
            raise ValueError("low_level.turn='rotated-crops' matches crops of the subgoal image; these maps "
                             "are conditioned on a vector: use turn='bins'")
        self.bins = YawBins(cfg.yaw_bins, 2 * math.pi)
        super().__init__(self.bins.angle(torch.arange(cfg.yaw_bins)),
                         crop_pixels(cfg.turn_crop_m, maps.image_grid.metres_per_pixel()),
                         centre_on_change=cfg.turn_centre == "changed-centroid", mask_grow=cfg.turn_mask_grow_px,
                         in_place_px=cfg.turn_in_place_m / maps.image_grid.metres_per_pixel())
        self.augment = cfg.turn_augment
        self.read_offset = math.radians(cfg.turn_read_offset_deg)
        self.test_flips = cfg.turn_test_flips
        self.image_size = cfg.image_size
        self.image_pixels = maps.image_pixels

    def logits(self, out, pick_rc: torch.Tensor, place_rc: torch.Tensor, goal_turn: torch.Tensor | None = None):
        """Turn logits (B, K) for a `MapOutput` at map pixels pick_rc, place_rc (B, 2)."""
        return self(out.obs_top, out.goal_top, self.image_pixels(pick_rc), self.image_pixels(place_rc), goal_turn)

    def loss(self, out, pick_rc: torch.Tensor, place_rc: torch.Tensor, turn: torch.Tensor, generator=None):
        """Cross-entropy against the demonstrated turn (B,) radians (plus the random goal turn in
        training), and the argmax's mean error in degrees."""
        goal_turn = None
        if self.training and self.augment > 0:
            n, device = turn.shape[0], turn.device
            u = torch.rand(n, generator=generator).to(device)
            bins = torch.randint(0, self.bins.bins, (n,), generator=generator).to(device)
            goal_turn = torch.where(u < self.augment, self.bins.angle(bins), torch.zeros(n, device=device))
            turn = wrap_angle(turn + goal_turn)
        logits = self.logits(out, pick_rc, place_rc, goal_turn)
        return F.cross_entropy(logits, self.bins.index(turn)), self.bins.mean_error_deg(logits, turn)

    def read(self, out, pick_rc: torch.Tensor, place_rc: torch.Tensor) -> torch.Tensor:
        """The turn (B,) radians: matching scores vary smoothly with the angle, so the peak is refined.
        With `read_offset` the subgoal's crop is turned by it too and the turn read less it: then
        no candidate meets an unresampled crop (bilinear resampling blurs every turned crop but the
        unturned one, which otherwise favours reading no turn at all)."""
        offset = torch.full((pick_rc.shape[0],), self.read_offset, device=pick_rc.device)
        if self.test_flips:
            logits = self.mirror_averaged_logits(out, pick_rc, place_rc, offset)
        else:
            logits = self.logits(out, pick_rc, place_rc, offset if self.read_offset else None)
        return wrap_angle(self.bins.angle(refined_bin(logits)) - offset)

    def mirror_averaged_logits(self, out, pick_rc: torch.Tensor, place_rc: torch.Tensor, offset: torch.Tensor):
        """Turn log-probabilities (B, K) averaged over the scene's four mirror images
        (`cfg.turn_test_flips`; `agents.mirrors`, as `cfg.test_flips` averages the maps): a mirror
        about one axis reverses the sense of a turn, so its bin k is the scene's bin -k, and its
        subgoal crop is turned by -offset for the offset to mean the same turn."""
        k, size = self.bins.bins, self.image_size
        pick_px, place_px = self.image_pixels(pick_rc), self.image_pixels(place_rc)
        logps = []
        for dims in MIRRORS:
            sense = -1 if len(dims) == 1 else 1
            logits = self(mirrored(out.obs_top, dims), mirrored(out.goal_top, dims),
                          mirrored_pixels(pick_px, dims, size), mirrored_pixels(place_px, dims, size), sense * offset)
            logps.append(logits.log_softmax(dim=1)[:, (sense * torch.arange(k, device=logits.device)) % k])
        return torch.stack(logps).mean(dim=0)
