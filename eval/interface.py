"""What a policy sees of a live task env and what it gives back, in the formats of the
demonstration dataset (`cotd_maniskill.dataset`), so that a policy trained on demonstrations
runs in the closed loop unchanged:

- `observe(base, views)`: rgb (V, 3, H, W) uint8, segmentation (V, H, W) int64, end_effector
  (0 gripper, 1 spatula) and objects {segmentation id: {name, shape, texture, category, role}},
  rendered now (robot hidden, as in the demonstrations);
- `prompt_sample(base, views)`: the episode's prompt as a dataset sample's `prompt` (template,
  words, text, segments, assets with (V, 3, H, W) images), rendered on first use;
- `to_primitive(action)`: the dataset's 6 floats (pose0 x, y, yaw, pose1 x, y, yaw) as the
  primitive wrapper's action dict; `from_primitive(dict)` the other way.
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np
import torch

from cotd_maniskill.dataset import END_EFFECTORS, prompt_segments


def end_effector_of(base) -> int:
    return END_EFFECTORS["gripper" if base.robot_uids == "panda" else "spatula"]


def stack_views(images: Mapping[str, Mapping[str, np.ndarray]], views: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    """{view: {rgb (H, W, 3), segmentation (H, W)}} -> rgb (V, 3, H, W) uint8, seg (V, H, W) int64."""
    rgb = np.stack([np.asarray(images[v]["rgb"], dtype=np.uint8).transpose(2, 0, 1) for v in views])
    seg = np.stack([np.asarray(images[v]["segmentation"]).astype(np.int64) for v in views])
    return rgb, seg


def observe(base, views: Sequence[str]) -> dict[str, Any]:
    """The current scene as a policy observation (see the module docstring)."""
    rgb, seg = stack_views(base.render_views(views), views)
    return {"rgb": torch.from_numpy(rgb), "segmentation": torch.from_numpy(seg),
            "end_effector": end_effector_of(base), "objects": base.object_table()}


def prompt_sample(base, views: Sequence[str]) -> dict[str, Any]:
    """The episode's prompt in the dataset's sample format (`KeyframeDataset`'s `prompt`)."""
    prompt = base.prompt
    assets = {}
    for name, asset in prompt.assets.items():
        rgb, seg = stack_views(asset.images, views)
        assets[name] = {"rgb": torch.from_numpy(rgb), "segmentation": torch.from_numpy(seg), "kind": asset.kind,
                        "objects": [vars(o) for o in asset.objects],
                        "poses": [list(map(float, p)) for p in asset.poses],
                        "segmentation_ids": {int(k): v for k, v in asset.segmentation_ids.items()}}
    return {"template": prompt.template, "words": dict(prompt.words), "text": prompt.text,
            "segments": prompt_segments(prompt.template, prompt.words), "assets": assets}


def to_primitive(action) -> dict[str, np.ndarray]:
    """6 floats (pose0 x, y, yaw, pose1 x, y, yaw) -> the primitive wrapper's action dict."""
    a = np.asarray(action, dtype=np.float32).reshape(-1)
    if a.shape != (6,) or not np.isfinite(a).all():
        raise ValueError(f"a primitive action is 6 finite floats (pose0 x, y, yaw, pose1 x, y, yaw), got {a}")
    return {"pose0_position": a[0:2].copy(), "pose0_rotation": a[2:3].copy(),
            "pose1_position": a[3:5].copy(), "pose1_rotation": a[5:6].copy()}


def from_primitive(action: Mapping[str, Any]) -> np.ndarray:
    """The primitive wrapper's action dict -> 6 floats (the dataset's `action`)."""
    parts = [np.asarray(action[k], dtype=np.float32).reshape(-1)[:w]
             for k, w in (("pose0_position", 2), ("pose0_rotation", 1), ("pose1_position", 2), ("pose1_rotation", 1))]
    return np.concatenate(parts)
