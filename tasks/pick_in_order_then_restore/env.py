"""PickInOrderThenRestore-v1: VIMA-Bench's *visual reasoning* task on the Panda tabletop.

One dragged object starts inside its origin container; the prompt shows it and K target
containers (images only), which it must visit in the given order before it goes back to the
origin container. The containers are all of one shape, with distinct textures, on a 2-row grid
(VIMA: 2 x 3 = origin + 2 targets + 3 distractors).

The oracle, and the geometry of where it can grasp and set the object down, are in
`tasks.pick_in_order_then_restore.oracle`; the sampler uses that geometry to start every
episode where the oracle's first pick has room.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from mani_skill.utils.registration import register_env

from cotd_maniskill.assets.shapes import ALL_SHAPES, SHAPES
from cotd_maniskill.tabletop_env import ObjectSpec
from cotd_maniskill.workspace import WORKSPACE
from tasks.base import POSITION_TOLERANCE, YAW_TOLERANCE, AssetSpec, Episode, LongHorizonTask, as_bool
from tasks.geometry import rotation_matrix, wrap_angle, yaw_error
from tasks.pick_in_order_then_restore.oracle import (
    FINGER_ROOM_MIN,
    OUTLINE_MARGIN,
    WALLS,
    PickInOrderOracle,
    best_origin,
    finger_clearance,
    outline_clearance,
    pair_feasible,
    setup_next_pick,
    world_grasps,
)

# ------------------------------------------------------------------ public constants
#: "Object at a pose": the object's origin must lie within POSITION_TOLERANCE (per axis, in the
#: container's frame) of a container's centre -- and inside the container's own
#: ``inner_half_extents`` -- to count as being *in* it; YAW_TOLERANCE is that of the L3
#: rotation demand, modulo the object's symmetry.
#: "Resting in a container": |z - the object's rest z on the container floor| below this.
FLOOR_Z_TOLERANCE = 0.01
#: Container shapes this task uses (the level's base shapes, intersected with this list):
#: VIMA-Bench's for this task (bowl, frame, square, container, pallet; not the pan, whose low
#: wall the Panda's open fingers always land on). All work with pick_place's raycast place
#: height: the pallet's 5 mm slat gaps are avoided by moving the oracle's place points onto a
#: slat.
CONTAINER_SHAPES = ("bowl", "frame", "container", "pallet", "square")
#: The container grid has this many rows (along x, away from the robot), as VIMA-Bench.
GRID_ROWS = 2
#: At least this many containers (VIMA: 2 x 3); more when K + 2 exceeds it.
MIN_CONTAINERS = 6
#: Clearance kept between the outlines of neighbouring containers (metres).
CELL_GAP = 0.008
#: Largest yaw jitter of a container about its grid orientation (shrunk until it fits its cell).
CONTAINER_YAW_JITTER = np.deg2rad(12.0)
#: The dragged object starts up to this far (per axis, less where the room to the walls is
#: tighter) from where the oracle would place it in the origin container, and (square-walled
#: containers) within this yaw of a diagonal grasp.
START_JITTER = 0.01
START_YAW_JITTER = np.deg2rad(4.0)
#: L3 demand: candidate angles (degrees, counter-clockwise seen from above); an episode uses
#: one that is at least 2 x YAW_TOLERANCE away from every symmetry of the object's shape.
L3_ANGLES_DEG = (30, 45, 60, 90, 120, 135, 150, 180)

DEFAULT_NUM_TARGETS = 2  # VIMA-Bench's default K

_BASE_TEMPLATE = "Put {{object}} into {targets}. Finally restore it into its original container"


def prompt_template(num_targets: int, l3: bool = False) -> str:
    """The task's prompt for K target containers (and the L3 rotation demand)."""
    targets = " then ".join("{container_%d}" % (k + 1) for k in range(num_targets))
    text = _BASE_TEMPLATE.format(targets=targets)
    return text + (" and rotate it {angle} degrees." if l3 else ".")


def l3_angles(shape: str) -> list[int]:
    """Rotation angles (degrees) of the L3 demand that are no symmetry of `shape`."""
    sym = ALL_SHAPES[shape].yaw_symmetry
    if sym == 0:
        return []
    return [a for a in L3_ANGLES_DEG if yaw_error(np.deg2rad(a), 0.0, sym) >= 2 * YAW_TOLERANCE - 1e-9]


# ------------------------------------------------------------------ grid geometry
def _xy_bounds(shape: str, yaw: float) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned (lo, hi) of a shape's outline turned by yaw, relative to its origin."""
    pts = np.concatenate(ALL_SHAPES[shape].part_arrays())[:, :2]
    c, s = math.cos(yaw), math.sin(yaw)
    rot = pts @ np.array([[c, s], [-s, c]])
    return rot.min(axis=0), rot.max(axis=0)


def _fits(shape: str, yaw: float, cell: np.ndarray) -> bool:
    lo, hi = _xy_bounds(shape, yaw)
    return bool(np.all(hi - lo <= cell - CELL_GAP + 1e-9))


def _grid_cols(num_targets: int) -> int:
    return int(math.ceil(max(MIN_CONTAINERS, num_targets + 2) / GRID_ROWS))


def _cell_size(cols: int) -> np.ndarray:
    return WORKSPACE.size / np.array([GRID_ROWS, cols])


def _base_yaws(shape: str, cell: np.ndarray) -> list[float]:
    """Grid orientations (multiples of 90 deg, one per distinct look) at which `shape` fits a cell."""
    sym = ALL_SHAPES[shape].yaw_symmetry
    n = 1 if sym in (0, 4) else (2 if sym == 2 else 4)
    return [k * np.pi / 2 for k in range(n) if _fits(shape, k * np.pi / 2, cell)]


def _usable_containers(shapes) -> list[str]:
    return [s for s in shapes if s in CONTAINER_SHAPES]


# ------------------------------------------------------------------ the task
@register_env("PickInOrderThenRestore-v1", max_episode_steps=20000)
class PickInOrderThenRestoreEnv(LongHorizonTask):
    """
    **Task Description:**
    VIMA-Bench's *visual reasoning* task. The prompt "Put {object} into {container_1} then
    {container_2}. Finally restore it into its original container." shows the dragged object
    and K target containers as images. The dragged object starts inside its origin container;
    the robot must put it into the K target containers in the given order, then back into the
    origin container. The remaining containers are distractors. At level L3 the prompt adds a
    novel demand, "... Finally restore it into its original container and rotate it {angle}
    degrees.": the object must end up turned by that angle (counter-clockwise seen from above)
    with respect to its start yaw. Panda gripper, `pick_place` primitives.

    **Randomizations:**
    - K = `size` target containers (default 2, VIMA's); max(6, K + 2) containers in all, on a
      grid of 2 rows x ceil(max(6, K + 2) / 2) columns over the workspace (2 x 3 by default,
      2 x 4 for K = 5, 6; a cell stays empty when the count is odd)
    - the container shape (one per episode, all containers alike) from the level's base shapes
      that VIMA-Bench uses for this task (bowl, frame, square, container box, pallet: not the
      pan); each container gets a distinct texture from the level's base textures
    - which grid cell holds the origin, each target (in order) and each distractor
    - each container's orientation (among the grid orientations that fit its cell, e.g. the
      pallet's slats along x or y), a yaw jitter of up to 12 degrees and an xy jitter, both as
      large as the cell leaves room for (neighbouring containers stay >= 8 mm apart)
    - the dragged object's shape and texture from the level's dragged shapes / textures (at L3
      only shapes without continuous symmetry), among those the oracle can always pick out of
      the episode's container (not the L-shaped block from a bowl or a frame: its grasps lie
      1.8 cm off its centre, and no spot there leaves room to both its outline and the open
      fingers)
    - its start: resting on the origin container's floor, up to 1 cm (per axis; less where the
      room to the walls is tight) from where the oracle would place it (the origin near the
      centre, the grasp point pulled towards it as far as the outline's room to the walls
      allows), at a uniformly random yaw -- except in a square-walled container (frame,
      container box), where the Panda's open fingers fit only across the diagonal: there one
      of its grasps closes within 4 degrees of the diagonal
    - L3: the rotation angle, from {30, 45, 60, 90, 120, 135, 150, 180} degrees, among those at
      least 30 degrees away from every symmetry of the object's shape
    - L2 draws textures from the L2 partition (dragged and base texture sets swapped)

    **Success Conditions:**
    - the object is *in* a container when it rests there: its origin within
      `POSITION_TOLERANCE` (3 cm, per axis, in the container frame, capped by the container's
      inner half extents) of the container's centre, within `FLOOR_Z_TOLERANCE` (1 cm) of its
      rest height on the container floor, and not grasped
    - the object is in the K targets in the given order (the phase counter `next_target`
      advances when it is in the next target), then in the origin container
    - L3: its yaw is then the start yaw + angle within 15 degrees, modulo the shape's symmetry
    - failure (latched): being in a later target before an earlier one or in any distractor
      container (`fail_order`; `fail_distractor` says it was a distractor), or resting outside
      the workspace (`fail_out_of_workspace`). Staying in (or going back to) an already visited
      target, or to the origin before the last target, is neither progress nor failure
    - within K + 2 primitives (VIMA's budget)

    **Subgoals:**
    - horizon = K + 1 keyframes: the object in target 1, ..., in target K, back in the origin
      container (rotated, at L3)
    """

    TASK_ID = "PickInOrderThenRestore-v1"
    ROBOT = "panda"
    SCENE_ATTRIBUTES = ("_obj",)
    SIZE_NAME = "num_target_containers"
    SIZE_RANGE = (1, 8)
    PROMPT_TEMPLATE = prompt_template(DEFAULT_NUM_TARGETS)
    POSITION_TOLERANCE = POSITION_TOLERANCE
    YAW_TOLERANCE = YAW_TOLERANCE

    def __init__(self, *args, **kwargs):
        self._containers_cache: dict | None = None
        self.oracle = PickInOrderOracle(self)
        self._evaluations = 0
        super().__init__(*args, **kwargs)

    # ------------------------------------------------------------------ size
    @classmethod
    def max_size_that_fits(cls) -> int:
        """The largest K whose grid (2 rows, max(6, K + 2) containers) has a cell that every
        container shape fits, with `CELL_GAP` between neighbours (containers are not scaled)."""
        best = 0
        for k in range(cls.SIZE_RANGE[0], cls.SIZE_RANGE[1] + 1):
            cell = _cell_size(_grid_cols(k))
            if all(_base_yaws(s, cell) for s in CONTAINER_SHAPES):
                best = k
        return best

    @property
    def num_targets(self) -> int:
        return DEFAULT_NUM_TARGETS if self.size is None else self.size

    # ------------------------------------------------------------------ episode
    def _sample_episode(self, rng: np.random.RandomState) -> Episode:
        k = self.num_targets
        l3 = self.level == "L3"
        part = self.partition
        cols = _grid_cols(k)
        cell = _cell_size(cols)
        n_containers = max(MIN_CONTAINERS, k + 2)

        container_shapes = _usable_containers(part.shapes("base"))
        if not container_shapes:
            raise ValueError(f"level {self.level!r} has no base shape this task can use ({CONTAINER_SHAPES})")
        cshape = str(rng.choice(container_shapes))
        base_textures = list(part.textures("base"))
        if len(base_textures) < n_containers:
            raise ValueError(f"level {self.level!r} has {len(base_textures)} base textures; "
                             f"{n_containers} containers need distinct ones")
        ctextures = [str(t) for t in rng.choice(base_textures, size=n_containers, replace=False)]

        # only objects the oracle can always pick out of this container (see `pair_feasible`)
        dragged_shapes = [s for s in part.shapes("dragged") if s in SHAPES and pair_feasible(s, cshape)]
        if l3:
            dragged_shapes = [s for s in dragged_shapes if l3_angles(s)]
        oshape = str(rng.choice(dragged_shapes))
        otexture = str(rng.choice(list(part.textures("dragged"))))

        # grid cells (row-major, rows along x); a random subset holds the containers
        cells = rng.permutation(GRID_ROWS * cols)[:n_containers]
        lows = []
        for c in cells:
            r, col = divmod(int(c), cols)
            lows.append(WORKSPACE.low + np.array([r, col]) * cell)

        objects = [ObjectSpec(oshape, otexture, name=oshape)]
        names, poses = [], {}
        for i, (c, tex, low) in enumerate(zip(cells, ctextures, lows)):
            name = f"{cshape}_{int(c)}"
            names.append(name)
            objects.append(ObjectSpec(cshape, tex, name=name))
            poses[name] = self._sample_container_pose(rng, cshape, low, cell)
        origin, targets, distractors = names[0], names[1:k + 1], names[k + 1:]

        # the dragged object, resting in the origin container, where the first pick has room
        poses[oshape] = sample_start(rng, oshape, cshape, poses[origin])

        roles = {oshape: "dragged", origin: "origin"}
        roles.update({t: "target" for t in targets})
        roles.update({d: "distractor" for d in distractors})
        centre = tuple(float(v) for v in WORKSPACE.center)
        assets = {"object": AssetSpec("object", {oshape: (*centre, 0.0)})}
        for i, t in enumerate(targets):
            assets[f"container_{i + 1}"] = AssetSpec("object", {t: (*centre, 0.0)})
        words, extra = {}, {"object": oshape, "origin": origin, "targets": list(targets),
                            "distractors": list(distractors), "container_shape": cshape,
                            "grid": [GRID_ROWS, cols]}
        if l3:
            angle = int(rng.choice(l3_angles(oshape)))
            words["angle"] = str(angle)
            extra["angle_deg"] = angle
        return Episode(objects=objects, roles=roles, poses=poses, template=prompt_template(k, l3),
                       words=words, assets=assets, horizon=k + 1, extra=extra)

    @staticmethod
    def _sample_container_pose(rng, shape: str, low: np.ndarray, cell: np.ndarray):
        yaws = _base_yaws(shape, cell)
        base = yaws[int(rng.randint(len(yaws)))]
        if ALL_SHAPES[shape].yaw_symmetry == 0:
            yaw = float(rng.uniform(-np.pi, np.pi))
        else:
            jitter = float(rng.uniform(-CONTAINER_YAW_JITTER, CONTAINER_YAW_JITTER))
            while not _fits(shape, base + jitter, cell):
                jitter *= 0.5
                if abs(jitter) < 1e-3:
                    jitter = 0.0
            yaw = wrap_angle(base + jitter)
        lo, hi = _xy_bounds(shape, yaw)
        pmin = low + CELL_GAP / 2 - lo
        pmax = low + cell - CELL_GAP / 2 - hi
        xy = rng.uniform(pmin, np.maximum(pmin, pmax))
        return float(xy[0]), float(xy[1]), float(yaw)

    # ------------------------------------------------------------------ state
    def _initialize_task(self):
        ep = self.episode
        name = ep.extra["object"]
        x, y, yaw = ep.poses[name]
        origin = ALL_SHAPES[ep.extra["container_shape"]]
        obj = self.actor(name)
        # the base class put it on the table: lift it onto the origin container's floor
        super().set_object_pose(obj, (x, y), yaw, ALL_SHAPES[self.object_info[name].shape].place_z(container=origin))
        self._containers_cache = None
        self.oracle.reset()
        self._obj = obj
        zero = torch.zeros(1, dtype=torch.bool, device=self.device)
        self.task_state = {
            "next_target": torch.zeros(1, dtype=torch.int64, device=self.device),
            "fail_order": zero.clone(),
            "fail_distractor": zero.clone(),
            "fail_out_of_workspace": zero.clone(),
        }

    def set_object_pose(self, actor, xy, yaw: float, z: float | None = None):
        super().set_object_pose(actor, xy, yaw, z)
        if self.episode is not None and self.episode.roles.get(actor.name) != "dragged":
            self._containers_cache = None  # a container moved

    def set_state_dict(self, state: dict, env_idx: torch.Tensor = None):
        super().set_state_dict(state, env_idx)
        self._containers_cache = None

    @property
    def max_primitives(self) -> int:
        """VIMA's budget: K + 2 primitives."""
        return self.num_targets + 2

    @property
    def dragged_name(self) -> str:
        return self.episode.extra["object"]

    @property
    def container_names(self) -> list[str]:
        """Origin, targets in order, distractors."""
        ex = self.episode.extra
        return [ex["origin"], *ex["targets"], *ex["distractors"]]

    def _containers(self) -> dict:
        """Container poses and regions as arrays (containers are kinematic fixtures: cached)."""
        if self._containers_cache is None:
            names = self.container_names
            spec = ALL_SHAPES[self.episode.extra["container_shape"]]
            oshape = ALL_SHAPES[self.object_info[self.dragged_name].shape]
            xy, yaw = [], []
            for n in names:
                xy.append(self.xy(n))
                yaw.append(self.yaw(n))
            inner = np.minimum(np.asarray(spec.inner_half_extents), POSITION_TOLERANCE)
            self._containers_cache = {
                "names": names, "xy": np.asarray(xy), "cos": np.cos(yaw), "sin": np.sin(yaw),
                "yaw": np.asarray(yaw), "half": inner, "rest_z": oshape.place_z(container=spec),
            }
        return self._containers_cache

    def container_at(self, xyz) -> int | None:
        """Index (into `container_names`) of the container whose region holds an object origin
        at xyz at rest height, or None (does not check grasping)."""
        cc = self._containers()
        d = np.asarray(xyz[:2], dtype=np.float64) - cc["xy"]
        lx = cc["cos"] * d[:, 0] + cc["sin"] * d[:, 1]
        ly = -cc["sin"] * d[:, 0] + cc["cos"] * d[:, 1]
        inside = (np.abs(lx) <= cc["half"][0]) & (np.abs(ly) <= cc["half"][1])
        inside &= abs(float(xyz[2]) - cc["rest_z"]) <= FLOOR_Z_TOLERANCE
        idx = np.flatnonzero(inside)
        return int(idx[0]) if len(idx) else None

    def _held(self) -> bool:
        return bool(self.agent.is_grasping(self._obj)[0])

    def _rotation_ok(self) -> bool:
        ep = self.episode
        if "angle_deg" not in ep.extra:
            return True
        sym = ALL_SHAPES[self.object_info[self.dragged_name].shape].yaw_symmetry
        goal = ep.poses[self.dragged_name][2] + np.deg2rad(ep.extra["angle_deg"])
        return yaw_error(self.yaw(self.dragged_name), goal, sym) <= YAW_TOLERANCE

    # ------------------------------------------------------------------ evaluate
    def evaluate(self):
        self._evaluations += 1
        return self._evaluate()

    def _evaluate(self):
        st = self.task_state
        k = self.num_targets
        nxt = int(st["next_target"][0])
        failed = bool(st["fail_order"][0] | st["fail_out_of_workspace"][0])
        p = self._obj.pose.p[0].cpu().numpy().astype(np.float64)
        success = False
        if not failed:
            idx = self.container_at(p)
            # idx: 0 the origin, 1..k the targets in order, k+1.. the distractors
            if idx is None or (idx == 0 and nxt < k) or 1 <= idx <= nxt:
                pass  # nowhere, back in the origin too early, or in a visited target
            elif idx == 0:
                success = not self._held() and self._rotation_ok()
            elif not self._held():
                if idx == nxt + 1 <= k:
                    st["next_target"] += 1
                else:  # a later target, or a distractor
                    st["fail_order"][:] = True
                    st["fail_distractor"][:] = idx > k
            if idx is None and ((p[2] < 0.05 and not WORKSPACE.contains(p[:2])) or p[2] < -0.05):
                st["fail_out_of_workspace"][:] = True
        fail = bool(st["fail_order"][0] | st["fail_out_of_workspace"][0])
        return {
            "success": as_bool(success and not fail),
            "fail": as_bool(fail),
            "fail_order": st["fail_order"].clone(),
            "fail_distractor": st["fail_distractor"].clone(),
            "fail_out_of_workspace": st["fail_out_of_workspace"].clone(),
        }

    # ------------------------------------------------------------------ oracle
    def oracle_action(self) -> dict | None:
        """The next primitive from privileged state (`PickInOrderOracle`); None when done."""
        return self.oracle.next_action()

    def subprompt(self) -> str | None:
        """"put the red heart into the green bowl" for the next target container; for the last
        step "put the red heart back into the blue bowl" (+ " and rotate it N degrees" at L3)."""
        info = self._evaluate()
        if bool(info["success"][0]) or bool(info["fail"][0]):
            return None
        ex = self.episode.extra
        nxt = int(self.task_state["next_target"][0])
        obj = self.describe(self.dragged_name)
        if nxt < self.num_targets:
            return f"put {obj} into {self.describe(ex['targets'][nxt])}"
        text = f"put {obj} back into {self.describe(ex['origin'])}"
        return text + f" and rotate it {ex['angle_deg']} degrees" if "angle_deg" in ex else text


def sample_start(rng, shape: str, container: str, cpose) -> tuple[float, float, float]:
    """The object's start in its origin container: as the oracle would place it there (see
    `setup_next_pick` / `_place_origin`: in a square-walled container turned so a grasp closes
    along the diagonal, within START_YAW_JITTER; elsewhere at a uniformly random yaw), moved by
    up to START_JITTER; resampled until the outline clears the walls and, in a square-walled
    container, the open fingers of a grasp have room (along the sides of a frame or box they
    do not fit)."""
    cx, cy, cyaw = cpose
    square = WALLS.get(container, ("",))[0] == "square"
    centre = np.array([cx, cy])
    for _ in range(1000):
        yaw = float(rng.uniform(-np.pi, np.pi))
        turn, ref = setup_next_pick(shape, container, yaw, centre, cyaw)
        if square:
            yaw = yaw + turn + float(rng.uniform(-START_YAW_JITTER, START_YAW_JITTER))
        yaw = wrap_angle(yaw)
        slack, ideal = best_origin(shape, container, centre, cyaw, yaw, ref)
        jitter = min(START_JITTER, max(slack, 0.0) / 1.5)  # as far as the margins allow
        x, y = ideal + rotation_matrix(cyaw) @ rng.uniform(-jitter, jitter, size=2)
        if np.abs(rotation_matrix(cyaw).T @ (np.array([x, y]) - centre)).max() > POSITION_TOLERANCE:
            continue
        if outline_clearance(container, centre, cyaw, shape, (x, y), yaw) < OUTLINE_MARGIN:
            continue
        if container in WALLS and max(finger_clearance(container, centre, cyaw, g[:2], g[2])
                                      for g in world_grasps(shape, (x, y), yaw)) < FINGER_ROOM_MIN[container]:
            continue
        return float(x), float(y), yaw
    raise RuntimeError(f"no start pose of a {shape} in a {container} leaves room to pick it")

