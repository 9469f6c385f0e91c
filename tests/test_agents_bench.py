"""`python -m agents.bench samplers` on a tiny trained policy (cpu-tiny, 2 steps per stage) and
2 samples of 32 px demonstrations generated here."""

from __future__ import annotations

import re

import pytest
import torch

from agents import bench, train
from agents.planner import planner_condition
from agents.policy import CoTDiffusionPolicy
from cotd_maniskill import gen_demos


@pytest.fixture(autouse=True, scope="module")
def _one_thread(one_torch_thread):
    """Every test here runs on one torch thread (see conftest)."""


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("bench")
    data = root / "demos"
    gen_demos.main(["--task", "constraints", "--num-episodes", "2", "--obs-res", "32", "--out", str(data)])
    train.main(["--data", str(data), "--out", str(root / "run"), "--preset", "cpu-tiny", "--stage", "all",
                "--steps", "2", "--batch-size", "2", "--no-progress"])
    return data, root / "run" / "policy"


def test_samplers_table(trained, capsys):
    data, policy = trained
    settings = [r[0] for r in bench.SAMPLER_SETTINGS]
    rows = bench.main(["samplers", "--policy", str(policy), "--data", str(data), "--samples", "2"])
    out = capsys.readouterr().out
    assert [r["setting"] for r in rows] == settings == ["DDIM-50", "DDIM-10", "DPM++-10", "DPM++-20"]
    assert re.search(r"setting\s+sampler\s+steps\s+s/subgoal\s+MSE vs x_i\s+copy MSE", out), out
    for r in rows:
        assert r["samples"] == 2 and r["latency_s"] > 0
        assert 0 <= r["mse"] <= 1 and 0 <= r["copy_mse"] <= 1
        line = re.search(rf"^{re.escape(r['setting'])}\s+(\S+)\s+(\d+)\s+([\d.]+)\s+([\d.]+)\s+([\d.]+)$", out, re.M)
        assert line, out
        assert line[1] == r["sampler"] and int(line[2]) == r["steps"] and float(line[3]) > 0
    assert len({r["copy_mse"] for r in rows}) == 1  # the baseline is on the same samples


def test_bench_condition_is_the_closed_loops(trained):
    """The condition the bench samples with equals the one `act` builds from the same observations."""
    data, policy_dir = trained
    policy = CoTDiffusionPolicy.from_pretrained(policy_dir)
    s = bench.held_out_samples([str(data)], 1)[0]
    policy.reset(s["prompt"], bench._obs(s, "0"))
    o0 = policy._observation(bench._obs(s, "0"))
    o = policy._observation(bench._obs(s, "prev"))
    cond, mask = policy.frozen_condition(o0["rgb"], o0["seg"], o["rgb"], o["seg"], o["end_effector"],
                                         [s["prompt"]], o["object_ids"])
    loop = policy._loop
    tokens, tmask = policy._observation_tokens(o)
    with torch.no_grad():
        z = policy.alignment.alignment(*loop["obs0"], tokens, tmask, loop["prompt_tokens"], loop["prompt_mask"])
    ref, ref_mask = planner_condition(loop["prompt_tokens"], loop["prompt_mask"], z)
    assert torch.allclose(cond, ref, atol=1e-5) and torch.equal(mask, ref_mask)
