"""PickInOrderThenRestore-v1: VIMA-Bench's *visual reasoning* task on the Panda tabletop.

One dragged object starts inside its origin container; the prompt shows it and K target
containers (images only), which it must visit in the given order before it goes back to the
origin container. The containers are all of one shape, with distinct textures, on a 2-row grid
(VIMA: 2 x 3 = origin + 2 targets + 3 distractors).
"""

from __future__ import annotations

import functools
import math

import numpy as np
import torch
from mani_skill.utils.registration import register_env

from cotd_maniskill.assets.shapes import ALL_SHAPES, SHAPES
from cotd_maniskill.tabletop_env import ObjectSpec
from cotd_maniskill.workspace import ROBOT_BASE_XY, WORKSPACE
from tasks.base import AssetSpec, Episode, LongHorizonTask, as_bool, primitive_action, wrap_angle, yaw_error

# ------------------------------------------------------------------ public constants
#: "Object at a pose": the object's origin must lie within this distance (per axis, in the
#: container's frame) of a container's centre -- and inside the container's own
#: ``inner_half_extents`` -- to count as being *in* it.
POSITION_TOLERANCE = 0.03
#: Yaw tolerance of the L3 rotation demand, modulo the object's symmetry.
YAW_TOLERANCE = np.deg2rad(15.0)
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
    SIZE_NAME = "num_target_containers"
    SIZE_RANGE = (1, 8)
    PROMPT_TEMPLATE = prompt_template(DEFAULT_NUM_TARGETS)
    POSITION_TOLERANCE = POSITION_TOLERANCE
    YAW_TOLERANCE = YAW_TOLERANCE

    def __init__(self, *args, **kwargs):
        self._containers_cache: dict | None = None
        self._oracle_memory: dict = {}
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
        poses[oshape] = _sample_start(rng, oshape, cshape, poses[origin])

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
        self._oracle_memory = {}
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
        """The next primitive: pick the object and put it into the next target, or finally back
        into the origin container (turned by the L3 angle).

        Closed-loop: recomputed from the current state; a primitive that did not get the object
        there is retried with another grasp. The grasps are the shape's, with their copies
        under its rotational symmetry (`object_grasps`). A pick uses the grasp whose open fingers
        have room to the walls of the container the object lies in (`FINGER_ROOM_MIN`) and,
        among those, closes nearest the arm's natural top-down wrist line there (across the
        line from the robot base: the wrist then stays near its rest angle, and the arm does not
        drift into contorted configurations over many primitives). A placement into a target
        sets up the next pick: the object is turned (by at most 90 degrees, usually far less)
        so that a grasp closes along that natural line -- in a square-walled container along
        the diagonal nearest it, the only way the open fingers fit -- and that grasp's point is
        brought as near the centre as the outline's room to the walls allows. The last placement
        puts the object's origin at the centre of the origin container."""
        info = self._evaluate()
        if bool(info["success"][0]) or bool(info["fail"][0]):
            return None
        ex = self.episode.extra
        k = self.num_targets
        nxt = int(self.task_state["next_target"][0])
        final = nxt == k
        goal = ex["targets"][nxt] if not final else ex["origin"]

        # retry memory: the same phase after the env moved on (control steps, or the wrapper's
        # evaluation of a primitive refused before it moved) = the last primitive failed
        steps = (int(self.elapsed_steps[0]), self._evaluations)
        mem = self._oracle_memory
        if mem.get("steps") == steps and mem.get("phase") == nxt:
            return mem["action"]
        failed = mem.get("failed", []) + [mem["grasp"]] if mem.get("phase") == nxt else []

        name = self.dragged_name
        oshape = self.object_info[name].shape
        spec = ALL_SHAPES[oshape]
        cshape = ex["container_shape"]
        oxy, oyaw = self.xy(name), self.yaw(name)
        cc = self._containers()
        grasps = world_grasps(oshape, oxy, oyaw)

        # pick: enough room for the open fingers where it lies, then the most natural line;
        # a retry avoids the lines that failed (at about the same spot)
        src = self._container_under(oxy)
        enough = FINGER_ROOM_MIN.get(cshape, 0.0) + ROOM_TO_SPARE

        def key(i):
            gx, gy, ga = grasps[i]
            room = np.inf
            if src is not None and cshape in WALLS:
                room = finger_clearance(cshape, cc["xy"][src], cc["yaw"][src], (gx, gy), ga)
            tried = any(np.hypot(gx - fx, gy - fy) < 0.01 and _line_dist(ga, fa) < RETRY_LINE_SEPARATION
                        for fx, fy, fa in failed)
            return (tried, -round(min(room, enough), 4), round(_line_dist(ga, natural_line((gx, gy))), 3), i)

        pick = min(range(len(grasps)), key=key)

        gi = cc["names"].index(goal)
        gxy, gyaw = cc["xy"][gi], float(cc["yaw"][gi])
        if final and "angle_deg" in ex:
            want = self.episode.poses[name][2] + np.deg2rad(ex["angle_deg"])
            turn, ref = _smallest_turn(want - oyaw, spec.yaw_symmetry), None
        elif final:
            turn, ref = 0.0, None
        else:
            turn, ref = _setup_next_pick(oshape, cshape, oyaw, gxy, gyaw)
        yaw_f = oyaw + turn
        origin_at = gxy if ref is None else _place_origin(oshape, cshape, gxy, gyaw, yaw_f, ref)

        gx, gy, ga = grasps[pick]
        pick_xy = np.array([gx, gy])
        # mplib's screw planner returns an empty path (and the executor raises) for a move to
        # where the TCP already is -- as when the object is picked right where the last
        # primitive set it down with that grasp: then grasp 3 mm to the side, across the line
        tcp_xy = self._tcp_over(grasps[pick])
        if tcp_xy is not None:
            side = np.array([-math.sin(ga), math.cos(ga)])  # across the closing line
            off = float(side @ (pick_xy - tcp_xy))
            if abs(off) > 5e-4:
                side = side * np.sign(off)  # away from the TCP
            elif src is not None and side @ (cc["xy"][src] - pick_xy) < 0:
                side = -side  # else towards the centre
            pick_xy = pick_xy + DEGENERATE_SHIFT * side
        g_obj = _rot(oyaw).T @ (pick_xy - oxy)  # the grasped point, object frame
        place = origin_at + _rot(yaw_f) @ g_obj
        if np.linalg.norm(place - pick_xy) < DEGENERATE_MOVE and abs(turn) < DEGENERATE_TURN:
            # set down where it is picked (it lies in the goal, but does not count): the carry
            # would be a move to where the TCP is; set it down a little further on (towards
            # the centre, or along the container's x axis when it is there)
            d = place - pick_xy if np.linalg.norm(place - pick_xy) > 5e-4 else gxy - pick_xy
            d = d / np.linalg.norm(d) if np.linalg.norm(d) > 5e-4 else _rot(gyaw)[:, 0]
            place = pick_xy + DEGENERATE_SHIFT * d
        if cshape == "pallet":
            place = _onto_slat(gxy, gyaw, place)
        action = primitive_action(pick_xy, ga, place, wrap_angle(ga + turn))
        self._oracle_memory = {"steps": steps, "phase": nxt, "action": action, "failed": failed,
                               "grasp": (float(pick_xy[0]), float(pick_xy[1]), float(ga))}
        return action

    def _tcp_over(self, grasp) -> np.ndarray | None:
        """The TCP's xy if it is (about) at the transit pose above a grasp (x, y, closing yaw)."""
        m = self.agent.tcp.pose.to_transformation_matrix()[0].cpu().numpy()
        closing = math.atan2(m[1, 1], m[0, 1])  # the TCP's y axis (see primitives.top_down_pose)
        line = abs((grasp[2] - closing + np.pi / 2) % np.pi - np.pi / 2)  # closing lines: mod pi
        xy = m[:2, 3].astype(np.float64)
        near = np.linalg.norm(xy - np.asarray(grasp[:2])) < DEGENERATE_MOVE
        return xy if m[2, 3] > 0.08 and near and line < DEGENERATE_TURN else None

    def _container_under(self, xy) -> int | None:
        """Index of the container whose outline's inner region holds xy (any height)."""
        cc = self._containers()
        spec = ALL_SHAPES[self.episode.extra["container_shape"]]
        d = np.asarray(xy) - cc["xy"]
        lx = cc["cos"] * d[:, 0] + cc["sin"] * d[:, 1]
        ly = -cc["sin"] * d[:, 0] + cc["cos"] * d[:, 1]
        hx, hy = spec.footprint
        idx = np.flatnonzero((np.abs(lx) <= hx) & (np.abs(ly) <= hy))
        return int(idx[0]) if len(idx) else None


# ------------------------------------------------------------------ oracle geometry
#: Moves shorter than this (and turns smaller than that) count as "to where the TCP already
#: is" (mplib's screw planner can return an empty path for them: the executor then raises);
#: the oracle makes them this long instead.
DEGENERATE_MOVE = 0.005
DEGENERATE_TURN = np.deg2rad(2.0)
DEGENERATE_SHIFT = 0.003
#: A pick prefers grasps with this much room beyond FINGER_ROOM_MIN, then the natural line.
ROOM_TO_SPARE = 0.003
#: A retry does not use a closing line within this angle of one that failed at that spot.
RETRY_LINE_SEPARATION = np.deg2rad(20.0)
#: Inner walls of the walled containers, from `cotd_maniskill.assets.shapes`: "square" walls at
#: this half width, or "round" walls of this radius (the bowl's sloped wall at its floor).
WALLS = {"frame": ("square", 0.053), "container": ("square", 0.057),
         "pan": ("round", 0.050), "bowl": ("round", 0.047)}
#: The Panda's open finger pads (collision geometry): their outer faces lie this far from the
#: TCP along the closing axis, and they are this wide across it (half width).
FINGER_REACH = 0.0555
FINGER_PAD_HALF_WIDTH = 0.009
#: Least room (in the model of `finger_clearance`) the open fingers need to the walls for a
#: firm grasp, from grasps measured on the Panda (the model is good to ~3 mm): a frame's 2 cm
#: rim held them up (a grasp 17 mm too high) at -1.4 mm, not at +7.4 mm; a container box's
#: 3 cm walls at +1.3 mm (a heart a cm off-centre: 24 mm too high, missed), not at +1.5 mm
#: with a centred grasp nor from +5 mm on; in a bowl they ride up its sloped wall (a grasp
#: ~2.5 cm too high) from about -15 mm on (a grasp point 6-8 mm off-centre); in a pan they
#: always rest on its low wall (a grasp ~14 mm too high, which still holds) from -6 mm down to
#: -18 mm at least.
FINGER_ROOM_MIN = {"frame": 0.005, "container": 0.005, "bowl": -0.012, "pan": -0.018}
#: Room the oracle keeps between the object's outline and a container's walls (covers the
#: ~5 mm placement error of pick_place: an object set down on a wall rests tilted, not in).
OUTLINE_MARGIN = 0.006


def _rot(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s], [s, c]])


def _wall_room(container: str, local: np.ndarray) -> float:
    """Smallest distance of points (container frame) inside the walls (negative: beyond)."""
    kind, size = WALLS[container]
    if kind == "square":
        return float(size - np.abs(local).max())
    return float(size - np.linalg.norm(local, axis=-1).max())


def finger_clearance(container: str, cxy, cyaw: float, tcp_xy, closing: float) -> float:
    """Room between the open finger pads of a top-down grasp at tcp_xy (fingers closing along
    `closing`) and the walls of a container at (cxy, cyaw); negative: the pads hit the walls
    (they then rest on the wall top and grasp the object higher, or not at all)."""
    if container not in WALLS:
        return np.inf
    d, e = np.array([math.cos(closing), math.sin(closing)]), np.array([-math.sin(closing), math.cos(closing)])
    corners = [np.asarray(tcp_xy) + a * FINGER_REACH * d + b * FINGER_PAD_HALF_WIDTH * e
               for a in (-1, 1) for b in (-1, 1)]
    local = (np.asarray(corners) - np.asarray(cxy)) @ _rot(cyaw)
    return _wall_room(container, local)


_OUTLINES: dict[str, np.ndarray] = {}


def _outline(shape: str) -> np.ndarray:
    """xy vertices of a shape's parts (object frame)."""
    if shape not in _OUTLINES:
        _OUTLINES[shape] = np.unique(np.round(np.concatenate(ALL_SHAPES[shape].part_arrays())[:, :2], 6), axis=0)
    return _OUTLINES[shape]


def outline_clearance(container: str, cxy, cyaw: float, shape: str, oxy, oyaw: float) -> float:
    """Room between an object's outline at (oxy, oyaw) and the walls of a container."""
    if container not in WALLS:
        return np.inf
    world = _outline(shape) @ _rot(oyaw).T + np.asarray(oxy)
    return _wall_room(container, (world - np.asarray(cxy)) @ _rot(cyaw))


def natural_line(xy) -> float:
    """The closing line (yaw, mod pi) of the Panda's fingers reaching top-down to xy with the
    wrist at its rest angle: across the line from the robot base."""
    return float(np.pi / 2 + math.atan2(xy[1] - ROBOT_BASE_XY[1], xy[0] - ROBOT_BASE_XY[0]))


def _line_dist(a: float, b: float) -> float:
    """Angle between two closing lines (yaws mod pi)."""
    return abs((a - b + np.pi / 2) % np.pi - np.pi / 2)


def _line_turn(target: float, line: float) -> float:
    """The turn in (-pi/2, pi/2] that brings closing line `line` onto line `target`."""
    return float(-((line - target + np.pi / 2) % np.pi - np.pi / 2))


@functools.lru_cache(maxsize=None)
def object_grasps(shape: str) -> tuple[tuple[float, float, float], ...]:
    """The shape's grasps (object frame: x, y, closing angle), plus the copies of those at its
    centre turned by its rotational symmetry (every 30 deg for a triangle or hexagon, 18 deg
    for a pentagon, star or flower, 15 deg for a ring or disk); one per closing line."""
    spec = ALL_SHAPES[shape]
    centre = _outline(shape).mean(axis=0)
    sym = spec.yaw_symmetry
    steps = [2 * np.pi * k / sym for k in range(1, sym)] if sym >= 2 else \
        ([np.pi * k / 12 for k in range(1, 12)] if sym == 0 else [])
    out: list[tuple[float, float, float]] = []

    def add(g):
        if not any(np.hypot(g[0] - h[0], g[1] - h[1]) < 1e-4 and _line_dist(g[2], h[2]) < 1e-3 for h in out):
            out.append((float(g[0]), float(g[1]), float(wrap_angle(g[2]))))

    for gx, gy, ga in spec.grasps:
        add((gx, gy, ga))
    for gx, gy, ga in spec.grasps:
        if np.hypot(gx - centre[0], gy - centre[1]) < 1e-3:
            for step in steps:
                add((gx, gy, ga + step))
    return tuple(out)


def world_grasps(shape: str, oxy, oyaw: float) -> list[tuple[float, float, float]]:
    """`object_grasps` for an object at (oxy, oyaw): world (x, y, closing yaw)."""
    r = _rot(oyaw)
    return [(*(np.asarray(oxy, dtype=float) + r @ (gx, gy)), float(wrap_angle(ga + oyaw)))
            for gx, gy, ga in object_grasps(shape)]


def _setup_next_pick(shape: str, container: str, yaw: float, cxy, cyaw: float) -> tuple[float, int]:
    """The turn to give the object (at `yaw`) as it goes into a container at (cxy, cyaw), and
    the grasp (index into `object_grasps`) the next pick is to use: one the oracle can set up
    there (`_feasible_refs`), turned so that it closes along the natural line at the container
    (in a square-walled one: along the diagonal nearest that line); nearest the centre first
    in a round-walled container, else the least turn first."""
    grasps = object_grasps(shape)
    kind = WALLS.get(container, ("",))[0]
    target = natural_line(cxy)
    if kind == "square":
        diagonals = (cyaw + np.pi / 4, cyaw + 3 * np.pi / 4)
        target = min(diagonals, key=lambda d: _line_dist(d, target))
    best = None
    for i in _feasible_refs(shape, container) or range(len(grasps)):
        gx, gy, ga = grasps[i]
        turn = _line_turn(target, yaw + ga)
        near = round(float(np.hypot(gx, gy)), 3)
        key = (near, round(abs(turn), 4), i) if kind == "round" else (round(abs(turn), 4), near, i)
        if best is None or key < best[0]:
            best = (key, turn, i)
    return best[1], best[2]


def _place_origin(shape: str, container: str, cxy, cyaw: float, yaw: float, ref: int) -> np.ndarray:
    """Where to put the object's origin (at `yaw`) in a container so that the next pick, with
    grasp `ref`, finds room: on the line from "origin at the centre" to "grasp point at the
    centre", the point with the most slack to both OUTLINE_MARGIN (outline to walls) and
    FINGER_ROOM_MIN (open fingers to walls), within the position tolerance."""
    return _best_origin(shape, container, cxy, cyaw, yaw, ref)[1]


def _best_origin(shape: str, container: str, cxy, cyaw: float, yaw: float, ref: int):
    """(slack, origin) of `_place_origin`; slack < 0: no point meets both margins."""
    cxy = np.asarray(cxy, dtype=float)
    if container not in WALLS:
        return np.inf, cxy
    gx, gy, ga = object_grasps(shape)[ref]
    g = _rot(yaw) @ np.array([gx, gy])
    closing = yaw + ga
    cap = min(POSITION_TOLERANCE, *ALL_SHAPES[container].inner_half_extents) - 0.004
    best = None
    for lam in np.linspace(1.0, 0.0, 21):
        origin = cxy - lam * g
        if np.abs((origin - cxy) @ _rot(cyaw)).max() > cap:
            continue
        oc = outline_clearance(container, cxy, cyaw, shape, origin, yaw)
        fc = finger_clearance(container, cxy, cyaw, origin + g, closing)
        slack = min(oc - OUTLINE_MARGIN, fc - FINGER_ROOM_MIN[container])
        if best is None or slack > best[0] + 1e-9:
            best = (slack, origin)
    return best


@functools.lru_cache(maxsize=None)
def _feasible_refs(shape: str, container: str) -> tuple[int, ...]:
    """The grasps (indices into `object_grasps`) the oracle can set up in a container: some
    spot meets both OUTLINE_MARGIN and FINGER_ROOM_MIN (`_place_origin`) with the grasp closing
    along a diagonal of a square-walled container, at any yaw in a round-walled one (by their
    symmetry one case each). All of them in a container without walls."""
    grasps = object_grasps(shape)
    if container not in WALLS:
        return tuple(range(len(grasps)))
    line = np.pi / 4 if WALLS[container][0] == "square" else 0.0
    return tuple(i for i, (_, _, ga) in enumerate(grasps)
                 if _best_origin(shape, container, (0.0, 0.0), 0.0, line - ga, i)[0] >= 0)


def pair_feasible(shape: str, container: str) -> bool:
    """Whether the oracle can set `shape` down in `container` where the next pick finds room
    (`_feasible_refs`). Not so for the L-shaped block in a bowl or a frame: its grasps lie
    1.8 cm off its centre."""
    return bool(_feasible_refs(shape, container))


def _onto_slat(cxy, cyaw: float, xy: np.ndarray) -> np.ndarray:
    """pick_place sets the object down at the height a raycast finds at the place point:
    move a point that falls into a 5 mm gap between the pallet's slats onto the nearest slat
    (the object moves with it, by at most 4.5 mm)."""
    local = _rot(cyaw).T @ (np.asarray(xy) - np.asarray(cxy))
    # slats run along y, at x in -0.065 + k * 0.027 + [0, 0.022], k = 0..4 (pallet frame)
    sw, pitch, o, margin = 0.022, 0.027, 0.065, 0.002
    x = float(local[0])
    kk = int(np.clip(np.floor((x + o) / pitch), 0, 4))
    x0 = -o + kk * pitch
    if x > x0 + sw - margin:  # past slat kk's far edge: onto it or onto the next one
        nearer_next = kk < 4 and (x0 + pitch + margin - x) < (x - (x0 + sw - margin))
        x = x0 + pitch + margin if nearer_next else x0 + sw - margin
    elif x < x0 + margin:
        x = x0 + margin
    local = np.array([x, local[1]])
    return np.asarray(cxy) + _rot(cyaw) @ local


def _sample_start(rng, shape: str, container: str, cpose) -> tuple[float, float, float]:
    """The object's start in its origin container: as the oracle would place it there (see
    `_setup_next_pick` / `_place_origin`: in a square-walled container turned so a grasp closes
    along the diagonal, within START_YAW_JITTER; elsewhere at a uniformly random yaw), moved by
    up to START_JITTER; resampled until the outline clears the walls and, in a square-walled
    container, the open fingers of a grasp have room (along the sides of a frame or box they
    do not fit)."""
    cx, cy, cyaw = cpose
    square = WALLS.get(container, ("",))[0] == "square"
    centre = np.array([cx, cy])
    for _ in range(1000):
        yaw = float(rng.uniform(-np.pi, np.pi))
        turn, ref = _setup_next_pick(shape, container, yaw, centre, cyaw)
        if square:
            yaw = yaw + turn + float(rng.uniform(-START_YAW_JITTER, START_YAW_JITTER))
        yaw = wrap_angle(yaw)
        slack, ideal = _best_origin(shape, container, centre, cyaw, yaw, ref)
        jitter = min(START_JITTER, max(slack, 0.0) / 1.5)  # as far as the margins allow
        x, y = ideal + _rot(cyaw) @ rng.uniform(-jitter, jitter, size=2)
        if np.abs(_rot(cyaw).T @ (np.array([x, y]) - centre)).max() > POSITION_TOLERANCE:
            continue
        if outline_clearance(container, centre, cyaw, shape, (x, y), yaw) < OUTLINE_MARGIN:
            continue
        if container in WALLS and max(finger_clearance(container, centre, cyaw, g[:2], g[2])
                                      for g in world_grasps(shape, (x, y), yaw)) < FINGER_ROOM_MIN[container]:
            continue
        return float(x), float(y), yaw
    raise RuntimeError(f"no start pose of a {shape} in a {container} leaves room to pick it")


def _smallest_turn(turn: float, symmetry: int) -> float:
    """The turn equivalent to `turn` under the shape's n-fold symmetry with the least |angle|."""
    turn = wrap_angle(turn)
    if symmetry <= 1:
        return turn
    period = 2 * np.pi / symmetry
    return float((turn + period / 2) % period - period / 2)
