"""The stroke planner of SweepWithoutExceeding-v1, used by its episode sampler (every sampled
scene has a plan) and by its oracle (re-planned from the current scene at every step).

The oracle pushes each block to sweep with one straight spatula stroke (`push`) through the open
side into a slot of a pattern: two lanes at y = +-0.04, plus a channel at y = 0 between them, one
or two layers deep; a block goes as deep as its stroke can take it without touching a block
already in the zone (the blade, 6 cm wide, stops behind blocks beside the lane; the 2.5 cm block
runs on between them). A stroke is planned only if the corridors swept by the blade (from where
it is lowered to where it stops) and by the block are clear of every other block and of the bars,
with margins; the order of blocks and their slots are searched for depth first, from the current
scene at every step (closed loop). Where no such plan exists (a block turned the wrong way for the
side of it that is clear, or whose stroke would be too steep or blocked), the oracle takes two
strokes for one block (`staged_plan`): the first sets it up square in front of the open side.

Two properties of the shared primitives shape the strokes (see the report of this task):

- the spatula's 8 mm rod runs down to the blade's lower edge and stands 3 mm proud of the 1 cm
  blade over |y| < 6.2 mm: a block pushed with the blade's middle meets the rod first and ends
  turned ~12 degrees and up to ~1 cm to the side. The oracle pushes with the blade's outer part
  (`edge_offset`), on the side that the block is turned away from (a block met turned by phi
  pivots about the corner that meets the blade, towards the blade's middle; the other way it
  slides off the blade's end), which leaves the block square to the blade; the sideways shift
  of that pivot is predicted and aimed off (`stroke_shift`);
- mplib's screw motions drift sideways (a few mm over a 15 cm angled stroke): it is compensated
  (`StrokeModel`), and the planning margins cover the rest.

Everything here but `SweepOracle` is pure numpy.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from dataclasses import dataclass

import numpy as np

from cotd_maniskill.primitives import primitive_action
from cotd_maniskill.spatula import BLADE_SIZE
from cotd_maniskill.workspace import WORKSPACE
from tasks.base import POSITION_TOLERANCE
from tasks.geometry import Box, boxes_overlap, perpendicular, segment_box
from tasks.sweep_without_exceeding.scene import (
    BLOCK_HALF,
    X_OPEN,
    Y_INNER,
    ZONE_DEPTH_MAX,
    Layout,
    block_box,
    block_extent,
)

BLADE_HALF_THICK = BLADE_SIZE[0] / 2  # 0.005
BLADE_HALF_WIDTH = BLADE_SIZE[1] / 2  # 0.030
ROD_RADIUS = 0.008  # the spatula's rod (cotd_maniskill/spatula.py; see the module docstring)
#: The rod stands proud of the blade's faces where |y| < ROD_BUMP on them; an "edge" push keeps
#: the block's nearer corner this much clear of it (so the blade's centre is ROD_BUMP + the
#: block's half extent across the stroke + EDGE_CLEARANCE from the block's centre).
ROD_BUMP = float(np.sqrt(ROD_RADIUS ** 2 - BLADE_HALF_THICK ** 2))  # 6.2 mm
EDGE_CLEARANCE = 0.001
PUSH_CLEARANCE = 0.01  # the blade is lowered this far behind the block
MIN_TRAVEL = 0.003  # shortest stroke of a block (a nudge further into the zone)
SQUARING_TRAVEL = 0.02  # a turned block is square to the blade within this much travel
LATERAL_SLACK = 0.003  # the blade's path wanders this much sideways (mplib's screw motions)
ROD_EXTRA = 0.0025  # a centred push leaves the block this much further (rod + turned block)

# The slots the oracle fills, in this order; each block goes as deep as its stroke can take it
# without touching blocks already in the zone.
LANE = 0.04
# (lane, layer, nested): a nested block runs on past the blade, which stops behind the blocks
# beside its lane (a channel block between two lanes, or a lane block beside the centre one).
_L0, _R0, _L1, _R1 = (LANE, 0, False), (-LANE, 0, False), (LANE, 1, False), (-LANE, 1, False)
LANE_PATTERNS = {1: ((0.0, 0, False),), 2: (_L0, _R0), 3: (_L0, _R0, (0.0, 0, True)), 4: (_L0, _R0, _L1, _R1),
                 5: (_L0, _R0, (0.0, 0, True), _L1, _R1), 6: (_L0, _R0, (0.0, 0, True), _L1, _R1, (0.0, 1, True))}
L3_LANE_PATTERNS = {1: ((0.0, 0, False),), 2: (_L0, _R0), 3: ((0.0, 0, False), (LANE, 0, True), (-LANE, 0, True))}
#: When sampling, a stroke may stop this much short of its slot's nominal depth (blocks turned
#: with the stroke reach back further than square ones).
NOMINAL_SLACK = 0.008
FRONT_MARGIN = 0.011  # the deepest blocks' leading faces stay this far short of the line
REAR_MARGIN = 0.003  # a block's rear face ends this far inside the open side
NOMINAL_LAYER_GAP = 0.008  # between layers of blocks (for the capacity; the oracle adapts)
SIDE_MARGIN = 0.004  # a block's footprint keeps this far from the side bars
L3_FRONT_MARGIN = 0.0055  # L3: leading faces aimed this far short of the line ...
L3_FRONT_MIN = 0.0135  # ... and no farther than this from it
# The zone's depth (open side to the line's near edge): VIMA-Bench's range scaled to the
# rectangle (the line at 25-60 % of the base's depth), deeper when two layers must fit.
ZONE_DEPTH_RANGE = (0.048, 0.090)
#: Zone depth range (metres) per number of blocks to sweep (non-L3).
ZONE_DEPTH_FOR = {1: ZONE_DEPTH_RANGE, 2: ZONE_DEPTH_RANGE, 3: (0.052, 0.090), 4: (0.088, ZONE_DEPTH_MAX),
                  5: (0.092, ZONE_DEPTH_MAX), 6: (0.096, ZONE_DEPTH_MAX)}
#: Sideways shift of a block turned by phi (relative to the blade) when the blade squares it:
#: the block pivots about the corner it is met at, towards the blade's middle if the blade sits
#: on the side the block is turned away from (the only side allowed beyond PHI_EITHER_SIDE; the
#: other way it slides off the blade's end). Measured: about PIVOT_FACTOR of the pure pivot
#: (plus the blade's drift, `StrokeModel`).
PIVOT_FACTOR = 0.6
PHI_EITHER_SIDE = np.deg2rad(12)
#: Edge pushes only for blocks met at most this far from square (beyond, the corner meets the
#: blade first and the block may spin off the blade's end): when sampling, at run time.
PHI_MAX_SAMPLE = np.deg2rad(20)
PHI_MAX_RUN = np.deg2rad(24)

# Planning margins: blocks that are still where they started (sampling: large, so that a
# stroke's sideways error cannot graze them; oracle at run time: small), blocks in the zone, bars.
SAMPLE_MARGIN = 0.012
RUN_MARGIN = 0.004
ZONE_MARGIN = 0.003
SAMPLE_ZONE_MARGIN = 0.007
BAR_MARGIN = 0.003
MAX_STROKE_ANGLE = np.deg2rad(32)
L3_MAX_STROKE_ANGLE = np.deg2rad(20)  # L3: straighter, so that blocks end square to the line
DEPTH_RESOLUTION = 0.002  # of the search for the deepest clear stroke
SEARCH_BUDGET = 3000  # stroke evaluations per plan search
#: The two-stroke approach, when no plan of single strokes exists (`staged_plan`): a first
#: stroke sets a block up square in front of the open side, its leading face this far short of
#: it (the other blocks' strokes may need the room nearer the rectangle), so that the second
#: stroke meets it nearly square (the blade on either side of it) and runs nearly straight.
STAGING_GAPS = (0.04, 0.07)
STAGING_CLEARANCE = 0.01  # a staged block's footprint stays this far short of the open side
STAGING_BUDGET = 300  # stroke evaluations per search for the rest of a staged plan
SLOT_BRANCHING = 3  # the search tries the next this many free slots (in pattern order) at each step


@dataclass(frozen=True)
class StrokeModel:
    """Where a stroke leaves its block, beyond the pivot: the blade's path drifts sideways
    (mplib's screw motions) by drift_per_rad_m per radian of stroke angle per metre of stroke
    plus lateral_bias; the block ends min(along_bias_max, along_bias * |angle|) beyond where the
    blade leaves it (proportionally less on strokes shorter than along_bias_length)."""

    drift_per_rad_m: float
    lateral_bias: float = 0.0
    along_bias: float = 0.0
    along_bias_max: float = 0.0
    along_bias_length: float = 0.08

    def overshoot(self, ang: float, length: float) -> float:
        return min(self.along_bias_max, self.along_bias * abs(ang)) * min(1.0, length / self.along_bias_length)


#: The oracle's model, fitted to 255 of its strokes (angles up to 33 degrees, L1 and L3): the
#: landings' sideways error has sd 1.3 mm (at most 5 mm) and no bias; along the stroke the block
#: ends where the blade leaves it (mean -0.1 mm, sd 0.7 mm).
RUN_MODEL = StrokeModel(drift_per_rad_m=0.045)
#: The episode sampler's model, the one its episodes were first sampled with (kept so that a
#: seed's scene stays the same; the sampler's margins are wide enough for the difference). It
#: predicts an overshoot at an angle that blocks do not show (they end 1.5-3.6 mm short of it)
#: and a drift about 1.5 times too large (up to ~5 mm off at 30 degrees).
SAMPLE_MODEL = StrokeModel(drift_per_rad_m=0.07, lateral_bias=-0.001, along_bias=0.012, along_bias_max=0.0035)


@dataclass
class Slot:
    lane: float  # the block's centre, rectangle frame y
    front_max: float  # deepest leading face allowed, rectangle frame x
    front_min: float  # shallowest
    max_angle: float = MAX_STROKE_ANGLE  # steepest stroke (from +x) into it
    nominal_min: float | None = None  # shallowest when sampling (the pattern's depth, less slack)
    nominal: float | None = None  # the pattern's leading face (square blocks, nominal margins)
    staging: bool = False  # a spot in front of the open side, not in the zone (`staged_plan`)


@dataclass
class Stroke:
    block: str
    slot: int  # index into the slot pattern
    pose0: np.ndarray
    pose1: np.ndarray
    target: np.ndarray  # where the block's centre should end (world)
    yaw: float  # the block's expected final yaw
    offset: float  # lateral offset of the blade's centre from the block's line
    corridors: tuple[Box, ...]  # blade and block swept areas (world)

    def action(self) -> dict:
        return primitive_action(self.pose0, 0.0, self.pose1, 0.0)


def pattern_slots(layout: Layout, k: int, l3: bool) -> list[Slot]:
    """The oracle's slots for k blocks in an episode's layout, in their preferred order."""
    # shallowest leading faces: of a square block (a stroke's own angle may ask for deeper, see
    # `_plan_with_offset`); when sampling, of a block turned by any stroke angle
    square_rear = X_OPEN + REAR_MARGIN + 2 * BLOCK_HALF
    rear = X_OPEN + REAR_MARGIN + 2 * block_extent(MAX_STROKE_ANGLE)
    if l3:
        front = layout.line_near - L3_FRONT_MARGIN
        lowest = layout.line_near - L3_FRONT_MIN
        return [Slot(y, front, lowest, L3_MAX_STROKE_ANGLE, lowest, front) for y, _, _ in L3_LANE_PATTERNS[k]]
    # the pack sits in the middle of the depth it does not need
    need = ZONE_DEPTH_FOR[k][0] if k > 2 else rear - X_OPEN + FRONT_MARGIN
    front = layout.line_near - FRONT_MARGIN - max(0.0, layout.zone_depth - need) / 2
    shallowest, shallowest_sampled = min(square_rear, front), min(rear, front)
    out = []
    for y, layer, nested in LANE_PATTERNS[k]:
        nominal = front - layer * (2 * BLOCK_HALF + SAMPLE_ZONE_MARGIN) - (SAMPLE_ZONE_MARGIN if nested else 0.0)
        out.append(Slot(y, front, shallowest, MAX_STROKE_ANGLE, max(shallowest_sampled, nominal - NOMINAL_SLACK),
                        nominal))
    return out


@dataclass
class BlockState:
    name: str
    xy: np.ndarray
    yaw: float


def _wrap_quarter(a: float) -> float:
    """An angle modulo the square's quarter turn, in [-pi/4, pi/4)."""
    return float((a + np.pi / 4) % (np.pi / 2) - np.pi / 4)


def edge_offset(phi: float) -> float:
    """|s| of an edge push for a block met turned by phi."""
    return ROD_BUMP + block_extent(phi) + EDGE_CLEARANCE


def stroke_shift(phi: float, s: float, ang: float, length: float, model: StrokeModel = RUN_MODEL) -> float:
    """Predicted sideways shift (along the stroke's left normal) of the block's end point from
    the stroke's line: the pivot as the blade (its centre s along the normal from the block)
    squares a block met turned by phi (modulo a quarter turn), and the blade's drift."""
    phi = _wrap_quarter(phi)
    pivot = 0.0
    if s != 0.0:
        pivot = -np.sign(phi) * BLOCK_HALF * (1 - np.cos(phi) + abs(np.sin(phi))) * PIVOT_FACTOR
    return float(pivot + model.drift_per_rad_m * ang * length + model.lateral_bias)


def _aim(layout: Layout, b: np.ndarray, front: float, lane: float, shift_of):
    """For a leading face at `front` in `lane`: the block's final centre t, the point the stroke
    aims at (t less the predicted sideways shift), the stroke's direction d and its angle."""
    cx, cy = float(layout.center[0]), float(layout.center[1])
    bx, by = float(b[0]), float(b[1])
    tx, ty = cx + front - BLOCK_HALF, cy + lane
    for it in range(4):  # the centre depends on the stroke's direction (the block turns with it)
        vx, vy = tx - bx, ty - by
        dist = math.hypot(vx, vy)
        if dist < MIN_TRAVEL:
            return None
        dx, dy = vx / dist, vy / dist
        sh = shift_of(math.atan2(dy, dx), dist)
        ax, ay = tx + sh * dy, ty - sh * dx  # t - shift * perp(d)
        dist = math.hypot(ax - bx, ay - by)
        dx, dy = (ax - bx) / dist, (ay - by) / dist
        ang = math.atan2(dy, dx)
        if it < 3:
            tx = cx + front - BLOCK_HALF * (abs(dx) + abs(dy))
    return np.array([tx, ty]), np.array([ax, ay]), np.array([dx, dy]), float(ang)


def plan_stroke(layout: Layout, blk: BlockState, slot: Slot, others: list[BlockState],
                inside: set[str], margin_out: float, offsets=None, centred: bool = False,
                phi_max: float = PHI_MAX_SAMPLE, margin_in: float = SAMPLE_ZONE_MARGIN,
                adapt_any: bool = False, sampling: bool = False) -> Stroke | None:
    """A stroke that takes `blk` into `slot` as deep as the slot and the blocks already in the
    zone allow, or None if every such stroke would be blocked. Only a block in the zone makes
    the stroke stop short of the slot's front_max (unless `adapt_any`), and when `sampling` by
    no more than the pattern's depth for the slot allows."""
    obstacles = [(o, block_box(o.xy, o.yaw), margin_in if o.name in inside else margin_out, o.name in inside)
                 for o in others if o.name != blk.name]
    if offsets is None:
        # Edge pushes, the blade on the side the block is turned away from (either side when it
        # is nearly square, the rectangle's middle first); a centred push, whose rod turns the
        # block, only when asked for.
        tl = layout.world((slot.front_max - BLOCK_HALF, slot.lane)) - blk.xy
        phi = _wrap_quarter(blk.yaw - float(np.arctan2(tl[1], tl[0])))
        size = edge_offset(phi)
        inward = -np.sign(slot.lane) if abs(slot.lane) > 1e-6 else 1.0
        if abs(phi) <= PHI_EITHER_SIDE:
            offsets = (inward * size, -inward * size)
        else:
            offsets = (-np.sign(phi) * size,)
        offsets += ((0.0,) if centred else ())
    for s in offsets:
        st = _plan_with_offset(layout, blk, slot, obstacles, float(s), phi_max, adapt_any, sampling)
        if st is not None:
            return st
    return None


def _plan_with_offset(layout: Layout, blk: BlockState, slot: Slot, obstacles, s: float, phi_max: float,
                      adapt_any: bool = False, sampling: bool = False) -> Stroke | None:
    """The deepest stroke (leading face between the slot's front_min and front_max) with the
    blade's centre `s` to the left of the block's line; None if even the shallowest is blocked.
    `sampling`: as the episode sampler plans (its depths and its stroke model)."""
    model = SAMPLE_MODEL if sampling else RUN_MODEL

    def build(front: float):
        return _build_stroke(layout, blk, slot.lane, front, obstacles, s, phi_max, slot.max_angle, model,
                             slot.staging)

    best = build(slot.front_max)
    if isinstance(best, Stroke):
        return best
    if best is not BLOCKED_IN_ZONE and not adapt_any:
        return None
    lo = slot.nominal_min if sampling and slot.nominal_min is not None else slot.front_min
    # a block turned with the stroke reaches further back: its shallowest front is deeper
    aimed = _aim(layout, blk.xy, lo, slot.lane, lambda ang, length: stroke_shift(blk.yaw - ang, s, ang, length, model))
    if aimed is not None:
        lo = max(lo, X_OPEN + REAR_MARGIN + 2 * block_extent(aimed[3]) + 1e-6)
    best = build(lo)
    if not isinstance(best, Stroke):
        return None
    hi = slot.front_max
    while hi - lo > DEPTH_RESOLUTION:  # deeper is blocked by a block already in the zone
        mid = (lo + hi) / 2
        st = build(mid)
        if not isinstance(st, Stroke):
            hi = mid
        else:
            lo, best = mid, st
    return best


BLOCKED_IN_ZONE = object()  # _build_stroke: the stroke would touch a block already in the zone


def _build_stroke(layout: Layout, blk: BlockState, lane: float, front: float, obstacles, s: float,
                  phi_max: float, max_angle: float = MAX_STROKE_ANGLE, model: StrokeModel = RUN_MODEL,
                  staging: bool = False):
    """The stroke that leaves the block's leading face at `front` in `lane`, if it is clear:
    a Stroke, BLOCKED_IN_ZONE, or None (blocked otherwise). The block ends in the zone, or with
    `staging` clear in front of the open side."""
    b = blk.xy
    extra = ROD_EXTRA if s == 0.0 else 0.0

    def shift_of(ang, length):
        return stroke_shift(blk.yaw - ang, s, ang, length, model)

    aimed = _aim(layout, b, front, lane, shift_of)
    if aimed is None:
        return None
    t, aim, d, ang = aimed
    if abs(ang) > max_angle:
        return None
    tl = layout.local(t)
    e = block_extent(ang)
    if staging:
        if tl[0] + e > X_OPEN - STAGING_CLEARANCE:
            return None
    elif (tl[0] - e < X_OPEN + REAR_MARGIN - 1e-6 or tl[0] + e > layout.line_near - 1e-6
            or abs(tl[1]) + e > Y_INNER - SIDE_MARGIN):
        return None
    n = perpendicular(d)
    h0 = block_extent(blk.yaw - ang)
    phi = _wrap_quarter(blk.yaw - ang)
    if s != 0.0 and (abs(phi) > phi_max or (abs(phi) > PHI_EITHER_SIDE + np.deg2rad(2) and s * phi > 0)):
        return None
    along = float((t - b) @ d)
    shift = shift_of(ang, along)
    end = b + along * d  # where the stroke's line is abreast of the block's end
    pose0 = b + s * n - (h0 + BLADE_HALF_THICK + PUSH_CLEARANCE) * d
    pose1 = end + s * n - (BLOCK_HALF + BLADE_HALF_THICK + extra + model.overshoot(ang, along)) * d
    if not (WORKSPACE.contains(pose0, 0.001) and WORKSPACE.contains(pose1, 0.001)):
        return None
    # the block: turned as it starts until the blade squares it (and shifts it sideways), then
    # square on the stroke's line shifted by that much
    squaring = segment_box(b - h0 * d, b + (h0 + SQUARING_TRAVEL) * d, h0 + abs(shift))
    block_path = segment_box(b + shift * n, t + BLOCK_HALF * d, BLOCK_HALF + LATERAL_SLACK)
    blade = segment_box(pose0 - BLADE_HALF_THICK * d, pose1 + BLADE_HALF_THICK * d,
                        BLADE_HALF_WIDTH + LATERAL_SLACK)
    final = block_box(t, ang)
    for bar in layout.bars:
        if (boxes_overlap(block_path.grown(BAR_MARGIN), bar) or boxes_overlap(blade.grown(BAR_MARGIN), bar)
                or boxes_overlap(squaring.grown(BAR_MARGIN), bar)):
            return None
    blocked = None
    for o, sq, m, in_zone in obstacles:
        if (boxes_overlap(blade.grown(m), sq) or boxes_overlap(block_path.grown(m), sq)
                or boxes_overlap(final.grown(m), sq) or boxes_overlap(squaring.grown(m), sq)):
            if not in_zone:
                return None
            blocked = BLOCKED_IN_ZONE
    if blocked is not None:
        return blocked
    return Stroke(blk.name, -1, pose0, pose1, t, ang, s, (blade, block_path, squaring))


def search_plan(layout: Layout, blocks: dict[str, BlockState], candidates: list[str], n_picks: int,
                slots: list[Slot], free: list[int], inside: set[str], margin_out: float,
                forced: frozenset[str] = frozenset(), variants: bool = False,
                banned: frozenset = frozenset(), preferred: list[tuple[str, int]] | None = None,
                budget: int = SEARCH_BUDGET, phi_max: float = PHI_MAX_SAMPLE,
                margin_in: float = SAMPLE_ZONE_MARGIN, deepest: float | None = None,
                sampling: bool = False) -> list[Stroke] | None:
    """Depth-first search for n_picks strokes (blocks from `candidates`, every `forced` one among
    them) into the `free` slots, each stroke planned on the scene its predecessors leave."""
    counter = [budget]
    preferred = list(preferred or [])
    memo: dict = {}  # a stroke depends on its block, its slot and the blocks already in the zone

    def slot_variants(i: int):
        yield slots[i]
        if variants:
            sl = slots[i]
            for dy in (0.006, -0.006, 0.012, -0.012):
                yield dataclasses.replace(sl, lane=sl.lane + dy)
            if deepest is not None and deepest > sl.front_max:  # e.g. a block left sticking out
                for dy in (0.0, 0.006, -0.006):
                    yield dataclasses.replace(sl, lane=sl.lane + dy, front_max=deepest)

    def rec(state: dict[str, BlockState], cands: list[str], picks: int, free: list[int],
            inside: set[str], depth: int):
        if picks == 0:
            return [] if not (forced & set(cands)) else None
        n_forced_left = len(forced & set(cands))
        if n_forced_left > picks:
            return None
        pairs = []
        for i in free[:SLOT_BRANCHING]:
            for c in sorted(cands, key=lambda c: _approach_cost(layout, state[c], slots[i])):
                pairs.append((c, i))
        if depth < len(preferred):
            pref = preferred[depth]
            pairs.sort(key=lambda p: p != pref)
        for c, i in pairs:
            if n_forced_left == picks and c not in forced:
                continue
            sig = tuple(sorted((n, *np.round(state[n].xy, 5).tolist(), round(state[n].yaw, 4)) for n in inside))
            for sl in slot_variants(i):
                key = (c, sl.lane, sl.front_max, sl.front_min, sl.max_angle, sl.nominal_min, sig)
                if key in memo:
                    st = memo[key]
                else:
                    if counter[0] <= 0:
                        return None
                    counter[0] -= 1
                    st = memo[key] = plan_stroke(layout, state[c], sl, list(state.values()), inside, margin_out,
                                                 centred=variants, phi_max=phi_max, margin_in=margin_in,
                                                 adapt_any=variants, sampling=sampling)
                if st is None or stroke_key(st) in banned:
                    continue
                st = dataclasses.replace(st, slot=i)
                new_state = dict(state)
                new_state[c] = BlockState(c, st.target, st.yaw)
                rest = rec(new_state, [x for x in cands if x != c], picks - 1, [j for j in free if j != i],
                           inside | {c}, depth + 1)
                if rest is not None:
                    return [st] + rest
        return None

    return rec(dict(blocks), list(candidates), n_picks, list(free), set(inside), 0)


def stroke_key(st: Stroke) -> tuple:
    return (st.block, *np.round(st.pose0, 3).tolist(), *np.round(st.pose1, 3).tolist())


def _approach_cost(layout: Layout, blk: BlockState, slot: Slot) -> float:
    """How awkward a stroke from the block to the slot is (angle first, then length)."""
    t = layout.world((slot.front_max - BLOCK_HALF, slot.lane))
    v = t - blk.xy
    return abs(np.arctan2(v[1], v[0])) + 0.5 * float(np.linalg.norm(v))



def pattern_capacity() -> int:
    """The most blocks the zone holds in the oracle's patterns. Each block needs a corridor of
    its own, as wide as the 6 cm blade, into a layer: a layer holds two lanes (13.4 cm / 6 cm)
    plus one block in the channel between them (the blade stops behind the two, the block runs
    on between them); the deepest zone (the line against the back bar) holds two such layers of
    blocks turned by up to the steepest stroke angle."""
    lanes = int((2 * (Y_INNER - SIDE_MARGIN)) // (2 * BLADE_HALF_WIDTH))
    channel = 2 * (LANE - BLOCK_HALF) - 2 * (SAMPLE_ZONE_MARGIN + LATERAL_SLACK) >= 2 * BLOCK_HALF
    deep = 2 * block_extent(MAX_STROKE_ANGLE)
    layers = int((ZONE_DEPTH_MAX - FRONT_MARGIN - REAR_MARGIN + NOMINAL_LAYER_GAP) // (deep + NOMINAL_LAYER_GAP))
    return min((lanes + int(channel)) * layers, max(LANE_PATTERNS))


class SweepOracle:
    """The closed-loop oracle of one env: at every step, a plan for the blocks still to sweep
    from the current scene (its first stroke is the action). It remembers the strokes that left
    every block where it was (the primitive failed) and does not try them again."""

    def __init__(self, env):
        self.env = env
        self.reset()

    def reset(self):
        """Forget the episode's strokes (a new episode, or a restored scene)."""
        self.banned: set = set()
        self.last = None  # (stroke key, block positions before it) of the last action

    def blocks(self) -> dict[str, BlockState]:
        """Every block's state now."""
        g = self.env.block_states()
        return {n: BlockState(n, g["xy"][i].copy(), float(g["yaw"][i])) for i, n in enumerate(self.env.block_names)}

    def plan(self, blocks: dict[str, BlockState], banned: frozenset = frozenset()) -> list[Stroke] | None:
        """`plan_next` from the scene `blocks` (no side effects: `SweepWithoutExceeding.subprompt`
        reads it too)."""
        env = self.env
        f = env.zone_flags(env.block_states())
        names = env.block_names
        return plan_next(env.layout, blocks, {n for i, n in enumerate(names) if f["in_zone"][i]},
                         {n for i, n in enumerate(names) if f["lined_up"][i]}, env.target_names,
                         env.num_to_sweep, env.level == "L3", banned,
                         [(s["block"], s["slot"]) for s in env.episode.extra["plan"]])

    def next_action(self) -> dict | None:
        env = self.env
        info = env.evaluate()
        if bool(info["success"][0]) or bool(info["fail"][0]):
            return None
        blocks = self.blocks()
        # a stroke that left every block where it was (the primitive failed) is not tried again
        if self.last is not None:
            key, before = self.last
            moved = max(np.linalg.norm(blocks[n].xy - xy) for n, xy in before.items())
            if moved < 0.002:
                self.banned.add(key)
        plan = self.plan(blocks, frozenset(self.banned))
        if not plan:
            self.last = None
            return None
        st = plan[0]
        self.last = (stroke_key(st), {n: b.xy.copy() for n, b in blocks.items()})
        return st.action()


def plan_next(layout: Layout, blocks: dict[str, BlockState], in_zone: set[str], lined_up: set[str],
              target_names: list[str], k: int, l3: bool, banned: frozenset = frozenset(),
              preferred: list[tuple[str, int]] = ()) -> list[Stroke] | None:
    """The oracle's plan from a scene (pure numpy): strokes for the targets still to sweep, the
    first of them the next action; None when there is nothing (more) to do or no stroke is clear."""
    targets_in = [n for n in target_names if n in in_zone]
    done = [n for n in targets_in if n in lined_up or not l3]
    forced = frozenset(n for n in targets_in if n not in done)
    picks = k - len(done)
    if picks <= 0:
        return None
    slots = pattern_slots(layout, k, l3)
    free = list(range(len(slots)))
    for n in done:  # the slots that swept blocks already hold
        if not free:
            break
        p = layout.local(blocks[n].xy)
        dists = [np.hypot(slots[i].nominal - BLOCK_HALF - p[0], slots[i].lane - p[1]) for i in free]
        j = int(np.argmin(dists))
        if dists[j] <= POSITION_TOLERANCE:
            free.pop(j)
    candidates = [n for n in target_names if n not in done]
    deepest = None if l3 else layout.line_near - FRONT_MARGIN
    preferred = [p for p in preferred if p[0] in candidates]
    search = dict(forced=forced, banned=banned, phi_max=PHI_MAX_RUN, margin_in=ZONE_MARGIN, deepest=deepest)
    for variants in (False, True):
        plan = search_plan(layout, blocks, candidates, picks, slots, free, in_zone, RUN_MARGIN, variants=variants,
                           preferred=preferred, **search)
        if plan is not None:
            return plan
    plan = staged_plan(layout, blocks, [c for c in candidates if c not in in_zone], picks, slots, free, in_zone,
                       candidates, **search)
    if plan is not None:
        return plan
    # no complete plan: make what progress one stroke can
    search["forced"] = forced if len(forced) <= 1 else frozenset()
    return search_plan(layout, blocks, candidates, 1, slots, free, in_zone, RUN_MARGIN, variants=True, **search)


def staged_plan(layout: Layout, blocks: dict[str, BlockState], to_stage: list[str], n_picks: int,
                slots: list[Slot], free: list[int], inside: set[str], candidates: list[str],
                banned: frozenset = frozenset(), **search) -> list[Stroke] | None:
    """The two-stroke approach: a plan whose first stroke sets a block (from `to_stage`) up in
    front of the open side, square and on the lane of one of the next free slots, and whose
    other n_picks strokes (`search_plan`, that block's into the slot tried first) follow."""
    for i in free[:SLOT_BRANCHING]:
        for c in sorted(to_stage, key=lambda c: _approach_cost(layout, blocks[c], slots[i])):
            # on the slot's lane, or on the way there from straight ahead of the block (a block
            # turned the wrong way for the side of it that is clear is squared by a straight stroke)
            y = float(layout.local(blocks[c].xy)[1])
            lanes = (slots[i].lane, (slots[i].lane + y) / 2, y)
            for lane, gap in itertools.product(lanes, STAGING_GAPS):
                spot = Slot(lane, X_OPEN - gap, X_OPEN - gap, staging=True)
                first = plan_stroke(layout, blocks[c], spot, list(blocks.values()), inside, RUN_MARGIN,
                                    phi_max=search["phi_max"], margin_in=search["margin_in"])
                if first is None or stroke_key(first) in banned:
                    continue
                staged = dict(blocks)
                staged[c] = BlockState(c, first.target, first.yaw)
                rest = search_plan(layout, staged, candidates, n_picks, slots, free, inside, RUN_MARGIN,
                                   banned=banned, preferred=[(c, i)], budget=STAGING_BUDGET, **search)
                if rest is not None:
                    return [first] + rest
    return None
