"""The dense top-view low-level heads (`agents.top_view_maps`, `agents.heads`) and the top
camera's pixel <-> table map (`cotd_maniskill.top_view`)."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch

from agents.config import DEFAULT_WORKSPACE, LowLevelConfig
from agents.heads import HEADS
from agents.low_level import LowLevelPolicy
from agents.rotated_crops import crop_pixels
from agents.top_view_maps import TopViewMaps, bilinear_target, refined_argmax
from cotd_maniskill.top_view import pixel_to_table, table_to_pixel, top_metres_per_pixel, workspace_pixel_mask
from cotd_maniskill.workspace import WORKSPACE

SIZES = (32, 64, 128)


@pytest.fixture(autouse=True, scope="module")
def _one_thread(one_torch_thread):
    """Every test here runs on one torch thread (see conftest)."""


# ------------------------------------------------------------------------------ the map
def test_default_workspace_is_the_worlds():
    assert DEFAULT_WORKSPACE == (WORKSPACE.x_min, WORKSPACE.x_max, WORKSPACE.y_min, WORKSPACE.y_max)


@pytest.mark.parametrize("size", SIZES)
def test_pixel_table_round_trip_and_orientation(size):
    rc = np.random.default_rng(0).uniform(0, size - 1, (50, 2))
    assert np.allclose(table_to_pixel(pixel_to_table(rc, size), size), rc)
    assert torch.allclose(table_to_pixel(pixel_to_table(torch.tensor(rc), size), size), torch.tensor(rc))
    centre = table_to_pixel(WORKSPACE.center, size)
    assert np.allclose(centre, [(size - 1) / 2, (size - 1) / 2])
    # image up = +x, image left = +y
    far, left = table_to_pixel(np.array([[0.1, 0.0], [-0.1, 0.3]]), size)
    assert far[0] < centre[0] and left[1] < centre[1]
    mask = workspace_pixel_mask(size)
    rows, cols = np.nonzero(mask)
    assert mask.sum() == (rows.max() - rows.min() + 1) * (cols.max() - cols.min() + 1)  # a rectangle
    assert 0.3 < mask.mean() < 0.7  # the workspace, not the whole table


@pytest.mark.parametrize("size", SIZES)
def test_known_table_points_land_on_their_pixels(size):
    """The camera's own projection (its intrinsics and pose in the simulator) puts table points
    where `table_to_pixel` says, within half a pixel."""
    import cotd_maniskill.tabletop_env  # noqa: F401  (registers the world)

    env = gym.make("CotdTabletop-v1", obs_mode="rgb", camera_size=size)
    try:
        env.reset(seed=0)
        params = env.unwrapped.scene.sensors["top"].get_params()
        extrinsic, intrinsic = params["extrinsic_cv"][0].double().numpy(), params["intrinsic_cv"][0].double().numpy()
    finally:
        env.close()
    xy = np.array([[WORKSPACE.x_min, WORKSPACE.y_min], [WORKSPACE.x_max, WORKSPACE.y_max], [-0.12, 0.07],
                   [0.05, -0.21]])
    points = np.concatenate([xy, np.zeros((len(xy), 1)), np.ones((len(xy), 1))], axis=1)
    uvw = intrinsic @ (extrinsic @ points.T)
    uv = (uvw[:2] / uvw[2]).T  # OpenCV: u = column, v = row, pixel (0, 0) spans [0, 1)
    projected_rc = uv[:, ::-1] - 0.5
    assert np.abs(projected_rc - table_to_pixel(xy, size)).max() < 0.5


def test_bilinear_target_and_refined_argmax_recover_sub_pixel_positions():
    rc = torch.tensor([[3.25, 7.5], [10.0, 2.9]])
    target = bilinear_target(rc, 16)
    assert torch.allclose(target.sum(1), torch.ones(2))
    rows, cols = torch.meshgrid(torch.arange(16.0), torch.arange(16.0), indexing="ij")
    mean = torch.stack([(target * rows.flatten()).sum(1), (target * cols.flatten()).sum(1)], dim=1)
    assert torch.allclose(mean, rc, atol=1e-5)
    # logits that are the log of the target: the refined argmax is the target's mean near its peak
    got = refined_argmax(target.clamp_min(1e-9).log().reshape(2, 16, 16))
    assert torch.allclose(got, rc, atol=1e-3)


# ------------------------------------------------------------------------------ the heads
def config(head: str, **overrides) -> LowLevelConfig:
    """`head` is a registered head, or "<head>+rotated-crops" (the head with `turn="rotated-crops"`),
    "<head>+reverse-check" (with `reverse_check`)."""
    head, *options = head.split("+")
    for option in options:
        overrides.update({"reverse_check": True} if option == "reverse-check" else {"turn": option})
    return LowLevelConfig.from_preset("cpu-tiny", head=head, encoder="top-view-maps", **overrides)


#: The heads and gcbc turn readers the workspace and save / load tests sweep.
HEAD_VARIANTS = ["gcbc", "gcbc+rotated-crops", "dp", "dp+rotated-crops"]


def moved_squares(n: int, size: int = 32, side: int = 3, seed: int = 0):
    """n (x_prev, x_cur, action): a square leaves one place of the top view's workspace and appears
    at another, turned by a quarter turn or not (drawn as a bar that turns); the action is its old
    and new centre mapped to the table, yaw0 0 and yaw1 the turn."""
    g = torch.Generator().manual_seed(seed)
    background = torch.randint(60, 120, (n, 2, 3, size, size), dtype=torch.uint8, generator=g)
    prev, cur = background.clone(), background.clone()
    rows, cols = np.nonzero(workspace_pixel_mask(size))
    r = torch.randint(int(rows.min()) + 1, int(rows.max()) - side, (n, 2), generator=g)
    c = torch.randint(int(cols.min()) + 1, int(cols.max()) - side, (n, 2), generator=g)
    turned = torch.randint(0, 2, (n,), generator=g).bool()
    colour = torch.tensor([230, 200, 30], dtype=torch.uint8)[:, None, None]
    for i in range(n):
        prev[i, :, :, r[i, 0]:r[i, 0] + side, c[i, 0]:c[i, 0] + side] = colour
        prev[i, :, 0, r[i, 0] + 1, c[i, 0]:c[i, 0] + side] = 20  # a bar along the columns
        cur[i, :, :, r[i, 1]:r[i, 1] + side, c[i, 1]:c[i, 1] + side] = colour
        if turned[i]:
            cur[i, :, 0, r[i, 1]:r[i, 1] + side, c[i, 1] + 1] = 20
        else:
            cur[i, :, 0, r[i, 1] + 1, c[i, 1]:c[i, 1] + side] = 20
    rc = torch.stack([r, c], dim=-1).double() + (side - 1) / 2
    xy = pixel_to_table(rc, size).float()
    yaw1 = torch.where(turned, math.pi / 2, 0.0)
    action = torch.stack([xy[:, 0, 0], xy[:, 0, 1], torch.zeros(n), xy[:, 1, 0], xy[:, 1, 1], yaw1], dim=1)
    return prev, cur, action


def fit(policy: LowLevelPolicy, prev, cur, action, steps: int, batch: int = 16, lr: float = 3e-3):
    optimizer = torch.optim.AdamW(policy.parameters(), lr=lr)
    g = torch.Generator().manual_seed(1)
    ee = torch.zeros(len(action), dtype=torch.long)
    for _ in range(steps):
        idx = torch.randint(0, len(action), (min(batch, len(action)),), generator=g)
        loss, _ = policy(prev[idx], cur[idx], ee[idx], action[idx], generator=g)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    return policy.eval()


def errors_cm(got: torch.Tensor, truth: torch.Tensor) -> tuple[float, float]:
    pick = 100 * (got[:, 0:2] - truth[:, 0:2]).norm(dim=1)
    place = 100 * (got[:, 3:5] - truth[:, 3:5]).norm(dim=1)
    return pick.max().item(), place.max().item()


def test_heads_registry_lists_both_and_refuses_others():
    assert HEADS.names() == ("gcbc", "dp")
    with pytest.raises(ValueError, match=r"LowLevelConfig\.head must be one of \('gcbc', 'dp'\)"):
        config("transporter")


@pytest.mark.parametrize("head", ["gcbc", "dp"])  # rotated crops learn in test_agents_rotated_crops
def test_head_overfits_a_few_samples_to_their_actions(head):
    torch.manual_seed(0)
    prev, cur, action = moved_squares(4)
    # the exact actions: no augmentation (a mirrored bar turned by +90 degrees looks turned by -90)
    policy = LowLevelPolicy(config(head, flip_augment=False, reverse_augment=False, colour_augment=False))
    policy.normalizer.fit(action)
    fit(policy, prev, cur, action, steps=150, batch=4)
    got = policy.act(prev, cur, torch.zeros(4, dtype=torch.long), generator=torch.Generator().manual_seed(0))
    pick, place = errors_cm(got, action)
    pixel_cm = 100 * 0.68 / 32  # 2.1 cm at 32 px
    assert pick < 0.5 * pixel_cm and place < 0.5 * pixel_cm, (pick, place)
    if head == "gcbc":  # yaw bins of 10 degrees: the turn within one bin
        turn = torch.remainder(got[:, 5] - got[:, 2] - (action[:, 5] - action[:, 2]) + math.pi, 2 * math.pi) - math.pi
        assert turn.abs().max() < math.radians(10)


@pytest.mark.parametrize("head", ["gcbc", "dp"])
def test_head_learns_where_to_pick_and_place_on_held_out_squares(head):
    torch.manual_seed(0)
    prev, cur, action = moved_squares(128)
    policy = LowLevelPolicy(config(head))
    policy.normalizer.fit(action)
    fit(policy, prev, cur, action, steps=80)
    test_prev, test_cur, truth = moved_squares(32, seed=2)
    got = policy.act(test_prev, test_cur, torch.zeros(32, dtype=torch.long), generator=torch.Generator().manual_seed(0))
    pick = 100 * (got[:, 0:2] - truth[:, 0:2]).norm(dim=1)
    place = 100 * (got[:, 3:5] - truth[:, 3:5]).norm(dim=1)
    assert pick.median() < 1.5 and place.median() < 1.5, (pick.median(), place.median())


@pytest.mark.parametrize("head", [*HEAD_VARIANTS, "gcbc+reverse-check", "dp+reverse-check"])
def test_actions_never_leave_the_workspace(head):
    """Untrained, on noise, on a subgoal identical to the observation: every pick and place is on
    the workspace, finite, and the same for the same input."""
    torch.manual_seed(0)
    policy = LowLevelPolicy(config(head))
    far = torch.tensor([[-5.0, -5.0, 0.0, 5.0, 5.0, 0.0], [5.0, 5.0, 3.0, -5.0, -5.0, -3.0]])
    policy.normalizer.fit(far)  # a data range far larger than the workspace
    policy.eval()
    g = torch.Generator().manual_seed(3)
    obs = torch.randint(0, 256, (8, 2, 3, 32, 32), dtype=torch.uint8, generator=g)
    goal = torch.randint(0, 256, (8, 2, 3, 32, 32), dtype=torch.uint8, generator=g)
    ee = torch.tensor([0, 1] * 4)
    for o, gl in ((obs, goal), (obs, obs)):
        action = policy.act(o, gl, ee, generator=torch.Generator().manual_seed(0))
        assert torch.isfinite(action).all()
        for dims in ((0, 1), (3, 4)):
            x, y = action[:, dims[0]], action[:, dims[1]]
            assert ((x >= WORKSPACE.x_min) & (x <= WORKSPACE.x_max) & (y >= WORKSPACE.y_min) & (y <= WORKSPACE.y_max)).all()
        again = policy.act(o, gl, ee, generator=torch.Generator().manual_seed(0))
        assert torch.equal(action, again)


@pytest.mark.parametrize("head", HEAD_VARIANTS)
def test_map_head_save_load_gives_identical_actions(tmp_path, head):
    torch.manual_seed(0)
    prev, cur, action = moved_squares(6)
    policy = LowLevelPolicy(config(head))
    policy.normalizer.fit(action)
    fit(policy, prev, cur, action, steps=3)
    policy.save_pretrained(tmp_path / head)
    loaded = LowLevelPolicy.from_pretrained(tmp_path / head).eval()
    ee = torch.zeros(6, dtype=torch.long)
    acts = [m.act(prev, cur, ee, generator=torch.Generator().manual_seed(0)) for m in (policy, loaded)]
    assert torch.equal(acts[0], acts[1])


def test_maps_at_a_coarser_size_read_the_view_averaged_down_and_crop_it_as_rendered():
    """`map_size` below `image_size`: the maps are those of the view averaged down (a 64 px view
    that is a 32 px one with each pixel doubled gives the 32 px head's maps, same weights), a
    map pixel names the same table point in the rendered view, and the turn's crops are cut at
    the rendered resolution."""
    torch.manual_seed(0)
    coarse = LowLevelPolicy(config("gcbc+rotated-crops")).eval()
    fine_cfg = config("gcbc+rotated-crops", image_size=64, map_size=32)
    fine = LowLevelPolicy(fine_cfg).eval()
    fine.head.maps.load_state_dict(coarse.head.maps.state_dict())
    g = torch.Generator().manual_seed(0)
    obs, goal = (torch.randint(0, 256, (3, 2, 3, 32, 32), dtype=torch.uint8, generator=g) for _ in range(2))
    doubled = lambda x: x.repeat_interleave(2, dim=-1).repeat_interleave(2, dim=-2)
    ee = torch.tensor([0, 1, 0])
    with torch.no_grad():
        want, got = coarse.head.maps(obs, goal, ee), fine.head.maps(doubled(obs), doubled(goal), ee)
    assert got.pick_logits.shape == (3, 32, 32) and got.obs_top.shape[-2:] == (64, 64)
    assert torch.allclose(got.pick_logits, want.pick_logits, atol=1e-5)
    assert torch.allclose(got.place_logits, want.place_logits, atol=1e-5)
    xy = torch.tensor([[-0.21, 0.13], [0.05, -0.27], [-0.1, 0.0]], dtype=torch.float64)
    assert torch.allclose(fine.head.maps.image_pixels(table_to_pixel(xy, 32)), table_to_pixel(xy, 64))
    assert fine.head.turn_yaw.side == crop_pixels(fine_cfg.turn_crop_m, top_metres_per_pixel(64))
    assert fine.head.turn_yaw.side > coarse.head.turn_yaw.side
    action = fine.act(doubled(obs), doubled(goal), ee, generator=torch.Generator().manual_seed(0))
    assert action.shape == (3, 6) and torch.isfinite(action).all()
    with pytest.raises(ValueError, match=r"map_size must divide image_size 64"):
        config("gcbc", image_size=64, map_size=24)


def test_images_of_another_resolution_or_view_count_are_refused_naming_both():
    policy = LowLevelPolicy(config("gcbc")).eval()
    policy.normalizer.fit(moved_squares(4)[2])
    for shape in ((1, 2, 3, 64, 64), (1, 1, 3, 32, 32)):
        images = torch.zeros(shape, dtype=torch.uint8)
        with pytest.raises(ValueError, match=r"trained on uint8 images \(B, 2, 3, 32, 32\).*got torch.uint8 \(1, "):
            policy.act(images, images, torch.zeros(1, dtype=torch.long))


def test_top_view_maps_need_the_top_view_in_the_data():
    from agents.config import CoTDiffusionConfig

    cfg = CoTDiffusionConfig.from_preset("cpu-tiny")
    assert cfg.for_data(32, ("top", "front")).low_level.top_view_index == 0
    with pytest.raises(ValueError, match=r"low_level\.top_view_index=1 must name the 'top' view"):
        cfg.with_overrides(**{"data.views": ["front", "side"]})


def test_random_flips_mirror_the_images_and_the_primitive_alike():
    """After a flip the demonstrated pick and place still sit on the square, and the turn is
    mirrored."""
    from agents.top_view_maps import TopViewGrid, random_flips

    prev, cur, action = moved_squares(64)
    action[:, 2] = 0.3  # a grasp yaw, so its mirror is seen
    grid = TopViewGrid(config("gcbc"))
    f_prev, f_cur, f_action = random_flips(prev, cur, action, grid, torch.Generator().manual_seed(0))
    flipped = ~torch.isclose(f_action, action).all(dim=1)
    assert 10 < flipped.sum() < 64
    colour = torch.tensor([230, 200, 30], dtype=torch.uint8)
    for images, dims in ((f_prev, slice(0, 2)), (f_cur, slice(3, 5))):
        rc = grid.to_pixel(f_action[:, dims]).round().long()
        at = images[torch.arange(64), 1, :, rc[:, 0], rc[:, 1]]  # (64, 3) top view at the position
        on_square = (at == colour).all(dim=1) | (at[:, 0] == 20)
        assert on_square.all()
    turn = lambda a: torch.remainder(a[:, 5] - a[:, 2] + math.pi, 2 * math.pi) - math.pi  # noqa: E731
    assert torch.allclose(turn(f_action).abs(), turn(action).abs(), atol=1e-5)


@pytest.mark.parametrize("head", ["gcbc+rotated-crops", "gcbc+rotated-crops+reverse-check"])
def test_test_flips_make_the_reading_mirror_equivariant(head):
    """With `test_flips` and `turn_test_flips` the maps and the turn are averaged over the scene's
    four mirror images, so a mirrored scene is read as the mirror of the scene's reading: pick and
    place mirrored about the workspace's axis, the turn reversed. Without, an untrained head is not. (`dp`
    reads the same maps, but samples its action from the scene's own features.)"""
    from agents.top_view_maps import TopViewGrid

    g = torch.Generator().manual_seed(5)
    obs = torch.randint(0, 256, (6, 2, 3, 32, 32), dtype=torch.uint8, generator=g)
    goal = torch.randint(0, 256, (6, 2, 3, 32, 32), dtype=torch.uint8, generator=g)
    ee = torch.zeros(6, dtype=torch.long)
    cy = float(TopViewGrid(config("gcbc")).workspace.center[1])
    pick_errors = {}
    for test_flips in (True, False):
        torch.manual_seed(0)
        policy = LowLevelPolicy(config(head, test_flips=test_flips, turn_test_flips=test_flips)).eval()
        policy.normalizer.fit(torch.tensor([[-0.3, -0.3, -3.0, -0.3, -0.3, -3.0], [0.3, 0.3, 3.0, 0.3, 0.3, 3.0]]))
        act = lambda o, gl: policy.act(o, gl, ee, generator=torch.Generator().manual_seed(0))  # noqa: E731
        action, mirror = act(obs, goal), act(obs.flip(-1), goal.flip(-1))  # columns flipped: y -> 2 cy - y
        expected = action.clone()
        expected[:, [1, 4]] = 2 * cy - action[:, [1, 4]]
        pick_errors[test_flips] = (mirror[:, [0, 1, 3, 4]] - expected[:, [0, 1, 3, 4]]).abs().max().item()
        if test_flips:
            turn = lambda a: torch.remainder(a[:, 5] - a[:, 2] + math.pi, 2 * math.pi) - math.pi  # noqa: E731
            assert torch.allclose(turn(mirror), -turn(action), atol=1e-3)
    assert pick_errors[True] < 1e-4 < pick_errors[False], pick_errors


def test_random_reversals_play_pick_and_place_backwards_and_keep_pushes():
    from agents.top_view_maps import random_reversals

    prev, cur, action = moved_squares(64)
    ee = torch.tensor([0, 1] * 32)
    r_prev, r_cur, r_action = random_reversals(prev, cur, action, ee, torch.Generator().manual_seed(0))
    reversed_ = torch.tensor([not torch.equal(r_prev[i], prev[i]) for i in range(64)])
    assert not reversed_[ee == 1].any() and 5 < reversed_[ee == 0].sum() < 32
    assert torch.equal(r_prev[reversed_], cur[reversed_]) and torch.equal(r_cur[reversed_], prev[reversed_])
    assert torch.equal(r_action[reversed_], action[reversed_][:, [3, 4, 5, 0, 1, 2]])
    assert torch.equal(r_action[~reversed_], action[~reversed_])


def squares_segmentation(prev, cur, side: int = 3):
    """The segmentation of `moved_squares`: id 7 on the square, 0 elsewhere."""
    colour = torch.tensor([230, 200, 30], dtype=torch.uint8)[:, None, None]
    def seg(images):
        on = (images == colour).all(dim=2) | ((images[:, :, 0] == 20) & (images[:, :, 1] == colour[1]))
        return torch.where(on, 7, 0)
    return seg(prev), seg(cur)


def test_random_object_colours_recolour_each_object_alike_in_both_images_and_nothing_else():
    from agents.top_view_maps import random_object_colours

    prev, cur, _ = moved_squares(32)
    seg_prev, seg_cur = squares_segmentation(prev, cur)
    ids = [[7]] * 32
    r_prev, r_cur = random_object_colours(prev, cur, seg_prev, seg_cur, ids, 0.5, torch.Generator().manual_seed(0))
    assert r_prev.dtype == torch.uint8 and r_prev.shape == prev.shape
    off = (seg_prev == 0)[:, :, None].expand_as(prev)
    assert torch.equal(r_prev[off], prev[off]) and torch.equal(r_cur[(seg_cur == 0)[:, :, None].expand_as(cur)],
                                                               cur[(seg_cur == 0)[:, :, None].expand_as(cur)])
    changed = torch.tensor([not torch.equal(r_prev[i], prev[i]) for i in range(32)])
    assert 8 < changed.sum() < 24  # about half the samples
    for i in torch.nonzero(changed).flatten().tolist():
        # one map from old to new colours for the object in both images: its two pixel kinds
        # (body, bar) keep their two colours, the same in observation and subgoal
        before = prev[i].permute(0, 2, 3, 1)[seg_prev[i] == 7]
        after_prev = r_prev[i].permute(0, 2, 3, 1)[seg_prev[i] == 7]
        after_cur = r_cur[i].permute(0, 2, 3, 1)[seg_cur[i] == 7]
        body = (before == torch.tensor([230, 200, 30], dtype=torch.uint8)).all(dim=1)
        assert len(torch.unique(after_prev[body], dim=0)) == 1 and len(torch.unique(after_prev[~body], dim=0)) == 1
        assert torch.equal(torch.unique(after_prev, dim=0), torch.unique(after_cur, dim=0))
    # a share of 0 changes nothing; a policy told to recolour without the segmentation refuses
    same = random_object_colours(prev, cur, seg_prev, seg_cur, ids, 0.0, torch.Generator().manual_seed(0))
    assert torch.equal(same[0], prev) and torch.equal(same[1], cur)
    policy = LowLevelPolicy(config("gcbc", object_colour_augment=0.5))
    with pytest.raises(ValueError, match="object_colour_augment, stack_augment and turn_in_place_augment need the"):
        policy(prev[:2], cur[:2], torch.zeros(2, dtype=torch.long), torch.zeros(2, 6))
    with pytest.raises(ValueError, match="object_colour_augment"):
        config("gcbc", object_colour_augment=1.5)


def test_random_stacks_lay_a_copy_of_another_object_under_the_place():
    from agents.top_view_maps import random_stacks

    prev, cur, action = moved_squares(8)
    seg_prev, seg_cur = squares_segmentation(prev, cur)
    base = torch.tensor([40, 90, 200], dtype=torch.uint8)[:, None, None]  # a 5 x 5 object in a corner
    for images, seg in ((prev, seg_prev), (cur, seg_cur)):
        images[:, :, :, 5:10, 5:10] = base
        seg[:, :, 5:10, 5:10] = 9
    ee = torch.tensor([0] * 6 + [1] * 2)
    s_prev, s_cur = random_stacks(prev, cur, seg_prev, seg_cur, [[7, 9]] * 8, ee, 1.0, 1, torch.Generator().manual_seed(0))
    assert torch.equal(s_prev[:, 0], prev[:, 0]) and torch.equal(s_cur[:, 0], cur[:, 0])  # the top view only
    assert torch.equal(s_prev[6:], prev[6:]) and torch.equal(s_cur[6:], cur[6:])  # pushes are left alone
    is_base = lambda im: (im == base).all(dim=0)  # noqa: E731
    stacked = [i for i in range(6) if not torch.equal(s_prev[i], prev[i])]
    assert len(stacked) >= 3  # (a copy that would cover the object's start is not laid)
    for i in stacked:
        landed = torch.nonzero(seg_cur[i, 1] == 7).float().mean(dim=0)
        copy_prev = torch.nonzero(is_base(s_prev[i, 1]) & (seg_prev[i, 1] != 9)).float()
        assert len(copy_prev) == 25 and (copy_prev.mean(dim=0) - landed).norm() <= 0.75  # centred where it lands
        # in the subgoal the moved object lies on top: its pixels unchanged, the copy around it
        assert torch.equal(s_cur[i, 1][:, seg_cur[i, 1] == 7], cur[i, 1][:, seg_cur[i, 1] == 7])
        assert (is_base(s_cur[i, 1]) & (seg_cur[i, 1] != 9)).sum() == 25 - 9
        assert torch.equal(s_prev[i, 1][:, seg_prev[i, 1] == 7], prev[i, 1][:, seg_prev[i, 1] == 7])


def test_random_turns_in_place_turn_the_moved_object_about_the_pick():
    from agents.top_view_maps import TopViewGrid, random_turns_in_place

    prev, cur, action = moved_squares(8)
    seg_prev, seg_cur = squares_segmentation(prev, cur)
    ee = torch.tensor([0] * 6 + [1] * 2)
    cfg = config("gcbc")
    grid = TopViewGrid(cfg)
    t_prev, t_cur, t_action = random_turns_in_place(prev, cur, seg_prev, seg_cur, [[7]] * 8, action, ee, 1.0, grid, 1,
                                                    generator=torch.Generator().manual_seed(0))
    assert torch.equal(t_prev, prev) and torch.equal(t_cur[:, 0], cur[:, 0])
    assert torch.equal(t_cur[6:], cur[6:]) and torch.equal(t_action[6:], action[6:])
    assert torch.allclose(t_action[:6, 0:2], t_action[:6, 3:5])  # placed where picked
    assert (t_action[:6, 0:2] - action[:6, 0:2]).norm(dim=1).max() < grid.metres_per_pixel()  # at the pick's pixel
    turns = torch.remainder(t_action[:6, 5] - t_action[:6, 2] + math.pi, 2 * math.pi) - math.pi
    assert turns.abs().min() > 0 and len(torch.unique(turns)) == 6
    side = crop_pixels(0.06, grid.metres_per_pixel())
    for i in range(6):
        r, c = (int(v) for v in grid.to_pixel(action[i:i + 1, 0:2])[0].round())
        window = torch.zeros(32, 32, dtype=torch.bool)
        window[r - side // 2:r + side // 2 + 1, c - side // 2:c + side // 2 + 1] = True
        # outside the window around the pick the subgoal is the observation with the object gone
        gone = torch.where(seg_prev[i, 1] == 7, cur[i, 1], prev[i, 1])
        assert torch.equal(t_cur[i, 1][:, ~window], gone[:, ~window])
        # inside it the object reappears, about as large, around the pick
        on = torch.nonzero((t_cur[i, 1] != gone).any(dim=0)).float()
        assert 5 <= len(on) <= 14 and (on.mean(dim=0) - torch.tensor([r, c]).float()).norm() <= 1.5


def test_reverse_check_swaps_a_pick_and_place_the_backward_reading_disagrees_with():
    from agents.top_view_maps import MapOutput

    class ReadMaps(TopViewMaps):
        """Maps whose readings are given: the forward one picks b (a close second: a), the
        backward one (subgoal to observation) picks b, where the object is in the subgoal."""

        def forward(self, obs_rgb, goal_rgb, end_effector, pick_rc=None):
            logits = torch.full((2, 32, 32), -5.0)
            if obs_rgb is OBS:
                logits[:, 10, 20], logits[:, 10, 8] = 2.0, 1.5
            else:
                logits[:, 10, 20] = 3.0
            pick = refined_argmax(logits)
            return MapOutput(None, logits, pick, logits, None, None)

    OBS, GOAL = torch.zeros(2, 2, 3, 32, 32, dtype=torch.uint8), torch.ones(2, 2, 3, 32, 32, dtype=torch.uint8)
    maps = ReadMaps(config("gcbc"))
    ee = torch.tensor([0, 1])
    out = maps(OBS, GOAL, ee)
    place = torch.tensor([[10.0, 8.0], [10.0, 8.0]])
    pick_rc, place_rc = maps.reverse_checked(OBS, GOAL, ee, out, place)
    # the pick-and-place is swapped to (a, b); the push is kept as read
    assert torch.allclose(pick_rc[0], torch.tensor([10.0, 8.0]), atol=0.1) and torch.allclose(place_rc[0], out.pick_rc[0])
    assert torch.equal(pick_rc[1], out.pick_rc[1]) and torch.equal(place_rc[1], place[1])


def test_cpu_small_recolours_objects_checks_reversals_reads_mirrors_and_older_checkpoints_load_as_before():
    cfg = LowLevelConfig.from_preset("cpu-small")
    options = (cfg.object_colour_augment, cfg.reverse_check, cfg.test_flips, cfg.turn_test_flips)
    assert options == (0.5, True, True, True)
    saved = cfg.to_dict()
    for key in ("object_colour_augment", "stack_augment", "turn_in_place_augment", "reverse_check", "test_flips",
                "turn_test_flips"):
        saved.pop(key)  # a checkpoint saved before the fields existed
    older = LowLevelConfig.from_dict(saved)
    assert (older.object_colour_augment, older.stack_augment, older.turn_in_place_augment,
            older.reverse_check, older.test_flips, older.turn_test_flips) == (0.0, 0.0, 0.0, False, False, False)


def test_random_colours_recolour_observation_and_subgoal_alike():
    from agents.top_view_maps import random_colours

    prev, cur, _ = moved_squares(16)
    r_prev, r_cur = random_colours(prev, cur, torch.Generator().manual_seed(0))
    assert r_prev.dtype == torch.uint8 and r_prev.shape == prev.shape
    assert not torch.equal(r_prev, prev)
    # the same recolouring on both: pixels that were equal stay equal, the changed ones change
    assert torch.equal(r_prev == r_cur, (prev == cur) | (r_prev == r_cur))
    assert ((prev != cur).any(dim=2) == (r_prev != r_cur).any(dim=2)).float().mean() > 0.99


def test_a_failed_pick_is_not_proposed_again_and_only_its_own_sample_moves():
    torch.manual_seed(0)
    maps = TopViewMaps(config("gcbc")).eval()
    obs, goal = torch.randint(0, 255, (2, 2, 2, 3, 32, 32), dtype=torch.uint8)
    ee = torch.tensor([0, 0])
    with torch.no_grad():
        first = maps(obs, goal, ee)
        failed = maps.grid.to_table(first.pick_rc)[:, None].clone()
        failed[1] = float("nan")  # the second sample has no failed pick
        retry = maps(obs, goal, ee, failed_picks=failed)
    radius_px = maps.cfg.failed_pick_radius_m / maps.grid.metres_per_pixel()
    assert radius_px > 1
    assert (retry.pick_rc[0] - first.pick_rc[0]).norm() > radius_px
    assert torch.equal(retry.pick_rc[1], first.pick_rc[1])
    assert maps.grid.mask[retry.pick_rc[0].round().long()[0], retry.pick_rc[0].round().long()[1]]
    off = maps.without_failed_picks(first.pick_logits, None)
    assert torch.equal(off, first.pick_logits)
    # a radius that would mask the whole workspace masks nothing
    wide = TopViewMaps(config("gcbc", failed_pick_radius_m=5.0))
    assert torch.equal(wide.without_failed_picks(first.pick_logits, failed), first.pick_logits)


def test_failed_picks_gather_while_the_scene_stays_and_clear_when_it_changes():
    from agents.low_level import FailedPicks

    scene = torch.full((2, 3, 16, 16), 100, dtype=torch.uint8)
    moved = scene.clone()
    moved[1, :, 4:8, 4:8] = 200
    failed = FailedPicks(top_view_index=1)
    failed.observe(scene)
    assert failed.tensor() is None
    failed.acted(scene, torch.tensor([0.1, 0.2, 0.0, 0.3, 0.4, 0.0]))
    failed.observe(scene)  # nothing changed: the pick failed
    failed.acted(scene, torch.tensor([0.0, -0.1, 0.0, 0.3, 0.4, 0.0]))
    failed.observe(scene)
    assert torch.allclose(failed.tensor(), torch.tensor([[[0.1, 0.2], [0.0, -0.1]]]))
    failed.acted(scene, torch.tensor([0.05, 0.05, 0.0, 0.3, 0.4, 0.0]))
    failed.observe(moved)  # the last primitive moved something
    assert failed.tensor() is None
    failed.reset()
    assert failed.tensor() is None and failed.picks == []


@pytest.mark.parametrize("head", ["gcbc", "dp"])
def test_heads_act_away_from_a_failed_pick(head):
    torch.manual_seed(0)
    policy = LowLevelPolicy(config(head)).eval()
    prev, cur, action = moved_squares(2)
    policy.normalizer.fit(action)
    ee = torch.zeros(2, dtype=torch.long)
    first = policy.act(prev, cur, ee, generator=torch.Generator().manual_seed(0))
    retry = policy.act(prev, cur, ee, generator=torch.Generator().manual_seed(0), failed_picks=first[:, None, :2])
    assert ((retry[:, :2] - first[:, :2]).norm(dim=1) > 0.5 * policy.cfg.failed_pick_radius_m).all()


def test_dp_can_train_on_the_demonstrated_pixels_as_its_condition():
    """`dp_condition_noise_px`: the training condition is the demonstrated pick and place (plus
    noise of that many pixels) instead of the maps' own argmax."""
    torch.manual_seed(0)
    prev, cur, action = moved_squares(4)
    ee = torch.zeros(4, dtype=torch.long)
    seen = {}
    for sigma in (None, 0.0):
        policy = LowLevelPolicy(config("dp", dp_condition_noise_px=sigma, flip_augment=False, reverse_augment=False,
                                       colour_augment=False))
        policy.normalizer.fit(action)
        head = policy.head
        condition = head._condition
        head._condition = lambda pick_rc, place_rc, *a: seen.setdefault(sigma, (pick_rc, place_rc)) and condition(
            pick_rc, place_rc, *a)
        loss, _ = policy(prev, cur, ee, action, generator=torch.Generator().manual_seed(0))
        assert torch.isfinite(loss)
    grid = policy.head.maps.grid
    demonstrated = grid.to_pixel(action[:, 0:2]), grid.to_pixel(action[:, 3:5])
    assert all(torch.allclose(got, want) for got, want in zip(seen[0.0], demonstrated))
    assert not torch.allclose(seen[None][0], demonstrated[0])  # the untrained maps' argmax is elsewhere
    with pytest.raises(ValueError, match="dp_condition_noise_px"):
        LowLevelConfig.from_preset("cpu-small", dp_condition_noise_px=-1.0)
    assert LowLevelConfig.from_preset("cpu-small").dp_condition_noise_px == 0.5
    saved = LowLevelConfig.from_preset("cpu-small").to_dict()
    saved.pop("dp_condition_noise_px")  # a checkpoint saved before the field existed
    assert LowLevelConfig.from_dict(saved).dp_condition_noise_px is None
