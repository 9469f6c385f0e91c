"""Motion-planned primitives: pick_place accuracy, rotation and placing into a container, push
with the spatula, refused primitives that leave the scene untouched, and what `info` says.

Envs are built once for the module; every test resets with its own seeds."""

from __future__ import annotations

import logging

import gymnasium as gym
import numpy as np
import pytest
import torch
from transforms3d.quaternions import quat2mat

from cotd_maniskill.assets.shapes import ALL_SHAPES, CONTAINERS, SHAPES
from cotd_maniskill.bench import random_target
from cotd_maniskill.primitives import object_xy, object_yaw, primitive_action as action, push_stroke
from cotd_maniskill.primitives import VIA_RISE, Failure, MotionPlanner, PrimitiveActionWrapper, PrimitiveExecutor
from cotd_maniskill.primitives import PrimitiveFailed, wrap_angle
from cotd_maniskill.tabletop_env import ObjectSpec
from cotd_maniskill.workspace import WORKSPACE

N_SEEDS = 20


@pytest.fixture(scope="module")
def block_env(make_tabletop):
    return make_tabletop(primitives=True, objects=[ObjectSpec("block", "red")])


@pytest.fixture(scope="module")
def shapes_env(make_tabletop):
    objects = [ObjectSpec("heart", "red"), ObjectSpec("L_block", "blue"), ObjectSpec("block", "yellow"),
               ObjectSpec("bowl", "green")]
    return make_tabletop(primitives=True, objects=objects)


@pytest.fixture(scope="module")
def spatula_env(make_tabletop):
    return make_tabletop(primitives=True, robot_uids="panda_spatula", objects=[ObjectSpec("small_block", "purple")])


# Where the shapes env's objects are put for a test: far apart, none on another's path.
LAYOUT = {"heart_0": (-0.22, 0.18, 0.4), "L_block_1": (-0.02, 0.20, -1.0),
          "block_2": (-0.24, -0.20, 0.3), "bowl_3": (-0.05, -0.15, 0.0)}


def lay_out(env, seed: int) -> dict:
    env.reset(seed=seed)
    base = env.unwrapped
    objects = {a.name: a for a in base.scene_objects}
    for name, (x, y, yaw) in LAYOUT.items():
        base.set_object_pose(objects[name], (x, y), yaw + 0.9 * seed)
    return objects


# --------------------------------------------------------------------------------------------- #
# pick_place
# --------------------------------------------------------------------------------------------- #
@pytest.fixture(scope="module")
def block_runs(block_env):
    """pick_place of a block from its centre to a random target, one seed per run."""
    rng = np.random.default_rng(0)
    runs = []
    for seed in range(N_SEEDS):
        block_env.reset(seed=seed)
        block = block_env.unwrapped.scene_objects[0]
        xy0, yaw0 = object_xy(block), object_yaw(block)
        xy1 = random_target(rng, xy0, margin=0.05, min_dist=0.08)
        _, _, _, _, info = block_env.step(action(xy0, yaw0, xy1, yaw0))
        runs.append({"seed": seed, "info": info, "target": xy1, "error": np.linalg.norm(object_xy(block) - xy1),
                     "z": float(block.pose.p[0, 2])})
    return runs


def test_planning_leaves_the_loggers_as_they_were(block_runs):
    """mplib adds a console handler to toppra's logger at every plan; the planner takes it off."""
    assert len(logging.getLogger("toppra").handlers) <= 1  # toppra's own NullHandler


def test_pick_place_block_within_1cm(block_runs):
    good = [r for r in block_runs if r["info"]["primitive"]["executed"] and r["error"] < 0.01]
    report = [(r["seed"], r["info"]["primitive"]["failure"], round(r["error"] * 100, 2)) for r in block_runs]
    assert len(good) >= N_SEEDS - 1, f"(seed, failure, error cm): {report}"
    for r in good:  # set down upright on the table
        assert r["z"] == pytest.approx(SHAPES["block"].rest_z(), abs=2e-3)


def test_info_of_an_executed_primitive(block_runs):
    info = block_runs[0]["info"]
    p = info["primitive"]
    assert {"executed", "failure", "detail", "control_steps"} <= set(p)
    assert p["executed"] is True and p["failure"] is None and p["detail"] == ""
    assert isinstance(p["control_steps"], int) and p["control_steps"] > 0
    assert p["picked"] == "block_0" and p["grasp_attempts"] >= 1
    assert info["primitive_count"] == 1


@pytest.mark.parametrize("name", ["heart_0", "L_block_1"])
def test_pick_place_turns_by_yaw_difference(shapes_env, name):
    """yaw1 - yaw0 = pi/2 turns a shape with no symmetry by pi/2; pose0 is one of the shape's
    grasps, pose1 that grasp on the object at its target pose."""
    base = shapes_env.unwrapped
    spec = SHAPES[base.object_info[name].shape]
    target = np.array([-0.12, 0.0])
    for seed, k in ((0, 0), (1, len(spec.grasps) - 1)):
        actor = lay_out(shapes_env, seed)[name]
        x, y, yaw = *object_xy(actor), object_yaw(actor)
        gx0, gy0, ga0 = spec.world_grasps(x, y, yaw)[k]
        gx1, gy1, ga1 = spec.world_grasps(*target, yaw + np.pi / 2)[k]
        assert wrap_angle(ga1 - ga0 - np.pi / 2) == pytest.approx(0.0, abs=1e-9)
        _, _, _, _, info = shapes_env.step(action((gx0, gy0), ga0, (gx1, gy1), ga1))
        assert info["primitive"]["executed"], info["primitive"]
        turned = wrap_angle(object_yaw(actor) - yaw - np.pi / 2)
        assert abs(turned) < np.deg2rad(10), f"seed {seed}, grasp {k}: off by {np.rad2deg(turned):.1f} deg"
        assert np.linalg.norm(object_xy(actor) - target) < 0.015


def test_pick_place_into_bowl(shapes_env):
    base = shapes_env.unwrapped
    bowl_spec, block_spec = CONTAINERS["bowl"], SHAPES["block"]
    for seed in range(3):
        objects = lay_out(shapes_env, seed)
        block, bowl = objects["block_2"], objects["bowl_3"]
        bowl_xy, bowl_yaw = object_xy(bowl), object_yaw(bowl)
        _, _, _, _, info = shapes_env.step(action(object_xy(block), object_yaw(block), bowl_xy, 0.3))
        assert info["primitive"]["executed"], info["primitive"]
        # inside: within the container's inner region (its own frame), resting on its floor
        c, s = np.cos(bowl_yaw), np.sin(bowl_yaw)
        local = np.array([[c, s], [-s, c]]) @ (object_xy(block) - bowl_xy)
        assert np.all(np.abs(local) <= bowl_spec.inner_half_extents), (seed, local)
        assert np.linalg.norm(local) < 0.01, (seed, local)
        bowl_bottom = float(bowl.pose.p[0, 2]) - bowl_spec.rest_z()
        expected_z = bowl_bottom + block_spec.place_z(container=bowl_spec)
        assert float(block.pose.p[0, 2]) == pytest.approx(expected_z, abs=3e-3), seed
        assert base.agent.is_grasping(block)[0].item() is False


# --------------------------------------------------------------------------------------------- #
# push
# --------------------------------------------------------------------------------------------- #
def test_push_small_block_to_target(spatula_env):
    base = spatula_env.unwrapped
    block = base.scene_objects[0]
    half = ALL_SHAPES["small_block"].footprint[0]
    rng = np.random.default_rng(1)
    errors = []
    for seed in range(4):
        spatula_env.reset(seed=seed)
        xy0 = object_xy(block)
        while True:
            target = random_target(rng, xy0, margin=0.05, min_dist=0.08)
            start, end = push_stroke(xy0, target, half)
            # the stroke starts behind the block: inside the workspace; a sweep's length
            if WORKSPACE.contains(start) and WORKSPACE.contains(end) and np.linalg.norm(target - xy0) < 0.25:
                break
        _, _, _, _, info = spatula_env.step(action(start, 0.0, end, 0.0))
        assert info["primitive"]["executed"], info["primitive"]
        assert info["primitive"]["control_steps"] > 0
        errors.append(np.linalg.norm(object_xy(block) - target))
    assert max(errors) < 0.02, f"errors (cm): {np.round(np.array(errors) * 100, 2)}"


def refuse_moves(monkeypatch, what: str, times: int) -> list:
    """Make the executor's first `times` moves to `what` have no motion plan; returns the list
    of the moves refused."""
    real, refused = PrimitiveExecutor._move, []

    def move(self, pose, to, *args, **kwargs):
        if to == what and len(refused) < times:
            refused.append(pose)
            raise PrimitiveFailed(Failure.PLANNING_FAILED, f"no motion plan to {to}")
        return real(self, pose, to, *args, **kwargs)

    monkeypatch.setattr(PrimitiveExecutor, "_move", move)
    return refused


@pytest.mark.parametrize("what", ["the grasp pose", "the place pose"])
def test_pick_place_tries_another_yaw_where_one_has_no_plan(block_env, monkeypatch, what):
    block_env.reset(seed=5)
    block = block_env.unwrapped.scene_objects[0]
    xy0, yaw0 = object_xy(block), object_yaw(block)
    target = xy0 + np.array([0.0, 0.08 if xy0[1] < 0 else -0.08])
    refused = refuse_moves(monkeypatch, what, times=1)
    _, _, _, _, info = block_env.step(action(xy0, yaw0, target, yaw0))
    assert len(refused) == 1
    assert info["primitive"]["executed"], info["primitive"]
    assert np.linalg.norm(object_xy(block) - target) < 0.01
    # the yaw that had no plan was not the one used
    used = info["primitive"]["extra"]["yaw_pick" if what == "the grasp pose" else "yaw_place"]
    refused_closing = _closing_yaw(refused[0])
    assert abs(wrap_angle(used - refused_closing)) > 1e-3


def _closing_yaw(pose: np.ndarray) -> float:
    """The yaw of the fingers' closing axis of a top-down TCP pose [x, y, z, qw, qx, qy, qz]."""
    axis = quat2mat(pose[3:7])[:, 1]
    return float(np.arctan2(axis[1], axis[0]))


def test_a_transit_with_no_direct_plan_goes_by_way_of_a_higher_pose(block_env, monkeypatch):
    block_env.reset(seed=5)
    block = block_env.unwrapped.scene_objects[0]
    xy0, yaw0 = object_xy(block), object_yaw(block)
    target = xy0 + np.array([0.0, 0.08 if xy0[1] < 0 else -0.08])
    real, planned, refused = MotionPlanner.plan, [], []

    def plan(self, pose, slowdown=1, min_height=None):
        planned.append(np.asarray(pose, float).copy())
        if min_height is not None and not refused and np.linalg.norm(pose[:2] - target) < 0.03:
            refused.append(pose)  # the direct transit to above the place pose: no plan
            return None
        return real(self, pose, slowdown, min_height)

    monkeypatch.setattr(MotionPlanner, "plan", plan)
    _, _, _, _, info = block_env.step(action(xy0, yaw0, target, yaw0))
    assert refused and info["primitive"]["executed"], info["primitive"]
    high = [p for p in planned if p[2] >= refused[0][2] + VIA_RISE - 1e-6]
    assert len(high) == 2  # straight up, then across at that height, then down
    assert np.linalg.norm(object_xy(block) - target) < 0.01


def test_pick_place_without_any_way_down_is_a_planning_failure(block_env, monkeypatch):
    block_env.reset(seed=5)
    block = block_env.unwrapped.scene_objects[0]
    xy0, yaw0 = object_xy(block), object_yaw(block)
    before = block.pose.raw_pose[0].clone()
    refused = refuse_moves(monkeypatch, "the grasp pose", times=100)
    _, _, _, _, info = block_env.step(action(xy0, yaw0, xy0 + np.array([0.05, 0.0]), yaw0))
    p = info["primitive"]
    assert p["executed"] is False and p["failure"] == Failure.PLANNING_FAILED.value, p
    assert p["grasp_attempts"] == 0 and len(refused) > 1 and p["detail"].count("yaw offset") == len(refused)
    assert torch.allclose(block.pose.raw_pose[0], before, atol=1e-4)


# --------------------------------------------------------------------------------------------- #
# refused primitives
# --------------------------------------------------------------------------------------------- #
def scene_state(env):
    base = env.unwrapped
    poses = torch.stack([a.pose.raw_pose[0] for a in base.scene_objects]).clone()
    return poses, base.agent.robot.get_qpos().clone()


def assert_refused(env, act, failure: Failure):
    before = scene_state(env)
    _, _, _, _, info = env.step(act)
    p = info["primitive"]
    assert p["executed"] is False and p["failure"] == failure.value, p
    assert p["detail"] and p["control_steps"] == 0
    after = scene_state(env)
    assert torch.equal(before[0], after[0]) and torch.equal(before[1], after[1])
    return p


@pytest.mark.parametrize("outside", ["pose0", "pose1"])
def test_outside_workspace_refused_scene_unchanged(block_env, outside):
    block_env.reset(seed=3)
    block = block_env.unwrapped.scene_objects[0]
    xy, yaw = object_xy(block), object_yaw(block)
    far = np.array([WORKSPACE.x_max + 0.05, 0.0])
    act = action(far, yaw, xy, yaw) if outside == "pose0" else action(xy, yaw, far, yaw)
    p = assert_refused(block_env, act, Failure.OUT_OF_WORKSPACE)
    assert "outside the workspace" in p["detail"]


def test_nothing_to_pick_refused(block_env):
    block_env.reset(seed=4)
    xy = object_xy(block_env.unwrapped.scene_objects[0])
    empty = random_target(np.random.default_rng(0), xy, margin=0.05, min_dist=0.1)
    p = assert_refused(block_env, action(empty, 0.0, WORKSPACE.center, 0.0), Failure.GRASP_MISSED)
    assert "nothing to pick" in p["detail"]


def test_push_outside_workspace_refused(spatula_env):
    spatula_env.reset(seed=0)
    xy = object_xy(spatula_env.unwrapped.scene_objects[0])
    assert_refused(spatula_env, action(xy, 0.0, (0.0, WORKSPACE.y_max + 0.1), 0.0), Failure.OUT_OF_WORKSPACE)


def test_wrong_end_effector(block_env, spatula_env):
    for env, run in ((spatula_env, lambda ex, xy: ex.pick_place(xy, 0.0, WORKSPACE.center, 0.0)),
                     (block_env, lambda ex, xy: ex.push(xy, WORKSPACE.center))):
        env.reset(seed=0)
        before = scene_state(env)
        result = run(env.executor, object_xy(env.unwrapped.scene_objects[0]))
        assert not result.executed and result.failure is Failure.WRONG_END_EFFECTOR
        assert result.as_info()["failure"] == "wrong_end_effector" and result.control_steps == 0
        after = scene_state(env)
        assert torch.equal(before[0], after[0]) and torch.equal(before[1], after[1])


def test_missing_action_key(block_env):
    block_env.reset(seed=0)
    act = action((0.0, 0.0), 0.0, (0.0, 0.1), 0.0)
    del act["pose1_rotation"]
    with pytest.raises(ValueError, match=r"missing \['pose1_rotation'\]; expected keys \['pose0_position', "):
        block_env.step(act)


def test_step_before_reset(block_env):
    with pytest.raises(RuntimeError, match="reset"):
        PrimitiveActionWrapper(block_env.env).step(action((0.0, 0.0), 0.0, (0.0, 0.1), 0.0))


def test_needs_joint_position_control(make_tabletop):
    env = make_tabletop(primitives=True, objects=[], control_mode="pd_ee_delta_pose")
    with pytest.raises(ValueError, match="control_mode='pd_joint_pos'.*'pd_ee_delta_pose'"):
        env.reset(seed=0)


def test_action_space_is_vimas(block_env):
    space = block_env.action_space
    assert isinstance(space, gym.spaces.Dict)
    assert set(space.spaces) == {"pose0_position", "pose0_rotation", "pose1_position", "pose1_rotation"}
    np.testing.assert_allclose(space["pose0_position"].low, WORKSPACE.low)
    np.testing.assert_allclose(space["pose1_position"].high, WORKSPACE.high)
