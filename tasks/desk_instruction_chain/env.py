"""DeskInstructionChain-v1: CALVIN-style chains of instructions at a desk with articulated parts.

The desk (`tasks.desk_instruction_chain.scene`) has a drawer, a sliding door, a button that
toggles an LED and a switch that turns a light on; three blocks and a bowl stand on the table
in front of it. An episode is a chain of subtasks from the library of
`tasks.desk_instruction_chain.subtasks`, sampled as CALVIN's `get_sequences` does; the env tells
the current instruction (`instruction`), checks it after every control step and moves on when
it is done. The oracle is in `tasks.desk_instruction_chain.oracle`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from mani_skill.utils.registration import register_env

from cotd_maniskill.assets.shapes import ALL_SHAPES
from cotd_maniskill.prompt import MultimodalPrompt, render_asset
from cotd_maniskill.tabletop_env import ObjectSpec
from cotd_maniskill.workspace import WORKSPACE
from tasks.base import POSITION_TOLERANCE, AssetSpec, Episode, LongHorizonTask, as_bool
from tasks.desk_instruction_chain.oracle import SHELF_SLOTS, SHELF_X, DeskOracle, free_spot, quarter
from tasks.desk_instruction_chain.scene import (
    BLOCKS,
    BOWL,
    BUTTON_PRESSED,
    DOOR_TRAVEL,
    DRAWER_CENTRE,
    DRAWER_TRAVEL,
    SHELF,
    SWITCH_TRAVEL,
    TRAY_FLOOR_Z,
    TRAY_HALF,
    Desk,
)
from tasks.desk_instruction_chain.subtasks import (
    CATEGORIES,
    KINDS,
    PART_FLAGS,
    DeskState,
    Subtask,
    chain_possible,
    check_kind,
    sample_chain,
    sample_start,
)

#: Where blocks and the bowl start: the table in front of the desk, out of the open drawer's way
#: (its knob reaches x = -0.125; open fingers reach 4 cm beyond a block), and not at the workspace's near edge (where a turned place can
#: lack a motion plan).
START_REGION = (np.array([-0.265, -0.17]), np.array([-0.185, 0.17]))
#: The bowl stands in front of the door's cabinet, so that the row of blocks has room to move along.
BOWL_REGION = (np.array([-0.09, -0.21]), np.array([-0.075, -0.19]))
#: Start states tried for a sampled chain, and for a fixed chain (blocks off the table make some
#: chains impossible from a start).
START_TRIES, FIXED_CHAIN_START_TRIES = 20, 2000
#: A block off the table starts this far above its support.
START_GAP = 0.001
#: Joint readings that count as open / closed (metres of travel).
OPEN_AT, CLOSED_AT = 0.08, 0.02
#: A block turned by a `rotate_*` subtask: at least this much, in the asked direction, and
#: less than half its 90-degree symmetry (so the turn is unambiguous).
MIN_TURN = np.deg2rad(15.0)
#: A block moved by a `push_*` subtask: at least this far along y.
MIN_PUSH = 0.06
#: Control steps and primitives a subtask may take (CALVIN allows 360 steps at 30 Hz).
SUBTASK_CONTROL_STEPS = 1200
SUBTASK_PRIMITIVES = 2
#: Furniture colours: (furniture, drawer, door, handle, button); L2 uses the unseen ones.
FURNITURE_SCHEMES = {
    "seen": [((0.55, 0.40, 0.25), (0.65, 0.50, 0.30), (0.30, 0.45, 0.60), (0.90, 0.90, 0.90), (0.80, 0.10, 0.10)),
             ((0.45, 0.45, 0.50), (0.60, 0.60, 0.65), (0.35, 0.55, 0.35), (0.95, 0.95, 0.80), (0.85, 0.35, 0.05))],
    "unseen": [((0.30, 0.25, 0.45), (0.50, 0.35, 0.55), (0.65, 0.60, 0.20), (0.80, 0.95, 0.95), (0.10, 0.30, 0.85)),
               ((0.25, 0.45, 0.45), (0.35, 0.60, 0.60), (0.60, 0.30, 0.40), (0.95, 0.85, 0.95), (0.55, 0.10, 0.60))],
}
DEFAULT_CHAIN_LENGTH = 5
PROMPT_MODES = ("chain", "subtask")
#: Codes of the parts' states and of the blocks' places in `task_state` (so the state
#: round-trips through `get_state_dict` / `set_state_dict`).
PART_CODES = {"drawer": ("closed", "between", "open"), "door": ("right", "between", "left"),
              "led": ("off", "on"), "light": ("off", "on")}
PLACE_CODES = ("table", "drawer", "shelf", "bowl", *(f"on:{b}" for b in BLOCKS), "elsewhere")


def chain_template(chain: list[Subtask]) -> str:
    """The episode's prompt: the chain's instructions in order, blocks as image placeholders."""
    parts = [KINDS[t.kind].instruction.format(block="{%s}" % t.block, other="{%s}" % t.other) for t in chain]
    text = ", then ".join(parts)
    return text[0].upper() + text[1:] + "."


@register_env("DeskInstructionChain-v1", max_episode_steps=100_000)
class DeskInstructionChainEnv(LongHorizonTask):
    """
    **Task Description:**
    A chain of instructions at a desk with a drawer, a sliding door, a button with an LED and a
    switch with a light, and three blocks and a bowl on the table: "open the drawer, then put
    {block_a} in the drawer, then press the button to turn on the led, ...". The subtasks come
    from a library of 21 kinds in 11 categories (`subtasks.KINDS`); a chain's subtasks are from
    different categories and each is possible in the state the previous ones leave.

    **Randomizations:**
    - the drawer open or closed, the door left or right, the LED and the light on or off
    - where each block starts: on the table (their positions in a row in front of the desk and
      their yaws) or, a third of them, in the drawer, on the shelf, in the bowl or on another
      block (`subtasks.sample_start`); the bowl's position in front of the door's cabinet
    - the blocks' textures (the level's dragged textures), the bowl's (base textures), the
      furniture's colours (L2: schemes never seen in training)
    - the chain, from the start state (L3: it contains an ordered pair of subtask kinds that
      no other level's chain contains)

    **Success Conditions:**
    - every subtask of the chain done in order. A subtask is done when what it asks for holds
      (the drawer / door at its end, the LED / light in its state, the block in / on its
      place, turned or moved the right way, back within 3 cm of its start) with nothing held,
      and nothing it must not change has changed (the other parts' states, the other blocks'
      places and positions, within 3 cm)
    - it fails when it takes more than `SUBTASK_PRIMITIVES` primitives or
      `SUBTASK_CONTROL_STEPS` control steps, or when it is impossible in the state it starts from

    **Subgoals:**
    - one keyframe per subtask (the oracle does each with one primitive)
    """

    TASK_ID = "DeskInstructionChain-v1"
    ROBOT = "panda"
    SCENE_ATTRIBUTES = ("desk", "fixtures")
    SIZE_NAME = "chain_length"
    SIZE_RANGE = (1, len(CATEGORIES))
    PROMPT_TEMPLATE = "Open the drawer, then put {block_a} in the drawer."  # an example: chains vary
    #: The desk's shelf top: primitives cast their rays from above it.
    fixture_top = 0.13

    #: What instructions name beside the blocks (a sub-prompt names one of these or a block).
    PART_NAMES = ("drawer", "door", "button", "led", "switch", "light")

    def __init__(self, *args, chain: list[str] | None = None, prompt_mode: str = "chain", **kwargs):
        """`chain`: a fixed chain instead of a sampled one, as subtask names ("open_drawer",
        "put_in_drawer(block_a)", ...; its length is the size); every episode starts from a
        sampled state where the whole chain is possible. `prompt_mode`: "chain", the prompt is
        the whole chain (VIMA-style: what demonstrations store), or "subtask", the prompt is the
        current subtask's instruction alone (CALVIN's protocol, `eval.chains`)."""
        if prompt_mode not in PROMPT_MODES:
            raise ValueError(f"prompt_mode must be one of {list(PROMPT_MODES)}, got {prompt_mode!r}")
        self.prompt_mode = prompt_mode
        self._subtask_prompt: tuple[int, MultimodalPrompt] | None = None
        self.oracle = DeskOracle(self)
        self.desk: Desk | None = None
        self.fixed_chain = None if chain is None else [Subtask.parse(t, BLOCKS) for t in chain]
        if self.fixed_chain == []:
            raise ValueError("chain: give at least one subtask")
        super().__init__(*args, **kwargs)

    def reset(self, seed=None, options: dict | None = None):
        """`options={"chain": [...]}` plays that chain from this reset on (as the `chain`
        argument); `options={"chain": None}` goes back to sampled chains."""
        if options and "chain" in options:
            chain = options["chain"]
            self.fixed_chain = None if chain is None else [Subtask.parse(t, BLOCKS) for t in chain]
            if self.fixed_chain == []:
                raise ValueError("chain: give at least one subtask")
        return super().reset(seed=seed, options=options)

    @property
    def chain_length(self) -> int:
        if self.fixed_chain is not None:
            return len(self.fixed_chain)
        return DEFAULT_CHAIN_LENGTH if self.size is None else self.size

    # ------------------------------------------------------------------ episode
    def _sample_episode(self, rng: np.random.RandomState) -> Episode:
        part = self.partition
        textures = [str(t) for t in rng.choice(list(part.textures("dragged")), size=len(BLOCKS), replace=False)]
        objects = [ObjectSpec("block", t, name=b) for b, t in zip(BLOCKS, textures)]
        objects.append(ObjectSpec("bowl", str(rng.choice(list(part.textures("base")))), name=BOWL))
        start = sample_start(rng, BLOCKS)
        if self.fixed_chain is None:
            # a start state the library can chain from this far (blocks off the table narrow it)
            for attempt in range(START_TRIES):
                try:
                    chain = sample_chain(rng, start, self.chain_length, self.level)
                    break
                except ValueError:
                    if attempt == START_TRIES - 1:
                        raise
                    start = sample_start(rng, BLOCKS)
        else:  # a start state from which the given chain is possible
            chain = self.fixed_chain
            for _ in range(FIXED_CHAIN_START_TRIES):
                if chain_possible(start, chain):
                    break
                start = sample_start(rng, BLOCKS)
            else:
                raise ValueError(f"the chain {[str(t) for t in chain]} is not possible from any of "
                                 f"{FIXED_CHAIN_START_TRIES} sampled start states "
                                 f"(see tasks.desk_instruction_chain.subtasks)")
        poses = self._start_poses(rng, start)
        flags = {k: getattr(start, k) for k in PART_FLAGS}
        schemes = FURNITURE_SCHEMES["unseen" if self.level == "L2" else "seen"]
        scheme = schemes[rng.randint(len(schemes))]
        centre = tuple(float(v) for v in WORKSPACE.center)
        named = sorted({b for t in chain for b in (t.block, t.other) if b})
        roles = {b: "block" for b in BLOCKS}
        roles[BOWL] = "container"
        return Episode(objects=objects, roles=roles, poses=poses, template=chain_template(chain),
                       assets={b: AssetSpec("object", {b: (*centre, 0.0)}) for b in named},
                       horizon=len(chain),
                       extra={"chain": [[t.kind, t.block, t.other] for t in chain], "start": flags,
                              "places": dict(start.where),
                              "furniture": dict(zip(("furniture", "drawer", "door", "handle", "button"), scheme))})

    @staticmethod
    def _start_poses(rng: np.random.RandomState, start: DeskState) -> dict[str, tuple[float, ...]]:
        """(x, y, yaw[, z]) of the bowl and the blocks where `start` puts them: the bowl in front
        of the door's cabinet, blocks on the table in a row in front of the desk, in the tray
        (squared to it, where the oracle puts them), on a shelf slot, in the bowl, or on their
        block (turned with it)."""
        bowl_xy = rng.uniform(*BOWL_REGION)
        placed = [(bowl_xy, ALL_SHAPES["bowl"].radius)]
        poses = {BOWL: (float(bowl_xy[0]), float(bowl_xy[1]), 0.0)}
        block = ALL_SHAPES["block"]
        for b in BLOCKS:
            if start.place(b) == "table":
                xy = free_spot(rng, START_REGION, placed, block.radius)
                placed.append((xy, block.radius))
                poses[b] = (float(xy[0]), float(xy[1]), float(rng.uniform(-np.pi / 4, np.pi / 4)))
        shelf_slots = list(SHELF_SLOTS)
        for b in BLOCKS:
            place = start.place(b)
            if place == "drawer":
                xy = DRAWER_CENTRE - np.array([DRAWER_TRAVEL if start.drawer_open else 0.0, 0.0])
                pose = (*xy, rng.uniform(-0.1, 0.1), TRAY_FLOOR_Z + block.rest_z())
            elif place == "shelf":
                y = shelf_slots.pop(rng.randint(len(shelf_slots)))
                pose = (SHELF_X, y, rng.uniform(-np.pi / 4, np.pi / 4), SHELF["z"][1] + block.rest_z())
            elif place == "bowl":
                pose = (*bowl_xy, rng.uniform(-np.pi / 4, np.pi / 4), block.place_z(container=ALL_SHAPES["bowl"]))
            elif place.startswith("on:"):
                x, y, yaw = poses[place[3:]]
                pose = (x, y, yaw + rng.uniform(-0.05, 0.05), 3 * block.rest_z())
            else:
                continue
            # a millimetre above its support: the first steps settle it
            poses[b] = tuple(float(v) for v in pose[:3]) + (float(pose[3]) + START_GAP,)
        return poses

    def _load_scene(self, options: dict):
        super()._load_scene(options)
        self.desk = Desk(self.scene, self.episode.extra["furniture"])
        self.fixtures = [self.desk.articulation, *self.desk.indicators.values()]

    @property
    def prompt(self) -> MultimodalPrompt:
        """The whole chain's prompt, or (`prompt_mode="subtask"`) the current subtask's
        instruction with its blocks' images (the last subtask's once the chain is over)."""
        if self.prompt_mode == "chain":
            return super().prompt
        position = min(self.position, len(self.chain) - 1)
        if self._subtask_prompt is None or self._subtask_prompt[0] != position:
            t = self.chain[position]
            centre = tuple(float(v) for v in WORKSPACE.center)
            assets = {b: render_asset(self, "object", {b: (*centre, 0.0)}) for b in (t.block, t.other) if b}
            self._subtask_prompt = (position, MultimodalPrompt(chain_template([t]), assets=assets))
        return self._subtask_prompt[1]

    @property
    def chain(self) -> list[Subtask]:
        return [Subtask(*t) for t in self.episode.extra["chain"]]

    def _initialize_task(self):
        self._subtask_prompt = None
        start = self.episode.extra["start"]
        self.desk.set_qpos({"drawer": DRAWER_TRAVEL if start["drawer_open"] else 0.0,
                            "door": DOOR_TRAVEL if start["door_left"] else 0.0, "button": 0.0,
                            "switch": SWITCH_TRAVEL if start["light_on"] else 0.0})
        self.desk.led_state = bool(start["led_on"])
        self.oracle.reset()
        d = self.device
        self.task_state = {
            "position": torch.zeros(1, dtype=torch.int64, device=d),
            "led_on": torch.tensor([bool(start["led_on"])], device=d),
            "button_down": torch.zeros(1, dtype=torch.bool, device=d),
            "subtask_steps": torch.zeros(1, dtype=torch.int64, device=d),
            "subtask_primitives": torch.zeros(1, dtype=torch.int64, device=d),
            "fail_budget": torch.zeros(1, dtype=torch.bool, device=d),
            "fail_impossible": torch.zeros(1, dtype=torch.bool, device=d),
            # (1, ...) like every state tensor: ManiSkill's flat state stacks them per env
            "start_xyz": torch.zeros(1, 3 * len(BLOCKS), device=d),
            "start_yaw": torch.zeros(1, len(BLOCKS), device=d),
            "subtask_xyz": torch.zeros(1, 3 * len(BLOCKS), device=d),
            "subtask_yaw": torch.zeros(1, len(BLOCKS), device=d),
            "subtask_parts": torch.zeros(1, len(PART_CODES), dtype=torch.int64, device=d),
            "subtask_places": torch.zeros(1, len(BLOCKS), dtype=torch.int64, device=d),
            "subtask_moved": torch.zeros(1, len(BLOCKS), dtype=torch.bool, device=d),
        }
        xyz, yaw = self._block_poses()
        self.task_state["start_xyz"][:] = xyz.reshape(1, -1)
        self.task_state["start_yaw"][:] = yaw.reshape(1, -1)
        self._begin_subtask()

    def set_state_dict(self, state: dict, env_idx: torch.Tensor = None):
        super().set_state_dict(state, env_idx)
        self.desk.led_state = bool(self.task_state["led_on"][0])
        self.desk.update_indicators(self.desk.qpos())

    # ------------------------------------------------------------------ reading the scene
    def read(self) -> "Snapshot":
        """The joints and the objects' poses now, read once for every check of a step."""
        poses = {name: self.actor(name).pose.raw_pose[0].cpu().numpy().astype(np.float64) for name in (*BLOCKS, BOWL)}
        # yaw from the quaternion (w, x, y, z) of an upright object
        yaw = {n: float(np.arctan2(2 * (p[3] * p[6] + p[4] * p[5]), 1 - 2 * (p[5] ** 2 + p[6] ** 2)))
               for n, p in poses.items()}
        return Snapshot(self.desk.qpos(), {n: p[:3] for n, p in poses.items()}, yaw,
                        bool(self.task_state["led_on"][0]))

    def _block_poses(self) -> tuple[torch.Tensor, torch.Tensor]:
        snap = self.read()
        return (torch.tensor(np.stack([snap.xyz[b] for b in BLOCKS]), dtype=torch.float32, device=self.device),
                torch.tensor([snap.yaw[b] for b in BLOCKS], dtype=torch.float32, device=self.device))

    def blocks_xyz(self, when: str) -> np.ndarray:
        """The blocks' positions (len(BLOCKS), 3) at the episode's ("start") or the current
        subtask's ("subtask") start."""
        return self.task_state[f"{when}_xyz"].view(len(BLOCKS), 3).cpu().numpy().astype(np.float64)

    def part_states(self, snap: "Snapshot | None" = None) -> dict[str, str]:
        """The parts: drawer open / closed / between, door left / right / between, LED and
        light on / off."""
        snap = snap or self.read()
        q = snap.q

        def three(value, travel, high, low):
            return high if value >= travel - (DRAWER_TRAVEL - OPEN_AT) else low if value <= CLOSED_AT else "between"

        return {"drawer": three(q["drawer"], DRAWER_TRAVEL, "open", "closed"),
                "door": three(q["door"], DOOR_TRAVEL, "left", "right"),
                "led": "on" if snap.led_on else "off",
                "light": "on" if q["switch"] > SWITCH_TRAVEL / 2 else "off"}

    def tray_centre(self, snap: "Snapshot | None" = None) -> np.ndarray:
        q = (snap.q if snap is not None else self.desk.qpos())["drawer"]
        return DRAWER_CENTRE - np.array([q, 0.0])

    def place_of(self, block: str, snap: "Snapshot | None" = None) -> str:
        """Where a block is: table, drawer, shelf, bowl, on:<block>, or elsewhere."""
        snap = snap or self.read()
        xyz = snap.xyz
        p = xyz[block]
        rest = ALL_SHAPES["block"].rest_z()
        if np.all(np.abs(p[:2] - self.tray_centre(snap)) <= TRAY_HALF - 0.012) and p[2] < 0.06:
            return "drawer"
        (x0, x1), (y0, y1), (_, z1) = SHELF["x"], SHELF["y"], SHELF["z"]
        if x0 <= p[0] <= x1 and y0 <= p[1] <= y1 and abs(p[2] - z1 - rest) < 0.01:
            return "shelf"
        if np.linalg.norm(p[:2] - xyz[BOWL][:2]) < ALL_SHAPES["bowl"].inner_half_extents[0] + 0.02 and p[2] < 0.05:
            return "bowl"
        for other in BLOCKS:
            if other != block and np.linalg.norm(p[:2] - xyz[other][:2]) < 0.025 and \
                    abs(p[2] - xyz[other][2] - 2 * rest) < 0.008:
                return f"on:{other}"
        if abs(p[2] - rest) < 0.006 and WORKSPACE.contains(p[:2]):
            return "table"
        return "elsewhere"

    @property
    def start_places(self) -> tuple[tuple[str, str], ...]:
        """Where each block started (episodes recorded before start states varied: the table)."""
        places = self.episode.extra.get("places", {})
        return tuple((b, places.get(b, "table")) for b in BLOCKS)

    def desk_state(self, snap: "Snapshot | None" = None) -> DeskState:
        """The symbolic state of the scene (as the chain sampler reasons with it)."""
        snap = snap or self.read()
        parts = self.part_states(snap)
        start = self.blocks_xyz("start")
        moved = frozenset(b for i, b in enumerate(BLOCKS)
                          if np.linalg.norm(snap.xyz[b][:2] - start[i, :2]) > POSITION_TOLERANCE)
        return DeskState(drawer_open=parts["drawer"] == "open", door_left=parts["door"] == "left",
                         led_on=parts["led"] == "on", light_on=parts["light"] == "on",
                         where=tuple((b, self.place_of(b, snap)) for b in BLOCKS), moved=moved,
                         origin=self.start_places)

    # ------------------------------------------------------------------ subtasks
    @property
    def position(self) -> int:
        """The index of the current subtask (the chain's length once all are done)."""
        return int(self.task_state["position"][0])

    @property
    def current_subtask(self) -> Subtask | None:
        chain = self.chain
        return chain[self.position] if self.position < len(chain) else None

    def instruction_text(self, subtask: Subtask) -> str:
        """A subtask's instruction in words ("put the red block in the drawer")."""
        kind = check_kind(subtask.kind)
        return kind.instruction.format(block=self.describe(subtask.block) if subtask.block else "",
                                       other=self.describe(subtask.other) if subtask.other else "")

    @property
    def instruction(self) -> str | None:
        """The current subtask's instruction, None when the chain is over (done or failed)."""
        return self.subprompt()

    def _begin_subtask(self):
        """Remember the scene as the subtask starts (what it must change and must not), and
        fail the chain if the subtask is impossible from here."""
        st = self.task_state
        xyz, yaw = self._block_poses()
        st["subtask_xyz"][:] = xyz.reshape(1, -1)
        st["subtask_yaw"][:] = yaw.reshape(1, -1)
        parts = self.part_states()
        st["subtask_parts"][:] = torch.tensor([[PART_CODES[k].index(parts[k]) for k in PART_CODES]])
        state = self.desk_state()
        st["subtask_places"][:] = torch.tensor([[PLACE_CODES.index(state.place(b)) for b in BLOCKS]])
        st["subtask_moved"][:] = torch.tensor([[b in state.moved for b in BLOCKS]])
        st["subtask_steps"][:] = 0
        st["subtask_primitives"][:] = 0
        subtask = self.current_subtask
        if subtask is not None and not KINDS[subtask.kind].precondition(state, subtask.block, subtask.other):
            st["fail_impossible"][:] = True

    def subtask_start_state(self) -> DeskState:
        st = self.task_state
        parts = {k: PART_CODES[k][int(v)] for k, v in zip(PART_CODES, st["subtask_parts"][0].tolist())}
        return DeskState(drawer_open=parts["drawer"] == "open", door_left=parts["door"] == "left",
                         led_on=parts["led"] == "on", light_on=parts["light"] == "on",
                         where=tuple((b, PLACE_CODES[int(c)]) for b, c in zip(BLOCKS, st["subtask_places"][0].tolist())),
                         moved=frozenset(b for b, m in zip(BLOCKS, st["subtask_moved"][0].tolist()) if m),
                         origin=self.start_places)

    def on_primitive(self, result) -> None:
        """Called by the primitive wrapper after each primitive: a subtask not done within its
        primitive budget fails the chain."""
        st = self.task_state
        st["subtask_primitives"] += 1
        subtask = self.current_subtask
        if subtask is not None and int(st["subtask_primitives"][0]) >= SUBTASK_PRIMITIVES and \
                not self.subtask_done(subtask)[0]:
            st["fail_budget"][:] = True

    def subtask_done(self, subtask: Subtask, snap: "Snapshot | None" = None) -> tuple[bool, str]:
        """Whether `subtask` (the current one) is achieved now, and if not, why. The cheap checks
        first: this runs after every control step."""
        snap = snap or self.read()
        st = self.task_state
        kind = subtask.kind
        category = KINDS[kind].category
        before = self.subtask_start_state()
        expected = KINDS[kind].effect(before, subtask.block, subtask.other)
        start_parts = {k: PART_CODES[k][int(v)] for k, v in zip(PART_CODES, st["subtask_parts"][0].tolist())}
        # the parts: the one asked for at its end, the others as they were
        wanted = dict(start_parts)
        if category in ("drawer", "door", "led", "light"):
            wanted[category] = {"drawer": ("closed", "open")[expected.drawer_open],
                                "door": ("right", "left")[expected.door_left],
                                "led": ("off", "on")[expected.led_on],
                                "light": ("off", "on")[expected.light_on]}[category]
        parts = self.part_states(snap)
        for part, value in wanted.items():
            if parts[part] != value:
                return False, f"the {part} is {parts[part]}, not {value}"
        start = self.blocks_xyz("subtask")
        b = subtask.block
        if b is not None:
            i = BLOCKS.index(b)
            place = self.place_of(b, snap)
            if place != expected.place(b):
                return False, f"{b} is at {place}, not {expected.place(b)}"
            delta = snap.xyz[b][:2] - start[i, :2]
            if kind in ("rotate_left", "rotate_right"):
                turn = quarter(snap.yaw[b] - float(st["subtask_yaw"][0, i]))
                sign = 1 if kind == "rotate_left" else -1
                if np.linalg.norm(delta) > POSITION_TOLERANCE or sign * turn < MIN_TURN:
                    return False, f"{b} turned by {np.rad2deg(turn):.0f} degrees"
            if kind in ("push_left", "push_right"):
                sign = 1 if kind == "push_left" else -1
                if sign * delta[1] < MIN_PUSH or abs(delta[0]) > 0.04:
                    return False, f"{b} moved by {np.round(delta, 3).tolist()}"
            if kind == "put_back" and \
                    np.linalg.norm(snap.xyz[b][:2] - self.blocks_xyz("start")[i, :2]) > POSITION_TOLERANCE:
                return False, f"{b} is not back at its start"
        # the other blocks where they were (those in the drawer move with it, those on the block with it)
        for j, other in enumerate(BLOCKS):
            if other == b or (b is not None and before.place(other) == f"on:{b}"):
                continue
            if category == "drawer" and before.place(other) == "drawer":
                if self.place_of(other, snap) != "drawer":
                    return False, f"{other} left the drawer"
            elif np.linalg.norm(snap.xyz[other][:2] - start[j, :2]) > POSITION_TOLERANCE:
                return False, f"{other} moved"
        if b is not None and bool(self.agent.is_grasping(self.actor(b))[0]):
            return False, f"{b} is held"
        return True, ""

    def evaluate(self):
        st = self.task_state
        # the LED toggles on each press of the button
        snap = self.read()
        down = snap.q["button"] >= BUTTON_PRESSED
        if down and not bool(st["button_down"][0]):
            st["led_on"][:] = ~st["led_on"]
            self.desk.led_state = bool(st["led_on"][0])
            snap = self.read()
        st["button_down"][:] = down
        self.desk.update_indicators(snap.q)
        failed = bool(st["fail_budget"][0] | st["fail_impossible"][0])
        subtask = self.current_subtask
        if subtask is not None and not failed:
            st["subtask_steps"] += 1
            if self.subtask_done(subtask, snap)[0]:
                st["position"] += 1
                self._begin_subtask()
            elif int(st["subtask_steps"][0]) > SUBTASK_CONTROL_STEPS:
                st["fail_budget"][:] = True
        return {**self.evaluate_quietly(), "chain_position": st["position"].clone(),
                "fail_budget": st["fail_budget"].clone(), "fail_impossible": st["fail_impossible"].clone()}

    @property
    def max_primitives(self) -> int:
        return SUBTASK_PRIMITIVES * self.chain_length

    # ------------------------------------------------------------------ articulated parts
    def handle_at(self, xy):
        """The desk part whose knob (or cap) is at xy, for the primitive wrapper; else None."""
        for h in self.desk.handles():
            if np.max(np.abs(np.asarray(xy, float) - h.xy)) <= h.half_size + 0.006:
                return h
        return None

    # ------------------------------------------------------------------ oracle
    def oracle_action(self) -> dict | None:
        return self.oracle.next_action()

    def subprompt(self) -> str | None:
        info = self.evaluate_quietly()
        if bool(info["success"][0]) or bool(info["fail"][0]):
            return None
        return self.instruction_text(self.current_subtask)

    def evaluate_quietly(self) -> dict:
        """success and fail as they stand, without checking the scene again."""
        st = self.task_state
        fail = bool(st["fail_budget"][0] | st["fail_impossible"][0])
        return {"success": as_bool(self.position >= len(self.chain) and not fail), "fail": as_bool(fail)}


@dataclass(frozen=True)
class Snapshot:
    """The scene at one step: joint positions, objects' positions and yaws, the LED."""

    q: dict[str, float]
    xyz: dict[str, np.ndarray]
    yaw: dict[str, float]
    led_on: bool




__all__ = ["BLOCKS", "BOWL", "DeskInstructionChainEnv", "chain_template"]
