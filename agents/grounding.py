"""Grounding maps: where the object that moves next is, and where it goes, over the top view
(a departure from the reference, `grounding.enabled`; off in the `paper` preset).

The reference's semantic alignment module has to get "which object moves next and where" out of
a single vector z_align; at CPU scale it does not (docs/results.md#the-alignment-stage-on-pick-in-order:
its mask decoder predicts the same map for every sample). This module answers the question
densely, where fully convolutional networks learn it from a few hundred samples:

1. **Templates.** A small U-Net gives unit-norm per-pixel features of the top views of x_0, of
   the current image x and of every prompt image (in reading order, at most `max_assets`). A
   prompt image's template is the mean feature over its objects' pixels (the assets' stored
   segmentation ids); its cosine similarity with every pixel of x and of x_0 is a map of where
   that object is now and where it was at the start. Scene images ("... to this setup
   {scene}") are rendered by the same camera, so their own object mask is a third map: where
   the objects go. These 3 x `max_assets` prior maps are the same whatever the task.
2. **Context.** The prompt's bag of words (hashed into `text_buckets`), which prompt slots are
   filled, and the number of subgoals drawn so far (0 for the first step: this is what tells
   the first step of a "... then restore" chain from its last, whose images are equal) give a
   context vector. A pointer reads it into a softmax over the prior maps, once for the source
   and once for the destination (e.g. "the slot of container k" at step k). The priors that
   cover the demonstrated target (`pointer_coverage`) are its target with
   `pointer_loss_weight`, and its hit on them is logged at every weight.
3. **Maps.** A U-Net over [x_0, x, x - x_0, the priors, the two pointed priors, the context
   broadcast over the pixels] gives the source and destination logits over the pixels and, from
   its pooled features and the context, whether the chain is done. With
   `destination_from_source` the destination also reads where the source object appears in
   the prompt's scene images and in x_0: the mean feature of x under the source map, matched
   against their pixels (Transporter's place conditioned on the pick; in training the
   demonstrated source stands in for the predicted one).

Trained in the alignment stage (`AlignmentModel.forward`) by cross-entropy against the
segmentation of the objects that moved between consecutive keyframes (`grounding_targets`);
at test time it sees only images, the prompt and the subgoal count. The planner takes
`planner_maps` (each map's softmax over the pixels, scaled to a peak of 1) as two input channels.
"""

from __future__ import annotations

import re
import zlib
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from agents.config import GroundingConfig
from agents.layers import mlp
from agents.top_view_maps import TopViewUNet

WORD = re.compile(r"[a-z]+")
#: Side of the crop around a prompt image's objects from which its template is read (pixels at
#: the grounding resolution; the rest of a prompt image is empty table).
TEMPLATE_CROP = 32
#: The share of an object's pixels that must be new (or gone) for it to count as moved.
MOVED_SHARE = 0.5
#: Channels the context vector is broadcast into at the maps' U-Net input.
CONTEXT_CHANNELS = 4


@dataclass
class PromptSlots:
    """The prompt images of a batch as the grounding module reads them: top views `rgb`
    (B, A, 3, H, W) uint8, their objects' pixels `mask` (B, A, H, W) bool, `filled` (B, A) bool,
    `scene` (B, A) bool (a scene image, drawn by the observation's camera), and the prompt's
    words as hashed buckets (`words`, flat, with `offsets` per sample, for `nn.EmbeddingBag`);
    `seg` (B, A, H, W) the images' segmentation ids (the scene's own ids)."""

    rgb: torch.Tensor
    mask: torch.Tensor
    filled: torch.Tensor
    scene: torch.Tensor
    words: torch.Tensor
    offsets: torch.Tensor
    seg: torch.Tensor


def _array(value) -> torch.Tensor:
    return value if isinstance(value, torch.Tensor) else torch.as_tensor(np.asarray(value))


def prompt_slots(prompts: Sequence[Mapping[str, Any]], cfg: GroundingConfig, device=None) -> PromptSlots:
    """Read a batch of prompts (`sample["prompt"]` of the dataset: segments in reading order and
    assets with rgb / segmentation (V, ...) and segmentation_ids) into `PromptSlots`."""
    a_max, size, v = cfg.max_assets, cfg.image_size, cfg.top_view_index
    b = len(prompts)
    rgb = torch.zeros(b, a_max, 3, size, size, dtype=torch.uint8)
    mask = torch.zeros(b, a_max, size, size, dtype=torch.bool)
    seg_ids = torch.zeros(b, a_max, size, size, dtype=torch.long)
    filled = torch.zeros(b, a_max, dtype=torch.bool)
    scene = torch.zeros(b, a_max, dtype=torch.bool)
    words: list[int] = []
    offsets: list[int] = []
    for i, prompt in enumerate(prompts):
        segments, assets = list(prompt["segments"]), prompt.get("assets", {})
        names = list(dict.fromkeys(name for kind, name in segments if kind == "image"))
        if len(names) > a_max:
            raise ValueError(f"a prompt with {len(names)} images ({names}) exceeds grounding.max_assets={a_max}")
        for j, name in enumerate(names):
            if name not in assets:
                raise KeyError(f"prompt image {{{name}}} has no asset; assets: {sorted(assets)}")
            asset = assets[name]
            image = _array(asset["rgb"])[v]
            seg = _array(asset["segmentation"])[v]
            if tuple(image.shape) != (3, size, size):
                raise ValueError(f"prompt image {{{name}}}: top view {tuple(image.shape)}, the grounding module "
                                 f"was made for (3, {size}, {size}) (grounding.image_size)")
            ids = torch.tensor([int(k) for k in asset.get("segmentation_ids", {})], dtype=torch.long)
            rgb[i, j] = image.to(torch.uint8)
            mask[i, j] = torch.isin(seg.long(), ids)
            seg_ids[i, j] = seg.long()
            filled[i, j] = True
            scene[i, j] = asset.get("kind") == "scene"
        text = " ".join(piece for kind, piece in segments if kind == "text").lower()
        offsets.append(len(words))
        words.extend(zlib.crc32(w.encode()) % cfg.text_buckets for w in WORD.findall(text))
    return PromptSlots(rgb.to(device), mask.to(device), filled.to(device), scene.to(device),
                       torch.tensor(words, dtype=torch.long, device=device),
                       torch.tensor(offsets, dtype=torch.long, device=device), seg_ids.to(device))


def grounding_targets(seg_from: torch.Tensor, seg_to: torch.Tensor, objects: Sequence[Mapping[int, Any]],
                      min_pixels: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """What moved between two keyframes, from their top-view segmentations (B, H, W): an object
    (an id of the sample's `objects`) moved if at least `min_pixels` of its pixels differ and at
    least `MOVED_SHARE` of its pixels after (or before) are new (or gone): an object that was only
    covered or uncovered by another one (a container the moved object leaves or lands on) keeps
    most of its pixels. Returns the source (its pixels before, (B, H, W) bool), the destination
    (its pixels after) and `valid` (B,) (something moved and is visible in both)."""
    source = torch.zeros(seg_from.shape, dtype=torch.bool, device=seg_from.device)
    destination = torch.zeros_like(source)
    for i, table in enumerate(objects):
        for key in moved_objects(seg_from[i], seg_to[i], table, min_pixels):
            source[i] |= seg_from[i] == key
            destination[i] |= seg_to[i] == key
    valid = source.flatten(1).any(1) & destination.flatten(1).any(1)
    return source, destination, valid


def moved_objects(seg_from: torch.Tensor, seg_to: torch.Tensor, objects: Mapping[int, Any],
                  min_pixels: int) -> list[int]:
    """The ids of `objects` that moved between two top-view segmentations (H, W), by the rule of
    `grounding_targets`."""
    moved = []
    for key in objects:
        before, after = seg_from == int(key), seg_to == int(key)
        new, gone = int((after & ~before).sum()), int((before & ~after).sum())
        share = max(new / max(int(after.sum()), 1), gone / max(int(before.sum()), 1))
        if new + gone >= min_pixels and share >= MOVED_SHARE:
            moved.append(int(key))
    return moved


def moves_by_step(episode: torch.Tensor, objects: Mapping[int, Any], min_pixels: int) -> list[list[int]]:
    """The ids of `objects` moved at each step 1..K of an episode, from the top-view
    segmentations (K + 1, H, W) of its keyframes x_0..x_K (`moved_objects`' rule)."""
    return [moved_objects(episode[j - 1], episode[j], objects, min_pixels) for j in range(1, episode.shape[0])]


def move_phases(moved_at: Sequence[Sequence[int]]) -> list[int]:
    """The phase (0, 1, ...) of each step 1..K, from what each step moved (`moves_by_step`):
    phases split the episode's moves greedily from the start where an object would move a
    second time ("... then restore" moves each object again; a final demand moves one a third
    time)."""
    phases, phase, in_phase = [], 0, set()
    for moved in moved_at:
        if any(key in in_phase for key in moved):
            phase, in_phase = phase + 1, set()
        in_phase.update(moved)
        phases.append(phase)
    return phases


def frame_phases(phases: Sequence[int], frame: int) -> tuple[int, int]:
    """`grounding.progress="phase"`: at keyframe x_frame of an episode whose steps 1..K have
    `phases` (`move_phases`), (the phase of the step that led to x_frame, 0 at x_0; that of the
    step from x_frame, the last step's at x_K), each clipped to 1: 0 "the first phase", 1 "a
    later one"."""
    before = phases[frame - 1] if frame >= 1 else 0
    after = phases[frame] if frame < len(phases) else phases[-1] if phases else 0
    return min(before, 1), min(after, 1)


def unordered_next_moves(episode: torch.Tensor, frame: int, objects: Mapping[int, Any], min_pixels: int
                         ) -> dict[int, tuple[torch.Tensor, torch.Tensor]]:
    """`grounding.source_any_unplaced`: the moves the demonstration could equally make next from
    keyframe `frame`, from the top-view segmentations (K + 1, H, W) of all its keyframes x_0..x_K:
    {object id: (its pixels in x_frame, its pixels after its move)} for every object it moves in
    the rest of the current phase (`move_phases`), less those whose landing another object that
    the episode moves occupies in x_frame (a distractor on its goal must go first; an object that
    never moves, a container, is a place to land in, not an obstacle)."""
    now = episode[frame]
    moved_at = moves_by_step(episode, objects, min_pixels)
    phases = move_phases(moved_at)
    moves: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}
    for j in range(frame + 1, len(moved_at) + 1):
        if phases[j - 1] != phases[frame]:
            break
        for key in moved_at[j - 1]:
            moves[key] = (now == key, episode[j] == key)
    movers = sorted({key for moved in moved_at for key in moved})
    others = torch.isin(now, torch.tensor(movers, dtype=now.dtype, device=now.device))
    return {key: (before, after) for key, (before, after) in moves.items()
            if int((after & others & (now != key)).sum()) < min_pixels}


def _image(x: torch.Tensor) -> torch.Tensor:
    return x.float() / 127.5 - 1.0


class GroundingNet(nn.Module):
    """See the module docstring. `forward(x0, x, subgoals, slots) -> {"source", "destination"
    (B, H, W) logits, "done" (B,) logit}`; x0 / x are uint8 (B, V, 3, H, W) (the top view is read)."""

    def __init__(self, cfg: GroundingConfig):
        super().__init__()
        self.cfg = cfg
        a, d = cfg.max_assets, cfg.context_dim
        self.features = TopViewUNet(3, cfg.feature_channels)
        self.feature_out = nn.Conv2d(cfg.feature_channels[0], cfg.feature_channels[0], 1)
        self.log_scale = nn.Parameter(torch.tensor(float(np.log(5.0))))
        self.words = nn.EmbeddingBag(cfg.text_buckets, d, mode="mean")
        # progress "phase": 2 x phase (0 first, 1 later) + whether any subgoal was drawn
        self.steps = nn.Embedding(cfg.max_steps if cfg.progress == "count" else 4, d)
        self.context = mlp([2 * d + 2 * a, 2 * d, d])
        self.pointer = nn.Linear(d, 2 * 3 * a)
        self.context_planes = nn.Linear(d, CONTEXT_CHANNELS)
        self.trunk = TopViewUNet(9 + 3 * a + 2 + CONTEXT_CHANNELS, cfg.channels)
        self.maps_out = nn.Conv2d(cfg.channels[0], 2, 1)
        self.done_out = mlp([2 * cfg.channels[0] + d, 2 * d, 1])
        if cfg.progress == "phase":
            self.phase_out = mlp([2 * cfg.channels[0] + d, 2 * d, 1])
        if cfg.destination_from_source:
            # reads the trunk beside 3 maps: the source's match in the scene images and in x_0, the source map
            self.destination_head = nn.Sequential(nn.Conv2d(cfg.channels[0] + 3, cfg.channels[0], 3, padding=1),
                                                  nn.GELU(), nn.Conv2d(cfg.channels[0], 1, 1))

    def top(self, images: torch.Tensor) -> torch.Tensor:
        size = self.cfg.image_size
        if images.dtype != torch.uint8 or images.ndim != 5 or tuple(images.shape[-3:]) != (3, size, size):
            raise ValueError(f"expected uint8 images (B, V, 3, {size}, {size}) (grounding.image_size), got "
                             f"{images.dtype} {tuple(images.shape)}")
        return images[:, self.cfg.top_view_index]

    def pixel_features(self, images: torch.Tensor) -> torch.Tensor:
        """uint8 (N, 3, H, W) -> unit-norm features (N, C, H, W)."""
        return F.normalize(self.feature_out(self.features(_image(images))), dim=1)

    def templates(self, slots: PromptSlots) -> torch.Tensor:
        """(B, A, C) unit-norm templates of the prompt images (0 for empty slots): the mean
        feature over each image's object pixels, read from a `TEMPLATE_CROP` crop around them."""
        b, a = slots.filled.shape
        filled = slots.filled.flatten()
        rgb, mask = slots.rgb.flatten(0, 1)[filled], slots.mask.flatten(0, 1)[filled]
        size, crop = rgb.shape[-1], min(TEMPLATE_CROP, rgb.shape[-1])
        crops_rgb, crops_mask = [], []
        for image, m in zip(rgb, mask):
            rows, cols = m.any(1).nonzero(), m.any(0).nonzero()
            centre = ((int(rows.min()) + int(rows.max())) // 2, (int(cols.min()) + int(cols.max())) // 2) if len(rows) \
                else (size // 2, size // 2)
            r0, c0 = (min(max(c - crop // 2, 0), size - crop) for c in centre)
            crops_rgb.append(image[:, r0:r0 + crop, c0:c0 + crop])
            crops_mask.append(m[r0:r0 + crop, c0:c0 + crop])
        out = torch.zeros(b * a, self.feature_out.out_channels, device=rgb.device)
        if crops_rgb:
            feats = self.pixel_features(torch.stack(crops_rgb))
            m = torch.stack(crops_mask).unsqueeze(1).to(feats.dtype)
            out = out.to(feats.dtype)
            out[filled] = F.normalize((feats * m).sum((2, 3)) / m.sum((2, 3)).clamp_min(1.0), dim=1)
        return out.view(b, a, -1)

    def priors(self, x0: torch.Tensor, x: torch.Tensor, slots: PromptSlots) -> tuple[torch.Tensor, ...]:
        """The 3 x max_assets prior maps (S B, 3A, H, W) of the images x (S B: S streams of the
        B samples of x0 and the prompts): each prompt image's similarity with x and with x_0,
        then its own object mask where it is a scene image (0 for empty slots); and the pixel
        features of x and of x_0 (repeated over the streams) they were read from."""
        streams = x.shape[0] // x0.shape[0]
        feats = self.pixel_features(torch.cat([x, x0]))
        fx, fx0 = feats[:x.shape[0]], feats[x.shape[0]:].repeat(streams, 1, 1, 1)
        templates = self.templates(slots).repeat(streams, 1, 1)
        scale = self.log_scale.exp()
        sim_x = torch.einsum("bac,bchw->bahw", templates, fx) * scale
        sim_x0 = torch.einsum("bac,bchw->bahw", templates, fx0) * scale
        own = (slots.mask & slots.scene[:, :, None, None]).to(fx.dtype).repeat(streams, 1, 1, 1)
        return torch.cat([sim_x, sim_x0, own], dim=1), fx, fx0

    def source_matches(self, source: torch.Tensor, fx: torch.Tensor, fx0: torch.Tensor,
                       slots: PromptSlots) -> torch.Tensor:
        """`destination_from_source`: (S B, 2, H, W) where the object under the source
        distribution `source` (S B, H, W, summing to 1) appears in the prompt's scene images (the
        cosine similarity over their objects' pixels, 0 elsewhere and without a scene image) and
        in x_0, from its mean feature in x."""
        streams = source.shape[0] // slots.filled.shape[0]
        scale = self.log_scale.exp()
        feature = F.normalize(torch.einsum("bhw,bchw->bc", source, fx), dim=1)
        in_x0 = torch.einsum("bc,bchw->bhw", feature, fx0) * scale
        in_scenes = torch.zeros_like(in_x0)
        scene = slots.scene & slots.filled
        if scene.any():
            b, a = scene.shape
            scene_feats = fx.new_zeros(b, a, *fx.shape[1:])
            scene_feats[scene] = self.pixel_features(slots.rgb[scene]).to(fx.dtype)
            masks = (slots.mask & scene[:, :, None, None]).to(fx.dtype)
            sims = torch.einsum("bc,bachw->bahw", feature, scene_feats.repeat(streams, 1, 1, 1, 1))
            in_scenes = (sims * masks.repeat(streams, 1, 1, 1)).sum(1) * scale
        return torch.stack([in_scenes, in_x0], dim=1)

    def progress(self, subgoals: torch.Tensor, phase: torch.Tensor | None) -> torch.Tensor:
        """The context's progress index of each sample (`GroundingConfig.progress`): the
        subgoal count (clipped to `max_steps` - 1), or 2 x `phase` (the phase of the step that
        led to x, 0 or 1) + whether any subgoal was drawn."""
        if self.cfg.progress == "count":
            return subgoals.long().clamp(0, self.cfg.max_steps - 1)
        if phase is None or phase.shape != subgoals.shape:
            raise ValueError(f"grounding.progress='phase' needs each sample's phase, shaped as the subgoal counts "
                             f"{tuple(subgoals.shape)}; got {None if phase is None else tuple(phase.shape)}")
        return (subgoals > 0).long() + 2 * phase.long().clamp(0, 1).to(subgoals.device)

    def forward(self, x0: torch.Tensor, x: torch.Tensor, subgoals: torch.Tensor, slots: PromptSlots,
                source_hint: torch.Tensor | None = None, phase: torch.Tensor | None = None) -> dict:
        """x0 and the prompts (`slots`) for B samples; x and subgoals for S B (S streams of the
        same samples, stream-major: x0 and the prompts are encoded once). `source_hint` (S B, H, W)
        bool, the demonstrated source pixels: with `destination_from_source` the destination is
        read from it where it has pixels (teacher forcing in training), else from the predicted
        source map. `phase` (S B,): with `progress="phase"`, the phase of the step that led to
        each x (`frame_phases`); the output's "phase" logit is then that of the next step. "pointer"
        (S B, 2, 3A): the log-softmax over the prior maps read for the source and the destination."""
        x0, x = self.top(x0), self.top(x)
        b = x0.shape[0]
        if slots.filled.shape[0] != b or x.shape[0] % b or subgoals.shape != (x.shape[0],):
            raise ValueError(f"batch sizes: x0 {b}, prompts {slots.filled.shape[0]}, x {x.shape[0]} and subgoals "
                             f"{tuple(subgoals.shape)} (a multiple of the x0 batch)")
        streams = x.shape[0] // b
        priors, fx, fx0 = self.priors(x0, x, slots)
        steps = self.progress(subgoals.to(x.device), phase)
        prompt = torch.cat([self.words(slots.words, slots.offsets), slots.filled.float(), slots.scene.float()], 1)
        context = self.context(torch.cat([prompt.repeat(streams, 1), self.steps(steps)], dim=1))
        x0 = x0.repeat(streams, 1, 1, 1)
        pointer = self.pointer(context).view(-1, 2, priors.shape[1]).log_softmax(-1)
        pointed = torch.einsum("bkp,bphw->bkhw", pointer.exp(), priors)
        h, w = x.shape[-2:]
        xi, x0i = _image(x), _image(x0)
        trunk = self.trunk(torch.cat([x0i, xi, xi - x0i, priors, pointed,
                                      self.context_planes(context)[:, :, None, None].expand(-1, -1, h, w)], dim=1))
        maps = self.maps_out(trunk)
        pooled = torch.cat([trunk.mean((2, 3)), trunk.amax((2, 3)), context], dim=1)
        out = {"source": maps[:, 0], "destination": maps[:, 1], "done": self.done_out(pooled)[:, 0], "pointer": pointer}
        if self.cfg.progress == "phase":
            out["phase"] = self.phase_out(pooled)[:, 0]
        if self.cfg.destination_from_source:
            source = maps[:, 0].flatten(1).softmax(1).view_as(maps[:, 0]).detach()
            if source_hint is not None:
                hint = source_hint.to(source.dtype)
                given = hint.flatten(1).sum(1)
                hint = hint / given.clamp_min(1.0)[:, None, None]
                source = torch.where((given > 0)[:, None, None], hint, source)
            peak = source / source.flatten(1).amax(1).clamp_min(1e-12)[:, None, None]
            matches = self.source_matches(source, fx, fx0, slots)
            out["destination"] = out["destination"] + self.destination_head(
                torch.cat([trunk, matches, peak[:, None]], dim=1))[:, 0]
        return out

    def loss(self, out: dict, source: torch.Tensor, destination: torch.Tensor, valid: torch.Tensor,
             done: torch.Tensor, source_choices: torch.Tensor | None = None,
             next_phase: torch.Tensor | None = None, pointer_coverage: torch.Tensor | None = None
             ) -> tuple[torch.Tensor, dict[str, float]]:
        """Cross-entropy of each map's softmax over the pixels against the uniform distribution
        over the target pixels (samples with a `valid` target only), BCE on done (and, with
        `progress="phase"`, on the next step's phase `next_phase` (B,) 0 / 1). With
        `source_choices` (B, H, W) bool (`source_any_unplaced`: the pixels of every valid next
        source) the source term is instead -log of the map's mass on those pixels, so the map may
        settle on any one of them. The info's `*_hit` is the share of valid samples whose most
        likely pixel is a target pixel (with choices, `source_demo_hit` that of the demonstrated
        source), `*_chance` that of a pixel drawn at random (the targets' mean area share),
        `*_excess` the loss above its floor (0: the map is the target). With `pointer_coverage`
        (one row per row of `out`, 2, 3A; the function `pointer_coverage`), `pointer_*_hit` is
        the share of samples whose most pointed prior covers the target, and
        `pointer_loss_weight` weighs the cross-entropy of the pointer against the coverage,
        normalised (samples whose target no prior covers are left out)."""
        cfg = self.cfg
        info: dict[str, float] = {}
        map_loss = out["source"].new_zeros(())
        for name, target in (("source", source), ("destination", destination)):
            logits = out[name].flatten(1)[valid]
            t = target.flatten(1)[valid].to(logits.dtype)
            if not logits.shape[0]:
                continue
            log_p = logits.log_softmax(1)
            if name == "source" and source_choices is not None:
                demo_hit = t.gather(1, logits.argmax(1, keepdim=True)).mean().item()
                t = (source_choices.flatten(1)[valid].to(logits.dtype) + t).clamp_max(1.0)
                ce = -log_p.masked_fill(t == 0, float("-inf")).logsumexp(1).mean()
                floor = 0.0  # all the mass on the choices
                info["source_demo_hit"] = demo_hit
            else:
                ce = -(t / t.sum(1, keepdim=True) * log_p).sum(1).mean()
                floor = t.sum(1).log().mean().item()  # the entropy log(n) of the uniform target over n pixels
            map_loss = map_loss + ce
            hit = t.gather(1, logits.argmax(1, keepdim=True)).mean().item()
            info[f"{name}_loss"], info[f"{name}_hit"] = ce.item(), hit
            info[f"{name}_excess"] = ce.item() - floor
            info[f"{name}_chance"] = t.mean().item()
        pointer_loss = map_loss.new_zeros(())
        if pointer_coverage is not None:
            for k, name in enumerate(("source", "destination")):
                cover, log_q = pointer_coverage[:, k][valid], out["pointer"][:, k][valid]
                has = cover.sum(1) > 0
                if not has.any():
                    continue
                cover, log_q = cover[has], log_q[has]
                ce = -(cover / cover.sum(1, keepdim=True) * log_q).sum(1).mean()
                pointer_loss = pointer_loss + ce
                info[f"pointer_{name}_loss"] = ce.item()
                info[f"pointer_{name}_hit"] = (cover.gather(1, log_q.argmax(1, keepdim=True)) > 0).float().mean().item()
        done_loss = F.binary_cross_entropy_with_logits(out["done"], done.float())
        info["done_loss"] = done_loss.item()
        info["done_acc"] = ((out["done"] > 0) == done.bool()).float().mean().item()
        loss = cfg.map_loss_weight * map_loss + cfg.done_loss_weight * done_loss + cfg.pointer_loss_weight * pointer_loss
        if "phase" in out:
            if next_phase is None:
                raise ValueError("grounding.progress='phase': the loss needs each sample's next phase")
            phase_loss = F.binary_cross_entropy_with_logits(out["phase"], next_phase.float())
            info["phase_loss"] = phase_loss.item()
            info["phase_acc"] = ((out["phase"] > 0) == next_phase.bool()).float().mean().item()
            loss = loss + cfg.phase_loss_weight * phase_loss
        return loss, info


def pointer_coverage(seg_x: torch.Tensor, seg_x0: torch.Tensor, slots: PromptSlots, source: torch.Tensor,
                     destination: torch.Tensor) -> torch.Tensor:
    """What the pointer should read, from the segmentations (`grounding.pointer_loss_weight`):
    (S B, 2, 3A) the share of the source's and of the destination's pixels (S B, H, W) that each
    prior map's ideal covers, in the priors' order: prompt image j's objects in x (`seg_x`, S B
    top views), its objects in x_0 (`seg_x0`, B), and its own object mask where it is a scene
    image (a prompt image's objects are the scene ids its `seg` shows under its `mask`). In
    pick-in-order the destination of step k lies on container k in x, and the restore's on
    the object itself in x_0."""
    b, a = slots.filled.shape
    streams = seg_x.shape[0] // b
    ideal = torch.zeros(seg_x.shape[0], 3 * a, *seg_x.shape[-2:], dtype=torch.bool, device=seg_x.device)
    for i in range(b):
        for j in range(a):
            if not slots.filled[i, j]:
                continue
            ids = slots.seg[i, j][slots.mask[i, j]].unique().to(seg_x.device)
            in_x0 = torch.isin(seg_x0[i], ids)
            for s in range(streams):
                r = s * b + i
                ideal[r, j] = torch.isin(seg_x[r], ids)
                ideal[r, a + j] = in_x0
                if slots.scene[i, j]:
                    ideal[r, 2 * a + j] = slots.mask[i, j].to(seg_x.device)
    targets = torch.stack([source, destination], dim=1).to(torch.float32)
    covered = torch.einsum("rthw,rphw->rtp", targets, ideal.to(torch.float32))
    return covered / targets.flatten(2).sum(-1).clamp_min(1.0)[..., None]


def planner_maps(out: dict) -> torch.Tensor:
    """The planner's two input channels (B, 2, H, W): the source and destination softmax over
    the pixels, each scaled to a peak of 1."""
    maps = []
    for name in ("source", "destination"):
        p = out[name].flatten(1).softmax(1)
        maps.append((p / p.amax(1, keepdim=True)).view_as(out[name]))
    return torch.stack(maps, dim=1)


__all__ = ["GroundingNet", "PromptSlots", "grounding_targets", "moved_objects", "planner_maps", "pointer_coverage",
           "prompt_slots", "unordered_next_moves"]
