"""The grounding module (`agents.grounding`): its inputs from prompts, its targets from
segmentations, that it learns on a tiny demo set, and how the planner and the closed loop read it."""

from __future__ import annotations

import pytest
import torch

from agents.alignment import AlignmentModel
from agents.config import CoTDiffusionConfig
from agents.grounding import (GroundingNet, PromptSlots, frame_phases, grounding_targets, move_phases, moves_by_step,
                              planner_maps, pointer_coverage, prompt_slots, unordered_next_moves)
from agents.planner import forward_backward_batch
from cotd_maniskill.dataset import KeyframeDataset, collate

KEYS = ("x0", "seg0", "x_prev", "x_cur", "seg_prev", "seg_cur", "seg_next", "step", "is_last")


@pytest.fixture(autouse=True, scope="module")
def _one_thread(one_torch_thread):
    """Every test here runs on one torch thread (see conftest)."""


@pytest.fixture(scope="module")
def dataset(reasoning_demos) -> KeyframeDataset:
    return KeyframeDataset(reasoning_demos)


def tiny(dataset, **overrides) -> CoTDiffusionConfig:
    return CoTDiffusionConfig.from_preset("cpu-tiny", **overrides).for_data(dataset.files[0].obs_res, dataset.views)


def test_prompt_slots_read_the_images_in_reading_order_with_their_objects(dataset):
    sample = dataset[0]
    cfg = tiny(dataset).grounding
    slots = prompt_slots([sample["prompt"]], cfg)
    names = list(dict.fromkeys(n for kind, n in sample["prompt_segments"] if kind == "image"))
    assert slots.filled[0].tolist() == [True] * len(names) + [False] * (cfg.max_assets - len(names))
    for j, name in enumerate(names):
        asset = sample["prompt_assets"][name]
        ids = [int(k) for k in asset["segmentation_ids"]]
        expected = torch.isin(asset["segmentation"][cfg.top_view_index], torch.tensor(ids))
        assert torch.equal(slots.mask[0, j], expected) and expected.any()
        assert torch.equal(slots.rgb[0, j], asset["rgb"][cfg.top_view_index])
    assert not slots.scene.any()  # pick-in-order's prompt images are objects, not scenes
    assert slots.words.numel() > 3 and slots.offsets.tolist() == [0]
    with pytest.raises(ValueError, match=r"exceeds grounding.max_assets=1"):
        prompt_slots([sample["prompt"]], cfg.replace(max_assets=1))


def test_targets_are_the_pixels_of_what_moved_not_of_what_it_covers():
    seg_from = torch.zeros(2, 10, 10, dtype=torch.long)
    seg_from[:, 5:10, 5:10] = 7  # a container
    seg_from[:, 0, 9] = 6  # an object that stays
    seg_to = seg_from.clone()
    seg_from[0, 1:3, 1:3] = 5  # sample 0: object 5 moves from the top left onto the container
    seg_to[0, 6:8, 6:8] = 5
    seg_from[1, 1, 1] = seg_to[1, 1, 1] = 5  # sample 1: nothing moves
    source, destination, valid = grounding_targets(seg_from, seg_to, [{5: {}, 6: {}, 7: {}}] * 2, min_pixels=2)
    assert valid.tolist() == [True, False]
    assert torch.equal(source[0], seg_from[0] == 5) and torch.equal(destination[0], seg_to[0] == 5)
    assert not source[1].any() and not destination[1].any()


def test_grounding_losses_fall_and_its_maps_beat_chance_on_the_tiny_set(dataset):
    torch.manual_seed(0)
    model = AlignmentModel(tiny(dataset).alignment_parts())
    g = model.grounding
    batch = collate([dataset[i] for i in range(len(dataset))])
    t = {k: batch[k] for k in KEYS}
    opt = torch.optim.Adam(g.parameters(), lr=3e-3)
    _, first = model.grounding_loss(batch, t)
    for _ in range(45):  # all the checks below hold from step 35 on
        loss, info = model.grounding_loss(batch, t)
        opt.zero_grad()
        loss.backward()
        opt.step()
    g.eval()
    with torch.no_grad():
        _, info = model.grounding_loss(batch, t)
    for name in ("source", "destination"):
        assert info[f"{name}_excess"] < 0.5 * first[f"{name}_excess"]
        assert info[f"{name}_hit"] >= 0.8 and info[f"{name}_hit"] > 10 * info[f"{name}_chance"]
    assert info["done_acc"] == 1.0
    # the align stage logs the same checks
    _, align_info = model(batch)
    assert {"grounding_source_hit", "grounding_destination_chance", "grounding_done_acc",
            "grounding_pointer_destination_hit"} <= set(align_info)


def test_any_unplaced_source_scores_the_set_of_valid_next_sources():
    """`source_any_unplaced`: a source map settled on another object not yet in place costs as
    little as one on the demonstrated object (the set's likelihood), one on a placed object
    costs much; `source_demo_hit` still tells the demonstrated object apart."""
    cfg = CoTDiffusionConfig.from_preset("cpu-tiny").grounding.replace(image_size=16, source_any_unplaced=True)
    net = GroundingNet(cfg)
    demonstrated = torch.zeros(1, 8, 8, dtype=torch.bool)
    demonstrated[0, 1:3, 1:3] = True
    other_unplaced = torch.zeros_like(demonstrated)
    other_unplaced[0, 5:7, 5:7] = True
    choices = demonstrated | other_unplaced
    valid, done = torch.ones(1, dtype=torch.bool), torch.zeros(1)

    def scored(peak: tuple[int, int]) -> dict[str, float]:
        logits = torch.zeros(1, 8, 8)
        logits[0, peak[0], peak[1]] = 30.0
        out = {"source": logits, "destination": logits.clone(), "done": torch.zeros(1)}
        return net.loss(out, demonstrated, demonstrated, valid, done, source_choices=choices)[1]

    on_demo, on_other, on_placed = scored((1, 1)), scored((5, 5)), scored((0, 7))
    assert on_demo["source_loss"] < 1e-6 and on_other["source_loss"] < 1e-6 and on_placed["source_loss"] > 20
    assert (on_demo["source_hit"], on_other["source_hit"], on_placed["source_hit"]) == (1.0, 1.0, 0.0)
    assert (on_demo["source_demo_hit"], on_other["source_demo_hit"]) == (1.0, 0.0)
    # the uniform cross-entropy of the default scores the other object as a miss
    default = net.loss({"source": torch.zeros(1, 8, 8).index_put_((torch.tensor([0]), torch.tensor([5]),
                                                                   torch.tensor([5])), torch.tensor(30.0)),
                        "destination": torch.zeros(1, 8, 8), "done": torch.zeros(1)},
                       demonstrated, demonstrated, valid, done)[1]
    assert default["source_hit"] == 0.0 and default["source_loss"] > 20


def rearrange_then_restore_frames() -> torch.Tensor:
    """Top-view segmentations (6, 12, 12) of a rearrange-then-restore episode: distractor D (3)
    off B's goal, A (1) and B (2) to their goals, then A and B back."""
    a, b, d = 1, 2, 3
    frames = torch.zeros(6, 12, 12, dtype=torch.long)
    frames[0, 0:2, 0:2], frames[0, 0:2, 5:7], frames[0, 8:10, 8:10] = a, b, d  # start; D on B's goal
    frames[1] = frames[0]
    frames[1][frames[1] == d] = 0
    frames[1, 5:7, 0:2] = d  # D moved away
    frames[2] = frames[1]
    frames[2][frames[2] == a] = 0
    frames[2, 10:12, 0:2] = a  # A to its goal
    frames[3] = frames[2]
    frames[3][frames[3] == b] = 0
    frames[3, 8:10, 8:10] = b  # B to its goal, where D was
    frames[4] = frames[3]
    frames[4][frames[4] == a] = 0
    frames[4, 0:2, 0:2] = a  # A back
    frames[5] = frames[4]
    frames[5][frames[5] == b] = 0
    frames[5, 0:2, 5:7] = b  # B back
    return frames


def test_the_unordered_next_moves_stop_at_a_new_phase_and_skip_an_occupied_landing():
    """Rearrange then restore: A, B to their goals (B's goal held by distractor D, moved first),
    then A and B back. From the start D and A may go next (B's goal is taken); after D, A and B;
    from the restore on, A and B again, never a move of the other phase."""
    a, b, d = 1, 2, 3
    frames = rearrange_then_restore_frames()
    table = {a: {}, b: {}, d: {}}
    assert sorted(unordered_next_moves(frames, 0, table, 2)) == [a, d]
    after_d = unordered_next_moves(frames, 1, table, 2)
    assert sorted(after_d) == [a, b]
    assert torch.equal(after_d[b][0], frames[1] == b) and torch.equal(after_d[b][1], frames[3] == b)
    assert sorted(unordered_next_moves(frames, 2, table, 2)) == [b]  # A's move back is the next phase
    assert sorted(unordered_next_moves(frames, 3, table, 2)) == [a, b]
    assert sorted(unordered_next_moves(frames, 4, table, 2)) == [b]
    assert unordered_next_moves(frames, 5, table, 2) == {}
    # a container that never moves is where A lands, not an obstacle: A may still go first
    c = 4
    shelf = frames[:, 10:12]  # rows 10-11: the container, under whatever lies on it
    shelf[shelf == 0] = c
    assert (frames[0, 10:12, 0:2] == c).all() and (frames[2, 10:12, 0:2] == a).all()
    assert sorted(unordered_next_moves(frames, 0, {**table, c: {}}, 2)) == [a, d]


def test_phases_split_where_an_object_moves_again_and_each_frame_knows_the_steps_around_it():
    frames = rearrange_then_restore_frames()
    moved = moves_by_step(frames, {1: {}, 2: {}, 3: {}}, 2)
    assert moved == [[3], [1], [2], [1], [2]]
    phases = move_phases(moved)
    assert phases == [0, 0, 0, 1, 1]
    assert move_phases([[1], [1], [1], [2]]) == [0, 1, 2, 2]  # one object moved on and on: a phase a step
    # (into x_f, out of x_f), clipped to "first" / "later": x_3 has every object placed, the restore next
    assert [frame_phases(phases, f) for f in range(6)] == [(0, 0), (0, 0), (0, 0), (0, 1), (1, 1), (1, 1)]
    assert frame_phases([0, 1, 2], 3) == (1, 1) and frame_phases([], 0) == (0, 0)


def test_the_phase_progress_trains_on_the_demonstrated_phases_and_the_closed_loop_latches_its_own(dataset):
    """`grounding.progress="phase"`: the context reads (drawn any, phase), never the count, so a
    count beyond the training chains changes nothing; the module learns the next step's phase;
    in the closed loop a predicted later phase holds from the next changed scene on."""
    from agents.policy import CoTDiffusionPolicy

    torch.manual_seed(0)
    policy = CoTDiffusionPolicy(tiny(dataset, **{"grounding.progress": "phase", "inference.count_reached_only": True}))
    g = policy.alignment.grounding
    assert policy.stage_fields("align")["episode"] and policy.stage_fields("planner")["episode"]
    assert "episode" not in CoTDiffusionPolicy(tiny(dataset)).stage_fields("planner")
    batch = collate([dataset[i] for i in range(len(dataset))])
    t = {k: batch[k] for k in KEYS}
    loss, info = policy.alignment.grounding_loss(batch, t)
    assert 0 <= info["phase_acc"] <= 1 and info["phase_loss"] > 0
    loss.backward()
    assert g.phase_out[0].weight.grad.abs().sum() > 0
    with pytest.raises(KeyError, match="progress='phase' needs the batch's 'episode_seg'"):
        policy.alignment.grounding_loss({k: v for k, v in batch.items() if k != "episode_seg"}, t)
    # pick-in-order moves its object at every step: each step is a phase of its own, so x_f came
    # by a later phase's step from f = 2 on
    phase = policy.demonstrated_phase(batch, batch["step"] - 1)
    assert torch.equal(phase, (batch["step"] - 1 >= 2).long())
    with torch.no_grad():
        x0, x = batch["x0"][:2], batch["x_prev"][:2]
        slots = prompt_slots(list(batch["prompt"][:2]), g.cfg)
        five, fifty = (g.eval()(x0, x, torch.full((2,), n), slots, phase=torch.ones(2, dtype=torch.long))
                       for n in (5, 50))
        assert torch.equal(five["done"], fifty["done"]) and five["phase"].shape == (2,)
        with pytest.raises(ValueError, match="needs each sample's phase"):
            g(x0, x, torch.zeros(2), slots)
    # eval.subgoal_quality conditions the planner on the demonstrated phase, as its training did
    from eval.subgoal_quality import sample_condition

    third = dataset[2]
    assert int(third["step"]) == 3
    spatial = sample_condition(policy, third)[3]
    as_trained, _ = policy.grounding_maps(third["x0"][None], third["x_prev"][None], torch.tensor([2]),
                                          [third["prompt"]], phase=torch.tensor([1]))
    first_phase, _ = policy.grounding_maps(third["x0"][None], third["x_prev"][None], torch.tensor([2]),
                                           [third["prompt"]], phase=torch.tensor([0]))
    assert torch.allclose(spatial, as_trained) and not torch.allclose(spatial, first_phase)
    # the closed loop: the phase predicted at one scene is the context's once the scene has changed
    policy.low_level.normalizer.fit(dataset.actions())
    original = g.forward

    def later(*args, **kwargs):  # every scene says: the next step is in a later phase
        out = original(*args, **kwargs)
        out["phase"], out["done"] = torch.full_like(out["done"], 5.0), torch.full_like(out["done"], -5.0)
        return out

    g.forward = later
    sample = dataset[0]
    obs = {"rgb": sample["x0"], "segmentation": sample["seg0"], "end_effector": int(sample["end_effector"]),
           "objects": sample["objects"]}
    moved = dict(obs, rgb=sample["x_cur"], segmentation=sample["seg_cur"])
    policy.reset(sample["prompt"], obs)
    phases = []
    for o in (obs, obs, moved, moved, obs):
        assert policy.act(o) is not None
        phases.append(policy.last_info["phase"])
    assert phases == [0, 0, 1, 1, 1]


def test_any_unplaced_source_reads_the_episode_and_the_planner_reads_the_demonstrated_source(dataset):
    """The alignment stage takes its choices from the episode's keyframes (`episode_seg`) and
    needs them; the planner's training maps put the source map on the demonstrated object only."""
    from agents.policy import CoTDiffusionPolicy

    torch.manual_seed(0)
    policy = CoTDiffusionPolicy(tiny(dataset, **{"grounding.source_any_unplaced": True,
                                                 "grounding.destination_from_source": True}))
    batch = collate([dataset[i] for i in range(len(dataset))])
    t = {k: batch[k] for k in KEYS}
    with torch.no_grad():
        _, info = policy.alignment.grounding_loss(batch, t)
    assert 0 <= info["source_demo_hit"] <= info["source_hit"] <= 1 and info["source_chance"] > 0
    with torch.no_grad():
        free = policy.alignment.grounding_loss(batch, t, teacher_forced=False)[1]
    assert 0 <= free["step_hit"] <= 1
    with pytest.raises(KeyError, match="episode_seg"):
        policy.alignment.grounding_loss({k: v for k, v in batch.items() if k != "episode_seg"}, t)
    hint = policy.demonstrated_source(batch)
    assert hint.shape == batch["seg_prev"][:, 0].shape and hint.flatten(1).any(1).any()
    spatial, _ = policy.grounding_maps(batch["x0"], batch["x_prev"], batch["step"] - 1, batch["prompt"],
                                       source_hint=hint)
    given = hint.flatten(1).any(1)
    assert (spatial[:, 0][given][~hint[given]] == 0).all()
    assert torch.allclose(spatial[:, 0][given].flatten(1).amax(1), torch.ones(int(given.sum())))
    # the default keeps the module's own maps, and so does the option without planner_on_one_source
    assert CoTDiffusionPolicy(tiny(dataset)).demonstrated_source(batch) is None
    # only the option's align stage reads every keyframe's segmentation
    assert policy.stage_fields("align")["episode"] and "episode" not in CoTDiffusionPolicy(tiny(dataset)).stage_fields("align")
    own = CoTDiffusionPolicy(tiny(dataset, **{"grounding.source_any_unplaced": True,
                                              "grounding.planner_on_one_source": False}))
    assert own.demonstrated_source(batch) is None
    assert own.committed_source(torch.zeros(1, *hint.shape[1:]), {"seg": batch["seg_prev"][:1], "object_ids": None}) is None
    # the closed loop commits to the object under the source map's peak, as the planner was trained
    policy.low_level.normalizer.fit(dataset.actions())
    sample = dataset[0]
    obs = {"rgb": sample["x0"], "segmentation": sample["seg0"], "end_effector": int(sample["end_effector"]),
           "objects": sample["objects"]}
    seen = []
    subgoal = policy.subgoal
    policy.subgoal = lambda *a, spatial=None, **k: seen.append(spatial) or subgoal(*a, spatial=spatial, **k)
    top = sample["seg0"][policy.cfg.grounding.top_view_index]
    object_id = next(i for i in sample["objects"] if (top == i).sum() > 1)
    peak_at = (top == object_id).nonzero()[0]
    original = policy.alignment.grounding.forward

    def peaked(*args, **kwargs):  # the source map's peak on one pixel of that object
        out = original(*args, **kwargs)
        out["source"] = out["source"].clone()
        out["source"][:, peak_at[0], peak_at[1]] += 10.0
        return out

    policy.alignment.grounding.forward = peaked
    policy.reset(sample["prompt"], obs)
    assert policy.act(obs) is not None
    (spatial,) = seen
    on = spatial[0, 0] > 0
    assert on[peak_at[0], peak_at[1]] and torch.equal(on, (top == object_id) & on) and on.sum() > 1


def test_a_destination_from_the_source_finds_the_source_object_in_the_scene_image():
    """`destination_from_source`: the source's own feature, matched against the prompt's scene
    image, peaks where that scene shows the same object (not on another one), and the destination
    head reads the demonstrated source when given it."""
    torch.manual_seed(0)
    cfg = CoTDiffusionConfig.from_preset("cpu-tiny").grounding.replace(
        image_size=32, top_view_index=0, destination_from_source=True)
    net = GroundingNet(cfg).eval()
    # features that tell colours apart, as trained ones would: what is tested is the matching
    pad = net.feature_out.out_channels - 3
    net.pixel_features = lambda images: torch.nn.functional.normalize(torch.nn.functional.pad(
        images.float() / 127.5 - 1.0, (0, 0, 0, 0, 0, pad)), dim=1)
    x = torch.full((1, 1, 3, 32, 32), 90, dtype=torch.uint8)
    x[0, 0, :, 4:9, 4:9] = torch.tensor([220, 30, 30], dtype=torch.uint8)[:, None, None]  # red block
    x[0, 0, :, 20:25, 20:25] = torch.tensor([30, 30, 220], dtype=torch.uint8)[:, None, None]  # blue block
    scene = torch.full((3, 32, 32), 90, dtype=torch.uint8)
    scene[:, 4:9, 20:25] = torch.tensor([220, 30, 30], dtype=torch.uint8)[:, None, None]  # red goes top right
    scene[:, 20:25, 4:9] = torch.tensor([30, 30, 220], dtype=torch.uint8)[:, None, None]  # blue bottom left
    mask = torch.zeros(1, cfg.max_assets, 32, 32, dtype=torch.bool)
    mask[0, 0] = (scene != 90).any(0)
    rgb = torch.zeros(1, cfg.max_assets, 3, 32, 32, dtype=torch.uint8)
    rgb[0, 0] = scene
    flags = torch.zeros(1, cfg.max_assets, dtype=torch.bool)
    flags[0, 0] = True
    slots = prompt_slots([], cfg)
    slots = type(slots)(rgb, mask, flags, flags.clone(), torch.tensor([1, 2]), torch.tensor([0]), mask.long())
    red = torch.zeros(1, 32, 32, dtype=torch.bool)
    red[0, 4:9, 4:9] = True
    with torch.no_grad():
        _, fx, fx0 = net.priors(x[:, 0], x[:, 0], slots)
        matches = net.source_matches(red.float() / red.sum(), fx, fx0, slots)
        assert matches.shape == (1, 2, 32, 32)
        in_scene = matches[0, 0].flatten().argmax()
        assert 4 <= in_scene // 32 <= 8 and 20 <= in_scene % 32 <= 24  # on the red block of the scene
        assert (matches[0, 0][~mask[0, 0]] == 0).all()  # nothing off the scene's objects
        in_x0 = matches[0, 1].flatten().argmax()
        assert 4 <= in_x0 // 32 <= 8 and 4 <= in_x0 % 32 <= 8
        forced = net(x, x, torch.zeros(1), slots, source_hint=red)
        free = net(x, x, torch.zeros(1), slots)
        assert torch.equal(forced["source"], free["source"])
        assert not torch.allclose(forced["destination"], free["destination"])


def test_maps_are_distributions_scaled_to_a_peak_of_one_and_swap_for_backward_generation():
    out = {"source": torch.randn(3, 8, 8), "destination": torch.randn(3, 8, 8)}
    maps = planner_maps(out)
    assert maps.shape == (3, 2, 8, 8) and torch.allclose(maps.flatten(2).amax(2), torch.ones(3, 2))
    assert torch.equal(maps[:, 0].flatten(1).argmax(1), out["source"].flatten(1).argmax(1))
    x = torch.zeros(3, 2, 3, 8, 8, dtype=torch.uint8)
    kwargs = forward_backward_batch(x, x, torch.zeros(3, 4, 5), torch.ones(3, 4, dtype=torch.bool), maps)
    assert torch.equal(kwargs["spatial"][3:, 0], maps[:, 1]) and torch.equal(kwargs["spatial"][3:, 1], maps[:, 0])


def test_a_planner_with_grounding_maps_needs_them_and_a_config_without_grounding_refuses_them(dataset):
    from agents.policy import CoTDiffusionPolicy

    policy = CoTDiffusionPolicy(tiny(dataset))
    sample = collate([dataset[0]])
    with pytest.raises(ValueError, match=r"planner.grounding_maps: needs the grounding maps"):
        policy.subgoal(sample["x_prev"], *policy.frozen_condition(
            sample["x0"], sample["seg0"], sample["x_prev"], sample["seg_prev"], sample["end_effector"],
            sample["prompt"]), steps=1)
    spatial, out = policy.grounding_maps(sample["x0"], sample["x_prev"], sample["step"] - 1, sample["prompt"])
    subgoal = policy.subgoal(sample["x_prev"], *policy.frozen_condition(
        sample["x0"], sample["seg0"], sample["x_prev"], sample["seg_prev"], sample["end_effector"],
        sample["prompt"]), steps=1, spatial=spatial)
    assert subgoal.shape == sample["x_prev"].shape and out["done"].shape == (1,)
    with pytest.raises(ValueError, match=r"planner.grounding_maps=true needs grounding.enabled=true"):
        tiny(dataset, **{"grounding.enabled": False})
    paper_like = tiny(dataset, **{"grounding.enabled": False, "planner.grounding_maps": False,
                                  "inference.done_from": "progress_head"})
    assert CoTDiffusionPolicy(paper_like).alignment.grounding is None
    with pytest.raises(ValueError, match=r"batch sizes"):
        GroundingNet(tiny(dataset).grounding)(sample["x0"], sample["x_prev"], torch.zeros(2), prompt_slots(
            sample["prompt"], tiny(dataset).grounding))


def test_the_grounding_benchmark_prints_held_out_hit_rates(dataset, tmp_path, capsys):
    from agents import bench
    from agents.policy import CoTDiffusionPolicy

    policy = CoTDiffusionPolicy(tiny(dataset, **{"grounding.destination_from_source": True,
                                                 "grounding.source_any_unplaced": True,
                                                 "grounding.progress": "phase"}))
    policy.save_pretrained(tmp_path / "policy")
    results = bench.main(["grounding", "--run", str(tmp_path / "policy"), "--data", str(dataset.files[0].path)])
    (summary,) = results.values()
    assert summary["samples"] == len(dataset) and 0 <= summary["source_hit"] <= 1 and 0 < summary["source_chance"] < 1
    assert 0 <= summary["source_demo_hit"] <= summary["source_hit"] and 0 <= summary["phase_acc"] <= 1
    printed = capsys.readouterr().out
    assert "PickInOrderThenRestore-v1" in printed and "the demonstrated object" in printed and "(phase:" in printed
    # the benchmark reads the destination from the predicted source, training from the demonstrated one
    batch = collate([dataset[i] for i in range(4)])
    with torch.no_grad():
        forced = policy.alignment.grounding_loss(batch, {k: batch[k] for k in KEYS})[1]
        free = policy.alignment.grounding_loss(batch, {k: batch[k] for k in KEYS}, teacher_forced=False)[1]
    assert forced["source_loss"] == free["source_loss"] and forced["destination_loss"] != free["destination_loss"]


@pytest.mark.parametrize("reached_only", [True, False])
def test_a_subgoal_after_which_nothing_changed_is_not_counted_as_reached(dataset, reached_only):
    from agents.policy import CoTDiffusionPolicy

    policy = CoTDiffusionPolicy(tiny(dataset, **{"inference.count_reached_only": reached_only,
                                                 "inference.max_subgoals": 5}))
    policy.low_level.normalizer.fit(dataset.actions())
    with torch.no_grad():
        policy.alignment.grounding.done_out[-1].bias[0] = -50.0  # never done
    sample = dataset[0]

    def obs(key: str, seg: str) -> dict:
        return {"rgb": sample[key], "segmentation": sample[seg], "end_effector": int(sample["end_effector"]),
                "objects": sample["objects"]}

    policy.reset(sample["prompt"], obs("x0", "seg0"))
    reached = []
    for key, seg in (("x_prev", "seg_prev"), ("x_prev", "seg_prev"), ("x_cur", "seg_cur")):
        assert policy.act(obs(key, seg)) is not None
        reached.append(policy.last_info["reached"])
    # the second observation equals the first: its primitive moved nothing
    assert reached == ([0, 0, 1] if reached_only else [0, 1, 2])


def test_object_colour_augment_recolours_each_object_alike_in_the_scene_and_in_its_prompt_image(dataset):
    """`grounding.object_colour_augment`: the grounding's inputs (x_0, x_{i-1}, x_i and the prompt
    images) recoloured per object, one colour for an object everywhere; only in training."""
    from agents.alignment import recoloured_for_grounding
    from agents.policy import CoTDiffusionPolicy

    cfg = tiny(dataset, **{"grounding.object_colour_augment": 1.0}).grounding
    batch = collate([dataset[i] for i in range(2)])
    t = {k: batch[k] for k in ("x0", "seg0", "x_prev", "seg_prev", "x_cur", "seg_cur")}
    slots = prompt_slots(list(batch["prompt"]), cfg)
    torch.manual_seed(0)
    t2, slots2 = recoloured_for_grounding(t, slots, list(batch["objects"]), cfg)
    v = cfg.top_view_index
    assert torch.equal(t2["x0"][:, 1 - v], t["x0"][:, 1 - v])  # only the top view is read, only it changes
    for i, objects in enumerate(batch["objects"]):
        on_object = torch.isin(t["seg0"][i, v], torch.tensor(list(objects)))
        assert torch.equal(t2["x0"][i, v][:, ~on_object], t["x0"][i, v][:, ~on_object])  # the table stays
        assert not torch.equal(t2["x0"][i, v], t["x0"][i, v])
        filled = slots.filled[i].nonzero().flatten().tolist()
        for j in filled:  # a prompt image's object keeps its pattern's offsets from the scene's: one affine map
            key = int(slots.seg[i, j][slots.mask[i, j]][0])
            before = torch.cat([t["x0"][i, v].permute(1, 2, 0)[t["seg0"][i, v] == key],
                                slots.rgb[i, j].permute(1, 2, 0)[slots.seg[i, j] == key]]).float()
            after = torch.cat([t2["x0"][i, v].permute(1, 2, 0)[t["seg0"][i, v] == key],
                               slots2.rgb[i, j].permute(1, 2, 0)[slots.seg[i, j] == key]]).float()
            unclipped = ((after > 0) & (after < 255)).all(1)
            if unclipped.sum() >= 2:  # the same gain for every pixel of the object, in the scene and the prompt
                a, b = before[unclipped], after[unclipped]
                gain = (b - b.mean(0)).norm() / (a - a.mean(0)).norm().clamp_min(1e-6)
                assert torch.allclose(b - b.mean(0), gain * (a - a.mean(0)), atol=3.0)
    # held out (eval mode) the inputs are the images as they are
    policy = CoTDiffusionPolicy(tiny(dataset, **{"grounding.object_colour_augment": 1.0}))
    policy.alignment.eval()
    with torch.no_grad():
        plain = policy.alignment.grounding_loss(batch, {k: batch[k] for k in KEYS})[1]
        again = policy.alignment.grounding_loss(batch, {k: batch[k] for k in KEYS})[1]
    assert plain == again


def test_the_pointer_targets_are_the_priors_that_cover_what_moved():
    a, size = 3, 8
    seg = torch.zeros(a, size, size, dtype=torch.long)
    mask = torch.zeros(a, size, size, dtype=torch.bool)
    for j, key in enumerate((5, 7, 8)):  # slot 0 the object, slots 1-2 two containers (their scene ids)
        seg[j, 2:4, 2:4], mask[j, 2:4, 2:4] = key, True
    slots = PromptSlots(rgb=torch.zeros(1, a, 3, size, size, dtype=torch.uint8), mask=mask[None],
                        filled=torch.tensor([[True, True, False]]), scene=torch.zeros(1, a, dtype=torch.bool),
                        words=torch.zeros(0, dtype=torch.long), offsets=torch.zeros(1, dtype=torch.long), seg=seg[None])
    seg_x0 = torch.zeros(1, size, size, dtype=torch.long)
    seg_x0[0, 0:2, 0:2] = 5  # the object at its start
    seg_x0[0, 4:8, 4:8] = 7  # container 1 (the empty slot 2's container 8 is not read)
    seg_x = seg_x0.clone()
    seg_x[0, 0:2, 0:2] = 0
    seg_x[0, 5:7, 5:7] = 5  # x: the object moved into container 1
    source = seg_x == 5
    back = torch.zeros_like(source)
    back[0, 0:2, 0:2] = True  # the restore: back where it started
    into = torch.zeros_like(source)
    into[0, 4:6, 4:6] = True  # a move onto container 1's floor
    cover = pointer_coverage(torch.cat([seg_x, seg_x]), seg_x0, slots, torch.cat([source, source]),
                             torch.cat([back, into]))
    assert cover.shape == (2, 2, 3 * a)
    assert cover[0, 0].tolist() == [1.0, 0, 0, 0, 1.0, 0, 0, 0, 0]  # the source: the object in x, on container 1
    assert cover[0, 1].tolist() == [0, 0, 0, 1.0, 0, 0, 0, 0, 0]  # the restore lands on the object's start in x_0
    assert cover[1, 1, 1] == 0.75 and cover[1, 1, a + 1] == 1.0  # container 1 in x (the object covers a pixel) and x_0
    out = {"source": torch.zeros(2, size, size), "destination": torch.zeros(2, size, size), "done": torch.zeros(2),
           "pointer": torch.full((2, 2, 3 * a), 1.0 / (3 * a)).log()}
    target = torch.cat([source, source]), torch.cat([back, into])
    g = GroundingNet(CoTDiffusionConfig.from_preset("cpu-tiny").grounding.replace(pointer_loss_weight=1.0))
    loss, info = g.loss(out, *target, torch.ones(2, dtype=torch.bool), torch.zeros(2), pointer_coverage=cover)
    assert info["pointer_destination_loss"] == pytest.approx(float(torch.log(torch.tensor(3.0 * a))))
    assert 0 <= info["pointer_source_hit"] <= 1
    out["pointer"] = torch.where(cover > 0, 0.0, -30.0).log_softmax(-1)
    loss_right, info = g.loss(out, *target, torch.ones(2, dtype=torch.bool), torch.zeros(2), pointer_coverage=cover)
    assert info["pointer_destination_hit"] == 1.0 and info["pointer_source_hit"] == 1.0
    assert loss_right < loss
