"""PickInOrderThenRestore-v1 (`tasks.pick_in_order_then_restore`): success rules against
hand-set scenes, the container grid, the oracle's picks, the prompt, L2 / L3 and the task's own
bad input. What every task keeps (oracle solves, determinism, state round trip, levels, sizes)
is tested in tests/test_tasks.py.

One env per level (and one at the largest size) is built for the module and reused across
seeds with `reset(seed=...)`: env creation costs about a second.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import tasks  # noqa: F401  (registers the tasks)
from cotd_maniskill.assets.partitions import load_partition
from cotd_maniskill.assets.shapes import ALL_SHAPES
from cotd_maniskill.workspace import WORKSPACE
from tasks import TASKS
from tasks.geometry import yaw_error
from tasks.pick_in_order_then_restore.env import (
    CELL_GAP,
    POSITION_TOLERANCE,
    YAW_TOLERANCE,
    PickInOrderThenRestoreEnv,
    _xy_bounds,
    l3_angles,
    prompt_template,
)

TASK = "PickInOrderThenRestore-v1"


@pytest.fixture(scope="module")
def env(make_task):
    return make_task(TASK, level="train", camera_size=128)  # small objects: ~3 px at 64 px


@pytest.fixture(scope="module")
def env_l3(make_task):
    return make_task(TASK, level="L3", camera_size=32)


@pytest.fixture(scope="module")
def env_l2(make_task):
    return make_task(TASK, level="L2", camera_size=32)


@pytest.fixture(scope="module")
def env_big(make_task):
    return make_task(TASK, level="train", size=PickInOrderThenRestoreEnv.max_size_that_fits(), camera_size=32)


# ------------------------------------------------------------------ helpers
def put(base, container: str, offset=(0.0, 0.0), yaw: float | None = None, lift: float = 0.0):
    """Set the dragged object down at rest in `container` (offset in the container frame)."""
    name = base.dragged_name
    cx, cy = base.xy(container)
    cyaw = base.yaw(container)
    c, s = np.cos(cyaw), np.sin(cyaw)
    xy = (cx + c * offset[0] - s * offset[1], cy + s * offset[0] + c * offset[1])
    spec = ALL_SHAPES[base.object_info[name].shape]
    z = spec.place_z(container=ALL_SHAPES[base.episode.extra["container_shape"]]) + lift
    base.set_object_pose(base.actor(name), xy, base.yaw(name) if yaw is None else yaw, z)
    return {k: bool(v[0]) for k, v in base.evaluate().items()}


def phase(base) -> int:
    return int(base.task_state["next_target"][0])


# ------------------------------------------------------------------ registration and docs
def test_registered():
    assert TASKS[TASK] is PickInOrderThenRestoreEnv
    assert TASK in gym.registry
    assert PickInOrderThenRestoreEnv.PROMPT_TEMPLATE == (
        "Put {object} into {container_1} then {container_2}. Finally restore it into its original container.")


# ------------------------------------------------------------------ success checks on hand-set scenes
def test_not_solved_right_after_reset(env):
    for seed in (0, 1):
        env.reset(seed=seed)
        base = env.unwrapped
        info = base.evaluate()
        assert not info["success"][0] and not info["fail"][0]
        assert phase(base) == 0
        # the object starts resting in its origin container
        assert base.container_at(base.actor(base.dragged_name).pose.p[0].numpy()) == 0
        assert base.max_primitives == base.num_targets + 2 == 4 and base.horizon == 3


def test_visits_in_order_then_restore_succeeds(env):
    env.reset(seed=3)
    base = env.unwrapped
    t1, t2 = base.episode.extra["targets"]
    origin = base.episode.extra["origin"]
    assert not put(base, origin)["success"]  # in the origin before any target: nothing yet
    r = put(base, t1)
    assert phase(base) == 1 and not r["success"] and not r["fail"]
    assert phase(base) == 1 and not put(base, t1)["fail"]  # staying in a visited target is fine
    r = put(base, origin)  # back to the origin too early: neither progress nor failure
    assert phase(base) == 1 and not r["success"] and not r["fail"]
    r = put(base, t2)
    assert phase(base) == 2 and not r["success"]
    r = put(base, origin, offset=(0.02, -0.02))
    assert r["success"] and not r["fail"]


def test_transit_and_off_centre_do_not_count(env):
    env.reset(seed=4)
    base = env.unwrapped
    t1 = base.episode.extra["targets"][0]
    put(base, t1, lift=0.12)  # carried over the target at transit height
    assert phase(base) == 0
    put(base, t1, lift=0.02)  # hovering 2 cm above its floor
    assert phase(base) == 0
    put(base, t1, offset=(POSITION_TOLERANCE + 0.01, 0.0))  # resting, but 4 cm off-centre
    assert phase(base) == 0
    put(base, t1, offset=(POSITION_TOLERANCE - 0.005, 0.0))
    assert phase(base) == 1


def test_later_target_first_fails_and_latches(env):
    env.reset(seed=5)
    base = env.unwrapped
    t1, t2 = base.episode.extra["targets"]
    r = put(base, t2)
    assert r["fail"] and r["fail_order"] and not r["fail_distractor"] and not r["success"]
    put(base, t1)
    put(base, t2)
    r = put(base, base.episode.extra["origin"])
    assert r["fail"] and not r["success"] and phase(base) == 0


def test_distractor_visit_fails(env):
    env.reset(seed=6)
    base = env.unwrapped
    distractors = base.episode.extra["distractors"]
    assert len(distractors) == 3  # VIMA's 2 x 3 grid: origin + 2 targets + 3 distractors
    put(base, base.episode.extra["targets"][0])
    r = put(base, distractors[1])
    assert r["fail"] and r["fail_order"] and r["fail_distractor"] and not r["success"]
    # also once every target was visited, on the way back to the origin
    for d in distractors:
        env.reset(seed=6)
        for t in base.episode.extra["targets"]:
            put(base, t)
        assert phase(base) == 2
        r = put(base, d)
        assert r["fail"] and r["fail_distractor"], d
        assert not put(base, base.episode.extra["origin"])["success"]


def test_object_out_of_workspace_fails(env):
    env.reset(seed=7)
    base = env.unwrapped
    name = base.dragged_name
    base.set_object_pose(base.actor(name), (WORKSPACE.x_max + 0.08, 0.0), 0.0)
    r = {k: bool(v[0]) for k, v in base.evaluate().items()}
    assert r["fail"] and r["fail_out_of_workspace"] and not r["success"]


def test_layout_grid_geometry(env_big):
    """Every container lies inside the workspace, at least CELL_GAP from its neighbours."""
    base = env_big.unwrapped
    assert PickInOrderThenRestoreEnv.max_size_that_fits() == 6
    for seed in range(25):
        ep = base._sample_episode(np.random.RandomState(seed))
        shape = ep.extra["container_shape"]
        boxes = []
        for name in [ep.extra["origin"], *ep.extra["targets"], *ep.extra["distractors"]]:
            x, y, yaw = ep.poses[name]
            lo, hi = _xy_bounds(shape, yaw)
            boxes.append((np.array([x, y]) + lo, np.array([x, y]) + hi))
        assert len(boxes) == 8 and len(ep.extra["targets"]) == 6 and ep.horizon == 7
        for i, (lo, hi) in enumerate(boxes):
            assert np.all(lo >= WORKSPACE.low - 1e-9) and np.all(hi <= WORKSPACE.high + 1e-9)
            for lo2, hi2 in boxes[i + 1:]:
                gap = np.maximum(lo2 - hi, lo - hi2).max()
                assert gap >= CELL_GAP - 1e-6


# ------------------------------------------------------------------ budget and the oracle's picks
def test_budget_and_prompt_at_the_largest_size(env_big):
    env_big.reset(seed=0)
    base = env_big.unwrapped
    assert base.horizon == 7 and base.max_primitives == 8  # VIMA's K + 2
    assert base.prompt.text == prompt_template(6)


def test_next_pick_is_not_a_null_move_and_repeats_until_acted_on(env):
    env.reset(seed=13)
    base = env.unwrapped
    env.step(base.oracle_action())
    assert phase(base) == 1
    # the next pick does not start where the gripper was left (mplib cannot plan a null move)
    a = base.oracle_action()
    assert base.oracle_action() is a  # asking again without acting gives the same action
    m = base.agent.tcp.pose.to_transformation_matrix()[0].numpy()
    yaw0 = float(a["pose0_rotation"][0])
    across = np.array([-np.sin(yaw0), np.cos(yaw0)]) @ (a["pose0_position"] - m[:2, 3])
    line = abs((yaw0 - np.arctan2(m[1, 1], m[0, 1]) + np.pi / 2) % np.pi - np.pi / 2)
    assert abs(across) >= 0.0025 or line >= np.deg2rad(2)


# ------------------------------------------------------------------ prompt
def test_prompt_assets_rendered(env):
    env.reset(seed=14)
    base = env.unwrapped
    prompt = base.prompt
    assert prompt.template == prompt_template(2) == PickInOrderThenRestoreEnv.PROMPT_TEMPLATE
    assert prompt.placeholders == ["object", "container_1", "container_2"]
    shown = {"object": base.dragged_name, "container_1": base.episode.extra["targets"][0],
             "container_2": base.episode.extra["targets"][1]}
    for key, name in shown.items():
        asset = prompt.assets[key]
        assert asset.kind == "object" and [o.name for o in asset.objects] == [name]
        seg_id = int(base.actor(name).per_scene_id[0])
        for view in ("front", "top"):
            img = asset.images[view]
            assert img["rgb"].shape[-1] == 3 and img["rgb"].std() > 1.0
            assert (img["segmentation"] == seg_id).sum() > 20, (key, view)
            others = set(np.unique(img["segmentation"])) & (set(base.segmentation_map) - {seg_id})
            assert not others  # rendered alone
    assert prompt_template(1) == "Put {object} into {container_1}. Finally restore it into its original container."
    assert prompt_template(3, l3=True) == (
        "Put {object} into {container_1} then {container_2} then {container_3}. "
        "Finally restore it into its original container and rotate it {angle} degrees.")


# ------------------------------------------------------------------ levels
def test_l2_uses_swapped_textures(env_l2):
    l2, train = load_partition("L2"), load_partition("train")
    train_pairs = train.role_texture_pairs()
    base = env_l2.unwrapped
    for seed in range(3):
        env_l2.reset(seed=seed)
        for o in base.episode.objects:
            role = "dragged" if base.episode.roles[o.name] == "dragged" else "base"
            assert o.texture in l2.textures(role)
            assert (role, o.texture) not in train_pairs
        textures = [o.texture for o in base.episode.objects if base.episode.roles[o.name] != "dragged"]
        assert len(set(textures)) == len(textures) == 6


def test_l3_demand_in_prompt_and_checked(env_l3):
    env_l3.reset(seed=21)
    base = env_l3.unwrapped
    ex = base.episode.extra
    angle = ex["angle_deg"]
    assert base.prompt.words == {"angle": str(angle)}
    assert base.prompt.text.endswith(f"Finally restore it into its original container and rotate it {angle} degrees.")
    sym = ALL_SHAPES[base.object_info[base.dragged_name].shape].yaw_symmetry
    assert angle in l3_angles(base.object_info[base.dragged_name].shape)
    assert sym != 0 and yaw_error(np.deg2rad(angle), 0.0, sym) > YAW_TOLERANCE
    start_yaw = base.episode.poses[base.dragged_name][2]
    for t in ex["targets"]:
        put(base, t)
    assert phase(base) == 2
    assert not put(base, ex["origin"], yaw=start_yaw)["success"]  # not rotated
    assert not put(base, ex["origin"], yaw=start_yaw + np.deg2rad(angle) + 1.5 * YAW_TOLERANCE)["success"]
    assert put(base, ex["origin"], yaw=start_yaw + np.deg2rad(angle) + 0.5 * YAW_TOLERANCE)["success"]


def test_l3_angles_and_object_container_pairs():
    from cotd_maniskill.assets.shapes import CONTAINERS, SHAPES
    from tasks.pick_in_order_then_restore.oracle import pair_feasible

    for shape, spec in SHAPES.items():
        angles = l3_angles(shape)
        assert bool(angles) == (spec.yaw_symmetry != 0), shape
        for a in angles:  # never a symmetry: not rotating is at least 30 degrees off
            assert yaw_error(np.deg2rad(a), 0.0, spec.yaw_symmetry) >= 2 * YAW_TOLERANCE - 1e-9
    bad = {(s, c) for s in SHAPES for c in CONTAINERS if not pair_feasible(s, c)}
    assert bad == {("L_block", "bowl"), ("L_block", "frame")}


def test_train_and_l1_place_differently(env):
    base = env.unwrapped
    l1 = base._sample_episode  # the same code; only the level's random stream differs
    env.reset(seed=30)
    train_meta = base.episode.meta()
    base.level = "L1"
    try:
        l1_meta = l1(base._config_rng()).meta()
    finally:
        base.level = "train"
    assert l1_meta["poses"] != train_meta["poses"]
