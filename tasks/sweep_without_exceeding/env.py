"""SweepWithoutExceeding-v1 (VIMA-Bench "visual constraints"): push small blocks into a
three-sided rectangle without letting any block cross the constraint line inside it.

Geometry, in the rectangle's frame (`scene`: origin at its centre, +x towards its closed back
side):

- the **region** is the inside of the three bars: x in [-0.060, 0.052], |y| <= 0.067;
- the constraint line is a 6 mm strip across the rectangle at x = `line_x`; its near edge is at
  `line_near = line_x - 0.003`;
- the **zone** is the part of the region between the open side and the line:
  x in [-0.060, line_near], |y| <= 0.067. A block is *in the zone* when its whole footprint
  (every corner of the cube) lies in it;
- a block has **exceeded the line** when its footprint overlaps the band from the line's near
  edge to the back of the rectangle (x >= line_near, |y| <= 0.075).

Episodes are sampled so that the oracle's stroke planner (`oracle`) has a plan: the blocks to
sweep are placed one at a time, each where it has a clear stroke into the next slot and off the
corridors of the strokes before it; every other block is placed off all corridors.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch
from mani_skill.utils.registration import register_env

from cotd_maniskill.tabletop_env import ObjectSpec
from cotd_maniskill.workspace import WORKSPACE
# No success rule of this task compares poses (the zone rules are exact footprint tests); the
# oracle matches swept blocks to its slots with POSITION_TOLERANCE.
from tasks.base import POSITION_TOLERANCE, YAW_TOLERANCE, AssetSpec, Episode, LongHorizonTask  # noqa: F401
from tasks.geometry import Box, boxes_overlap
from tasks.sweep_without_exceeding.oracle import (
    L3_LANE_PATTERNS,
    SAMPLE_MARGIN,
    ZONE_DEPTH_FOR,
    ZONE_DEPTH_RANGE,
    BlockState,
    Stroke,
    SweepOracle,
    pattern_capacity,
    pattern_slots,
    plan_stroke,
    search_plan,
)
from tasks.sweep_without_exceeding.scene import (
    BLOCK,
    BLOCK_HALF,
    LINE,
    LINE_HALF,
    X_BACK_INNER,
    X_BACK_OUTER,
    X_OPEN,
    Y_INNER,
    Y_OUTER,
    Layout,
    block_box,
    block_extent,
)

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

# Sampling: the rectangle's centre range (world) and where target blocks start.
RECT_X_RANGE = (0.0, 0.04)
RECT_Y_RANGE = (-0.08, 0.08)
TARGET_Y_SPREAD = 0.11  # targets start within this of the rectangle's centre line
WS_MARGIN = 0.035  # blocks start this far inside the workspace edges
START_SEPARATION = 0.012  # between start footprints (discs), beyond touching
SPOT_TRIES = 200  # random spots tried per block before the layout is resampled
BEHIND_SLACK = 0.03  # a target swept later starts at most this much nearer than the one before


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
      layer first; at L3 the centre first, then the lanes beside it, all against the line);
      where no plan of single strokes exists, the oracle first sets a block up square in front
      of the rectangle, a keyframe that adds no block to the zone
    """

    TASK_ID = "SweepWithoutExceeding-v1"
    ROBOT = "panda_spatula"
    SCENE_ATTRIBUTES = ("_block_actors",)
    SIZE_NAME = "num_blocks"
    SIZE_RANGE = (1, 8)
    PROMPT_TEMPLATE = PROMPT_TEMPLATE

    def __init__(self, *args, quantifier: str | None = None, level: str = "train", size: int | None = None,
                 **kwargs):
        self.quantifier = self.check_quantifier(quantifier, size, level)
        self.oracle = SweepOracle(self)
        super().__init__(*args, level=level, size=size, **kwargs)

    # ------------------------------------------------------------------ validation
    @classmethod
    def max_size_that_fits(cls) -> int:
        """The most target blocks "all" can ask for: what the zone holds in the oracle's
        patterns (`oracle.pattern_capacity`)."""
        return int(min(pattern_capacity(), cls.SIZE_RANGE[1]))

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
        slots = pattern_slots(layout, k, l3)
        r = block_extent(np.pi / 4)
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
                sq = block_box(xy, yaw)
                if boxes_overlap(sq, rect_box) or any(boxes_overlap(c.grown(SAMPLE_MARGIN), sq) for s in plan for c in s.corridors):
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
        self.target_names = self.objects_with_role("target")
        self._distractors = self.objects_with_role("distractor")
        self.block_names = self.target_names + self._distractors
        self._block_actors = [self.actor(n) for n in self.block_names]
        self._is_target = np.array([n in set(self.target_names) for n in self.block_names])
        self.oracle.reset()
        z = lambda: torch.zeros(1, dtype=torch.bool, device=self.device)  # noqa: E731
        self.task_state = {
            "fail_distractor_in_region": z(), "fail_crossed_line": z(), "fail_too_many": z(),
            "fail_off_workspace": z(),
            "num_swept": torch.zeros(1, dtype=torch.int32, device=self.device),
        }

    def set_state_dict(self, state: dict, env_idx: torch.Tensor = None):
        super().set_state_dict(state, env_idx)
        self.oracle.reset()  # a restored scene: a fresh oracle

    def upright_pose(self, actor, xy, yaw: float, z: float | None = None):
        # The line is a 1 mm strip: lift it clear of the workspace mat (whose top is at 1 mm) so
        # that it is not lost to z-fighting, in the scene and in its prompt image.
        if z is None and self.object_info[actor.name].shape == "constraint_line":
            z = LINE.rest_z() + 0.0012
        return super().upright_pose(actor, xy, yaw, z)

    # ------------------------------------------------------------------ evaluation
    def block_states(self) -> dict:
        """Privileged geometry of every block, as numpy arrays in `self.block_names` order."""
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

    def zone_flags(self, g: dict) -> dict:
        lay = self.layout
        c = g["corners"]  # (M, 8, 2) rectangle frame
        in_zone = ((c[..., 0] >= X_OPEN) & (c[..., 0] <= lay.line_near) & (np.abs(c[..., 1]) <= Y_INNER)).all(1)
        # footprint overlaps: axis-aligned boxes vs the blocks' corner hulls (separating axes:
        # the box's axes and the block's own)
        lo, hi = c.min(1), c.max(1)
        in_region = _hull_overlaps_box(c, g["yaw"], lo, hi, (X_OPEN, -Y_INNER), (X_BACK_INNER, Y_INNER))
        crossed = _hull_overlaps_box(c, g["yaw"], lo, hi, (lay.line_near, -Y_OUTER), (X_BACK_OUTER, Y_OUTER))
        low = g["z"] <= BLOCK.rest_z() + NEAR_TABLE  # not carried over the rectangle
        lead = c[..., 0].max(1)
        lined_up = lead >= lay.line_near - LINE_UP_TOLERANCE
        still = g["speed"] <= REST_SPEED
        at_rest = (g["z"] <= BLOCK.rest_z() + REST_HEIGHT) & still
        ws = WORKSPACE
        off_ws = ((g["xy"][:, 0] < ws.x_min) | (g["xy"][:, 0] > ws.x_max) | (g["xy"][:, 1] < ws.y_min)
                  | (g["xy"][:, 1] > ws.y_max) | (g["z"] < -0.01))
        return {"in_zone": in_zone, "in_region": in_region & low, "crossed": crossed & low, "lined_up": lined_up,
                "at_rest": at_rest, "still": still, "off_ws": off_ws}

    def evaluate(self):
        # runs after every control step: the flags are computed as Python bools and the
        # tensors made once (per-flag tensor ops cost more than the geometry)
        g = self.block_states()
        f = self.zone_flags(g)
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
        return self.oracle.next_action()

    def subprompt(self) -> str | None:
        """The oracle's next stroke in words: "sweep the orange small block at the far left into
        the olive three sided rectangle without exceeding the brown constraint line"; at L3 a
        block already in the zone is "pushed against" the line."""
        info = self.evaluate()
        if bool(info["success"][0]) or bool(info["fail"][0]):
            return None
        blocks = self.oracle.blocks()
        plan = self.oracle.plan(blocks)
        if not plan:
            return None
        name = plan[0].block
        obj, line = self.describe(name), self.describe(self.objects_with_role("constraint")[0])
        in_zone = self.zone_flags(self.block_states())["in_zone"][self.block_names.index(name)]
        if in_zone:
            return f"push {obj} against {line}"
        bounds = self.describe(self.objects_with_role("region")[0])
        return f"sweep {obj} at the {self.place_words(blocks[name].xy)} into {bounds} without exceeding {line}"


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

