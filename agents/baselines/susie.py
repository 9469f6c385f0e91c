"""SuSIE (reference §D.4): subgoal images from the current image and the *text* of the prompt.

    python -m agents.train --method susie --data data/demos --preset cpu-small

An InstructPix2Pix-style subgoal model: the current observation x_{i-1} is the image condition
(curr), the prompt's text pieces are the instruction (goals), the next keyframe x_i is the target
(subgoal). Unlike CoTDiffusion it has no alignment module, no grounding maps and no image tokens
of the prompt (a multimodal prompt's images are left out: "Put {dragged_obj} into {base_obj}"
reads as "Put" "into"), and it is trained on forward generation only. The same low-level head as
CoTDiffusion turns its subgoals into primitives. No pretrained InstructPix2Pix weights can be
loaded here, so the UNet and the text encoder (T5, as CoTDiffusion's prompt encoder) are trained
from scratch together in the `planner` stage; their EMA copy (decay `planner.optim.ema_decay`,
0.999 as the reference) samples at test time.

It has no done signal (the reference runs it until the episode ends): `act` draws a subgoal on
every call, so the closed loop ends on success, a failed task or the primitive budget (or after
`inference.max_subgoals`).

Stages: `planner` (UNet + text encoder), `low-level` (as CoTDiffusion's). The config is a
`CoTDiffusionConfig` whose alignment parts (object encoder, observation, alignment, mask decoder,
progress head) are unused; `grounding.enabled` and `planner.grounding_maps` are off.
"""

from __future__ import annotations

from typing import Any, ClassVar, Mapping, Sequence

import numpy as np
import torch
from torch import nn

from agents.config import CoTDiffusionConfig, PlannerConfig, PromptEncoderConfig
from agents.ema import make_ema
from agents.encoder import Prompt, PromptEncoder
from agents.low_level import FailedPicks, LowLevelPolicy
from agents.planner import VisualPlanner
from agents.policy import STAGE_FIELDS, CoTDiffusionPolicy
from agents import samplers

STAGES = ("planner", "low-level")
#: What SuSIE turns off of a CoTDiffusion preset (and refuses when set otherwise).
SUSIE_FIXED = {"grounding.enabled": False, "planner.grounding_maps": False, "inference.done_from": "progress_head"}


class SuSIEConfig(CoTDiffusionConfig):
    """A `CoTDiffusionConfig` with SuSIE's fixed settings (`SUSIE_FIXED`); see the module docstring."""

    FIXED: ClassVar[dict[str, Any]] = SUSIE_FIXED
    METHOD: ClassVar[str] = "SuSIE"
    FIXED_WHY: ClassVar[str] = "has no grounding module or progress head"


def text_only(prompt: Prompt) -> dict[str, Any]:
    """The prompt's text pieces, its images left out (SuSIE's instruction)."""
    segments = prompt["segments"] if isinstance(prompt, Mapping) else prompt[0]
    return {"segments": [(kind, piece) for kind, piece in segments if kind == "text"], "assets": {}}


class TextConditionedPlanner(VisualPlanner):
    """The visual planner with its own text encoder: the condition is the T5 encoding of the
    prompt's text (`encode_text`); trained (and EMA-averaged) together with the UNet."""

    def __init__(self, cfg: PlannerConfig, prompt_cfg: PromptEncoderConfig):
        super().__init__(cfg)
        self.text = PromptEncoder(prompt_cfg, object_encoder=None)

    def encode_text(self, prompts: Sequence[Prompt]) -> tuple[torch.Tensor, torch.Tensor]:
        return self.text([text_only(p) for p in prompts])


class SuSIEPolicy(CoTDiffusionPolicy):
    """SuSIE with the CoTDiffusion low-level head; see the module docstring. `cfg` is a `SuSIEConfig`."""

    CONFIG_CLASS = SuSIEConfig
    STAGE_FIELDS = {"planner": {"frames": ("x_prev", "x_cur"), "segmentation": False, "prompt": True},
                    "low-level": STAGE_FIELDS["low-level"]}
    # the text encoder is the planner's: its config part is the planner stage's
    STAGE_CONFIG_PARTS = {"planner": ("planner", "prompt_encoder"), "low-level": ("low_level",)}
    STAGE_WEIGHTS = {"planner": ("planner.", "planner_ema."), "low-level": ("low_level.",)}
    BUILT_ON = {"planner": (), "low-level": ()}

    def build_modules(self, cfg: SuSIEConfig) -> None:
        self.alignment = None
        self.planner = TextConditionedPlanner(cfg.planner, cfg.prompt_encoder)
        self.planner_ema = make_ema(self.planner, cfg.planner.optim.ema_decay)
        self.planner_ema.requires_grad_(False)
        self.low_level = LowLevelPolicy(cfg.low_level)
        self.scheduler_configs: dict[str, dict[str, Any]] = samplers.scheduler_configs(cfg.planner)

    @property
    def prompt_tokenizer(self):
        return self.planner.text.tokenizer

    def stage_module(self, stage: str) -> nn.Module:
        if stage not in STAGES:
            raise ValueError(f"SuSIE's stages are {list(STAGES)}, got {stage!r}")
        return {"planner": self.planner, "low-level": self.low_level}[stage]

    def forward(self, batch: Mapping[str, Any], stage: str,
                generator: torch.Generator | None = None) -> tuple[torch.Tensor, dict[str, float]]:
        """The loss of `stage`: the planner's denoising loss of x_i given x_{i-1} and the prompt's
        text (forward generation only), or the low-level head's."""
        self.stage_module(stage)
        if stage == "low-level":
            return super().forward(batch, stage, generator)
        x_prev, x_cur = batch["x_prev"].to(self.device), batch["x_cur"].to(self.device)
        tokens, mask = self.planner.text(self.instructions(batch))
        forward = torch.full((len(x_prev),), VisualPlanner.FORWARD, dtype=torch.long, device=self.device)
        return self.planner(x_cond=x_prev, x_target=x_cur, cond_tokens=tokens, cond_mask=mask.bool(),
                            direction=forward, generator=generator)

    def instructions(self, batch: Mapping[str, Any]) -> list[dict[str, Any]]:
        """The text condition of each sample in training: its prompt's text pieces."""
        return [text_only(p) for p in batch["prompt"]]

    def grounding_maps(self, *args, **kwargs):
        raise RuntimeError("SuSIE has no grounding module")

    # ------------------------------------------------------------------ closed loop
    def reset(self, prompt: Mapping[str, Any], obs: Mapping[str, Any] | None = None, seed: int | None = None):
        """Start an episode: encode the prompt's text with the acting (EMA) planner's encoder."""
        self.eval()
        self._warn_unknown_words(prompt)
        generator = torch.Generator(device=self.device)
        generator.manual_seed(self.cfg.inference.seed if seed is None else int(seed))
        with torch.no_grad():
            tokens, mask = self.acting_planner.encode_text([prompt])
        self._loop = {"cond": tokens, "cond_mask": mask.bool(), "generator": generator, "subgoals": 0,
                      "failed_picks": FailedPicks(self.cfg.low_level.top_view_index)}
        self.last_subgoal, self.last_info = None, {}

    @torch.no_grad()
    def act(self, obs: Mapping[str, Any]) -> np.ndarray | None:
        """The next subgoal from the current observation and the text, and the low-level head's
        primitive towards it (float32 (6,)); None only after `inference.max_subgoals` subgoals."""
        if self._loop is None:
            raise RuntimeError("call reset(prompt, obs) before act(obs)")
        loop, limit = self._loop, self.cfg.inference.max_subgoals
        self.last_info = {"subgoals": loop["subgoals"]}
        if limit is not None and loop["subgoals"] >= limit:
            self.last_info["done"] = True
            return None
        o = self._observation(obs)
        subgoal = self.subgoal(o["rgb"], loop["cond"], loop["cond_mask"], generator=loop["generator"])
        return self.act_towards(subgoal, o)

    def num_parameters(self) -> dict[str, int]:
        parts = {"text_encoder": self.planner.text, "planner": self.planner, "low_level": self.low_level}
        counts = {k: sum(p.numel() for p in m.parameters()) for k, m in parts.items()}
        counts["planner"] -= counts["text_encoder"]
        return counts


__all__ = ["STAGES", "SUSIE_FIXED", "SuSIEConfig", "SuSIEPolicy", "TextConditionedPlanner", "text_only"]
