"""The tabletop world (`CotdTabletop-v1`): rendering, segmentation, hiding the robot, seeding,
input validation, the no-Vulkan message, the reachability of the workspace and how a scene is
cleared.

Two envs are built for the module: 64 px with the robot hidden (the default) and 96 px with
the robot shown."""

from __future__ import annotations

import gc
import os
import subprocess
import sys
import weakref
from pathlib import Path

import numpy as np
import pytest
import torch

from cotd_maniskill.primitives import MotionPlanner, top_down_pose
from cotd_maniskill.tabletop_env import DEFAULT_OBJECTS, VIEWS, ObjectSpec, TabletopEnv
from cotd_maniskill.workspace import TRANSIT_HEIGHT, WORKSPACE

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def env64(make_tabletop):
    return make_tabletop(camera_size=64)  # hide_robot=True is the default


@pytest.fixture(scope="module")
def env96(make_tabletop):
    return make_tabletop(camera_size=96, hide_robot=False)


def robot_ids(base) -> set[int]:
    return {int(link.per_scene_id[0]) for link in base.agent.robot.links}


def seen_ids(views) -> set[int]:
    return {int(i) for v in views.values() for i in np.unique(v["segmentation"])}


def hand_over_workspace(base):
    """Put the arm (no physics step) with the hand 10 cm above the workspace centre."""
    q = MotionPlanner(base).ik(top_down_pose((*WORKSPACE.center, 0.10), 0.0))
    assert q is not None
    base.agent.robot.set_qpos(torch.as_tensor(q, dtype=torch.float32)[None])


# --------------------------------------------------------------------------------------------- #
# rendering and segmentation
# --------------------------------------------------------------------------------------------- #
@pytest.mark.parametrize("which, size", [("env64", 64), ("env96", 96)])
def test_render_not_blank_and_segmentation_maps_to_spawned_objects(request, which, size):
    env = request.getfixturevalue(which)
    env.reset(seed=0)
    base = env.unwrapped
    names = {a.name for a in base.scene_objects}
    assert len(names) == len(DEFAULT_OBJECTS)
    # the map's ids are the actors' per-scene ids, and say what each actor is
    assert set(base.segmentation_map) == {int(a.per_scene_id[0]) for a in base.scene_objects}
    for actor, spec in zip(base.scene_objects, DEFAULT_OBJECTS):
        info = base.segmentation_map[int(actor.per_scene_id[0])]
        assert (info.name, info.shape, info.texture) == (actor.name, spec.shape, spec.texture)

    views = base.render_views()
    assert set(views) == set(VIEWS)
    for name, v in views.items():
        rgb, seg = v["rgb"], v["segmentation"]
        assert rgb.shape == (size, size, 3) and rgb.dtype == np.uint8, name
        assert seg.shape == (size, size) and seg.dtype == np.int32, name
        assert rgb.std() > 10, f"{name} view is blank"
        seen = base.objects_in_mask(seg)
        assert seen and set(seen) <= names, name
        for obj, count in seen.items():  # an object's pixels differ from the rest of the image
            mask = np.isin(seg, [i for i, o in base.segmentation_map.items() if o.name == obj])
            assert count == mask.sum()
            assert np.abs(rgb[mask].mean(0) - rgb[~mask].mean(0)).max() > 20, (name, obj)
    # from the top every spawned object is seen
    assert set(base.objects_in_mask(views["top"]["segmentation"])) == names
    # plain-coloured objects look their colour from the top (red block, blue ring, yellow star)
    top = views["top"]
    colour = {}
    for i, o in base.segmentation_map.items():
        colour[o.texture] = top["rgb"][top["segmentation"] == i].mean(0)
    r, g, b = colour["red"]
    assert r > g + 30 and r > b + 30
    r, g, b = colour["blue"]
    assert b > r + 30 and b > g
    r, g, b = colour["yellow"]
    assert r > b + 30 and g > b + 30


def test_objects_in_mask_ignores_unknown_ids(env64):
    base = env64.unwrapped
    some_id, info = next(iter(base.segmentation_map.items()))
    seg = np.array([[0, some_id], [some_id, 99999]], dtype=np.int32)
    assert base.objects_in_mask(seg) == {info.name: 2}


def test_hide_robot(env64, env96):
    hidden, shown = env64.unwrapped, env96.unwrapped
    for base in (hidden, shown):
        base.reset(seed=1)
        hand_over_workspace(base)
    assert not seen_ids(hidden.render_views()) & robot_ids(hidden)
    views = shown.render_views()
    assert robot_ids(shown) & {int(i) for i in np.unique(views["top"]["segmentation"])}
    # the per-call override works both ways, and the env's setting is kept
    assert robot_ids(hidden) & seen_ids(hidden.render_views(hide_robot=False))
    assert not seen_ids(shown.render_views(hide_robot=True)) & robot_ids(shown)
    assert robot_ids(shown) & seen_ids(shown.render_views())
    assert not seen_ids(hidden.render_views()) & robot_ids(hidden)


# --------------------------------------------------------------------------------------------- #
# seeding
# --------------------------------------------------------------------------------------------- #
def object_poses(env) -> torch.Tensor:
    return torch.stack([a.pose.raw_pose[0] for a in env.unwrapped.scene_objects]).clone()


def test_same_seed_same_poses_different_seed_different(env64):
    env64.reset(seed=7)
    a = object_poses(env64)
    env64.reset(seed=8)
    b = object_poses(env64)
    env64.reset(seed=7)
    c = object_poses(env64)
    assert torch.equal(a, c)
    assert (a[:, :2] - b[:, :2]).abs().max() > 0.01
    # objects start upright, inside the workspace
    for xy in a[:, :2].numpy():
        assert WORKSPACE.contains(xy)


# --------------------------------------------------------------------------------------------- #
# bad input
# --------------------------------------------------------------------------------------------- #
def test_unknown_shape_or_texture_lists_valid_names():
    with pytest.raises(ValueError, match="valid shapes: .*block.*star"):
        ObjectSpec("dodecahedron", "red")
    with pytest.raises(ValueError, match="valid textures: .*checkerboard.*red"):
        ObjectSpec("block", "plaid_nope")


def test_bad_env_arguments(make_tabletop):
    # all refused before the (slow) scene is built
    with pytest.raises(ValueError, match="valid shapes"):
        make_tabletop(objects=[("dodecahedron", "red")])
    with pytest.raises(ValueError, match="valid textures"):
        make_tabletop(objects=[{"shape": "block", "texture": "plaid_nope"}])
    with pytest.raises(ValueError, match=r"robot_uids must be one of \['panda', 'panda_spatula', "
                                         r"'panda_stick'\], got 'ur5e'"):
        make_tabletop(robot_uids="ur5e")
    for size in (4, (64, 7), (0, 64)):
        with pytest.raises(ValueError, match="camera_size must be at least 8 px"):
            make_tabletop(camera_size=size)


def test_render_views_unknown_view(env64):
    with pytest.raises(ValueError, match=r"unknown views \['side'\]; valid: \['front', 'top'\]"):
        env64.unwrapped.render_views(("top", "side"))


# --------------------------------------------------------------------------------------------- #
# no Vulkan
# --------------------------------------------------------------------------------------------- #
NO_VULKAN_SCRIPT = """
import sys
from cotd_maniskill.vulkan import VulkanUnavailableError, ensure_vulkan
try:
    ensure_vulkan()
except VulkanUnavailableError as err:
    print(err)
    sys.exit(3)
"""


def test_no_vulkan_driver_says_what_to_install():
    env = {
        **os.environ,
        "VK_ICD_FILENAMES": "/nonexistent.json",
        "VK_DRIVER_FILES": "/nonexistent.json",  # newer loaders read this one first
        "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]),
    }
    run = subprocess.run([sys.executable, "-c", NO_VULKAN_SCRIPT], env=env, cwd=REPO,
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 3, run.stdout + run.stderr
    assert "mesa-vulkan-drivers" in run.stdout and "bookworm-backports" in run.stdout
    assert "Traceback" not in run.stdout + run.stderr


# --------------------------------------------------------------------------------------------- #
# reachability
# --------------------------------------------------------------------------------------------- #
def test_workspace_corners_reachable_top_down(env64):
    env64.reset(seed=0)
    planner = MotionPlanner(env64.unwrapped)
    misses = []
    for x in (WORKSPACE.x_min, WORKSPACE.x_max):
        for y in (WORKSPACE.y_min, WORKSPACE.y_max):
            for z in (0.01, TRANSIT_HEIGHT):
                for yaw in (-np.pi / 2, -np.pi / 4, 0.0, np.pi / 4):
                    # a parallel gripper is the same at yaw and yaw + pi
                    if all(planner.ik(top_down_pose((x, y, z), a)) is None for a in (yaw, yaw + np.pi)):
                        misses.append((x, y, z, round(yaw, 2)))
    assert not misses, f"unreachable top-down poses (x, y, z, yaw): {misses}"


@pytest.mark.skipif(torch.cuda.is_available(), reason="a machine without CUDA")
def test_a_machine_without_cuda_asks_for_the_cpu_renderer_and_is_not_warned(env64):
    """ManiSkill's default CUDA renderer falls back to the CPU with a warning on every env here."""
    assert env64.unwrapped.backend.render_backend == "sapien_cpu"


# --------------------------------------------------------------------------------------------- #
# clearing a scene
# --------------------------------------------------------------------------------------------- #
def test_a_clear_freezes_what_outlives_the_old_scene_once_and_close_gives_it_back(make_tabletop, monkeypatch):
    """Once an env's old scene is gone, what is alive is frozen out of the collector's sight,
    once until an env is closed (a second env's scene is not frozen again at each clear);
    closing an env unfreezes it all. Scenes are freed at every reconfiguring reset."""
    gc.unfreeze()
    monkeypatch.setattr(TabletopEnv, "_frozen", False)
    env = make_tabletop(primitives=True)
    other = None
    try:
        frozen = gc.get_freeze_count()
        assert frozen > 0  # at the construction's clear: no scene yet
        other = make_tabletop()
        for seed in range(2):
            old = weakref.ref(env.unwrapped.scene)
            env.reset(seed=seed, options={"reconfigure": True})
            assert old() is None, "the old scene outlived a reconfiguring reset"
            assert gc.get_freeze_count() <= frozen  # nothing more frozen: other's scene stays in sight
        other.close()
        assert gc.get_freeze_count() == 0
        env.reset(seed=2, options={"reconfigure": True})
        assert gc.get_freeze_count() > 0  # frozen again, with the old scene gone
    finally:
        for e in (other, env):
            if e is not None:
                e.close()
    assert gc.get_freeze_count() == 0
