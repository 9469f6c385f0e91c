"""SuSIE + sub-prompts (`agents.baselines.susie_subprompts`): the demos' step-wise sub-prompts,
the condition they give, the loss, the closed loop with the task's own sub-prompt, training as a
registered method, and older demos without sub-prompts refused (cpu-tiny, the session's sweep demos)."""

from __future__ import annotations

import json
import shutil

import h5py
import pytest
import torch

from agents import train
from agents.baselines.susie_subprompts import SuSIESubpromptsConfig, SuSIESubpromptsPolicy, text_prompt
from agents.methods import METHODS
from agents.runs import POLICY_DIR, run_method
from cotd_maniskill.dataset import KeyframeDataset, collate
from eval.policies import CoTDiffusionAgent
from tasks.oracle import make_task_env


@pytest.fixture(autouse=True, scope="module")
def _one_thread(one_torch_thread):
    """Every test here runs on one torch thread (see conftest)."""


@pytest.fixture(scope="module")
def dataset(sweep_demos) -> KeyframeDataset:
    return KeyframeDataset(sweep_demos)


def make_policy(dataset, seed=0) -> SuSIESubpromptsPolicy:
    torch.manual_seed(seed)
    cfg = SuSIESubpromptsConfig.from_preset("cpu-tiny").for_data(dataset.files[0].obs_res, dataset.views)
    policy = SuSIESubpromptsPolicy(cfg)
    policy.low_level.normalizer.fit(dataset.actions())
    return policy


def test_every_keyframe_has_its_stored_sub_prompt(dataset):
    texts, missing = dataset.subprompts()
    assert missing == [] and texts
    for i in range(len(dataset)):
        sample = dataset[i]
        with h5py.File(sample["file"]) as h5:
            stored = json.loads(h5[sample["traj"]].attrs["subprompts"])
        assert len(stored) == int(sample["horizon"]) and sample["subprompt"] == stored[int(sample["step"]) - 1]
        # it names the block the step sweeps, and where it goes
        blocks = [f"the {o['texture']} {o['shape']}".replace("_", " ") for o in sample["objects"].values()
                  if o["role"] in ("target", "distractor")]
        assert sample["subprompt"].startswith("sweep ") and any(b in sample["subprompt"] for b in blocks)
        assert "three sided rectangle" in sample["subprompt"]


def test_the_condition_is_the_steps_sub_prompt_and_the_loss_falls(fit, dataset):
    batch = collate([dataset[i] for i in range(len(dataset))])
    policy = make_policy(dataset)
    assert METHODS.get("susie-subprompts").stages == ("planner", "low-level")
    assert not policy.STAGE_FIELDS["planner"]["prompt"]  # the multimodal prompt is not read
    history, _ = fit(policy, batch, "planner", 30)
    assert history[-1] < 0.8 * history[0], history
    # a different sub-prompt is a different condition
    a, _ = policy.planner.text([text_prompt(batch["subprompt"][0])])
    b, _ = policy.planner.text([text_prompt("put the red heart into the green bowl")])
    assert not torch.allclose(a.mean(1), b.mean(1))
    with pytest.raises(ValueError, match="without a sub-prompt"):
        policy({**batch, "subprompt": [None] * len(batch["subprompt"])}, "planner")


def test_the_closed_loop_reads_the_tasks_sub_prompt(dataset):
    policy = make_policy(dataset)
    sample = dataset[0]
    obs = {"rgb": sample["x_prev"], "segmentation": sample["seg_prev"], "end_effector": 1, "objects": {}}
    policy.reset(sample["prompt"], obs, seed=0)
    with pytest.raises(KeyError, match=r"obs\['subprompt'\]"):
        policy.act(obs)
    assert policy.act({**obs, "subprompt": None}) is None  # the task has no step left
    env = make_task_env("SweepWithoutExceeding-v1", camera_size=dataset.files[0].obs_res)
    try:
        env.reset(seed=5)
        base = env.unwrapped
        expected = base.subprompt()
        assert expected.startswith("sweep ")
        agent = CoTDiffusionAgent(policy)
        agent.reset(env, seed=5)
        action = agent.act(env)
        assert set(action) >= {"pose0_position", "pose1_position"} and agent.last_subgoal is not None
        with torch.no_grad():
            want, _ = policy.acting_planner.text([text_prompt(expected)])
        assert torch.equal(policy._loop["cond"], want)
    finally:
        env.close()


def test_trains_as_a_method_and_refuses_demos_without_sub_prompts(sweep_demos, tmp_path):
    run = tmp_path / "run"
    summary = train.main(["--method", "susie-subprompts", "--data", str(sweep_demos), "--out", str(run),
                          "--preset", "cpu-tiny", "--steps", "2", "--no-progress"])
    assert set(summary) >= {"planner", "low-level"} and run_method(run) == "susie-subprompts"
    loaded = METHODS.get("susie-subprompts").load(run / POLICY_DIR)
    assert isinstance(loaded, SuSIESubpromptsPolicy)
    vocab = loaded.prompt_tokenizer.get_vocab()  # the tokenizer learnt the sub-prompts' words
    assert {"\u2581sweep", "\u2581rectangle", "\u2581near"} <= set(vocab)

    old = tmp_path / "old-demos"
    shutil.copytree(sweep_demos, old)
    for path in old.glob("*.h5"):
        with h5py.File(path, "a") as h5:
            for traj in h5:
                del h5[traj].attrs["subprompts"]
    assert KeyframeDataset(old).subprompts() == ([], [str(p) for p in sorted(old.glob("*.h5"))])
    with pytest.raises(ValueError, match=r"store none .*python -m cotd_maniskill.gen_demos"):
        train.main(["--method", "susie-subprompts", "--data", str(old), "--out", str(tmp_path / "x"),
                    "--preset", "cpu-tiny", "--steps", "1", "--no-progress"])
