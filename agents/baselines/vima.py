"""VIMA (reference §D.3; VIMA's `vima_policy.py`): an end-to-end policy, no subgoal images.

    python -m agents.train --method vima --data data/demos --preset cpu-small

The prompt is encoded as CoTDiffusion's is (T5 over text pieces and object tokens of the prompt
images, `agents.encoder.MultimodalEncoder`); each observation becomes its object tokens. A
decoder reads the trajectory so far, per step t the object tokens of x_{t-1}, an action query
and (for the steps already taken) the action token of a_t, under a causal mask, alternating
causal self-attention with cross-attention to the prompt (`agents.layers.CrossAttentionBlock`).
The query's output gives the next action through VIMA's action decoding: independent
categorical heads per dimension, positions binned uniformly over the range of the training
actions (`vima.position_bins`; 0.6 m of workspace in 64 bins is about 1 cm per bin), yaws
binned over a turn (`vima.rotation_bins`), argmax at test time. `vima.action_decoder="maps"`
instead decodes it with this project's low-level map head (`agents.heads.gcbc.MapGCBC` on
`ConditionedTopViewMaps`: pick and place maps over the current top view, modulated by the
query's output, the `low_level` part's map settings), so that "no subgoal" can be told apart
from "a weaker action decoder".

Trained by behaviour cloning over whole trajectories: a sample is step i of an episode with
its history (keyframes x_0..x_{i-1}, primitives a_1..a_{i-1}; `KeyframeDataset.with_fields(
history=True)`) and the loss is the cross-entropy of a_i. One stage, `policy` (encoder +
decoder). No done signal (as VIMA-Bench: the episode ends on success, a failed task or the
primitive budget), and no subgoal images (`last_subgoal` stays None).

The config is a `CoTDiffusionConfig` (its encoder parts are VIMA's; the planner, alignment,
grounding and low-level parts are unused) with a `vima` part, `VIMADecoderConfig`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, ClassVar, Mapping

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import save_model
from torch import nn

from agents.config import (SHARED_FIELDS, ConfigBase, CoTDiffusionConfig, OptimConfig, _preset, merge_dicts,
                           nest_overrides)
from agents.encoder import MultimodalEncoder
from agents.heads.gcbc import MapGCBC
from agents.layers import CrossAttentionBlock, SelfAttentionBlock, mlp
from agents.normalizer import ActionNormalizer
from agents.policy import CONFIG_NAME, TOKENIZER_DIR, WEIGHTS_NAME, CoTDiffusionPolicy
from agents.top_view_maps import ConditionedTopViewMaps

STAGES = ("policy",)
#: What VIMA turns off of a CoTDiffusion preset (its modules are not built).
VIMA_FIXED = {"grounding.enabled": False, "planner.grounding_maps": False, "inference.done_from": "progress_head"}
#: The decoder of each preset (the `paper` one as VIMA-200M's: 768 wide, 12 heads).
VIMA_PRESETS: dict[str, dict[str, Any]] = {
    "cpu-tiny": {"layers": 2, "heads": 2, "optim": {"lr": 1e-3, "warmup_steps": 10, "batch_size": 8,
                                                    "total_steps": 200}},
    "cpu-small": {"layers": 4, "heads": 4, "optim": {"lr": 3e-4, "warmup_steps": 100, "batch_size": 16,
                                                     "total_steps": 3000}},
    "paper": {"layers": 11, "heads": 12, "optim": {"lr": 1e-4, "warmup_steps": 7000, "batch_size": 128,
                                                   "total_steps": 50_000}},
}
#: Token kinds within a step: the observation's objects, the action query, the action taken.
OBS, QUERY, ACTION = 0, 1, 2
#: What an observation becomes (`vima.observation`): its object tokens (VIMA), its image patches
#: (Gato), or a few latents resampled from the patches (Flamingo's Perceiver resampler).
OBSERVATION_TOKENS = ("objects", "patches", "resampled")
#: How the decoder reads the prompt (`vima.prompt_in`): cross-attention in every block (VIMA,
#: Flamingo) or as the prefix of one causal sequence (Gato).
PROMPT_INPUTS = ("cross-attention", "prefix")
#: How the action query's output becomes a primitive (`vima.action_decoder`): VIMA's categorical
#: head per action dimension ("bins", the reference), or this project's low-level map head
#: conditioned on it ("maps": pick / place maps over the top view, yaw bins at the chosen pixels).
ACTION_DECODERS = ("bins", "maps")


@dataclass
class VIMADecoderConfig(ConfigBase):
    """VIMA's decoder and action decoding (see the module docstring). `embed_dim` is the prompt
    and observation tokens' width; `max_steps` the longest trajectory it reads (step embeddings)."""

    part: ClassVar[str] = "vima"
    embed_dim: int = 768
    layers: int = 11
    heads: int = 12
    mlp_ratio: float = 4.0
    dropout: float = 0.1
    max_steps: int = 16
    position_bins: int = 64
    rotation_bins: int = 36
    observation: str = "objects"
    prompt_in: str = "cross-attention"
    patch_size: int = 16
    resampler_latents: int = 4
    action_decoder: str = "bins"
    optim: OptimConfig = field(default_factory=lambda: OptimConfig(lr=1e-4, warmup_steps=7000, batch_size=128))

    def validate(self):
        self._positive("embed_dim", "layers", "heads", "max_steps", "position_bins", "rotation_bins", "patch_size",
                       "resampler_latents")
        self._divides("embed_dim", "heads")
        self._fraction("dropout")
        self._one_of("observation", OBSERVATION_TOKENS)
        self._one_of("prompt_in", PROMPT_INPUTS)
        self._one_of("action_decoder", ACTION_DECODERS)


@dataclass
class VIMAConfig(CoTDiffusionConfig):
    """A `CoTDiffusionConfig` with VIMA's decoder (`vima`) and the settings the method fixes
    (`FIXED`: `VIMA_FIXED`; a subclass for a variant adds its own)."""

    vima: VIMADecoderConfig = field(default_factory=VIMADecoderConfig)

    FIXED: ClassVar[dict[str, Any]] = {**VIMA_FIXED, "vima.observation": "objects", "vima.prompt_in": "cross-attention"}
    METHOD: ClassVar[str] = "VIMA"

    AGREEMENT: ClassVar[dict[str, tuple[str, ...]]] = {
        **SHARED_FIELDS, "embed_dim": (*SHARED_FIELDS["embed_dim"], "vima.embed_dim")}

    @classmethod
    def from_preset(cls, preset: str, **overrides) -> "VIMAConfig":
        parts = _preset(preset)
        embed = parts.get("prompt_encoder", {}).get("embed_dim", VIMADecoderConfig.embed_dim)
        data = {"preset": preset, **parts, "vima": {**VIMA_PRESETS[preset], "embed_dim": embed}}
        return cls.from_dict(merge_dicts(data, nest_overrides({**cls.FIXED, **overrides})))


class PatchTokens(nn.Module):
    """An observation's image patches as tokens (Gato, and Flamingo before its resampler): each
    view cut into `patch_size` squares, each square linearly embedded, plus its position, its
    view and the end effector."""

    def __init__(self, cfg: VIMADecoderConfig, image_size: int, num_views: int, num_end_effectors: int):
        super().__init__()
        if image_size % cfg.patch_size:
            raise ValueError(f"vima.patch_size={cfg.patch_size} must divide the image size {image_size}")
        self.num_views = num_views
        self.patches = nn.Conv2d(3, cfg.embed_dim, cfg.patch_size, stride=cfg.patch_size)
        n = (image_size // cfg.patch_size) ** 2
        self.position = nn.Parameter(torch.randn(num_views, n, cfg.embed_dim) * 0.02)
        self.end_effector = nn.Embedding(num_end_effectors, cfg.embed_dim)

    def forward(self, rgb: torch.Tensor, end_effector: torch.Tensor) -> torch.Tensor:
        """rgb (B, V, 3, H, W) uint8, end_effector (B,) -> tokens (B, V * n, D)."""
        b, v = rgb.shape[:2]
        x = self.patches(rgb.flatten(0, 1).float() / 127.5 - 1)  # (B V, D, h, w)
        x = x.flatten(2).transpose(1, 2).reshape(b, v, -1, x.shape[1]) + self.position
        return x.flatten(1, 2) + self.end_effector(end_effector)[:, None]


class Resampler(nn.Module):
    """Flamingo's Perceiver resampler: `resampler_latents` learnt queries attend to the patches
    (one block of self-attention over the latents, cross-attention to the patches, MLP)."""

    def __init__(self, cfg: VIMADecoderConfig):
        super().__init__()
        self.latents = nn.Parameter(torch.randn(cfg.resampler_latents, cfg.embed_dim) * 0.02)
        self.block = CrossAttentionBlock(cfg.embed_dim, cfg.heads, cfg.mlp_ratio, cfg.dropout)

    def forward(self, patches: torch.Tensor) -> torch.Tensor:
        return self.block(self.latents.expand(len(patches), -1, -1), patches)


class VIMADecoder(nn.Module):
    """Trajectory tokens -> the action query's output; action tokens from actions; the bins."""

    def __init__(self, cfg: VIMADecoderConfig, normalized_dim: int):
        super().__init__()
        self.cfg = cfg
        d = cfg.embed_dim
        self.query = nn.Parameter(torch.randn(d) * 0.02)
        self.action_embed = mlp([normalized_dim, d, d])
        self.step_embed = nn.Embedding(cfg.max_steps, d)
        self.kind_embed = nn.Embedding(3, d)
        if cfg.prompt_in == "prefix":  # one causal sequence [prompt, separator, trajectory]
            self.separator = nn.Parameter(torch.randn(d) * 0.02)
            self.blocks = nn.ModuleList(SelfAttentionBlock(d, cfg.heads, cfg.mlp_ratio, cfg.dropout, causal=True)
                                        for _ in range(cfg.layers))
        else:
            self.blocks = nn.ModuleList(CrossAttentionBlock(d, cfg.heads, cfg.mlp_ratio, cfg.dropout, causal=True)
                                        for _ in range(cfg.layers))
        self.norm = nn.LayerNorm(d)
        # per action dimension (x0, y0, yaw0, x1, y1, yaw1): its own categorical head
        self.heads = nn.ModuleList(nn.Linear(d, cfg.rotation_bins if dim in (2, 5) else cfg.position_bins)
                                   for dim in range(6)) if cfg.action_decoder == "bins" else None

    def forward(self, obs: torch.Tensor, obs_mask: torch.Tensor, actions: torch.Tensor,
                prompt: torch.Tensor, prompt_mask: torch.Tensor, lengths: torch.Tensor | None = None) -> torch.Tensor:
        """obs (B, T, N, D) object tokens of x_0..x_{T-1} with mask (B, T, N); actions (B, T-1, A)
        normalised a_1..a_{T-1}; prompt tokens (B, L, D) with mask (B, L); `lengths` (B,): each
        trajectory's steps, a shorter one left-padded (its first T - length steps are not read)
        -> the query's output at the last step (B, D), which predicts a_T."""
        b, t, n, d = obs.shape
        if t > self.cfg.max_steps:
            raise ValueError(f"a trajectory of {t} steps; vima.max_steps is {self.cfg.max_steps}")
        lengths = torch.full((b,), t, device=obs.device) if lengths is None else lengths.to(obs.device)
        pad = (t - lengths)[:, None]
        position = torch.arange(t, device=obs.device)[None]
        valid = position >= pad  # (B, T): the steps that are the trajectory's
        acts = self.action_embed(actions) if actions.shape[1] else obs.new_zeros(b, 0, d)
        acts = torch.cat([acts, obs.new_zeros(b, 1, d)], dim=1)  # the last step's action is what is asked
        steps = self.step_embed((position - pad).clamp(min=0))[:, :, None]  # each step's own index
        kinds = self.kind_embed.weight
        tokens = torch.cat([obs + kinds[OBS], self.query.expand(b, t, 1, d) + kinds[QUERY],
                            acts[:, :, None] + kinds[ACTION]], dim=2) + steps  # (B, T, N + 2, D)
        mask = torch.cat([obs_mask, torch.ones(b, t, 1, dtype=torch.bool, device=obs.device),
                          torch.ones(b, t, 1, dtype=torch.bool, device=obs.device)], dim=2)
        mask[:, -1, -1] = False  # a_T is not known
        mask &= valid[:, :, None]  # padding steps are never attended to
        x, x_mask = tokens.reshape(b, t * (n + 2), d), mask.reshape(b, t * (n + 2))
        if self.cfg.prompt_in == "prefix":
            lead = prompt.shape[1] + 1
            x = torch.cat([prompt, self.separator.expand(b, 1, d), x], dim=1)
            x_mask = torch.cat([prompt_mask.bool(), torch.ones(b, 1, dtype=torch.bool, device=x.device), x_mask], 1)
            for block in self.blocks:
                x = block(x, x_mask)
            x = x[:, lead:]
        else:
            for block in self.blocks:
                x = block(x, prompt, x_mask, prompt_mask)
        return self.norm(x.reshape(b, t, n + 2, d)[:, -1, n])

    def logits(self, h: torch.Tensor) -> list[torch.Tensor]:
        return [head(h) for head in self.heads]


class VIMAPolicy(CoTDiffusionPolicy):
    """VIMA; see the module docstring. `cfg` is a `VIMAConfig`."""

    CONFIG_CLASS = VIMAConfig
    STAGE_PART = {"policy": "vima"}
    STAGE_FIELDS = {"policy": {"frames": ("x_prev",), "segmentation": True, "prompt": True, "history": True}}
    STAGE_CONFIG_PARTS = {"policy": ("object_encoder", "prompt_encoder", "observation", "vima")}
    STAGE_WEIGHTS = {"policy": ("encoder.", "decoder.", "normalizer.", "patch_tokens.", "resampler.",
                                "action_maps.")}
    BUILT_ON = {"policy": ()}

    def build_modules(self, cfg: VIMAConfig) -> None:
        self.encoder = MultimodalEncoder(cfg.object_encoder, cfg.prompt_encoder, cfg.observation)
        self.normalizer = ActionNormalizer(6, (2, 5), "minmax")
        self.decoder = VIMADecoder(cfg.vima, self.normalizer.normalized_dim)
        self.patch_tokens = None if cfg.vima.observation == "objects" else PatchTokens(
            cfg.vima, cfg.data.image_size, len(cfg.data.views), cfg.observation.num_end_effectors)
        self.resampler = Resampler(cfg.vima) if cfg.vima.observation == "resampled" else None
        self.action_maps = None
        if cfg.vima.action_decoder == "maps":  # the low-level head's maps, conditioned on the query
            # no subgoal image to match the turn against: the turn is read as bins
            maps_cfg = replace(cfg.low_level, flip_augment=False, reverse_augment=False, colour_augment=False,
                               object_colour_augment=0.0, stack_augment=0.0, turn_in_place_augment=0.0, turn="bins",
                               test_flips=False, turn_test_flips=False)
            self.action_maps = MapGCBC(maps_cfg, ConditionedTopViewMaps(maps_cfg, cfg.vima.embed_dim))

    @property
    def device(self) -> torch.device:
        return self.decoder.query.device

    @property
    def prompt_tokenizer(self):
        return self.encoder.prompt.tokenizer

    def stage_module(self, stage: str) -> nn.Module:
        if stage not in STAGES:
            raise ValueError(f"VIMA's stages are {list(STAGES)}, got {stage!r}")
        return nn.ModuleList([m for m in (self.encoder, self.decoder, self.patch_tokens, self.resampler,
                                          self.action_maps) if m is not None])

    def prepare_stage(self, stage: str, dataset) -> None:
        """Fit the action bins' range to the training actions (before the first step)."""
        self.normalizer.fit(dataset.actions().to(self.device))

    # ------------------------------------------------------------------ action bins
    def to_bins(self, actions: torch.Tensor) -> torch.Tensor:
        """(B, 6) actions -> (B, 6) bin indices (positions over the fitted range, yaws over a turn)."""
        cfg, out = self.cfg.vima, []
        z = self.normalizer.normalize(actions)  # positions in [-1, 1] (minmax)
        linear = iter(self.normalizer.linear_slots)
        for dim in range(6):
            if dim in (2, 5):
                u = (actions[:, dim] + math.pi) / (2 * math.pi)
                out.append((u * cfg.rotation_bins).floor().long() % cfg.rotation_bins)
            else:
                u = (z[:, next(linear)] + 1) / 2
                out.append((u * cfg.position_bins).floor().long().clamp(0, cfg.position_bins - 1))
        return torch.stack(out, dim=1)

    def from_bins(self, bins: torch.Tensor) -> torch.Tensor:
        """(B, 6) bin indices -> actions at the bins' centres."""
        cfg = self.cfg.vima
        z = torch.zeros(len(bins), self.normalizer.normalized_dim, device=bins.device)
        linear = iter(self.normalizer.linear_slots)
        yaws = {}
        for dim in range(6):
            centre = (bins[:, dim].float() + 0.5)
            if dim in (2, 5):
                yaws[dim] = centre / cfg.rotation_bins * 2 * math.pi - math.pi
            else:
                z[:, next(linear)] = centre / cfg.position_bins * 2 - 1
        action = self.normalizer.denormalize(z)
        for dim, yaw in yaws.items():
            action[:, dim] = torch.atan2(torch.sin(yaw), torch.cos(yaw))
        return action

    # ------------------------------------------------------------------ training
    def observation_tokens(self, rgb, seg, end_effector, object_ids):
        """Frames (F, V, 3, H, W) -> tokens (F, N, D) and mask (F, N), as `vima.observation` says."""
        if self.cfg.vima.observation == "objects":
            return self.encoder.encode_observation(rgb, seg, end_effector, object_ids)
        tokens = self.patch_tokens(rgb, end_effector)
        if self.resampler is not None:
            tokens = self.resampler(tokens)
        return tokens, torch.ones(tokens.shape[:2], dtype=torch.bool, device=tokens.device)

    def _trajectory(self, rgb: list[torch.Tensor], seg: list[torch.Tensor], end_effector: torch.Tensor,
                    object_ids, actions: list[torch.Tensor]):
        """Per sample keyframes (T_b, V, 3, H, W) and past actions (T_b - 1, 6) -> the decoder's
        padded inputs: obs (B, T, N, D), mask (B, T, N), normalised actions (B, T - 1, A) and the
        lengths (B,). Shorter trajectories are left-padded (the decoder masks those steps)."""
        lengths = [len(r) for r in rgb]
        t = max(lengths)
        flat_rgb, flat_seg = torch.cat(rgb).to(self.device), torch.cat(seg).to(self.device)
        ee = torch.cat([end_effector[b].expand(n) for b, n in enumerate(lengths)]).to(self.device)
        ids = None if object_ids is None else [object_ids[b] for b, n in enumerate(lengths) for _ in range(n)]
        tokens, mask = self.observation_tokens(flat_rgb, flat_seg, ee, ids)
        n, d = tokens.shape[1], tokens.shape[2]
        b = len(rgb)
        obs = tokens.new_zeros(b, t, n, d)
        obs_mask = torch.zeros(b, t, n, dtype=torch.bool, device=self.device)
        acts = tokens.new_zeros(b, t - 1, self.normalizer.normalized_dim)
        start = 0
        for i, length in enumerate(lengths):
            obs[i, t - length:] = tokens[start:start + length]
            obs_mask[i, t - length:] = mask[start:start + length]
            if length > 1:
                acts[i, t - length:] = self.normalizer.normalize(actions[i].to(self.device))
            start += length
        return obs, obs_mask, acts, torch.tensor(lengths, device=self.device)

    def forward(self, batch: Mapping[str, Any], stage: str,
                generator: torch.Generator | None = None) -> tuple[torch.Tensor, dict[str, float]]:
        """Cross-entropy of each action dimension's bin of a_i given the prompt and the history."""
        self.stage_module(stage)
        object_ids = [[int(i) for i in o] for o in batch["objects"]] if "objects" in batch else None
        end_effector = torch.as_tensor(batch["end_effector"]).reshape(-1)
        obs, obs_mask, acts, lengths = self._trajectory(list(batch["history_rgb"]), list(batch["history_seg"]),
                                                        end_effector, object_ids, list(batch["history_actions"]))
        prompt, prompt_mask = self.encoder.encode_prompt(list(batch["prompt"]))
        h = self.decoder(obs, obs_mask, acts, prompt, prompt_mask, lengths)
        if self.action_maps is not None:  # the current frame x_{i-1} is the last of the history
            current = torch.stack([r[-1] for r in batch["history_rgb"]]).to(self.device)
            return self.action_maps.loss(current, h, end_effector.to(self.device), batch["action"].to(self.device))
        logits = self.decoder.logits(h)
        target = self.to_bins(batch["action"].to(self.device))
        losses = [F.cross_entropy(lg, target[:, k]) for k, lg in enumerate(logits)]
        loss = torch.stack(losses).sum()
        with torch.no_grad():
            hit = torch.stack([lg.argmax(-1) == target[:, k] for k, lg in enumerate(logits)], dim=1)
        return loss, {"loss": loss.item(), "bin_acc": float(hit.float().mean()),
                      "all_bins_acc": float(hit.all(dim=1).float().mean())}

    # ------------------------------------------------------------------ closed loop
    def reset(self, prompt: Mapping[str, Any], obs: Mapping[str, Any] | None = None, seed: int | None = None):
        """Start an episode: encode the prompt; the trajectory starts empty."""
        self.eval()
        self._warn_unknown_words(prompt)
        with torch.no_grad():
            tokens, mask = self.encoder.encode_prompt([prompt])
        self._loop = {"prompt": tokens, "prompt_mask": mask, "rgb": [], "seg": [], "actions": []}
        self.last_info = {}

    @torch.no_grad()
    def act(self, obs: Mapping[str, Any]) -> np.ndarray | None:
        """The next primitive (float32 (6,)) from the trajectory so far and this observation;
        None once `vima.max_steps` steps were taken (the decoder reads no longer trajectory)."""
        if self._loop is None:
            raise RuntimeError("call reset(prompt, obs) before act(obs)")
        loop = self._loop
        if len(loop["rgb"]) >= self.cfg.vima.max_steps:
            self.last_info = {"steps": len(loop["actions"]), "done": True}
            return None
        o = self._observation(obs)
        loop["rgb"].append(o["rgb"][0])
        loop["seg"].append(o["seg"][0])
        past = torch.stack(loop["actions"]) if loop["actions"] else torch.zeros(0, 6, device=self.device)
        obs_tokens, obs_mask, acts, _ = self._trajectory(
            [torch.stack(loop["rgb"])], [torch.stack(loop["seg"])], o["end_effector"], o["object_ids"], [past])
        h = self.decoder(obs_tokens, obs_mask, acts, loop["prompt"], loop["prompt_mask"])
        if self.action_maps is not None:
            action = self.action_maps.act(o["rgb"], h, o["end_effector"])[0]
        else:
            bins = torch.stack([lg.argmax(-1) for lg in self.decoder.logits(h)], dim=1)
            action = self.from_bins(bins)[0]
        loop["actions"].append(action)
        self.last_info = {"steps": len(loop["actions"]), "done": False}
        return action.float().cpu().numpy()

    # ------------------------------------------------------------------ checkpoints
    def save_pretrained(self, path) -> Path:
        """Write config.json, model.safetensors and tokenizer/ into `path`."""
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        self.cfg.save(path / CONFIG_NAME)
        save_model(self, str(path / WEIGHTS_NAME))
        self.prompt_tokenizer.save_pretrained(path / TOKENIZER_DIR)
        return path

    def load_scheduler_configs(self, path) -> None:
        """VIMA samples nothing: there are no scheduler configs to load."""

    def num_parameters(self) -> dict[str, int]:
        parts = {"encoder": self.encoder, "decoder": self.decoder, "patch_tokens": self.patch_tokens,
                 "resampler": self.resampler, "action_maps": self.action_maps}
        parts = {k: m for k, m in parts.items() if m is not None}
        return {k: sum(p.numel() for p in m.parameters()) for k, m in parts.items()}


__all__ = ["STAGES", "VIMA_FIXED", "VIMAConfig", "VIMADecoder", "VIMADecoderConfig", "VIMAPolicy"]
