"""The chain pack's oracle: one primitive per subtask, from privileged state.

A part is moved by pointing pose0 at its knob (or the button's cap) and pose1 where the knob
should end (the primitive wrapper slides or presses what `handle_at` reports there). A block is
moved by `pick_place`: into a free slot of the open drawer or of the shelf, into the bowl, onto
another block (turned to match it), to a free spot on the table, turned in place, along y, or
back to its start pose. Grasps in the drawer close across the tray (along y), where the fingers
have room between its walls. The motion plans do not see the scene, so of a block's two grasps
the oracle takes the one whose hand (wide along the fingers' closing axis) points least at
tall things near the pick or the place, whichever end is worse: stacks, the bowl, the desk's
front and its sliding door.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Sequence

import numpy as np

from cotd_maniskill.assets.shapes import ALL_SHAPES
from cotd_maniskill.primitives import primitive_action
from tasks.desk_instruction_chain.scene import (
    BLOCKS,
    BOWL,
    CABINET,
    DOOR_HALF,
    DOOR_RIGHT_Y,
    DOOR_TRAVEL,
    DRAWER_TRAVEL,
    SHELF,
    SWITCH_TRAVEL,
)

if TYPE_CHECKING:  # pragma: no cover
    from tasks.desk_instruction_chain.env import DeskInstructionChainEnv

#: Where a block goes in the drawer (its centre: the fingers, open across the tray, keep clear of
#: its walls; the drawer holds one block), and the slots on the shelf.
DRAWER_SLOTS = (0.0,)
SHELF_SLOTS = tuple(np.linspace(SHELF["y"][0] + 0.035, SHELF["y"][1] - 0.035, 4))
SHELF_X = (SHELF["x"][0] + SHELF["x"][1]) / 2
#: Where a block taken out of somewhere is put on the table (the blocks' start region, out of
#: the open drawer's way).
TABLE_REGION = (np.array([-0.265, -0.18]), np.array([-0.185, 0.18]))
#: The turn of a `rotate_*` subtask, and the move of a `push_*`.
TURN = np.deg2rad(30.0)
PUSH = 0.09
#: How far across (x) a move left / right may shift the block to find free table: the check
#: allows 4 cm, and a place lands within about a centimetre.
PUSH_DRIFT = 0.025
#: Free room kept between a placed block's centre and any other object's outline.
ROOM = 0.012
#: More room around tall things (the bowl, a stack of two blocks): the Panda hand reaches ~10 cm
#: either side of its fingers along their opening axis, at about a stack's height, and its open
#: fingers stand out of a block's outline at the bowl rim's height.
TALL_ROOM = 0.03
#: Tall things nearer than this to a pick or a place are kept off the hand's closing axis.
HAND_REACH = 0.13
#: The desk's front (its cabinet and shelf stand at x >= this).
DESK_FRONT_X = CABINET["x"][0]


def _half_turn(angle: float) -> float:
    """An angle modulo pi (a parallel gripper's symmetry), in [-90, 90) degrees."""
    return float((angle + np.pi / 2) % np.pi - np.pi / 2)


def quarter(angle: float) -> float:
    """An angle modulo a block's quarter-turn symmetry, in [-45, 45) degrees."""
    return float((angle + np.pi / 4) % (np.pi / 2) - np.pi / 4)


class NoPlan(RuntimeError):
    """The current subtask has no one-primitive plan from this scene (e.g. no free table there)."""


def free_spot(rng: np.random.RandomState, region: tuple[np.ndarray, np.ndarray],
              placed: Sequence[tuple[np.ndarray, float]], radius: float, tries: int = 2000) -> np.ndarray:
    """A random xy in `region` whose disc of `radius` keeps `ROOM` from every placed disc."""
    low, high = region
    for _ in range(tries):
        xy = rng.uniform(low, high)
        if all(np.linalg.norm(xy - p) >= radius + r + ROOM for p, r in placed):
            return xy
    raise NoPlan(f"no free spot of radius {radius:.3f} in {np.round(region, 3).tolist()} among {len(placed)} objects")


class DeskOracle:
    """`next_action()`: the primitive that does the current subtask, None when the chain is over."""

    def __init__(self, env: "DeskInstructionChainEnv"):
        self.env = env
        self.rng = np.random.RandomState(0)
        self.stopped: str | None = None

    def reset(self):
        self.stopped: str | None = None  # why the oracle gave up, if it did
        seed = int(self.env._episode_seed[0]) if self.env._episode_seed is not None else 0
        self.rng = np.random.RandomState(seed % (2 ** 32))

    # ------------------------------------------------------------------ helpers
    def _handle(self, joint: str):
        return next(h for h in self.env.desk.handles() if h.joint == joint)

    def _slide_to(self, joint: str, q: float) -> dict:
        h = self._handle(joint)
        end = h.xy + (q - h.q) * h.axis
        return primitive_action(h.xy, 0.0, end, 0.0)

    def _stacked(self, skip: str) -> set[str]:
        """The blocks in a stack of two, once `skip` is taken away."""
        out = set()
        for b in BLOCKS:
            place = self.env.place_of(b)
            if b != skip and place.startswith("on:") and place[3:] != skip:
                out |= {b, place[3:]}
        return out

    def _occupied(self, skip: str) -> list[tuple[np.ndarray, float]]:
        """Discs of everything on the table (blocks, the bowl; tall ones with `TALL_ROOM` more),
        and of what later subtasks need free: the start poses of the blocks they put back, the
        plain move of the blocks they move left or right."""
        env = self.env
        out = [(env.xy(BOWL), ALL_SHAPES["bowl"].radius + TALL_ROOM)]
        start = env.blocks_xyz("start")
        r = ALL_SHAPES["block"].radius
        stacked = self._stacked(skip)
        later = env.chain[env.position + 1:]
        put_back = {t.block for t in later if t.kind == "put_back"}
        pushed = {t.block: 1 if t.kind == "push_left" else -1 for t in later if t.kind in ("push_left", "push_right")}
        for i, b in enumerate(BLOCKS):
            if b != skip:
                out.append((env.xy(b), r + (TALL_ROOM if b in stacked else 0.0)))
                if b in pushed:
                    out.append((env.xy(b) + np.array([0.0, pushed[b] * PUSH]), r))
            if b in put_back:
                out.append((start[i, :2], r))
        return out

    def _tall_things(self, block: str, xy: np.ndarray) -> list[np.ndarray]:
        """Where tall things stand that a hand holding `block` at xy must keep clear of: the
        stacks of other blocks, the bowl (unless xy is in it), the desk's front and the nearest
        point of the sliding door (on the cabinet, a hand's height above the table)."""
        env = self.env
        out = [env.xy(b) for b in self._stacked(block) if env.place_of(b).startswith("on:")]
        if np.linalg.norm(xy - env.xy(BOWL)) > ALL_SHAPES["bowl"].radius:
            out.append(env.xy(BOWL))
        if xy[0] < DESK_FRONT_X:
            out.append(np.array([DESK_FRONT_X, xy[1]]))
            door_y = DOOR_RIGHT_Y + env.desk.qpos()["door"]
            centre = np.array([(CABINET["x"][0] + CABINET["x"][1]) / 2, door_y])
            door = np.clip(xy, centre - DOOR_HALF[:2], centre + DOOR_HALF[:2])
            if np.linalg.norm(door - out[-1]) > 0.01:  # not where the front already counts
                out.append(door)
        return out

    def _hand_cost(self, block: str, xy: np.ndarray, closing: float) -> float:
        """How far the hand at xy, its fingers closing along `closing`, reaches towards tall
        things: the hand spans ~10 cm either side of the fingers along that axis."""
        axis = np.array([np.cos(closing), np.sin(closing)])
        cost = 0.0
        for p in self._tall_things(block, xy):
            d = p - xy
            dist = float(np.linalg.norm(d))
            if 0.03 < dist < HAND_REACH:
                cost += (HAND_REACH - dist) * abs(float(axis @ d)) / dist
        return cost

    def _pick_place(self, block: str, xy1, turn: float = 0.0, pick_closing: float | None = None,
                    place_closing: float | None = None) -> dict:
        """pick_place moving `block` to xy1 and turning it by `turn` (modulo its quarter-turn
        symmetry). Of the block's two grasps at the pick (a quarter turn apart) and the two at
        the place, the pair whose hand keeps clearest of tall things at its worse end (the
        smaller turn in the hand where that does not tell). `pick_closing` /
        `place_closing` fix the fingers' closing axis (mod pi) at one end; a fixed place axis
        replaces `turn` (the block stays square to it: the drawer's tray)."""
        env = self.env
        xy0, xy1, yaw = env.xy(block), np.asarray(xy1, float), env.yaw(block)
        picks = [yaw, yaw + np.pi / 2]
        if pick_closing is not None:
            picks = [min(picks, key=lambda a: abs(_half_turn(a - pick_closing)))]
        # the place's closing axis: fixed, or the asked turn, or a quarter more (the block looks
        # the same, and the hand at the place can then face away from what the pick's faced)
        extras = (0.0,) if place_closing is not None else (0.0, np.pi / 2)
        options = []
        for pick in picks:
            for extra in extras:
                place = pick + (_half_turn(place_closing - pick) if place_closing is not None else turn + extra)
                ends = (self._hand_cost(block, xy0, pick), self._hand_cost(block, xy1, place))
                options.append((max(ends), sum(ends), pick, place))
        # a knock happens at one end: the worse end's reach to the centimetre decides, then both
        # ends', then the smaller turn in the hand (a turn past 45 degrees looks like a small one
        # the other way: demos keep them for where the reach needs them), then the block's own yaw
        *_, pick, place = min(options, key=lambda o: (round(o[0], 2), round(o[1], 2), round(abs(o[3] - o[2]), 4)))
        return primitive_action(xy0, pick, xy1, place)

    # ------------------------------------------------------------------ the subtasks
    def next_action(self) -> dict | None:
        try:
            return self._next_action()
        except NoPlan as err:  # nothing one primitive can do: the oracle stops (and says why)
            self.stopped = str(err)
            return None

    def _next_action(self) -> dict | None:
        env = self.env
        info = env.evaluate_quietly()
        subtask = env.current_subtask
        if subtask is None or bool(info["fail"][0]):
            return None
        kind, b, o = subtask.kind, subtask.block, subtask.other
        if kind in ("open_drawer", "close_drawer"):
            return self._slide_to("drawer", DRAWER_TRAVEL if kind == "open_drawer" else 0.0)
        if kind in ("move_door_left", "move_door_right"):
            return self._slide_to("door", DOOR_TRAVEL if kind == "move_door_left" else 0.0)
        if kind in ("turn_on_light", "turn_off_light"):
            return self._slide_to("switch", SWITCH_TRAVEL if kind == "turn_on_light" else 0.0)
        if kind in ("turn_on_led", "turn_off_led"):
            h = self._handle("button")
            return primitive_action(h.xy, 0.0, h.xy, 0.0)
        # in the drawer the fingers close across the tray, where they have room between its walls
        closing = np.pi / 2 if env.place_of(b) == "drawer" else None
        if kind == "put_in_drawer":  # square to the tray, so that a later grasp closes across it
            return self._pick_place(b, self._drawer_slot(b), place_closing=np.pi / 2)
        if kind == "put_on_shelf":
            return self._pick_place(b, self._shelf_slot(b))
        if kind == "put_in_bowl":
            return self._pick_place(b, env.xy(BOWL))
        if kind == "stack_block":
            return self._pick_place(b, env.xy(o), turn=quarter(env.yaw(o) - env.yaw(b)))
        if kind in ("rotate_left", "rotate_right"):
            return self._pick_place(b, env.xy(b), turn=TURN if kind == "rotate_left" else -TURN)
        if kind in ("push_left", "push_right"):
            return self._pick_place(b, self._pushed_to(b, 1 if kind == "push_left" else -1))
        if kind == "put_back":
            i = BLOCKS.index(b)
            start_xy = env.blocks_xyz("start")[i, :2]
            start_yaw = float(env.task_state["start_yaw"][0, i])
            return self._pick_place(b, start_xy, turn=quarter(start_yaw - env.yaw(b)), pick_closing=closing)
        # take out of the drawer / off the shelf / out of the bowl, unstack: a free spot on the table
        spot = free_spot(self.rng, TABLE_REGION, self._occupied(b), ALL_SHAPES["block"].radius)
        return self._pick_place(b, spot, pick_closing=closing)

    def _drawer_slot(self, block: str) -> np.ndarray:
        env = self.env
        tray = env.tray_centre()
        taken = [env.xy(b) for b in BLOCKS if b != block and env.place_of(b) == "drawer"]
        for dy in DRAWER_SLOTS:
            slot = tray + np.array([0.0, dy])
            if all(np.linalg.norm(slot - t) > 0.05 for t in taken):
                return slot
        return tray

    def _shelf_slot(self, block: str) -> np.ndarray:
        env = self.env
        taken = [env.xy(b) for b in BLOCKS if b != block and env.place_of(b) == "shelf"]
        for y in SHELF_SLOTS:
            slot = np.array([SHELF_X, y])
            if all(np.linalg.norm(slot - t) > 0.05 for t in taken):
                return slot
        return np.array([SHELF_X, SHELF_SLOTS[0]])

    def _pushed_to(self, block: str, sign: int) -> np.ndarray:
        """The block moved along y by about `PUSH` (by more, or shifted a little in x, where
        something stands there), onto free table within the workspace; the nearest such spot to
        the plain move."""
        env = self.env
        xy = env.xy(block)
        occupied = self._occupied(block)
        r = ALL_SHAPES["block"].radius
        plain = xy + np.array([0.0, sign * PUSH])
        candidates = [xy + np.array([dx, sign * dy]) for dy in np.arange(0.075, 0.30, 0.005)
                      for dx in np.arange(-PUSH_DRIFT, PUSH_DRIFT + 1e-4, 0.005)]
        free = [c for c in candidates
                if env.workspace.contains(c, margin=r + 0.005) and TABLE_REGION[0][0] <= c[0] <= TABLE_REGION[1][0]
                and all(np.linalg.norm(c - q) >= rr + r + ROOM for q, rr in occupied)]
        if not free:
            raise NoPlan(f"no free table to move {block} {'left' if sign > 0 else 'right'} to")
        return min(free, key=lambda c: float(np.linalg.norm(c - plain)))
