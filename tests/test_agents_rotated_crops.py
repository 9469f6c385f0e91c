"""The turn read by matching rotated crops (`agents.rotated_crops`, `low_level.turn="rotated-crops"`)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from agents.config import LowLevelConfig
from agents.low_level import LowLevelPolicy
from agents.rotated_crops import changed_centroid, crop_pixels, disc_mask, refined_bin, rotated_crops
from cotd_maniskill.top_view import pixel_to_table, table_to_pixel, top_metres_per_pixel, workspace_pixel_mask


@pytest.fixture(autouse=True, scope="module")
def _one_thread(one_torch_thread):
    """Every test here runs on one torch thread (see conftest)."""


def t_shape(local: np.ndarray, arm: float) -> np.ndarray:
    """Inside a T in its own frame (..., 2) metres: a bar across y at the front, a stem along -x."""
    x, y = local[..., 0], local[..., 1]
    bar = (x > 0.2 * arm) & (x < 0.6 * arm) & (np.abs(y) < arm)
    stem = (x > -arm) & (x <= 0.2 * arm) & (np.abs(y) < 0.2 * arm)
    return bar | stem


def draw(size: int, objects, arm: float, supersample: int = 4) -> torch.Tensor:
    """A (3, size, size) top view in [-1, 1]: a grey table and T shapes at (x, y, yaw) table poses,
    each pixel the mean of `supersample`^2 points inside it."""
    sub = (np.arange(supersample) + 0.5) / supersample - 0.5
    rows, cols = np.meshgrid(np.arange(size, dtype=np.float64), np.arange(size, dtype=np.float64), indexing="ij")
    rr = rows[..., None, None] + sub[:, None]
    cc = cols[..., None, None] + sub[None, :]
    xy = pixel_to_table(np.stack(np.broadcast_arrays(rr, cc), axis=-1), size)
    cover = np.zeros((size, size))
    for x, y, yaw in objects:
        d = xy - np.array([x, y])
        c, s = math.cos(-yaw), math.sin(-yaw)
        local = np.stack([c * d[..., 0] - s * d[..., 1], s * d[..., 0] + c * d[..., 1]], axis=-1)
        cover = np.maximum(cover, t_shape(local, arm).mean(axis=(-1, -2)))
    image = -0.2 + 1.1 * cover
    return torch.from_numpy(np.stack([image, 0.5 * image, -image])).float()


@pytest.mark.parametrize("turn_deg", [90, -60, 150, 0])
def test_the_observation_crop_turned_by_the_objects_turn_matches_the_subgoal_crop(turn_deg):
    size, arm = 128, 0.025
    yaw0, turn = math.radians(20), math.radians(turn_deg)
    pick, place = (-0.15, 0.12), (-0.02, -0.1)
    obs = draw(size, [(*pick, yaw0)], arm)[None]
    goal = draw(size, [(*place, yaw0 + turn)], arm)[None]
    side = crop_pixels(0.035, top_metres_per_pixel(size))
    angles = torch.arange(36) * (2 * math.pi / 36)
    rc = lambda p: table_to_pixel(torch.tensor([p], dtype=torch.float64), size).float()
    query = rotated_crops(obs, rc(pick), angles, side)[0]  # (K, 3, S, S)
    key = rotated_crops(goal, rc(place), angles[:1], side)[0, 0]
    ssd = (((query - key) * disc_mask(side)) ** 2).sum(dim=(1, 2, 3))
    best = angles[ssd.argmin()].item()
    assert abs(math.remainder(best - turn, 2 * math.pi)) < math.radians(5.1), (math.degrees(best), turn_deg)


def test_refined_bin_finds_a_smooth_peak_between_bins_and_across_the_wrap():
    k = 36
    bins = torch.arange(k, dtype=torch.float64)
    for peak in (3.3, 17.0, 35.6, 0.2):  # 35.6: its neighbour across the wrap is bin 0
        gap = torch.remainder(bins - peak + k / 2, k) - k / 2
        logits = -0.1 * gap[None] ** 2  # a parabola: its vertex exactly
        got = refined_bin(logits).item()
        assert abs(math.remainder(got - peak, k)) < 1e-6, (got, peak)
    flat = torch.zeros(1, k)
    assert refined_bin(flat).item() == 0.0  # no curvature: the argmax itself


def test_per_sample_angles_turn_each_crop_by_its_own():
    image = torch.randn(2, 3, 16, 16)
    centre = torch.tensor([[7.0, 8.0], [8.0, 7.0]])
    angles = torch.tensor([[0.3], [1.2]])
    both = rotated_crops(image, centre, angles, 5)
    for i in range(2):
        assert torch.allclose(both[i], rotated_crops(image[i:i + 1], centre[i:i + 1], angles[i], 5)[0])


def test_crop_side_is_odd_and_reaches_the_radius():
    assert crop_pixels(0.045, 0.0106) == 11
    assert crop_pixels(0.001, 0.01) == 3


def turned_ts(n: int, turns_deg, size: int = 32, seed: int = 0):
    """n (x_prev, x_cur, action) of a T moved across the workspace and turned by one of
    `turns_deg`, as uint8 (n, 2, 3, size, size) with both views the same."""
    rng = np.random.default_rng(seed)
    rows, cols = np.nonzero(workspace_pixel_mask(size))
    lo = pixel_to_table(np.array([rows.max() - 4.0, cols.max() - 4.0]), size)
    hi = pixel_to_table(np.array([rows.min() + 4.0, cols.min() + 4.0]), size)
    prev, cur, actions = [], [], []
    for _ in range(n):
        p0, p1 = rng.uniform(lo, hi), rng.uniform(lo, hi)
        yaw0 = rng.uniform(-math.pi, math.pi)
        yaw1 = yaw0 + math.radians(rng.choice(turns_deg))
        for out, pose in ((prev, (*p0, yaw0)), (cur, (*p1, yaw1))):
            image = ((draw(size, [pose], arm=0.06) + 1) * 127.5).round().clamp(0, 255).to(torch.uint8)
            out.append(torch.stack([image, image]))
        actions.append([*p0, math.remainder(yaw0, math.pi), *p1, math.remainder(yaw0, math.pi) + yaw1 - yaw0])
    return torch.stack(prev), torch.stack(cur), torch.tensor(actions, dtype=torch.float32)


def fitted(turn: str, prev, cur, action, steps: int, head: str = "gcbc") -> LowLevelPolicy:
    torch.manual_seed(0)
    cfg = LowLevelConfig.from_preset("cpu-tiny", head=head, encoder="top-view-maps", turn=turn, turn_crop_m=0.07, yaw_bins=12,
                                     flip_augment=False, reverse_augment=False, colour_augment=False)
    policy = LowLevelPolicy(cfg)
    policy.normalizer.fit(action)
    optimizer = torch.optim.AdamW(policy.parameters(), lr=3e-3)
    g = torch.Generator().manual_seed(1)
    ee = torch.zeros(len(action), dtype=torch.long)
    for _ in range(steps):
        idx = torch.randint(0, len(action), (16,), generator=g)
        loss, _ = policy(prev[idx], cur[idx], ee[idx], action[idx], generator=g)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    return policy.eval()


def turn_errors_deg(policy: LowLevelPolicy, prev, cur, action) -> np.ndarray:
    got = policy.act(prev, cur, torch.zeros(len(action), dtype=torch.long))
    err = (got[:, 5] - got[:, 2]) - (action[:, 5] - action[:, 2])
    return np.degrees(np.abs(np.remainder(err.numpy() + math.pi, 2 * math.pi) - math.pi))


@pytest.mark.slow  # about a minute; the crops' geometry is checked quickly above, the head's path in test_agents_top_view_maps
def test_rotated_crops_read_turns_never_demonstrated_where_bins_cannot():
    """Trained on a T moved without a turn (and by a few small ones), tested on turns of 90-180
    degrees: the bins never predict such a turn, the matched crops mostly do, in `gcbc` and in `dp`."""
    prev, cur, action = turned_ts(48, [0, 0, 10, -10])
    test_prev, test_cur, test_action = turned_ts(12, [90, -90, 180, 135], seed=1)
    errors = {turn: turn_errors_deg(fitted(turn, prev, cur, action, steps=120), test_prev, test_cur, test_action)
              for turn in ("bins", "rotated-crops")}
    assert np.mean(errors["bins"] < 20) <= 0.1, errors["bins"]
    assert np.mean(errors["rotated-crops"] < 20) >= 0.6, errors["rotated-crops"]
    dp = turn_errors_deg(fitted("rotated-crops", prev, cur, action, steps=120, head="dp"), test_prev, test_cur, test_action)
    # dp's yaw1 is its sampled yaw0 plus the same matched turn, read where its sampled pick and
    # place are (its maps learn more slowly beside the diffusion loss: 7 of 12 here)
    assert np.mean(dp < 20) >= 0.5, dp


def test_cpu_small_reads_rotated_crops_centred_on_the_change_and_older_checkpoints_load_as_before():
    cfg = LowLevelConfig.from_preset("cpu-small")
    assert (cfg.turn, cfg.turn_centre) == ("rotated-crops", "changed-centroid")
    saved = cfg.to_dict()
    for key in ("turn", "turn_crop_m", "turn_augment", "turn_centre"):  # a checkpoint saved before the fields existed
        saved.pop(key)
    older = LowLevelConfig.from_dict(saved)
    assert (older.turn, older.turn_centre) == ("bins", "pixel")
    with pytest.raises(ValueError, match=r"turn must be one of \('bins', 'rotated-crops'\)"):
        LowLevelConfig.from_preset("cpu-small", turn="transporter")


def test_changed_centroid_finds_the_footprint_centre_near_the_pixel():
    changed = torch.zeros(2, 16, 16, dtype=torch.bool)
    changed[0, 4:7, 8:11] = True  # a 3 x 3 footprint centred on (5, 9)
    changed[0, 13:16, 0:3] = True  # another change, out of reach
    rc = torch.tensor([[6.2, 8.1], [5.0, 5.0]])
    got = changed_centroid(changed, rc, radius=3)
    assert torch.allclose(got[0], torch.tensor([5.0, 9.0]))
    assert torch.equal(got[1], rc[1])  # nothing changed near it: the pixel itself


def test_crops_centred_on_the_change_read_the_same_turn_a_pixel_off():
    """With `turn_centre="changed-centroid"` the turn logits do not move when the pick and place
    pixels move by a fraction of the object (as the maps' argmax does); at the pixels they do.
    (A move shorter than the crop would merge both footprints into one centroid.)"""
    moves = [((-0.22, -0.2, 0.3), (0.02, 0.2, 1.9)), ((0.0, 0.22, -1.0), (-0.2, -0.18, 2.5))]
    as_uint8 = lambda pose: ((draw(32, [pose], arm=0.06) + 1) * 127.5).round().clamp(0, 255).to(torch.uint8)
    prev = torch.stack([torch.stack([as_uint8(a)] * 2) for a, _ in moves])
    cur = torch.stack([torch.stack([as_uint8(b)] * 2) for _, b in moves])
    pick_xy = torch.tensor([a[:2] for a, _ in moves]), torch.tensor([b[:2] for _, b in moves])
    logits = {}
    for centre in ("pixel", "changed-centroid"):
        torch.manual_seed(0)
        cfg = LowLevelConfig.from_preset("cpu-tiny", head="gcbc", encoder="top-view-maps", turn="rotated-crops",
                                         turn_centre=centre, turn_crop_m=0.1)  # the whole T within reach
        head = LowLevelPolicy(cfg).head.eval()
        with torch.no_grad():
            out = head.maps(prev, cur, torch.zeros(2, dtype=torch.long))
            pick_rc, place_rc = (head.maps.grid.to_pixel(xy) for xy in pick_xy)
            shift = torch.tensor([[0.7, -0.5]])
            logits[centre] = [head.turn_yaw.logits(out, p, q) for p, q in ((pick_rc, place_rc),
                                                                         (pick_rc + shift, place_rc - shift))]
    assert not torch.allclose(*logits["pixel"], atol=1e-4)
    assert torch.allclose(*logits["changed-centroid"], atol=1e-4)
    with pytest.raises(ValueError, match=r"turn_centre must be one of \('pixel', 'changed-centroid'\)"):
        LowLevelConfig.from_preset("cpu-small", turn_centre="middle")


def test_a_grown_changed_mask_shows_an_object_turned_in_place_whole():
    """A T turned in place by 15 degrees at 64 px keeps part of its core unchanged: the changed
    mask misses it; grown by a pixel (`turn_mask_grow_px=1`) it covers the whole object."""
    from agents.rotated_crops import grown
    from cotd_maniskill.residual import rgb_changed

    pose = (-0.1, 0.05, 0.3)
    obs = draw(64, [pose], arm=0.06)[None]
    goal = draw(64, [(pose[0], pose[1], pose[2] + math.radians(15))], arm=0.06)[None]
    obj = (obs[:, 0] > -0.1) | (goal[:, 0] > -0.1)  # any coverage of the T, before or after
    changed = rgb_changed(obs, goal, levels_per_unit=127.5)[:, None].float()
    share = lambda mask: float((mask[:, 0].bool() & obj).sum() / obj.sum())
    assert share(grown(changed, 0)) < 0.9
    assert share(grown(changed, 1)) == 1.0
    assert torch.equal(grown(changed, 0), changed)
    with pytest.raises(ValueError, match="turn_mask_grow_px"):
        LowLevelConfig.from_preset("cpu-small", turn_mask_grow_px=-1)



def tiny_top_views(*poses) -> torch.Tensor:
    """(B, 2, 3, 32, 32) uint8: both views of a T at each pose, at the tiny preset's 32 px."""
    as_uint8 = lambda p: ((draw(32, [p], arm=0.06) + 1) * 127.5).round().clamp(0, 255).to(torch.uint8)
    return torch.stack([torch.stack([as_uint8(p)] * 2) for p in poses])


def untrained_turn_head(**options):
    """The tiny preset's map `gcbc` head reading rotated crops centred on the change, seeded."""
    torch.manual_seed(0)
    cfg = LowLevelConfig.from_preset("cpu-tiny", head="gcbc", encoder="top-view-maps", turn="rotated-crops",
                                     turn_centre="changed-centroid", **options)
    return LowLevelPolicy(cfg).head.eval()

def test_an_object_turned_in_place_is_shown_whole_only_where_pick_and_place_meet():
    """A T turned in place by 15 degrees at 64 px keeps part of its core unchanged; the disc the
    change spans around its centroid holds the whole T and little else (`turn_in_place_m`). The
    option changes the crops of such a sample only: a move across the table reads as before."""
    from agents.rotated_crops import change_disc
    from cotd_maniskill.residual import rgb_changed

    pose = (-0.1, 0.05, 0.3)
    turned = (pose[0], pose[1], pose[2] + math.radians(15))
    moved = (0.15, -0.2, pose[2] + math.radians(15))
    obs = draw(64, [pose], arm=0.06)[None]
    goal = draw(64, [turned], arm=0.06)[None]
    obj = (obs[:, 0] > -0.1) | (goal[:, 0] > -0.1)
    changed = rgb_changed(obs, goal, levels_per_unit=127.5)
    centre = changed_centroid(changed, table_to_pixel(torch.tensor([pose[:2]]), 64), radius=10)
    disc = change_disc(changed, centre, radius=10)
    share = lambda mask: float((mask & obj).sum() / obj.sum())
    assert share(changed) < 0.9
    assert share(disc) == 1.0
    assert disc.sum() < 3 * obj.sum()  # the T and the table just around it, not the whole crop
    assert not change_disc(torch.zeros_like(changed), centre, radius=10).any()

    prev, cur = tiny_top_views(pose, pose), tiny_top_views(turned, moved)
    pick_xy = torch.tensor([pose[:2], pose[:2]])
    place_xy = torch.tensor([turned[:2], moved[:2]])
    logits = {}
    for in_place_m in (0.0, 0.01):
        head = untrained_turn_head(turn_in_place_m=in_place_m)
        with torch.no_grad():
            out = head.maps(prev, cur, torch.zeros(2, dtype=torch.long))
            logits[in_place_m] = head.turn_yaw.logits(out, head.maps.grid.to_pixel(pick_xy),
                                                      head.maps.grid.to_pixel(place_xy))
    assert not torch.allclose(logits[0.0][0], logits[0.01][0], atol=1e-4)  # in place: the whole T shown
    assert torch.equal(logits[0.0][1], logits[0.01][1])  # a move: as before
    with pytest.raises(ValueError, match="turn_in_place_m"):
        LowLevelConfig.from_preset("cpu-small", turn_in_place_m=-0.01)


def test_a_read_offset_turns_the_subgoal_crop_and_takes_the_offset_off_the_turn():
    """`turn_read_offset_deg` (acting only): the turn is read against the subgoal's crop turned
    by the offset, less the offset, so a candidate turn of 0 meets a resampled crop like every
    other; training is unchanged."""
    pose, turned = (-0.1, 0.05, 0.3), (-0.1, 0.05, 0.3 + math.radians(40))
    prev, cur = tiny_top_views(pose), tiny_top_views(turned)
    xy = torch.tensor([pose[:2]])
    reads = {}
    for offset in (0.0, 15.0):
        head = untrained_turn_head(turn_read_offset_deg=offset)
        with torch.no_grad():
            out = head.maps(prev, cur, torch.zeros(1, dtype=torch.long))
            rc = head.maps.grid.to_pixel(xy)
            reads[offset] = head.turn_yaw.read(out, rc, rc)
            offset_rad = torch.tensor([math.radians(offset)])
            by_hand = head.turn_yaw.bins.angle(refined_bin(head.turn_yaw.logits(out, rc, rc, offset_rad))) - offset_rad
    assert torch.allclose(reads[15.0], torch.remainder(by_hand + math.pi, 2 * math.pi) - math.pi, atol=1e-6)
    assert not torch.allclose(reads[0.0], reads[15.0])
    with pytest.raises(ValueError, match="turn_read_offset_deg"):
        LowLevelConfig.from_preset("cpu-small", turn_read_offset_deg=200)
