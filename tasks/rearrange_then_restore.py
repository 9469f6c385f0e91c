"""RearrangeThenRestore-v1: VIMA-Bench's visual rearrangement task on the Panda tabletop.

The prompt shows a scene image of the target objects at their goal poses; the robot rearranges
the targets to match it (moving a distractor that sits on a goal out of the way first), then puts
every target back where it started. Level L3 adds a final demand to the prompt (rotate one target,
or stack one object on another).

Module constants are the task's tolerances and VIMA-Bench's parameters (see the class docstring).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import torch
from mani_skill.utils.registration import register_env

from cotd_maniskill.assets.partitions import check_level
from cotd_maniskill.assets.shapes import ALL_SHAPES, GRIPPER_MAX_OPENING, SHAPES
from cotd_maniskill.tabletop_env import ObjectSpec
from cotd_maniskill.workspace import WORKSPACE
from tasks.base import AssetSpec, Episode, LongHorizonTask, as_bool, primitive_action, wrap_angle, yaw_error

# ---------------------------------------------------------------------------------- tolerances
#: "object at a pose": its origin within this xy distance (m) of the pose.
POSITION_TOLERANCE = 0.03
#: yaw tolerance (rad), modulo the shape's yaw symmetry (L3 rotate demand only).
YAW_TOLERANCE = np.deg2rad(15.0)
#: "at rest on the table": origin z within this of the shape's rest z ...
REST_Z_TOLERANCE = 0.01
#: ... and speed below this (m/s).
REST_SPEED = 0.05
#: a non-target object "occupies a goal" when its footprint disc overlaps the goal target's disc by
#: more than this: centre distance < r_object + r_target - GOAL_OVERLAP_MARGIN.
GOAL_OVERLAP_MARGIN = 0.01
#: L3 stack: the stacked object's xy within this of the base object's ...
STACK_XY_TOLERANCE = 0.02
#: ... and its z within this of (base top + its own half height).
STACK_Z_TOLERANCE = 0.01
#: A target / the stack base is lost (a latched failure) when it rests outside the workspace or
#: falls below the table by more than this.
LOST_BELOW_TABLE = 0.02

# ---------------------------------------------------------------------------------- layout
#: gap (m) between the footprint discs of any two planned positions (goals, starts, distractors,
#: distractor spots): room for the open fingers (they reach 6.6 cm from the grasp point).
LAYOUT_CLEARANCE = 0.029
#: a conflicting distractor's centre lies within this of the goal it occupies.
CONFLICT_OFFSET = 0.01
#: random layouts tried before falling back to the cell layout (which always fits).
RANDOM_LAYOUT_TRIES = 40

# ---------------------------------------------------------------------------------- VIMA's parameters
#: default size: the number of targets N is sampled per episode with these probabilities.
SIZE_PROBS = {1: 0.4, 2: 0.4, 3: 0.2}
#: each distractor lands on a goal with this probability (VIMA's distractor conflict rate).
CONFLICT_RATE = 0.5
#: L3 demands and their parameters.
L3_DEMANDS = ("rotate", "stack")
ROTATE_ANGLES_DEG = (45, 90, 135, 180)
#: shapes an object can be stacked on: flat solid tops covering the centre (inradius >= 2 cm).
STACK_BASE_SHAPES = ("block", "hexagon", "pentagon", "round")

PROMPT_TEMPLATE = "Rearrange objects to this setup {scene} and then restore."
ROTATE_TEMPLATE = PROMPT_TEMPLATE + " Finally rotate {object} {angle} degrees."
STACK_TEMPLATE = PROMPT_TEMPLATE + " Finally stack {object} on {base_object}."

# ---------------------------------------------------------------------------------- oracle
#: open Panda fingers, in the gripper frame: along the closing axis from this to that distance
#: of the grasp point, this half width across it (measured from the finger collision boxes).
FINGER_INNER, FINGER_OUTER, FINGER_HALF_WIDTH = 0.035, 0.07, 0.012
#: finger clearances above this are all "clear": candidates are then ranked by preference.
CLEARANCE_CAP = 0.008
#: yaw offsets (rad) a retry may set an object down with where its yaw is not checked.
RETRY_YAW_OFFSETS = tuple(np.deg2rad([0.0, 30.0, -30.0, 60.0, -60.0]))
#: a retry changes a closing yaw by more than this (rad, modulo pi).
RETRY_MIN_YAW_CHANGE = np.deg2rad(25.0)
#: candidates whose motion plans the oracle checks before it settles for the first one, and
#: pending moves it tries (2 candidates each) when none of the first move's can be planned.
DRY_RUN_CANDIDATES, DRY_RUN_MOVES = 8, 4

# phases (self.task_state["phase"])
REARRANGING, MATCHED, RESTORED = 0, 1, 2


def _max_dragged_radius() -> float:
    return max(s.radius for s in SHAPES.values())


def layout_cells(workspace=WORKSPACE, clearance: float = LAYOUT_CLEARANCE) -> tuple[int, int]:
    """The cell grid of the fall-back layout: cells wide enough for the largest pickable's disc
    plus the clearance, so objects in different cells never come closer than the clearance."""
    d = 2 * _max_dragged_radius() + clearance
    return int(np.floor(workspace.size[0] / d + 1e-9)), int(np.floor(workspace.size[1] / d + 1e-9))


def layout_capacity() -> int:
    nx, ny = layout_cells()
    return nx * ny


def default_num_distractors(n: int) -> int:
    """VIMA: one distractor when there is one target, none otherwise."""
    return 1 if n == 1 else 0


def num_free_positions(n: int, num_distractors: int, extra_base: bool) -> int:
    """Positions a layout needs, each a cell of its own in the fall-back layout: N goals, N starts,
    each distractor's start or (conflicting) spot, and the L3 stack base when N = 1. (A
    conflicting distractor's start shares its goal's cell.)"""
    return 2 * n + num_distractors + int(extra_base)


@dataclass
class _Request:
    key: str
    radius: float
    anchor: str | None = None  # place on top of this (already placed) key: a conflict


def sample_layout(rng: np.random.RandomState, requests: list[_Request], workspace=WORKSPACE,
                  clearance: float = LAYOUT_CLEARANCE) -> dict[str, np.ndarray]:
    """xy for each request: discs at least `clearance` apart, inside the workspace; an anchored
    request overlaps its anchor (within CONFLICT_OFFSET) and is clear of everything else.

    Random rejection sampling first; when that fails RANDOM_LAYOUT_TRIES times, a cell layout
    (one request per cell of a grid, jittered in its cell), which always fits within
    `layout_capacity()` cells."""
    for _ in range(RANDOM_LAYOUT_TRIES):
        out = _random_layout(rng, requests, workspace, clearance)
        if out is not None:
            return out
    return _cell_layout(rng, requests, workspace, clearance)


def _random_layout(rng, requests, workspace, clearance):
    out: dict[str, np.ndarray] = {}
    placed: list[tuple[str, np.ndarray, float]] = []
    for req in requests:
        if req.anchor is None:  # `sample_free_xy`'s rejection sampling, 200 candidates at once
            cand = rng.uniform(workspace.low + req.radius, workspace.high - req.radius, size=(200, 2))
            if placed:
                c = np.array([p for _, p, _ in placed])
                r = np.array([r for _, _, r in placed])
                free = np.all(np.linalg.norm(cand[:, None] - c[None], axis=-1) >= r + req.radius + clearance, axis=1)
            else:
                free = np.ones(len(cand), dtype=bool)
            if not free.any():
                return None
            xy = cand[int(np.argmax(free))]
        else:
            low, high = workspace.low + req.radius, workspace.high - req.radius
            for _ in range(50):
                a = rng.uniform(-np.pi, np.pi)
                xy = out[req.anchor] + CONFLICT_OFFSET * np.sqrt(rng.uniform()) * np.array([np.cos(a), np.sin(a)])
                if np.all(xy >= low) and np.all(xy <= high) and all(
                        np.linalg.norm(xy - p) >= req.radius + r + clearance for k, p, r in placed if k != req.anchor):
                    break
            else:
                return None
        out[req.key] = xy
        placed.append((req.key, xy, req.radius))
    return out


def _cell_layout(rng, requests, workspace, clearance):
    nx, ny = layout_cells(workspace, clearance)
    free = [r for r in requests if r.anchor is None]
    if len(free) > nx * ny:
        raise RuntimeError(f"{len(free)} positions do not fit the {nx * ny} cells of the workspace")
    cw, ch = workspace.size[0] / nx, workspace.size[1] / ny
    order = rng.permutation(nx * ny)
    out: dict[str, np.ndarray] = {}
    cell_of: dict[str, int] = {}

    def box(cell, radius):
        i, j = divmod(int(cell), ny)
        x0, y0 = workspace.x_min + i * cw, workspace.y_min + j * ch
        m = radius + clearance / 2
        lo = np.array([x0 + m, y0 + m])
        hi = np.array([x0 + cw - m, y0 + ch - m])
        mid = (lo + hi) / 2
        return np.minimum(lo, mid), np.maximum(hi, mid)

    k = 0
    for req in requests:
        if req.anchor is None:
            cell = order[k]
            k += 1
            lo, hi = box(cell, req.radius)
            out[req.key] = rng.uniform(lo, hi)
        else:
            cell = cell_of[req.anchor]
            lo, hi = box(cell, req.radius)
            out[req.key] = np.clip(out[req.anchor], lo, hi)
        cell_of[req.key] = cell
    return out


def rotate_angles(symmetry: int) -> list[int]:
    """Rotation angles (degrees) whose result cannot be mistaken for the unrotated object: the
    angle is at least twice the yaw tolerance away from every symmetry of the shape."""
    return [a for a in ROTATE_ANGLES_DEG
            if symmetry != 0 and yaw_error(np.deg2rad(a), 0.0, symmetry) >= 2 * YAW_TOLERANCE - 1e-9]


# ---------------------------------------------------------------------------------- grasps
#: half width of a Panda finger pad across the closing axis (the strip the fingers squeeze).
PAD_HALF_WIDTH = 0.009
#: the pads' middle line, as a strip this wide; and their inner part.
PAD_LINE_HALF_WIDTH, PAD_INNER_HALF_WIDTH = 0.0005, 0.005
_GRASP_ANGLES = np.deg2rad(np.arange(0.0, 180.0, 5.0))
_GRASP_LATERALS = np.arange(-0.012, 0.0121, 0.003)
_ROT_PERTURB = np.deg2rad([-8.0, -4.0, 4.0, 8.0])
_SHIFT_PERTURB = (-0.004, -0.002, 0.002, 0.004)


@lru_cache(maxsize=None)
def stable_grasps(shape: str) -> tuple[tuple[float, float, float], ...]:
    """Top-down parallel-jaw grasps (x, y, closing angle) in the object frame that a squeeze
    does not turn or push out, best first.

    The shapes' own `grasps` include some across two vertices or two slanted edges (the hexagon's
    and diamond's first, the triangle's first): closing the fingers turns such an object by up to
    60 degrees or squeezes it out of the fingers during the carry. A grasp here is a closing line
    (angle, lateral offset of the line from the origin) whose squeezed width -- the extent along
    the closing axis of the material inside the pads' strip -- does not shrink when the object
    turns by a few degrees or slides a few mm across the line: the squeeze has nothing to turn or
    push it towards; and the open fingers come down clear of it. The grasp point is the middle
    of that material. Only grasps of the best contact quality the shape has are kept: 0 = both
    extreme points it squeezes lie on the pads' middle line (most shapes), 1 = within 5 mm of it
    (the V), 2 = anywhere (the star: its tips are narrower than a pad). Ranked by the grasp
    point's distance from the origin (the object turns about the grasp point). Returns
    (x, y, closing angle, quality)."""
    from shapely import affinity
    from shapely.geometry import Polygon, box
    from shapely.ops import unary_union

    spec = SHAPES[shape]
    body = unary_union([Polygon(np.asarray(p)[:, :2]).convex_hull for p in spec.parts]).buffer(0)
    big = 0.2

    def extent(geom, angle, lateral, half=PAD_HALF_WIDTH):
        # material of `geom` in the strip |v . x - lateral| <= half (v across the closing axis):
        # its extent (lo, hi) along the closing axis
        g = affinity.rotate(geom, -angle, origin=(0, 0), use_radians=True)  # closing axis -> +x
        m = g.intersection(box(-big, lateral - half, big, lateral + half))
        if m.is_empty or m.area < 1e-9:
            return None
        x0, _, x1, _ = m.bounds
        return x0, x1

    def width(geom, angle, lateral, half=PAD_HALF_WIDTH):
        e = extent(geom, angle, lateral, half)
        return None if e is None else (e[1] - e[0], (e[0] + e[1]) / 2)

    # closing across the hull's edges exactly (flat pads on flat sides), and every 5 degrees
    hull = np.asarray(body.convex_hull.exterior.coords)
    edges = np.diff(hull, axis=0)
    edges = edges[np.linalg.norm(edges, axis=1) > 0.004]
    normals = np.mod(np.arctan2(edges[:, 0], -edges[:, 1]), np.pi)
    angles = list(np.unique(np.round(normals, 6)))
    angles += [a for a in _GRASP_ANGLES if np.min(np.abs((np.asarray(angles + [9.0]) - a + np.pi / 2) % np.pi
                                                         - np.pi / 2)) > np.deg2rad(2)]
    out = []
    for a in angles:
        for lat in _GRASP_LATERALS:
            w = width(body, a, lat)
            if w is None:
                continue
            w0, mid = w
            # the open fingers (inner faces 4 cm from the grasp point) come down clear of it
            g = affinity.rotate(body, -a, origin=(0, 0), use_radians=True)
            fingers = (box(mid + 0.04, lat - 0.011, mid + 0.066, lat + 0.011),
                       box(mid - 0.066, lat - 0.011, mid - 0.04, lat + 0.011))
            if any(g.intersection(f).area > 1e-8 for f in fingers):
                continue
            # contact quality: 0 = both contacts on the pads' middle line; 1 = within 5 mm of it;
            # 2 = at a pad's edge only (where a turn of the object lets a finger slip past it,
            # e.g. into the slot of a U, and the object hangs on the finger)
            strip, line = extent(body, a, lat), extent(body, a, lat, PAD_LINE_HALF_WIDTH)
            inner = width(body, a, lat, PAD_INNER_HALF_WIDTH)
            quality = (0 if line is not None and abs(line[0] - strip[0]) < 1e-3 and abs(line[1] - strip[1]) < 1e-3
                       else 1 if inner is not None and inner[0] >= w0 - 2e-4 else 2)
            u, v = np.array([np.cos(a), np.sin(a)]), np.array([-np.sin(a), np.cos(a)])
            centre = mid * u + lat * v  # the grasp point
            ok = True
            for d in _ROT_PERTURB:
                wd = width(affinity.rotate(body, d, origin=tuple(centre), use_radians=True), a, lat)
                if wd is None or wd[0] < w0 - 2e-5:
                    ok = False
                    break
            for sft in _SHIFT_PERTURB if ok else ():
                wd = width(affinity.translate(body, *(sft * v)), a, lat)
                if wd is None or wd[0] < w0 - 2e-5:
                    ok = False
                    break
            if ok and w0 < GRIPPER_MAX_OPENING - 0.01:
                out.append((quality, float(np.hypot(*centre)), float(centre[0]), float(centre[1]), float(a)))
    out.sort()
    best = out[0][0] if out else 0
    return tuple((x, y, a, q) for q, _, x, y, a in out if q == best)  # only the best contacts


def world_grasps(shape: str, xy, yaw: float) -> list[tuple[float, float, float, int]]:
    """`stable_grasps` (else the shape's own grasps, quality 3) for an object at (xy, yaw):
    world (x, y, closing yaw, contact quality)."""
    local = stable_grasps(shape) or tuple((*g, 3) for g in SHAPES[shape].grasps)
    c, s = np.cos(yaw), np.sin(yaw)
    return [(float(xy[0] + c * gx - s * gy), float(xy[1] + s * gx + c * gy), wrap_angle(ga + yaw), q)
            for gx, gy, ga, q in local]


def _rot(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s], [s, c]])


@register_env("RearrangeThenRestore-v1", max_episode_steps=20000)
class RearrangeThenRestoreEnv(LongHorizonTask):
    """
    **Task Description:**
    Visual rearrangement (VIMA-Bench's `rearrange_then_restore`). The prompt
    "Rearrange objects to this setup {scene} and then restore." shows N target objects at their
    goal poses. The Panda gripper (one `pick_place` primitive per step) first rearranges the
    targets to match the scene image -- a distractor lying on a goal must be moved away first --
    and then restores every target to its start pose. At level L3 the prompt adds one final
    demand, sampled per episode:

    - rotate: "... and then restore. Finally rotate {object} {angle} degrees." ({object} is an
      image of one target, {angle} a word in 45/90/135/180 that is not a symmetry of its shape);
    - stack: "... and then restore. Finally stack {object} on {base_object}." (two targets; with
      N = 1 the base is an extra object, role "stack_base", that lies clear of goals and starts).

    `size` (SIZE_NAME "num_targets") = N: None samples N in {1, 2, 3} with p 0.4 / 0.4 / 0.2
    (VIMA); 1..`max_size_that_fits()` (12) explicitly. `num_distractors` (default VIMA's: 1 when
    N = 1, else 0) overrides the distractor count; `demand` ("rotate" | "stack", L3 only) fixes
    the L3 demand. Budget: `max_primitives` = max(8, horizon + 2) primitives; horizon =
    2 N + (distractors on a goal) + (1 at L3).

    **Randomizations:**
    - N (default size), and at L3 the demand (uniform over rotate / stack) and its parameters
    - every object's (shape, texture) from the level's dragged shapes and textures, all pairs
      distinct (L2: the dragged texture set is the training base set)
    - goal poses of the targets (xy uniform in the workspace without overlaps, yaw uniform);
      start poses (xy clear of every goal and other start by 2.9 cm between footprints, yaw uniform)
    - each distractor lands on a distinct goal with probability 0.5 (within 1 cm of it), else lies
      clear of goals and starts; each conflicting distractor gets a free spot (clear of goals,
      starts and other objects) where the oracle puts it
    - layouts that random sampling cannot fit fall back to one position per cell of a 4 x 6 grid

    **Success Conditions:**
    Positions are object origins; "at a pose" = xy within POSITION_TOLERANCE (3 cm); "at rest" =
    z within 1 cm of its rest height on the table and speed < 5 cm/s; a non-target object
    "occupies a goal" when its footprint disc overlaps the goal's target footprint disc (centre
    distance < sum of radii - 1 cm). Phases, latched in `evaluate()` (`task_state["phase"]`):

    - phase 0 -> 1 (matched): every target at its goal xy at rest, at the same time;
    - phase 1 -> 2 (restored): every target at its start xy at rest, and no non-target object
      occupies a goal;
    - success (train / L1 / L2): phase 2 and, now, every target at its start at rest and no
      non-target object on a goal;
    - success at L3 adds the demand, checked in phase 2 (so only after the restore):
      rotate: the named target at its start xy, at rest, with yaw = start yaw + angle within
      YAW_TOLERANCE (15 deg) modulo its symmetry (the restore itself checks xy only);
      stack: the base object at its start xy at rest, and the stacked object on it: xy within
      2 cm of the base's, z within 1 cm of base top + its half height, speed < 5 cm/s. The stacked
      object is exempt from "at its start" in phase 2 only -- it must have been back at its start
      for phase 2 to latch, and from then on it is checked on the base instead;
    - fail (latched, `fail_lost`): a target or the stack base rests outside the workspace (its
      centre; the primitives cannot reach it there) or falls below the table.
    The budget is enforced by the primitive wrapper (truncation after `max_primitives`).
    `evaluate()` also reports `matched` (phase >= 1), `restored` (phase 2) and `demand_done`.

    **Subgoals:**
    One keyframe per oracle primitive, in order: each conflicting distractor moved to its spot;
    each target start -> goal (matching the scene image, goal yaw); each target goal -> start
    (start yaw); at L3 the demand (rotate in place, or pick the object from its start and set it
    on the base).
    """

    TASK_ID = "RearrangeThenRestore-v1"
    ROBOT = "panda"
    SIZE_NAME = "num_targets"
    SIZE_RANGE = (1, 16)
    PROMPT_TEMPLATE = PROMPT_TEMPLATE

    def __init__(self, *args, level: str = "train", size: int | None = None,
                 num_distractors: int | None = None, demand: str | None = None, **kwargs):
        if num_distractors is not None:
            if isinstance(num_distractors, bool) or not isinstance(num_distractors, (int, np.integer)) \
                    or num_distractors < 0:
                raise ValueError(f"{self.TASK_ID}: num_distractors must be a non-negative integer, "
                                 f"got {num_distractors!r}")
            num_distractors = int(num_distractors)
        check_level(level)
        if demand is not None:
            if demand not in L3_DEMANDS:
                raise ValueError(f"{self.TASK_ID}: unknown demand {demand!r}; valid demands: {', '.join(L3_DEMANDS)}")
            if level != "L3":
                raise ValueError(f"{self.TASK_ID}: a demand is an L3 prompt; got demand={demand!r} at level={level!r}")
        self.num_distractors = num_distractors
        self.demand = demand
        self._check_fits(level, self.check_size(size), num_distractors)
        self._history: dict[tuple, list[dict]] = {}
        self._last_try: dict | None = None
        self._dry_executor = None  # plans the oracle's primitives ahead (see `_plans_exist`)
        super().__init__(*args, level=level, size=size, **kwargs)

    # ------------------------------------------------------------------ size
    @classmethod
    def max_size_that_fits(cls) -> int:
        """The largest N whose layout (N goals + N starts, no distractor by default for N > 1) is
        guaranteed to fit: one position per cell of the fall-back grid."""
        return layout_capacity() // 2

    def _check_fits(self, level: str, size: int | None, num_distractors: int | None):
        sizes = [size] if size is not None else list(SIZE_PROBS)
        cap = layout_capacity()
        for n in sizes:
            d = default_num_distractors(n) if num_distractors is None else num_distractors
            need = num_free_positions(n, d, extra_base=(level == "L3" and n == 1))
            if need > cap:
                most = (cap - 2 * n - int(level == "L3" and n == 1))
                raise ValueError(
                    f"{self.TASK_ID}: {self.SIZE_NAME}={n} with num_distractors={d} does not fit the "
                    f"workspace ({need} positions, {cap} fit); at most {max(most, 0)} distractors fit")

    # ------------------------------------------------------------------ episode
    def _sample_episode(self, rng: np.random.RandomState) -> Episode:
        n = self.size if self.size is not None else int(rng.choice(list(SIZE_PROBS), p=list(SIZE_PROBS.values())))
        n_dist = default_num_distractors(n) if self.num_distractors is None else self.num_distractors
        demand = None
        if self.level == "L3":
            demand = self.demand if self.demand is not None else str(rng.choice(L3_DEMANDS))
        shapes = list(self.partition.shapes("dragged"))
        textures = list(self.partition.textures("dragged"))
        pairs = [(s, t) for s in shapes for t in textures]
        extra_base = demand == "stack" and n == 1

        # identities: targets distinct (shape, texture) pairs; a demand needs a fitting target
        for _ in range(1000):
            idx = rng.choice(len(pairs), size=n, replace=False)
            target_pairs = [pairs[i] for i in idx]
            if demand == "rotate" and not any(rotate_angles(SHAPES[s].yaw_symmetry) for s, _ in target_pairs):
                continue
            if demand == "stack" and n > 1 and not any(s in STACK_BASE_SHAPES for s, _ in target_pairs):
                continue
            break
        else:  # pragma: no cover - probability ~0
            raise RuntimeError("could not sample targets for the demand")
        used = set(target_pairs)
        rest = [p for p in pairs if p not in used]
        dist_idx = rng.choice(len(rest), size=n_dist, replace=False) if n_dist else []
        dist_pairs = [rest[i] for i in dist_idx]
        used |= set(dist_pairs)
        base_pair = None
        if extra_base:
            cands = [p for p in pairs if p not in used and p[0] in STACK_BASE_SHAPES]
            base_pair = cands[rng.randint(len(cands))]

        targets = [f"target_{i}" for i in range(n)]
        distractors = [f"distractor_{i}" for i in range(n_dist)]
        objects = [ObjectSpec(s, t, name) for name, (s, t) in zip(targets, target_pairs)]
        objects += [ObjectSpec(s, t, name) for name, (s, t) in zip(distractors, dist_pairs)]
        roles = {name: "target" for name in targets} | {name: "distractor" for name in distractors}
        if extra_base:
            objects.append(ObjectSpec(*base_pair, "stack_base"))
            roles["stack_base"] = "stack_base"
        radius = {o.name: SHAPES[o.shape].radius for o in objects}

        # conflicts: each distractor on a distinct goal with the conflict rate
        conflicts: dict[str, str] = {}
        free_goals = list(targets)
        for d in distractors:
            if rng.uniform() < CONFLICT_RATE and free_goals:
                conflicts[d] = free_goals.pop(rng.randint(len(free_goals)))

        # layout: goals, starts, distractors (on a goal or free), spots, the extra base
        reqs = [_Request(f"goal:{t}", radius[t]) for t in targets]
        reqs += [_Request(f"start:{t}", radius[t]) for t in targets]
        for d in distractors:
            reqs.append(_Request(f"start:{d}", radius[d], anchor=f"goal:{conflicts[d]}" if d in conflicts else None))
            if d in conflicts:
                reqs.append(_Request(f"spot:{d}", radius[d]))
        if extra_base:
            reqs.append(_Request("start:stack_base", radius["stack_base"]))
        xy = sample_layout(rng, reqs)

        yaw = lambda: float(rng.uniform(-np.pi, np.pi))  # noqa: E731
        goals = {t: (*map(float, xy[f"goal:{t}"]), yaw()) for t in targets}
        poses = {o.name: (*map(float, xy[f"start:{o.name}"]), yaw()) for o in objects}
        spots = {d: tuple(map(float, xy[f"spot:{d}"])) for d in conflicts}

        cx, cy = map(float, self.workspace.center)
        assets = {"scene": AssetSpec("scene", {t: goals[t] for t in targets})}
        words: dict[str, str] = {}
        template = PROMPT_TEMPLATE
        demand_info = None
        if demand == "rotate":
            cands = [t for t, (s, _) in zip(targets, target_pairs) if rotate_angles(SHAPES[s].yaw_symmetry)]
            obj = cands[rng.randint(len(cands))]
            angles = rotate_angles(SHAPES[self._shape_of(objects, obj)].yaw_symmetry)
            angle = int(angles[rng.randint(len(angles))])
            template = ROTATE_TEMPLATE
            words["angle"] = str(angle)
            assets["object"] = AssetSpec("object", {obj: (cx, cy, 0.0)})
            demand_info = {"kind": "rotate", "object": obj, "angle_deg": angle}
        elif demand == "stack":
            if extra_base:
                obj, base = targets[0], "stack_base"
            else:
                bases = [t for t, (s, _) in zip(targets, target_pairs) if s in STACK_BASE_SHAPES]
                base = bases[rng.randint(len(bases))]
                others = [t for t in targets if t != base]
                obj = others[rng.randint(len(others))]
            template = STACK_TEMPLATE
            assets["object"] = AssetSpec("object", {obj: (cx, cy, 0.0)})
            assets["base_object"] = AssetSpec("object", {base: (cx, cy, 0.0)})
            demand_info = {"kind": "stack", "object": obj, "base": base}

        horizon = 2 * n + len(conflicts) + (1 if demand else 0)
        return Episode(
            objects=objects, roles=roles, poses=poses, template=template, words=words, assets=assets,
            horizon=horizon,
            extra={"num_targets": n, "goals": goals, "conflicts": conflicts, "spots": spots,
                   "demand": demand_info},
        )

    @staticmethod
    def _shape_of(objects, name):
        return next(o.shape for o in objects if o.name == name)

    def _initialize_task(self):
        ep = self.episode
        self._targets = self.objects_with_role("target")
        self._others = [n for n in ep.roles if ep.roles[n] != "target"]  # distractors, stack base
        self._actors = {a.name: a for a in self.scene_objects}
        self._fast = not self.scene.gpu_sim_enabled and all(len(a._objs) == 1 for a in self.scene_objects)
        self._spec = {n: ALL_SHAPES[self.object_info[n].shape] for n in self._actors}
        self._radius = {n: s.radius for n, s in self._spec.items()}
        self._goal_xy = {t: np.array(ep.extra["goals"][t][:2]) for t in self._targets}
        self._start_xy = {n: np.array(p[:2]) for n, p in ep.poses.items()}
        self._demand = ep.extra["demand"]
        self._needed = list(self._targets) + (["stack_base"] if "stack_base" in ep.roles else [])
        self.task_state = {
            "phase": torch.zeros(1, dtype=torch.int64, device=self.device),
            "lost": torch.zeros(1, dtype=torch.bool, device=self.device),
        }
        self._history = {}  # oracle: the tries of each move
        self._last_try = None

    # ------------------------------------------------------------------ state queries
    def _p(self, name: str) -> np.ndarray:
        """Origin (x, y, z). On the CPU simulation straight from the SAPIEN entity (25x faster
        than `Actor.pose`; `evaluate` runs every control step)."""
        if self._fast:
            return np.asarray(self._actors[name]._objs[0].pose.p, dtype=np.float64)
        return self._actors[name].pose.p[0].cpu().numpy().astype(np.float64)

    def _yaw(self, name: str) -> float:
        if self._fast:
            w, x, y, z = self._actors[name]._objs[0].pose.q
            return float(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))
        return self.yaw(name)

    def _speed(self, name: str) -> float:
        if self._fast:
            return float(np.linalg.norm(self._actors[name]._bodies[0].linear_velocity))
        return float(torch.linalg.norm(self._actors[name].linear_velocity[0]))

    def _on_table(self, name: str, p: np.ndarray) -> bool:
        return abs(p[2] - self._spec[name].rest_z()) <= REST_Z_TOLERANCE

    def _rests_at(self, name: str, xy, p: np.ndarray | None = None, check_speed: bool = True) -> bool:
        """Origin within POSITION_TOLERANCE of xy, on the table, (and) at rest."""
        p = self._p(name) if p is None else p
        if np.linalg.norm(p[:2] - xy) > POSITION_TOLERANCE or not self._on_table(name, p):
            return False
        return not check_speed or self._speed(name) < REST_SPEED

    def _occupies_goal(self, name: str, p: np.ndarray) -> bool:
        return any(np.linalg.norm(p[:2] - g) < self._radius[name] + self._radius[t] - GOAL_OVERLAP_MARGIN
                   for t, g in self._goal_xy.items())

    def _rotated_ok(self, name: str, p: np.ndarray, check_speed: bool = True) -> bool:
        d = self._demand
        want = self.episode.poses[name][2] + np.deg2rad(d["angle_deg"])
        return (self._rests_at(name, self._start_xy[name], p, check_speed)
                and yaw_error(self._yaw(name), want, self._spec[name].yaw_symmetry) <= YAW_TOLERANCE)

    def _stacked_ok(self, pos: dict, check_speed: bool = True) -> bool:
        d = self._demand
        a, b = d["object"], d["base"]
        pa, pb = pos[a], pos[b]
        if not self._rests_at(b, self._start_xy[b], pb, check_speed):
            return False
        want_z = pb[2] + self._spec[b].height / 2 + self._spec[a].height / 2
        if np.linalg.norm(pa[:2] - pb[:2]) > STACK_XY_TOLERANCE or abs(pa[2] - want_z) > STACK_Z_TOLERANCE:
            return False
        return not check_speed or self._speed(a) < REST_SPEED

    def _restored(self, pos: dict, exempt: str | None = None, check_speed: bool = True) -> bool:
        return (all(self._rests_at(t, self._start_xy[t], pos[t], check_speed) for t in self._targets if t != exempt)
                and not any(self._occupies_goal(o, pos[o]) for o in self._others))

    def _demand_ok(self, pos: dict, check_speed: bool = True) -> bool:
        d = self._demand
        if d is None:
            return True
        if d["kind"] == "rotate":
            return self._rotated_ok(d["object"], pos[d["object"]], check_speed)
        return self._stacked_ok(pos, check_speed)

    def evaluate(self):
        pos = {n: self._p(n) for n in self._actors}
        phase = int(self.task_state["phase"][0])
        if phase == REARRANGING and all(self._rests_at(t, self._goal_xy[t], pos[t]) for t in self._targets):
            phase = MATCHED
        elif phase == MATCHED and self._restored(pos):
            phase = RESTORED
        self.task_state["phase"][0] = phase
        success = False
        demand_ok = False
        if phase == RESTORED:
            d = self._demand
            exempt = d["object"] if d is not None and d["kind"] == "stack" else None
            demand_ok = self._demand_ok(pos)
            success = demand_ok and self._restored(pos, exempt=exempt)
        ws = self.workspace
        lost = any(p[2] < -LOST_BELOW_TABLE or (not ws.contains(p[:2]) and p[2] < self._spec[n].rest_z() + 0.02)
                   for n in self._needed for p in [pos[n]])
        if lost:
            self.task_state["lost"][0] = True
        fail_lost = bool(self.task_state["lost"][0])
        return {
            "success": as_bool(success and not fail_lost),
            "fail": as_bool(fail_lost),
            "fail_lost": as_bool(fail_lost),
            "matched": as_bool(phase >= MATCHED),
            "restored": as_bool(phase >= RESTORED),
            "demand_done": as_bool(demand_ok),
        }

    # ------------------------------------------------------------------ oracle
    def oracle_action(self) -> dict | None:
        """Closed loop from privileged state: clear occupied goals, targets to their goals, back
        to their starts, then the L3 demand; None when nothing is left to do.

        Each primitive is planned ahead (`_plans_exist`): the first candidate grasp whose
        motion plans exist is issued; if the first pending move has none from where the arm
        stands, another pending move of the same stage goes first (it moves the arm).
        A move that is still pending after it was issued has failed. The oracle then makes the
        other pending moves of the same stage first and retries the failed one with another
        grasp: where the gripper stands tells where it failed (not moved: the way to the pick;
        back at the pick: the grasp or the way to the place; elsewhere: the object slipped), and
        the retry changes the closing line, the wrist turn, or both."""
        if self._last_try is not None:  # where the last primitive left the gripper
            self._last_try["stage"] = self._failed_stage(self._last_try)
            self._last_try = None
        moves = self._pending_moves()
        if not moves:
            return None
        moves.sort(key=lambda m: len(self._history.get(m[0], ())))  # stable: in order otherwise
        first = None
        for i, (key, name, dest, yaw, support) in enumerate(moves):
            history = self._history.setdefault(key, [])
            # Only the rotate demand checks a yaw: other moves may retry with the yaw a bit off.
            action, tried, plannable = self._pick_place(name, dest, yaw, support, history,
                                                        yaw_free=key[0] != "rotate",
                                                        dry_runs=DRY_RUN_CANDIDATES if i == 0 else 2)
            first = first or (action, tried, history)
            if plannable or i + 1 >= DRY_RUN_MOVES:
                break  # (no move plannable from here: the first one; it may still work)
        if not plannable:
            action, tried, history = first
        tried["tcp"] = self._tcp_xy()
        history.append(tried)
        self._last_try = tried
        return action

    def _tcp_xy(self) -> np.ndarray:
        return self.agent.tcp.pose.p[0, :2].cpu().numpy().astype(np.float64)

    def _failed_stage(self, tried: dict) -> str:
        tcp = self._tcp_xy()
        if np.linalg.norm(tcp - tried["tcp"]) < 0.005:
            return "pick"  # the arm never left: no way to the pick pose
        if np.linalg.norm(tcp - tried["pick"]) < 0.03:
            return "carry"  # grasp missed, or no way to the place pose (object put back)
        return "slip"  # it got there, the object did not

    def _pending_moves(self) -> list[tuple]:
        """The moves of the current stage, in order: (key, object, destination origin xy,
        destination yaw, support object or None)."""
        pos = {n: self._p(n) for n in self._actors}
        phase = int(self.task_state["phase"][0])
        d = self._demand
        if phase == RESTORED and self._demand_ok(pos, check_speed=False):
            exempt = d["object"] if d is not None and d["kind"] == "stack" else None
            if self._restored(pos, exempt, check_speed=False):
                return []
        # a distractor (or the base) on a goal: move it away first
        moves = [(("spot", o), o, self._free_spot(o, pos), self._yaw(o), None)
                 for o in self._others if self._occupies_goal(o, pos[o])]
        if moves:
            return moves
        if phase == REARRANGING:
            return [(("goal", t), t, self._goal_xy[t], self.episode.extra["goals"][t][2], None)
                    for t in self._targets if not self._rests_at(t, self._goal_xy[t], pos[t], check_speed=False)]
        exempt = d["object"] if phase == RESTORED and d is not None and d["kind"] == "stack" else None
        moves = [(("start", n), n, self._start_xy[n], self.episode.poses[n][2], None)
                 for n in self._needed  # back to the start (the stack base too, if it was knocked)
                 if n != exempt and not self._rests_at(n, self._start_xy[n], pos[n], check_speed=False)]
        if moves or phase == MATCHED or d is None:
            return moves
        a = d["object"]
        if d["kind"] == "rotate":
            return [(("rotate", a), a, self._start_xy[a], self.episode.poses[a][2] + np.deg2rad(d["angle_deg"]), None)]
        b = d["base"]
        return [(("stack", a), a, pos[b][:2], self._yaw(b), b)]

    def _free_spot(self, name: str, pos: dict) -> np.ndarray:
        """The episode's spot for a conflicting distractor if it is still free, else the point of
        the workspace farthest from goals, starts and other objects."""
        r = self._radius[name]
        obstacles = [(g, self._radius[t]) for t, g in self._goal_xy.items()]
        obstacles += [(self._start_xy[n], self._radius[n]) for n in self._needed]
        obstacles += [(pos[n][:2], self._radius[n]) for n in self._actors if n != name]
        c = np.array([o[0] for o in obstacles])
        rr = np.array([o[1] for o in obstacles])
        spot = self.episode.extra["spots"].get(name)
        if spot is not None:
            gap = np.linalg.norm(c - np.asarray(spot), axis=1) - rr - r
            if gap.min() >= LAYOUT_CLEARANCE / 2:
                return np.asarray(spot, dtype=np.float64)
        ws = self.workspace
        xs = np.arange(ws.x_min + r, ws.x_max - r + 1e-9, 0.01)
        ys = np.arange(ws.y_min + r, ws.y_max - r + 1e-9, 0.01)
        grid = np.stack(np.meshgrid(xs, ys, indexing="ij"), -1).reshape(-1, 2)
        gap = (np.linalg.norm(grid[:, None] - c[None], axis=-1) - rr[None] - r).min(axis=1)
        return grid[int(np.argmax(gap))]

    def _finger_clearance(self, xy, closing_yaw: float, obstacles: list[tuple[np.ndarray, float]]) -> float:
        """Smallest gap between the open fingers around xy (closing along closing_yaw) and an
        obstacle disc (negative: they would land on it)."""
        if not obstacles:
            return np.inf
        u = np.array([np.cos(closing_yaw), np.sin(closing_yaw)])
        v = np.array([-u[1], u[0]])
        c = np.array([o[0] for o in obstacles]) - np.asarray(xy)
        r = np.array([o[1] for o in obstacles])
        s, lat = np.abs(c @ u), np.abs(c @ v)
        ds = np.maximum(0.0, np.maximum(FINGER_INNER - s, s - FINGER_OUTER))
        dl = np.maximum(0.0, lat - FINGER_HALF_WIDTH)
        return float(np.min(np.hypot(ds, dl) - r))

    def _pick_place(self, name: str, dest_xy, dest_yaw: float, support: str | None,
                    history: list[dict], yaw_free: bool = False,
                    dry_runs: int = DRY_RUN_CANDIDATES) -> tuple[dict, dict, bool]:
        """A pick_place that puts the ORIGIN of `name` at dest_xy with dest_yaw (modulo the shape's
        symmetry), with the grasp whose open fingers stay clearest of other objects at both ends;
        what it tried (pick point, pick closing yaw, wrist turn); and whether its motion plans
        exist (the first of `dry_runs` candidates whose plans exist is taken).

        Candidates, best first: the stable grasps (`stable_grasps`) at the exact rotation; with
        `yaw_free`, then those setting the object down up to 60 degrees off dest_yaw; then the
        shape's own and other centre grasps. A retry (`history` holds the failed tries, each with
        the stage it failed at) takes the best candidate with a closing line or a wrist turn
        (place yaw - pick yaw) unlike every tried one: a new line after a slip, else the two
        alternately."""
        spec = self._spec[name]
        shape = self.object_info[name].shape
        p = self._p(name)
        cur, cur_yaw = p[:2], self._yaw(name)
        dest_xy = np.asarray(dest_xy, dtype=np.float64)
        sym = spec.yaw_symmetry
        if sym == 0:
            deltas = [0.0]
        else:
            period = 2 * np.pi / sym
            d0 = (dest_yaw - cur_yaw + period / 2) % period - period / 2
            deltas = sorted({round(d0 + m * period, 9) for m in range(-sym, sym + 1)
                             if abs(d0 + m * period) <= np.pi + 1e-9}, key=abs)
        offsets = RETRY_YAW_OFFSETS if yaw_free and sym != 0 else (0.0,)
        stable = world_grasps(shape, cur, cur_yaw)
        centre = stable[0][:2] if stable else (float(cur[0]), float(cur[1]))
        fallback = [(*g, 3) for g in spec.world_grasps(cur[0], cur[1], cur_yaw)]
        fallback += [(*centre, wrap_angle(cur_yaw + k * np.pi / 6), 3) for k in range(6)]
        names = [n for n in self._actors if n != name]
        others = [(self._p(n)[:2], self._radius[n]) for n in names]
        place_obstacles = [o for o, n in zip(others, names) if n != support]
        ws = self.workspace
        cands = []
        for tier, grasps in enumerate((stable, fallback)):
            for gi, (gx, gy, ga, quality) in enumerate(grasps):
                g = np.array([gx, gy])
                for oi, off in enumerate(offsets if tier == 0 else (0.0,)):
                    for di, delta in enumerate(deltas):
                        delta = delta + off
                        land = dest_xy + _rot(delta) @ (g - cur)
                        if not (ws.contains(g) and ws.contains(land)):
                            continue
                        clear = min(self._finger_clearance(g, ga, others),
                                    self._finger_clearance(land, ga + delta, place_obstacles))
                        # rank: stable before fallback grasps, the exact yaw before offsets, fingers
                        # clear of other objects, better contacts, more clearance (up to a cap),
                        # smaller turns, grasps nearer the origin
                        rank = (tier, oi, clear < 0, quality, -min(clear, CLEARANCE_CAP), di, gi)
                        cands.append((rank, g, ga, land, delta))
        if not cands:  # nothing inside the workspace: aim at the first grasp anyway
            gx, gy, ga, _ = (stable or fallback)[0]
            g = np.array([gx, gy])
            cands = [((0,), g, ga, dest_xy + _rot(deltas[0]) @ (g - cur), deltas[0])]
        cands.sort(key=lambda c: c[0])

        def new_line(a, tried):  # closing yaws are the same line modulo pi
            return all(abs((a - b + np.pi / 2) % np.pi - np.pi / 2) > RETRY_MIN_YAW_CHANGE for b in tried)

        def new_turn(d, tried):  # the wrist turn between pick and place, modulo 2 pi
            return all(abs((d - b + np.pi) % (2 * np.pi) - np.pi) > RETRY_MIN_YAW_CHANGE for b in tried)

        order = cands
        if history:
            picks, turns = [h["pick_yaw"] for h in history], [h["turn"] for h in history]
            new_pick = lambda c: new_line(c[2], picks)  # noqa: E731
            new_rot = lambda c: new_turn(c[4], turns)  # noqa: E731
            if history[-1].get("stage") == "slip":  # the grasp let it go: grasp it elsewhere
                wants = [new_pick, new_rot]
            else:
                # The primitive picks between a closing yaw and its flip by joint margins over the
                # whole move, so a plan that failed at the pick can come from the place side:
                # alternate a new wrist turn (same grasp) and a new grasp line.
                wants = [new_rot, new_pick] if len(history) % 2 else [new_pick, new_rot]
            wants.append(lambda c: new_pick(c) or new_rot(c))
            order = [c for want in wants for c in cands if want(c)]
            order = list({id(c): c for c in order}.values()) or cands[len(history) % len(cands):]
        # the first candidate (in that order) whose motion plans exist from where the arm is
        chosen, plannable = order[0], False
        for c in order[:dry_runs]:
            if self._plans_exist(c[1], c[2], c[3], c[2] + c[4]) is not False:
                chosen, plannable = c, True
                break
        _, g, ga, land, delta = chosen
        tried = {"pick": g, "pick_yaw": ga, "turn": delta}
        return primitive_action(g, wrap_angle(ga), land, wrap_angle(ga + delta)), tried, plannable

    def _plans_exist(self, xy0, yaw0: float, xy1, yaw1: float) -> bool | None:
        """Dry run of the pick_place primitive's motion planning from the arm's current joint
        positions, without simulating: the yaws it would choose, then a plan for each of its
        moves (above the pick, down, up, above the place, down) from the end of the previous one.
        False if some move has no plan; None if it cannot tell (not pd_joint_pos, or the
        primitive's internals changed).

        The primitive chooses a closing yaw or its flip by joint margins and fails when the move
        it then plans is impossible (about 3 % of moves at 12 targets); this lets the oracle take
        another grasp before spending a primitive on it."""
        try:
            return self._dry_run(np.asarray(xy0, float), float(yaw0), np.asarray(xy1, float), float(yaw1))
        except Exception:  # noqa: BLE001 - advisory only
            return None

    def _dry_run(self, xy0, yaw0, xy1, yaw1) -> bool:
        from cotd_maniskill import primitives as P

        if self.control_mode != "pd_joint_pos":
            return None
        if self._dry_executor is None or self._dry_executor.robot is not self.agent.robot:
            self._dry_executor = P.PrimitiveExecutor(self)
        ex = self._dry_executor
        m = ex.motion
        found = ex._object_at(xy0)
        if found is None:
            return False
        actor, top, bottom = found
        grasp_z = max(top - P.PICK_DEPTH, bottom + 0.004)
        support_z, _ = ex._raycast_down(xy1, skip=set(actor._objs))
        place_z = support_z + P.PLACE_CLEARANCE + (grasp_z - bottom)
        transit_z = max(P.TRANSIT_HEIGHT, top + 0.06, place_z + 0.06)
        mesh = actor.get_first_collision_mesh(to_world_frame=True)
        delta = yaw1 - yaw0

        def waypoints(yaw_pick, yaw_place):
            shift = P._finger_center_shift(mesh, xy0, yaw_pick, grasp_z)
            p0, p1 = xy0 + shift * P._axis(yaw_pick), xy1 + shift * P._axis(yaw_place)
            return [((*p0, transit_z), yaw_pick, True), ((*p0, grasp_z), yaw_pick, False),
                    ((*p0, transit_z), yaw_pick, False), ((*p1, transit_z), yaw_place, True),
                    ((*p1, place_z), yaw_place, False)]

        candidates = []
        for yaw_pick in (P.wrap_angle(yaw0), P.wrap_angle(yaw0 + np.pi)):  # the primitive's first try
            candidates.append((yaw_pick, P.wrap_angle(yaw_pick + delta)))
            if P._looks_same_turned_by_pi(self, actor):
                candidates.append((yaw_pick, P.wrap_angle(yaw_pick + delta + np.pi)))
        chosen = ex._best_yaws(candidates, lambda a, b: [(xyz, yaw) for xyz, yaw, _ in waypoints(a, b)])
        if chosen is None:
            return True  # the primitive turns the grasp by 90 / 45 degrees then: cannot tell
        q = m.qpos()
        dt = self.control_timestep
        for xyz, yaw, transit in waypoints(*chosen):
            pose = P.top_down_pose(xyz, yaw)
            result = m.planner.plan_screw(pose, q, time_step=dt, wrt_world=True)
            if result["status"] == "Success":
                path = m._land(result["position"], pose, q, dt)
            else:
                path = m._joint_line(q, pose, P.TRANSIT_FLOOR) if transit else m._ik_line(q, pose)
                if path is None:
                    return False
            q = q.copy()
            q[m.arm_idx] = path[-1]
        return True
