"""SweepWithoutExceeding-v1 (`tasks.sweep_without_exceeding`): success rules on hand-made
scenes, the oracle's two-layer sweep, seeds it once gave up on and its two-stroke approach on a
recorded scene, a restored scene after a latched failure, the prompt, levels and the task's own
bad input. What every task keeps (oracle solves,
determinism, state round trip, levels, sizes) is tested in tests/test_tasks.py.

Two envs are built for the module (train and L3, default size) plus one at a larger size for a
single oracle rollout; each is reused across seeds with `reset(seed=...)`. Hand-made scenes set
block poses directly and call `evaluate()`. Sampling-only checks (levels, prompts over many seeds)
call `_sample_episode` on an env-less instance: it is pure numpy.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

import tasks
from cotd_maniskill.assets.partitions import load_partition
from tasks.oracle import make_task_env, run_oracle
from tasks.sweep_without_exceeding import (
    LINE_UP_TOLERANCE,
    PROMPT_TEMPLATE,
    PROMPT_TEMPLATE_L3,
    QUANTIFIERS,
    SweepWithoutExceeding,
)
from tasks.sweep_without_exceeding.oracle import (
    FRONT_MARGIN,
    PHI_MAX_RUN,
    RUN_MARGIN,
    ZONE_MARGIN,
    BlockState,
    pattern_slots,
    search_plan,
    staged_plan,
)
from tasks.sweep_without_exceeding.scene import BLOCK_HALF, X_OPEN, Y_INNER, Layout, block_extent

from helpers import first_seed_where

TASK = SweepWithoutExceeding.TASK_ID


# --------------------------------------------------------------------------------------------- #
# fixtures and helpers
# --------------------------------------------------------------------------------------------- #
@pytest.fixture(scope="module")
def env(make_task):
    return make_task(TASK, level="train", camera_size=128)


@pytest.fixture(scope="module")
def env_l3(make_task):
    return make_task(TASK, level="L3", camera_size=128)


def find_seed(env, cond, start=0):
    """The first seed whose episode satisfies cond(episode.extra) (the env is reset to it)."""
    return first_seed_where(env, lambda base: cond(base.episode.extra), start)


def zone_xy(base, lane: float, gap: float) -> np.ndarray:
    """World xy of a square block in `lane` (rectangle frame y) whose leading face is `gap`
    short of the line."""
    lay = base.layout
    return lay.world((lay.line_near - gap - BLOCK_HALF, lane))


def put(base, name: str, xy, yaw: float = 0.0, z=None):
    base.set_object_pose(base.actor(name), xy, yaw, z)


def park(base, name: str):
    """Back to the episode's start pose."""
    x, y, yaw = base.episode.poses[name]
    put(base, name, (x, y), yaw)


def flags(base) -> dict[str, bool]:
    return {k: bool(v[0]) for k, v in base.evaluate().items()}


def sample_only(level: str, size=None, quantifier=None) -> SweepWithoutExceeding:
    """An instance that can sample episodes (pure numpy) without building a scene."""
    inst = SweepWithoutExceeding.__new__(SweepWithoutExceeding)
    inst.level = level
    inst.partition = load_partition(level)
    inst.size = SweepWithoutExceeding.check_size(size)
    inst.quantifier = SweepWithoutExceeding.check_quantifier(quantifier, size, level)
    return inst


def executed(rollout) -> int:
    return sum(bool(p["executed"]) for p in rollout.primitive_infos)


# --------------------------------------------------------------------------------------------- #
# registration
# --------------------------------------------------------------------------------------------- #
def test_registered():
    assert tasks.TASKS[TASK] is SweepWithoutExceeding
    assert SweepWithoutExceeding.ROBOT == "panda_spatula"
    lo, hi = SweepWithoutExceeding.SIZE_RANGE
    assert lo == 1 and hi >= 5
    assert 5 <= SweepWithoutExceeding.max_size_that_fits() < hi


# --------------------------------------------------------------------------------------------- #
# success rules on hand-made scenes
# --------------------------------------------------------------------------------------------- #
def test_exact_count_then_too_many_is_latched(env):
    find_seed(env, lambda ex: ex["quantifier"] == "one" and ex["num_blocks"] >= 2)
    b = env.unwrapped
    t0, t1 = b.objects_with_role("target")[:2]
    # phase 1: one target in the zone -> success
    put(b, t0, zone_xy(b, 0.04, 0.01))
    f = flags(b)
    assert f["success"] and not f["fail"]
    assert int(b.task_state["num_swept"][0]) == 1
    # phase 2: a second one -> too many (latched)
    put(b, t1, zone_xy(b, -0.04, 0.01))
    f = flags(b)
    assert not f["success"] and f["fail"] and f["fail_too_many"]
    # phase 3: taking it out again does not undo the failure
    park(b, t1)
    f = flags(b)
    assert f["fail_too_many"] and not f["success"]


def test_all_needs_every_target_in_order(env):
    find_seed(env, lambda ex: ex["quantifier"] == "all" and ex["num_blocks"] >= 2)
    b = env.unwrapped
    targets = b.objects_with_role("target")
    lanes = [0.04, -0.04, 0.0]
    for i, name in enumerate(targets):
        assert not flags(b)["success"]
        put(b, name, zone_xy(b, lanes[i], 0.011))
        f = flags(b)
        assert not f["fail"], f
        assert int(b.task_state["num_swept"][0]) == i + 1
    assert flags(b)["success"]


def test_any_means_at_least_one(env):
    find_seed(env, lambda ex: ex["quantifier"] == "any" and ex["num_blocks"] >= 2)
    b = env.unwrapped
    t0, t1 = b.objects_with_role("target")[:2]
    put(b, t0, zone_xy(b, 0.04, 0.01))
    assert flags(b)["success"]
    put(b, t1, zone_xy(b, -0.04, 0.01))
    f = flags(b)
    assert f["success"] and not f["fail"]


def test_block_must_be_entirely_inside_and_at_rest(env):
    find_seed(env, lambda ex: ex["quantifier"] in ("one", "any"))
    b = env.unwrapped
    t0 = b.objects_with_role("target")[0]
    lay = b.layout
    # straddling the open side: not in the zone
    put(b, t0, lay.world((X_OPEN, 0.0)))
    assert not flags(b)["success"]
    # against a side bar, poking out of the zone sideways
    put(b, t0, lay.world((lay.line_near - 0.03, Y_INNER - BLOCK_HALF / 2)))
    assert not flags(b)["success"]
    # carried over the zone at transit height: not placed, and not a failure either
    put(b, t0, zone_xy(b, 0.0, 0.01), z=0.14)
    f = flags(b)
    assert not f["success"] and not f["fail"]
    # in the zone but still sliding: not yet
    put(b, t0, zone_xy(b, 0.0, 0.01))
    b.actor(t0).set_linear_velocity(torch.tensor([[0.2, 0.0, 0.0]]))
    assert not flags(b)["success"]
    put(b, t0, zone_xy(b, 0.0, 0.01))
    assert flags(b)["success"]


def test_distractor_in_region_fails_and_is_latched(env):
    find_seed(env, lambda ex: ex["quantifier"] in ("one", "any"))
    b = env.unwrapped
    d0 = b.objects_with_role("distractor")[0]
    lay = b.layout
    # just outside the open side: fine
    put(b, d0, lay.world((X_OPEN - BLOCK_HALF - 0.003, 0.0)))
    assert not flags(b)["fail"]
    # poking into the region through the open side
    put(b, d0, lay.world((X_OPEN - BLOCK_HALF + 0.004, 0.0)))
    f = flags(b)
    assert f["fail"] and f["fail_distractor_in_region"]
    park(b, d0)
    t0 = b.objects_with_role("target")[0]
    put(b, t0, zone_xy(b, 0.04, 0.01))
    f = flags(b)
    assert f["fail_distractor_in_region"] and not f["success"]


@pytest.mark.parametrize("where", ["on_line", "beyond_line", "touching_line"])
def test_crossing_the_line_fails_and_is_latched(env, where):
    find_seed(env, lambda ex: ex["quantifier"] in ("one", "any"))
    b = env.unwrapped
    t0 = b.objects_with_role("target")[0]
    lay = b.layout
    x = {"on_line": lay.line_x, "beyond_line": lay.line_x + 0.003 + BLOCK_HALF + 0.001,
         "touching_line": lay.line_near - BLOCK_HALF + 0.001}[where]
    put(b, t0, lay.world((x, 0.0)))
    f = flags(b)
    assert f["fail"] and f["fail_crossed_line"], (where, f)
    put(b, t0, zone_xy(b, 0.0, 0.01))  # back in the zone: still failed
    f = flags(b)
    assert f["fail_crossed_line"] and not f["success"]


def test_distractor_crossing_the_line_also_fails(env):
    find_seed(env, lambda ex: True)
    b = env.unwrapped
    d0 = b.objects_with_role("distractor")[0]
    put(b, d0, b.layout.world((b.layout.line_x, 0.03)))
    f = flags(b)
    assert f["fail_crossed_line"] and f["fail_distractor_in_region"]


def test_block_off_the_workspace_fails(env):
    find_seed(env, lambda ex: True)
    b = env.unwrapped
    d0 = b.objects_with_role("distractor")[0]
    ws = b.workspace
    put(b, d0, (ws.x_max + 0.02, 0.0))
    f = flags(b)
    assert f["fail"] and f["fail_off_workspace"]
    park(b, d0)
    assert flags(b)["fail_off_workspace"]


def test_l3_demand_line_up_against_the_line(env_l3):
    find_seed(env_l3, lambda ex: ex["quantifier"] in ("one", "any"))
    b = env_l3.unwrapped
    assert b.episode.template == PROMPT_TEMPLATE_L3
    t0 = b.objects_with_role("target")[0]
    # in the zone, but its leading face 2 cm short of the line: the L3 demand is not met
    put(b, t0, zone_xy(b, 0.0, 0.02))
    f = flags(b)
    assert not f["success"] and not f["fail"] and not f["lined_up"]
    # within 1.5 cm of the line (not crossing): met
    put(b, t0, zone_xy(b, 0.0, LINE_UP_TOLERANCE - 0.004))
    f = flags(b)
    assert f["success"] and f["lined_up"]
    # the same scene at train would not need it
    put(b, t0, zone_xy(b, 0.0, 0.02))
    b.level = "train"
    try:
        assert flags(b)["success"]
    finally:
        b.level = "L3"


# --------------------------------------------------------------------------------------------- #
# the oracle
# --------------------------------------------------------------------------------------------- #
def test_oracle_sweeps_two_layers():
    e = make_task_env(TASK, level="train", size=4, quantifier="all", camera_size=32)
    try:
        r = run_oracle(e, 3)
        assert e.unwrapped.horizon == 4
        assert r.success, r.failure
        assert executed(r) == 4
    finally:
        e.close()


def test_oracle_solves_seeds_it_once_gave_up_on():
    """Seeds 500002 and 500037 at size 5 ("three"): the two lane blocks used to land a few mm
    inside their lanes (a stale model of the blade's drift and of the block's overshoot), which
    left no clear stroke into the channel between them."""
    e = make_task_env(TASK, level="L1", size=5, camera_size=32)
    try:
        for seed in (500002, 500037):
            r = run_oracle(e, seed)
            assert r.success, (seed, r.failure)
    finally:
        e.close()


#: A scene from seed 1000003 (L1, size 5, "three") after its first stroke: target_0 in the left
#: lane; no target has a clear stroke into the right lane (target_2 is turned the wrong way for
#: its clear side, the others are too steep or blocked). Rectangle centre, line_x, block poses.
STAGED_SCENE = ((0.02448, 0.07807), 0.00864, {
    "target_0": (-0.00425, 0.11634, -2.6240), "target_1": (-0.21778, 0.18463, -0.3477),
    "target_2": (-0.23865, 0.05172, 0.1879), "target_3": (-0.26246, -0.00419, -2.7149),
    "target_4": (-0.21664, -0.02171, 1.6789), "distractor_0": (-0.25733, -0.19868, -0.3227),
    "distractor_1": (-0.03888, -0.20216, -0.3967), "distractor_2": (-0.18439, -0.15333, -3.0108),
    "distractor_3": (-0.14417, -0.06202, 0.2642), "distractor_4": (-0.26061, 0.26255, 2.9024)})


def test_two_stroke_approach_when_no_single_stroke_plan_exists():
    center, line_x, poses = STAGED_SCENE
    layout = Layout(center, line_x)
    blocks = {n: BlockState(n, np.array([x, y]), yaw) for n, (x, y, yaw) in poses.items()}
    slots = pattern_slots(layout, 3, False)
    to_sweep = ["target_1", "target_2", "target_3", "target_4"]
    search = dict(phi_max=PHI_MAX_RUN, margin_in=ZONE_MARGIN, deepest=layout.line_near - FRONT_MARGIN)
    assert search_plan(layout, blocks, to_sweep, 2, slots, [1, 2], {"target_0"}, RUN_MARGIN, **search) is None
    plan = staged_plan(layout, blocks, to_sweep, 2, slots, [1, 2], {"target_0"}, to_sweep, **search)
    assert plan is not None and len(plan) == 3
    staging, into_lane = plan[0], plan[1]
    assert layout.local(staging.target)[0] + block_extent(staging.yaw) < X_OPEN  # set up outside the rectangle
    assert into_lane.block == staging.block and into_lane.slot == 1
    assert {plan[1].slot, plan[2].slot} == {1, 2}


# --------------------------------------------------------------------------------------------- #
# state
# --------------------------------------------------------------------------------------------- #
def test_restore_undoes_a_latched_failure_and_refreshes_the_oracle(env):
    seed = find_seed(env, lambda ex: ex["num_to_sweep"] >= 2)
    b = env.unwrapped
    env.step(b.oracle_action())
    assert int(b.task_state["num_swept"][0]) == 1
    state = b.get_state_dict()
    poses = {n: b.xy(n).copy() for n in b.block_names}
    next_action = b.oracle_action()
    # wreck the scene: a distractor in the region latches a failure, a target leaves the zone
    d0 = b.objects_with_role("distractor")[0]
    swept = [n for n in b.objects_with_role("target") if b.zone_flags(b.block_states())["in_zone"][b.block_names.index(n)]]
    put(b, d0, zone_xy(b, 0.0, 0.01))
    park(b, swept[0])
    f = flags(b)
    assert f["fail_distractor_in_region"] and int(b.task_state["num_swept"][0]) == 0
    b.set_state_dict(state)
    assert not bool(b.task_state["fail_distractor_in_region"][0])
    assert int(b.task_state["num_swept"][0]) == 1
    for n, xy in poses.items():
        np.testing.assert_allclose(b.xy(n), xy, atol=1e-6)
    f = flags(b)
    assert not f["fail"] and int(b.task_state["num_swept"][0]) == 1
    again = b.oracle_action()
    for k in next_action:
        np.testing.assert_allclose(again[k], next_action[k], atol=1e-6)


# --------------------------------------------------------------------------------------------- #
# the prompt
# --------------------------------------------------------------------------------------------- #
def test_prompt_assets_rendered(env, env_l3):
    for e, template in ((env, PROMPT_TEMPLATE), (env_l3, PROMPT_TEMPLATE_L3)):
        e.reset(seed=2)
        b = e.unwrapped
        prompt = b.prompt
        assert prompt.template == template
        q = b.episode.extra["quantifier"]
        assert q in QUANTIFIERS
        assert prompt.text == template.format(quantifier=q, object="{object}", bounds="{bounds}",
                                              constraint="{constraint}")
        images = {name for kind, name in prompt.segments() if kind == "image"}
        assert images == {"object", "bounds", "constraint"} == set(prompt.assets)
        shown = {"object": "small_block", "bounds": "three_sided_rectangle", "constraint": "constraint_line"}
        for name, asset in prompt.assets.items():
            assert asset.kind == "object" and asset.objects[0].shape == shown[name]
            (seg_id,) = asset.segmentation_ids
            for view in ("front", "top"):
                rgb, seg = asset.images[view]["rgb"], asset.images[view]["segmentation"]
                assert rgb.shape == (128, 128, 3) and rgb.std() > 1.0
                assert (seg == seg_id).sum() > 0, (name, view)
        assert prompt.assets["object"].objects[0].texture == b.episode.extra["textures"]["target"]


def test_prompt_words_over_many_episodes():
    seen = set()
    for seed in range(40):
        ep = sample_only("train")._sample_episode(np.random.RandomState(seed))
        q, n = ep.words["quantifier"], ep.extra["num_blocks"]
        seen.add(q)
        assert ep.template == PROMPT_TEMPLATE
        assert q in QUANTIFIERS and (q in ("any", "all") or {"one": 1, "two": 2, "three": 3}[q] <= n)
        assert ep.horizon == ep.extra["num_to_sweep"] == (n if q == "all" else {"any": 1, "one": 1, "two": 2,
                                                                                "three": 3}[q])
        assert n in (1, 2, 3)
    assert seen == set(QUANTIFIERS)


# --------------------------------------------------------------------------------------------- #
# levels
# --------------------------------------------------------------------------------------------- #
def _role_textures(ep):
    out = set()
    for o in ep.objects:
        role = "dragged" if o.shape == "small_block" else "base"
        out.add((role, o.texture))
    return out


def test_l2_uses_swapped_texture_sets():
    train, l2 = load_partition("train"), load_partition("L2")
    for seed in range(25):
        ep = sample_only("L2")._sample_episode(np.random.RandomState(seed))
        pairs = _role_textures(ep)
        assert pairs <= l2.role_texture_pairs()
        assert not pairs & train.role_texture_pairs()
        tex = ep.extra["textures"]
        assert tex["target"] != tex["distractor"] and tex["bounds"] != tex["constraint"]
    for seed in range(10):
        assert _role_textures(sample_only("train")._sample_episode(np.random.RandomState(seed))) \
            <= train.role_texture_pairs()


def test_l3_prompt_carries_the_demand():
    for seed in range(10):
        ep = sample_only("L3", size=5)._sample_episode(np.random.RandomState(seed))
        assert ep.template == PROMPT_TEMPLATE_L3 and "line them up against {constraint}" in ep.template
        assert ep.extra["demand"] == "line_up"
        assert ep.words["quantifier"] != "all" and ep.horizon <= 3
        ep = sample_only("L1")._sample_episode(np.random.RandomState(seed))
        assert ep.template == PROMPT_TEMPLATE and ep.extra["demand"] is None


# --------------------------------------------------------------------------------------------- #
# bad input
# --------------------------------------------------------------------------------------------- #
def test_bad_quantifier_and_robot_are_refused():
    with pytest.raises(ValueError, match="valid quantifiers: any, one, two, three, all"):
        SweepWithoutExceeding(quantifier="some")
    with pytest.raises(ValueError, match="only num_blocks=2"):
        SweepWithoutExceeding(quantifier="three", size=2)
    with pytest.raises(ValueError, match="at L3"):
        SweepWithoutExceeding(quantifier="all", size=5, level="L3")
    with pytest.raises(ValueError, match="panda_spatula"):
        SweepWithoutExceeding(robot_uids="panda")
