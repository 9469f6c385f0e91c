"""SweepWithoutExceeding-v1 (VIMA-Bench "visual constraints"): push small blocks into a
three-sided rectangle without letting any block cross the constraint line inside it.

Geometry, in the rectangle's frame (origin at its centre, +x towards its closed back side; the
rectangle always stands at yaw 0 with its open side towards the robot, so this frame is the
world frame shifted):

- the **region** is the inside of the three bars: x in [-0.060, 0.052], |y| <= 0.067;
- the constraint line is a 6 mm strip across the rectangle at x = `line_x`; its near edge is at
  `line_near = line_x - 0.003`;
- the **zone** is the part of the region between the open side and the line:
  x in [-0.060, line_near], |y| <= 0.067. A block is *in the zone* when its whole footprint
  (every corner of the cube) lies in it;
- a block has **exceeded the line** when its footprint overlaps the band from the line's near
  edge to the back of the rectangle (x >= line_near, |y| <= 0.075).

The oracle pushes each block to sweep with one straight spatula stroke (`push`) through the open
side into a slot of a pattern: two lanes at y = +-0.04, plus a channel at y = 0 between them, one
or two layers deep; a block goes as deep as its stroke can take it without touching a block
already in the zone (the blade, 6 cm wide, stops behind blocks beside the lane; the 2.5 cm block
runs on between them). A stroke is planned only if the corridors swept by the blade (from where
it is lowered to where it stops) and by the block are clear of every other block and of the bars,
with margins; the order of blocks and their slots are searched for depth first, from the current
scene at every step (closed loop). Episodes are sampled so that such a plan exists: the blocks to
sweep are placed one at a time, each where it has a clear stroke into the next slot and off the
corridors of the strokes before it; every other block is placed off all corridors.

Two properties of the shared primitives shape the strokes (see the report of this task):

- the spatula's 8 mm rod runs down to the blade's lower edge and stands 3 mm proud of the 1 cm
  blade over |y| < 6.2 mm: a block pushed with the blade's middle meets the rod first and ends
  turned ~12 degrees and up to ~1 cm to the side. The oracle pushes with the blade's outer part
  (`edge_offset`), on the side that the block is turned away from (a block met turned by phi
  pivots about the corner that meets the blade, towards the blade's middle; the other way it
  slides off the blade's end), which leaves the block square to the blade; the sideways shift
  of that pivot is predicted and aimed off (`stroke_shift`);
- mplib's screw motions drift sideways (a few mm over a 15 cm angled stroke) and the block
  overshoots a little at an angle: both are compensated, and the planning margins cover the rest.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import torch
from mani_skill.utils.registration import register_env

from cotd_maniskill.assets.shapes import SWEEP_ASSETS
from cotd_maniskill.spatula import BLADE_SIZE
from cotd_maniskill.tabletop_env import ObjectSpec
from cotd_maniskill.workspace import WORKSPACE
from tasks.base import AssetSpec, Episode, LongHorizonTask, primitive_action

# ----------------------------------------------------------------------------------------------
# public constants
# ----------------------------------------------------------------------------------------------
#: Position tolerance (xy, metres) for "an object is at a pose". No success rule of this task
#: compares poses (the zone rules are exact footprint tests); the oracle uses it to match swept
#: blocks to the slots of its pattern.
POSITION_TOLERANCE = 0.03
#: Yaw tolerance for "an object is at a pose" (modulo the shape's symmetry); no rule of this task
#: compares yaws, stated for uniformity with the other packs.
YAW_TOLERANCE = np.deg2rad(15.0)
#: L3 demand: every swept target's leading face within this distance of the line (not crossing).
LINE_UP_TOLERANCE = 0.015
#: VIMA-Bench's quantifiers; "any" = at least one, "all" = every target block.
QUANTIFIERS = ("any", "one", "two", "three", "all")
QUANTIFIER_VALUE = {"any": 1, "one": 1, "two": 2, "three": 3}
#: VIMA-Bench's default number of target blocks (and of distractors), sampled per episode.
DEFAULT_SIZE_PROBS = {1: 0.5, 2: 0.25, 3: 0.25}
#: A block counts as at rest below this speed (m/s) and this height above its resting z (m).
REST_SPEED = 0.02
REST_HEIGHT = 0.004
#: A block more than this above its resting height (carried, not pushed) counts neither as in
#: the region nor as crossing the line.
NEAR_TABLE = 0.02

PROMPT_TEMPLATE = "Sweep {quantifier} {object} into {bounds} without exceeding {constraint}."
PROMPT_TEMPLATE_L3 = ("Sweep {quantifier} {object} into {bounds} without exceeding {constraint}, "
                      "then line them up against {constraint}.")

# ----------------------------------------------------------------------------------------------
# geometry (from the asset library)
# ----------------------------------------------------------------------------------------------
_BLOCK = SWEEP_ASSETS["small_block"]
_RECT = SWEEP_ASSETS["three_sided_rectangle"]
_LINE = SWEEP_ASSETS["constraint_line"]

BLOCK_HALF = float(_BLOCK.footprint[0])  # 0.0125: half side of the cube
_BARS = []  # (centre (2,), half extents (2,)) of the rectangle's bars, rectangle frame
for _p in _RECT.part_arrays():
    _lo, _hi = _p[:, :2].min(0), _p[:, :2].max(0)
    _BARS.append(((_lo + _hi) / 2, (_hi - _lo) / 2))
X_OPEN = float(min(c[0] - h[0] for c, h in _BARS))  # -0.060: open side
X_BACK_OUTER = float(max(c[0] + h[0] for c, h in _BARS))  # 0.060
Y_OUTER = float(_RECT.footprint[1])  # 0.075
X_BACK_INNER, Y_INNER = (float(v) for v in _RECT.inner_half_extents)  # 0.052, 0.067
LINE_HALF = float(_LINE.footprint[0])  # 0.003: half the line's width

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
ZONE_DEPTH_MAX = X_BACK_INNER - 2 * LINE_HALF - X_OPEN  # the line against the back bar: 0.106
#: Zone depth range (metres) per number of blocks to sweep (non-L3).
ZONE_DEPTH_FOR = {1: ZONE_DEPTH_RANGE, 2: ZONE_DEPTH_RANGE, 3: (0.052, 0.090), 4: (0.088, ZONE_DEPTH_MAX),
                  5: (0.092, ZONE_DEPTH_MAX), 6: (0.096, ZONE_DEPTH_MAX)}
#: Sideways shift of a block turned by phi (relative to the blade) when the blade squares it:
#: the block pivots about the corner it is met at, towards the blade's middle if the blade sits
#: on the side the block is turned away from (the only side allowed beyond PHI_EITHER_SIDE; the
#: other way it slides off the blade's end). Measured: about PIVOT_FACTOR of the pure pivot,
#: plus a sideways drift of the blade's path (mplib's screw motions) of DRIFT_PER_RAD_M per
#: radian of stroke angle per metre of stroke and a constant LATERAL_BIAS; the block ends
#: ALONG_BIAS per radian of stroke angle beyond where the blade leaves it.
PIVOT_FACTOR = 0.6
PHI_EITHER_SIDE = np.deg2rad(12)
DRIFT_PER_RAD_M = 0.07
LATERAL_BIAS = -0.001
ALONG_BIAS = 0.012
ALONG_BIAS_MAX = 0.0035  # (measured up to 0.3 rad)
ALONG_BIAS_LENGTH = 0.08  # shorter strokes overshoot proportionally less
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
SLOT_BRANCHING = 3  # the search tries the next this many free slots (in pattern order) at each step
# The rectangle's centre range (world) and where target blocks start.
RECT_X_RANGE = (0.0, 0.04)
RECT_Y_RANGE = (-0.08, 0.08)
TARGET_Y_SPREAD = 0.11  # targets start within this of the rectangle's centre line
WS_MARGIN = 0.035  # blocks start this far inside the workspace edges
START_SEPARATION = 0.012  # between start footprints (discs), beyond touching
SPOT_TRIES = 200  # random spots tried per block before the layout is resampled
BEHIND_SLACK = 0.03  # a target swept later starts at most this much nearer than the one before


# ----------------------------------------------------------------------------------------------
# small 2-D geometry
# ----------------------------------------------------------------------------------------------
def _rot(a: float) -> np.ndarray:
    return np.array([np.cos(a), np.sin(a)])


def _perp(u: np.ndarray) -> np.ndarray:
    return np.array([-u[1], u[0]])


def _extent(rel_yaw: float, half: float = BLOCK_HALF) -> float:
    """Half extent of a square along a direction at `rel_yaw` from its axes."""
    return half * (abs(np.cos(rel_yaw)) + abs(np.sin(rel_yaw)))


@dataclass(frozen=True)
class Box:
    """An oriented rectangle: centre, unit first axis, half extents along (axis, perp)."""

    c: np.ndarray
    u: np.ndarray
    h: tuple[float, float]

    def grown(self, m: float) -> "Box":
        return Box(self.c, self.u, (self.h[0] + m, self.h[1] + m))


def overlap(a: Box, b: Box) -> bool:
    """Separating-axis test of two oriented rectangles (plain floats: called very often)."""
    aux, auy = float(a.u[0]), float(a.u[1])
    bux, buy = float(b.u[0]), float(b.u[1])
    dx, dy = float(b.c[0] - a.c[0]), float(b.c[1] - a.c[1])
    ah0, ah1, bh0, bh1 = a.h[0], a.h[1], b.h[0], b.h[1]
    cuu = abs(aux * bux + auy * buy)  # |a.u . b.u| = |a.v . b.v|
    cuv = abs(aux * -buy + auy * bux)  # |a.u . b.v| = |a.v . b.u|
    # axes a.u, a.v
    if abs(dx * aux + dy * auy) > ah0 + bh0 * cuu + bh1 * cuv:
        return False
    if abs(-dx * auy + dy * aux) > ah1 + bh0 * cuv + bh1 * cuu:
        return False
    # axes b.u, b.v
    if abs(dx * bux + dy * buy) > bh0 + ah0 * cuu + ah1 * cuv:
        return False
    if abs(-dx * buy + dy * bux) > bh1 + ah0 * cuv + ah1 * cuu:
        return False
    return True


def square(xy, yaw: float, half: float = BLOCK_HALF) -> Box:
    return Box(np.asarray(xy, float), _rot(yaw), (half, half))


def segment_box(p0, p1, half_width: float) -> Box:
    """The rectangle swept by a segment of `half_width` moved from p0 to p1 (p0 != p1)."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    d = p1 - p0
    length = float(np.linalg.norm(d))
    return Box((p0 + p1) / 2, d / length, (length / 2, half_width))


# ----------------------------------------------------------------------------------------------
# planning (pure numpy: used at sampling time and by the oracle)
# ----------------------------------------------------------------------------------------------
@dataclass
class Slot:
    lane: float  # the block's centre, rectangle frame y
    front_max: float  # deepest leading face allowed, rectangle frame x
    front_min: float  # shallowest
    max_angle: float = MAX_STROKE_ANGLE  # steepest stroke (from +x) into it
    nominal_min: float | None = None  # shallowest when sampling (the pattern's depth, less slack)
    nominal: float | None = None  # the pattern's leading face (square blocks, nominal margins)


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


class Layout:
    """The fixtures of an episode: the rectangle's centre (yaw 0) and the line's position."""

    def __init__(self, center, line_x: float):
        self.center = np.asarray(center, float)
        self.line_x = float(line_x)
        self.line_near = self.line_x - LINE_HALF
        self.bars = [Box(self.center + c, np.array([1.0, 0.0]), tuple(h)) for c, h in _BARS]

    def local(self, xy) -> np.ndarray:
        return np.asarray(xy, float) - self.center

    def world(self, xy) -> np.ndarray:
        return np.asarray(xy, float) + self.center

    @property
    def zone_depth(self) -> float:
        return self.line_near - X_OPEN

    def slots(self, k: int, l3: bool) -> list[Slot]:
        """The oracle's slots for k blocks, in their preferred order."""
        rear = X_OPEN + REAR_MARGIN + 2 * _extent(MAX_STROKE_ANGLE)  # shallowest, at any stroke angle
        if l3:
            front = self.line_near - L3_FRONT_MARGIN
            lowest = self.line_near - L3_FRONT_MIN
            return [Slot(y, front, lowest, L3_MAX_STROKE_ANGLE, lowest, front) for y, _, _ in L3_LANE_PATTERNS[k]]
        # the pack sits in the middle of the depth it does not need
        need = ZONE_DEPTH_FOR[k][0] if k > 2 else rear - X_OPEN + FRONT_MARGIN
        front = self.line_near - FRONT_MARGIN - max(0.0, self.zone_depth - need) / 2
        shallowest = min(rear, front)
        out = []
        for y, layer, nested in LANE_PATTERNS[k]:
            nominal = front - layer * (2 * BLOCK_HALF + SAMPLE_ZONE_MARGIN) - (SAMPLE_ZONE_MARGIN if nested else 0.0)
            out.append(Slot(y, front, shallowest, MAX_STROKE_ANGLE, max(shallowest, nominal - NOMINAL_SLACK), nominal))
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
    return ROD_BUMP + _extent(phi) + EDGE_CLEARANCE


def stroke_shift(phi: float, s: float, ang: float, length: float) -> float:
    """Predicted sideways shift (along the stroke's left normal) of the block's end point from
    the stroke's line: the pivot as the blade (its centre s along the normal from the block)
    squares a block met turned by phi (modulo a quarter turn), and the blade's drift."""
    phi = _wrap_quarter(phi)
    pivot = 0.0
    if s != 0.0:
        pivot = -np.sign(phi) * BLOCK_HALF * (1 - np.cos(phi) + abs(np.sin(phi))) * PIVOT_FACTOR
    return float(pivot + DRIFT_PER_RAD_M * ang * length + LATERAL_BIAS)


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
    obstacles = [(o, square(o.xy, o.yaw), margin_in if o.name in inside else margin_out, o.name in inside)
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
    blade's centre `s` to the left of the block's line; None if even the shallowest is blocked."""
    best = _build_stroke(layout, blk, slot.lane, slot.front_max, obstacles, s, phi_max, slot.max_angle)
    if isinstance(best, Stroke):
        return best
    if best is not BLOCKED_IN_ZONE and not adapt_any:
        return None
    lo = slot.nominal_min if sampling and slot.nominal_min is not None else slot.front_min
    best = _build_stroke(layout, blk, slot.lane, lo, obstacles, s, phi_max, slot.max_angle)
    if not isinstance(best, Stroke):
        return None
    hi = slot.front_max
    while hi - lo > DEPTH_RESOLUTION:  # deeper is blocked by a block already in the zone
        mid = (lo + hi) / 2
        st = _build_stroke(layout, blk, slot.lane, mid, obstacles, s, phi_max, slot.max_angle)
        if not isinstance(st, Stroke):
            hi = mid
        else:
            lo, best = mid, st
    return best


BLOCKED_IN_ZONE = object()  # _build_stroke: the stroke would touch a block already in the zone


def _build_stroke(layout: Layout, blk: BlockState, lane: float, front: float, obstacles, s: float,
                  phi_max: float, max_angle: float = MAX_STROKE_ANGLE):
    """The stroke that leaves the block's leading face at `front` in `lane`, if it is clear:
    a Stroke, BLOCKED_IN_ZONE, or None (blocked otherwise)."""
    b = blk.xy
    extra = ROD_EXTRA if s == 0.0 else 0.0

    def shift_of(ang, length):
        return stroke_shift(blk.yaw - ang, s, ang, length)

    aimed = _aim(layout, b, front, lane, shift_of)
    if aimed is None:
        return None
    t, aim, d, ang = aimed
    if abs(ang) > max_angle:
        return None
    tl = layout.local(t)
    e = _extent(ang)
    if (tl[0] - e < X_OPEN + REAR_MARGIN - 1e-6 or tl[0] + e > layout.line_near - 1e-6
            or abs(tl[1]) + e > Y_INNER - SIDE_MARGIN):
        return None
    n = _perp(d)
    h0 = _extent(blk.yaw - ang)
    phi = _wrap_quarter(blk.yaw - ang)
    if s != 0.0 and (abs(phi) > phi_max or (abs(phi) > PHI_EITHER_SIDE + np.deg2rad(2) and s * phi > 0)):
        return None
    along = float((t - b) @ d)
    shift = shift_of(ang, along)
    end = b + along * d  # where the stroke's line is abreast of the block's end
    pose0 = b + s * n - (h0 + BLADE_HALF_THICK + PUSH_CLEARANCE) * d
    overshoot = min(ALONG_BIAS_MAX, ALONG_BIAS * abs(ang)) * min(1.0, along / ALONG_BIAS_LENGTH)
    pose1 = end + s * n - (BLOCK_HALF + BLADE_HALF_THICK + extra + overshoot) * d
    if not (WORKSPACE.contains(pose0, 0.001) and WORKSPACE.contains(pose1, 0.001)):
        return None
    # the block: turned as it starts until the blade squares it (and shifts it sideways), then
    # square on the stroke's line shifted by that much
    squaring = segment_box(b - h0 * d, b + (h0 + SQUARING_TRAVEL) * d, h0 + abs(shift))
    block_path = segment_box(b + shift * n, t + BLOCK_HALF * d, BLOCK_HALF + LATERAL_SLACK)
    blade = segment_box(pose0 - BLADE_HALF_THICK * d, pose1 + BLADE_HALF_THICK * d,
                        BLADE_HALF_WIDTH + LATERAL_SLACK)
    final = square(t, ang)
    for bar in layout.bars:
        if (overlap(block_path.grown(BAR_MARGIN), bar) or overlap(blade.grown(BAR_MARGIN), bar)
                or overlap(squaring.grown(BAR_MARGIN), bar)):
            return None
    blocked = None
    for o, sq, m, in_zone in obstacles:
        if (overlap(blade.grown(m), sq) or overlap(block_path.grown(m), sq) or overlap(final.grown(m), sq)
                or overlap(squaring.grown(m), sq)):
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


# ----------------------------------------------------------------------------------------------
# the task
# ----------------------------------------------------------------------------------------------
@register_env("SweepWithoutExceeding-v1", max_episode_steps=20000)
class SweepWithoutExceeding(LongHorizonTask):
    """
    **Task Description:**
    VIMA-Bench's visual-constraints task, played with a spatula (`panda_spatula`, `push`
    primitive): "Sweep {quantifier} {object} into {bounds} without exceeding {constraint}."
    N small target blocks of one texture and N distractor blocks of another (all the 2.5 cm
    `small_block`) lie in front of a three-sided rectangle (the goal region, open towards the
    robot) with a constraint line across it; the zone is the part of the rectangle between its
    open side and the line. The quantifier says how many target blocks must end in the zone:
    any (at least one), one, two, three (only values <= N) or all. L3 adds a novel demand:
    "Sweep ... without exceeding {constraint}, then line them up against {constraint}." -- every
    swept target's leading face within 1.5 cm of the line. Primitive budget: 8 (VIMA-Bench), or
    horizon + 2 beyond; horizon = the number of blocks to sweep (1 for "any").

    **Randomizations:**
    - N (`size`, "num_blocks"): by default sampled per episode as VIMA-Bench does, 1 / 2 / 3 with
      p = 0.5 / 0.25 / 0.25 (conditioned on N >= the quantifier's value when `quantifier=` fixes
      it); `size=N` fixes it, 1 .. `max_size_that_fits()` = 6
    - the quantifier, uniformly among the valid ones (any, one, two if N >= 2, three if N >= 3,
      all; at L3 "all" only while N <= 3, the blocks one line holds), unless `quantifier=` fixes it
    - the target texture and the distractor texture (different) from the level's dragged
      textures, the rectangle's and the line's (different) from its base textures
    - the rectangle's centre uniformly in x [0.00, 0.04] m, y [-0.08, 0.08] m (yaw 0); the zone's
      depth uniformly in [4.8, 9.0] cm (VIMA-Bench's line at 25-60 % of the base), or, where two
      layers of blocks must fit, [8.8, 10.6] cm (4 to sweep), [9.2, 10.6] cm (5), [9.6, 10.6] cm (6)
    - the blocks to sweep, one at a time, uniformly in front of the open side (within 11 cm of
      its centre line, each at most 3 cm nearer than the one before) with a uniform yaw, where a
      clear stroke into the next slot exists that meets the block within 20 degrees of square and
      off the corridors of the strokes before it; the other targets there too, the distractors
      anywhere in the workspace outside the rectangle, all off every corridor

    **Success Conditions:**
    - exactly the requested number of target blocks (at least one for "any", N for "all") lie
      entirely in the zone at rest, and no block moves
    - L3: every target in the zone has its leading face within 1.5 cm of the line
    - failures (latched, `fail_<reason>` in info): `fail_distractor_in_region` (a distractor's
      footprint overlaps the rectangle's inside), `fail_crossed_line` (a block's footprint
      overlaps the line or the part of the rectangle beyond it), `fail_too_many` (more targets at
      rest in the zone than requested), `fail_off_workspace` (a block's centre leaves the
      workspace); blocks lifted more than 2 cm count for neither of the first two
    - info `lined_up`: every target in the zone is within 1.5 cm of the line (needed at L3 only)

    **Subgoals:**
    - one keyframe per stroke: after the i-th stroke i target blocks lie in the zone, in the
      oracle's pattern (lanes at y = +-4 cm first, then the channel between them, the deeper
      layer first; at L3 the centre first, then the lanes beside it, all against the line)
    """

    TASK_ID = "SweepWithoutExceeding-v1"
    ROBOT = "panda_spatula"
    SIZE_NAME = "num_blocks"
    SIZE_RANGE = (1, 8)
    PROMPT_TEMPLATE = PROMPT_TEMPLATE

    def __init__(self, *args, quantifier: str | None = None, level: str = "train", size: int | None = None,
                 **kwargs):
        self.quantifier = self.check_quantifier(quantifier, size, level)
        self._oracle_memory: dict = {}
        super().__init__(*args, level=level, size=size, **kwargs)

    # ------------------------------------------------------------------ validation
    @classmethod
    def max_size_that_fits(cls) -> int:
        """The most target blocks "all" can ask for: what the zone holds in the oracle's
        patterns. Each block needs a corridor of its own, as wide as the 6 cm blade, into a
        layer: a layer holds two lanes (13.4 cm / 6 cm) plus one block in the channel between
        them (the blade stops behind the two, the block runs on between them); the deepest zone
        (the line against the back bar) holds two such layers of blocks turned by up to the
        steepest stroke angle."""
        lanes = int((2 * (Y_INNER - SIDE_MARGIN)) // (2 * BLADE_HALF_WIDTH))
        channel = 2 * (LANE - BLOCK_HALF) - 2 * (SAMPLE_ZONE_MARGIN + LATERAL_SLACK) >= 2 * BLOCK_HALF
        deep = 2 * _extent(MAX_STROKE_ANGLE)
        layers = int((ZONE_DEPTH_MAX - FRONT_MARGIN - REAR_MARGIN + NOMINAL_LAYER_GAP) // (deep + NOMINAL_LAYER_GAP))
        return int(min((lanes + int(channel)) * layers, max(LANE_PATTERNS), cls.SIZE_RANGE[1]))

    @classmethod
    def check_quantifier(cls, quantifier: str | None, size: int | None, level: str = "train") -> str | None:
        if quantifier is None:
            return None
        if quantifier not in QUANTIFIERS:
            raise ValueError(f"{cls.TASK_ID}: unknown quantifier {quantifier!r}; valid quantifiers: "
                             f"{', '.join(QUANTIFIERS)}")
        size = cls.check_size(size)
        value = QUANTIFIER_VALUE.get(quantifier, 0)
        if size is not None and value > size:
            raise ValueError(f"{cls.TASK_ID}: quantifier {quantifier!r} asks for {value} blocks but there are "
                             f"only {cls.SIZE_NAME}={size} target blocks")
        if level == "L3" and quantifier == "all" and size is not None and size > max(L3_LANE_PATTERNS):
            raise ValueError(f"{cls.TASK_ID}: at L3 'all' blocks are lined up against the line, which holds "
                             f"at most {max(L3_LANE_PATTERNS)}; got {cls.SIZE_NAME}={size}")
        return quantifier

    # ------------------------------------------------------------------ episode
    def _sample_episode(self, rng: np.random.RandomState) -> Episode:
        l3 = self.level == "L3"
        if self.size is not None:
            n = self.size
        else:
            sizes = [s for s in sorted(DEFAULT_SIZE_PROBS)
                     if s >= QUANTIFIER_VALUE.get(self.quantifier or "any", 1)]
            p = np.array([DEFAULT_SIZE_PROBS[s] for s in sizes])
            n = int(sizes[rng.choice(len(sizes), p=p / p.sum())])
        if self.quantifier is not None:
            quantifier = self.quantifier
        else:
            valid = [q for q in QUANTIFIERS if QUANTIFIER_VALUE.get(q, 0) <= n]
            if l3 and n > max(L3_LANE_PATTERNS):
                valid.remove("all")
            quantifier = str(valid[rng.randint(len(valid))])
        k = n if quantifier == "all" else QUANTIFIER_VALUE[quantifier]
        if quantifier == "any":
            k = 1  # the oracle sweeps one

        dragged = list(self.partition.textures("dragged"))
        base = list(self.partition.textures("base"))
        tex_target = str(dragged[rng.randint(len(dragged))])
        others = [t for t in dragged if t != tex_target]
        tex_distractor = str(others[rng.randint(len(others))])
        tex_rect = str(base[rng.randint(len(base))])
        others = [t for t in base if t != tex_rect]
        tex_line = str(others[rng.randint(len(others))])

        targets = [f"target_{i}" for i in range(n)]
        distractors = [f"distractor_{i}" for i in range(n)]
        for attempt in range(500):
            sampled = self._sample_layout(rng, n, k, l3, targets, distractors)
            if sampled is not None:
                break
        else:
            raise RuntimeError(f"{self.TASK_ID}: no layout with a clear stroke plan for N={n}, k={k}")
        layout, poses, plan = sampled

        objects = ([ObjectSpec("small_block", tex_target, t) for t in targets]
                   + [ObjectSpec("small_block", tex_distractor, d) for d in distractors]
                   + [ObjectSpec("three_sided_rectangle", tex_rect, "bounds"),
                      ObjectSpec("constraint_line", tex_line, "constraint")])
        roles = {**{t: "target" for t in targets}, **{d: "distractor" for d in distractors},
                 "bounds": "region", "constraint": "constraint"}
        poses["bounds"] = (float(layout.center[0]), float(layout.center[1]), 0.0)
        poses["constraint"] = (float(layout.center[0] + layout.line_x), float(layout.center[1]), 0.0)
        cx, cy = (float(v) for v in WORKSPACE.center)
        assets = {
            "object": AssetSpec("object", {targets[0]: (cx, cy, 0.0)}),
            "bounds": AssetSpec("object", {"bounds": (cx, cy, 0.0)}),
            "constraint": AssetSpec("object", {"constraint": (cx, cy, 0.0)}),
        }
        extra = {
            "num_blocks": n, "quantifier": quantifier, "num_to_sweep": k,
            "rect_center": layout.center.tolist(), "line_x": layout.line_x,
            "zone_depth": layout.zone_depth,
            "plan": [{"block": s.block, "slot": s.slot, "offset": s.offset,
                      "pose0": s.pose0.tolist(), "pose1": s.pose1.tolist()} for s in plan],
            "demand": "line_up" if l3 else None,
            "textures": {"target": tex_target, "distractor": tex_distractor, "bounds": tex_rect,
                         "constraint": tex_line},
        }
        return Episode(objects=objects, roles=roles, poses=poses,
                       template=PROMPT_TEMPLATE_L3 if l3 else PROMPT_TEMPLATE,
                       words={"quantifier": quantifier}, assets=assets, horizon=len(plan), extra=extra)

    def _sample_layout(self, rng, n: int, k: int, l3: bool, targets: list[str], distractors: list[str]):
        """One try at a layout: the rectangle and the line, then the targets to sweep one at a
        time, each where it has a clear stroke into the next slot (with the blocks before it
        already in the zone) and off the corridors of the strokes before it; then the other
        targets and the distractors off every corridor. None if a block found no spot."""
        center = np.array([rng.uniform(*RECT_X_RANGE), rng.uniform(*RECT_Y_RANGE)])
        lo, hi = ZONE_DEPTH_RANGE if l3 else ZONE_DEPTH_FOR[k]
        layout = Layout(center, X_OPEN + rng.uniform(lo, hi) + LINE_HALF)
        slots = layout.slots(k, l3)
        r = _extent(np.pi / 4)
        t_lo = np.array([WORKSPACE.x_min + WS_MARGIN, max(WORKSPACE.y_min + WS_MARGIN, center[1] - TARGET_Y_SPREAD)])
        t_hi = np.array([center[0] + X_OPEN - 0.05, min(WORKSPACE.y_max - WS_MARGIN, center[1] + TARGET_Y_SPREAD)])
        rect_box = Box(center + np.array([(X_OPEN + X_BACK_OUTER) / 2, 0.0]), np.array([1.0, 0.0]),
                       ((X_BACK_OUTER - X_OPEN) / 2 + 0.03, Y_OUTER + 0.03))
        placed: list[np.ndarray] = []
        blocks: dict[str, BlockState] = {}
        zone: dict[str, BlockState] = {}
        plan: list[Stroke] = []

        def free_spot(lo_, hi_, ok) -> BlockState | None:
            for _ in range(SPOT_TRIES):
                xy = rng.uniform(lo_, hi_)
                yaw = float(rng.uniform(-np.pi, np.pi))
                if any(np.linalg.norm(xy - p) < 2 * r + START_SEPARATION for p in placed):
                    continue
                sq = square(xy, yaw)
                if overlap(sq, rect_box) or any(overlap(c.grown(SAMPLE_MARGIN), sq) for s in plan for c in s.corridors):
                    continue
                if ok(xy, yaw):
                    return BlockState("", xy, yaw)
            return None

        for j, name in enumerate(targets[:k]):
            found: list[Stroke] = []

            def reaches(xy, yaw, name=name, j=j, found=found):
                st = plan_stroke(layout, BlockState(name, xy, yaw), slots[j], list(zone.values()), set(zone),
                                 SAMPLE_MARGIN, sampling=True)
                if st is not None:
                    found.append(dataclasses.replace(st, slot=j))
                return st is not None

            # the blocks swept first start nearest the rectangle, the later ones further back:
            # a stroke's corridor runs from its block towards the rectangle, away from the rest
            lo, hi = t_lo.copy(), t_hi.copy()
            if j == 0:
                lo[0] = t_hi[0] - (t_hi[0] - t_lo[0]) * min(1.0, 2.0 / k)
            else:
                hi[0] = min(t_hi[0], blocks[targets[j - 1]].xy[0] + BEHIND_SLACK)
            spot = free_spot(lo, hi, reaches)
            if spot is None:
                return None
            placed.append(spot.xy)
            blocks[name] = BlockState(name, spot.xy, spot.yaw)
            plan.append(found[-1])
            zone[name] = BlockState(name, found[-1].target, found[-1].yaw)
        for name in targets[k:]:
            spot = free_spot(t_lo, t_hi, lambda xy, yaw: True)
            if spot is None:
                return None
            placed.append(spot.xy)
            blocks[name] = BlockState(name, spot.xy, spot.yaw)
        for name in distractors:
            spot = free_spot(WORKSPACE.low + WS_MARGIN, WORKSPACE.high - WS_MARGIN, lambda xy, yaw: True)
            if spot is None:
                return None
            placed.append(spot.xy)
            blocks[name] = BlockState(name, spot.xy, spot.yaw)
        # the oracle's own search, from the start scene, must find this plan (or another)
        check = search_plan(layout, blocks, targets, k, slots, list(range(len(slots))), set(), SAMPLE_MARGIN,
                            preferred=[(s.block, s.slot) for s in plan], sampling=True)
        if check is None:
            return None
        poses = {name: (float(b.xy[0]), float(b.xy[1]), float(b.yaw)) for name, b in blocks.items()}
        return layout, poses, check


    def _initialize_task(self):
        ex = self.episode.extra
        self.layout = Layout(ex["rect_center"], ex["line_x"])
        self.num_to_sweep = int(ex["num_to_sweep"])
        self._targets = self.objects_with_role("target")
        self._distractors = self.objects_with_role("distractor")
        self._blocks = self._targets + self._distractors
        self._block_actors = [self.actor(n) for n in self._blocks]
        self._is_target = np.array([n in set(self._targets) for n in self._blocks])
        self._oracle_memory = {"banned": set(), "last": None}
        z = lambda: torch.zeros(1, dtype=torch.bool, device=self.device)  # noqa: E731
        self.task_state = {
            "fail_distractor_in_region": z(), "fail_crossed_line": z(), "fail_too_many": z(),
            "fail_off_workspace": z(),
            "num_swept": torch.zeros(1, dtype=torch.int32, device=self.device),
        }

    def set_state_dict(self, state: dict, env_idx: torch.Tensor = None):
        super().set_state_dict(state, env_idx)
        self._oracle_memory = {"banned": set(), "last": None}  # a restored scene: a fresh oracle

    def upright_pose(self, actor, xy, yaw: float, z: float | None = None):
        # The line is a 1 mm strip: lift it clear of the workspace mat (whose top is at 1 mm) so
        # that it is not lost to z-fighting, in the scene and in its prompt image.
        if z is None and self.object_info[actor.name].shape == "constraint_line":
            z = _LINE.rest_z() + 0.0012
        return super().upright_pose(actor, xy, yaw, z)

    # ------------------------------------------------------------------ evaluation
    def block_states(self) -> dict:
        """Privileged geometry of every block, as numpy arrays in `self._blocks` order."""
        if self.scene.gpu_sim_enabled:
            raw = torch.cat([a.pose.raw_pose for a in self._block_actors]).cpu().numpy().astype(np.float64)
            vel = torch.cat([a.linear_velocity for a in self._block_actors]).cpu().numpy().astype(np.float64)
        else:  # straight from the physx bodies: this runs after every control step
            poses = [a._objs[0].pose for a in self._block_actors]
            raw = np.array([[*ps.p, *ps.q] for ps in poses], dtype=np.float64)
            vel = np.array([a._bodies[0].linear_velocity for a in self._block_actors], dtype=np.float64)
        p, q = raw[:, :3], raw[:, 3:]  # q = wxyz
        w, x, y, zq = q.T
        rot = np.stack([
            np.stack([1 - 2 * (y * y + zq * zq), 2 * (x * y - w * zq), 2 * (x * zq + w * y)], -1),
            np.stack([2 * (x * y + w * zq), 1 - 2 * (x * x + zq * zq), 2 * (y * zq - w * x)], -1),
            np.stack([2 * (x * zq - w * y), 2 * (y * zq + w * x), 1 - 2 * (x * x + y * y)], -1),
        ], 1)  # (M, 3, 3)
        yaw = np.arctan2(rot[:, 1, 0], rot[:, 0, 0])
        corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * BLOCK_HALF
        world = p[:, None, :] + np.einsum("mij,kj->mki", rot, corners)  # (M, 8, 3)
        return {"xy": p[:, :2], "z": p[:, 2], "yaw": yaw, "corners": world[..., :2] - self.layout.center,
                "speed": np.linalg.norm(vel, axis=1)}

    def _zone_flags(self, g: dict) -> dict:
        lay = self.layout
        c = g["corners"]  # (M, 8, 2) rectangle frame
        in_zone = ((c[..., 0] >= X_OPEN) & (c[..., 0] <= lay.line_near) & (np.abs(c[..., 1]) <= Y_INNER)).all(1)
        # footprint overlaps: axis-aligned boxes vs the blocks' corner hulls (separating axes:
        # the box's axes and the block's own)
        lo, hi = c.min(1), c.max(1)
        in_region = _hull_overlaps_box(c, g["yaw"], lo, hi, (X_OPEN, -Y_INNER), (X_BACK_INNER, Y_INNER))
        crossed = _hull_overlaps_box(c, g["yaw"], lo, hi, (lay.line_near, -Y_OUTER), (X_BACK_OUTER, Y_OUTER))
        low = g["z"] <= _BLOCK.rest_z() + NEAR_TABLE  # not carried over the rectangle
        lead = c[..., 0].max(1)
        lined_up = lead >= lay.line_near - LINE_UP_TOLERANCE
        still = g["speed"] <= REST_SPEED
        at_rest = (g["z"] <= _BLOCK.rest_z() + REST_HEIGHT) & still
        ws = WORKSPACE
        off_ws = ((g["xy"][:, 0] < ws.x_min) | (g["xy"][:, 0] > ws.x_max) | (g["xy"][:, 1] < ws.y_min)
                  | (g["xy"][:, 1] > ws.y_max) | (g["z"] < -0.01))
        return {"in_zone": in_zone, "in_region": in_region & low, "crossed": crossed & low, "lined_up": lined_up,
                "at_rest": at_rest, "still": still, "off_ws": off_ws}

    def evaluate(self):
        # runs after every control step: the flags are computed as Python bools and the
        # tensors made once (per-flag tensor ops cost more than the geometry)
        g = self.block_states()
        f = self._zone_flags(g)
        tgt = self._is_target
        swept = f["in_zone"] & tgt & f["at_rest"]
        n_swept = int(swept.sum())
        st = self.task_state
        k = self.num_to_sweep
        any_q = self.episode.extra["quantifier"] == "any"
        now = {
            "fail_distractor_in_region": bool((f["in_region"] & ~tgt).any()),
            "fail_crossed_line": bool(f["crossed"].any()),
            "fail_too_many": (not any_q) and n_swept > k,
            "fail_off_workspace": bool(f["off_ws"].any()),
        }
        latched = {}
        for key, value in now.items():  # failures latch
            if value:
                st[key][0] = True
            latched[key] = bool(st[key][0])
        st["num_swept"][0] = n_swept
        fail = any(latched.values())
        enough = n_swept >= 1 if any_q else n_swept == k
        lined = bool((f["lined_up"] | ~(f["in_zone"] & tgt)).all())
        ok = enough and bool(f["still"].all()) and (lined or self.level != "L3") and not fail
        flags = torch.tensor([[ok, fail, *latched.values(), lined]], dtype=torch.bool, device=self.device)
        return {"success": flags[:, 0], "fail": flags[:, 1],
                **{key: flags[:, 2 + i] for i, key in enumerate(latched)}, "lined_up": flags[:, 6]}

    # ------------------------------------------------------------------ oracle
    def oracle_action(self) -> dict | None:
        info = self.evaluate()
        if bool(info["success"][0]) or bool(info["fail"][0]):
            return None
        g = self.block_states()
        f = self._zone_flags(g)
        l3 = self.level == "L3"
        blocks = {n: BlockState(n, g["xy"][i].copy(), float(g["yaw"][i])) for i, n in enumerate(self._blocks)}
        in_zone = {n for i, n in enumerate(self._blocks) if f["in_zone"][i]}
        targets_in = [n for n in self._targets if n in in_zone]
        done = [n for n in targets_in if f["lined_up"][self._blocks.index(n)] or not l3]
        forced = frozenset(n for n in targets_in if n not in done)
        k = self.num_to_sweep
        picks = k - len(done)
        if picks <= 0:
            return None
        slots = self.layout.slots(k, l3)
        free = list(range(len(slots)))
        for n in done:  # the slots that swept blocks already hold
            if not free:
                break
            p = self.layout.local(blocks[n].xy)
            dists = [np.hypot(slots[i].nominal - BLOCK_HALF - p[0], slots[i].lane - p[1]) for i in free]
            j = int(np.argmin(dists))
            if dists[j] <= POSITION_TOLERANCE:
                free.pop(j)
        candidates = [n for n in self._targets if n not in done]
        mem = self._oracle_memory
        # a stroke that left every block where it was (the primitive failed) is not tried again
        if mem.get("last") is not None:
            key, before = mem["last"]
            moved = max(np.linalg.norm(blocks[n].xy - xy) for n, xy in before.items())
            if moved < 0.002:
                mem["banned"].add(key)
        banned = frozenset(mem["banned"])
        plan = None
        deepest = None if l3 else self.layout.line_near - FRONT_MARGIN
        preferred = [(s["block"], s["slot"]) for s in self.episode.extra["plan"]
                     if s["block"] in candidates]
        for variants in (False, True):
            plan = search_plan(self.layout, blocks, candidates, picks, slots, free, in_zone, RUN_MARGIN,
                               forced=forced, variants=variants, banned=banned, preferred=preferred,
                               phi_max=PHI_MAX_RUN, margin_in=ZONE_MARGIN, deepest=deepest)
            if plan is not None:
                break
        if plan is None:  # no complete plan: make what progress one stroke can
            plan = search_plan(self.layout, blocks, candidates, 1, slots, free, in_zone, RUN_MARGIN,
                               forced=forced if len(forced) <= 1 else frozenset(), variants=True, banned=banned,
                               phi_max=PHI_MAX_RUN, margin_in=ZONE_MARGIN, deepest=deepest)
        if not plan:
            mem["last"] = None
            return None
        st = plan[0]
        mem["last"] = (stroke_key(st), {n: b.xy.copy() for n, b in blocks.items()})
        return st.action()


def _hull_overlaps_box(corners: np.ndarray, yaw: np.ndarray, lo: np.ndarray, hi: np.ndarray, box_lo, box_hi
                       ) -> np.ndarray:
    """(M,) whether each block's footprint (the hull of its projected corners) overlaps the
    axis-aligned box [box_lo, box_hi] (rectangle frame)."""
    box_lo, box_hi = np.asarray(box_lo, float), np.asarray(box_hi, float)
    sep = (lo[:, 0] > box_hi[0]) | (hi[:, 0] < box_lo[0]) | (lo[:, 1] > box_hi[1]) | (hi[:, 1] < box_lo[1])
    box_c = np.array([[box_lo[0], box_lo[1]], [box_lo[0], box_hi[1]], [box_hi[0], box_lo[1]], [box_hi[0], box_hi[1]]])
    for a in (yaw, yaw + np.pi / 2):
        ax = np.stack([np.cos(a), np.sin(a)], -1)  # (M, 2)
        pc = np.einsum("mkj,mj->mk", corners, ax)
        pb = box_c @ ax.T  # (4, M)
        sep |= (pc.min(1) > pb.max(0)) | (pc.max(1) < pb.min(0))
    return ~sep


def _sample_disc(rng, lo, hi, r: float, placed: list[np.ndarray], tries: int = 300):
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    if np.any(lo > hi):
        return None
    for _ in range(tries):
        xy = rng.uniform(lo, hi)
        if all(np.linalg.norm(xy - p) >= 2 * r + START_SEPARATION for p in placed):
            return xy
    return None


# ----------------------------------------------------------------------------------------------
# measuring the oracle: python -m tasks.sweep_without_exceeding [--seeds 100] [--large-seeds 30]
# ----------------------------------------------------------------------------------------------
def _measure_chunk(args) -> list[dict]:
    level, size, seeds = args
    from tasks.oracle import make_task_env, run_oracle

    env = make_task_env(SweepWithoutExceeding.TASK_ID, level=level, size=size)
    out = []
    for seed in seeds:
        r = run_oracle(env, seed)
        ex = env.unwrapped.episode.extra
        out.append({"level": level, "size": size, "seed": seed, "success": r.success, "failure": r.failure,
                    "horizon": r.horizon, "primitives": len(r.primitive_infos), "seconds": r.seconds,
                    "num_blocks": ex["num_blocks"], "quantifier": ex["quantifier"]})
    env.close()
    return out


def main(argv=None) -> int:
    import argparse
    import json
    import multiprocessing as mp
    import time

    parser = argparse.ArgumentParser(description="Oracle success of SweepWithoutExceeding-v1 per level and size.")
    parser.add_argument("--seeds", type=int, default=100, help="seeds per level at the default size")
    parser.add_argument("--large-seeds", type=int, default=30, help="seeds per level at the largest size")
    parser.add_argument("--levels", default="train,L1,L2,L3")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--json", default=None, help="write every rollout's result here")
    args = parser.parse_args(argv)
    largest = SweepWithoutExceeding.max_size_that_fits()
    jobs = []
    for level in args.levels.split(","):
        for size, n in ((None, args.seeds), (largest, args.large_seeds)):
            seeds = list(range(args.first_seed, args.first_seed + n))
            for w in range(args.workers):
                if seeds[w::args.workers]:
                    jobs.append((level, size, seeds[w::args.workers]))
    t0 = time.time()
    with mp.get_context("spawn").Pool(args.workers) as pool:
        results = [r for chunk in pool.imap_unordered(_measure_chunk, jobs) for r in chunk]
    print(f"{'level':6} {'size':>7} {'success':>9} {'rate':>6} {'prims=horizon':>14} {'s/episode':>9}")
    for level in args.levels.split(","):
        for size in (None, largest):
            rs = [r for r in results if r["level"] == level and r["size"] == size]
            ok = sum(r["success"] for r in rs)
            exact = sum(r["primitives"] == r["horizon"] for r in rs if r["success"])
            print(f"{level:6} {str(size if size else 'default'):>7} {ok:>4}/{len(rs):<4} {ok / max(1, len(rs)):6.1%} "
                  f"{exact:>7}/{ok:<6} {np.mean([r['seconds'] for r in rs]):9.2f}")
    for r in sorted(results, key=lambda r: (r["level"], str(r["size"]), r["seed"])):
        if not r["success"]:
            print(f"FAILED level={r['level']} size={r['size']} seed={r['seed']} N={r['num_blocks']} "
                  f"quantifier={r['quantifier']}: {r['failure']}")
    print(f"{len(results)} rollouts in {time.time() - t0:.0f} s")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
