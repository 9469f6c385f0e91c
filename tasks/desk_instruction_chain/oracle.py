"""The chain pack's oracle: one primitive per subtask, from privileged state.

A part is moved by pointing pose0 at its knob (or the button's cap) and pose1 where the knob
should end (the primitive wrapper slides or presses what `handle_at` reports there). A block is
moved by `pick_place`: into a free slot of the open drawer or of the shelf, into the bowl, onto
another block (turned to match it), to a free spot on the table, turned in place, along y, or
back to its start pose. Grasps in the drawer close across the tray (along y), where the fingers
have room between its walls.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Sequence

import numpy as np

from cotd_maniskill.assets.shapes import ALL_SHAPES
from cotd_maniskill.primitives import primitive_action
from tasks.desk_instruction_chain.scene import BLOCKS, BOWL, DOOR_TRAVEL, DRAWER_TRAVEL, SHELF, SWITCH_TRAVEL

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
#: Free room kept between a placed block's centre and any other object's outline.
ROOM = 0.012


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

    def _occupied(self, skip: str) -> list[tuple[np.ndarray, float]]:
        """Discs of everything on the table (blocks, the bowl), and of the start poses of the
        blocks a later subtask puts back (kept free for them)."""
        env = self.env
        out = [(env.xy(BOWL), ALL_SHAPES["bowl"].radius)]
        start = env.blocks_xyz("start")
        r = ALL_SHAPES["block"].radius
        put_back = {t.block for t in env.chain[env.position + 1:] if t.kind == "put_back"}
        for i, b in enumerate(BLOCKS):
            if b != skip:
                out.append((env.xy(b), r))
            if b in put_back:
                out.append((start[i, :2], r))
        return out

    def _grasp_yaw(self, block: str, closing: float | None = None) -> float:
        """The block's yaw turned by a quarter turn (its symmetry) to be nearest `closing`."""
        yaw = self.env.yaw(block)
        if closing is None:
            return yaw
        options = [yaw + k * np.pi / 2 for k in range(-2, 3)]
        return float(min(options, key=lambda a: abs((a - closing + np.pi / 2) % np.pi - np.pi / 2)))

    def _pick_place(self, block: str, xy1, turn: float = 0.0, closing: float | None = None) -> dict:
        yaw0 = self._grasp_yaw(block, closing)
        return primitive_action(self.env.xy(block), yaw0, np.asarray(xy1, float), yaw0 + turn)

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
        in_drawer = env.place_of(b) == "drawer"
        closing = np.pi / 2 if in_drawer or kind == "put_in_drawer" else None
        if kind == "put_in_drawer":  # square to the tray, so that a later grasp closes across it
            return self._pick_place(b, self._drawer_slot(b), turn=-quarter(env.yaw(b)), closing=closing)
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
            return self._pick_place(b, start_xy, turn=quarter(start_yaw - env.yaw(b)), closing=closing)
        # take out of the drawer / off the shelf / out of the bowl, unstack: a free spot on the table
        spot = free_spot(self.rng, TABLE_REGION, self._occupied(b), ALL_SHAPES["block"].radius)
        return self._pick_place(b, spot, closing=closing)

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
                      for dx in np.arange(-0.035, 0.0351, 0.005)]
        free = [c for c in candidates
                if env.workspace.contains(c, margin=r + 0.005) and TABLE_REGION[0][0] <= c[0] <= TABLE_REGION[1][0]
                and all(np.linalg.norm(c - q) >= rr + r + ROOM for q, rr in occupied)]
        if not free:
            raise NoPlan(f"no free table to move {block} {'left' if sign > 0 else 'right'} to")
        return min(free, key=lambda c: float(np.linalg.norm(c - plain)))
