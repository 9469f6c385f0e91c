"""The subgoal drafted from the grounding maps (`agents.drafts`): what it moves and where, the
planner that reads it, and the closed loop that takes it as the subgoal."""

from __future__ import annotations

import pytest
import torch

from agents.config import CoTDiffusionConfig
from agents.drafts import DRAFT_CHANNELS, draft_channels, draft_subgoal, draft_top_view
from agents.grounding import grounding_targets
from agents.planner import VisualPlanner, spatial_channels
from cotd_maniskill.dataset import KeyframeDataset, collate

TABLE = (90, 90, 90)


@pytest.fixture(autouse=True, scope="module")
def _one_thread(one_torch_thread):
    """Every test here runs on one torch thread (see conftest)."""


@pytest.fixture(scope="module")
def dataset(reasoning_demos) -> KeyframeDataset:
    return KeyframeDataset(reasoning_demos)


def scene():
    """A 32 px top view: table grey, object 5 a red 3 x 3 square at rows / cols 4-6, object 7 a
    blue one at rows 20-22, cols 4-6."""
    top = torch.tensor(TABLE, dtype=torch.uint8)[:, None, None].repeat(1, 32, 32)
    seg = torch.zeros(32, 32, dtype=torch.long)
    top[:, 4:7, 4:7] = torch.tensor((200, 30, 30), dtype=torch.uint8)[:, None, None]
    seg[4:7, 4:7] = 5
    top[:, 20:23, 4:7] = torch.tensor((30, 30, 200), dtype=torch.uint8)[:, None, None]
    seg[20:23, 4:7] = 7
    return top, seg


def maps_at(source_px, destination_px):
    maps = torch.zeros(2, 32, 32)
    maps[0][source_px] = 1.0
    r, c = destination_px  # a footprint of mass around the landing point, as a trained map spreads it
    maps[1, r - 1:r + 2, c - 1:c + 2] = 0.5
    maps[1, r, c] = 1.0
    return maps


def test_the_draft_moves_the_object_under_the_source_peak_to_the_destination():
    top, seg = scene()
    draft = draft_top_view(top, seg, maps_at((5, 6), (15, 25)), object_ids=[5, 7])
    red = torch.tensor((200, 30, 30), dtype=torch.uint8)
    # pasted with its centre on the landing point, filled with the table where it stood
    assert (draft[:, 14:17, 24:27] == red[:, None, None]).all()
    assert (draft[:, 4:7, 4:7] == torch.tensor(TABLE, dtype=torch.uint8)[:, None, None]).all()
    # nothing else changed: the other object and the rest of the table
    changed = (draft != top).any(0)
    assert changed.sum() == 18 and not changed[20:23, 4:7].any()


def test_no_draft_where_the_source_peak_is_on_no_object():
    top, seg = scene()
    assert draft_top_view(top, seg, maps_at((12, 12), (15, 25)), object_ids=[5, 7]) is None
    assert draft_top_view(top, seg, maps_at((5, 5), (15, 25)), object_ids=[7]) is None  # 5 is not an object
    rgb = torch.stack([top, top])[None]  # (1, V=2, 3, H, W): a sample without a draft is a copy
    out = draft_subgoal(rgb, torch.stack([seg, seg])[None], maps_at((12, 12), (15, 25))[None], [[5, 7]], 1)
    assert torch.equal(out, rgb)
    with pytest.raises(ValueError, match="maps must be"):
        draft_subgoal(rgb, torch.stack([seg, seg])[None], torch.zeros(1, 2, 16, 16), [[5, 7]], 1)


def test_only_the_top_view_is_drafted_and_the_planner_reads_its_change():
    top, seg = scene()
    front = torch.full_like(top, 17)
    rgb = torch.stack([front, top])[None]
    draft = draft_subgoal(rgb, torch.stack([seg, seg])[None], maps_at((5, 6), (15, 25))[None], [[5, 7]], 1)
    assert torch.equal(draft[0, 0], front) and not torch.equal(draft[0, 1], top)
    change = draft_channels(rgb, draft, 1)
    assert change.shape == (1, DRAFT_CHANNELS, 32, 32)
    # (draft - x) / 2 in the model's range [-1, 1]: the residual target's units
    expected = (draft[:, 1].float() / 127.5 - 1 - (rgb[:, 1].float() / 127.5 - 1)) / 2
    assert torch.allclose(change, expected, atol=1e-6) and change.abs().max() <= 1


def test_given_the_true_maps_the_draft_is_nearer_the_next_keyframe_than_the_copy(dataset):
    """On demonstrations: maps on what moved (source) and where it landed give a top view much
    nearer x_i than x_{i-1} is."""
    batch = collate([dataset[i] for i in range(len(dataset))])
    v = dataset.views.index("top")
    source, destination, valid = grounding_targets(batch["seg_prev"][:, v], batch["seg_cur"][:, v],
                                                   list(batch["objects"]), 4)
    maps = torch.stack([source.float(), destination.float()], 1)
    ids = [list(o) for o in batch["objects"]]
    draft = draft_subgoal(batch["x_prev"], batch["seg_prev"], maps, ids, v)
    target = batch["x_cur"][valid][:, v].float()
    draft_error = (draft[valid][:, v].float() - target).pow(2).mean()
    copy_error = (batch["x_prev"][valid][:, v].float() - target).pow(2).mean()
    assert valid.sum() >= 3 and draft_error < 0.6 * copy_error


def tiny(dataset, **overrides) -> CoTDiffusionConfig:
    return CoTDiffusionConfig.from_preset("cpu-tiny", **overrides).for_data(dataset.files[0].obs_res, dataset.views)


def test_a_planner_with_the_draft_trains_and_samples_and_the_loop_can_act_on_the_draft_alone(dataset):
    from agents.policy import CoTDiffusionPolicy

    torch.manual_seed(0)
    cfg = tiny(dataset, **{"planner.grounded_draft": True})
    assert spatial_channels(cfg.planner) == 2 + DRAFT_CHANNELS
    assert VisualPlanner(cfg.planner).unet.conv_in.in_channels == 2 * 3 * len(dataset.views) + 5
    policy = CoTDiffusionPolicy(cfg)
    batch = collate([dataset[i] for i in range(4)])
    loss, info = policy(batch, "planner")
    assert torch.isfinite(loss) and "loss_forward" in info and "loss_backward" in info
    sample = collate([dataset[0]])
    spatial, _ = policy.grounding_maps(sample["x0"], sample["x_prev"], sample["step"] - 1, sample["prompt"])
    cond = policy.frozen_condition(sample["x0"], sample["seg0"], sample["x_prev"], sample["seg_prev"],
                                   sample["end_effector"], sample["prompt"])
    with pytest.raises(ValueError, match="the grounding maps and the draft"):
        policy.subgoal(sample["x_prev"], *cond, steps=1, spatial=spatial)
    ids = [list(sample["objects"][0])]
    subgoal = policy.subgoal(sample["x_prev"], *cond, steps=1,
                             spatial=policy.with_draft(spatial, sample["x_prev"], sample["seg_prev"], ids))
    assert subgoal.shape == sample["x_prev"].shape

    # the ablation: the draft itself is what the low-level head is given
    draft_only = CoTDiffusionPolicy(tiny(dataset, **{"inference.subgoal_from": "draft"}))
    draft_only.alignment.load_state_dict(policy.alignment.state_dict())
    draft_only.low_level.normalizer.fit(dataset.actions())
    with torch.no_grad():
        draft_only.alignment.grounding.done_out[-1].bias[0] = -50.0  # never done
    s = dataset[0]
    obs = {"rgb": s["x_prev"], "segmentation": s["seg_prev"], "end_effector": int(s["end_effector"]),
           "objects": s["objects"]}
    draft_only.planner.predict = None  # the planner is never sampled
    draft_only.reset(s["prompt"], {**obs, "rgb": s["x0"], "segmentation": s["seg0"]})
    assert draft_only.act(obs).shape == (6,)
    maps, _ = draft_only.grounding_maps(s["x0"][None], s["x_prev"][None], torch.tensor([0]), [s["prompt"]])
    expected = draft_subgoal(s["x_prev"][None], s["seg_prev"][None], maps, [list(s["objects"])],
                             draft_only.cfg.grounding.top_view_index)
    assert torch.equal(draft_only.last_subgoal, expected[0])


def test_drafts_from_the_demonstration_lie_on_what_moved(dataset):
    from agents.policy import CoTDiffusionPolicy

    policy = CoTDiffusionPolicy(tiny(dataset, **{"planner.grounded_draft": True,
                                                 "planner.draft_from_demonstration": True}))
    batch = collate([dataset[i] for i in range(4)])
    v = policy.cfg.grounding.top_view_index
    source, destination, valid = grounding_targets(batch["seg_prev"][:, v], batch["seg_cur"][:, v],
                                                   list(batch["objects"]), policy.cfg.grounding.min_changed_pixels)
    module = torch.rand(4, 2, *source.shape[1:])
    shown = policy.demonstrated_maps(batch, module)
    assert valid.any() and torch.equal(shown[valid][:, 0].bool(), source[valid])
    assert torch.equal(shown[valid][:, 1].bool(), destination[valid]) and torch.equal(shown[~valid], module[~valid])
    loss, _ = policy(batch, "planner")
    assert torch.isfinite(loss)


def test_the_draft_options_need_what_they_read(dataset):
    with pytest.raises(ValueError, match="grounded_draft.*needs grounding_maps=true"):
        tiny(dataset, **{"planner.grounded_draft": True, "planner.grounding_maps": False})
    with pytest.raises(ValueError, match="subgoal_from='draft' needs grounding.enabled=true"):
        tiny(dataset, **{"inference.subgoal_from": "draft", "grounding.enabled": False,
                         "planner.grounding_maps": False, "inference.done_from": "progress_head"})
    with pytest.raises(ValueError, match="planner.*draft"):
        tiny(dataset, **{"inference.subgoal_from": "sketch"})
    with pytest.raises(ValueError, match="draft_from_demonstration.*needs grounded_draft=true"):
        tiny(dataset, **{"planner.draft_from_demonstration": True})
