"""The low-level heads p(a | x, g): what `LowLevelConfig.head` (and `agents.train --low-level`)
names. Each head is one file registering a factory `build(cfg) -> nn.Module` here; the module
has

    loss(obs_rgb, goal_rgb, end_effector, action, normalizer, generator) -> (loss, info)
    act(obs_rgb, goal_rgb, end_effector, normalizer, generator) -> action (B, 6), world units

and builds the encoder `cfg.encoder` names: a feature vector ("cross-attention",
"conv-keypoints"; `agents.low_level_encoders`) or dense maps over the top view
("top-view-maps"; `agents.top_view_maps`).
"""

from agents.registry import Registry

HEADS = Registry("low-level head")

# registration, in the order CLIs list them
from agents.heads import gcbc  # noqa: E402,F401
from agents.heads import dp  # noqa: E402,F401

__all__ = ["HEADS"]
