"""The oracle of PickInOrderThenRestore-v1 and the geometry it plans with: the object's grasps,
the room the open fingers and the object's outline have to a container's walls, and where to set
the object down so that the next pick finds room (which the task's sampler also uses: every
episode starts where the first pick has room).
"""

from __future__ import annotations

import functools
import math

import numpy as np

from cotd_maniskill.assets.shapes import ALL_SHAPES
from cotd_maniskill.primitives import primitive_action
from cotd_maniskill.workspace import ROBOT_BASE_XY
from tasks.base import POSITION_TOLERANCE
from tasks.geometry import grasps_to_world, perpendicular, rotation_matrix, unit_vector, wrap_angle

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
    d = unit_vector(closing)
    e = perpendicular(d)
    corners = [np.asarray(tcp_xy) + a * FINGER_REACH * d + b * FINGER_PAD_HALF_WIDTH * e
               for a in (-1, 1) for b in (-1, 1)]
    local = (np.asarray(corners) - np.asarray(cxy)) @ rotation_matrix(cyaw)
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
    world = _outline(shape) @ rotation_matrix(oyaw).T + np.asarray(oxy)
    return _wall_room(container, (world - np.asarray(cxy)) @ rotation_matrix(cyaw))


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
    return grasps_to_world(object_grasps(shape), oxy, oyaw)


def setup_next_pick(shape: str, container: str, yaw: float, cxy, cyaw: float) -> tuple[float, int]:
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
    return best_origin(shape, container, cxy, cyaw, yaw, ref)[1]


def best_origin(shape: str, container: str, cxy, cyaw: float, yaw: float, ref: int):
    """(slack, origin) of `_place_origin`; slack < 0: no point meets both margins."""
    cxy = np.asarray(cxy, dtype=float)
    if container not in WALLS:
        return np.inf, cxy
    gx, gy, ga = object_grasps(shape)[ref]
    g = rotation_matrix(yaw) @ np.array([gx, gy])
    closing = yaw + ga
    cap = min(POSITION_TOLERANCE, *ALL_SHAPES[container].inner_half_extents) - 0.004
    best = None
    for lam in np.linspace(1.0, 0.0, 21):
        origin = cxy - lam * g
        if np.abs((origin - cxy) @ rotation_matrix(cyaw)).max() > cap:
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
                 if best_origin(shape, container, (0.0, 0.0), 0.0, line - ga, i)[0] >= 0)


def pair_feasible(shape: str, container: str) -> bool:
    """Whether the oracle can set `shape` down in `container` where the next pick finds room
    (`_feasible_refs`). Not so for the L-shaped block in a bowl or a frame: its grasps lie
    1.8 cm off its centre."""
    return bool(_feasible_refs(shape, container))


def _onto_slat(cxy, cyaw: float, xy: np.ndarray) -> np.ndarray:
    """pick_place sets the object down at the height a raycast finds at the place point:
    move a point that falls into a 5 mm gap between the pallet's slats onto the nearest slat
    (the object moves with it, by at most 4.5 mm)."""
    local = rotation_matrix(cyaw).T @ (np.asarray(xy) - np.asarray(cxy))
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
    return np.asarray(cxy) + rotation_matrix(cyaw) @ local


def _smallest_turn(turn: float, symmetry: int) -> float:
    """The turn equivalent to `turn` under the shape's n-fold symmetry with the least |angle|."""
    turn = wrap_angle(turn)
    if symmetry <= 1:
        return turn
    period = 2 * np.pi / symmetry
    return float((turn + period / 2) % period - period / 2)


class PickInOrderOracle:
    """The closed-loop oracle of one env (privileged state); it remembers its last action, to
    repeat it when asked again without acting and to retry with another grasp when it failed."""

    def __init__(self, env):
        self.env = env
        self.reset()

    def reset(self):
        """Forget the last action (a new episode)."""
        self._memory: dict = {}

    def next_action(self) -> dict | None:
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
        env = self.env
        info = env._evaluate()
        if bool(info["success"][0]) or bool(info["fail"][0]):
            return None
        ex = env.episode.extra
        k = env.num_targets
        nxt = int(env.task_state["next_target"][0])
        final = nxt == k
        goal = ex["targets"][nxt] if not final else ex["origin"]

        # retry memory: the same phase after the env moved on (control steps, or the wrapper's
        # evaluation of a primitive refused before it moved) = the last primitive failed
        steps = (int(env.elapsed_steps[0]), env._evaluations)
        mem = self._memory
        if mem.get("steps") == steps and mem.get("phase") == nxt:
            return mem["action"]
        failed = mem.get("failed", []) + [mem["grasp"]] if mem.get("phase") == nxt else []

        name = env.dragged_name
        oshape = env.object_info[name].shape
        spec = ALL_SHAPES[oshape]
        cshape = ex["container_shape"]
        oxy, oyaw = env.xy(name), env.yaw(name)
        cc = env._containers()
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
            want = env.episode.poses[name][2] + np.deg2rad(ex["angle_deg"])
            turn, ref = _smallest_turn(want - oyaw, spec.yaw_symmetry), None
        elif final:
            turn, ref = 0.0, None
        else:
            turn, ref = setup_next_pick(oshape, cshape, oyaw, gxy, gyaw)
        yaw_f = oyaw + turn
        origin_at = gxy if ref is None else _place_origin(oshape, cshape, gxy, gyaw, yaw_f, ref)

        gx, gy, ga = grasps[pick]
        pick_xy = np.array([gx, gy])
        # mplib's screw planner returns an empty path (and the executor raises) for a move to
        # where the TCP already is -- as when the object is picked right where the last
        # primitive set it down with that grasp: then grasp 3 mm to the side, across the line
        tcp_xy = self._tcp_over(grasps[pick])
        if tcp_xy is not None:
            side = perpendicular(unit_vector(ga))  # across the closing line
            off = float(side @ (pick_xy - tcp_xy))
            if abs(off) > 5e-4:
                side = side * np.sign(off)  # away from the TCP
            elif src is not None and side @ (cc["xy"][src] - pick_xy) < 0:
                side = -side  # else towards the centre
            pick_xy = pick_xy + DEGENERATE_SHIFT * side
        g_obj = rotation_matrix(oyaw).T @ (pick_xy - oxy)  # the grasped point, object frame
        place = origin_at + rotation_matrix(yaw_f) @ g_obj
        if np.linalg.norm(place - pick_xy) < DEGENERATE_MOVE and abs(turn) < DEGENERATE_TURN:
            # set down where it is picked (it lies in the goal, but does not count): the carry
            # would be a move to where the TCP is; set it down a little further on (towards
            # the centre, or along the container's x axis when it is there)
            d = place - pick_xy if np.linalg.norm(place - pick_xy) > 5e-4 else gxy - pick_xy
            d = d / np.linalg.norm(d) if np.linalg.norm(d) > 5e-4 else rotation_matrix(gyaw)[:, 0]
            place = pick_xy + DEGENERATE_SHIFT * d
        if cshape == "pallet":
            place = _onto_slat(gxy, gyaw, place)
        action = primitive_action(pick_xy, ga, place, wrap_angle(ga + turn))
        self._memory = {"steps": steps, "phase": nxt, "action": action, "failed": failed,
                               "grasp": (float(pick_xy[0]), float(pick_xy[1]), float(ga))}
        return action

    def _tcp_over(self, grasp) -> np.ndarray | None:
        """The TCP's xy if it is (about) at the transit pose above a grasp (x, y, closing yaw)."""
        m = self.env.agent.tcp.pose.to_transformation_matrix()[0].cpu().numpy()
        closing = math.atan2(m[1, 1], m[0, 1])  # the TCP's y axis (see primitives.top_down_pose)
        line = abs((grasp[2] - closing + np.pi / 2) % np.pi - np.pi / 2)  # closing lines: mod pi
        xy = m[:2, 3].astype(np.float64)
        near = np.linalg.norm(xy - np.asarray(grasp[:2])) < DEGENERATE_MOVE
        return xy if m[2, 3] > 0.08 and near and line < DEGENERATE_TURN else None

    def _container_under(self, xy) -> int | None:
        """Index of the container whose outline's inner region holds xy (any height)."""
        cc = self.env._containers()
        spec = ALL_SHAPES[self.env.episode.extra["container_shape"]]
        d = np.asarray(xy) - cc["xy"]
        lx = cc["cos"] * d[:, 0] + cc["sin"] * d[:, 1]
        ly = -cc["sin"] * d[:, 0] + cc["cos"] * d[:, 1]
        hx, hy = spec.footprint
        idx = np.flatnonzero((np.abs(lx) <= hx) & (np.abs(ly) <= hy))
        return int(idx[0]) if len(idx) else None

