"""Motion-planned primitive actions (VIMA's action space) on the tabletop world.

`pick_place(pose0, pose1)` (Panda gripper): grasp whatever lies at pose0 top-down with the
fingers closing along yaw0, carry it at transit height, set it down at pose1 so that it turns
by yaw1 - yaw0. `push(start, end)` (Panda with a spatula, or a stick): lower the tool at the
start point and sweep its tip in a straight line to the end point, blade across the stroke.

Both are planned with mplib (screw motions; a checked joint-space line as fall-back) and executed in
`pd_joint_pos` one control step at a time through the wrapped env, so recording wrappers see
every low-level action. `PrimitiveActionWrapper` makes one `env.step` one primitive.
"""

from __future__ import annotations

import enum
import logging
from dataclasses import asdict, dataclass, field

import gymnasium as gym
import mplib
import numpy as np
import sapien
import torch
from gymnasium import spaces
from threadpoolctl import threadpool_limits
from transforms3d.quaternions import mat2quat

from cotd_maniskill.assets.shapes import ALL_SHAPES
from cotd_maniskill.spatula import BLADE_SIZE
from cotd_maniskill.tabletop_env import REST_QPOS
from cotd_maniskill.workspace import TRANSIT_HEIGHT

# mplib inverts 4x4 matrices through numpy at every plan: with multi-threaded OpenBLAS each
# inversion wakes its threads, ~3 ms instead of 7 us on a busy 2-core machine (0.3 s per
# episode). Only numpy's BLAS is limited (torch's OpenMP threads are left alone).
threadpool_limits(1, user_api="blas")

GRIPPER_OPEN = 1.0
GRIPPER_CLOSED = -1.0
PICK_DEPTH = 0.015  # TCP this far below an object's top when grasping (mid-height of a 3 cm object)
PLACE_CLEARANCE = 0.006  # release an object this far above its support
PUSH_HEIGHT = 0.005  # tool tip height while pushing
PUSH_SLOWDOWN = 3  # the stroke runs this many times slower than free motion
GRASP_YAW_OFFSETS = (0.0, np.pi / 2, np.pi / 4, -np.pi / 4)
TRANSIT_FLOOR = 0.09  # moves between transit poses may leave the straight line but stay above this
VIA_RISE = 0.12  # a transit with no direct plan rises this much above its higher end first


class Failure(str, enum.Enum):
    """Why a primitive was not executed (or did not do its job)."""

    OUT_OF_WORKSPACE = "out_of_workspace"
    UNREACHABLE = "unreachable"
    PLANNING_FAILED = "planning_failed"
    GRASP_MISSED = "grasp_missed"
    WRONG_END_EFFECTOR = "wrong_end_effector"


@dataclass
class PrimitiveResult:
    executed: bool
    failure: Failure | None = None
    detail: str = ""
    control_steps: int = 0
    grasp_attempts: int = 0
    picked: str | None = None
    extra: dict = field(default_factory=dict)

    def as_info(self) -> dict:
        d = asdict(self)
        d["failure"] = None if self.failure is None else self.failure.value
        return d


class PrimitiveFailed(Exception):
    def __init__(self, failure: Failure, detail: str, **fields):
        super().__init__(detail)
        self.failure = failure
        self.detail = detail
        self.fields = fields  # more PrimitiveResult fields (grasp_attempts, picked)


def top_down_pose(xyz, yaw: float) -> np.ndarray:
    """[x, y, z, qw, qx, qy, qz] of a TCP pointing straight down whose fingers close along yaw."""
    closing = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    approaching = np.array([0.0, 0.0, -1.0])
    ortho = np.cross(closing, approaching)
    rot = np.stack([ortho, closing, approaching], axis=1)
    return np.concatenate([np.asarray(xyz, dtype=np.float64), mat2quat(rot)])


def wrap_angle(a: float) -> float:
    return float((a + np.pi) % (2 * np.pi) - np.pi)


class MotionPlanner:
    """mplib over the env's robot; plans for the 7 arm joints, in the world frame.

    Deterministic: IK starts from fixed seeds (no random restarts) and the fall-backs to a
    screw motion are chained IK or a joint-space line checked by forward kinematics (no RRT),
    so the same scene always gives the same trajectory."""

    def __init__(self, base_env):
        agent = base_env.agent
        robot = agent.robot
        self.base_env = base_env
        self.robot = robot
        self.planner = mplib.Planner(
            urdf=agent.urdf_path,
            srdf=agent.urdf_path.replace(".urdf", ".srdf"),
            user_link_names=[link.get_name() for link in robot.get_links()],
            user_joint_names=[j.get_name() for j in robot.get_active_joints()],
            move_group="panda_hand_tcp",
        )
        base = robot.pose.sp
        self.planner.set_base_pose(np.concatenate([base.p, base.q]))
        self.arm_idx = np.asarray(self.planner.move_group_joint_indices)
        self.n_arm = len(self.arm_idx)
        self.ee_index = self.planner.link_name_2_idx[self.planner.move_group]
        self.limits = np.asarray(self.planner.joint_limits)[: self.n_arm]
        rest = np.asarray(REST_QPOS[base_env.robot_uids], dtype=np.float64)
        # Fixed IK seeds: the rest pose and the rest pose with the wrist turned either way.
        self.ik_seeds = [rest]
        for turn in (np.pi / 2, -np.pi / 2):
            seed = rest.copy()
            seed[6] = np.clip(seed[6] + turn, *self.limits[6])
            self.ik_seeds.append(seed)

    def qpos(self) -> np.ndarray:
        return self.robot.get_qpos()[0].cpu().numpy().astype(np.float64)

    def ik(self, pose: np.ndarray, start_qpos: np.ndarray | None = None) -> np.ndarray | None:
        """A full joint vector reaching `pose` (world frame), the one closest to the start."""
        start = self.qpos() if start_qpos is None else start_qpos
        goal = self.planner.transform_goal_to_wrt_base(pose)
        solutions = []
        for seed in [start, *self.ik_seeds]:
            status, results = self.planner.IK(goal, seed.copy(), n_init_qpos=1)
            if status == "Success":
                solutions.extend(results)
            if solutions and seed is start:
                break  # the start's own branch: no wrist flip
        if not solutions:
            return None
        return min(solutions, key=lambda q: np.linalg.norm(q[self.arm_idx] - start[self.arm_idx]))

    def joint_margin(self, q: np.ndarray) -> float:
        """Smallest distance (rad) of an arm joint to its limit."""
        arm = q[self.arm_idx]
        return float(np.min(np.minimum(arm - self.limits[:, 0], self.limits[:, 1] - arm)))

    def tcp_position(self, q: np.ndarray) -> np.ndarray:
        """TCP position in the robot base frame (forward kinematics)."""
        self.planner.pinocchio_model.compute_forward_kinematics(q)
        return np.asarray(self.planner.pinocchio_model.get_link_pose(self.ee_index))[:3]

    def plan(self, pose: np.ndarray, slowdown: int = 1, min_height: float | None = None,
             start_qpos: np.ndarray | None = None):
        """Joint positions, one per control step, that take the TCP to `pose` from the arm's
        pose now (or `start_qpos`); None if no plan.

        A screw motion (straight line in SE(3)) first; else the same straight line through
        chained IK solutions, or, if `min_height` is given (moves between transit poses), a
        straight line in joint space along which the TCP stays above that height."""
        start = self.qpos() if start_qpos is None else np.asarray(start_qpos, dtype=np.float64)
        dt = self.base_env.control_timestep / slowdown
        try:
            result = self.plan_screw(pose, start, dt)
        except RuntimeError as err:  # mplib's time parameterisation of a (near) zero-length screw
            if "parameterize" not in str(err):
                raise
            result = {"status": str(err)}
        if result["status"] == "Success" and len(result["position"]):
            return self._land(result["position"], pose, start, dt)
        path = self._joint_line(start, pose, min_height) if min_height is not None else self._ik_line(start, pose)
        if path is None:
            return None
        timed = self.planner.TOPP(path, step=dt)[1]
        # a move to where the TCP already is has an empty time parameterisation: stay put
        return timed if len(timed) else start[self.arm_idx][None]

    def plan_screw(self, pose: np.ndarray, start: np.ndarray, dt: float) -> dict:
        """mplib's screw motion plan (world frame), without the console handler mplib 0.1.1 adds
        to toppra's logger at every successful plan (`toppra.setup_logging`): thousands over a
        run, each toppra message then printed once per handler."""
        logger = logging.getLogger("toppra")
        handlers = list(logger.handlers)
        try:
            return self.planner.plan_screw(pose, start, time_step=dt, wrt_world=True)
        finally:
            logger.handlers[:] = handlers

    def _land(self, path: np.ndarray, pose: np.ndarray, start: np.ndarray, dt: float,
              max_gap: float = 0.3, speed: float = 1.0) -> np.ndarray:
        """mplib 0.1.1's plan_screw integrates the screw open-loop in 0.1 rad Euler steps and
        stops up to a few cm from the goal: finish with a short joint line to the IK solution
        of the goal nearest the path's end (at `speed` rad/s), if there is one within `max_gap`."""
        end = start.copy()
        end[self.arm_idx] = path[-1]
        goal = self.ik(pose, end)
        if goal is None:
            return path
        gap = goal[self.arm_idx] - path[-1]
        worst = float(np.max(np.abs(gap)))
        if worst > max_gap:
            return path
        n = int(np.ceil(worst / (speed * dt)))
        if n == 0:
            return path
        return np.vstack([path, path[-1] + np.outer(np.arange(1, n + 1) / n, gap)])

    def _joint_line(self, start: np.ndarray, pose: np.ndarray, min_height: float):
        """A straight line in joint space to an IK solution, if the TCP stays above min_height."""
        goal = self.ik(pose, start)
        if goal is None:
            return None
        q0, q1 = start[self.arm_idx], goal[self.arm_idx]
        path = np.linspace(q0, q1, max(2, int(np.ceil(np.max(np.abs(q1 - q0)) / 0.02)) + 1))
        full = start.copy()
        for q in path:
            full[self.arm_idx] = q
            if self.tcp_position(full)[2] < min_height:
                return None
        return path

    def _ik_line(self, start: np.ndarray, pose: np.ndarray, step: float = 0.01):
        """The TCP's straight line to `pose` as IK solutions chained every `step` metres
        (orientation is kept if it does not change, slerped otherwise)."""
        self.planner.pinocchio_model.compute_forward_kinematics(start)
        here = np.asarray(self.planner.pinocchio_model.get_link_pose(self.ee_index))
        goal = self.planner.transform_goal_to_wrt_base(pose)
        n = max(1, int(np.ceil(np.linalg.norm(goal[:3] - here[:3]) / step)))
        q = start.copy()
        path = [start[self.arm_idx]]
        base_pose = self.planner.robot.get_base_pose()
        for k in range(1, n + 1):
            t = k / n
            quat = _slerp(here[3:], goal[3:], t)
            target = np.concatenate([(1 - t) * here[:3] + t * goal[:3], quat])
            # back to the world frame for ik(), which expects world poses
            world = _base_to_world(target, base_pose)
            q_next = self.ik(world, q)
            if q_next is None or np.max(np.abs(q_next[self.arm_idx] - q[self.arm_idx])) > 0.3:
                return None
            q = q_next
            path.append(q[self.arm_idx])
        return np.asarray(path)


def _slerp(q0: np.ndarray, q1: np.ndarray, t: float) -> np.ndarray:
    q0, q1 = q0 / np.linalg.norm(q0), q1 / np.linalg.norm(q1)
    dot = float(np.dot(q0, q1))
    if dot < 0:
        q1, dot = -q1, -dot
    if dot > 0.9995:
        q = q0 + t * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = np.arccos(dot)
    return (np.sin((1 - t) * theta) * q0 + np.sin(t * theta) * q1) / np.sin(theta)


def _base_to_world(pose_in_base: np.ndarray, base_pose: np.ndarray) -> np.ndarray:
    base = sapien.Pose(p=base_pose[:3], q=base_pose[3:])
    world = base * sapien.Pose(p=pose_in_base[:3], q=pose_in_base[3:])
    return np.concatenate([world.p, world.q])


class PrimitiveExecutor:
    """Runs primitives on a (possibly wrapped) tabletop env, one control step at a time."""

    def __init__(self, env: gym.Env):
        self.env = env
        self.base_env = env.unwrapped
        self.robot = self.base_env.agent.robot
        if self.base_env.control_mode != "pd_joint_pos":
            raise ValueError(
                f"primitives need control_mode='pd_joint_pos', the env has {self.base_env.control_mode!r}"
            )
        self.has_gripper = self.base_env.robot_uids == "panda"
        self.motion = MotionPlanner(self.base_env)
        self._robot_entities = {link._objs[0].entity for link in self.base_env.agent.robot.links}
        self.gripper = GRIPPER_OPEN
        self.steps = 0
        self.last_step = None

    # ------------------------------------------------------------------ low level
    def _step(self, arm_qpos: np.ndarray):
        action = np.asarray(arm_qpos[: self.motion.n_arm], dtype=np.float32)
        if self.has_gripper:
            action = np.append(action, np.float32(self.gripper))
        self.last_step = self.env.step(action)
        self.steps += 1

    def _follow(self, path: np.ndarray, settle: int = 2):
        for q in path:
            self._step(q)
        for _ in range(settle):
            self._step(path[-1])

    def _hold(self, n: int):
        q = self.motion.qpos()
        for _ in range(n):
            self._step(q)

    def _move(self, pose: np.ndarray, what: str, transit: bool = False, slowdown: int = 1):
        """Move the TCP to `pose`: in a straight line, or anyhow above TRANSIT_FLOOR if `transit`
        (by way of a higher pose where the direct move has no plan)."""
        path = self.motion.plan(pose, slowdown=slowdown, min_height=TRANSIT_FLOOR if transit else None)
        if path is None and transit:
            return self._move_by_way_of_above(pose, what)
        if path is None:
            raise PrimitiveFailed(Failure.PLANNING_FAILED, f"no motion plan to {what}")
        self._follow(path)

    def _move_by_way_of_above(self, pose: np.ndarray, what: str):
        """A transit whose screw and joint line both fail (a wrist turning far, a joint line
        dipping below the floor): straight up `VIA_RISE`, across at that height, then down."""
        here = self.base_env.agent.tcp.pose.raw_pose[0].cpu().numpy().astype(np.float64)
        high = max(float(here[2]), float(pose[2])) + VIA_RISE
        for via in (np.concatenate([here[:2], [high], here[3:]]), np.concatenate([pose[:2], [high], pose[3:]]), pose):
            path = self.motion.plan(via, min_height=TRANSIT_FLOOR)
            if path is None:
                raise PrimitiveFailed(Failure.PLANNING_FAILED, f"no motion plan to {what}, nor by way of z {high:.2f} m")
            self._follow(path)

    def _set_gripper(self, value: float, steps: int = 6):
        self.gripper = value
        self._hold(steps)

    # ------------------------------------------------------------------ scene queries
    def _raycast_down(self, xy, skip: set, from_z: float | None = None):
        """First hit straight down at xy that is neither a skipped entity nor the robot:
        (z, entity) or (0, None).

        The ray starts 1 cm above the highest scene object unless `from_z` is given. The robot's
        links are skipped; until physics steps after a reset, PhysX still sees them where they
        were before it, and a ray that starts inside a shape hits it at distance 0."""
        px = self.base_env.scene.px
        if from_z is None:
            tops = [_world_aabb(a)[1][2] for a in self.base_env.scene_objects]
            # fixtures that are not scene objects (a desk's shelf) say how high they reach
            from_z = max(tops + [getattr(self.base_env, "fixture_top", 0.0)], default=0.0) + 0.01
        origin = np.array([xy[0], xy[1], from_z], dtype=np.float32)
        down = np.array([0, 0, -1], dtype=np.float32)
        for _ in range(400):
            hit = px.raycast(origin, down, float(origin[2]) + 1.0)
            if hit is None:
                return 0.0, None
            entity = hit.component.entity
            if entity in skip or entity in self._robot_entities:
                step = 1e-4 if hit.distance > 1e-6 else 5e-4  # from inside a shape: step through it
                origin = np.array([xy[0], xy[1], min(hit.position[2], origin[2]) - step], dtype=np.float32)
                continue
            return float(hit.position[2]), entity
        return 0.0, None

    def _object_at(self, xy):
        """The topmost movable object under xy: (actor, top z, bottom z) or None."""
        best = None
        for actor in self.base_env.scene_objects:
            if actor.px_body_type != "dynamic":
                continue
            lo, hi = _world_aabb(actor)
            if lo[0] <= xy[0] <= hi[0] and lo[1] <= xy[1] <= hi[1]:
                d = np.linalg.norm(actor.pose.p[0, :2].cpu().numpy() - np.asarray(xy))
                key = (round(hi[2], 3), -d)
                if best is None or key > best[0]:
                    best = (key, actor, hi[2], lo[2])
        return None if best is None else best[1:]

    def _check_in_workspace(self, *xys):
        ws = self.base_env.workspace
        for xy in xys:
            if not ws.contains(xy):
                raise PrimitiveFailed(
                    Failure.OUT_OF_WORKSPACE,
                    f"position {np.round(xy, 3).tolist()} is outside the workspace "
                    f"x [{ws.x_min}, {ws.x_max}], y [{ws.y_min}, {ws.y_max}]",
                )

    def _chain_margin(self, waypoints: list[tuple]) -> float | None:
        """Chain IK through (xyz, yaw) waypoints from the current arm pose; the smallest joint
        margin on the way (a screw motion between them must not run into a limit), or None
        if a waypoint has no IK solution."""
        q = self.motion.qpos()
        margin = np.inf
        for xyz, yaw in waypoints:
            q = self.motion.ik(top_down_pose(xyz, yaw), q)
            if q is None:
                return None
            margin = min(margin, self.motion.joint_margin(q))
        return margin

    def _best_yaws(self, candidates: list[tuple], waypoints_for) -> tuple | None:
        """The candidate whose waypoints chain with the most room to the joint limits."""
        scored = [(self._chain_margin(waypoints_for(*c)), c) for c in candidates]
        scored = [(m, c) for m, c in scored if m is not None]
        return max(scored, key=lambda mc: mc[0])[1] if scored else None

    # ------------------------------------------------------------------ primitives
    def run(self, fn, *args) -> PrimitiveResult:
        start = self.steps
        try:
            result = fn(*args)
        except PrimitiveFailed as err:
            result = PrimitiveResult(executed=False, failure=err.failure, detail=err.detail, **err.fields)
        result.control_steps = self.steps - start
        return result

    def pick_place(self, xy0, yaw0: float, xy1, yaw1: float) -> PrimitiveResult:
        return self.run(self._pick_place, np.asarray(xy0, float), float(yaw0), np.asarray(xy1, float), float(yaw1))

    def push(self, xy0, xy1) -> PrimitiveResult:
        """Sweep the tool tip from xy0 to xy1; the blade always faces along the stroke."""
        return self.run(self._push, np.asarray(xy0, float), np.asarray(xy1, float))

    def _pick_place(self, xy0, yaw0, xy1, yaw1) -> PrimitiveResult:
        if not self.has_gripper:
            raise PrimitiveFailed(Failure.WRONG_END_EFFECTOR, "pick_place needs robot_uids='panda'")
        self._check_in_workspace(xy0, xy1)
        found = self._object_at(xy0)
        if found is None:
            raise PrimitiveFailed(Failure.GRASP_MISSED, f"nothing to pick at {np.round(xy0, 3).tolist()}")
        actor, top, bottom = found
        grasp_z = max(top - PICK_DEPTH, bottom + 0.004)
        support_z, _ = self._raycast_down(xy1, skip=set(actor._objs))
        place_z = support_z + PLACE_CLEARANCE + (grasp_z - bottom)
        transit_z = max(TRANSIT_HEIGHT, top + 0.06, place_z + 0.06)

        symmetric_pi = _looks_same_turned_by_pi(self.base_env, actor)
        delta = yaw1 - yaw0
        mesh = actor.get_first_collision_mesh(to_world_frame=True)

        def tcp_xys(yaw_pick, yaw_place):
            # Closing fingers centre the object between them: put the TCP where they will meet
            # it, and carry that offset (fixed in the gripper frame) to the place pose.
            shift = _finger_center_shift(mesh, xy0, yaw_pick, grasp_z)
            return xy0 + shift * _axis(yaw_pick), xy1 + shift * _axis(yaw_place)

        def waypoints(yaw_pick, yaw_place):
            p0, p1 = tcp_xys(yaw_pick, yaw_place)
            return [((*p0, transit_z), yaw_pick), ((*p0, grasp_z), yaw_pick), ((*p0, transit_z), yaw_pick),
                    ((*p1, transit_z), yaw_place), ((*p1, place_z), yaw_place)]

        attempts, reasons, unplanned = 0, [], False
        for offset in GRASP_YAW_OFFSETS:
            candidates = grasp_yaw_candidates(yaw0 + offset, delta, symmetric_pi)
            chosen = self._best_yaws(candidates, waypoints)
            if chosen is None:
                reasons.append(f"yaw offset {offset:+.2f}: no IK solution")
                continue
            yaw_pick, yaw_place = chosen
            tcp0, tcp1 = tcp_xys(yaw_pick, yaw_place)
            self._set_gripper(GRIPPER_OPEN, steps=0)
            try:  # no way down at this yaw: the next one may have one (nothing is held yet)
                self._move(top_down_pose((*tcp0, transit_z), yaw_pick), "above the pick pose", transit=True)
                self._move(top_down_pose((*tcp0, grasp_z), yaw_pick), "the grasp pose")
            except PrimitiveFailed as err:
                reasons.append(f"yaw offset {offset:+.2f}: {err.detail}")
                unplanned = True
                continue
            attempts += 1
            self._set_gripper(GRIPPER_CLOSED)
            z_before = float(actor.pose.p[0, 2])
            self._move(top_down_pose((*tcp0, transit_z), yaw_pick), "lift")
            lifted = float(actor.pose.p[0, 2]) - z_before > 0.5 * (transit_z - grasp_z)
            if not (lifted and bool(self.base_env.agent.is_grasping(actor)[0])):
                reasons.append(f"yaw offset {offset:+.2f}: grasp missed")
                self._set_gripper(GRIPPER_OPEN)
                continue
            # the place yaws this grasp allows (the chosen one first; by pi more for objects that
            # look the same turned by pi), until one has a motion plan
            place_yaws = [yaw_place] + [c[1] for c in candidates if c[0] == yaw_pick and c[1] != yaw_place]
            for k, yaw_place in enumerate(place_yaws):
                tcp1 = tcp_xys(yaw_pick, yaw_place)[1]
                try:
                    self._move(top_down_pose((*tcp1, transit_z), yaw_place), "above the place pose", transit=True)
                    self._move(top_down_pose((*tcp1, place_z), yaw_place), "the place pose")
                    break
                except PrimitiveFailed as err:
                    if k + 1 < len(place_yaws):
                        continue
                    self._put_back(tcp0, grasp_z, transit_z, yaw_pick)
                    err.fields.update(grasp_attempts=attempts, picked=actor.name)
                    raise
            self._set_gripper(GRIPPER_OPEN)
            self._move(top_down_pose((*tcp1, transit_z), yaw_place), "retreat")
            return PrimitiveResult(executed=True, grasp_attempts=attempts, picked=actor.name,
                                   extra={"yaw_pick": yaw_pick, "yaw_place": yaw_place})
        if unplanned and not attempts:  # no yaw had a way down to the grasp
            raise PrimitiveFailed(Failure.PLANNING_FAILED, "; ".join(reasons), grasp_attempts=0)
        failure = Failure.GRASP_MISSED if attempts else Failure.UNREACHABLE
        raise PrimitiveFailed(failure, "; ".join(reasons), grasp_attempts=attempts)

    def operate(self, handle, xy1) -> PrimitiveResult:
        """Move an articulated part (a `Handle` the env reports at pose0, see `handle_at`):
        "slide" grasps its knob and carries it along its joint axis towards xy1 (projected on
        the axis, clipped to the travel); "press" pushes it straight down with closed fingers."""
        fn = {"slide": self._slide, "press": self._press}.get(handle.kind)
        if fn is None:
            raise ValueError(f"unknown handle kind {handle.kind!r}; valid: slide, press")
        return self.run(fn, handle, np.asarray(xy1, float))

    def _handle_yaw(self, handle, turns, waypoints, what: str) -> float:
        """The gripper yaw for a part: its closing yaw turned by one of `turns`, the one whose
        waypoints chain with the most room to the joint limits."""
        if not self.has_gripper:
            raise PrimitiveFailed(Failure.WRONG_END_EFFECTOR, f"moving the {handle.joint} needs robot_uids='panda'")
        chosen = self._best_yaws([(wrap_angle(handle.closing_yaw + t),) for t in turns], waypoints)
        if chosen is None:
            raise PrimitiveFailed(Failure.UNREACHABLE, f"no IK solution {what}")
        return chosen[0]

    def _slide(self, handle, xy1) -> PrimitiveResult:
        dq = float(np.clip(np.dot(xy1 - handle.xy, handle.axis), -handle.q, handle.travel - handle.q))
        start, end, z = handle.xy, handle.xy + dq * handle.axis, handle.grasp_z
        transit_z = max(TRANSIT_HEIGHT, z + 0.06)

        def stroke_planned(turn: float) -> bool:
            # the stroke from the knob, planned ahead from IK solutions (the arm may reach the
            # knob in another configuration: the held knob's stroke is planned again below)
            a, q = wrap_angle(handle.closing_yaw + turn), self.motion.qpos()
            for xyz in ((*start, transit_z), (*start, z)):
                q = self.motion.ik(top_down_pose(xyz, a), q)
                if q is None:
                    return False
            return self.motion.plan(top_down_pose((*end, z), a), slowdown=PUSH_SLOWDOWN, start_qpos=q) is not None

        turns = [t for t in (0.0, np.pi) if stroke_planned(t)] or [0.0, np.pi]
        first = self._handle_yaw(handle, turns, lambda a: [((*start, transit_z), a), ((*start, z), a),
                                                           ((*end, z), a), ((*end, transit_z), a)],
                                 f"along the {handle.joint}'s stroke")
        other = wrap_angle(first + np.pi)
        for yaw in (first, other):
            self._set_gripper(GRIPPER_OPEN, steps=0)
            self._move(top_down_pose((*start, transit_z), yaw), f"above the {handle.joint}'s knob", transit=True)
            self._move(top_down_pose((*start, z), yaw), f"the {handle.joint}'s knob")
            self._set_gripper(GRIPPER_CLOSED)
            try:
                self._move(top_down_pose((*end, z), yaw), f"the {handle.joint}'s stroke", slowdown=PUSH_SLOWDOWN)
                break
            except PrimitiveFailed:  # nothing moved yet: let go and take the knob the other way
                self._set_gripper(GRIPPER_OPEN)
                self._move(top_down_pose((*start, transit_z), yaw), "retreat")
                if yaw == other:
                    raise
        self._set_gripper(GRIPPER_OPEN)
        self._move(top_down_pose((*end, transit_z), yaw), "retreat")
        return PrimitiveResult(executed=True, picked=handle.joint, extra={"joint_change": dq})

    def _press(self, handle, xy1) -> PrimitiveResult:
        xy, z = handle.xy, handle.grasp_z
        transit_z = max(TRANSIT_HEIGHT, z + 0.06)
        yaw = self._handle_yaw(handle, (0.0, np.pi / 2), lambda a: [((*xy, transit_z), a),
                                                                     ((*xy, z - handle.travel), a)],
                               f"above the {handle.joint}")
        self._set_gripper(GRIPPER_CLOSED, steps=0)  # closed fingers press flat
        self._move(top_down_pose((*xy, transit_z), yaw), f"above the {handle.joint}", transit=True)
        self._move(top_down_pose((*xy, z + 0.01), yaw), f"onto the {handle.joint}")
        self._move(top_down_pose((*xy, z - handle.travel), yaw), f"the {handle.joint}'s press", slowdown=PUSH_SLOWDOWN)
        self._move(top_down_pose((*xy, transit_z), yaw), "retreat")
        self._set_gripper(GRIPPER_OPEN)
        return PrimitiveResult(executed=True, picked=handle.joint)

    def _put_back(self, xy, grasp_z, transit_z, yaw):
        """After a failed carry, set the object down where it was picked (or drop it here)."""
        try:
            self._move(top_down_pose((*xy, transit_z), yaw), "back above the pick pose", transit=True)
            self._move(top_down_pose((*xy, grasp_z + PLACE_CLEARANCE), yaw), "back to the pick pose")
        except PrimitiveFailed:
            pass
        self._set_gripper(GRIPPER_OPEN)
        try:
            self._move(top_down_pose((*xy, transit_z), yaw), "retreat")
        except PrimitiveFailed:
            pass

    def _push(self, xy0, xy1) -> PrimitiveResult:
        if self.has_gripper:
            raise PrimitiveFailed(
                Failure.WRONG_END_EFFECTOR, "push needs robot_uids='panda_spatula' or 'panda_stick'"
            )
        self._check_in_workspace(xy0, xy1)
        stroke = xy1 - xy0
        if float(np.linalg.norm(stroke)) < 1e-3:
            raise PrimitiveFailed(Failure.UNREACHABLE, "push start and end are the same point")
        # The blade is wide along the TCP's y axis: turn it across the stroke (either way round).
        blade_yaw = float(np.arctan2(stroke[1], stroke[0])) + np.pi / 2
        start = xy0

        def waypoints(yaw):
            return [((*start, TRANSIT_HEIGHT), yaw), ((*start, PUSH_HEIGHT), yaw), ((*xy1, PUSH_HEIGHT), yaw)]

        chosen = self._best_yaws([(wrap_angle(blade_yaw),), (wrap_angle(blade_yaw + np.pi),)], waypoints)
        if chosen is None:
            raise PrimitiveFailed(Failure.UNREACHABLE, "no IK solution along the stroke")
        path_yaw = chosen[0]
        self._move(top_down_pose((*start, TRANSIT_HEIGHT), path_yaw), "above the push start", transit=True)
        self._move(top_down_pose((*start, PUSH_HEIGHT), path_yaw), "the push start")
        self._move(top_down_pose((*xy1, PUSH_HEIGHT), path_yaw), "the push end", slowdown=PUSH_SLOWDOWN)
        self._move(top_down_pose((*xy1, TRANSIT_HEIGHT), path_yaw), "retreat")
        return PrimitiveResult(executed=True)


FINGER_HALF_WIDTH = 0.009  # half the width of a Panda finger pad


def grasp_yaw_candidates(yaw_pick: float, delta: float, symmetric_pi: bool) -> list[tuple[float, float]]:
    """(pick yaw, place yaw) pairs for a grasp at `yaw_pick` that turns the object by `delta`: a
    parallel gripper grasps the same at yaw and yaw + pi; the place yaw follows the pick yaw,
    flipped by pi only for objects that look the same turned by pi."""
    out = []
    for pick in (wrap_angle(yaw_pick), wrap_angle(yaw_pick + np.pi)):
        out.append((pick, wrap_angle(pick + delta)))
        if symmetric_pi:
            out.append((pick, wrap_angle(pick + delta + np.pi)))
    return out


def _axis(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw), np.sin(yaw)])


def _finger_center_shift(mesh, xy, yaw: float, z: float) -> float:
    """Where along the closing axis through xy the fingers, closing at height z, meet the
    object in the middle: the offset from xy of the midpoint of the object's extent within the
    fingers' strip (0 if the strip misses the mesh)."""
    d = np.array([*_axis(yaw), 0.0])
    e = np.array([-d[1], d[0], 0.0])
    origin = np.array([xy[0], xy[1], z])
    strip = mesh
    for plane_origin, normal in (
        (origin - FINGER_HALF_WIDTH * e, e), (origin + FINGER_HALF_WIDTH * e, -e),
        (origin - [0, 0, 0.008], np.array([0, 0, 1.0])), (origin + [0, 0, 0.008], np.array([0, 0, -1.0])),
    ):
        strip = strip.slice_plane(plane_origin, normal)
        if strip is None or len(strip.vertices) == 0:
            return 0.0
    along = (strip.vertices - origin) @ d
    return float((along.min() + along.max()) / 2)


def _looks_same_turned_by_pi(base_env, actor) -> bool:
    spec = ALL_SHAPES[base_env.object_info[actor.name].shape]
    return spec.yaw_symmetry == 0 or spec.yaw_symmetry % 2 == 0


def _world_aabb(actor) -> tuple[np.ndarray, np.ndarray]:
    mesh = actor.get_first_collision_mesh(to_world_frame=True)
    return mesh.bounds[0], mesh.bounds[1]


def primitive_action(xy0, yaw0: float, xy1, yaw1: float) -> dict:
    """A primitive action in the wrapper's Dict format."""
    return {
        "pose0_position": np.asarray(xy0, dtype=np.float32).reshape(-1)[:2],
        "pose0_rotation": np.array([yaw0], dtype=np.float32),
        "pose1_position": np.asarray(xy1, dtype=np.float32).reshape(-1)[:2],
        "pose1_rotation": np.array([yaw1], dtype=np.float32),
    }


def push_stroke(block_xy, target_xy, block_half_size: float, margin: float = 0.01):
    """The push stroke that brings a block's centre from `block_xy` to `target_xy`: start
    behind the block (its half size + the blade's half thickness + `margin`) and stop when the
    block's centre reaches the target, blade in contact."""
    block_xy, target_xy = np.asarray(block_xy, float), np.asarray(target_xy, float)
    d = target_xy - block_xy
    d /= np.linalg.norm(d)
    contact = block_half_size + BLADE_SIZE[0] / 2
    return block_xy - (contact + margin) * d, target_xy - contact * d


def object_xy(actor) -> np.ndarray:
    return actor.pose.p[0, :2].cpu().numpy().astype(np.float64)


def object_yaw(actor) -> float:
    """Yaw of an upright object (rotation about z of its x axis)."""
    rot = actor.pose.to_transformation_matrix()[0, :3, :3].cpu().numpy()
    return float(np.arctan2(rot[1, 0], rot[0, 0]))


def primitive_action_space(workspace) -> spaces.Dict:
    """VIMA's action space: two planar poses, positions in workspace metres and a yaw."""
    pos = spaces.Box(low=workspace.low.astype(np.float32), high=workspace.high.astype(np.float32))
    rot = spaces.Box(low=np.float32(-np.pi), high=np.float32(np.pi), shape=(1,))
    return spaces.Dict(
        {"pose0_position": pos, "pose0_rotation": rot, "pose1_position": pos, "pose1_rotation": rot}
    )


class PrimitiveActionWrapper(gym.Wrapper):
    """One `step` = one primitive: `pick_place` for the gripper, `push` for the spatula/stick.

    The action is a dict of `pose0_position` (x, y), `pose0_rotation` (yaw), `pose1_position`,
    `pose1_rotation` (yaws are ignored by `push`: its blade always faces along the stroke).
    `info["primitive"]` says whether the primitive executed and, if not, why; it never raises.
    Every call counts against the task's primitive budget (`max_primitives`, if the env has
    one): the step that spends it returns truncated=True.
    A primitive refused before moving (outside the workspace, unreachable) leaves the scene as
    it was; one that failed on the way (no plan, grasp missed) says how many control steps ran."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self.action_space = primitive_action_space(env.unwrapped.workspace)
        self.executor: PrimitiveExecutor | None = None
        self.primitive_count = 0

    @property
    def primitive_budget(self) -> int | None:
        """Primitives allowed per episode (the task's `max_primitives`), None if unbounded."""
        return getattr(self.env.unwrapped, "max_primitives", None)

    def reset(self, **kwargs):
        # A reconfiguring reset rebuilds the robot, and the env frees the old scene only if
        # nothing holds on to it (see TabletopEnv._clear): the executor is built anew.
        self.executor = None
        obs, info = self.env.reset(**kwargs)
        self.executor = PrimitiveExecutor(self.env)
        self.primitive_count = 0
        return obs, info

    def step(self, action):
        if self.executor is None:
            raise RuntimeError("call reset() before step()")
        if not hasattr(action, "keys"):
            raise ValueError(
                f"a primitive action is a dict with keys {list(self.action_space.spaces)}, got {type(action).__name__}"
            )
        missing = [k for k in self.action_space.spaces if k not in action]
        if missing:
            raise ValueError(f"primitive action is missing {missing}; expected keys {list(self.action_space.spaces)}")
        xy0 = np.asarray(action["pose0_position"], dtype=float).reshape(-1)[:2]
        xy1 = np.asarray(action["pose1_position"], dtype=float).reshape(-1)[:2]
        yaw0 = float(np.asarray(action["pose0_rotation"]).reshape(-1)[0])
        yaw1 = float(np.asarray(action["pose1_rotation"]).reshape(-1)[0])
        ex = self.executor
        ex.last_step = None
        # an env with articulated parts says which one lies at pose0 (`handle_at`): that one is operated
        handle = getattr(self.env.unwrapped, "handle_at", lambda xy: None)(xy0) if ex.has_gripper else None
        if handle is not None:
            result = ex.operate(handle, xy1)
        elif ex.has_gripper:
            result = ex.pick_place(xy0, yaw0, xy1, yaw1)
        else:
            result = ex.push(xy0, xy1)
        self.primitive_count += 1
        hook = getattr(self.env.unwrapped, "on_primitive", None)
        if hook is not None:  # a task that keeps a budget per subtask counts it, and may fail on it
            hook(result)
        if ex.last_step is None or hook is not None:  # nothing moved, or the task's state changed since
            base = self.env.unwrapped
            info = base.get_info()
            obs = base.get_obs(info)
            reward = base.get_reward(obs=obs, action=None, info=info)
            terminated = info["success"] | info["fail"] if "fail" in info else info["success"]
            truncated = torch.zeros_like(terminated) if ex.last_step is None else ex.last_step[3]
        else:
            obs, reward, terminated, truncated, info = ex.last_step
        info = dict(info)
        info["primitive"] = result.as_info()
        info["primitive_count"] = self.primitive_count
        budget = self.primitive_budget
        if budget is not None and self.primitive_count >= budget:
            truncated = torch.ones_like(torch.as_tensor(truncated, dtype=torch.bool))
        return obs, reward, terminated, truncated, info
