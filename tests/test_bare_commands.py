"""The commands a new user types, in sequence, each on its defaults: `cotd_maniskill.gen_demos`
writes data/demos, `agents.train` reads it and writes a new run under runs/, `eval.horizon_sweep`
finds that run, its tasks and a few sizes; and a task known only to its demonstrations (a prompt
with new words) trains and acts, its words tokens of the run's tokenizer.

Sizes and step counts are cut down (32 px, 2 episodes, 2 steps a stage); the defaults chained
are those of the bare commands."""

from __future__ import annotations

import contextlib
import io
import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest

from agents import train
from agents.policy import CoTDiffusionPolicy
from agents.runs import latest_run
from agents.tokenizer import build_prompt_tokenizer, corpus_lines, load_tokenizer
from cotd_maniskill import gen_demos
from cotd_maniskill.dataset import KeyframeDataset
from eval import horizon_sweep

RES = 32
TASK = "PickInOrderThenRestore-v1"
STEPS = ["--steps", "2", "--batch-size", "2", "--no-progress"]


@pytest.fixture(autouse=True, scope="module")
def _one_thread(one_torch_thread):
    """Every test here runs on one torch thread (see conftest)."""


@pytest.fixture(scope="module")
def home(tmp_path_factory) -> tuple[Path, str]:
    """A working directory in which gen_demos ran with its default --out; and what it printed."""
    home = tmp_path_factory.mktemp("home")
    printed = io.StringIO()
    with pytest.MonkeyPatch.context() as mp, contextlib.redirect_stdout(printed):
        mp.chdir(home)
        gen_demos.main(["--task", "reasoning", "--num-episodes", "2", "--obs-res", str(RES)])
    return home, printed.getvalue()


def test_the_three_commands_chain_on_their_defaults(home, tmp_path, monkeypatch, capsys):
    root, gen_printed = home
    work = tmp_path / "work"
    shutil.copytree(root, work)
    monkeypatch.chdir(work)
    assert "gen_demos: defaults: --out data/demos" in gen_printed
    assert (work / "data" / "demos" / TASK).is_dir()

    with pytest.raises(FileNotFoundError, match="no trained run under runs/"):
        horizon_sweep.main(["--no-progress"])

    train.main(["--low-level", "dp", *STEPS])
    err = capsys.readouterr().err
    line = next(s for s in err.splitlines() if s.startswith("agents.train: defaults:"))
    assert "--method cotd --preset cpu-tiny --data data/demos --out runs/cotd-" in line
    run = latest_run()
    assert run.parent == Path("runs") and run.name.startswith("cotd-") and line.endswith(str(run))
    manifest = json.loads((run / "data.json").read_text())
    assert manifest["method"] == "cotd" and list(manifest["seeds"]) == [TASK]
    assert json.loads((run / "policy" / "config.json").read_text())["low_level"]["head"] == "dp"

    # the bare sweep's choices: the latest run, its data's task, 3 sizes, 5 episodes, out in the run
    args = horizon_sweep.build_parser().parse_args([])
    sizes, outs, chosen = horizon_sweep.resolve_defaults(args)
    assert args.run == [str(run)] and args.task == [TASK] and args.episodes == horizon_sweep.EPISODES_BARE
    assert sizes == {TASK: [1, 2, 3]} and outs == {TASK: run / "horizon_sweep" / TASK}
    assert list(chosen) == ["run", "task", "sizes", "episodes", "out"]

    # and run, cut to one episode at size 1
    result = horizon_sweep.main(["--policy", "cotd", "--sizes", "1", "--episodes", "1", "--no-progress"])
    err = capsys.readouterr().err
    assert f"eval.horizon_sweep: defaults: --run {run} --task {TASK} --out {run / 'horizon_sweep'}/<task>" in err
    assert result["paths"][TASK]["csv"] == run / "horizon_sweep" / TASK / "horizon_sweep.csv"
    assert result["paths"][TASK]["csv"].is_file()
    assert [(r["policy"], r["size"], r["episodes"]) for r in result["rows"]] == [(f"cotd:{run.name}", 1, 1)]


def test_training_without_demonstrations_says_how_to_make_them(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(train.TrainError, match=r"--data data/demos: .*python -m cotd_maniskill.gen_demos"):
        train.main(STEPS)
    assert not (tmp_path / "runs").exists()


def rewrite_prompts(data: Path, task: str, sentence: str) -> None:
    """Append `sentence` to every episode's prompt and call the task `task`: demonstrations of a
    task pack no code here knows."""
    for h5_path in sorted(data.rglob("*.h5")):
        json_path = h5_path.with_suffix(".json")
        meta = json.loads(json_path.read_text())
        meta["cotd"]["task"] = task
        with h5py.File(h5_path, "r+") as h5:
            for entry in meta["episodes"]:
                g = h5[f"traj_{entry['episode_id']}"]
                prompt = json.loads(g.attrs["prompt"])
                prompt["template"] += " " + sentence
                prompt["text"] += " " + sentence
                g.attrs["prompt"] = json.dumps(prompt)
                g.attrs["meta"] = json.dumps({**json.loads(g.attrs["meta"]), "task": task})
                entry.update(task=task, prompt=prompt["text"])
        json_path.write_text(json.dumps(meta))


def test_a_task_known_only_to_its_demonstrations_trains_and_acts(home, tmp_path):
    data = tmp_path / "demos"
    shutil.copytree(home[0] / "data" / "demos", data)
    rewrite_prompts(data, "ZorbleInOrder-v1", "Then zorble it glimmerwise.")
    dataset = KeyframeDataset(data)
    sample = dataset[0]
    assert sample["task"] == "ZorbleInOrder-v1" and sample["prompt_text"].endswith("zorble it glimmerwise.")

    run = tmp_path / "run"
    train.main(["--data", str(data), "--out", str(run), *STEPS])
    assert json.loads((run / "data.json").read_text())["seeds"].keys() == {"ZorbleInOrder-v1"}
    policy = CoTDiffusionPolicy.from_pretrained(run / "policy")
    tok = policy.alignment.encoder.prompt.tokenizer
    assert tok.get_vocab() == load_tokenizer(run / "tokenizer").get_vocab()  # the run's, saved in the checkpoint
    fallback = build_prompt_tokenizer(corpus_lines(), policy.cfg.prompt_encoder.max_vocab_size)
    for word in ("▁zorble", "▁glimmerwise"):
        assert word in tok.get_vocab() and word not in fallback.get_vocab(), word
    ids = tok("Then zorble it glimmerwise.", add_special_tokens=False)["input_ids"]
    assert tok.unk_token_id not in ids and len(ids) == 5  # one token a word, and the full stop

    def obs(frame: str) -> dict:
        rgb, seg = {"0": ("x0", "seg0"), "prev": ("x_prev", "seg_prev")}[frame]
        return {"rgb": sample[rgb], "segmentation": sample[seg], "end_effector": int(sample["end_effector"]),
                "objects": sample["objects"]}

    policy.reset(sample["prompt"], obs("0"), seed=0)
    action = policy.act(obs("prev"))  # at least one subgoal before the chain may stop (inference.min_subgoals)
    assert action.shape == (6,) and np.isfinite(action).all()
    assert policy.last_subgoal.shape == sample["x_prev"].shape
