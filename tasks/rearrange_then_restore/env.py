"""RearrangeThenRestore-v1: VIMA-Bench's visual rearrangement task on the Panda tabletop.

The prompt shows a scene image of the target objects at their goal poses; the robot rearranges
the targets to match it (moving a distractor that sits on a goal out of the way first), then puts
every target back where it started. Level L3 adds a final demand to the prompt (rotate one target,
or stack one object on another).

Module constants are the task's tolerances and VIMA-Bench's parameters (see the class docstring);
the oracle is in `tasks.rearrange_then_restore.oracle`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from mani_skill.utils.registration import register_env

from cotd_maniskill.assets.partitions import check_level
from cotd_maniskill.assets.shapes import ALL_SHAPES, SHAPES
from cotd_maniskill.tabletop_env import ObjectSpec
from cotd_maniskill.workspace import WORKSPACE
from tasks.base import POSITION_TOLERANCE, YAW_TOLERANCE, AssetSpec, Episode, LongHorizonTask, as_bool
from tasks.geometry import unit_vector, yaw_error
from tasks.rearrange_then_restore.oracle import RearrangeOracle

# ---------------------------------------------------------------------------------- tolerances
# "object at a pose": its origin within POSITION_TOLERANCE (xy distance, m) of the pose; its yaw
# within YAW_TOLERANCE (rad), modulo the shape's yaw symmetry (L3 rotate demand only).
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
                xy = out[req.anchor] + CONFLICT_OFFSET * np.sqrt(rng.uniform()) * unit_vector(a)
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
    SCENE_ATTRIBUTES = ("_actors",)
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
        self.oracle = RearrangeOracle(self)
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
        self.oracle.reset()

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

    # ------------------------------------------------------------------ subgoals and oracle
    def oracle_action(self) -> dict | None:
        """The next primitive from privileged state (`RearrangeOracle`); None when done."""
        return self.oracle.next_action()

    def subprompt(self) -> str | None:
        """The first pending move in words: "move the blue block out of the way to the far left",
        "put the red heart at the near right" (a goal), "put the red heart back at the middle
        centre" (its start), "rotate the red heart 90 degrees", "stack the red heart on the blue
        block"."""
        moves = self.pending_moves()
        if not moves:
            return None
        (kind, _), name, dest, _, support = moves[0]
        obj, where = self.describe(name), self.place_words(dest)
        if kind == "spot":
            return f"move {obj} out of the way to the {where}"
        if kind == "goal":
            return f"put {obj} at the {where}"
        if kind == "start":
            return f"put {obj} back at the {where}"
        if kind == "rotate":
            return f"rotate {obj} {self._demand['angle_deg']} degrees"
        return f"stack {obj} on {self.describe(support)}"

    def pending_moves(self) -> list[tuple]:
        """The moves left in the current stage, in the order of the subgoals (see the class
        docstring): (key, object, destination origin xy, destination yaw, support object or
        None); empty when the task is done."""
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
