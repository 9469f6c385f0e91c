"""SuSIE (`agents.baselines.susie`): config, text-only condition, loss, closed loop, save / load,
training and evaluation as a registered method, on the session's tiny sweep demos (cpu-tiny)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from agents import train
from agents.baselines.susie import SuSIEConfig, SuSIEPolicy, text_only
from agents.encoder import PromptEncoder
from agents.methods import METHODS
from agents.runs import POLICY_DIR, run_method
from cotd_maniskill.dataset import KeyframeDataset, collate
from eval import cli_common as cc
from eval.policies import PolicyError


@pytest.fixture(autouse=True, scope="module")
def _one_thread(one_torch_thread):
    """Every test here runs on one torch thread (see conftest)."""


@pytest.fixture(scope="module")
def dataset(sweep_demos) -> KeyframeDataset:
    return KeyframeDataset(sweep_demos)


@pytest.fixture(scope="module")
def batch(dataset) -> dict:
    return collate([dataset[i] for i in range(len(dataset))])


def make_policy(dataset, seed=0, **overrides) -> SuSIEPolicy:
    torch.manual_seed(seed)
    cfg = SuSIEConfig.from_preset("cpu-tiny", **overrides).for_data(dataset.files[0].obs_res, dataset.views)
    policy = SuSIEPolicy(cfg)
    policy.low_level.normalizer.fit(dataset.actions())
    return policy


def obs_of(sample: dict, frame: str = "prev") -> dict:
    rgb, seg = {"0": ("x0", "seg0"), "prev": ("x_prev", "seg_prev"), "cur": ("x_cur", "seg_cur")}[frame]
    return {"rgb": sample[rgb], "segmentation": sample[seg], "end_effector": int(sample["end_effector"]),
            "objects": sample["objects"]}


def test_config_turns_grounding_off_and_refuses_it_on():
    cfg = SuSIEConfig.from_preset("cpu-small")  # a preset with the grounding module on
    assert not cfg.grounding.enabled and not cfg.planner.grounding_maps
    with pytest.raises(ValueError, match=r"SuSIE has no grounding module.*grounding.enabled=True"):
        SuSIEConfig.from_preset("cpu-tiny", **{"grounding.enabled": True})
    assert set(METHODS.get("susie").stages) == {"planner", "low-level"}


def test_the_condition_is_the_prompts_text_only(dataset, batch):
    prompt = dataset[0]["prompt"]
    kinds = {kind for kind, _ in prompt["segments"]}
    assert kinds == {"text", "image"}  # the sweep's prompt is multimodal
    text = text_only(prompt)
    assert [p for k, p in text["segments"]] == [p for k, p in prompt["segments"] if k == "text"]
    assert text["assets"] == {}
    policy = make_policy(dataset)
    with pytest.raises(ValueError, match="text-only prompt encoder was given the prompt image"):
        policy.planner.text([prompt])
    assert isinstance(policy.planner.text, PromptEncoder) and policy.planner.text.adapter is None
    tokens, mask = policy.planner.encode_text(batch["prompt"])
    assert tokens.shape[:2] == mask.shape and tokens.shape[-1] == policy.cfg.planner.embed_dim


def test_planner_loss_falls_and_trains_the_text_encoder_with_the_unet(fit, dataset, batch):
    policy = make_policy(dataset)
    module = policy.set_stage("planner")
    text_before = {k: v.clone() for k, v in policy.planner.text.state_dict().items()}
    trainable = {id(p) for p in policy.parameters() if p.requires_grad}
    assert trainable == {id(p) for p in module.parameters()}
    assert {id(p) for p in policy.planner.text.parameters()} <= trainable
    history, info = fit(policy, batch, "planner", 30, ema=True)
    assert history[-1] < 0.8 * history[0], history
    assert "loss_forward" in info and "loss_backward" not in info  # forward generation only
    assert any(not torch.equal(text_before[k], v) for k, v in policy.planner.text.state_dict().items())
    with pytest.raises(ValueError, match=r"SuSIE's stages are \['planner', 'low-level'\]"):
        policy(batch, "align")


def test_act_always_draws_a_subgoal_and_save_load_repeats_it(dataset, tmp_path):
    policy = make_policy(dataset)
    with torch.no_grad():  # an EMA copy apart from the planner, so that which one acts matters
        for p in policy.planner_ema.module.parameters():
            p.add_(0.01 * torch.randn_like(p))
    sample = dataset[0]
    policy.reset(sample["prompt"], obs_of(sample, "0"), seed=3)
    actions = [policy.act(obs_of(sample, f)) for f in ("0", "prev", "cur", "cur", "cur")]
    assert all(isinstance(a, np.ndarray) and a.shape == (6,) and np.isfinite(a).all() for a in actions)
    assert policy.last_info == {"subgoals": 5, "done": False}  # no done signal: a subgoal every call
    subgoal = policy.last_subgoal
    assert subgoal.dtype == torch.uint8 and subgoal.shape == sample["x_cur"].shape

    policy.save_pretrained(tmp_path / "policy")
    loaded = SuSIEPolicy.from_pretrained(tmp_path / "policy")
    assert isinstance(loaded.cfg, SuSIEConfig) and loaded.cfg == policy.cfg
    # a policy of one method is never read as another's: the error names both
    for other, name in ((METHODS.get("vima").policy_class, "VIMA"), (METHODS.get("cotd").policy_class, "CoTDiffusion")):
        with pytest.raises(ValueError, match=rf"config of a SuSIE policy \(SuSIEConfig\), not of {name}"):
            other.from_pretrained(tmp_path / "policy")
    for p in (policy, loaded):
        p.reset(sample["prompt"], obs_of(sample, "0"), seed=3)
    a, b = policy.act(obs_of(sample, "prev")), loaded.act(obs_of(sample, "prev"))
    assert np.array_equal(a, b) and torch.equal(policy.last_subgoal, loaded.last_subgoal)

    capped = make_policy(dataset, **{"inference.max_subgoals": 1})
    capped.reset(sample["prompt"], obs_of(sample, "0"))
    assert capped.act(obs_of(sample, "0")) is not None and capped.act(obs_of(sample, "cur")) is None


def test_trains_as_a_method_and_evaluates_as_its_own_row(sweep_demos, tmp_path):
    run = tmp_path / "susie-run"
    summary = train.main(["--method", "susie", "--data", str(sweep_demos), "--out", str(run), "--preset", "cpu-tiny",
                          "--steps", "2", "--no-progress"])
    assert set(summary) >= {"planner", "low-level"} and "align" not in summary
    assert run_method(run) == "susie"
    assert isinstance(METHODS.get("susie").load(run / POLICY_DIR), SuSIEPolicy)
    with pytest.raises(train.TrainError, match=r"--method susie has no stage 'align'; its stages: \['planner', "
                                               r"'low-level'\]"):
        train.main(["--method", "susie", "--data", str(sweep_demos), "--out", str(tmp_path / "x"), "--preset",
                    "cpu-tiny", "--stage", "align", "--steps", "1", "--no-progress"])
    # the text encoder is trained in the planner stage: its config may not change on --resume
    with pytest.raises(train.TrainError, match=r"prompt_encoder.num_layers: checkpoint \d+, requested 3"):
        train.main(["--method", "susie", "--data", str(sweep_demos), "--out", str(run), "--preset", "cpu-tiny",
                    "--steps", "3", "--resume", "--set", "prompt_encoder.num_layers=3", "--no-progress"])
    # runs of two methods given together: one row each, labelled by the method they were trained with
    relabelled = tmp_path / "relabelled"  # a SuSIE policy in a run that says cotd: refused before any episode
    shutil.copytree(run, relabelled)
    manifest = json.loads((relabelled / "data.json").read_text())
    (relabelled / "data.json").write_text(json.dumps({**manifest, "method": "cotd"}))
    with pytest.raises(PolicyError, match=r"config of a SuSIE policy \(SuSIEConfig\), not of CoTDiffusion"):
        cc.policy_specs([str(relabelled)], ["cotd"])
    other = tmp_path / "cotd-run"
    train.main(["--data", str(sweep_demos), "--out", str(other), "--preset", "cpu-tiny", "--steps", "1", "--no-progress"])
    second = tmp_path / "susie-run2"
    shutil.copytree(run, second)
    policies = cc.policy_specs([str(run), str(other), str(second)], ["cotd"])
    assert sorted((p.spec.label, p.group) for p in policies) == [
        ("cotd:cotd-run", "cotd:cotd-run"), ("susie:susie-run", "susie (2 runs)"), ("susie:susie-run2", "susie (2 runs)")]


def test_takes_another_runs_low_level_head(sweep_demos, tmp_path):
    head_run = tmp_path / "head"
    train.main(["--data", str(sweep_demos), "--out", str(head_run), "--preset", "cpu-tiny", "--stage", "low-level",
                "--steps", "2", "--no-progress"])
    run = tmp_path / "susie"
    args = ["--method", "susie", "--data", str(sweep_demos), "--out", str(run), "--preset", "cpu-tiny", "--steps", "2",
            "--low-level-from", str(head_run), "--no-progress", "--resume"]
    summary = train.main(args)
    assert "planner" in summary and "low-level" not in summary  # taken, not trained
    ours, theirs = (METHODS.get(m).load(r / POLICY_DIR) for m, r in (("susie", run), ("cotd", head_run)))
    assert ours.cfg.low_level == theirs.cfg.low_level
    assert all(torch.equal(v, theirs.low_level.state_dict()[k]) for k, v in ours.low_level.state_dict().items())
    assert json.loads((run / POLICY_DIR / "trained_steps.json").read_text()) == {"low-level": 2, "planner": 2}
    manifest = json.loads((run / "data.json").read_text())
    assert manifest["low_level_from"] == str(head_run.resolve())
    # resumed further: the checkpoint's head is kept, still the source's
    train.main([*args[:args.index("--steps") + 1], "3", *args[args.index("--steps") + 2:]])
    again = METHODS.get("susie").load(run / POLICY_DIR)
    assert all(torch.equal(v, theirs.low_level.state_dict()[k]) for k, v in again.low_level.state_dict().items())
    with pytest.raises(train.TrainError, match="no trained low-level head there"):
        train.main(["--method", "susie", "--data", str(sweep_demos), "--out", str(tmp_path / "x"), "--preset",
                    "cpu-tiny", "--steps", "1", "--low-level-from", str(run / "nowhere"), "--no-progress"])
    with pytest.raises(train.TrainError, match="not with --stage low-level"):
        train.main([*args[:-1], "--stage", "low-level"])
    with pytest.raises(train.TrainError, match=r"stages \['policy'\] have no low-level head"):
        train.main(["--method", "vima", "--data", str(sweep_demos), "--out", str(tmp_path / "v"), "--preset",
                    "cpu-tiny", "--low-level-from", str(head_run), "--no-progress"])
