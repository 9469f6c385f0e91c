"""The semantic alignment module S(x_0, x_i, P) (reference §C.2, Pseudocode 1), the mask
decoder D(z_align) of its pre-training (Algorithm 1, first stage; dropped afterwards) and a
done / progress head on z_align, so that a closed loop knows when the chain is finished.

- `SemanticAlignment.forward(obs0_tokens, obs0_mask, obs_tokens, obs_mask, prompt_tokens,
  prompt_mask) -> z_align (B, D)`;
- `MaskDecoder(z_align) -> logits (B, V, H, W)` of the residual mask to the next keyframe;
- `ProgressHead(z_align) -> (done_logit (B,), progress (B,) in [0, 1])`;
- `AlignmentModel`: encoder + S + both heads (+ the grounding module of `agents.grounding` when
  `grounding.enabled`); `forward(batch) -> (loss, info)` is the pre-training step on
  `cotd_maniskill.dataset.KeyframeDataset` batches. Its info has two
  checks that the stage learns from the scene: `mask_loss_blind` (the loss of the best map
  that ignores z_align, on this batch: `mask_loss` must fall below it) and `z_spread` (the std
  of z_align across the batch over its RMS: near 0, z_align is the same for every sample).
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import replace
from pathlib import Path
from typing import Any, Mapping, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from safetensors.torch import load_model, save_model

from agents.config import (PART_CONFIGS, AlignmentConfig, ConfigBase, MaskDecoderConfig, ProgressHeadConfig,
                           check_embed_dims)
from agents.encoder import MultimodalEncoder
from agents.grounding import (GroundingNet, frame_phases, grounding_targets, move_phases, moves_by_step, pointer_coverage,
                              prompt_slots, unordered_next_moves)
from agents.top_view_maps import recolour_objects
from agents.layers import CrossAttentionBlock, SelfAttentionBlock, concat_packed, last_token, pack, mlp
from cotd_maniskill.residual import RESIDUAL_THRESHOLD, residual_mask


class FusionModule(nn.Module):
    """The reference's fusion module: causal self-attention blocks over a packed sequence."""

    def __init__(self, dim: int, layers: int, heads: int, mlp_ratio: float, dropout: float):
        super().__init__()
        self.blocks = nn.ModuleList(SelfAttentionBlock(dim, heads, mlp_ratio, dropout, causal=True)
                                    for _ in range(layers))
        self.norm = nn.LayerNorm(dim)

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        for block in self.blocks:
            x = block(x, mask)
        return self.norm(x)


class CrossModule(nn.Module):
    """The reference's cross-attention module: blocks of causal self-attention over the
    queries and cross-attention to the keys/values."""

    def __init__(self, dim: int, layers: int, heads: int, mlp_ratio: float, dropout: float):
        super().__init__()
        self.blocks = nn.ModuleList(CrossAttentionBlock(dim, heads, mlp_ratio, dropout, causal=True)
                                    for _ in range(layers))
        self.norm = nn.LayerNorm(dim)

    def forward(self, q, q_mask, kv, kv_mask) -> torch.Tensor:
        for block in self.blocks:
            q = block(q, kv, q_mask, kv_mask)
        return self.norm(q)


class SemanticAlignment(nn.Module):
    """S(x_0, x_i, P) as Pseudocode 1. Token sequences are packed per sample ([real tokens of
    the first part, real tokens of the second, padding]), so a sample's z_align does not depend
    on the padding of the rest of its batch.

        initial = fusion([obs0, prompt] + pos);  current = fusion([obs, prompt] + pos)
        contrast = cross(q=initial, kv=current)
        progress = progress_fusion([contrast, prompt])
        align = cross(q=obs, kv=progress);        z_align = align[last real token]

    The fusion module is shared by the initial and the current stream; the progress fusion and
    the two cross-attention modules have their own weights."""

    def __init__(self, cfg: AlignmentConfig):
        super().__init__()
        self.cfg = cfg
        d, args = cfg.embed_dim, (cfg.mlp_ratio, cfg.dropout)
        self.pos_embd = nn.Parameter(torch.randn(1, cfg.max_tokens, d) * 0.02)
        self.fusion = FusionModule(d, cfg.fusion_layers, cfg.fusion_heads, *args)
        self.contrast = CrossModule(d, cfg.cross_layers, cfg.cross_heads, *args)
        self.progress_fusion = FusionModule(d, cfg.fusion_layers, cfg.fusion_heads, *args)
        self.align = CrossModule(d, cfg.cross_layers, cfg.cross_heads, *args)

    def _with_pos(self, x: torch.Tensor) -> torch.Tensor:
        if x.shape[1] > self.cfg.max_tokens:
            raise ValueError(f"{x.shape[1]} observation + prompt tokens exceed AlignmentConfig.max_tokens "
                             f"({self.cfg.max_tokens})")
        return x + self.pos_embd[:, : x.shape[1]]

    def forward(self, obs0_tokens, obs0_mask, obs_tokens, obs_mask, prompt_tokens, prompt_mask) -> torch.Tensor:
        initial, initial_mask = concat_packed(obs0_tokens, obs0_mask, prompt_tokens, prompt_mask)
        initial_attn = self.fusion(self._with_pos(initial), initial_mask)
        current, current_mask = concat_packed(obs_tokens, obs_mask, prompt_tokens, prompt_mask)
        current_attn = self.fusion(self._with_pos(current), current_mask)
        contrast = self.contrast(initial_attn, initial_mask, current_attn, current_mask)
        contrast_cat, contrast_mask = concat_packed(contrast, initial_mask, prompt_tokens, prompt_mask)
        progress = self.progress_fusion(contrast_cat, contrast_mask)
        query, query_mask = pack(obs_tokens, obs_mask)
        align = self.align(query, query_mask, progress, contrast_mask)
        return last_token(align, query_mask)


class MaskDecoder(nn.Module):
    """D(z_align): logits (B, V, H, W) of the residual mask between adjacent keyframes.
    z -> start_size^2 map, then (upsample x2, 3x3 conv, GroupNorm, SiLU) until image_size,
    then a 3x3 conv to one channel per view."""

    def __init__(self, cfg: MaskDecoderConfig):
        super().__init__()
        self.cfg = cfg
        c = cfg.channels
        self.fc = nn.Linear(cfg.embed_dim, c * cfg.start_size ** 2)
        layers: list[nn.Module] = []
        for _ in range(int(math.log2(cfg.image_size // cfg.start_size))):
            c_out = max(c // 2, cfg.min_channels)
            layers += [nn.Upsample(scale_factor=2, mode="nearest"), nn.Conv2d(c, c_out, 3, padding=1),
                       nn.GroupNorm(math.gcd(8, c_out), c_out), nn.SiLU()]
            c = c_out
        self.up = nn.Sequential(*layers)
        self.head = nn.Conv2d(c, cfg.num_views, 3, padding=1)

    def forward(self, z_align: torch.Tensor) -> torch.Tensor:
        s = self.cfg.start_size
        x = F.silu(self.fc(z_align)).view(z_align.shape[0], -1, s, s)
        return self.head(self.up(x))

    def loss(self, logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """BCE against the target residual mask (B, V, H, W) bool, changed pixels weighted by
        `pos_weight`."""
        if target.shape != logits.shape:
            raise ValueError(f"residual mask target {tuple(target.shape)} vs decoder output {tuple(logits.shape)} "
                             f"(MaskDecoderConfig.image_size / num_views)")
        pos_weight = torch.tensor(self.cfg.pos_weight, device=logits.device)
        return F.binary_cross_entropy_with_logits(logits, target.float(), pos_weight=pos_weight)

    def blind_loss(self, target: torch.Tensor) -> torch.Tensor:
        """The loss of the best sample-blind map for this batch: per pixel the constant that
        minimises the weighted BCE, p = w m / (w m + 1 - m) for the batch's changed share m.
        A decoder whose loss is not below it has learnt nothing from z_align."""
        share = target.float().mean(0, keepdim=True)
        w = self.cfg.pos_weight
        p = (w * share / (w * share + 1 - share)).clamp(1e-6, 1 - 1e-6)
        return self.loss(torch.logit(p).expand_as(target), target)


class ProgressHead(nn.Module):
    """z_align -> (done_logit (B,), progress (B,) in [0, 1]): whether x_i is the chain's last
    keyframe, and i / K."""

    def __init__(self, cfg: ProgressHeadConfig):
        super().__init__()
        self.cfg = cfg
        self.net = mlp([cfg.embed_dim, cfg.hidden, cfg.hidden, 2])

    def forward(self, z_align: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = self.net(z_align)
        return out[:, 0], torch.sigmoid(out[:, 1])

    @staticmethod
    def loss(done_logit, progress, done_target, progress_target) -> torch.Tensor:
        """BCE on done plus squared error on progress."""
        return (F.binary_cross_entropy_with_logits(done_logit, done_target.float())
                + F.mse_loss(progress, progress_target.float()))


def chosen_step_hit(out: dict, seg: torch.Tensor, moves: list[dict], valid: torch.Tensor) -> float:
    """Held out: the share of valid samples whose maps make a step the demonstration could have
    made, whichever object they chose: the source map's peak on an object of
    `unordered_next_moves` (`moves`, one dict per sample) and the destination map's peak where
    that object lands."""
    peaks = zip(out["source"].flatten(1).argmax(1).tolist(), out["destination"].flatten(1).argmax(1).tolist())
    hits = []
    for (src, dst), s, m, ok in zip(peaks, seg.flatten(1), moves, valid.tolist()):
        if ok:
            chosen = m.get(int(s[src]))
            hits.append(chosen is not None and bool(chosen[1].flatten()[dst]))
    return sum(hits) / len(hits)


def episode_frame_phases(batch: Mapping[str, Any], frames: Sequence[int], top_view: int, min_pixels: int,
                         streams: int = 2, device: torch.device | str = "cpu") -> tuple[torch.Tensor, torch.Tensor]:
    """`grounding.progress="phase"`: (phase of the step into each frame, phase of the step from
    it) (`grounding.frame_phases`) for the `frames` of `streams` stream-major copies of the
    batch's samples, from each sample's keyframe segmentations (`episode_seg`)."""
    if "episode_seg" not in batch:
        raise KeyError("grounding.progress='phase' needs the batch's 'episode_seg' (the segmentations of all the "
                       "episode's keyframes: KeyframeDataset.with_fields(episode=True))")
    episodes, tables = list(batch["episode_seg"]), list(batch["objects"])
    phases = [move_phases(moves_by_step(e[:, top_view], table, min_pixels)) for e, table in zip(episodes, tables)]
    pairs = [frame_phases(phases[row % len(phases)], int(f)) for row, f in enumerate(frames)]
    if len(pairs) != streams * len(phases):
        raise ValueError(f"{len(pairs)} frames for {len(phases)} samples in {streams} streams")
    return (torch.tensor([p[0] for p in pairs], device=device), torch.tensor([p[1] for p in pairs], device=device))


def recoloured_for_grounding(t: dict[str, torch.Tensor], slots, objects: list, cfg) -> tuple[dict, object]:
    """`grounding.object_colour_augment`: a share of the samples with every object recoloured
    alike in x_0, x_{i-1}, x_i (their top views) and in the prompt's images of it
    (`agents.top_view_maps.recolour_objects`; the prompt images carry the scene's segmentation
    ids). The module then has to match an object to its prompt image by what stays, its shape
    and its texture's pattern, not by the colours of the training objects, which the L2 levels
    change (held out on pick-in-order L2 without it: the source 27 %, at L1 97 %)."""
    v = cfg.top_view_index
    frames = ("x0", "x_prev", "x_cur")
    scene = torch.stack([t[k][:, v] for k in frames], 1)
    scene_seg = torch.stack([t[s][:, v] for s in ("seg0", "seg_prev", "seg_cur")], 1)
    ids = [[int(k) for k in o] for o in objects]
    scene, prompt = recolour_objects([(scene, scene_seg), (slots.rgb, slots.seg)], ids, cfg.object_colour_augment)
    t = dict(t)
    for j, k in enumerate(frames):
        t[k] = t[k].clone()
        t[k][:, v] = scene[:, j]
    return t, replace(slots, rgb=prompt)


class AlignmentModel(nn.Module):
    """The first stage of Algorithm 1: the multimodal encoder, S, the mask decoder and the
    done / progress head. `cfgs` = {part: config} (e.g. `preset_configs("cpu-tiny")`; parts
    other than the six used here are ignored).

    Checkpoints (`save_pretrained` / `from_pretrained`): config.json ({part: fields}),
    model.safetensors (through `safetensors.torch.save_model`: the object encoder is shared by
    the prompt and the observation encoders, and T5 ties its embeddings, so the state dict has
    tensors that share memory) and tokenizer/ (the prompt tokenizer)."""

    PARTS = ("object_encoder", "prompt_encoder", "observation", "alignment", "mask_decoder", "progress_head",
             "grounding")

    def __init__(self, cfgs: dict[str, ConfigBase]):
        super().__init__()
        cfgs = {"grounding": PART_CONFIGS["grounding"](), **cfgs}  # configs saved before it: disabled
        missing = [p for p in self.PARTS if p not in cfgs]
        if missing:
            raise ValueError(f"AlignmentModel needs configs of {missing}")
        self.cfgs = {p: cfgs[p] for p in self.PARTS}
        check_embed_dims(self.cfgs)
        self.encoder = MultimodalEncoder(cfgs["object_encoder"], cfgs["prompt_encoder"], cfgs["observation"])
        self.alignment = SemanticAlignment(cfgs["alignment"])
        self.mask_decoder = MaskDecoder(cfgs["mask_decoder"])
        self.progress_head = ProgressHead(cfgs["progress_head"])
        self.grounding = GroundingNet(cfgs["grounding"]) if cfgs["grounding"].enabled else None

    def align(self, x0, seg0, x, seg, end_effector, prompts, object_ids=None):
        """z_align (B, D) of S(x_0, x, P) and the prompt tokens (B, L, D) with their mask."""
        prompt_tokens, prompt_mask = self.encoder.encode_prompt(prompts)
        obs0, obs0_mask = self.encoder.encode_observation(x0, seg0, end_effector, object_ids)
        obs, obs_mask = self.encoder.encode_observation(x, seg, end_effector, object_ids)
        return self.alignment(obs0, obs0_mask, obs, obs_mask, prompt_tokens, prompt_mask), prompt_tokens, prompt_mask

    def forward(self, batch: dict, residual_threshold: int = RESIDUAL_THRESHOLD) -> tuple[torch.Tensor, dict[str, float]]:
        """Pre-training loss on a `KeyframeDataset` batch (step i of K): S(x_0, x_{i-1}) and
        S(x_0, x_i) each predict the residual mask to the following keyframe (x_i, resp.
        x_{i+1}; none after the last), whether the chain is done and the progress."""
        device = self.mask_decoder.fc.weight.device
        t = {k: batch[k].to(device) for k in ("x0", "seg0", "x_prev", "seg_prev", "x_cur", "seg_cur", "x_next",
                                             "seg_next", "residual_mask", "is_last", "step", "horizon",
                                             "end_effector")}
        b = t["x0"].shape[0]
        object_ids = [list(o) for o in batch["objects"]] if "objects" in batch else None

        def both(prev, cur):  # the two streams as one batch of 2B: [x_{i-1} ..., x_i ...]
            return torch.cat([prev, cur])

        # the prompt and x_0 are the same in both streams: encoded once, repeated
        prompt, prompt_mask = self.encoder.encode_prompt(list(batch["prompt"]))
        obs0, obs0_mask = self.encoder.encode_observation(t["x0"], t["seg0"], t["end_effector"], object_ids)
        obs, obs_mask = self.encoder.encode_observation(
            both(t["x_prev"], t["x_cur"]), both(t["seg_prev"], t["seg_cur"]), both(t["end_effector"], t["end_effector"]),
            None if object_ids is None else object_ids * 2)
        z = self.alignment(obs0.repeat(2, 1, 1), obs0_mask.repeat(2, 1), obs, obs_mask, prompt.repeat(2, 1, 1),
                           prompt_mask.repeat(2, 1))
        next_mask = residual_mask(t["x_cur"], t["x_next"], t["seg_cur"], t["seg_next"], residual_threshold)
        next_mask &= ~t["is_last"].view(-1, 1, 1, 1)
        mask_target = both(t["residual_mask"], next_mask)
        done_target = both(torch.zeros_like(t["is_last"]), t["is_last"])
        k = t["horizon"].float()
        progress_target = both((t["step"] - 1).float() / k, t["step"].float() / k)

        mask_loss = self.mask_decoder.loss(self.mask_decoder(z), mask_target)
        done_logit, progress = self.progress_head(z)
        progress_loss = self.progress_head.loss(done_logit, progress, done_target, progress_target)
        loss = mask_loss + self.progress_head.cfg.loss_weight * progress_loss
        grounding_info = {}
        if self.grounding is not None:
            grounding_loss, grounding_info = self.grounding_loss(batch, t)
            loss = loss + grounding_loss
        with torch.no_grad():
            blind = self.mask_decoder.blind_loss(mask_target).item()
            spread = (z.std(0).mean() / z.pow(2).mean().sqrt().clamp_min(1e-12)).item()
        info = {"loss": loss.item(), "mask_loss": mask_loss.item(), "mask_loss_blind": blind,
                "progress_loss": progress_loss.item(),
                "done_acc": ((done_logit > 0) == done_target).float().mean().item(), "z_spread": spread,
                "batch": 2 * b, **{f"grounding_{k}": v for k, v in grounding_info.items()}}
        return loss, info

    def grounding_loss(self, batch: dict, t: dict[str, torch.Tensor], teacher_forced: bool = True
                       ) -> tuple[torch.Tensor, dict[str, float]]:
        """The grounding module's loss on both streams of the step: (x_{i-1}, i-1 subgoals drawn)
        -> what moves from x_{i-1} to x_i, not done; (x_i, i drawn) -> what moves from x_i to
        x_{i+1}, done at the last step (no map target there). `teacher_forced`: a destination
        conditioned on the source (`grounding.destination_from_source`) reads the demonstrated
        source (training), else the predicted one (as at test time)."""
        g = self.grounding
        if "objects" not in batch:
            raise KeyError("the grounding module's targets need the batch's 'objects' (the dataset's object table "
                           "of each sample); set grounding.enabled=false to pre-train without it")
        v = g.cfg.top_view_index
        slots = prompt_slots(list(batch["prompt"]), g.cfg, t["x0"].device)
        if self.training and g.cfg.object_colour_augment > 0:
            t, slots = recoloured_for_grounding(t, slots, list(batch["objects"]), g.cfg)
        objects = list(batch["objects"]) * 2
        source, destination, valid = grounding_targets(
            torch.cat([t["seg_prev"][:, v], t["seg_cur"][:, v]]), torch.cat([t["seg_cur"][:, v], t["seg_next"][:, v]]),
            objects, g.cfg.min_changed_pixels)
        valid &= torch.cat([torch.ones_like(t["is_last"]), ~t["is_last"]])
        subgoals = torch.cat([t["step"] - 1, t["step"]])
        hint = source & valid[:, None, None] if teacher_forced else None
        if g.cfg.source_any_unplaced and "episode_seg" not in batch:
            raise KeyError("grounding.source_any_unplaced needs the batch's 'episode_seg' (the segmentations of all "
                           "the episode's keyframes: KeyframeDataset.with_fields(episode=True))")
        phase = next_phase = None
        if g.cfg.progress == "phase":
            phase, next_phase = episode_frame_phases(batch, subgoals.tolist(), v, g.cfg.min_changed_pixels,
                                                     device=t["x0"].device)
        out = g(t["x0"], torch.cat([t["x_prev"], t["x_cur"]]), subgoals, slots, source_hint=hint, phase=phase)
        moves = None
        # the valid next moves, for the option's loss or the held-out step hit (not on the default training path)
        if "episode_seg" in batch and (g.cfg.source_any_unplaced or not teacher_forced):  # both streams
            episodes = [e.to(t["x0"].device)[:, v] for e in batch["episode_seg"]]
            steps = t["step"].tolist()
            moves = [unordered_next_moves(e, i - 1 + later, table, g.cfg.min_changed_pixels)
                     for later in (0, 1) for e, i, table in zip(episodes, steps, batch["objects"])]
        choices = None
        if moves is not None:
            choices = torch.zeros_like(source)
            for row, m in enumerate(moves):
                for before, _ in m.values():
                    choices[row] |= before
        # logged at every weight (a diagnostic: is it the pointer that fails?), trained with pointer_loss_weight
        coverage = pointer_coverage(torch.cat([t["seg_prev"][:, v], t["seg_cur"][:, v]]), t["seg0"][:, v], slots,
                                    source, destination)
        loss, info = g.loss(out, source, destination, valid, torch.cat([torch.zeros_like(t["is_last"]), t["is_last"]]),
                            source_choices=choices if g.cfg.source_any_unplaced else None, next_phase=next_phase,
                            pointer_coverage=coverage)
        if moves is not None and not teacher_forced and valid.any():
            info["step_hit"] = chosen_step_hit(out, torch.cat([t["seg_prev"][:, v], t["seg_cur"][:, v]]), moves, valid)
        return loss, info

    def save_pretrained(self, path: str | os.PathLike) -> Path:
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        (path / "config.json").write_text(json.dumps({p: c.to_dict() for p, c in self.cfgs.items()}, indent=2))
        save_model(self, str(path / "model.safetensors"))
        self.encoder.prompt.tokenizer.save_pretrained(path / "tokenizer")
        return path

    @classmethod
    def from_pretrained(cls, path: str | os.PathLike, device: str | torch.device = "cpu") -> "AlignmentModel":
        """Rebuild from `save_pretrained`'s directory. A model made with `text_encoder_path`
        needs that directory again (the T5 is built from it, then its weights are replaced)."""
        path = Path(path)
        data = json.loads((path / "config.json").read_text())
        unknown = sorted(set(data) - set(PART_CONFIGS))
        if unknown:
            raise ValueError(f"{path / 'config.json'}: unknown parts {unknown}")
        cfgs = {p: PART_CONFIGS[p].from_dict(d) for p, d in data.items()}
        cfgs["prompt_encoder"] = cfgs["prompt_encoder"].replace(tokenizer_path=str(path / "tokenizer"))
        model = cls(cfgs)
        load_model(model, str(path / "model.safetensors"), device=str(device))
        return model.to(device)
