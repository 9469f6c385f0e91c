"""Multimodal prompts: validation, text and segments, serialisable meta; object and scene assets
rendered in the task's own scene without disturbing it."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from cotd_maniskill.prompt import MultimodalPrompt, PromptAsset, render_asset, render_object_asset, render_scene_asset
from cotd_maniskill.tabletop_env import VIEWS, ObjectInfo, ObjectSpec

SIZE = 64


@pytest.fixture(scope="module")
def env(make_tabletop):
    objects = [ObjectSpec("block", "red"), ObjectSpec("heart", "blue"), ObjectSpec("ring", "yellow"),
               ObjectSpec("bowl", "green")]
    env = make_tabletop(objects=objects, camera_size=SIZE)
    env.reset(seed=0)
    return env


def info(name="block_0", shape="block", texture="red", category="pickable") -> ObjectInfo:
    return ObjectInfo(name, shape, texture, category)


def asset(kind="object", n=1) -> PromptAsset:
    return PromptAsset(kind, [info(f"block_{i}") for i in range(n)], [(0.0, 0.1 * i, 0.0) for i in range(n)])


def ids_of(base, names) -> dict[str, int]:
    return {a.name: int(a.per_scene_id[0]) for a in base.scene_objects if a.name in names}


def scene_ids_in(base, seg) -> set[int]:
    return {int(i) for i in np.unique(seg)} & set(base.segmentation_map)


# --------------------------------------------------------------------------------------------- #
# MultimodalPrompt and PromptAsset, no rendering
# --------------------------------------------------------------------------------------------- #
TEMPLATE = "Sweep {quantifier} {object} into {bounds} without exceeding {constraint}."


def sweep_prompt(**assets) -> MultimodalPrompt:
    assets = assets or {"object": asset(), "bounds": asset("scene"), "constraint": asset()}
    return MultimodalPrompt(TEMPLATE, assets=assets, words={"quantifier": "two"})


def test_prompt_validation():
    with pytest.raises(ValueError, match=r"placeholders without content \['constraint'\]"):
        MultimodalPrompt(TEMPLATE, assets={"object": asset(), "bounds": asset()}, words={"quantifier": "two"})
    with pytest.raises(ValueError, match=r"content without placeholder \['colour'\]"):
        MultimodalPrompt("Put {object} away.", assets={"object": asset()}, words={"colour": "red"})
    with pytest.raises(ValueError, match=r"placeholders \['object'\] are given both as assets and as words"):
        MultimodalPrompt("Put {object} away.", assets={"object": asset()}, words={"object": "the block"})
    MultimodalPrompt("No placeholder at all.")  # fine


def test_prompt_text_and_segments():
    prompt = sweep_prompt()
    assert prompt.placeholders == ["quantifier", "object", "bounds", "constraint"]
    assert prompt.text == "Sweep two {object} into {bounds} without exceeding {constraint}."
    assert prompt.segments() == [
        ("text", "Sweep "), ("text", "two"), ("text", " "), ("image", "object"), ("text", " into "),
        ("image", "bounds"), ("text", " without exceeding "), ("image", "constraint"), ("text", "."),
    ]
    assert MultimodalPrompt("{a} first", assets={"a": asset()}).segments() == [("image", "a"), ("text", " first")]


def test_prompt_asset_validation():
    with pytest.raises(ValueError, match="exactly one object, got 2"):
        asset("object", n=2)
    with pytest.raises(ValueError, match=r"asset kind must be one of \('object', 'scene'\), got 'video'"):
        PromptAsset("video", [info()], [(0.0, 0.0, 0.0)])
    with pytest.raises(ValueError, match="one pose per object"):
        PromptAsset("scene", [info(), info("block_1")], [(0.0, 0.0, 0.0)])
    assert len(asset("scene", n=3).objects) == 3


# --------------------------------------------------------------------------------------------- #
# rendered assets
# --------------------------------------------------------------------------------------------- #
@pytest.mark.parametrize("name", ["heart_1", "bowl_3"])
def test_object_asset_shows_the_object_alone_and_leaves_the_env_unchanged(env, name):
    base = env.unwrapped
    env.reset(seed=0)
    state = base.get_state().clone()
    a = render_object_asset(env, name)
    assert torch.equal(base.get_state(), state), "rendering an asset changed the simulation state"

    assert a.kind == "object" and [o.name for o in a.objects] == [name]
    cx, cy = base.workspace.center
    assert a.poses == [(float(cx), float(cy), 0.0)]
    own = ids_of(base, [name])
    assert a.segmentation_ids == {own[name]: name}
    assert set(a.images) == set(VIEWS)
    for view, img in a.images.items():
        assert img["rgb"].shape == (SIZE, SIZE, 3) and img["segmentation"].shape == (SIZE, SIZE)
        assert scene_ids_in(base, img["segmentation"]) == {own[name]}, view
        assert (img["segmentation"] == own[name]).sum() >= 5, view
        robot = {int(link.per_scene_id[0]) for link in base.agent.robot.links}
        assert not robot & {int(i) for i in np.unique(img["segmentation"])}, view
    # alone at the workspace centre: the top camera, zoomed onto it, looks straight down at it
    rows, cols = np.nonzero(a.images["top"]["segmentation"] == own[name])
    assert abs(rows.mean() - (SIZE - 1) / 2) < SIZE / 8 and abs(cols.mean() - (SIZE - 1) / 2) < SIZE / 8

    # everything is visible again afterwards
    top = base.render_views(("top",))["top"]["segmentation"]
    assert set(base.objects_in_mask(top)) == set(base.object_info)


def test_scene_asset_shows_the_placed_objects_only(env):
    base = env.unwrapped
    env.reset(seed=1)
    state = base.get_state().clone()
    p, q = (-0.20, -0.15, 0.3), (0.0, 0.15, 1.0)
    a = render_scene_asset(env, {"block_0": p, "ring_2": q})
    b = render_scene_asset(env, {"block_0": q, "ring_2": p})
    assert torch.equal(base.get_state(), state)

    own = ids_of(base, ["block_0", "ring_2"])
    assert a.kind == "scene" and [o.name for o in a.objects] == ["block_0", "ring_2"]
    assert a.poses == [p, q] and a.segmentation_ids == {own["block_0"]: "block_0", own["ring_2"]: "ring_2"}
    for view in VIEWS:
        assert scene_ids_in(base, a.images[view]["segmentation"]) == set(own.values()), view

    def centroid(asset_, name):
        rows, cols = np.nonzero(asset_.images["top"]["segmentation"] == own[name])
        return np.array([rows.mean(), cols.mean()])

    # the objects are where they were asked to be: swapping the poses swaps them in the image
    assert np.linalg.norm(centroid(a, "block_0") - centroid(b, "ring_2")) < 2
    assert np.linalg.norm(centroid(a, "ring_2") - centroid(b, "block_0")) < 2
    assert np.linalg.norm(centroid(a, "block_0") - centroid(a, "ring_2")) > 10


def test_asset_bad_input(env):
    with pytest.raises(ValueError, match=r"unknown objects \['pyramid_9'\]; the scene has "
                                         r"\['block_0', 'bowl_3', 'heart_1', 'ring_2'\]"):
        render_scene_asset(env, {"block_0": (0.0, 0.0, 0.0), "pyramid_9": (0.0, 0.1, 0.0)})
    with pytest.raises(ValueError, match="unknown objects"):
        render_object_asset(env, "pyramid_9")
    env.reset(seed=2)
    state = env.unwrapped.get_state().clone()
    with pytest.raises(ValueError, match="exactly one object, got 2"):
        render_asset(env, "object", {"block_0": (0.0, 0.0, 0.0), "ring_2": (0.0, 0.1, 0.0)})
    with pytest.raises(ValueError, match="asset kind must be one of"):
        render_asset(env, "video", {"block_0": (0.0, 0.0, 0.0)})
    assert torch.equal(env.unwrapped.get_state(), state)


def test_prompt_meta_is_json(env):
    env.reset(seed=0)
    prompt = MultimodalPrompt(
        "Put {object} into {container} {how}.", words={"how": "gently"},
        assets={"object": render_object_asset(env, "heart_1"),
                "container": render_scene_asset(env, {"bowl_3": (-0.1, 0.0, 0.5)})},
    )
    meta = json.loads(json.dumps(prompt.meta()))
    assert meta["template"] == prompt.template and meta["words"] == {"how": "gently"}
    assert meta["assets"]["object"]["kind"] == "object"
    assert meta["assets"]["object"]["objects"] == [
        {"name": "heart_1", "shape": "heart", "texture": "blue", "category": "pickable"}]
    assert meta["assets"]["container"]["poses"] == [[-0.1, 0.0, 0.5]]
    bowl_id = ids_of(env.unwrapped, ["bowl_3"])["bowl_3"]
    assert meta["assets"]["container"]["segmentation_ids"] == {str(bowl_id): "bowl_3"}
    assert "images" not in meta["assets"]["object"]  # no pixels in the meta


# --------------------------------------------------------------------------------------------- #
# legible at every resolution: zoomed object assets, scene assets at scene scale
# --------------------------------------------------------------------------------------------- #
#: Pixels of its object a zoomed object asset shows in every view, at every training resolution
#: (measured: at least 50 at 32 px, the three-sided rectangle's thin bars in the top view).
MIN_OBJECT_PIXELS = 40


@pytest.mark.parametrize("res", [32, 64, 128])
def test_every_tasks_prompt_assets_show_their_objects(res):
    import tasks  # noqa: F401  (registers the packs)
    from tasks import TASKS
    from tasks.oracle import make_task_env

    from cotd_maniskill.prompt import MIN_THIN_PIXELS

    for task_id in sorted(TASKS):
        env = make_task_env(task_id, camera_size=res)
        try:
            env.reset(seed=0)
            base = env.unwrapped
            assert base.prompt_assets == "zoomed"  # the default
            for key, a in base.prompt.assets.items():
                for view, img in a.images.items():
                    seg = img["segmentation"]
                    counts = {n: int((seg == i).sum()) for i, n in a.segmentation_ids.items()}
                    where = f"{task_id} {key} {view} at {res} px"
                    if a.kind == "object":
                        assert min(counts.values()) >= MIN_OBJECT_PIXELS, (where, counts)
                        rows, cols = np.nonzero(seg == next(iter(a.segmentation_ids)))
                        if view == "top":  # the thinnest side is still a few pixels wide
                            assert min(np.ptp(rows), np.ptp(cols)) + 1 >= MIN_THIN_PIXELS - 1, where
                    else:  # where things are is a scene asset's content: at scene scale, each one visible
                        assert min(counts.values()) >= 1, (where, counts)
        finally:
            env.close()


def test_scene_scale_style_keeps_the_older_framing(make_tabletop):
    objects = [ObjectSpec("small_block", "red"), ObjectSpec("constraint_line", "brown")]
    sizes = {}
    for style in ("zoomed", "scene-scale"):
        env = make_tabletop(objects=objects, camera_size=SIZE, prompt_assets=style)
        env.reset(seed=0)
        base = env.unwrapped
        fovs = {v: base.scene.sensors[v].camera.fovy for v in VIEWS}
        a = render_object_asset(env, "small_block_0")
        assert {v: base.scene.sensors[v].camera.fovy for v in VIEWS} == fovs  # the cameras are restored
        sizes[style] = int((a.images["top"]["segmentation"] == next(iter(a.segmentation_ids))).sum())
        line = render_object_asset(env, "constraint_line_1")
        sizes[style + " line"] = int((line.images["top"]["segmentation"] == next(iter(line.segmentation_ids))).sum())
    assert sizes["scene-scale"] < 10 < 10 * sizes["scene-scale"] < sizes["zoomed"]  # a 3 cm block: ~3 px wide
    assert sizes["scene-scale line"] <= 4 < 40 <= sizes["zoomed line"]  # the 6 mm line: (almost) nothing
    with pytest.raises(ValueError, match=r"prompt_assets must be one of \['zoomed', 'scene-scale'\]"):
        make_tabletop(objects=objects, camera_size=SIZE, prompt_assets="cropped")
