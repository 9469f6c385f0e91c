"""SuSIE + sub-prompts (reference §D.4): SuSIE given privileged step-wise instructions.

    python -m agents.train --method susie-subprompts --data data/demos --preset cpu-small

The same model as SuSIE (`agents.baselines.susie`), but its text condition at step i is the
task's sub-prompt of that step ("put the red heart into the green bowl", the task's
`subprompt()`), not the whole prompt: at training the one the demonstrations store for keyframe
i, in the closed loop the one the task gives for the current state (`obs["subprompt"]`, which
`eval.policies` reads from the env). The sub-prompt names the object to move and where it goes,
so this baseline is told what CoTDiffusion has to infer from the multimodal prompt.

Demonstrations made before demos stored sub-prompts are refused, with the command that makes
them anew.
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np
import torch

from agents.baselines.susie import STAGES, SuSIEConfig, SuSIEPolicy


def text_prompt(text: str) -> dict[str, Any]:
    """A text-only prompt (the planner's text encoder reads its segments)."""
    return {"segments": [("text", text)], "assets": {}}


class SuSIESubpromptsConfig(SuSIEConfig):
    METHOD = "SuSIE + sub-prompts"


class SuSIESubpromptsPolicy(SuSIEPolicy):
    """SuSIE conditioned on the step's sub-prompt; see the module docstring."""

    CONFIG_CLASS = SuSIESubpromptsConfig
    # the sub-prompt is in every sample; the multimodal prompt's images are not needed
    STAGE_FIELDS = {**SuSIEPolicy.STAGE_FIELDS,
                    "planner": {"frames": ("x_prev", "x_cur"), "segmentation": False, "prompt": False}}
    #: The closed loop gives this policy the task's sub-prompt in `obs["subprompt"]`.
    reads_subprompts = True

    def prepare_stage(self, stage: str, dataset) -> None:
        if stage == "planner":
            _, missing = dataset.subprompts()
            if missing:
                raise ValueError(
                    f"SuSIE + sub-prompts trains on the demos' step-wise sub-prompts, and these files store none "
                    f"(made before demos stored them): {missing[:3]}{' ...' if len(missing) > 3 else ''}; make them "
                    f"again with python -m cotd_maniskill.gen_demos (same --task/--level/--seed/--num-episodes, "
                    f"a new --out)")
        super().prepare_stage(stage, dataset)

    def instructions(self, batch: Mapping[str, Any]) -> list[dict[str, Any]]:
        """The text condition of each sample in training: the sub-prompt of its step."""
        subprompts: Sequence[str | None] = batch["subprompt"]
        if any(t is None for t in subprompts):
            raise ValueError("a sample without a sub-prompt (demos made before they were stored): make them again "
                             "with python -m cotd_maniskill.gen_demos")
        return [text_prompt(t) for t in subprompts]

    @torch.no_grad()
    def act(self, obs: Mapping[str, Any]) -> np.ndarray | None:
        """The subgoal from the current observation and `obs["subprompt"]`, and the head's
        primitive towards it; None when the task has no step left (its sub-prompt is None) or
        after `inference.max_subgoals` subgoals."""
        if self._loop is None:
            raise RuntimeError("call reset(prompt, obs) before act(obs)")
        if "subprompt" not in obs:
            raise KeyError("SuSIE + sub-prompts acts on the task's sub-prompt of the step: obs['subprompt'] "
                           "(eval.policies gives it; a hand-made loop must too)")
        if obs["subprompt"] is None:
            self.last_info = {"subgoals": self._loop["subgoals"], "done": True}
            return None
        self._warn_unknown_words(text_prompt(obs["subprompt"]))
        self._loop["cond"], mask = self.acting_planner.text([text_prompt(obs["subprompt"])])
        self._loop["cond_mask"] = mask.bool()
        return super().act(obs)


__all__ = ["STAGES", "SuSIESubpromptsConfig", "SuSIESubpromptsPolicy", "text_prompt"]
