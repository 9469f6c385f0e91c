"""RearrangeThenRestore-v1 (`tasks.rearrange_then_restore`): success checks against hand-set
scenes, the layout sampler, the grasps, the oracle's distractor and L3 moves, the prompt, L2 and
the task's own bad input. What every task keeps (oracle solves, determinism, state round trip,
levels, sizes) is tested in tests/test_tasks.py.

Envs are built once per module and reused across seeds with `env.reset(seed=...)`; the success
checks set poses directly and call `evaluate()`.
"""

from __future__ import annotations

import numpy as np
import pytest

import tasks
from cotd_maniskill.assets.partitions import load_partition
from cotd_maniskill.assets.shapes import SHAPES
from tasks.geometry import yaw_error
from tasks.oracle import make_task_env, run_oracle
from tasks.rearrange_then_restore import env as R
from tasks.rearrange_then_restore.oracle import stable_grasps, world_grasps

from helpers import first_seed_where

TASK = "RearrangeThenRestore-v1"


# --------------------------------------------------------------------------------------------- #
# fixtures and helpers
# --------------------------------------------------------------------------------------------- #
@pytest.fixture(scope="module")
def env(make_task):
    return make_task(TASK, level="train", camera_size=32)


@pytest.fixture(scope="module")
def env_l3(make_task):
    return make_task(TASK, level="L3", camera_size=32)


def place(base, name, xy, yaw=None, z=None):
    base.set_object_pose(base.actor(name), np.asarray(xy, dtype=float)[:2],
                         base.yaw(name) if yaw is None else yaw, z)


def goals(base):
    return base.episode.extra["goals"]


def flags(base):
    info = base.evaluate()
    return bool(info["success"][0]), int(base.task_state["phase"][0]), bool(info["fail"][0])


def to_goals(base):
    for t in base.objects_with_role("target"):
        g = goals(base)[t]
        place(base, t, g[:2], g[2])


def clear_conflicts(base):
    for d, spot in base.episode.extra["spots"].items():
        place(base, d, spot)


def to_starts(base, skip=()):
    for t in base.objects_with_role("target"):
        if t not in skip:
            s = base.episode.poses[t]
            place(base, t, s[:2], s[2])


def demand_is(kind, n=None):
    def pred(base):
        d = base.episode.extra["demand"]
        return d is not None and d["kind"] == kind and (n is None or base.episode.extra["num_targets"] == n)
    return pred


# --------------------------------------------------------------------------------------------- #
# registration, bad input
# --------------------------------------------------------------------------------------------- #
def test_registered():
    cls = tasks.TASKS[TASK]
    assert cls is R.RearrangeThenRestoreEnv and cls.ROBOT == "panda"
    assert cls.PROMPT_TEMPLATE == "Rearrange objects to this setup {scene} and then restore."
    assert cls.SIZE_RANGE[0] == 1 and cls.max_size_that_fits() >= 6
    assert cls.SIZE_RANGE[1] > cls.max_size_that_fits()  # so "does not fit" is a distinct answer


def test_bad_demand_and_distractors():
    fits = R.RearrangeThenRestoreEnv.max_size_that_fits()
    with pytest.raises(ValueError, match="valid demands: rotate, stack"):
        make_task_env(TASK, level="L3", demand="juggle")
    with pytest.raises(ValueError, match="L3"):
        make_task_env(TASK, level="train", demand="rotate")
    with pytest.raises(ValueError, match="non-negative integer"):
        make_task_env(TASK, num_distractors=-1)
    with pytest.raises(ValueError, match="at most 0 distractors fit"):
        make_task_env(TASK, size=fits, num_distractors=1)


# --------------------------------------------------------------------------------------------- #
# pure layout / parameter checks (no simulation)
# --------------------------------------------------------------------------------------------- #
def test_layout_fits_at_capacity():
    """The fall-back cell layout puts `layout_capacity()` discs of the largest pickable, all at
    least the clearance apart; conflicts overlap their goal and nothing else."""
    r = max(s.radius for s in SHAPES.values())
    cap = R.layout_capacity()
    assert cap == 2 * R.RearrangeThenRestoreEnv.max_size_that_fits()
    for seed in range(20):
        rng = np.random.RandomState(seed)
        reqs = [R._Request(f"p{i}", r) for i in range(cap - 1)] + [R._Request("d", r, anchor="p0")]
        xy = R._cell_layout(rng, reqs, R.WORKSPACE, R.LAYOUT_CLEARANCE)
        pts = {k: v for k, v in xy.items()}
        for k, p in pts.items():
            assert R.WORKSPACE.contains(p, margin=r - 1e-9), k
            for k2, p2 in pts.items():
                if k < k2 and {k, k2} != {"d", "p0"}:
                    assert np.linalg.norm(p - p2) >= 2 * r + R.LAYOUT_CLEARANCE - 1e-9, (k, k2)
        assert np.linalg.norm(pts["d"] - pts["p0"]) < 2 * r - R.GOAL_OVERLAP_MARGIN
    with pytest.raises(RuntimeError, match="do not fit"):
        R._cell_layout(np.random.RandomState(0), [R._Request(f"p{i}", r) for i in range(cap + 1)],
                       R.WORKSPACE, R.LAYOUT_CLEARANCE)


def test_rotate_angles_are_not_symmetries():
    assert R.rotate_angles(0) == []
    for sym in range(1, 7):
        for a in R.rotate_angles(sym):
            assert yaw_error(np.deg2rad(a), 0.0, sym) >= 2 * R.YAW_TOLERANCE - 1e-9
    assert R.rotate_angles(4) == [45, 135] and R.rotate_angles(1) == [45, 90, 135, 180]


def test_stable_grasps_close_across_flat_sides():
    for shape in SHAPES:
        assert stable_grasps(shape), shape
    # the hexagon (vertices on +-x) and the diamond are squeezed across parallel edges, never
    # across two vertices, which would turn them in the fingers
    for x, y, a, _ in stable_grasps("hexagon")[:3]:
        assert abs(np.rad2deg(a) % 60 - 30) < 1e-3
    edge_normal = np.rad2deg(np.arctan2(0.018, 0.025))
    for x, y, a, _ in stable_grasps("diamond")[:2]:
        assert min(abs(np.rad2deg(a) - edge_normal), abs(np.rad2deg(a) - (180 - edge_normal))) < 1e-3
    assert all(abs(np.rad2deg(a) - 90) < 1e-3 for _, _, a, _ in stable_grasps("pill"))  # across, never along
    # the U is squeezed on solid material under the pads' middle, never by the end of one arm
    # next to its slot (a finger then slips into the slot and the U hangs on it)
    assert all(q == 0 for *_, q in stable_grasps("letter_U")[:8])
    assert all(not (q == 0 and 1e-6 < abs(x) < 0.01 and abs(np.rad2deg(a) - 90) < 1)
               for x, y, a, q in stable_grasps("letter_U"))
    assert all(y > -0.015 for x, y, a, q in stable_grasps("letter_U"))  # no finger in the slot


# --------------------------------------------------------------------------------------------- #
# success checks against set scenes
# --------------------------------------------------------------------------------------------- #
def test_not_solved_after_reset(env):
    for seed in range(4):
        env.reset(seed=seed)
        base = env.unwrapped
        assert flags(base) == (False, R.REARRANGING, False)
        # starts are clear of every goal, conflicts sit on one
        for t in base.objects_with_role("target"):
            s, g = np.array(base.episode.poses[t][:2]), np.array(goals(base)[t][:2])
            assert np.linalg.norm(s - g) > 2 * R.POSITION_TOLERANCE
        for d, t in base.episode.extra["conflicts"].items():
            assert base._occupies_goal(d, base._p(d))
        assert base.horizon == 2 * base.episode.extra["num_targets"] + len(base.episode.extra["conflicts"])
        assert base.max_primitives == max(8, base.horizon + 2)


def test_phases_and_wrong_scenes(env):
    first_seed_where(env, lambda b: b.episode.extra["num_targets"] == 2)
    base = env.unwrapped
    t0, t1 = base.objects_with_role("target")
    # restored without ever matching the goals: not a success
    to_starts(base)
    assert flags(base) == (False, R.REARRANGING, False)
    # one target at its goal only
    place(base, t0, goals(base)[t0][:2])
    assert flags(base)[1] == R.REARRANGING
    # both over their goals, one carried at transit height: not matched
    place(base, t1, goals(base)[t1][:2], z=0.12)
    assert flags(base)[1] == R.REARRANGING
    # both 4 cm off their goals: not matched
    place(base, t0, np.array(goals(base)[t0][:2]) + [0.04, 0.0])
    place(base, t1, goals(base)[t1][:2])
    assert flags(base)[1] == R.REARRANGING
    # both at their goals (within tolerance, any yaw): matched, and latched
    place(base, t0, np.array(goals(base)[t0][:2]) + [0.02, 0.0], yaw=0.3)
    assert flags(base) == (False, R.MATCHED, False)
    place(base, t1, base.episode.poses[t1][:2])
    assert flags(base) == (False, R.MATCHED, False)
    # one back at its start, the other 4 cm off its start
    place(base, t0, np.array(base.episode.poses[t0][:2]) + [0.0, 0.04])
    assert flags(base) == (False, R.MATCHED, False)
    # both back (within tolerance): restored, success
    place(base, t0, np.array(base.episode.poses[t0][:2]) + [0.0, 0.02])
    assert flags(base) == (True, R.RESTORED, False)
    # knocked away again: no success any more, phase stays latched
    place(base, t1, goals(base)[t1][:2])
    assert flags(base) == (False, R.RESTORED, False)


def test_distractor_on_goal_blocks_success(env):
    first_seed_where(env, lambda b: b.episode.extra["num_targets"] == 1 and b.episode.extra["conflicts"])
    base = env.unwrapped
    (t,) = base.objects_with_role("target")
    (d,) = base.objects_with_role("distractor")
    spot = base.episode.extra["spots"][d]
    assert not base._occupies_goal(d, np.array([*spot, 0.0]))
    place(base, d, spot)
    to_goals(base)
    assert flags(base) == (False, R.MATCHED, False)
    to_starts(base)
    place(base, d, goals(base)[t][:2])  # the distractor put back onto the goal
    assert flags(base) == (False, R.MATCHED, False)
    # footprint just touching the goal's (overlap below the margin) does not count as occupying
    r = base._radius[d] + base._radius[t]
    place(base, d, np.array(goals(base)[t][:2]) + [0.0, r - R.GOAL_OVERLAP_MARGIN + 0.002])
    assert flags(base) == (True, R.RESTORED, False)


def test_lost_target_fails(env):
    env.reset(seed=0)
    base = env.unwrapped
    t = base.objects_with_role("target")[0]
    place(base, t, [base.workspace.x_max + 0.05, 0.0])
    s, _, fail = flags(base)
    assert fail and not s and bool(base.evaluate()["fail_lost"][0])
    place(base, t, base.episode.poses[t][:2])
    assert flags(base)[2]  # latched


def test_l3_rotate_check(env_l3):
    first_seed_where(env_l3, demand_is("rotate"))
    base = env_l3.unwrapped
    d = base.episode.extra["demand"]
    a, angle = d["object"], np.deg2rad(d["angle_deg"])
    sym = SHAPES[base.object_info[a].shape].yaw_symmetry
    assert sym != 0 and d["angle_deg"] in R.rotate_angles(sym)
    clear_conflicts(base)
    to_goals(base)
    assert flags(base)[1] == R.MATCHED
    to_starts(base)
    assert flags(base) == (False, R.RESTORED, False)  # restored, not rotated yet
    start = base.episode.poses[a]
    place(base, a, start[:2], start[2] + angle + np.deg2rad(20))  # off by more than the tolerance
    assert not flags(base)[0]
    inward = base.workspace.center - np.array(start[:2])
    off = np.array(start[:2]) + 0.04 * inward / np.linalg.norm(inward)
    place(base, a, off, start[2] + angle)  # rotated, but moved off its start
    assert not flags(base)[0]
    place(base, a, start[:2], start[2] + angle + np.deg2rad(10))
    assert flags(base) == (True, R.RESTORED, False)
    if base.episode.extra["num_targets"] > 1:  # another target off its start: no success
        other = next(t for t in base.objects_with_role("target") if t != a)
        place(base, other, goals(base)[other][:2])
        assert not flags(base)[0]


@pytest.mark.parametrize("n", [1, 2])
def test_l3_stack_check(env_l3, n):
    first_seed_where(env_l3, demand_is("stack", n=n))
    base = env_l3.unwrapped
    d = base.episode.extra["demand"]
    a, b = d["object"], d["base"]
    assert base.object_info[b].shape in R.STACK_BASE_SHAPES
    assert (b == "stack_base") == (n == 1)
    top = SHAPES[base.object_info[b].shape].height + SHAPES[base.object_info[a].shape].rest_z()
    b_xy = np.array(base.episode.poses[b][:2])
    clear_conflicts(base)
    to_goals(base)
    assert flags(base)[1] == R.MATCHED
    # stacked straight from its goal, without being restored first: phase 2 never latches
    to_starts(base, skip=(a,))
    place(base, a, b_xy, z=top)
    assert flags(base) == (False, R.MATCHED, False)
    to_starts(base)
    assert flags(base) == (False, R.RESTORED, False)
    place(base, a, b_xy + [0.03, 0.0], z=top)  # on top, but 3 cm off the base's centre
    assert not flags(base)[0]
    place(base, a, b_xy + [0.0, 0.07])  # beside it on the table
    assert not flags(base)[0]
    place(base, a, b_xy + [0.01, 0.0], z=top)
    assert flags(base) == (True, R.RESTORED, False)
    # the base moved off its start (with the object on it): no success
    place(base, b, b_xy + [0.05, 0.0])
    place(base, a, b_xy + [0.05, 0.0], z=top)
    assert not flags(base)[0]


# --------------------------------------------------------------------------------------------- #
# the oracle
# --------------------------------------------------------------------------------------------- #
def _check_rollout(rollout):
    assert rollout.success, rollout.failure
    executed = sum(p["executed"] for p in rollout.primitive_infos)
    assert executed == len(rollout.primitive_infos) == rollout.horizon == rollout.num_keyframes


def test_oracle_moves_a_distractor_off_a_goal_first(env):
    seed = first_seed_where(env, lambda b: b.episode.extra["conflicts"])
    base = env.unwrapped
    conflicts = base.episode.extra["conflicts"]
    assert all(key[0] == "spot" and name in conflicts for key, name, *_ in base.pending_moves())
    starts = np.array([base.episode.poses[d][:2] for d in conflicts])
    rollout = run_oracle(env, seed)
    _check_rollout(rollout)
    first_pick = np.array(rollout.actions[0]["pose0_position"])
    assert np.linalg.norm(starts - first_pick, axis=1).min() < 0.05  # a distractor is picked first


def test_oracle_plans_ahead(env):
    """The dry run of the primitive's motion plans answers (the oracle skips grasps it rejects):
    a reachable move plans, a place beyond the arm's reach and a pick at an empty spot do not."""
    env.reset(seed=0)
    base = env.unwrapped
    _, name, dest, _, _ = base.pending_moves()[0]
    x, y, closing, _ = world_grasps(base.object_info[name].shape, base._p(name)[:2], base._yaw(name))[0]
    assert base.oracle._plans_exist((x, y), closing, dest, closing) is True
    assert base.oracle._plans_exist((x, y), closing, (0.9, 0.0), closing) is False
    empty = np.array([0.08, 0.28])
    assert min(np.linalg.norm(base._p(n)[:2] - empty) for n in base._actors) > 0.06
    assert base.oracle._plans_exist(empty, closing, dest, closing) is False


def test_oracle_solves_l3(env_l3):
    for kind in ("rotate", "stack"):
        seed = first_seed_where(env_l3, demand_is(kind))
        rollout = run_oracle(env_l3, seed)
        _check_rollout(rollout)
        assert env_l3.unwrapped.horizon == 2 * env_l3.unwrapped.episode.extra["num_targets"] + \
            len(env_l3.unwrapped.episode.extra["conflicts"]) + 1


# --------------------------------------------------------------------------------------------- #
# prompt and levels
# --------------------------------------------------------------------------------------------- #
def _check_assets(base):
    prompt = base.prompt
    image_names = [n for n in prompt.placeholders if n not in prompt.words]
    assert set(image_names) == set(prompt.assets)
    for name in image_names:
        asset = prompt.assets[name]
        assert set(asset.images) == {"front", "top"}
        for view, img in asset.images.items():
            rgb, seg = img["rgb"], img["segmentation"]
            assert rgb.std() > 1.0, (name, view)
            shown = {asset.segmentation_ids.get(int(i)) for i in np.unique(seg)} - {None}
            assert shown == {o.name for o in asset.objects}, (name, view)
    return prompt


def test_prompt_train(env):
    first_seed_where(env, lambda b: b.episode.extra["num_targets"] >= 2)
    base = env.unwrapped
    prompt = _check_assets(base)
    assert prompt.template == R.PROMPT_TEMPLATE and prompt.placeholders == ["scene"]
    scene = prompt.assets["scene"]
    assert scene.kind == "scene"
    assert sorted(o.name for o in scene.objects) == sorted(base.objects_with_role("target"))
    for o, pose in zip(scene.objects, scene.poses):
        np.testing.assert_allclose(pose, goals(base)[o.name])
    pairs = [(base.object_info[n].shape, base.object_info[n].texture) for n in base._actors]
    assert len(set(pairs)) == len(pairs)  # the scene image is unambiguous


def test_prompt_l3_demands(env_l3):
    seen = set()
    for seed in range(8):
        env_l3.reset(seed=seed)
        base = env_l3.unwrapped
        d = base.episode.extra["demand"]
        seen.add(d["kind"])
        if d["kind"] == "rotate":
            assert base.episode.template == R.ROTATE_TEMPLATE
            assert base.episode.words == {"angle": str(d["angle_deg"])}
            assert list(base.episode.assets["object"].placements) == [d["object"]]
        else:
            assert base.episode.template == R.STACK_TEMPLATE
            assert list(base.episode.assets["object"].placements) == [d["object"]]
            assert list(base.episode.assets["base_object"].placements) == [d["base"]]
    assert seen == {"rotate", "stack"}
    first_seed_where(env_l3, demand_is("stack"))
    prompt = _check_assets(env_l3.unwrapped)
    assert prompt.text.endswith("Finally stack {object} on {base_object}.")
    first_seed_where(env_l3, demand_is("rotate"))
    prompt = _check_assets(env_l3.unwrapped)
    assert prompt.text.endswith(f"Finally rotate {{object}} {prompt.words['angle']} degrees.")


def test_l2_uses_swapped_textures():
    env = make_task_env(TASK, level="L2", size=3, num_distractors=1, camera_size=32)
    try:
        l2, train = load_partition("L2"), load_partition("train")
        for seed in range(6):
            env.reset(seed=seed)
            base = env.unwrapped
            assert base.prompt.template == R.PROMPT_TEMPLATE
            for name, info in base.object_info.items():
                assert info.texture in l2.textures("dragged") and info.shape in l2.shapes("dragged")
                assert ("dragged", info.texture) not in train.role_texture_pairs()
    finally:
        env.close()
