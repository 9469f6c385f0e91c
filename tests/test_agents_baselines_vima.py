"""VIMA (`agents.baselines.vima`): action bins, the trajectory loss, the closed loop without
subgoals, save / load, and training as a registered method, on the session's tiny sweep demos."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from agents import train
from agents.baselines.vima import VIMAConfig, VIMAPolicy
from agents.methods import METHODS
from agents.runs import POLICY_DIR, run_method
from cotd_maniskill.dataset import KeyframeDataset, collate
from eval import cli_common as cc


@pytest.fixture(autouse=True, scope="module")
def _one_thread(one_torch_thread):
    """Every test here runs on one torch thread (see conftest)."""


@pytest.fixture(scope="module")
def dataset(sweep_demos) -> KeyframeDataset:
    return KeyframeDataset(sweep_demos).with_fields(**VIMAPolicy.STAGE_FIELDS["policy"])


@pytest.fixture(scope="module")
def full(sweep_demos) -> KeyframeDataset:
    return KeyframeDataset(sweep_demos)


@pytest.fixture(scope="module")
def batch(dataset) -> dict:
    return collate([dataset[i] for i in range(len(dataset))])


def make_policy(dataset, seed=0, **overrides) -> VIMAPolicy:
    torch.manual_seed(seed)
    cfg = VIMAConfig.from_preset("cpu-tiny", **overrides).for_data(dataset.files[0].obs_res, dataset.views)
    policy = VIMAPolicy(cfg)
    policy.prepare_stage("policy", dataset)
    return policy


def obs_of(sample: dict, frame: str = "prev") -> dict:
    rgb, seg = {"0": ("x0", "seg0"), "prev": ("x_prev", "seg_prev"), "cur": ("x_cur", "seg_cur")}[frame]
    return {"rgb": sample[rgb], "segmentation": sample[seg], "end_effector": int(sample["end_effector"]),
            "objects": sample["objects"]}


def test_config_and_registration():
    cfg = VIMAConfig.from_preset("cpu-small")
    assert cfg.vima.embed_dim == cfg.prompt_encoder.embed_dim and not cfg.grounding.enabled
    assert METHODS.get("vima").stages == ("policy",) and METHODS.get("vima").acting_stage == "policy"
    with pytest.raises(ValueError, match=r"embed_dim differs: .*vima\.embed_dim=64"):
        VIMAConfig.from_preset("cpu-tiny", **{"vima.embed_dim": 64})
    with pytest.raises(ValueError, match=r"VIMAConfig: VIMA fixes grounding.enabled=False"):
        VIMAConfig.from_preset("cpu-tiny", **{"grounding.enabled": True})


def test_action_bins_round_trip(dataset, batch):
    policy = make_policy(dataset)
    actions = batch["action"]
    bins = policy.to_bins(actions)
    cfg = policy.cfg.vima
    limits = torch.tensor([cfg.position_bins, cfg.position_bins, cfg.rotation_bins] * 2)
    assert ((bins >= 0) & (bins < limits)).all()
    assert torch.equal(policy.to_bins(policy.from_bins(bins)), bins)
    back = policy.from_bins(bins)
    span = policy.normalizer.high - policy.normalizer.low  # the fitted range of x0, y0, x1, y1
    pos = [0, 1, 3, 4]
    assert ((back[:, pos] - actions[:, pos]).abs() <= span / cfg.position_bins / 2 + 1e-5).all()
    turn = torch.atan2(torch.sin(back[:, [2, 5]] - actions[:, [2, 5]]), torch.cos(back[:, [2, 5]] - actions[:, [2, 5]]))
    assert (turn.abs() <= math.pi / cfg.rotation_bins + 1e-5).all()


def test_history_fields_are_the_trajectory_so_far(full, dataset):
    for i in range(len(full)):
        s, f = dataset[i], full[i]
        step = int(s["step"])
        assert s["history_rgb"].shape[0] == step and s["history_actions"].shape == (step - 1, 6)
        assert torch.equal(s["history_rgb"][0], f["x0"]) and torch.equal(s["history_rgb"][-1], f["x_prev"])
        if step > 1:
            assert torch.equal(s["history_actions"][-1], full[i - 1]["action"])


def test_a_shorter_trajectory_reads_the_same_alone_and_padded_in_a_batch(dataset):
    """Left-padding a short trajectory to a batch's longest changes nothing of its prediction
    (the same step embeddings, padding never attended to): training batches mean what acting does."""
    policy = make_policy(dataset).eval()
    steps = [int(dataset[i]["step"]) for i in range(len(dataset))]
    short, long = steps.index(1), steps.index(max(steps))
    assert max(steps) > 1

    def query_output(indices):
        b = collate([dataset[i] for i in indices])
        ids = [[int(k) for k in o] for o in b["objects"]]
        obs, mask, acts, lengths = policy._trajectory(list(b["history_rgb"]), list(b["history_seg"]),
                                                      torch.as_tensor(b["end_effector"]), ids,
                                                      list(b["history_actions"]))
        prompt, prompt_mask = policy.encoder.encode_prompt(list(b["prompt"]))
        return policy.decoder(obs, mask, acts, prompt, prompt_mask, lengths)

    with torch.no_grad():
        alone, batched = query_output([short]), query_output([long, short])
    assert torch.allclose(alone[0], batched[1], atol=1e-5)


def test_loss_falls_and_the_bins_are_learnt(fit, dataset, batch):
    policy = make_policy(dataset)
    history, first = fit(policy, batch, "policy", 1)
    more, info = fit(policy, batch, "policy", 39)
    history += more
    assert history[-1] < 0.5 * history[0], history
    assert info["bin_acc"] > first["bin_acc"] and info["bin_acc"] > 0.5


def test_act_reads_the_trajectory_draws_no_subgoal_and_save_load_repeats_it(dataset, full, tmp_path):
    policy = make_policy(dataset)
    sample = full[0]
    policy.reset(sample["prompt"])
    actions = [policy.act(obs_of(sample, f)) for f in ("prev", "cur", "cur")]
    assert all(isinstance(a, np.ndarray) and a.shape == (6,) and np.isfinite(a).all() for a in actions)
    assert policy.last_subgoal is None and policy.last_info == {"steps": 3, "done": False}
    policy.save_pretrained(tmp_path / "policy")
    loaded = VIMAPolicy.from_pretrained(tmp_path / "policy")
    assert loaded.cfg == policy.cfg
    for p in (policy, loaded):
        p.reset(sample["prompt"])
    for f in ("prev", "cur"):
        assert np.array_equal(policy.act(obs_of(sample, f)), loaded.act(obs_of(sample, f)))
    short = make_policy(dataset, **{"vima.max_steps": 2})
    short.reset(sample["prompt"])
    assert short.act(obs_of(sample)) is not None and short.act(obs_of(sample, "cur")) is not None
    assert short.act(obs_of(sample, "cur")) is None  # the decoder reads no longer trajectory


def test_trains_as_a_method_and_is_evaluated(sweep_demos, tmp_path):
    run = tmp_path / "vima-run"
    summary = train.main(["--method", "vima", "--data", str(sweep_demos), "--out", str(run), "--preset", "cpu-tiny",
                          "--steps", "3", "--no-progress", "--set", "vima.layers=1"])
    assert set(summary) >= {"policy"} and run_method(run) == "vima"
    assert METHODS.get("vima").load(run / POLICY_DIR).cfg.vima.layers == 1
    resumed = train.main(["--method", "vima", "--data", str(sweep_demos), "--out", str(run), "--preset", "cpu-tiny",
                          "--steps", "5", "--resume", "--no-progress", "--set", "vima.layers=1"])
    assert resumed["policy"]["steps"] == 5
    with pytest.raises(train.TrainError, match=r"vima has no field 'layer'; valid: .*'layers'"):
        train.main(["--method", "vima", "--data", str(sweep_demos), "--out", str(tmp_path / "x"), "--preset",
                    "cpu-tiny", "--set", "vima.layer=1", "--no-progress"])
    (policy,) = cc.policy_specs([str(run)], ["cotd"])
    assert policy.spec.label == "vima:vima-run"  # trained on its acting stage: evaluated


@pytest.mark.parametrize("method, tokens_per_frame", [("gato", 2 * 4), ("flamingo", 4)])
def test_gato_and_flamingo_are_vima_with_other_observation_tokens(fit, dataset, full, batch, tmp_path, method,
                                                                  tokens_per_frame):
    m = METHODS.get(method)
    torch.manual_seed(0)
    cfg = m.config_class.from_preset("cpu-tiny").for_data(dataset.files[0].obs_res, dataset.views)
    policy = m.policy_class(cfg)
    policy.prepare_stage("policy", dataset)
    with pytest.raises(TypeError, match=f"cfg must be a {m.config_class.__name__}"):
        m.policy_class(VIMAConfig.from_preset("cpu-tiny").for_data(dataset.files[0].obs_res, dataset.views))
    sample = full[0]
    tokens, mask = policy.observation_tokens(sample["x0"][None], sample["seg0"][None],
                                             torch.tensor([int(sample["end_effector"])]), None)
    # 32 px views in 16 px patches: 4 per view (gato); flamingo resamples them into 4 latents
    assert tokens.shape == (1, tokens_per_frame, cfg.vima.embed_dim) and bool(mask.all())
    history, _ = fit(policy, batch, "policy", 30)
    assert history[-1] < 0.6 * history[0], history
    policy.save_pretrained(tmp_path / method)
    loaded = m.load(tmp_path / method)
    for p in (policy, loaded):
        p.reset(sample["prompt"])
    for f in ("prev", "cur"):
        assert np.array_equal(policy.act(obs_of(sample, f)), loaded.act(obs_of(sample, f)))
    assert loaded.last_subgoal is None


def test_the_project_map_head_as_vimas_action_decoder(fit, dataset, full, batch, tmp_path):
    policy = make_policy(dataset, **{"vima.action_decoder": "maps", "low_level.turn": "rotated-crops"})
    assert policy.decoder.heads is None and policy.action_maps is not None
    assert not policy.action_maps.cfg.flip_augment  # the query could not follow a flipped image
    assert policy.action_maps.cfg.turn == "bins"  # no subgoal image to match a turn against
    module = policy.set_stage("policy")
    assert {id(p) for p in policy.action_maps.parameters()} <= {id(p) for p in module.parameters()}
    history, info = fit(policy, batch, "policy", 40)
    assert history[-1] < 0.5 * history[0], history
    assert {"pick_cm", "place_cm", "turn_deg"} <= set(info)
    # the query's output conditions the maps: the FiLM layer has learnt something
    assert policy.action_maps.maps.film.weight.abs().sum() > 0
    sample = full[0]
    policy.reset(sample["prompt"])
    action = policy.act(obs_of(sample))
    ws = policy.action_maps.maps.grid.workspace
    for x, y in (action[0:2], action[3:5]):  # never off the workspace
        assert ws.x_min <= x <= ws.x_max and ws.y_min <= y <= ws.y_max
    policy.save_pretrained(tmp_path / "maps")
    loaded = VIMAPolicy.from_pretrained(tmp_path / "maps")
    for p in (policy, loaded):
        p.reset(sample["prompt"])
    assert np.array_equal(policy.act(obs_of(sample)), loaded.act(obs_of(sample)))
    with pytest.raises(ValueError, match=r"action_decoder must be one of \('bins', 'maps'\)"):
        VIMAConfig.from_preset("cpu-tiny", **{"vima.action_decoder": "transport"})
