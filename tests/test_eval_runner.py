"""The closed-loop runner (`eval.runner`), its policies (`eval.policies`) and what a policy sees
of a live env (`eval.interface`), against demonstrations and a tiny trained policy."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from agents import train
from cotd_maniskill.dataset import KeyframeDataset
from eval import runner
from eval.interface import from_primitive, observe, prompt_sample, to_primitive
from eval.policies import Agent, PolicyError, PolicySpec, make_agent, prompt_assets_of
from eval.runner import EvalSetting, SeedOverlapError, check_seeds, read_records, run_episodes, summarize

TASK = "PickInOrderThenRestore-v1"
RES = 32
SEEDS = range(1_000_000, 1_000_003)


@pytest.fixture(autouse=True, scope="module")
def _one_thread(one_torch_thread):
    """Every test here runs on one torch thread (see conftest)."""


@pytest.fixture(scope="module")
def demos(reasoning_demos):
    return reasoning_demos  # at RES


@pytest.fixture(scope="module")
def tiny_run(demos, tmp_path_factory):
    run = tmp_path_factory.mktemp("runner-run") / "run"
    train.main(["--data", str(demos), "--out", str(run), "--preset", "cpu-tiny", "--stage", "all", "--steps", "2",
                "--batch-size", "2", "--no-progress"])
    return run


def test_primitive_round_trip():
    a = np.array([0.1, -0.2, 0.3, -0.05, 0.15, -1.0], dtype=np.float32)
    prim = to_primitive(a)
    assert prim["pose0_position"].shape == (2,) and prim["pose1_rotation"].shape == (1,)
    np.testing.assert_array_equal(from_primitive(prim), a)
    with pytest.raises(ValueError, match="6 finite floats"):
        to_primitive([0.0, 1.0, float("nan"), 0, 0, 0])
    with pytest.raises(ValueError, match="6 finite floats"):
        to_primitive([0.0] * 5)


def test_live_prompt_and_observation_match_the_demonstrations(demos):
    """What the runner gives a policy at reset is what the dataset gave it in training."""
    ds = KeyframeDataset(demos)
    sample = ds[0]
    setting = EvalSetting(TASK, "train", None, RES)
    env = setting.make_env()
    try:
        env.reset(seed=int(sample["seed"]))
        base = env.unwrapped
        views = ds.views
        live = prompt_sample(base, views)
        stored = sample["prompt"]
        assert live["text"] == stored["text"] and live["segments"] == stored["segments"]
        assert live["words"] == stored["words"] and sorted(live["assets"]) == sorted(stored["assets"])
        for name, asset in stored["assets"].items():
            assert torch.equal(live["assets"][name]["rgb"], asset["rgb"]), name
            assert torch.equal(live["assets"][name]["segmentation"], asset["segmentation"]), name
            assert live["assets"][name]["segmentation_ids"] == asset["segmentation_ids"]
        obs = observe(base, views)
        assert obs["rgb"].dtype == torch.uint8 and tuple(obs["rgb"].shape) == (len(views), 3, RES, RES)
        assert torch.equal(obs["rgb"], sample["x0"]) and torch.equal(obs["segmentation"], sample["seg0"])
        assert obs["objects"] == sample["objects"] and obs["end_effector"] == int(sample["end_effector"])
    finally:
        env.close()


def test_oracle_subgoals_with_the_oracle_head_solve_and_match_the_next_frame():
    """The loop itself: the oracle's keyframes as subgoals and its own primitives as actions solve
    the episodes, and each subgoal (rendered in the twin) is the scene the primitive then reaches."""
    spec = PolicySpec("oracle-subgoal", low_level="oracle")
    setting = EvalSetting(TASK, "L1", None, RES)
    env = setting.make_env()
    agent = make_agent(spec, setting.make_env)
    try:
        frames = []
        rec = runner.run_episode(env, agent, spec, setting, SEEDS[0], on_step=frames.append)
        assert rec["success"] and rec["failure"] is None and rec["error"] is None
        assert rec["subgoals"] == rec["primitives"] == rec["horizon"] == len(frames) - 1
        for before, after in zip(frames[:-1], frames[1:]):
            diff = (before["subgoal"].float() - after["obs"].float()).abs()
            assert (diff > 8).float().mean() < 0.01  # the twin reached the same scene
            moved = (before["obs"].float() - after["obs"].float()).abs()
            assert (moved > 8).float().mean() > 0.001  # and the scene did change
        assert frames[-1]["subgoal"] is None and frames[-1]["final"] and not any(f["final"] for f in frames[:-1])
    finally:
        env.close()
        agent.twin.close()


def test_random_policy_fails_and_budget_is_recorded(tmp_path):
    out = tmp_path / "episodes.jsonl"
    recs = run_episodes(PolicySpec("random"), "reasoning", "L1", None, SEEDS, out=out, camera_size=RES, progress=False)
    assert [r["seed"] for r in recs] == list(SEEDS)
    assert sum(r["success"] for r in recs) == 0
    for r in recs:
        assert set(r) == set(runner.EPISODE_FIELDS)
        assert r["primitives"] == r["budget"] and r["failure"] == f"primitive budget {r['budget']} spent"
    assert [r["seed"] for r in read_records(out)] == list(SEEDS)
    s = summarize(recs)
    assert s["episodes"] == 3 and s["successes"] == 0 and s["failures"] == {f"primitive budget {recs[0]['budget']} spent": 3}


def test_resume_skips_recorded_episodes_and_survives_a_torn_line(tmp_path):
    out = tmp_path / "episodes.jsonl"
    spec = PolicySpec("random")
    run_episodes(spec, "reasoning", "L1", None, SEEDS[:2], out=out, camera_size=RES, progress=False)
    with open(out, "a") as f:
        f.write('{"policy": "random", "ta')  # a run killed mid-write
    recs = run_episodes(spec, "reasoning", "L1", None, SEEDS, out=out, camera_size=RES, progress=False)
    assert [r["seed"] for r in recs] == list(SEEDS)
    lines = [json.loads(x) for x in out.read_text().splitlines() if x.startswith("{") and x.endswith("}")]
    assert sorted(r["seed"] for r in lines) == list(SEEDS)  # 2 + 1 new, nothing run twice


class _Crashes(Agent):
    """Raises on its second episode."""

    def __init__(self):
        super().__init__()
        self.episodes = 0

    def reset(self, env, seed):
        super().reset(env, seed)
        self.episodes += 1
        if self.episodes == 2:
            raise RuntimeError("policy exploded")

    def act(self, env):
        return None


def test_a_crashing_policy_is_recorded_not_fatal(monkeypatch):
    monkeypatch.setattr(runner, "make_agent", lambda spec, make_env: _Crashes())
    recs = run_episodes(PolicySpec("random"), "reasoning", "L1", None, SEEDS, camera_size=RES, progress=False)
    assert [r["seed"] for r in recs] == list(SEEDS)
    crashed = [r for r in recs if r["error"]]
    assert len(crashed) == 1 and crashed[0]["seed"] == SEEDS[1]
    assert crashed[0]["failure"] == "error: RuntimeError: policy exploded" and "policy exploded" in crashed[0]["error"]
    others = [r for r in recs if not r["error"]]
    assert all(r["failure"] == "policy said done before success" for r in others)  # rebuilt, went on


def test_cotd_and_learned_head_policies_run(tiny_run, tmp_path):
    for spec in (PolicySpec("cotd", run=str(tiny_run)), PolicySpec("oracle-subgoal", run=str(tiny_run))):
        recs = run_episodes(spec, "reasoning", "L1", None, SEEDS[:1], camera_size=RES, progress=False)
        (r,) = recs
        assert r["error"] is None, r["error"]
        assert r["primitives"] >= 1 or r["failure"] == "policy said done before success"
        assert r["subgoals"] >= 1 or r["failure"] == "policy said done before success"


def test_a_run_acts_on_its_drafted_subgoals_when_told(tiny_run):
    """`--subgoal-from draft`: the loop runs on the drafts of the grounding maps, under its own label."""
    from eval.policies import load_run_policy

    spec = PolicySpec("cotd", run=str(tiny_run), subgoal_from="draft")
    assert spec.label.endswith("[draft]") and PolicySpec("cotd", run=str(tiny_run)).label == spec.label[:-7]
    assert load_run_policy(spec).cfg.inference.subgoal_from == "draft"
    from eval.cli_common import policy_specs

    other = tiny_run.parent / "other"  # a second training seed: the group keeps the [draft] mark
    shutil.copytree(tiny_run, other)
    assert {p.group for p in policy_specs([str(tiny_run), str(other)], ["cotd"], subgoal_from="draft")} == {
        "cotd[draft] (2 runs)"}
    # drafts need the alignment stage and the head, not the planner
    steps = other / "policy" / "trained_steps.json"
    steps.write_text(json.dumps({**json.loads(steps.read_text()), "planner": 0}))
    assert [p.spec.run for p in policy_specs([str(other)], ["cotd"], subgoal_from="draft")] == [str(other)]
    with pytest.raises(Exception, match="no policy to evaluate"):
        policy_specs([str(other)], ["cotd"])
    steps.write_text(json.dumps({**json.loads(steps.read_text()), "align": 0}))
    with pytest.raises(Exception, match="no policy to evaluate"):
        policy_specs([str(other)], ["cotd"], subgoal_from="draft")
    (r,) = run_episodes(spec, "reasoning", "L1", None, SEEDS[:1], camera_size=RES, progress=False)
    assert r["error"] is None, r["error"]
    assert r["primitives"] >= 1 or r["failure"] == "policy said done before success"


def test_a_run_told_never_to_stop_is_labelled_and_loaded_so(tiny_run):
    """`--done-from never`: the override reaches the loaded policy and the label says it."""
    from eval.cli_common import policy_specs
    from eval.policies import load_run_policy

    spec = PolicySpec("cotd", run=str(tiny_run), done_from="never")
    assert spec.label == PolicySpec("cotd", run=str(tiny_run)).label + "[done:never]"
    assert PolicySpec("cotd", run=str(tiny_run), subgoal_from="draft", done_from="never").label.endswith(
        "[draft,done:never]")
    assert load_run_policy(spec).cfg.inference.done_from == "never"
    assert [p.label for p in policy_specs([str(tiny_run)], ["cotd"], done_from="never")] == [spec.label]


def test_training_seeds_are_refused(tiny_run, demos):
    trained = KeyframeDataset(demos).seeds()[TASK]["train"]
    assert json.loads((tiny_run / "data.json").read_text())["seeds"][TASK]["train"] == trained
    with pytest.raises(SeedOverlapError, match=rf"{len(trained)} evaluation seeds .* were training seeds"):
        run_episodes(PolicySpec("cotd", run=str(tiny_run)), "reasoning", "L1", None, trained, progress=False)
    with pytest.raises(ValueError, match="differs from the policy's image size"):
        run_episodes(PolicySpec("cotd", run=str(tiny_run)), "reasoning", "L1", None, SEEDS, camera_size=64)
    with pytest.warns(UserWarning, match=r"never on SweepWithoutExceeding-v1: its results there measure transfer"):
        check_seeds(PolicySpec("cotd", run=str(tiny_run)), "SweepWithoutExceeding-v1", SEEDS)


def test_a_damaged_run_is_refused_before_any_episode_naming_the_file(tiny_run, tmp_path):
    import shutil

    broken = tmp_path / "broken"
    shutil.copytree(tiny_run, broken)
    weights = broken / "policy" / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:100])
    with pytest.raises(PolicyError, match=r"policy/model.safetensors: damaged weights file"):
        PolicySpec("cotd", run=str(broken))
    shutil.copy(tiny_run / "policy" / "model.safetensors", weights)
    (broken / "policy" / "config.json").write_text("{\n  oops")
    with pytest.raises(PolicyError, match=r"policy/config.json: not a readable policy config"):
        PolicySpec("cotd", run=str(broken))
    config = json.loads((tiny_run / "policy" / "config.json").read_text())
    config["low_level"]["a_field_from_other_code"] = 1  # e.g. written by a newer or older version
    (broken / "policy" / "config.json").write_text(json.dumps(config))
    with pytest.raises(PolicyError, match=r"policy/config.json: a config this code cannot read .*"
                                          r"unknown keys \['a_field_from_other_code'\]"):
        PolicySpec("cotd", run=str(broken))


def test_bad_input(tmp_path):
    with pytest.raises(ValueError, match="unknown task 'nope'; valid tasks"):
        run_episodes(PolicySpec("random"), "nope", "L1", None, SEEDS)
    with pytest.raises(ValueError, match=r"unknown level 'L9'; valid: \['train', 'L1', 'L2', 'L3'\]"):
        run_episodes(PolicySpec("random"), "reasoning", "L9", None, SEEDS)
    with pytest.raises(ValueError, match="out of range; valid range"):
        run_episodes(PolicySpec("random"), "reasoning", "L1", 99, SEEDS)
    with pytest.raises(PolicyError, match="unknown policy kind 'vima'; valid"):
        PolicySpec("vima")
    with pytest.raises(PolicyError, match="needs a run directory"):
        PolicySpec("cotd")
    (tmp_path / "empty").mkdir()
    with pytest.raises(PolicyError, match="no trained policy here"):
        PolicySpec("cotd", run=str(tmp_path / "empty"))
    with pytest.raises(PolicyError, match="no such run directory"):
        PolicySpec("cotd", run=str(tmp_path / "missing"))


def test_prompts_are_rendered_as_the_runs_training_data_framed_them(tiny_run, tmp_path):
    spec = PolicySpec("cotd", run=str(tiny_run))
    assert json.loads((tiny_run / "policy" / "config.json").read_text())["data"]["prompt_assets"] == "zoomed"
    assert prompt_assets_of(spec) == "zoomed"
    older = tmp_path / "older"  # a run saved before the field existed: its data were scene-scale
    shutil.copytree(tiny_run, older)
    cfg = json.loads((older / "policy" / "config.json").read_text())
    del cfg["data"]["prompt_assets"]
    (older / "policy" / "config.json").write_text(json.dumps(cfg))
    assert prompt_assets_of(PolicySpec("cotd", run=str(older))) == "scene-scale"
    assert prompt_assets_of(PolicySpec("random")) == "zoomed"
    images = {}
    for style in ("zoomed", "scene-scale"):
        env = EvalSetting(TASK, "L1", None, RES, style).make_env()
        try:
            env.reset(seed=SEEDS[0])
            assert env.unwrapped.prompt_assets == style
            asset = prompt_sample(env.unwrapped, ("top",))["assets"]["object"]
            images[style] = int(np.isin(asset["segmentation"], list(asset["segmentation_ids"])).sum())
        finally:
            env.close()
    assert images["zoomed"] > 10 * images["scene-scale"] > 0, images
