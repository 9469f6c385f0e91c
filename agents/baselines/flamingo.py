"""Flamingo (reference §D.2; VIMA's `vima_flamingo_policy.py`): VIMA's cross-attention decoder
with each observation squeezed into a few latent tokens.

    python -m agents.train --method flamingo --data data/demos --preset cpu-small

Each observation's image patches (`vima.patch_size`) are read by a Perceiver resampler into
`vima.resampler_latents` tokens; the decoder reads those, the action queries and the actions
taken with causal self-attention and cross-attends to the prompt in every block. Everything
else is VIMA's (`agents.baselines.vima`); only `vima.observation="resampled"` differs.
"""

from __future__ import annotations

from typing import Any, ClassVar

from agents.baselines.vima import VIMA_FIXED, VIMAConfig, VIMAPolicy


class FlamingoConfig(VIMAConfig):
    FIXED: ClassVar[dict[str, Any]] = {**VIMA_FIXED, "vima.observation": "resampled",
                                       "vima.prompt_in": "cross-attention"}
    METHOD: ClassVar[str] = "Flamingo"


class FlamingoPolicy(VIMAPolicy):
    CONFIG_CLASS = FlamingoConfig


__all__ = ["FlamingoConfig", "FlamingoPolicy"]
