"""Object library, texture library and level partitions (cotd_maniskill.assets).

One ManiSkill env (built once for the module: env creation costs seconds) holds every shape of
every category and one block per texture, seen by a straight-down ``top`` camera. The fixture
drops the pickables (and a block into each container) from 1 cm, simulates 1 s, then renders
RGB + segmentation once; the tests read that result. Set ``COTD_ASSETS_TEST_PNG=/tmp/x.png`` to
save the rendered top view and look at it.
"""

from __future__ import annotations

import os

import numpy as np
import pytest

from cotd_maniskill.assets import partitions as P
from cotd_maniskill.assets import shapes as S
from cotd_maniskill.assets import textures as T

# --------------------------------------------------------------------------------------------- #
# pure-python checks
# --------------------------------------------------------------------------------------------- #


def test_library_sizes():
    assert len(T.COLORS) >= 9 and len(T.PATTERNS) >= 10
    assert T.TEXTURE_NAMES == sorted(T.TEXTURE_NAMES) == sorted([*T.COLORS, *T.PATTERNS])
    assert len(S.SHAPES) >= 14 and len(S.CONTAINERS) >= 4
    assert {"small_block", "three_sided_rectangle", "constraint_line"} <= set(S.SWEEP_ASSETS)
    assert S.all_shape_names() == sorted(S.ALL_SHAPES)
    for name, spec in S.ALL_SHAPES.items():
        assert spec.name == name and spec.category in S.CATEGORIES
        assert (spec.floor_height is not None) == (spec.category == "container")


@pytest.mark.parametrize("name", T.TEXTURE_NAMES)
def test_texture_image_deterministic(name):
    a, b = T.texture_image(name, 32), T.texture_image(name, 32)
    assert a.shape == (32, 32, 3) and a.dtype == np.uint8
    np.testing.assert_array_equal(a, b)
    n_colours = len(np.unique(T.texture_image(name).reshape(-1, 3), axis=0))
    assert (n_colours > 1) == (name in T.PATTERNS)


def test_unknown_names_raise_listing_valid_ones():
    with pytest.raises(ValueError, match="valid textures: .*checkerboard.*red"):
        T.check_texture("plaid_nope")
    for fn in (T.texture_image, T.render_material, T.is_pattern):
        with pytest.raises(ValueError, match="valid textures"):
            fn("plaid_nope")
    with pytest.raises(ValueError, match="valid shapes: .*bowl.*star"):
        S.check_shape("dodecahedron")
    with pytest.raises(ValueError, match="valid pickable shapes: .*star"):
        S.check_shape("bowl", "pickable")
    with pytest.raises(ValueError, match="valid shapes"):
        S.build_object(None, "dodecahedron", "red", "x")  # checked before the scene is touched
    with pytest.raises(ValueError, match="valid textures"):
        S.build_object(None, "block", "plaid_nope", "x")
    with pytest.raises(ValueError, match="valid levels: train, L1, L2, L3"):
        P.load_partition("L4")
    with pytest.raises(ValueError, match="valid roles"):
        P.load_partition("train").textures("thrown")


def test_pickable_footprints_fit_gripper():
    for name, spec in S.SHAPES.items():
        assert max(spec.footprint) <= 0.025 + 1e-6, name  # inside a 5 x 5 cm square
        assert 2 * spec.radius <= S.GRIPPER_MAX_OPENING - 0.005, name  # any yaw, 5 mm margin
        assert 0.025 <= spec.height <= 0.03, name
        pts = np.concatenate(spec.part_arrays())
        assert np.isclose(pts[:, 2].min(), -spec.height / 2) and np.isclose(pts[:, 2].max(), spec.height / 2)
    for name, spec in S.CONTAINERS.items():
        assert 0.05 <= min(spec.footprint) and max(spec.footprint) <= 0.115, name
        assert 0.0 <= spec.floor_height < spec.height + 1e-9, name
        assert min(spec.inner_half_extents) >= 0.025, name  # room for a pickable's centre


@pytest.mark.parametrize("name", S.all_shape_names())
def test_mesh_files_convex_parts_with_uvs(name):
    import trimesh

    spec = S.ALL_SHAPES[name]
    visual, collision = S.mesh_files(name)
    assert len(collision) == len(spec.parts)
    for path, part in zip(collision, spec.part_arrays()):
        m = trimesh.load(path, force="mesh", process=True)
        assert m.is_convex and m.is_watertight and m.volume > 0, path
        np.testing.assert_allclose(m.bounds, [part.min(0), part.max(0)], atol=1e-6)
    text = open(visual).read()
    n_v = sum(line.startswith("v ") for line in text.splitlines())
    n_vt = sum(line.startswith("vt ") for line in text.splitlines())
    n_vn = sum(line.startswith("vn ") for line in text.splitlines())
    assert n_v > 0 and n_vt == n_v and n_vn == n_v
    # top faces carry the planar xy projection the top camera sees
    vis = trimesh.load(visual, force="mesh", process=False)
    uv = np.asarray(vis.visual.uv)
    up = vis.face_normals[:, 2] > 0.9
    assert up.any()
    vid = vis.faces[up].ravel()
    np.testing.assert_allclose(uv[vid], vis.vertices[vid][:, :2] / T.TEXTURE_TILE_M + 0.5, atol=1e-5)


def _inside_convex_2d(pts, poly):
    """Points inside a convex polygon (any orientation)."""
    h = S._hull2d(poly)
    edges = np.roll(h, -1, axis=0) - h
    rel = pts[:, None, :] - h[None]
    cross = edges[None, :, 0] * rel[..., 1] - edges[None, :, 1] * rel[..., 0]
    return (cross >= -1e-12).all(1)


@pytest.mark.parametrize("name", ["cross", "flower", "heart", "ring", "L_block", "star",
                                  "letter_T", "letter_U", "letter_V", "frame", "three_sided_rectangle"])
def test_nonconvex_shapes_are_not_their_hull(name):
    spec = S.ALL_SHAPES[name]
    parts = [p[:, :2] for p in spec.part_arrays()]
    assert len(parts) > 1
    rng = np.random.default_rng(0)
    lo, hi = np.concatenate(parts).min(0), np.concatenate(parts).max(0)
    pts = rng.uniform(lo, hi, size=(20000, 2))
    in_hull = _inside_convex_2d(pts, np.concatenate(parts))
    in_parts = np.zeros(len(pts), bool)
    for p in parts:
        in_parts |= _inside_convex_2d(pts, p)
    assert not (in_parts & ~in_hull).any()
    limit = 0.975 if name == "heart" else 0.93  # the heart is convex but for its top notch
    assert in_parts.sum() < limit * in_hull.sum(), "collision would be the convex hull"


@pytest.mark.parametrize("name", list(S.SHAPES) + ["small_block"])
def test_grasps_grip_material_and_fingers_land_free(name):
    """Each listed top-down grasp has material between the open fingers and free landing spots."""
    spec = S.ALL_SHAPES[name]
    parts = [p[:, :2] for p in spec.part_arrays()]
    assert spec.grasps
    half_open = S.GRIPPER_MAX_OPENING / 2

    def solid(pts):
        inside = np.zeros(len(pts), bool)
        for p in parts:
            inside |= _inside_convex_2d(pts, p)
        return inside

    for x, y, a in spec.world_grasps(0.0, 0.0, 0.0):
        d, n = np.array([np.cos(a), np.sin(a)]), np.array([-np.sin(a), np.cos(a)])
        line = np.array([x, y]) + np.linspace(-half_open, half_open, 401)[:, None] * d
        assert solid(line).any(), f"{name}: nothing between the fingers at {(x, y, a)}"
        along, across = np.meshgrid(np.linspace(half_open, half_open + 0.01, 6),
                                    np.linspace(-0.01, 0.01, 9))
        for sign in (-1, 1):
            pad = np.array([x, y]) + (sign * along.reshape(-1, 1)) * d + across.reshape(-1, 1) * n
            assert not solid(pad).any(), f"{name}: a finger lands on the object at {(x, y, a)}"
    # world_grasps turns with the object
    g = spec.world_grasps(0.1, 0.2, np.pi / 2)[0]
    gx, gy, ga = spec.grasps[0]
    np.testing.assert_allclose(g[:2], [0.1 - gy, 0.2 + gx], atol=1e-9)


def test_mesh_cache_written_atomically(tmp_path, monkeypatch):
    monkeypatch.setenv("COTD_MANISKILL_CACHE", str(tmp_path))
    v1, c1 = S.mesh_files("star")
    v2, c2 = S.mesh_files("star")
    assert (v1, c1) == (v2, c2) and v1.startswith(str(tmp_path))
    folder = tmp_path / "meshes"
    assert [p.name for p in folder.iterdir()] == [f"star-{S._geometry_hash(S.SHAPES['star'])}"]


def test_partitions_schema_and_levels():
    train = P.load_partition("train")
    for level in P.LEVELS:
        p = P.load_partition(level)
        assert p.level == level and p.name and p.description
        assert set(p.dragged_shapes) <= set(S.SHAPES) and set(p.base_shapes) <= set(S.CONTAINERS)
        assert set(p.dragged_textures) | set(p.base_textures) <= set(T.TEXTURE_NAMES)
        # enough distinct textures for the largest layouts (PickInOrder 2x4 bases, sweep 2 kinds)
        assert len(p.base_textures) >= 8 and len(p.dragged_textures) >= 6
        # every shape and texture is seen in training (L2 recombines, it does not add names)
        assert set(p.dragged_shapes) | set(p.base_shapes) <= set(train.dragged_shapes) | set(train.base_shapes)
        assert set(p.dragged_textures) | set(p.base_textures) <= set(train.dragged_textures) | set(train.base_textures)
    for level in ("L1", "L3"):
        p = P.load_partition(level)
        assert p.role_shape_texture_triples() == train.role_shape_texture_triples()
    assert set(train.dragged_textures).isdisjoint(train.base_textures)
    assert set(train.dragged_textures) | set(train.base_textures) == set(T.TEXTURE_NAMES)


def test_L2_role_texture_pairs_never_in_train():
    train, l2 = P.load_partition("train"), P.load_partition("L2")
    assert l2.role_texture_pairs()
    assert l2.role_texture_pairs().isdisjoint(train.role_texture_pairs())
    assert l2.role_shape_texture_triples().isdisjoint(train.role_shape_texture_triples())


# --------------------------------------------------------------------------------------------- #
# one ManiSkill scene with everything in it
# --------------------------------------------------------------------------------------------- #
CAM_RES, CAM_Z, CAM_FOV = 768, 3.0, 0.47
SIM_STEPS = 100  # 1 s at ManiSkill's default 100 Hz sim
DROP = 0.01
_PATTERN_CYCLE = list(T.PATTERNS)


def _layout():
    """(actor name, shape, texture, x, y, yaw, container it is dropped into or None)."""
    items = []
    big = list(S.CONTAINERS) + list(S.SWEEP_ASSETS)
    for i, name in enumerate(big):
        tex = "blue" if name == "constraint_line" else _PATTERN_CYCLE[i % len(_PATTERN_CYCLE)]
        x, y = 0.05 + 0.25 * (i // 3), -0.55 + 0.25 * (i % 3)
        items.append((f"shape_{name}", name, tex, x, y, 0.0, None))
        if name in S.CONTAINERS:  # a block dropped into each container
            items.append((f"in_{name}", "block", "red", x, y, 0.3, name))
    for i, name in enumerate(S.SHAPES):
        tex = _PATTERN_CYCLE[(i + 3) % len(_PATTERN_CYCLE)]
        yaw = 0.37 * i
        items.append((f"shape_{name}", name, tex, 0.08 + 0.08 * (i // 4), 0.2 + 0.08 * (i % 4), yaw, None))
    for i, tex in enumerate(T.TEXTURE_NAMES):
        items.append((f"tex_{tex}", "block", tex, -0.6 + 0.075 * (i // 6), -0.32 + 0.075 * (i % 6), 0.0, None))
    return items


LAYOUT = _layout()


@pytest.fixture(scope="module")
def scene_result():
    import gymnasium as gym
    import sapien
    from transforms3d.euler import euler2quat

    from mani_skill.envs.sapien_env import BaseEnv
    from mani_skill.sensors.camera import CameraConfig
    from mani_skill.utils.registration import REGISTERED_ENVS, register_env

    env_id = "CotdAssetsTest-v0"
    if env_id not in REGISTERED_ENVS:

        @register_env(env_id, max_episode_steps=1)
        class _AssetsTestEnv(BaseEnv):  # test-only: no robot, one top camera, every asset
            SUPPORTED_REWARD_MODES = ("none",)

            def __init__(self, *args, **kwargs):
                super().__init__(*args, robot_uids="none", **kwargs)

            @property
            def _default_sensor_configs(self):
                down = sapien.Pose(p=[0, 0, CAM_Z], q=[0.7071068, 0, 0.7071068, 0])
                return [CameraConfig("top", down, CAM_RES, CAM_RES, CAM_FOV, 0.1, 5.0)]

            def _load_scene(self, options):
                g = self.scene.create_actor_builder()
                g.add_plane_collision(sapien.Pose(q=[0.7071068, 0, -0.7071068, 0]))
                g.add_box_visual(sapien.Pose(p=[0, 0, -0.01]), [1.5, 1.5, 0.01], material=[0.8, 0.8, 0.8])
                g.set_initial_pose(sapien.Pose())
                self.ground = g.build_static("ground")
                self.objs = {}
                for name, shape, tex, x, y, yaw, into in LAYOUT:
                    spec = S.ALL_SHAPES[shape]
                    z = spec.place_z(container=S.CONTAINERS[into] if into else None)
                    z += DROP if spec.default_body_type == "dynamic" else 0.0
                    pose = sapien.Pose(p=[x, y, z], q=euler2quat(0, 0, yaw))
                    self.objs[name] = S.build_object(self.scene, shape, tex, name, initial_pose=pose)

            def _initialize_episode(self, env_idx, options):
                pass

            def evaluate(self):
                return {}

            def _get_obs_agent(self):
                return {}

            def _get_obs_extra(self, info):
                return {}

            def get_state_dict(self):  # ManiSkill 3.0.1 assumes an agent here
                return self.scene.get_sim_state()

    env = gym.make(env_id, obs_mode="rgb+segmentation", render_mode=None)
    try:
        env.reset(seed=0)
        u = env.unwrapped
        start = {n: a.pose.raw_pose[0].numpy().copy() for n, a in u.objs.items()}
        for _ in range(SIM_STEPS):
            u.scene.step()
        obs = u.get_obs()
        top = obs["sensor_data"]["top"]
        res = dict(
            rgb=top["rgb"][0].numpy(),
            seg=top["segmentation"][0, ..., 0].numpy().astype(np.int64),
            K=obs["sensor_param"]["top"]["intrinsic_cv"][0].numpy(),
            E=obs["sensor_param"]["top"]["extrinsic_cv"][0].numpy(),
            start=start,
            end={n: a.pose.raw_pose[0].numpy().copy() for n, a in u.objs.items()},
            ids={n: int(a.per_scene_id[0]) for n, a in u.objs.items()},
            ground_id=int(u.ground.per_scene_id[0]),
            n_collision={}, mass={}, body={n: a.px_body_type for n, a in u.objs.items()},
        )
        for n, a in u.objs.items():
            comp = a._objs[0].find_component_by_type(sapien.physx.PhysxRigidBaseComponent)
            res["n_collision"][n] = len(comp.get_collision_shapes())
            res["mass"][n] = getattr(comp, "mass", None)
        if os.environ.get("COTD_ASSETS_TEST_PNG"):  # to look at what the tests saw
            import imageio.v3 as iio

            iio.imwrite(os.environ["COTD_ASSETS_TEST_PNG"], res["rgb"])
        yield res
    finally:
        env.close()


def _project(res, xyz):
    cam = res["E"] @ np.append(xyz, 1.0)
    uvw = res["K"] @ cam[:3]
    return uvw[:2] / uvw[2]  # (u = column, v = row)


def _erode(mask, k=1):
    m = mask.copy()
    for _ in range(k):
        m[1:] &= mask[:-1]
        m[:-1] &= mask[1:]
        m[:, 1:] &= mask[:, :-1]
        m[:, :-1] &= mask[:, 1:]
        mask = m.copy()
    return m


@pytest.mark.parametrize("shape", S.all_shape_names())
def test_every_shape_builds_and_renders(scene_result, shape):
    res, name = scene_result, f"shape_{shape}"
    spec = S.ALL_SHAPES[shape]
    assert res["body"][name] == spec.default_body_type
    assert res["n_collision"][name] == (len(spec.parts) if spec.collision else 0)
    mask = res["seg"] == res["ids"][name]
    assert mask.sum() >= 25, f"{shape} not visible from the top camera"
    rows, cols = np.nonzero(mask)
    centre_px = _project(res, res["end"][name][:3])
    m_per_px = 2 * CAM_Z * np.tan(CAM_FOV / 2) / CAM_RES
    dist_m = np.hypot(cols.mean() - centre_px[0], rows.mean() - centre_px[1]) * m_per_px
    assert dist_m < 0.045, f"{shape} drawn {dist_m:.3f} m away from its pose"
    pix = res["rgb"][mask].astype(float)
    assert pix.mean() > 30, f"{shape} renders black"
    ground = res["rgb"][res["seg"] == res["ground_id"]].astype(float).mean(0)
    assert np.abs(pix.mean(0) - ground).max() > 10, f"{shape} indistinguishable from the ground"


@pytest.mark.parametrize("texture", T.TEXTURE_NAMES)
def test_every_texture_renders(scene_result, texture):
    res = scene_result
    mask = _erode(res["seg"] == res["ids"][f"tex_{texture}"], 2)
    assert mask.sum() >= 150
    pix = res["rgb"][mask].astype(float)
    if texture in T.COLORS:
        mean = pix.mean(0) / 255.0
        nearest = min(T.COLORS, key=lambda c: np.linalg.norm(np.asarray(T.COLORS[c]) - mean))
        assert nearest == texture, f"{texture} renders as {mean.round(2)} (nearest: {nearest})"
        assert pix.std(0).max() < 20, f"plain {texture} is not uniform"
    else:
        q = (pix // 48).astype(int)
        _, counts = np.unique(q, axis=0, return_counts=True)
        big = counts[counts >= 0.08 * len(q)]
        assert len(big) >= 2, f"pattern {texture} renders as one colour"


@pytest.mark.parametrize("shape", list(S.SHAPES) + ["small_block"])
def test_dropped_shape_rests_upright(scene_result, shape):
    res, name = scene_result, f"shape_{shape}"
    spec = S.ALL_SHAPES[shape]
    p0, p1 = res["start"][name], res["end"][name]
    assert abs(p1[2] - spec.rest_z()) < 0.002, f"{shape} rests at z={p1[2]:.4f}, expected {spec.rest_z():.4f}"
    w, x, y, z = p1[3:]
    up_z = 1 - 2 * (x * x + y * y)  # z-component of the body's z axis
    assert up_z > 0.995, f"{shape} tipped over"
    assert np.hypot(*(p1[:2] - p0[:2])) < 0.005, f"{shape} slid on landing"
    if shape in S.SHAPES:
        assert 0.01 <= res["mass"][name] <= 0.1, f"{shape} mass {res['mass'][name]:.3f} kg"


@pytest.mark.parametrize("shape", list(S.CONTAINERS) + ["three_sided_rectangle", "constraint_line"])
def test_fixtures_are_kinematic_and_stay_put(scene_result, shape):
    name = f"shape_{shape}"
    assert scene_result["body"][name] == "kinematic"
    np.testing.assert_allclose(scene_result["end"][name], scene_result["start"][name], atol=1e-6)


@pytest.mark.parametrize("container", list(S.CONTAINERS))
def test_object_dropped_into_container_rests_on_its_floor(scene_result, container):
    spec, p0, p1 = S.SHAPES["block"], scene_result["start"][f"in_{container}"], scene_result["end"][f"in_{container}"]
    expect = spec.place_z(container=S.CONTAINERS[container])
    assert abs(p1[2] - expect) < 0.002, f"block in {container} at z={p1[2]:.4f}, expected {expect:.4f}"
    assert np.hypot(*(p1[:2] - p0[:2])) < 0.005


def test_render_material_cached_and_textured(scene_result):
    import sapien

    m = T.render_material("checkerboard")
    assert m is T.render_material("checkerboard")
    assert isinstance(m.base_color_texture, sapien.render.RenderTexture2D)
    assert isinstance(T.render_material("red").base_color_texture, sapien.render.RenderTexture2D)
