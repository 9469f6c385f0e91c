"""The methods `agents.train` trains and evaluation loads: a registry of name -> `Method`.

    python -m agents.train --method cotd ...     # --method's choices: METHODS.names()
    get_method(run_method(run)).load(policy_dir, device)

A `Method` names its policy class (an nn.Module with `save_pretrained` / `from_pretrained`), its
config class (the `ConfigBase` saved beside the weights, made from a preset) and its training
stages in order. A run records its method in RUN/data.json ("method", `agents.runs`); a run
without one (older runs) is cotd.

Adding a method: its policy and config modules, and one `METHODS.register(name)(Method(...))`
line below.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch

from agents.baselines import flamingo, gato, susie, susie_subprompts, vima
from agents.config import CoTDiffusionConfig, ConfigBase
from agents.policy import STAGES, CoTDiffusionPolicy
from agents.registry import Registry

METHODS = Registry("method")


@dataclass(frozen=True)
class Method:
    """A trainable policy: `policy_class(config)` builds it, `config_class.from_preset(preset,
    **overrides)` makes its config, `stages` are what `--stage` may name (in training order)."""

    summary: str
    policy_class: type[torch.nn.Module]
    config_class: type[ConfigBase]
    stages: tuple[str, ...]
    #: The stage without which the closed loop has nothing to act with (a run that trained only
    #: CoTDiffusion's low-level head is not evaluated as the method).
    acting_stage: str = "planner"

    def load(self, path: str | Path, device: str | torch.device = "cpu") -> torch.nn.Module:
        """The policy saved in `path` (a `save_pretrained` directory)."""
        return self.policy_class.from_pretrained(path, device=device)


METHODS.register("cotd")(Method("CoTDiffusion: alignment, visual planner, low-level head", CoTDiffusionPolicy,
                                CoTDiffusionConfig, STAGES))
METHODS.register("susie")(Method("SuSIE: subgoal images from the current image and the prompt's text, same low-level head",
                                 susie.SuSIEPolicy, susie.SuSIEConfig, susie.STAGES))
METHODS.register("susie-subprompts")(Method("SuSIE + sub-prompts: SuSIE given the task's step-wise instruction (privileged)",
                                            susie_subprompts.SuSIESubpromptsPolicy,
                                            susie_subprompts.SuSIESubpromptsConfig, susie.STAGES))
METHODS.register("vima")(Method("VIMA: end-to-end, prompt cross-attention over the trajectory's object tokens",
                                vima.VIMAPolicy, vima.VIMAConfig, vima.STAGES, acting_stage="policy"))
METHODS.register("gato")(Method("Gato: end-to-end, one causal sequence of prompt tokens and image patches",
                                gato.GatoPolicy, gato.GatoConfig, vima.STAGES, acting_stage="policy"))
METHODS.register("flamingo")(Method("Flamingo: end-to-end, resampled image latents, prompt cross-attention",
                                    flamingo.FlamingoPolicy, flamingo.FlamingoConfig, vima.STAGES,
                                    acting_stage="policy"))

#: Every method's stages in one order (CoTDiffusion's first: their indices seed the data order
#: and the RNG of each stage, `agents.train`) and the config part of each stage's optimiser.
ALL_STAGES: tuple[str, ...] = tuple(dict.fromkeys(s for name in METHODS for s in METHODS.get(name).stages))
STAGE_PART: dict[str, str] = {}
for _name in METHODS:
    for _stage, _part in METHODS.get(_name).policy_class.STAGE_PART.items():
        if STAGE_PART.setdefault(_stage, _part) != _part:
            raise ValueError(f"stage {_stage!r} holds its optimiser in {STAGE_PART[_stage]!r} and {_part!r}")


def get_method(name: str) -> Method:
    """The registered method `name`; an unknown name raises a ValueError listing the registered ones."""
    return METHODS.get(name)


__all__ = ["ALL_STAGES", "METHODS", "STAGE_PART", "Method", "get_method"]
