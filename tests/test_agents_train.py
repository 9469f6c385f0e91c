"""CoTDiffusion as one policy and its trainer (`agents.config`'s `CoTDiffusionConfig`,
`agents.policy`, `agents.train`) at the `cpu-tiny` preset, on 32 px SweepWithoutExceeding
demonstrations generated once for the module (3 episodes, 4 keyframe samples)."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from agents import low_level as low_level_module
from agents import planner as planner_module
from agents import train
from agents.config import (CoTDiffusionConfig, LowLevelConfig, OptimConfig, PlannerConfig, config_diff,
                           parse_overrides)
from agents.planner import make_optimizer
from agents.policy import STAGE_PART, CoTDiffusionPolicy
from cotd_maniskill.dataset import KeyframeDataset, collate

ROOT = Path(__file__).parents[1]


@pytest.fixture(autouse=True, scope="module")
def _one_thread(one_torch_thread):
    """Every test here runs on one torch thread (see conftest)."""


@pytest.fixture(scope="module")
def demos(sweep_demos) -> Path:
    return sweep_demos


@pytest.fixture(scope="module")
def dataset(demos) -> KeyframeDataset:
    return KeyframeDataset(demos)


@pytest.fixture(scope="module")
def batch(dataset) -> dict:
    return collate([dataset[i] for i in range(len(dataset))])


def tiny_config(dataset, **overrides) -> CoTDiffusionConfig:
    return CoTDiffusionConfig.from_preset("cpu-tiny", **overrides).for_data(dataset.files[0].obs_res, dataset.views)


def test_dataset_actions_are_the_samples_actions(dataset, batch):
    """What the trainer fits the action normaliser on (read without decoding images)."""
    assert torch.equal(dataset.actions(), batch["action"])


def make_policy(dataset, seed=0, **overrides) -> CoTDiffusionPolicy:
    torch.manual_seed(seed)
    policy = CoTDiffusionPolicy(tiny_config(dataset, **overrides))
    policy.low_level.normalizer.fit(dataset.actions())
    return policy


def obs_of(sample: dict, frame: str = "prev") -> dict:
    key = {"0": ("x0", "seg0"), "prev": ("x_prev", "seg_prev"), "cur": ("x_cur", "seg_cur")}[frame]
    return {"rgb": sample[key[0]], "segmentation": sample[key[1]], "end_effector": int(sample["end_effector"]),
            "objects": sample["objects"]}


def run_train(data, out, *args) -> dict:
    return train.main(["--data", str(data), "--out", str(out), "--no-progress", *map(str, args)])


def losses(run: Path, stage: str) -> list[float]:
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    return [r["loss"] for r in records if r["stage"] == stage]


# ------------------------------------------------------------------------------------ config
def test_one_config_with_dotted_overrides_and_named_mismatches(dataset):
    cfg = CoTDiffusionConfig.from_preset("cpu-tiny", **parse_overrides(
        ["planner.guidance_scale=3.0", "low_level.head=dp", "planner.optim.lr=3e-4", "inference.max_subgoals=none",
         "planner.attention_levels=false,true"]))
    assert (cfg.planner.guidance_scale, cfg.low_level.head, cfg.planner.optim.lr) == (3.0, "dp", 3e-4)
    assert cfg.planner.optim.warmup_steps == 10  # a nested override changes only its field
    assert cfg.planner.prediction_type == "sample" and cfg.alignment.optim.batch_size == 8
    assert CoTDiffusionConfig.from_json(cfg.to_json()) == cfg
    # the part configs are the ones the modules use
    assert planner_module.PlannerConfig is PlannerConfig and low_level_module.LowLevelConfig is LowLevelConfig
    assert planner_module.OptimConfig is OptimConfig
    with pytest.raises(ValueError, match=r"planner has no field 'guidanc'.*guidance_scale"):
        parse_overrides(["planner.guidanc=3"])
    with pytest.raises(ValueError, match=r"planner.optim.lr='fast': not a valid float"):
        parse_overrides(["planner.optim.lr=fast"])
    with pytest.raises(ValueError, match=r"task_mix.*\['proportional', 'equal'\].*'even'"):
        CoTDiffusionConfig.from_preset("cpu-tiny", **{"data.task_mix": "even"})
    with pytest.raises(ValueError, match=r"prompt_assets.*\['zoomed', 'scene-scale'\].*'cropped'"):
        CoTDiffusionConfig.from_preset("cpu-tiny", **{"data.prompt_assets": "cropped"})
    # a config saved before the field existed reads as the style of its time
    saved = CoTDiffusionConfig.from_preset("cpu-tiny").to_dict()
    del saved["data"]["prompt_assets"]
    assert CoTDiffusionConfig.from_dict(saved).data.prompt_assets == "scene-scale"
    assert CoTDiffusionConfig.from_preset("cpu-tiny").for_data(32, ("top",), prompt_assets="zoomed").data.prompt_assets \
        == "zoomed"
    with pytest.raises(ValueError, match=r"embed_dim differs: .*planner\.embed_dim=64"):
        CoTDiffusionConfig.from_preset("cpu-tiny", **{"planner.embed_dim": 64})
    with pytest.raises(ValueError, match=r"image_size differs: data\.image_size=64, planner\.image_size=32"):
        CoTDiffusionConfig.from_preset("cpu-tiny").for_data(64, ("front", "top"), keep={"planner.image_size"})
    with pytest.raises(ValueError, match=r"top-view-maps reads the top view"):
        CoTDiffusionConfig.from_preset("cpu-small").for_data(32, ("front",))
    with pytest.raises(ValueError, match=r"grounding.top_view_index=1 must name the 'top' view"):
        CoTDiffusionConfig.from_preset("cpu-small", **{"low_level.encoder": "conv-keypoints"}).for_data(32, ("front",))
    adapted = CoTDiffusionConfig.from_preset("cpu-small", **{
        "low_level.encoder": "conv-keypoints", "grounding.enabled": False, "planner.grounding_maps": False,
        "inference.done_from": "progress_head"}).for_data(32, ("front",))
    assert {adapted.get(p) for p in adapted.AGREEMENT["image_size"]} == {32}
    assert {adapted.get(p) for p in adapted.AGREEMENT["num_views"]} == {1}
    assert config_diff(cfg.to_dict(), cfg.with_overrides(**{"low_level.head": "gcbc"}).to_dict()) == [
        ("low_level.head", "dp", "gcbc")]


def test_repeated_set_flags_add_up():
    # each --set adds its overrides: a second one must not silently replace the first
    args = train.parse_args(["--set", "alignment.optim.total_steps=500", "planner.guidance_scale=2",
                              "--set", "planner.optim.total_steps=800"])
    assert args.set == ["alignment.optim.total_steps=500", "planner.guidance_scale=2", "planner.optim.total_steps=800"]
    assert train.parse_args([]).set == []


def test_agents_never_import_tasks():
    for path in sorted((ROOT / "agents").rglob("*.py")):
        assert not re.search(r"^\s*(from|import)\s+tasks\b", path.read_text(), re.M), path.name


# ------------------------------------------------------------------------------------ stages
@pytest.mark.parametrize("stage, head", [("align", "gcbc"), ("planner", "gcbc"), ("low-level", "gcbc"),
                                         ("low-level", "dp")])
def test_each_stage_loss_falls(dataset, batch, stage, head):
    policy = make_policy(dataset, **{"low_level.head": head})
    module = policy.set_stage(stage)
    trainable = {id(p) for p in policy.parameters() if p.requires_grad}
    assert trainable == {id(p) for p in module.parameters()}  # only the stage's module trains
    optimizer = make_optimizer(module, policy.cfg.get(f"{STAGE_PART[stage]}.optim"))
    policy.train()
    history = []
    for _ in range(15):  # the loss is at most 26 % of the first there (at most 13 % after 30 steps)
        torch.manual_seed(0)  # the same noise and timesteps every step: the loss follows the weights
        loss, info = policy(batch, stage)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if stage == "planner":
            policy.update_ema()
        history.append(loss.item())
    assert history[-1] < 0.8 * history[0], history
    if stage == "planner":
        assert set(info) >= {"loss_forward", "loss_backward"}
        assert not torch.equal(policy.planner_ema.module.null_token, policy.planner.null_token)


def test_low_level_stage_reads_the_segmentation_its_augmentations_need(dataset):
    """The low-level stage's samples carry both segmentations and the object table, and a head
    with every segmentation augmentation on trains on them (changing the images it sees)."""
    fields = CoTDiffusionPolicy.STAGE_FIELDS["low-level"]
    samples = dataset.with_fields(**fields)
    batch = collate([samples[i] for i in range(len(samples))])
    assert {"seg_prev", "seg_cur", "objects"} <= set(batch)
    on = {"low_level.object_colour_augment": 1.0, "low_level.stack_augment": 1.0,
          "low_level.turn_in_place_augment": 1.0}
    policy = make_policy(dataset, **on)
    policy.set_stage("low-level")
    policy.train()
    seen = []
    head_loss = policy.low_level.head.loss
    policy.low_level.head.loss = lambda obs, goal, *a, **k: seen.append((obs, goal)) or head_loss(obs, goal, *a, **k)
    loss, _ = policy(batch, "low-level", generator=torch.Generator().manual_seed(0))
    assert torch.isfinite(loss)
    obs, goal = seen[0]
    assert not torch.equal(obs, batch["x_prev"]) and not torch.equal(goal, batch["x_cur"])


def test_planner_stage_leaves_the_alignment_module_alone(dataset, batch):
    policy = make_policy(dataset)
    before = {k: v.clone() for k, v in policy.alignment.state_dict().items()}
    module = policy.set_stage("planner")
    optimizer = make_optimizer(module, policy.cfg.planner.optim)
    policy.train()
    loss, _ = policy(batch, "planner")
    loss.backward()
    optimizer.step()
    assert all(p.grad is None for p in policy.alignment.parameters())
    assert all(torch.equal(before[k], v) for k, v in policy.alignment.state_dict().items())


# ------------------------------------------------------------------------------------ policy
def done_bias(policy: CoTDiffusionPolicy) -> torch.Tensor:
    """The bias of the done logit of the head `inference.done_from` names."""
    if policy.cfg.inference.done_from == "grounding":
        return policy.alignment.grounding.done_out[-1].bias
    return policy.alignment.progress_head.net[-1].bias


@pytest.mark.parametrize("done_from", ["grounding", "progress_head"])
def test_reset_and_act_give_an_action_then_stop_when_done(dataset, done_from):
    policy = make_policy(dataset, **{"inference.done_from": done_from})
    sample = dataset[0]
    bias = done_bias(policy)
    with torch.no_grad():
        bias[0] = -50.0  # not done
    policy.reset(sample["prompt"], obs_of(sample, "0"))
    action = policy.act(obs_of(sample, "prev"))
    assert isinstance(action, np.ndarray) and action.shape == (6,) and action.dtype == np.float32
    assert np.isfinite(action).all()
    subgoal = policy.last_subgoal
    assert subgoal.dtype == torch.uint8 and subgoal.shape == sample["x_cur"].shape
    assert 0 <= policy.last_info["done_prob"] < 0.5 and policy.last_info["subgoals"] == 1
    with torch.no_grad():
        bias[0] = 50.0  # the head says the chain is done
    assert policy.act(obs_of(sample, "cur")) is None and policy.last_info["done"]
    policy.reset(sample["prompt"], obs_of(sample, "0"))  # done is not taken before min_subgoals (1)
    assert policy.act(obs_of(sample, "0")) is not None and policy.last_info["done_prob"] > 0.5
    assert policy.act(obs_of(sample, "cur")) is None
    with pytest.raises(ValueError, match=r"obs\['rgb'\] must be uint8 \(2, 3, 32, 32\)"):
        policy.act({**obs_of(sample), "rgb": sample["x_cur"][:1]})


def test_a_loop_told_never_to_stop_acts_whatever_its_done_heads_say(dataset):
    policy = make_policy(dataset, **{"inference.done_from": "never"})
    sample = dataset[0]
    with torch.no_grad():  # both heads certain the chain is done
        policy.alignment.progress_head.net[-1].bias[0] = 50.0
        policy.alignment.grounding.done_out[-1].bias[0] = 50.0
    policy.reset(sample["prompt"], obs_of(sample, "0"))
    for frame in ("prev", "cur", "cur"):
        assert policy.act(obs_of(sample, frame)) is not None and not policy.last_info["done"]
    assert policy.last_info["done_prob"] > 0.5 and policy.last_info["subgoals"] == 3
    capped = make_policy(dataset, **{"inference.done_from": "never", "inference.max_subgoals": 1})
    capped.reset(sample["prompt"], obs_of(sample, "0"))
    assert capped.act(obs_of(sample, "prev")) is not None and capped.act(obs_of(sample, "cur")) is None


def test_act_does_not_repeat_a_pick_that_moved_nothing(dataset):
    """The scene unchanged after an action (the primitive failed): the next pick is elsewhere;
    a changed scene forgets the failed picks."""
    policy = make_policy(dataset)
    with torch.no_grad():
        done_bias(policy)[0] = -50.0
    sample = dataset[0]
    policy.reset(sample["prompt"], obs_of(sample, "0"))
    first = policy.act(obs_of(sample, "prev"))
    second = policy.act(obs_of(sample, "prev"))
    assert np.linalg.norm(second[:2] - first[:2]) > policy.cfg.low_level.failed_pick_radius_m
    assert len(policy._loop["failed_picks"].picks) == 1
    moved = obs_of(sample, "prev")
    moved["rgb"] = moved["rgb"].clone()
    moved["rgb"][:, :, 10:14, 10:14] = 255 - moved["rgb"][:, :, 10:14, 10:14]  # something moved
    assert policy.act(moved) is not None
    assert policy._loop["failed_picks"].picks == []


def test_act_stops_after_max_subgoals_and_repeats_with_the_seed(dataset):
    policy = make_policy(dataset, **{"inference.max_subgoals": 1})
    with torch.no_grad():
        done_bias(policy)[0] = -50.0
    sample = dataset[0]
    runs = []
    for _ in range(2):
        policy.reset(sample["prompt"])  # x_0 = the first observation given to act
        runs.append((policy.act(obs_of(sample, "0")), policy.last_subgoal.clone()))
        assert policy.act(obs_of(sample, "cur")) is None
    assert np.array_equal(runs[0][0], runs[1][0]) and torch.equal(runs[0][1], runs[1][1])


def test_save_then_load_gives_identical_outputs(dataset, batch, tmp_path):
    policy = make_policy(dataset, **{"low_level.head": "dp"})
    with torch.no_grad():  # weights away from their initialisation, the EMA copy apart from the planner
        for p in policy.parameters():
            p.add_(0.01 * torch.randn_like(p))
        policy.update_ema()
        policy.alignment.progress_head.net[-1].bias[0] = -50.0
    path = policy.save_pretrained(tmp_path / "policy")
    assert {p.name for p in path.iterdir()} == {"config.json", "model.safetensors", "tokenizer", "samplers.json",
                                                "normalizer.json"}
    saved = json.loads((path / "config.json").read_text())
    assert saved.pop("config_class") == "CoTDiffusionConfig"  # what load checks: a policy of its own method
    assert saved == json.loads(json.dumps(policy.cfg.to_dict()))
    weights = load_file(str(path / "model.safetensors"))
    assert torch.equal(weights["low_level.normalizer.scale"], policy.low_level.normalizer.scale)
    loaded = CoTDiffusionPolicy.from_pretrained(path)
    assert loaded.cfg == policy.cfg
    for stage in ("align", "planner", "low-level"):
        outs = []
        for model in (policy.eval(), loaded.eval()):
            torch.manual_seed(1)
            with torch.no_grad():
                outs.append(model(batch, stage)[0])
        assert torch.equal(outs[0], outs[1]), stage
    sample = dataset[1]
    acts = []
    for model in (policy, loaded):
        model.reset(sample["prompt"], obs_of(sample, "0"), seed=3)
        acts.append((model.act(obs_of(sample, "prev")), model.last_subgoal))
    assert np.array_equal(acts[0][0], acts[1][0]) and torch.equal(acts[0][1], acts[1][1])


# ------------------------------------------------------------------------------------ trainer
def test_resume_gives_the_same_losses_as_an_uninterrupted_run(demos, tmp_path):
    common = ["--stage", "planner", "--batch-size", 3, "--save-every", 100]
    with pytest.warns(UserWarning, match="planner on an untrained alignment module"):
        run_train(demos, tmp_path / "straight", *common, "--steps", 6)
    with pytest.warns(UserWarning, match="untrained alignment"):
        run_train(demos, tmp_path / "resumed", *common, "--steps", 3)
    state = torch.load(tmp_path / "resumed" / "checkpoint" / "training_state.pt", weights_only=False)
    assert (state["step"], state["epoch"], state["position"]) == (3, 1, 3)  # stopped within an epoch
    run_train(demos, tmp_path / "resumed", *common, "--steps", 6, "--resume")
    straight, resumed = losses(tmp_path / "straight", "planner"), losses(tmp_path / "resumed", "planner")
    assert len(straight) == 6 and resumed == straight
    a, b = (load_file(str(tmp_path / r / "policy" / "model.safetensors")) for r in ("straight", "resumed"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)  # EMA copy included


def test_a_stage_not_trained_yet_may_be_reconfigured_on_resume(demos, tmp_path):
    run = tmp_path / "run"
    run_train(demos, run, "--stage", "align", "--steps", 2)
    aligned = load_file(str(run / "checkpoint" / "model.safetensors"))
    # the head and the planner are not trained yet: their architecture may change; the head,
    # which stands on neither, may come before the planner
    run_train(demos, run, "--stage", "low-level", "--steps", 2, "--resume", "--low-level", "dp",
              "--set", "low_level.encoder=cross-attention")
    # a planner run cut off before its first checkpoint left records; the resume redoes them once
    with (run / "metrics.jsonl").open("a") as fh:
        fh.write(json.dumps({"stage": "planner", "step": 1, "loss": -1.0}) + "\n")
    run_train(demos, run, "--stage", "planner", "--steps", 2, "--resume", "--low-level", "dp", "--set",
              "low_level.encoder=cross-attention", "planner.target=image", "planner.layers_per_block=2")
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [(r["stage"], r["step"]) for r in records] == [("align", 1), ("align", 2), ("low-level", 1),
                                                          ("low-level", 2), ("planner", 1), ("planner", 2)]
    assert all(r["loss"] >= 0 for r in records)
    policy = CoTDiffusionPolicy.from_pretrained(run / "policy")
    assert policy.cfg.planner.target == "image" and policy.cfg.planner.layers_per_block == 2
    assert (policy.cfg.low_level.head, policy.cfg.low_level.encoder) == ("dp", "cross-attention")
    state = policy.state_dict()
    assert all(torch.equal(state[k], v) for k, v in aligned.items() if k.startswith("alignment."))
    # ... but not once trained
    with pytest.raises(train.TrainError, match=r"(?s)does not match.*planner\.target: checkpoint 'image', "
                                                r"requested 'residual'"):
        run_train(demos, run, "--stage", "planner", "--steps", 3, "--resume", "--low-level", "dp", "--set",
                  "low_level.encoder=cross-attention", "planner.layers_per_block=2")


def test_bad_inputs_give_clear_errors(demos, tmp_path, monkeypatch):
    (tmp_path / "empty").mkdir()
    with pytest.raises(train.TrainError, match=r"--data .*empty.*no demonstration files"):
        run_train(tmp_path / "empty", tmp_path / "run0", "--steps", 1)
    run = tmp_path / "run"
    run_train(demos, run, "--stage", "low-level", "--steps", 2)
    with pytest.raises(train.TrainError, match=r"already has a checkpoint.*--resume"):
        run_train(demos, run, "--stage", "low-level", "--steps", 2)
    with pytest.raises(train.TrainError, match=r"(?s)does not match.*low_level\.head: checkpoint 'gcbc', requested 'dp'"):
        run_train(demos, run, "--stage", "low-level", "--steps", 4, "--resume", "--low-level", "dp")
    planner_run = tmp_path / "planner-run"
    with pytest.warns(UserWarning, match="untrained alignment"):
        run_train(demos, planner_run, "--stage", "planner", "--steps", 2)
    with pytest.raises(train.TrainError, match=r"(?s)2 field\(s\) differ.*planner\.layers_per_block.*planner\.p_uncond"):
        run_train(demos, planner_run, "--stage", "planner", "--steps", 3, "--resume", "--set",
                  "planner.guidance_scale=3.0", "planner.change_weight=5", "planner.p_uncond=0.2",
                  "planner.layers_per_block=2")
    # the loss weight is not part of the model: a fine-tune may change it
    tuned = run_train(demos, planner_run, "--stage", "planner", "--steps", 3, "--resume", "--set", "planner.change_weight=5")
    assert tuned["planner"]["steps"] == 3 and not tuned["planner"].get("skipped")
    with pytest.raises(train.TrainError, match=r"cannot train align further \(0 steps\) after planner"):
        run_train(demos, planner_run, "--stage", "align", "--steps", 2, "--resume")
    with pytest.raises(train.TrainError, match=r"invalid config: .*embed_dim differs.*planner\.embed_dim=64"):
        run_train(demos, tmp_path / "run1", "--steps", 1, "--set", "planner.embed_dim=64")

    def nan_loss(self, batch, stage, generator=None):
        return self.planner.null_token.sum() * float("nan"), {}

    monkeypatch.setattr(CoTDiffusionPolicy, "forward", nan_loss)
    with pytest.raises(train.TrainError, match=r"stage align, step 1: the loss is nan"):
        run_train(demos, tmp_path / "run2", "--stage", "align", "--steps", 2)


def test_cli_runs_every_stage_end_to_end(demos, tmp_path, dataset, capsys):
    """The command's entry point (`agents.train.cli`, what `python -m agents.train` runs) in this
    process: `python -m agents.train` itself runs in a subprocess in tests/test_agents_bench.py."""
    run = tmp_path / "run"
    argv = ["--data", str(demos), "--out", str(run), "--stage", "all", "--steps", "2", "--batch-size", "2",
            "--low-level", "dp", "--workers", "1", "--no-progress", "--set", "inference.sampling_steps=2"]
    returncode = train.cli(argv)
    proc = capsys.readouterr()
    assert returncode == 0, proc.err[-3000:]
    assert re.search(r"align: 2 steps.*\nplanner: 2 steps.*\nlow-level: 2 steps", proc.out), proc.out
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [(r["stage"], r["step"]) for r in records] == [(s, i) for s in ("align", "planner", "low-level")
                                                          for i in (1, 2)]
    assert all(r["step_s"] >= r["data_wait_s"] >= 0 for r in records), records
    assert re.search(r"agents.train: align: data wait [\d.]+% of step time", proc.err), proc.err[-3000:]
    assert list((run / "tensorboard").glob("events.out.tfevents.*")), "no TensorBoard event file"
    manifest = json.loads((run / "data.json").read_text())
    assert manifest["seeds"] == KeyframeDataset(demos).seeds() and manifest["samples"] == len(dataset)
    policy = CoTDiffusionPolicy.from_pretrained(run / "policy")
    assert policy.cfg.low_level.head == "dp" and bool(policy.low_level.normalizer.fitted)
    sample = dataset[0]
    policy.reset(sample["prompt"], obs_of(sample, "0"))
    action = policy.act(obs_of(sample, "prev"))
    assert action is None or action.shape == (6,)
    # a second invocation with --resume finds every stage done and trains nothing
    again = run_train(demos, run, "--stage", "all", "--steps", 2, "--batch-size", 2, "--low-level", "dp",
                      "--resume", "--set", "inference.sampling_steps=2")
    assert all(again[s].get("skipped") for s in ("align", "planner", "low-level"))


@pytest.mark.parametrize("native", [True, False])
def test_bf16_on_a_cpu_without_native_bf16_is_warned_about(monkeypatch, capsys, native):
    from types import SimpleNamespace

    from agents.train import warn_if_bf16_is_emulated
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: native)
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False)
    for precision in ("bf16", "no"):
        warn_if_bf16_is_emulated(SimpleNamespace(device=torch.device("cpu"), mixed_precision=precision))
    assert ("emulated" in capsys.readouterr().err) == (not native)


def test_low_level_errors_and_their_benchmark_table(dataset, demos, tmp_path, capsys):
    """`agents.low_level_metrics` on the (sweep) demonstrations: one error per sample, pushes
    have no turn; `python -m agents.bench low-level` prints the table from a saved policy."""
    from agents import bench
    from agents.low_level_metrics import primitive_errors, summarize

    policy = make_policy(dataset)
    errors = primitive_errors(policy.low_level, dataset)
    assert all(len(v) == len(dataset) for v in errors.values())
    assert errors["is_push"].all() and np.isnan(errors["turn_deg"]).all()
    summary = summarize(errors)
    assert summary["samples"] == len(dataset) and 0 <= summary["both_within_2cm"] <= summary["pick_within_2cm"] <= 1
    policy.save_pretrained(tmp_path / "policy")
    results = bench.main(["low-level", "--run", str(tmp_path), "--data", str(demos)])
    assert list(results) == ["SweepWithoutExceeding-v1 train"]
    assert results["SweepWithoutExceeding-v1 train"]["pick_median_cm"] == pytest.approx(summary["pick_median_cm"])
    assert "gcbc on top-view-maps" in capsys.readouterr().out


def test_turn_errors_count_modulo_the_picked_objects_symmetry():
    from agents.low_level_metrics import picked_symmetry, turn_error_deg
    from cotd_maniskill.top_view import table_to_pixel

    action = torch.tensor([[-0.1, 0.1, 0.0, 0.0, -0.2, 0.5]] * 4)
    seg = torch.zeros(4, 2, 32, 32, dtype=torch.int32)
    r, c = table_to_pixel(action[0, 0:2].double(), 32).round().long().tolist()
    seg[:3, 1, r, c] = torch.tensor([7, 8, 9], dtype=torch.int32)
    objects = [{7: {"shape": "star"}}, {8: {"shape": "bowl"}}, {9: {"shape": "letter_T"}}, {}]
    symmetry = picked_symmetry({"seg_prev": seg, "objects": objects}, action, top=1)
    assert symmetry.tolist() == [5, 0, 1, 1]  # a star, a bowl, a T, nothing known there
    pred = action.clone()
    pred[:, 5] += math.radians(72 + 3)  # a fifth of a turn and 3 degrees more
    assert turn_error_deg(pred, action, symmetry).tolist() == pytest.approx([3, 0, 75, 75], abs=1e-3)


def test_a_prompt_with_words_the_tokenizer_never_saw_is_warned_about_not_refused(dataset):
    policy = make_policy(dataset)
    sample = dataset[0]
    prompt = {**sample["prompt"], "segments": [("text", "Zorble the blicket.")] + list(sample["prompt"]["segments"])}
    with pytest.warns(UserWarning, match=r"never saw in training: \['Zorble', 'blicket'\]"):
        policy.reset(prompt, obs_of(sample, "0"))
    assert policy.act(obs_of(sample, "prev")) is None or policy.last_subgoal is not None
