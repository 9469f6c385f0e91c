"""The oracle of RearrangeThenRestore-v1: how to make each move the task needs (which the env's
`pending_moves` lists, in the order of the subgoals) with one `pick_place`: the grasp, the
retries after a failed primitive, and a dry run of the primitive's motion plans.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from cotd_maniskill.assets.shapes import GRIPPER_MAX_OPENING, SHAPES
from cotd_maniskill.primitives import primitive_action
from tasks.geometry import grasps_to_world, perpendicular, rotation_matrix, unit_vector, wrap_angle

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
            u = unit_vector(a)
            v = perpendicular(u)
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
    return grasps_to_world(stable_grasps(shape) or tuple((*g, 3) for g in SHAPES[shape].grasps), xy, yaw)


class RearrangeOracle:
    """The closed-loop oracle of one env (privileged state); it remembers the tries of each move."""

    #: Cleared with the env's scene (see `LongHorizonTask._clear`): the dry executor holds its robot.
    SCENE_ATTRIBUTES = ("_dry_executor",)

    def __init__(self, env):
        self.env = env
        self._dry_executor = None  # plans the oracle's primitives ahead (see `_plans_exist`)
        self.reset()

    def reset(self):
        """Forget the episode's tries (a new episode)."""
        self._history: dict[tuple, list[dict]] = {}  # the tries of each move
        self._last_try: dict | None = None

    def next_action(self) -> dict | None:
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
        moves = self.env.pending_moves()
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
        return self.env.agent.tcp.pose.p[0, :2].cpu().numpy().astype(np.float64)

    def _failed_stage(self, tried: dict) -> str:
        tcp = self._tcp_xy()
        if np.linalg.norm(tcp - tried["tcp"]) < 0.005:
            return "pick"  # the arm never left: no way to the pick pose
        if np.linalg.norm(tcp - tried["pick"]) < 0.03:
            return "carry"  # grasp missed, or no way to the place pose (object put back)
        return "slip"  # it got there, the object did not

    def _finger_clearance(self, xy, closing_yaw: float, obstacles: list[tuple[np.ndarray, float]]) -> float:
        """Smallest gap between the open fingers around xy (closing along closing_yaw) and an
        obstacle disc (negative: they would land on it)."""
        if not obstacles:
            return np.inf
        u = unit_vector(closing_yaw)
        v = perpendicular(u)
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
        spec = self.env._spec[name]
        shape = self.env.object_info[name].shape
        p = self.env._p(name)
        cur, cur_yaw = p[:2], self.env._yaw(name)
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
        names = [n for n in self.env._actors if n != name]
        others = [(self.env._p(n)[:2], self.env._radius[n]) for n in names]
        place_obstacles = [o for o, n in zip(others, names) if n != support]
        ws = self.env.workspace
        cands = []
        for tier, grasps in enumerate((stable, fallback)):
            for gi, (gx, gy, ga, quality) in enumerate(grasps):
                g = np.array([gx, gy])
                for oi, off in enumerate(offsets if tier == 0 else (0.0,)):
                    for di, delta in enumerate(deltas):
                        delta = delta + off
                        land = dest_xy + rotation_matrix(delta) @ (g - cur)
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
            cands = [((0,), g, ga, dest_xy + rotation_matrix(deltas[0]) @ (g - cur), deltas[0])]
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
        False if some move has no plan or no grasp yaw has IK solutions; None if it cannot
        tell (not pd_joint_pos).

        The primitive chooses a closing yaw or its flip by joint margins and fails when the move
        it then plans is impossible (about 3 % of moves at 12 targets without this check, none of
        1460 with it); this lets the oracle take another grasp before spending a primitive on it."""
        from cotd_maniskill import primitives as P

        xy0, yaw0, xy1, yaw1 = np.asarray(xy0, float), float(yaw0), np.asarray(xy1, float), float(yaw1)
        if self.env.control_mode != "pd_joint_pos":
            return None
        if self._dry_executor is None or self._dry_executor.robot is not self.env.agent.robot:
            self._dry_executor = P.PrimitiveExecutor(self.env)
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

        # as the primitive: the first grasp yaw offset whose waypoints chain by IK is the one it moves by
        symmetric_pi = P._looks_same_turned_by_pi(self.env, actor)
        for offset in P.GRASP_YAW_OFFSETS:
            chosen = ex._best_yaws(P.grasp_yaw_candidates(yaw0 + offset, delta, symmetric_pi),
                                   lambda a, b: [(xyz, yaw) for xyz, yaw, _ in waypoints(a, b)])
            if chosen is not None:
                break
        else:
            return False  # no IK solution at any offset: the primitive is unreachable
        q = m.qpos()
        dt = self.env.control_timestep
        for xyz, yaw, transit in waypoints(*chosen):
            pose = P.top_down_pose(xyz, yaw)
            result = m.plan_screw(pose, q, dt)
            if result["status"] == "Success":
                path = m._land(result["position"], pose, q, dt)
            else:
                path = m._joint_line(q, pose, P.TRANSIT_FLOOR) if transit else m._ik_line(q, pose)
                if path is None:
                    return False
            q = q.copy()
            q[m.arm_idx] = path[-1]
        return True
