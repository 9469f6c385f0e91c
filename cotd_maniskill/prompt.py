"""Multimodal prompts: a template with {placeholders}, filled by words or by image assets.

An asset is an `object` image (one object rendered alone at the workspace centre) or a
`scene` image (several objects at given poses), each with rgb and segmentation for both views.
Assets are rendered in the task's own scene: the other objects are hidden for the shot and
every pose is restored afterwards, so the simulation state is untouched.
"""

from __future__ import annotations

import string
from dataclasses import dataclass, field
from typing import Literal, Sequence

import numpy as np

from cotd_maniskill.tabletop_env import VIEWS, ObjectInfo, TabletopEnv, set_visible

AssetKind = Literal["object", "scene"]
ASSET_KINDS = ("object", "scene")


@dataclass
class PromptAsset:
    """An image placeholder's content: which objects, where, and their rendered views."""

    kind: AssetKind
    objects: list[ObjectInfo]
    poses: list[tuple[float, float, float]]  # (x, y, yaw) per object, world frame
    images: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)  # view -> rgb/segmentation
    # segmentation id in `images` -> object name
    segmentation_ids: dict[int, str] = field(default_factory=dict)

    def __post_init__(self):
        if self.kind not in ASSET_KINDS:
            raise ValueError(f"asset kind must be one of {ASSET_KINDS}, got {self.kind!r}")
        if len(self.objects) != len(self.poses):
            raise ValueError("an asset needs one pose per object")
        if self.kind == "object" and len(self.objects) != 1:
            raise ValueError(f"an 'object' asset shows exactly one object, got {len(self.objects)}")

    def meta(self) -> dict:
        return {
            "kind": self.kind,
            "objects": [vars(o) for o in self.objects],
            "poses": [list(map(float, p)) for p in self.poses],
            "segmentation_ids": {str(k): v for k, v in self.segmentation_ids.items()},
        }


@dataclass
class MultimodalPrompt:
    """`template` names each placeholder once; `assets` fill image ones, `words` text ones."""

    template: str
    assets: dict[str, PromptAsset] = field(default_factory=dict)
    words: dict[str, str] = field(default_factory=dict)

    def __post_init__(self):
        names = self.placeholders
        both = set(self.assets) & set(self.words)
        if both:
            raise ValueError(f"placeholders {sorted(both)} are given both as assets and as words")
        given = set(self.assets) | set(self.words)
        missing, extra = [n for n in names if n not in given], sorted(given - set(names))
        if missing or extra:
            raise ValueError(
                f"prompt {self.template!r}: placeholders without content {missing}, "
                f"content without placeholder {extra}"
            )

    @property
    def placeholders(self) -> list[str]:
        return [name for _, name, _, _ in string.Formatter().parse(self.template) if name]

    @property
    def text(self) -> str:
        """The template with words substituted and image placeholders kept as {name}."""
        return self.template.format(**self.words, **{k: "{" + k + "}" for k in self.assets})

    def segments(self) -> list[tuple[str, str]]:
        """The prompt in reading order as ("text", str) and ("image", name) pieces."""
        out = []
        for literal, name, _, _ in string.Formatter().parse(self.template):
            if literal:
                out.append(("text", literal))
            if name in self.words:
                out.append(("text", self.words[name]))
            elif name:
                out.append(("image", name))
        return out

    def meta(self) -> dict:
        """Everything but the pixels, JSON-serialisable."""
        return {
            "template": self.template,
            "words": dict(self.words),
            "assets": {k: a.meta() for k, a in self.assets.items()},
        }


def render_asset(
    env: TabletopEnv,
    kind: AssetKind,
    placements: dict[str, tuple[float, float, float]],
    views: Sequence[str] = VIEWS,
) -> PromptAsset:
    """Render the named objects alone at the given (x, y, yaw), every other object and the
    robot hidden.

    Poses and visibility are restored afterwards; no physics step is taken."""
    base: TabletopEnv = env.unwrapped
    unknown = [n for n in placements if n not in base.object_info]
    if unknown:
        raise ValueError(f"unknown objects {unknown}; the scene has {sorted(base.object_info)}")
    actors = {a.name: a for a in base.scene_objects}
    saved = {name: actor.pose.raw_pose.clone() for name, actor in actors.items()}
    try:
        for name, actor in actors.items():
            if name in placements:
                x, y, yaw = placements[name]
                actor.set_pose(base.upright_pose(actor, (x, y), yaw))
            else:
                set_visible(actor, False)
        images = base.render_views(views, hide_robot=True)
    finally:
        for name, actor in actors.items():
            actor.set_pose(saved[name])
            set_visible(actor, True)
    seg_ids = {
        int(a.per_scene_id[0]): name for name, a in actors.items() if name in placements
    }
    return PromptAsset(
        kind=kind,
        objects=[base.object_info[n] for n in placements],
        poses=[tuple(map(float, p)) for p in placements.values()],
        images=images,
        segmentation_ids=seg_ids,
    )


def render_object_asset(env: TabletopEnv, name: str, views: Sequence[str] = VIEWS) -> PromptAsset:
    """One object alone, upright at the workspace centre with yaw 0."""
    cx, cy = env.unwrapped.workspace.center
    return render_asset(env, "object", {name: (float(cx), float(cy), 0.0)}, views)


def render_scene_asset(
    env: TabletopEnv, placements: dict[str, tuple[float, float, float]], views: Sequence[str] = VIEWS
) -> PromptAsset:
    return render_asset(env, "scene", placements, views)
