"""The chain pack's subtask library and its chain sampler, over a symbolic desk state.

A `DeskState` says what CALVIN's task checker and sequence sampler reason with: the drawer
open or closed, the door left or right, the LED and the light on or off, where every block is
(on the table, in the drawer, on the shelf, in the bowl, on another block), where it started
and which blocks have left their start pose. Each subtask kind has a category, an instruction, a precondition
and an effect on that state; the env checks its success on the simulated scene
(`tasks.desk_instruction_chain.env`), and its oracle plans it (`.oracle`).

`sample_start` draws a start state as CALVIN's start states are: the parts in either state and
some blocks off the table (in the drawer, on the shelf, in the bowl, on another block), so that
every kind can occur, "take ... out" ones included. `sample_chain` follows CALVIN's
`get_sequences`: from a start state, each next subtask is drawn
among those whose precondition holds in the state the previous one leaves, the subtasks of one
chain from different categories. Level L3 (novel combinations) asks for chains that contain an
ordered pair of subtask kinds no other level's chain contains (`held_out_pair`).
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, replace
from typing import Callable

import numpy as np

#: Where a block can be: on the table, in the drawer / on the shelf / in the bowl, or on another
#: block ("on:<name>").
PLACES = ("table", "drawer", "shelf", "bowl")


@dataclass(frozen=True)
class DeskState:
    drawer_open: bool
    door_left: bool
    led_on: bool
    light_on: bool
    where: tuple[tuple[str, str], ...]  # (block, place), sorted by block
    moved: frozenset = frozenset()  # blocks that left their start pose
    origin: tuple[tuple[str, str], ...] = ()  # (block, place) at the episode's start; absent: the table

    def place(self, block: str) -> str:
        return dict(self.where)[block]

    def origin_of(self, block: str) -> str:
        return dict(self.origin).get(block, "table")

    def blocks(self) -> list[str]:
        return [b for b, _ in self.where]

    def with_place(self, block: str, place: str) -> "DeskState":
        where = tuple((b, place if b == block else p) for b, p in self.where)
        return replace(self, where=where, moved=self.moved | {block})

    def covered(self, block: str) -> bool:
        """Another block stands on this one."""
        return any(p == f"on:{block}" for _, p in self.where)

    def free_on_table(self, block: str) -> bool:
        return self.place(block) == "table" and not self.covered(block)


@dataclass(frozen=True)
class Subtask:
    """One subtask of a chain: its kind and the blocks it names (`block`, and `other` for stack)."""

    kind: str
    block: str | None = None
    other: str | None = None

    def __str__(self) -> str:
        args = ",".join(a for a in (self.block, self.other) if a)
        return f"{self.kind}({args})" if args else self.kind

    @classmethod
    def parse(cls, text: str, blocks: tuple[str, ...]) -> "Subtask":
        """ "open_drawer", "put_in_drawer(block_a)", "stack_block(block_a,block_b)" (as `str`
        writes them); unknown kinds and blocks, or a wrong number of blocks, list the valid ones."""
        name, _, rest = str(text).strip().partition("(")
        args = [a.strip() for a in rest.rstrip(")").split(",") if a.strip()] if rest else []
        kind = check_kind(name)
        if len(args) != kind.arity:
            raise ValueError(f"subtask {text!r}: {name} names {kind.arity} block(s), got {len(args)}")
        unknown = [a for a in args if a not in blocks]
        if unknown:
            raise ValueError(f"subtask {text!r}: unknown blocks {unknown}; valid blocks: {list(blocks)}")
        return cls(name, *args)


@dataclass(frozen=True)
class SubtaskKind:
    name: str
    category: str
    instruction: str  # a template over {block} / {other}: the prompt asset placeholders
    arity: int  # blocks named: 0, 1 or 2
    precondition: Callable[[DeskState, str | None, str | None], bool]
    effect: Callable[[DeskState, str | None, str | None], DeskState]


def _set(**flags):
    return lambda s, b, o: replace(s, **flags)


KINDS: dict[str, SubtaskKind] = {}


def _kind(name, category, instruction, arity, pre, effect):
    KINDS[name] = SubtaskKind(name, category, instruction, arity, pre, effect)


_kind("open_drawer", "drawer", "open the drawer", 0, lambda s, b, o: not s.drawer_open, _set(drawer_open=True))
_kind("close_drawer", "drawer", "close the drawer", 0, lambda s, b, o: s.drawer_open, _set(drawer_open=False))
_kind("move_door_left", "door", "slide the door to the left", 0, lambda s, b, o: not s.door_left,
      _set(door_left=True))
_kind("move_door_right", "door", "slide the door to the right", 0, lambda s, b, o: s.door_left,
      _set(door_left=False))
_kind("turn_on_led", "led", "press the button to turn on the led", 0, lambda s, b, o: not s.led_on,
      _set(led_on=True))
_kind("turn_off_led", "led", "press the button to turn off the led", 0, lambda s, b, o: s.led_on,
      _set(led_on=False))
_kind("turn_on_light", "light", "move the switch to turn on the light", 0, lambda s, b, o: not s.light_on,
      _set(light_on=True))
_kind("turn_off_light", "light", "move the switch to turn off the light", 0, lambda s, b, o: s.light_on,
      _set(light_on=False))
_kind("put_in_drawer", "drawer_content", "put {block} in the drawer", 1,  # the drawer holds one block
      lambda s, b, o: s.drawer_open and s.free_on_table(b) and not any(p == "drawer" for _, p in s.where),
      lambda s, b, o: s.with_place(b, "drawer"))
_kind("take_out_of_drawer", "drawer_content", "take {block} out of the drawer", 1,
      lambda s, b, o: s.drawer_open and s.place(b) == "drawer", lambda s, b, o: s.with_place(b, "table"))
_kind("put_on_shelf", "shelf", "put {block} on the shelf", 1,
      lambda s, b, o: s.free_on_table(b), lambda s, b, o: s.with_place(b, "shelf"))
_kind("take_off_shelf", "shelf", "take {block} off the shelf", 1,
      lambda s, b, o: s.place(b) == "shelf", lambda s, b, o: s.with_place(b, "table"))
_kind("put_in_bowl", "bowl", "put {block} in the bowl", 1,
      lambda s, b, o: s.free_on_table(b) and not any(p == "bowl" for _, p in s.where),
      lambda s, b, o: s.with_place(b, "bowl"))
_kind("take_out_of_bowl", "bowl", "take {block} out of the bowl", 1,
      lambda s, b, o: s.place(b) == "bowl", lambda s, b, o: s.with_place(b, "table"))
_kind("stack_block", "stack", "stack {block} on {other}", 2,
      lambda s, b, o: b != o and s.free_on_table(b) and s.free_on_table(o),
      lambda s, b, o: s.with_place(b, f"on:{o}"))
_kind("unstack_block", "stack", "take {block} off the block under it", 1,
      lambda s, b, o: s.place(b).startswith("on:") and not s.covered(b), lambda s, b, o: s.with_place(b, "table"))
# a block turned in place has not left its start pose (`moved` is about where it stands)
_kind("rotate_left", "rotate", "turn {block} to the left", 1, lambda s, b, o: s.free_on_table(b), lambda s, b, o: s)
_kind("rotate_right", "rotate", "turn {block} to the right", 1, lambda s, b, o: s.free_on_table(b), lambda s, b, o: s)
_kind("push_left", "push", "move {block} to the left", 1, lambda s, b, o: s.free_on_table(b),
      lambda s, b, o: s.with_place(b, "table"))
_kind("push_right", "push", "move {block} to the right", 1, lambda s, b, o: s.free_on_table(b),
      lambda s, b, o: s.with_place(b, "table"))
# back to a start pose on the table (a start in the drawer, on the shelf, in the bowl or on a block
# is undone by the "take" kinds' opposites instead)
_kind("put_back", "restore", "put {block} back where it was", 1,
      lambda s, b, o: b in s.moved and s.origin_of(b) == "table" and not s.covered(b)
      and (s.place(b) != "drawer" or s.drawer_open),
      lambda s, b, o: replace(s.with_place(b, "table"), moved=s.moved - {b}))

CATEGORIES = tuple(dict.fromkeys(k.category for k in KINDS.values()))
#: The parts' flags of a `DeskState`, in the order `sample_start` draws them.
PART_FLAGS = ("drawer_open", "door_left", "led_on", "light_on")
#: The share of blocks that start off the table.
AWAY_SHARE = 1 / 3


def sample_start(rng: np.random.RandomState, blocks: tuple[str, ...]) -> DeskState:
    """A start state: each part in either state, each block on the table or (with probability
    `AWAY_SHARE`) in the drawer or the bowl (one block each), on the shelf, or on a block that
    stays on the table (stacks of two)."""
    flags = {k: bool(rng.randint(2)) for k in PART_FLAGS}
    where = {b: "table" for b in blocks}
    for b in blocks:
        covered = any(p == f"on:{b}" for p in where.values())
        if covered or rng.uniform() >= AWAY_SHARE:
            continue
        options = [p for p in ("drawer", "bowl") if p not in where.values()] + ["shelf"]
        options += [f"on:{o}" for o in blocks if o != b and where[o] == "table" and f"on:{o}" not in where.values()]
        where[b] = options[rng.randint(len(options))]
    placed = tuple((b, where[b]) for b in blocks)
    return DeskState(**flags, where=placed, origin=placed)


def check_kind(name: str) -> SubtaskKind:
    if name not in KINDS:
        raise ValueError(f"unknown subtask {name!r}; valid subtasks: {sorted(KINDS)}")
    return KINDS[name]


def instances(state: DeskState) -> list[Subtask]:
    """Every subtask whose precondition holds in `state`, in a fixed order."""
    out = []
    blocks = state.blocks()
    for kind in KINDS.values():
        if kind.arity == 0:
            candidates = [Subtask(kind.name)]
        elif kind.arity == 1:
            candidates = [Subtask(kind.name, b) for b in blocks]
        else:
            candidates = [Subtask(kind.name, b, o) for b in blocks for o in blocks if b != o]
        out.extend(c for c in candidates if kind.precondition(state, c.block, c.other))
    return out


def apply(state: DeskState, subtask: Subtask) -> DeskState:
    kind = check_kind(subtask.kind)
    if not kind.precondition(state, subtask.block, subtask.other):
        raise ValueError(f"{subtask} is not possible in {state}")
    return kind.effect(state, subtask.block, subtask.other)


def held_out_pair(first: str, second: str) -> bool:
    """Ordered pairs of subtask kinds that only L3 chains contain (about one in six, fixed)."""
    return zlib.crc32(f"{first}>{second}".encode()) % 6 == 0


def chain_possible(state: DeskState, chain: list[Subtask]) -> bool:
    """Whether each subtask of `chain` is possible in the state the previous ones leave."""
    for t in chain:
        if not KINDS[t.kind].precondition(state, t.block, t.other):
            return False
        state = KINDS[t.kind].effect(state, t.block, t.other)
    return True


def sample_chain(rng: np.random.RandomState, state: DeskState, length: int, level: str,
                 tries: int = 200) -> list[Subtask]:
    """`length` subtasks from different categories, each possible in the state the previous
    ones leave (CALVIN's `get_sequences`); at L3 with at least one held-out pair of kinds, at
    other levels with none."""
    if not 1 <= length <= len(CATEGORIES):
        raise ValueError(f"chain length {length} is out of range: [1, {len(CATEGORIES)}] "
                         f"(the subtasks of a chain come from different categories)")
    l3 = level == "L3"
    if l3 and length < 2:
        raise ValueError("L3 chains hold a held-out pair of subtask kinds: a chain length of at least 2")
    for _ in range(tries):
        s, chain, used = state, [], set()
        for _ in range(length):
            options = [t for t in instances(s) if KINDS[t.kind].category not in used
                       and (l3 or not chain or not held_out_pair(chain[-1].kind, t.kind))]
            if not options:
                break
            t = options[rng.randint(len(options))]
            chain.append(t)
            used.add(KINDS[t.kind].category)
            s = apply(s, t)
        if len(chain) == length and (not l3 or any(held_out_pair(a.kind, b.kind) for a, b in zip(chain, chain[1:]))):
            return chain
    raise ValueError(f"no chain of {length} subtasks {'with a held-out pair ' if l3 else ''}from {state} "
                     f"in {tries} tries: the subtask library cannot chain that far from this state")
