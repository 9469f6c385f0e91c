"""Multimodal prompts: a template with {placeholders}, filled by words or by image assets.

An asset is an `object` image (one object rendered alone at the workspace centre) or a
`scene` image (several objects at given poses), each with rgb and segmentation for both views.
Assets are rendered in the task's own scene: the other objects are hidden for the shot and
every pose is restored afterwards, so the simulation state is untouched.

How an object asset is framed is the env's `prompt_assets` style (`cotd_maniskill.asset_styles`):
"zoomed" narrows each camera's field of view onto the object for the shot, so that it fills
the image and its thinnest side is at least `MIN_THIN_PIXELS` wide (the 6 mm constraint line
then shows a stretch of itself, a few pixels wide, at 32 px); "scene-scale" shows it as the
camera sees it in the scene (a 3 cm block ~3 px at 64 px, the line ~0 px). Scene assets are
always at scene scale: where things are is their content.
"""

from __future__ import annotations

import string
from dataclasses import dataclass, field
from typing import Literal, Sequence

import numpy as np

from cotd_maniskill.assets.shapes import ALL_SHAPES
from cotd_maniskill.tabletop_env import VIEWS, ObjectInfo, TabletopEnv, set_visible

AssetKind = Literal["object", "scene"]
ASSET_KINDS = ("object", "scene")
#: A zoomed object asset shows its object's thinnest side at least this many pixels wide ...
MIN_THIN_PIXELS = 4
#: ... and its whole footprint (radius) with this margin, where the thin side allows.
ZOOM_MARGIN = 1.25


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
    robot hidden; an "object" asset framed as the env's `prompt_assets` style says.

    Poses, visibility and camera fields of view are restored afterwards; no physics step is taken."""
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
        for fixture in getattr(base, "fixtures", []):  # furniture a task builds beside its objects
            set_visible(fixture, False)
        zoom = (kind == "object" and len(placements) == 1  # (PromptAsset refuses other counts)
                and base.prompt_assets == "zoomed")
        fovs = {v: base.scene.sensors[v].camera.fovy for v in views} if zoom else {}
        if zoom:
            (name,) = placements
            for v in views:
                base.scene.sensors[v].camera.set_fovy(zoomed_fovy(base, v, name, placements[name]), True)
        images = base.render_views(views, hide_robot=True)
    finally:
        for v, fov in fovs.items():
            base.scene.sensors[v].camera.set_fovy(fov, True)
        for name, actor in actors.items():
            actor.set_pose(saved[name])
            set_visible(actor, True)
        for fixture in getattr(base, "fixtures", []):
            set_visible(fixture, True)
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


def zoomed_fovy(base: TabletopEnv, view: str, name: str, placement: tuple[float, float, float]) -> float:
    """The vertical field of view (rad) of camera `view` that frames object `name` at `placement`:
    the image spans 2 W at the object's distance, W the smaller of ZOOM_MARGIN x its radius and
    what keeps its thinnest side MIN_THIN_PIXELS wide; never wider than the camera's own."""
    spec = ALL_SHAPES[base.object_info[name].shape]
    camera = base.scene.sensors[view].camera
    eye = camera.get_global_pose().p[0].cpu().numpy()
    centre = np.array([placement[0], placement[1], spec.rest_z()])
    distance = float(np.linalg.norm(eye - centre))
    thin = 2.0 * min(spec.footprint)
    half = min(ZOOM_MARGIN * spec.radius, thin * camera.height / (2.0 * MIN_THIN_PIXELS))
    return float(min(2.0 * np.arctan(half / distance), camera.fovy))


def render_object_asset(env: TabletopEnv, name: str, views: Sequence[str] = VIEWS) -> PromptAsset:
    """One object alone, upright at the workspace centre with yaw 0."""
    cx, cy = env.unwrapped.workspace.center
    return render_asset(env, "object", {name: (float(cx), float(cy), 0.0)}, views)


def render_scene_asset(
    env: TabletopEnv, placements: dict[str, tuple[float, float, float]], views: Sequence[str] = VIEWS
) -> PromptAsset:
    return render_asset(env, "scene", placements, views)
