"""CoTDiffusion as one policy object: the multimodal encoder and semantic alignment module (with
the mask decoder and progress head of its pre-training), the visual planner and its EMA copy,
and the low-level head, with the training losses of the three stages of the reference's
Algorithm 1 and a closed loop ("generate the next subgoal image, then act").

    policy = CoTDiffusionPolicy(CoTDiffusionConfig.from_preset("cpu-tiny"))
    loss, info = policy(batch, "align")        # a KeyframeDataset batch (collate)
    policy.save_pretrained("run/policy");  policy = CoTDiffusionPolicy.from_pretrained("run/policy")
    policy.reset(sample["prompt"], obs0);  action = policy.act(obs)   # None once the chain is done

Stages (`forward(batch, stage) -> (loss, info)`), on a step i = 1..K of an episode:

- `align`: S(x_0, x_{i-1}, P) and S(x_0, x_i, P) each predict the residual mask to the next
  keyframe (mask decoder) and whether the chain is done / its progress (progress head); the
  encoder, S and both heads are trained (`agents.alignment.AlignmentModel.forward`).
- `planner`: forward generation x_{i-1} -> x_i and backward generation x_i -> x_{i-1}, both
  conditioned on the prompt tokens and z_align = S(x_0, x_{i-1}, P) of the frozen encoder and
  alignment module (Algorithm 1 updates phi only). The reference writes z_align^i = S(x_0, x_i,
  P); we condition on the z_align of the image the planner starts from, as in pre-training
  (there S(x_0, x_i) describes the change x_i -> x_{i+1}) and as at test time, where the next
  keyframe is not known yet.
- `low-level`: p_psi(a_i | x_{i-1}, x_i): the primitive that led from keyframe i-1 to
  keyframe i, given both images and the end effector (the normaliser must be fitted first;
  `agents.train` fits it on the training data's actions).

The EMA copy of the planner (`planner_ema`, decay `planner.optim.ema_decay`) is updated by the
trainer after each planner step (`update_ema`) and used by `act` (`inference.use_ema`).

Checkpoints (`save_pretrained`): config.json (the whole `CoTDiffusionConfig`), model.safetensors
(every weight, the EMA copy and the action normaliser's statistics included; written with
`safetensors.torch.save_model` because the object encoder is shared and T5 ties its
embeddings), tokenizer/ (the prompt tokenizer), samplers.json (the full scheduler config of
every registered sampler, `agents.samplers`: the checkpoint samples with these, whatever the
code's settings become) and normalizer.json (a readable copy of the normaliser's statistics; the
weights file is what is loaded). `from_pretrained(path)` needs nothing else, except the
pretrained T5 directory when the config names one (`prompt_encoder.text_encoder_path`). A
checkpoint without samplers.json (saved before it was written) loads with a warning and samples
with the settings of that time (`agents.samplers.LEGACY_SETTINGS`).
"""

from __future__ import annotations

import json
import os
import re
import warnings
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch
from safetensors.torch import load_model, save_model
from torch import nn

from agents import samplers
from agents.alignment import AlignmentModel, episode_frame_phases
from agents.config import PART_CONFIGS, CoTDiffusionConfig
from agents.drafts import draft_channels, draft_subgoal
from agents.ema import make_ema
from agents.grounding import grounding_targets, planner_maps, prompt_slots
from agents.low_level import FailedPicks, LowLevelPolicy, top_view_changed
from agents.planner import VisualPlanner, forward_backward_batch, planner_condition
from agents.sampling import sample

STAGES = ("align", "planner", "low-level")
#: The config part that holds each stage's optimiser (`<part>.optim`).
STAGE_PART = {"align": "alignment", "planner": "planner", "low-level": "low_level"}
#: What each stage's `forward` reads of a `KeyframeDataset` sample (`dataset.with_fields(**...)`).
STAGE_FIELDS = {
    "align": {"frames": ("x0", "x_prev", "x_cur", "x_next"), "segmentation": True, "prompt": True},
    "planner": {"frames": ("x0", "x_prev", "x_cur"), "segmentation": True, "prompt": True},
    "low-level": {"frames": ("x_prev", "x_cur"), "segmentation": True, "prompt": False},  # for object recolouring
}
CONFIG_NAME = "config.json"
WEIGHTS_NAME = "model.safetensors"
TOKENIZER_DIR = "tokenizer"
NORMALIZER_NAME = "normalizer.json"
SAMPLERS_NAME = "samplers.json"


def check_stage(stage: str) -> str:
    if stage not in STAGES:
        raise ValueError(f"stage must be one of {STAGES}, got {stage!r}")
    return stage


def _to_device(batch: Mapping[str, Any], device: torch.device) -> dict:
    return {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}


class CoTDiffusionPolicy(nn.Module):
    """See the module docstring. `cfg` is a `CoTDiffusionConfig`."""

    #: The config class saved beside the weights, and what each stage reads of a sample.
    CONFIG_CLASS: type[CoTDiffusionConfig] = CoTDiffusionConfig
    STAGE_FIELDS: Mapping[str, Mapping[str, Any]] = STAGE_FIELDS
    #: The config parts and the weights (state-dict prefixes) of each stage's modules, and the
    #: stages each is trained on top of: the planner on the frozen alignment module; the low-level
    #: head stands alone (its own encoder, the true keyframes), so it may come before the planner.
    STAGE_CONFIG_PARTS: Mapping[str, tuple[str, ...]] = {"align": tuple(PART_CONFIGS), "planner": ("planner",),
                                                         "low-level": ("low_level",)}
    STAGE_WEIGHTS: Mapping[str, tuple[str, ...]] = {"align": ("alignment.",), "planner": ("planner.", "planner_ema."),
                                                    "low-level": ("low_level.",)}
    BUILT_ON: Mapping[str, tuple[str, ...]] = {"align": (), "planner": ("align",), "low-level": ()}
    #: The config part holding each stage's optimiser (`<part>.optim`).
    STAGE_PART: Mapping[str, str] = STAGE_PART

    def __init__(self, cfg: CoTDiffusionConfig):
        super().__init__()
        if not isinstance(cfg, self.CONFIG_CLASS):
            raise TypeError(f"cfg must be a {self.CONFIG_CLASS.__name__}, got {type(cfg).__name__}")
        self.cfg = cfg
        self.build_modules(cfg)
        # parameters frozen by the config (e.g. a pretrained T5 with freeze_text_encoder) stay frozen
        self._frozen = {name for name, p in self.named_parameters() if not p.requires_grad}
        self._loop: dict[str, Any] | None = None
        self._warned_words: set[tuple[str, ...]] = set()  # sets of unknown prompt words already warned about
        self.last_subgoal: torch.Tensor | None = None
        self.last_info: dict[str, float] = {}

    def build_modules(self, cfg: CoTDiffusionConfig) -> None:
        """The method's modules (a baseline that subclasses this policy builds its own)."""
        self.alignment = AlignmentModel(cfg.alignment_parts())
        self.planner = VisualPlanner(cfg.planner)
        self.planner_ema = make_ema(self.planner, cfg.planner.optim.ema_decay)
        self.planner_ema.requires_grad_(False)
        self.low_level = LowLevelPolicy(cfg.low_level)
        # {sampler: diffusers scheduler config}: the code's settings now; a checkpoint's when loaded
        self.scheduler_configs: dict[str, dict[str, Any]] = samplers.scheduler_configs(cfg.planner)

    # ------------------------------------------------------------------ training
    @property
    def device(self) -> torch.device:
        return self.planner.null_token.device

    def stage_fields(self, stage: str) -> dict[str, Any]:
        """`STAGE_FIELDS[stage]`, plus every keyframe's segmentation (`episode_seg`) where the
        grounding module needs it (read only then: it is per-sample I/O): the align stage with
        `grounding.source_any_unplaced`, the align and planner stages with `progress="phase"`."""
        fields = dict(self.STAGE_FIELDS[stage])
        grounding = getattr(getattr(self, "alignment", None), "grounding", None)
        if grounding is not None and ((stage == "align" and grounding.cfg.source_any_unplaced)
                                      or (stage in ("align", "planner") and grounding.cfg.progress == "phase")):
            fields["episode"] = True
        return fields

    def stage_module(self, stage: str) -> nn.Module:
        """The module a stage trains: `alignment` (encoder, S, mask decoder, progress head),
        `planner` or `low_level`."""
        return {"align": self.alignment, "planner": self.planner, "low-level": self.low_level}[check_stage(stage)]

    def set_stage(self, stage: str) -> nn.Module:
        """Make only `stage_module(stage)` trainable (less what the config freezes); returns it."""
        module = self.stage_module(stage)
        trainable = {id(p) for p in module.parameters()}
        for name, p in self.named_parameters():
            p.requires_grad_(id(p) in trainable and name not in self._frozen)
        return module

    def forward(self, batch: Mapping[str, Any], stage: str,
                generator: torch.Generator | None = None) -> tuple[torch.Tensor, dict[str, float]]:
        """The loss of `stage` on a `KeyframeDataset` batch (see the module docstring)."""
        check_stage(stage)
        batch = _to_device(batch, self.device)
        if stage == "align":
            return self.alignment(batch, residual_threshold=self.cfg.data.residual_threshold)
        if stage == "planner":
            tokens, mask = self.frozen_condition(batch["x0"], batch["seg0"], batch["x_prev"], batch["seg_prev"],
                                                 batch["end_effector"], batch["prompt"], _object_ids(batch))
            spatial = backward = None
            if self.cfg.planner.grounding_maps:
                spatial, _ = self.grounding_maps(batch["x0"], batch["x_prev"], batch["step"] - 1, batch["prompt"],
                                                 source_hint=self.demonstrated_source(batch),
                                                 phase=self.demonstrated_phase(batch, batch["step"] - 1))
                if self.cfg.planner.grounded_draft:  # backward: the object moved back, drafted from x_i
                    ids = _object_ids(batch)
                    drawn = self.demonstrated_maps(batch, spatial) if self.cfg.planner.draft_from_demonstration \
                        else spatial
                    backward = self.with_draft(spatial.flip(1), batch["x_cur"], batch["seg_cur"], ids, drawn.flip(1))
                    spatial = self.with_draft(spatial, batch["x_prev"], batch["seg_prev"], ids, drawn)
            kwargs = forward_backward_batch(batch["x_prev"], batch["x_cur"], tokens, mask, spatial, backward)
            return self.planner(**kwargs, generator=generator)
        return self.low_level(batch["x_prev"], batch["x_cur"], batch["end_effector"], batch["action"],
                              generator=generator, obs_seg=batch.get("seg_prev"), goal_seg=batch.get("seg_cur"),
                              object_ids=_object_ids(batch))

    @torch.no_grad()
    def frozen_condition(self, x0, seg0, x, seg, end_effector, prompts, object_ids=None):
        """The planner's condition (prompt tokens + z_align of S(x_0, x, P)) from the encoder and
        alignment module in eval mode, without gradients."""
        was_training = self.alignment.training
        self.alignment.eval()
        try:
            z, prompt_tokens, prompt_mask = self.alignment.align(x0, seg0, x, seg, end_effector, list(prompts),
                                                                 object_ids)
        finally:
            self.alignment.train(was_training)
        return planner_condition(prompt_tokens, prompt_mask, z)

    def demonstrated_phase(self, batch: Mapping[str, Any], frames: torch.Tensor) -> torch.Tensor | None:
        """With `grounding.progress="phase"`, the phase (B,) of the demonstration's step into
        each sample's keyframe `frames` (from its `episode_seg`), for the grounding module's
        context; else None."""
        g = self.cfg.grounding
        if g.progress != "phase":
            return None
        phase, _ = episode_frame_phases(batch, torch.as_tensor(frames).tolist(), g.top_view_index,
                                        g.min_changed_pixels, streams=1, device=self.device)
        return phase

    def demonstrated_source(self, batch: Mapping[str, Any]) -> torch.Tensor | None:
        """With `grounding.source_any_unplaced` and `planner_on_one_source`, the pixels (B, H, W) of the object the
        demonstration moves from x_{i-1} to x_i, for the planner's training maps; else None (the
        maps are the module's own, as at test time)."""
        grounding = self.alignment.grounding
        if grounding is None or not (grounding.cfg.source_any_unplaced and grounding.cfg.planner_on_one_source):
            return None
        v = grounding.cfg.top_view_index
        source, _, valid = grounding_targets(batch["seg_prev"][:, v], batch["seg_cur"][:, v], list(batch["objects"]),
                                             grounding.cfg.min_changed_pixels)
        return source & valid[:, None, None]

    def demonstrated_maps(self, batch: Mapping[str, Any], maps: torch.Tensor) -> torch.Tensor:
        """`planner.draft_from_demonstration`: maps (B, 2, H, W) on what the demonstration moved from
        x_{i-1} to x_i (its pixels before, after), to draw the training drafts from; `maps` (the
        module's) where nothing moved."""
        grounding = self.alignment.grounding
        v = grounding.cfg.top_view_index
        source, destination, valid = grounding_targets(batch["seg_prev"][:, v], batch["seg_cur"][:, v],
                                                       list(batch["objects"]), grounding.cfg.min_changed_pixels)
        shown = torch.stack([source, destination], 1).to(maps.dtype)
        return torch.where(valid[:, None, None, None], shown, maps)

    def committed_source(self, source_logits: torch.Tensor, o: Mapping[str, Any]) -> torch.Tensor | None:
        """With `grounding.source_any_unplaced` and `planner_on_one_source`, the pixels (1, H, W) of the object under the
        source map's most likely pixel (its segmentation id in the observation `o`; the map may
        share its mass among several valid objects, the planner was trained on one): the closed
        loop's stand-in for the demonstrated source of training. None without the option, or
        where that pixel is on no object."""
        grounding = self.alignment.grounding
        if grounding is None or not (grounding.cfg.source_any_unplaced and grounding.cfg.planner_on_one_source):
            return None
        seg = o["seg"][:, grounding.cfg.top_view_index]
        peak = int(seg.flatten()[source_logits.flatten().argmax()])
        if o["object_ids"] is not None and peak not in o["object_ids"][0]:
            return None
        return seg == peak

    @torch.no_grad()
    def grounding_maps(self, x0, x, subgoals, prompts, source_hint: torch.Tensor | None = None,
                       phase: torch.Tensor | None = None) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The frozen grounding module (eval mode, no gradients) on (x_0, x, the number of subgoals
        drawn before x's, the prompts): the planner's maps (B, 2, H, W) and the module's outputs.
        `source_hint` (B, H, W) bool, a chosen source's pixels (samples without any keep the
        module's own): the source map is restricted to them and the destination conditioned on
        them (`destination_from_source`). `phase` (B,): the chain's phase at x
        (`grounding.progress="phase"`)."""
        grounding = self.alignment.grounding
        if grounding is None:
            raise RuntimeError("this policy has no grounding module (grounding.enabled=false)")
        was_training = grounding.training
        grounding.eval()
        try:
            slots = prompt_slots(list(prompts), grounding.cfg, self.device)
            hint = None if source_hint is None else source_hint.to(self.device)
            out = grounding(x0.to(self.device), x.to(self.device), torch.as_tensor(subgoals), slots, source_hint=hint,
                            phase=None if phase is None else torch.as_tensor(phase))
            if hint is not None:
                given = hint.flatten(1).any(1)[:, None, None]
                out["source"] = torch.where(given & ~hint, torch.finfo(out["source"].dtype).min, out["source"])
        finally:
            grounding.train(was_training)
        return planner_maps(out), out

    def draft(self, maps: torch.Tensor, rgb: torch.Tensor, seg: torch.Tensor, object_ids) -> torch.Tensor:
        """The subgoal drafted from the grounding maps (`agents.drafts.draft_subgoal`, on the
        grounding module's top view): uint8 (B, V, 3, H, W)."""
        return draft_subgoal(rgb, seg, maps, object_ids, self.cfg.grounding.top_view_index)

    def with_draft(self, maps: torch.Tensor, rgb: torch.Tensor, seg: torch.Tensor, object_ids,
                   draft_maps: torch.Tensor | None = None) -> torch.Tensor:
        """The planner's spatial input with `planner.grounded_draft`: the maps (B, 2, H, W), then the
        drafted change of the top view (B, 3, H, W), drawn from `draft_maps` (default `maps`)."""
        draft = self.draft(maps if draft_maps is None else draft_maps, rgb, seg, object_ids)
        return torch.cat([maps, draft_channels(rgb, draft, self.cfg.grounding.top_view_index).to(maps)], dim=1)

    def prepare_stage(self, stage: str, dataset) -> None:
        """Fit what a stage needs from its training data before its first step: the low-level
        head's action normaliser (`dataset` is the `KeyframeDataset`)."""
        if stage == "low-level":
            self.low_level.normalizer.fit(dataset.actions().to(self.device))

    @torch.no_grad()
    def update_ema(self):
        """One EMA update of `planner_ema` from `planner` (after each planner optimiser step)."""
        self.planner_ema.update_parameters(self.planner)

    # ------------------------------------------------------------------ closed loop
    def reset(self, prompt: Mapping[str, Any], obs: Mapping[str, Any] | None = None, seed: int | None = None):
        """Start an episode: encode the prompt (`sample["prompt"]` of the dataset) and the
        initial observation x_0 (`obs`; if None, the first observation given to `act`). Puts
        the policy in eval mode. `seed` (default `inference.seed`) seeds the sampling noise."""
        self.eval()
        self._warn_unknown_words(prompt)
        device = self.device
        generator = torch.Generator(device=device)
        generator.manual_seed(self.cfg.inference.seed if seed is None else int(seed))
        with torch.no_grad():
            prompt_tokens, prompt_mask = self.alignment.encoder.encode_prompt([prompt])
        self._loop = {"prompt": prompt, "prompt_tokens": prompt_tokens, "prompt_mask": prompt_mask, "obs0": None,
                      "rgb0": None, "generator": generator, "subgoals": 0, "reached": 0, "last_rgb": None,
                      "phase": 0, "next_phase": 0, "failed_picks": FailedPicks(self.cfg.low_level.top_view_index)}
        self.last_subgoal, self.last_info = None, {}
        if obs is not None:
            o = self._observation(obs)
            self._loop["obs0"], self._loop["rgb0"] = self._observation_tokens(o), o["rgb"]

    def _warn_unknown_words(self, prompt: Mapping[str, Any]) -> None:
        """Warn (once per set of words) about prompt words the tokenizer never saw in training:
        they are split into pieces the model has not learnt to read (a task it was not trained on)."""
        vocab = self.prompt_tokenizer.get_vocab()
        text = " ".join(piece for kind, piece in prompt.get("segments", ()) if kind == "text")
        unknown = sorted({w for w in re.findall(r"[A-Za-z]+", text) if f"\u2581{w}" not in vocab})
        if unknown and tuple(unknown) not in self._warned_words:
            self._warned_words.add(tuple(unknown))
            warnings.warn(f"prompt words this policy's tokenizer never saw in training: {unknown} (a task or "
                          f"wording it was not trained on; they are read as sub-word pieces)", stacklevel=3)

    @property
    def prompt_tokenizer(self):
        """The tokenizer of the prompt's text (saved in the checkpoint's tokenizer/)."""
        return self.alignment.encoder.prompt.tokenizer

    def _observation(self, obs: Mapping[str, Any]) -> dict[str, Any]:
        """The observation as a batch of one: rgb (1, V, 3, H, W) uint8, seg (1, V, H, W) long,
        end_effector (1,) long, object_ids [[ids]] or None."""
        for key in ("rgb", "segmentation", "end_effector"):
            if key not in obs:
                raise KeyError(f"obs needs {key!r} (rgb, segmentation, end_effector, objects); got {sorted(obs)}")
        device, cfg = self.device, self.cfg
        rgb = torch.as_tensor(np.asarray(obs["rgb"]) if not isinstance(obs["rgb"], torch.Tensor) else obs["rgb"])
        seg = torch.as_tensor(np.asarray(obs["segmentation"]) if not isinstance(obs["segmentation"], torch.Tensor)
                              else obs["segmentation"])
        expected = (len(cfg.data.views), 3, cfg.data.image_size, cfg.data.image_size)
        if rgb.dtype != torch.uint8 or tuple(rgb.shape) != expected:
            raise ValueError(f"obs['rgb'] must be uint8 {expected} (views {list(cfg.data.views)}), got "
                             f"{rgb.dtype} {tuple(rgb.shape)}")
        if tuple(seg.shape) != (expected[0], *expected[2:]):
            raise ValueError(f"obs['segmentation'] must be {(expected[0], *expected[2:])}, got {tuple(seg.shape)}")
        objects = obs.get("objects")
        return {"rgb": rgb[None].to(device), "seg": seg.long()[None].to(device),
                "end_effector": torch.as_tensor(int(obs["end_effector"]), dtype=torch.long, device=device)[None],
                "object_ids": None if objects is None else [[int(i) for i in objects]]}

    def _observation_tokens(self, o: dict[str, Any]):
        with torch.no_grad():
            return self.alignment.encoder.encode_observation(o["rgb"], o["seg"], o["end_effector"], o["object_ids"])

    @torch.no_grad()
    def act(self, obs: Mapping[str, Any]) -> np.ndarray | None:
        """One step of the closed loop: z_align of (x_0, obs, prompt); None if the head
        `inference.done_from` names says the chain is done (none does with "never") or
        `inference.max_subgoals` subgoals were drawn; else the next subgoal image from the current one
        (planner sampler, EMA weights, CFG), kept as `last_subgoal` (uint8 (V, 3, H, W)), and the
        low-level head's primitive action towards it: float32 (6,) = pose0 x, y, yaw, pose1 x, y,
        yaw (as the dataset's `action`).

        `obs`: rgb (V, 3, H, W) uint8, segmentation (V, H, W), end_effector int, objects
        {segmentation id: info} (the ids that are objects; other ids are ignored)."""
        if self._loop is None:
            raise RuntimeError("call reset(prompt, obs) before act(obs)")
        loop, cfg = self._loop, self.cfg
        o = self._observation(obs)
        tokens, mask = self._observation_tokens(o)
        if loop["obs0"] is None:
            loop["obs0"], loop["rgb0"] = (tokens, mask), o["rgb"]
        obs0, obs0_mask = loop["obs0"]
        z = self.alignment.alignment(obs0, obs0_mask, tokens, mask, loop["prompt_tokens"], loop["prompt_mask"])
        done_logit, progress = self.alignment.progress_head(z)
        spatial = maps = None
        if loop["last_rgb"] is not None and (not cfg.inference.count_reached_only
                                             or top_view_changed(loop["last_rgb"], o["rgb"],
                                                                 cfg.grounding.top_view_index)):
            loop["reached"] += 1
            # progress "phase": the step just made is in the phase predicted for it; a phase, once entered, stays
            loop["phase"] = max(loop["phase"], loop["next_phase"])
        if self.alignment.grounding is not None:
            phase = torch.tensor([loop["phase"]])
            spatial, grounded = self.grounding_maps(loop["rgb0"], o["rgb"], torch.tensor([loop["reached"]]),
                                                    [loop["prompt"]], phase=phase)
            committed = self.committed_source(grounded["source"], o)
            if committed is not None:  # the maps as the planner was trained on them: one object's
                spatial, grounded = self.grounding_maps(loop["rgb0"], o["rgb"], torch.tensor([loop["reached"]]),
                                                        [loop["prompt"]], source_hint=committed, phase=phase)
            if "phase" in grounded:
                loop["next_phase"] = int(grounded["phase"].item() > 0)
            if cfg.inference.done_from == "grounding":
                done_logit = grounded["done"]
            maps = spatial
            spatial = spatial if cfg.planner.grounding_maps else None
        done_prob = torch.sigmoid(done_logit).item()
        self.last_info = {"done_prob": done_prob, "progress": progress.item(), "subgoals": loop["subgoals"],
                          "reached": loop["reached"], "phase": loop["phase"]}
        limit = cfg.inference.max_subgoals
        says_done = (cfg.inference.done_from != "never" and done_prob >= cfg.inference.done_threshold
                     and loop["subgoals"] >= cfg.inference.min_subgoals)
        if says_done or (limit is not None and loop["subgoals"] >= limit):
            self.last_info["done"] = True
            return None
        if cfg.inference.subgoal_from == "draft":
            subgoal = self.draft(maps, o["rgb"], o["seg"], o["object_ids"])
        else:
            if spatial is not None and cfg.planner.grounded_draft:
                spatial = self.with_draft(spatial, o["rgb"], o["seg"], o["object_ids"])
            cond, cond_mask = planner_condition(loop["prompt_tokens"], loop["prompt_mask"], z)
            subgoal = self.subgoal(o["rgb"], cond, cond_mask, generator=loop["generator"], spatial=spatial)
        loop["last_rgb"] = o["rgb"]
        return self.act_towards(subgoal, o)

    def act_towards(self, subgoal: torch.Tensor, o: Mapping[str, Any]) -> np.ndarray:
        """The low-level head's primitive (float32 (6,)) from the observation `o` towards
        `subgoal`, no pick within `low_level.failed_pick_radius_m` of one that left this scene as it
        was; counts the subgoal and keeps it as `last_subgoal`."""
        loop = self._loop
        failed = loop["failed_picks"]
        failed.observe(o["rgb"][0])
        action = self.low_level.act(o["rgb"], subgoal, o["end_effector"], generator=loop["generator"],
                                    failed_picks=failed.tensor(self.device))
        failed.acted(o["rgb"][0], action[0])
        loop["subgoals"] += 1
        self.last_subgoal = subgoal[0]
        self.last_info.update(done=False, subgoals=loop["subgoals"])
        return action[0].float().cpu().numpy()

    @torch.no_grad()
    def subgoal(self, rgb: torch.Tensor, cond: torch.Tensor, cond_mask: torch.Tensor,
                generator: torch.Generator | None = None, sampler: str | None = None,
                steps: int | None = None, spatial: torch.Tensor | None = None) -> torch.Tensor:
        """The next subgoal image (uint8 (B, V, 3, H, W)) from the current one `rgb` under the
        planner condition (`planner_condition`) and, with `planner.grounding_maps`, the grounding
        maps `spatial` (`grounding_maps`), as `act` draws it: the EMA planner when
        `inference.use_ema`, `sampler` (default `inference.sampler`) with this policy's scheduler
        config of it, `steps` (default `inference.sampling_steps`), `planner.guidance_scale`."""
        inference = self.cfg.inference
        sampler = inference.sampler if sampler is None else sampler
        return sample(self.acting_planner, rgb, cond, cond_mask, sampler=sampler,
                      steps=inference.sampling_steps if steps is None else steps, generator=generator,
                      scheduler_config=self.scheduler_config(sampler), spatial=spatial)

    @property
    def acting_planner(self) -> VisualPlanner:
        """The planner `act` samples with: the EMA copy when `inference.use_ema`."""
        return self.planner_ema.module if self.cfg.inference.use_ema else self.planner

    def scheduler_config(self, sampler: str) -> dict[str, Any]:
        """The scheduler config this policy samples `sampler` with: its checkpoint's, or, for a
        sampler registered after the checkpoint was saved, the code's settings now."""
        samplers.get_sampler(sampler)
        if sampler not in self.scheduler_configs:
            self.scheduler_configs[sampler] = samplers.scheduler_config(self.cfg.planner, sampler)
        return self.scheduler_configs[sampler]

    def load_scheduler_configs(self, path: str | os.PathLike) -> None:
        """Take the scheduler configs of the checkpoint directory `path` (its samplers.json); a
        checkpoint without one gets the settings of the time before it was written, with a warning."""
        file = Path(path) / SAMPLERS_NAME
        if not file.exists():
            warnings.warn(f"{path}: no {SAMPLERS_NAME} (a checkpoint saved before the sampler settings were "
                          f"kept with the weights): sampling with the settings of that time "
                          f"(agents.samplers.LEGACY_SETTINGS)", stacklevel=2)
            self.scheduler_configs = samplers.legacy_scheduler_configs(self.cfg.planner)
            return
        saved = json.loads(file.read_text())
        if not isinstance(saved, dict):
            raise ValueError(f"{file}: expected {{sampler name: scheduler config}}, got {type(saved).__name__}")
        for name, config in saved.items():
            samplers.check_scheduler_config(config, self.cfg.planner, f"{file}, sampler {name!r}")
        self.scheduler_configs = saved

    # ------------------------------------------------------------------ checkpoints
    def save_pretrained(self, path: str | os.PathLike) -> Path:
        """Write config.json, model.safetensors, tokenizer/, samplers.json and normalizer.json into `path`."""
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        self.cfg.save(path / CONFIG_NAME)
        (path / SAMPLERS_NAME).write_text(json.dumps(self.scheduler_configs, indent=2, sort_keys=True) + "\n")
        save_model(self, str(path / WEIGHTS_NAME))
        self.prompt_tokenizer.save_pretrained(path / TOKENIZER_DIR)
        norm = self.low_level.normalizer
        stats = {k: getattr(norm, k).tolist() for k in ("low", "high", "shift", "scale")}
        (path / NORMALIZER_NAME).write_text(json.dumps(
            {"mode": norm.mode, "fitted": bool(norm.fitted), "angle_dims": list(norm.angle_dims),
             "linear_dims": list(norm.linear_dims), **stats}, indent=2) + "\n")
        return path

    @classmethod
    def from_pretrained(cls, path: str | os.PathLike, device: str | torch.device = "cpu") -> "CoTDiffusionPolicy":
        """Rebuild from a `save_pretrained` directory (the tokenizer from its tokenizer/, the
        samplers' scheduler configs from its samplers.json)."""
        path = Path(path)
        for name in (CONFIG_NAME, WEIGHTS_NAME, TOKENIZER_DIR):
            if not (path / name).exists():
                raise FileNotFoundError(f"{path}: no {name}; not a CoTDiffusionPolicy checkpoint "
                                        f"(save_pretrained writes {CONFIG_NAME}, {WEIGHTS_NAME}, {TOKENIZER_DIR}/)")
        cfg = cls.CONFIG_CLASS.load(path / CONFIG_NAME)
        policy = cls(cfg.with_overrides(**{"prompt_encoder.tokenizer_path": str(path / TOKENIZER_DIR)}))
        policy.cfg = cfg  # as saved: the tokenizer path is where this copy was read from, not part of the model
        load_model(policy, str(path / WEIGHTS_NAME), device=str(device))
        policy.load_scheduler_configs(path)
        return policy.to(device)

    def num_parameters(self) -> dict[str, int]:
        """Trainable-size of each part (the EMA copy not counted)."""
        parts = {"encoder": self.alignment.encoder, "alignment": self.alignment.alignment,
                 "mask_decoder": self.alignment.mask_decoder, "progress_head": self.alignment.progress_head,
                 "planner": self.planner, "low_level": self.low_level}
        if self.alignment.grounding is not None:
            parts["grounding"] = self.alignment.grounding
        return {k: sum(p.numel() for p in m.parameters()) for k, m in parts.items()}


def _object_ids(batch: Mapping[str, Any]):
    return [[int(i) for i in o] for o in batch["objects"]] if "objects" in batch else None


__all__ = ["STAGES", "STAGE_PART", "CoTDiffusionPolicy", "check_stage"]
