"""Object library: procedurally built pickable shapes, containers and sweep assets.

Every shape is a union of **convex parts** (each part is a convex point set: a 2-D convex polygon
extruded along z, or a 3-D convex piece such as a sloped bowl-wall segment). The parts are the
collision geometry -- one PhysX convex mesh each, so a cross collides like a cross and a ring has a
real hole, not their convex hull -- and their union is the visual mesh.

Visual meshes carry UVs for textures: every face is projected onto the plane of its dominant normal
axis (xy for top/bottom faces, which is what the top camera sees; xz / yz for the sides), in metres
divided by :data:`~cotd_maniskill.assets.textures.TEXTURE_TILE_M`, with the tile centre on the
object's origin. Normals are per face (flat shading), vertices unwelded.

Frames and sizes (all in metres, at ``scale=1``):

* the origin of every shape is the centre of its bounding box in z (so an object resting on the
  table has ``z = height / 2``, see :meth:`ShapeSpec.rest_z`), and in x/y the centre of its
  bounding box (pickables, sweep assets) or the centre of its receptacle (containers: the pan's
  origin is the centre of the round part, its handle sticks out along +x);
* ``footprint`` = (max |x|, max |y|) over the geometry: conservative half extents about the origin;
* ``radius`` = max distance of the geometry from the origin's vertical axis: a top-down grasp
  centred on the origin needs an opening of at most ``2 * radius`` at any yaw;
* containers: ``floor_height`` = height above the container's bottom (the table) of the surface
  an object placed in it rests on; ``inner_half_extents`` = half extents (x, y) of the free region
  inside the walls where an object's centre may be placed.

``grasps`` lists top-down grasps per shape as (x, y, closing angle) in the object frame -- the
fingers close along (cos a, sin a); :meth:`ShapeSpec.world_grasps` turns them into world
(x, y, closing yaw) for an object's pose. Centre grasps first; shapes whose centre is not solid
(L, T, U, V) list grasps across their bars.

Meshes are written once to a cache folder (``$COTD_MANISKILL_CACHE`` or
``~/.cache/cotd_maniskill``)/``meshes/<shape>-<hash>/``, keyed by a hash of the geometry, and
written atomically (a temporary folder renamed into place), so concurrent workers are safe.

Default body types (see :func:`build_object`): pickables and the sweep ``small_block`` are
dynamic; containers, the ``three_sided_rectangle`` and the ``constraint_line`` are **kinematic**:
they are fixtures that tasks place once per episode. Kinematic rather than heavy-dynamic so a
grazing gripper or a dropped object cannot shift them (the goal/origin container positions that
success checks compare against stay where the task put them), and rather than static because
static actors cannot be re-posed after loading under GPU simulation (ManiSkill asserts), while
episodes re-randomize them. Kinematic actors do not fall: place them at ``rest_z``.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Optional

import numpy as np

from .textures import TEXTURE_TILE_M, check_texture, render_material

if TYPE_CHECKING:  # pragma: no cover
    import sapien
    from mani_skill.envs.scene import ManiSkillScene
    from mani_skill.utils.structs.actor import Actor

__all__ = [
    "ShapeSpec",
    "SHAPES",
    "CONTAINERS",
    "SWEEP_ASSETS",
    "ALL_SHAPES",
    "CATEGORIES",
    "all_shape_names",
    "check_shape",
    "get_shape",
    "shape_names",
    "mesh_files",
    "build_object",
    "PICKABLE_HEIGHT",
    "GRIPPER_MAX_OPENING",
]

CATEGORIES = ("pickable", "container", "sweep")
#: Height of every pickable shape.
PICKABLE_HEIGHT = 0.028
#: Panda gripper's maximum opening (both fingers), metres.
GRIPPER_MAX_OPENING = 0.08
#: Geometry version: bump when mesh writing changes so caches are rebuilt.
_MESH_VERSION = 1

Part = tuple[tuple[float, float, float], ...]


# --------------------------------------------------------------------------------------------- #
# the spec
# --------------------------------------------------------------------------------------------- #
@dataclass(frozen=True)
class ShapeSpec:
    """One library shape. Sizes in metres at ``scale = 1``; see the module docstring for frames."""

    name: str
    category: str  # "pickable" | "container" | "sweep"
    parts: tuple[Part, ...] = field(repr=False)  # convex point sets, object frame
    height: float
    footprint: tuple[float, float]  # (max |x|, max |y|)
    radius: float  # max xy distance from the origin
    floor_height: Optional[float] = None  # containers: rest surface height above the bottom
    inner_half_extents: Optional[tuple[float, float]] = None  # containers: free inner region
    yaw_symmetry: int = 1  # n-fold rotational symmetry about z (0 = continuous)
    # top-down grasps (x, y, closing angle) in the object frame: the fingers close along
    # (cos a, sin a) through (x, y), across solid material narrower than the gripper opening
    grasps: tuple[tuple[float, float, float], ...] = ()
    collision: bool = True  # False: visual only (constraint_line)
    density: float = 800.0
    static_friction: float = 1.0
    dynamic_friction: float = 1.0
    default_body_type: str = "dynamic"
    description: str = ""

    def part_arrays(self, scale: float = 1.0) -> list[np.ndarray]:
        """The convex parts as ``(n, 3)`` float arrays (scaled)."""
        return [np.asarray(p, dtype=np.float64) * scale for p in self.parts]

    def rest_z(self, scale: float = 1.0) -> float:
        """z of the origin when the shape rests upright on a surface at z = 0."""
        return 0.5 * self.height * scale

    def place_z(self, scale: float = 1.0, container: "ShapeSpec | None" = None,
                container_scale: float = 1.0) -> float:
        """Rest z of this shape, on the table or (given ``container``) on that container's floor."""
        base = 0.0
        if container is not None:
            if container.floor_height is None:
                raise ValueError(f"{container.name!r} is not a container")
            base = container.floor_height * container_scale
        return base + self.rest_z(scale)

    def world_grasps(self, x: float, y: float, yaw: float, scale: float = 1.0
                     ) -> list[tuple[float, float, float]]:
        """The shape's grasps for an object at (x, y) with ``yaw``: world (x, y, closing yaw)."""
        c, s = np.cos(yaw), np.sin(yaw)
        out = []
        for gx, gy, ga in self.grasps:
            gx, gy = gx * scale, gy * scale
            a = (ga + yaw + np.pi) % (2 * np.pi) - np.pi
            out.append((float(x + c * gx - s * gy), float(y + s * gx + c * gy), float(a)))
        return out

    @property
    def is_container(self) -> bool:
        return self.category == "container"

    @property
    def symmetry_angle(self) -> float:
        """Yaw symmetry angle in radians (0 for continuous symmetry)."""
        return 0.0 if self.yaw_symmetry == 0 else 2.0 * np.pi / self.yaw_symmetry


# --------------------------------------------------------------------------------------------- #
# 2-D / 3-D primitives
# --------------------------------------------------------------------------------------------- #
def _ngon(n: int, r: float, phase: float = np.pi / 2, center=(0.0, 0.0)) -> np.ndarray:
    a = phase + 2.0 * np.pi * np.arange(n) / n
    return np.stack([center[0] + r * np.cos(a), center[1] + r * np.sin(a)], axis=1)


def _rect(x0: float, x1: float, y0: float, y1: float) -> np.ndarray:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=np.float64)


def _prism(poly: np.ndarray, z0: float, z1: float) -> np.ndarray:
    poly = np.asarray(poly, dtype=np.float64)
    n = len(poly)
    return np.concatenate([np.c_[poly, np.full(n, z0)], np.c_[poly, np.full(n, z1)]], axis=0)


def _annulus_segments(r_in, r_out, z0, z1, n, r_in_top=None, r_out_top=None, phase=0.0):
    """n convex wall segments of a (possibly sloped) ring; each a 3-D convex piece."""
    r_in_top = r_in if r_in_top is None else r_in_top
    r_out_top = r_out if r_out_top is None else r_out_top
    parts = []
    for k in range(n):
        a0 = phase + 2 * np.pi * k / n
        a1 = phase + 2 * np.pi * (k + 1) / n
        pts = []
        for a in (a0, a1):
            c, s = np.cos(a), np.sin(a)
            pts += [
                [r_in * c, r_in * s, z0],
                [r_out * c, r_out * s, z0],
                [r_in_top * c, r_in_top * s, z1],
                [r_out_top * c, r_out_top * s, z1],
            ]
        parts.append(np.array(pts))
    return parts


def _hull2d(points: np.ndarray) -> np.ndarray:
    """Convex hull (counter-clockwise) of 2-D points (monotone chain)."""
    pts = sorted(set(map(tuple, np.round(np.asarray(points, dtype=np.float64), 12))))
    if len(pts) < 3:
        return np.asarray(pts)

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower, upper = [], []
    for p in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    for p in reversed(pts):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    return np.asarray(lower[:-1] + upper[:-1])


# --------------------------------------------------------------------------------------------- #
# spec construction
# --------------------------------------------------------------------------------------------- #
def _finish(name, category, parts, *, center_xy=True, floor_height=None, inner=None, **kw) -> ShapeSpec:
    """Normalise parts into the object frame and measure them.

    ``parts`` are 3-D point sets with the bottom at z = 0 (given by the builders below).
    """
    parts = [np.asarray(p, dtype=np.float64) for p in parts]
    allp = np.concatenate(parts, axis=0)
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    shift = np.array([0.0, 0.0, lo[2] + 0.5 * (hi[2] - lo[2])])
    if center_xy:
        shift[:2] = 0.5 * (lo[:2] + hi[:2])
    parts = [p - shift for p in parts]
    allp = np.concatenate(parts, axis=0)
    height = float(allp[:, 2].max() - allp[:, 2].min())
    footprint = (float(np.abs(allp[:, 0]).max()), float(np.abs(allp[:, 1]).max()))
    radius = float(np.hypot(allp[:, 0], allp[:, 1]).max())
    frozen = tuple(tuple(tuple(float(round(c, 7)) for c in row) for row in p) for p in parts)
    return ShapeSpec(
        name=name,
        category=category,
        parts=frozen,
        height=round(height, 7),
        footprint=(round(footprint[0], 7), round(footprint[1], 7)),
        radius=round(radius, 7),
        floor_height=None if floor_height is None else float(floor_height),
        inner_half_extents=None if inner is None else (float(inner[0]), float(inner[1])),
        **kw,
    )


_CENTRE_GRASPS = ((0.0, 0.0, 0.0), (0.0, 0.0, np.pi / 2))


def _pickable(name, polys, symmetry, description, grasps=_CENTRE_GRASPS, h=PICKABLE_HEIGHT) -> ShapeSpec:
    """Grasps are given in the frame of ``polys``; they move with the bounding-box centring."""
    polys = [np.asarray(p, dtype=np.float64) for p in polys]
    allp = np.concatenate(polys)
    cxy = 0.5 * (allp.min(0) + allp.max(0))
    grasps = tuple((round(float(gx - cxy[0]), 7) + 0.0, round(float(gy - cxy[1]), 7) + 0.0, float(ga))
                   for gx, gy, ga in grasps)
    return _finish(
        name, "pickable", [_prism(p, 0.0, h) for p in polys],
        yaw_symmetry=symmetry, description=description, grasps=grasps,
    )


def _make_pickables() -> dict[str, ShapeSpec]:
    S = {}
    add = lambda spec: S.__setitem__(spec.name, spec)  # noqa: E731

    add(_pickable("block", [_rect(-0.02, 0.02, -0.02, 0.02)], 4, "4 x 4 cm square block"))
    w = 0.008
    add(_pickable("cross", [_rect(-0.025, 0.025, -w, w), _rect(-w, w, -0.025, 0.025)], 4,
                  "plus-shaped cross, two bars"))
    add(_pickable("triangle", [_ngon(3, 0.0288)], 3, "equilateral triangle, 5 cm side"))
    petals = [_ngon(12, 0.0095, phase=0.0, center=(0.0145 * np.cos(a), 0.0145 * np.sin(a)))
              for a in np.pi / 2 + 2 * np.pi * np.arange(5) / 5]
    add(_pickable("flower", [_ngon(12, 0.012, phase=0.0), *petals], 5,
                  "five round petals around a disk"))
    # heart: two round lobes + the convex hull of their lower halves and the tip
    r, cx, cy = 0.0128, 0.0118, 0.0075
    lobe_l = _ngon(16, r, phase=0.0, center=(-cx, cy))
    lobe_r = _ngon(16, r, phase=0.0, center=(cx, cy))
    lower = _hull2d(np.concatenate([lobe_l[lobe_l[:, 1] <= cy + 1e-9],
                                    lobe_r[lobe_r[:, 1] <= cy + 1e-9], [[0.0, -0.0245]]]))
    add(_pickable("heart", [lobe_l, lobe_r, lower], 1, "heart: two lobes and a pointed bottom"))
    ring = [seg for seg in _annulus_segments(0.0135, 0.0245, 0.0, PICKABLE_HEIGHT, 12)]
    S["ring"] = _finish("ring", "pickable", ring, yaw_symmetry=0,
                        description="ring (annulus) with a 2.7 cm hole, 12 convex segments",
                        # across the whole ring, or along the wall (tangentially) on one side
                        grasps=(*_CENTRE_GRASPS, (0.019, 0.0, np.pi / 2), (-0.019, 0.0, np.pi / 2),
                                (0.0, 0.019, 0.0), (0.0, -0.019, 0.0)))
    add(_pickable("pentagon", [_ngon(5, 0.0262)], 5, "regular pentagon"))
    t = 0.017
    add(_pickable("L_block", [_rect(-0.025, -0.025 + t, -0.025, 0.025),
                              _rect(-0.025, 0.025, -0.025, -0.025 + t)], 1, "L-shaped block",
                  grasps=((-0.0165, 0.008, 0.0), (0.008, -0.0165, np.pi / 2))))
    add(_pickable("hexagon", [_ngon(6, 0.025, phase=0.0)], 6, "regular hexagon"))
    outer, inner = _ngon(5, 0.0262), _ngon(5, 0.0115, phase=np.pi / 2 + np.pi / 5)
    spikes = [np.array([outer[k], inner[k], inner[k - 1]]) for k in range(5)]
    add(_pickable("star", [inner, *spikes], 5, "five-pointed star: a pentagon and 5 spikes"))
    add(_pickable("diamond", [np.array([[0.018, 0.0], [0.0, 0.025], [-0.018, 0.0], [0.0, -0.025]])],
                  2, "rhombus"))
    add(_pickable("round", [_ngon(28, 0.023, phase=0.0)], 0, "round disk, 4.6 cm diameter"))
    t = 0.016
    add(_pickable("letter_T", [_rect(-0.025, 0.025, 0.025 - t, 0.025),
                               _rect(-t / 2, t / 2, -0.025, 0.025 - t)], 1, "capital letter T",
                  grasps=((0.0, -0.008, 0.0), (0.0, 0.017, 0.0))))
    t = 0.015
    add(_pickable("letter_U", [_rect(-0.025, -0.025 + t, -0.025 + t, 0.025),
                               _rect(0.025 - t, 0.025, -0.025 + t, 0.025),
                               _rect(-0.025, 0.025, -0.025, -0.025 + t)], 1, "capital letter U",
                  grasps=((0.0, 0.005, 0.0), (0.0, -0.0175, 0.0))))
    left = np.array([[-0.025, 0.025], [-0.009, 0.025], [0.008, -0.025], [-0.008, -0.025]])
    right = left * np.array([-1.0, 1.0])
    add(_pickable("letter_V", [left, right], 1, "capital letter V, two slanted bars",
                  grasps=((0.0, 0.0, 0.0), (0.0, -0.015, 0.0))))
    # pill / capsule: stadium polygon
    rr, half = 0.011, 0.014
    a = np.linspace(-np.pi / 2, np.pi / 2, 9)
    stadium = np.concatenate([np.c_[half + rr * np.cos(a), rr * np.sin(a)],
                              np.c_[-half - rr * np.cos(a), -rr * np.sin(a)]])
    add(_pickable("pill", [stadium], 2, "capsule / pill, 5 x 2.2 cm",
                  grasps=((0.0, 0.0, np.pi / 2), (0.0, 0.0, 0.0))))
    return S


def _make_containers() -> dict[str, ShapeSpec]:
    C = {}
    kw = dict(default_body_type="kinematic", density=2000.0)

    # bowl: polygonal floor + 16 sloped wall segments, 14 cm across, 3 cm tall
    n = 16
    floor_t, wall_h = 0.005, 0.03
    floor = _prism(_ngon(n, 0.052, phase=0.0), 0.0, floor_t)
    walls = _annulus_segments(0.046, 0.054, 0.0, wall_h, n, r_in_top=0.062, r_out_top=0.07)
    C["bowl"] = _finish("bowl", "container", [floor, *walls], center_xy=False,
                        floor_height=floor_t, inner=(0.032, 0.032), yaw_symmetry=0,
                        description="bowl: flat floor and a sloped 16-segment wall", **kw)

    # pan: round floor, low wall, a handle along +x
    floor_t, wall_h = 0.005, 0.022
    floor = _prism(_ngon(n, 0.056, phase=0.0), 0.0, floor_t)
    walls = _annulus_segments(0.05, 0.058, 0.0, wall_h, n)
    handle = _prism(_rect(0.056, 0.11, -0.009, 0.009), wall_h - 0.01, wall_h)
    C["pan"] = _finish("pan", "container", [floor, *walls, handle], center_xy=False,
                       floor_height=floor_t, inner=(0.034, 0.034), yaw_symmetry=1,
                       description="frying pan: round, low wall, a handle along +x", **kw)

    # frame: square rim, no floor (objects rest on the table inside it)
    o, b, h = 0.065, 0.012, 0.02
    rim = [_rect(-o, o, o - b, o), _rect(-o, o, -o, -o + b),
           _rect(-o, -o + b, -o + b, o - b), _rect(o - b, o, -o + b, o - b)]
    C["frame"] = _finish("frame", "container", [_prism(p, 0.0, h) for p in rim],
                         floor_height=0.0, inner=(o - b - 0.025, o - b - 0.025), yaw_symmetry=4,
                         description="square frame (rim only, no floor), 13 cm", **kw)

    # container box: square floor + 4 walls
    o, b, h, ft = 0.065, 0.008, 0.03, 0.005
    box = [_prism(_rect(-o, o, -o, o), 0.0, ft)] + [_prism(p, 0.0, h) for p in (
        _rect(-o, o, o - b, o), _rect(-o, o, -o, -o + b),
        _rect(-o, -o + b, -o + b, o - b), _rect(o - b, o, -o + b, o - b))]
    C["container"] = _finish("container", "container", box, floor_height=ft,
                             inner=(o - b - 0.025, o - b - 0.025), yaw_symmetry=4,
                             description="open square container box, 13 cm, 3 cm walls", **kw)

    # pallet: 3 runners (along x) under 5 top slats (along y)
    o, rh, st = 0.065, 0.012, 0.008
    runners = [_prism(_rect(-o, o, y - 0.0075, y + 0.0075), 0.0, rh) for y in (-0.05, 0.0, 0.05)]
    sw, gap = 0.022, (2 * o - 5 * 0.022) / 4
    slats = [_prism(_rect(-o + k * (sw + gap), -o + k * (sw + gap) + sw, -o, o), rh, rh + st)
             for k in range(5)]
    C["pallet"] = _finish("pallet", "container", [*runners, *slats], floor_height=rh + st,
                          inner=(o - 0.025, o - 0.025), yaw_symmetry=2,
                          description="raised pallet: 3 runners under 5 slats, 13 cm", **kw)

    # square: a flat square plate (VIMA's 'square' base)
    o, t = 0.065, 0.004
    C["square"] = _finish("square", "container", [_prism(_rect(-o, o, -o, o), 0.0, t)],
                          floor_height=t, inner=(o - 0.025, o - 0.025), yaw_symmetry=4,
                          description="flat square plate, 13 cm", **kw)
    return C


def _make_sweep() -> dict[str, ShapeSpec]:
    W = {}
    s = 0.0125
    W["small_block"] = _finish("small_block", "sweep", [_prism(_rect(-s, s, -s, s), 0.0, 2 * s)],
                               yaw_symmetry=4, static_friction=0.6, dynamic_friction=0.5,
                               density=600.0, default_body_type="dynamic", grasps=_CENTRE_GRASPS,
                               description="2.5 cm cube to push")
    # three-sided rectangle: U-shaped goal region, 15 cm along y, 12 cm along x, open towards -x
    lx, ly, b, h = 0.06, 0.075, 0.008, 0.015
    bars = [_rect(lx - b, lx, -ly, ly),  # closed (back) side at +x
            _rect(-lx, lx - b, ly - b, ly),  # side at +y
            _rect(-lx, lx - b, -ly, -ly + b)]  # side at -y
    W["three_sided_rectangle"] = _finish(
        "three_sided_rectangle", "sweep", [_prism(p, 0.0, h) for p in bars],
        inner=(lx - b, ly - b), yaw_symmetry=1, default_body_type="kinematic",
        description="U-shaped goal region 12 x 15 cm, closed at +x, open at -x; "
                    "inner_half_extents is the zone inside the bars")
    # constraint line: flat visual strip, no collision
    W["constraint_line"] = _finish(
        "constraint_line", "sweep", [_prism(_rect(-0.003, 0.003, -0.075, 0.075), 0.0, 0.001)],
        yaw_symmetry=2, collision=False, default_body_type="kinematic",
        description="thin flat strip along y (6 mm x 15 cm), visual only, no collision")
    return W


#: Pickable (dragged) shapes, name -> spec.
SHAPES: dict[str, ShapeSpec] = _make_pickables()
#: Containers / bases, name -> spec.
CONTAINERS: dict[str, ShapeSpec] = _make_containers()
#: Sweep task assets, name -> spec.
SWEEP_ASSETS: dict[str, ShapeSpec] = _make_sweep()
#: Every shape of every category.
ALL_SHAPES: dict[str, ShapeSpec] = {**SHAPES, **CONTAINERS, **SWEEP_ASSETS}
assert len(ALL_SHAPES) == len(SHAPES) + len(CONTAINERS) + len(SWEEP_ASSETS)


def all_shape_names() -> list[str]:
    """Sorted names of every shape (all categories)."""
    return sorted(ALL_SHAPES)


def shape_names(category: str | None = None) -> list[str]:
    """Sorted names of the shapes of one category (or all)."""
    if category is None:
        return all_shape_names()
    if category not in CATEGORIES:
        raise ValueError(f"unknown category {category!r}; valid categories: {', '.join(CATEGORIES)}")
    return sorted(n for n, s in ALL_SHAPES.items() if s.category == category)


def check_shape(name: str, category: str | None = None) -> str:
    """Return ``name`` if it is a known shape (of ``category`` if given), else ``ValueError``."""
    valid = shape_names(category)
    if not isinstance(name, str) or name not in valid:
        what = "shape" if category is None else f"{category} shape"
        raise ValueError(f"unknown {what} {name!r}; valid {what}s: {', '.join(valid)}")
    return name


def get_shape(name: str) -> ShapeSpec:
    """The :class:`ShapeSpec` of ``name`` (``ValueError`` listing valid names if unknown)."""
    return ALL_SHAPES[check_shape(name)]


# --------------------------------------------------------------------------------------------- #
# meshes
# --------------------------------------------------------------------------------------------- #
def _cache_root() -> Path:
    root = os.environ.get("COTD_MANISKILL_CACHE")
    base = Path(root) if root else Path.home() / ".cache" / "cotd_maniskill"
    return base / "meshes"


def _geometry_hash(spec: ShapeSpec) -> str:
    payload = json.dumps({"v": _MESH_VERSION, "tile": TEXTURE_TILE_M, "parts": spec.parts},
                         sort_keys=True)
    return hashlib.sha1(payload.encode()).hexdigest()[:16]


def _hull(points: np.ndarray):
    import trimesh

    hull = trimesh.convex.convex_hull(points)
    hull.fix_normals()
    return hull


def _visual_mesh(spec: ShapeSpec):
    """Union of the parts' hulls, unwelded, flat normals, planar UVs by dominant normal axis."""
    import trimesh

    verts, normals = [], []
    for p in spec.part_arrays():
        h = _hull(p)
        tri = h.vertices[h.faces]  # (F, 3, 3)
        verts.append(tri.reshape(-1, 3))
        normals.append(np.repeat(h.face_normals, 3, axis=0))
    v = np.concatenate(verts)
    n = np.concatenate(normals)
    axis = np.argmax(np.abs(n), axis=1)  # 0: x-facing (use y,z); 1: y-facing (x,z); 2: top/bottom (x,y)
    uv = np.empty((len(v), 2))
    uv[axis == 2] = v[axis == 2][:, [0, 1]]
    uv[axis == 1] = v[axis == 1][:, [0, 2]]
    uv[axis == 0] = v[axis == 0][:, [1, 2]]
    uv = uv / TEXTURE_TILE_M + 0.5
    faces = np.arange(len(v)).reshape(-1, 3)
    return trimesh.Trimesh(vertices=v, faces=faces, vertex_normals=n,
                           visual=trimesh.visual.TextureVisuals(uv=uv), process=False)


def _write_meshes(spec: ShapeSpec, folder: Path) -> None:
    from trimesh.exchange.obj import export_obj

    folder.mkdir(parents=True, exist_ok=True)
    text, extra = export_obj(_visual_mesh(spec), include_normals=True, include_texture=True,
                             write_texture=False, return_texture=True, mtl_name="visual.mtl")
    (folder / "visual.obj").write_text(text)
    for fname, data in extra.items():
        (folder / fname).write_bytes(data)
    for i, p in enumerate(spec.part_arrays()):
        h = _hull(p)
        (folder / f"collision_{i:02d}.obj").write_text(
            export_obj(h, include_normals=False, include_texture=False))
    (folder / "meta.json").write_text(json.dumps(
        {"name": spec.name, "num_parts": len(spec.parts), "version": _MESH_VERSION}))


def mesh_files(shape: str) -> tuple[str, list[str]]:
    """(visual mesh path, [one convex collision mesh path per part]) for ``shape``, at scale 1.

    Written on first use to the cache folder, atomically.
    """
    spec = get_shape(shape)
    root = _cache_root()
    final = root / f"{spec.name}-{_geometry_hash(spec)}"
    collision = [str(final / f"collision_{i:02d}.obj") for i in range(len(spec.parts))]
    if not (final / "meta.json").exists():
        root.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".tmp-{spec.name}-{uuid.uuid4().hex[:6]}-", dir=root))
        try:
            _write_meshes(spec, tmp)
            try:
                os.rename(tmp, final)  # atomic on one file system
            except OSError:
                if not (final / "meta.json").exists():  # a broken leftover: replace it
                    shutil.rmtree(final, ignore_errors=True)
                    os.rename(tmp, final)
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)
    return str(final / "visual.obj"), collision


# --------------------------------------------------------------------------------------------- #
# building actors
# --------------------------------------------------------------------------------------------- #
_PHYSX_MATERIALS: dict[tuple[float, float], object] = {}


def _physx_material(spec: ShapeSpec):
    import sapien

    key = (spec.static_friction, spec.dynamic_friction)
    if key not in _PHYSX_MATERIALS:
        _PHYSX_MATERIALS[key] = sapien.physx.PhysxMaterial(
            static_friction=spec.static_friction, dynamic_friction=spec.dynamic_friction,
            restitution=0.0)
    return _PHYSX_MATERIALS[key]


def build_object(
    scene: "ManiSkillScene",
    shape: str,
    texture: str,
    name: str,
    *,
    scale: float = 1.0,
    body_type: str | None = None,
    initial_pose: "sapien.Pose | None" = None,
) -> "Actor":
    """Build one library object in a ManiSkill scene and return its ``Actor``.

    Args:
        scene: the env's ``ManiSkillScene`` (``self.scene`` inside ``_load_scene``).
        shape: a name from :func:`all_shape_names`.
        texture: a name from ``textures.TEXTURE_NAMES``.
        name: unique actor name in the scene.
        scale: uniform scale of geometry (visual and collision); sizes in the spec scale with it.
        body_type: "dynamic" | "kinematic" | "static"; default the shape's ``default_body_type``
            (pickables / small_block dynamic, containers and goal assets kinematic).
        initial_pose: pose at build time; default: resting on z = 0 at the origin.
    """
    import sapien

    spec = get_shape(shape)
    check_texture(texture)
    if not (isinstance(scale, (int, float)) and scale > 0):
        raise ValueError(f"scale must be a positive number, got {scale!r}")
    body_type = spec.default_body_type if body_type is None else body_type
    if body_type not in ("dynamic", "kinematic", "static"):
        raise ValueError(f"unknown body_type {body_type!r}; valid: dynamic, kinematic, static")
    if not spec.collision and body_type == "dynamic":
        raise ValueError(f"{shape!r} has no collision geometry and cannot be dynamic")

    visual, collisions = mesh_files(shape)
    s = [float(scale)] * 3
    builder = scene.create_actor_builder()
    if spec.collision:
        mat = _physx_material(spec)
        for path in collisions:
            builder.add_convex_collision_from_file(path, scale=s, material=mat, density=spec.density)
    if scene.can_render():
        builder.add_visual_from_file(visual, scale=s, material=render_material(texture))
    if initial_pose is None:
        initial_pose = sapien.Pose(p=[0.0, 0.0, spec.rest_z(scale)])
    builder.set_initial_pose(initial_pose)
    if body_type == "dynamic":
        return builder.build(name=name)
    if body_type == "kinematic":
        return builder.build_kinematic(name=name)
    return builder.build_static(name=name)
