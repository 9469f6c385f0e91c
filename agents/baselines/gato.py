"""Gato (reference §D.1; VIMA's `vima_gato_policy.py`): a decoder-only end-to-end policy.

    python -m agents.train --method gato --data data/demos --preset cpu-small

One causal sequence: the prompt's tokens (encoded as VIMA and CoTDiffusion encode them), a
separator, then per step the observation's image patches (`vima.patch_size`; no object
tokens), an action query and the action taken. Everything else (action bins, training,
the closed loop) is VIMA's (`agents.baselines.vima`); only `vima.observation="patches"` and
`vima.prompt_in="prefix"` differ.
"""

from __future__ import annotations

from typing import Any, ClassVar

from agents.baselines.vima import VIMA_FIXED, VIMAConfig, VIMAPolicy


class GatoConfig(VIMAConfig):
    FIXED: ClassVar[dict[str, Any]] = {**VIMA_FIXED, "vima.observation": "patches", "vima.prompt_in": "prefix"}
    METHOD: ClassVar[str] = "Gato"


class GatoPolicy(VIMAPolicy):
    CONFIG_CLASS = GatoConfig


__all__ = ["GatoConfig", "GatoPolicy"]
