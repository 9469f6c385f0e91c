"""`python -m eval.benchmark` and its statistics (`eval.cli_common`): the aggregation on
hand-made records, the command on the loop-check policies (oracle subgoals + the oracle's own
primitive, random) without a trained model, and on two tiny trained runs (std over runs)."""

from __future__ import annotations

import csv
import json
import math
import shutil

import pytest

from agents import train
from eval import benchmark
from eval import cli_common as cc
from eval.policies import PolicyError
from eval.runner import DEFAULT_EVAL_SEED, SeedOverlapError, read_records

RES = 32


@pytest.fixture(autouse=True, scope="module")
def _one_thread(one_torch_thread):
    """Every test here runs on one torch thread (see conftest)."""


def rec(policy, success, seconds=1.0, primitives=2, horizon=2, task="T", level="L1", size=1, seed=0, error=None):
    return {"policy": policy, "task": task, "level": level, "size": size, "seed": seed, "success": success,
            "failure": None if success else "x", "primitives": primitives, "executed": primitives, "subgoals": 0,
            "horizon": horizon, "budget": 8, "seconds": seconds, "policy_s": 0.0, "error": error}


# ---------------------------------------------------------------------------------- arithmetic
def test_wilson_interval_known_values():
    lo, hi = cc.wilson_interval(7, 10)
    assert lo == pytest.approx(0.396780, abs=1e-5) and hi == pytest.approx(0.892207, abs=1e-5)
    lo, hi = cc.wilson_interval(0, 2)  # k = 0: [0, z^2 / (n + z^2)]
    assert lo == 0.0 and hi == pytest.approx(cc.Z95 ** 2 / (2 + cc.Z95 ** 2))
    lo, hi = cc.wilson_interval(5, 5)
    assert hi == 1.0 and lo == pytest.approx(5 / (5 + cc.Z95 ** 2))
    assert all(math.isnan(v) for v in cc.wilson_interval(0, 0))


def test_aggregate_one_policy_is_over_episodes():
    records = [rec("p", i < 7, seconds=2.0 + 2.0 * (i % 2), primitives=i, seed=i) for i in range(10)]
    records.append(rec("p", False, primitives=None, seconds=3.0, seed=10, error="boom"))
    (row,) = cc.aggregate(records)
    assert row["episodes"] == 11 and row["successes"] == 7 and row["runs"] == 1 and row["std_over"] == "episodes"
    p = 7 / 11
    assert row["success"] == pytest.approx(p)
    assert row["std"] == pytest.approx(math.sqrt(p * (1 - p)))  # population std of the 0/1 outcomes
    assert row["se"] == pytest.approx(math.sqrt(p * (1 - p) / 11))
    assert (row["wilson_low"], row["wilson_high"]) == pytest.approx(cc.wilson_interval(7, 11))
    assert row["mean_primitives"] == pytest.approx(4.5)  # 0..9, the errored episode left out
    assert row["episodes_per_min_per_worker"] == pytest.approx(60 / (33 / 11))
    assert row["errors"] == 1 and row["mean_horizon"] == 2
    assert row["executed"] == 1.0


def test_a_cell_whose_episodes_all_errored_reads_as_an_error_not_a_rate():
    records = [rec("broken", False, primitives=None, seed=i, error="SafetensorError: invalid header") for i in range(4)]
    records += [rec("some", i < 2, seed=i) for i in range(3)] + [rec("some", False, primitives=None, seed=3, error="x")]
    cells = {row["policy"]: benchmark._cell(row) for row in cc.aggregate(records)}
    assert cells["broken"] == "error (4/4)"
    assert cells["some"].startswith("50.0 ± 50.0") and cells["some"].endswith("(1/4 errored)")
    rows = {row["policy"]: cc.json_safe(row) for row in cc.aggregate(records)}
    # the machine-readable rows carry no rate either (null in JSON, empty in CSV)
    assert rows["broken"]["success"] is None and rows["broken"]["successes"] is None
    assert rows["broken"]["wilson_low"] is None and rows["broken"]["errors"] == 4
    assert rows["some"]["success"] == 0.5


def test_aggregate_executed_share_is_over_primitives():
    records = [{**rec("p", True, primitives=4), "executed": 3}, {**rec("p", False, primitives=2, seed=1), "executed": 0},
               rec("p", False, primitives=None, seed=2, error="boom")]
    (row,) = cc.aggregate(records)
    assert row["executed"] == pytest.approx(3 / 6)


def test_aggregate_several_runs_is_std_over_runs():
    a = [rec("cotd:a", s, seed=i) for i, s in enumerate([1, 1, 1, 0])]  # 0.75
    b = [rec("cotd:b", s, seed=i) for i, s in enumerate([1, 0, 0, 0])]  # 0.25
    c = [rec("random", False, seed=i) for i in range(4)]
    rows = {r["policy"]: r for r in cc.aggregate(a + b + c, groups={"cotd:a": "cotd (2 runs)",
                                                                     "cotd:b": "cotd (2 runs)"})}
    g = rows["cotd (2 runs)"]
    assert g["runs"] == 2 and g["std_over"] == "runs" and g["labels"] == ["cotd:a", "cotd:b"]
    assert g["success"] == pytest.approx(0.5)
    assert g["std"] == pytest.approx(math.sqrt(2 * 0.25 ** 2 / 1))  # sample std (ddof 1) of 0.75, 0.25
    assert g["per_run"] == {"cotd:a": 0.75, "cotd:b": 0.25}
    assert g["episodes"] == 8 and g["successes"] == 4
    assert (g["wilson_low"], g["wilson_high"]) == pytest.approx(cc.wilson_interval(4, 8))  # pooled
    assert rows["random"]["success"] == 0 and rows["random"]["std_over"] == "episodes"
    # settings are kept apart
    rows = cc.aggregate(a + [rec("cotd:a", True, level="L2", seed=9)])
    assert sorted((r["level"], r["episodes"]) for r in rows) == [("L1", 4), ("L2", 1)]


def test_help_has_an_example():
    text = benchmark.build_parser().format_help()
    assert "python -m eval.benchmark --run" in text and "--policy" in text and "Wilson" in text


# ---------------------------------------------------------------------------------- errors
def test_errors_before_running(tmp_path):
    out = tmp_path / "bench"
    common = ["--episodes", "2", "--out", str(out), "--no-progress"]
    with pytest.raises(ValueError, match=r"unknown task 'nope'.*PickInOrderThenRestore-v1"):
        benchmark.main(["--policy", "random", "--tasks", "reasoning", "nope", *common])
    with pytest.raises(ValueError, match=r"unknown level 'L9'.*L1"):
        benchmark.main(["--policy", "random", "--tasks", "reasoning", "--levels", "L1", "L9", *common])
    with pytest.raises(ValueError, match=r"out of range; valid range is \[1, 8\]"):
        benchmark.main(["--policy", "random", "--tasks", "reasoning", "--size", "9", *common])
    (tmp_path / "empty-run").mkdir()
    with pytest.raises(PolicyError, match="no trained policy here"):
        benchmark.main(["--run", str(tmp_path / "empty-run"), "--tasks", "reasoning", *common])
    with pytest.raises(PolicyError, match="give a --run, or --low-level oracle"):
        benchmark.main(["--policy", "oracle-subgoal", "--tasks", "reasoning", *common])
    assert not out.exists()


# ---------------------------------------------------------------------------------- the command
def test_benchmark_loop_check_policies(tmp_path, capsys):
    out = tmp_path / "bench"
    argv = ["--policy", "oracle-subgoal", "random", "--low-level", "oracle", "--tasks", "reasoning", "constraints",
            "--levels", "L1", "--size", "1", "--episodes", "2", "--camera-size", str(RES), "--out", str(out),
            "--no-progress"]
    res = benchmark.main(argv)
    printed = capsys.readouterr().out
    rows = {(r["policy"], r["task"]): r for r in res["rows"]}
    assert set(rows) == {(p, t) for p in ("oracle-subgoal+oracle", "random")
                         for t in ("PickInOrderThenRestore-v1", "SweepWithoutExceeding-v1")}
    for task in ("PickInOrderThenRestore-v1", "SweepWithoutExceeding-v1"):
        assert rows[("oracle-subgoal+oracle", task)]["successes"] == 2  # it solves what the oracle solves
        assert rows[("random", task)]["successes"] <= 1
        assert rows[("random", task)]["episodes"] == 2
    # files: CSV rows, JSON, Markdown table; the paths printed
    with open(out / "benchmark.csv") as f:
        table = list(csv.DictReader(f))
    assert len(table) == 4 and {r["policy"] for r in table} == {"oracle-subgoal+oracle", "random"}
    for r in table:
        p = float(r["success"])
        assert 0 <= p <= 1 and float(r["wilson_low"]) <= p <= float(r["wilson_high"])
        assert r["std_over"] == "episodes" and int(r["episodes"]) == 2 and float(r["episodes_per_min_per_worker"]) > 0
    data = json.loads((out / "benchmark.json").read_text())
    assert data["settings"]["seeds"] == [DEFAULT_EVAL_SEED, DEFAULT_EVAL_SEED + 1] and len(data["rows"]) == 4
    assert [p["label"] for p in data["policies"]] == ["oracle-subgoal+oracle", "random"]
    md = (out / "benchmark.md").read_text()
    header = "| policy | PickInOrderThenRestore L1 size 1 | SweepWithoutExceeding L1 size 1 |"
    assert md.count(header) == 2  # success and throughput: rows = policies, columns = task x level
    lines = [line for line in md.splitlines() if line.startswith("| random |")]
    assert len(lines) == 2 and lines[0].count("|") == 4 and " ± " in lines[0] and "[" in lines[0]
    assert "**" not in md  # no trained method: none marked best
    assert "std of the per-episode successes" in md
    assert md in printed and str(out / "benchmark.csv") in printed
    # a rerun resumes: nothing new is run, the same results come back
    n = len(read_records(out / "episodes.jsonl"))
    assert n == 8
    again = benchmark.main(argv)
    assert len(read_records(out / "episodes.jsonl")) == n
    assert [r["success"] for r in again["records"]] == [r["success"] for r in res["records"]]


@pytest.fixture(scope="module")
def runs(tmp_path_factory, sweep_demos, tiny_sweep_run):
    """Two tiny runs (training seeds 0 and 1) on the session's 3 SweepWithoutExceeding
    demonstrations (seeds 0-2, 32 px; see conftest): the session's run and one more."""
    seed1 = tmp_path_factory.mktemp("bench-runs") / "seed1"
    train.main(["--data", str(sweep_demos), "--out", str(seed1), "--preset", "cpu-tiny", "--stage", "all",
                "--steps", "2", "--batch-size", "2", "--seed", "1", "--no-progress"])
    return [tiny_sweep_run, seed1]


def test_benchmark_several_runs(runs, tmp_path):
    out = tmp_path / "bench"
    with pytest.raises(SeedOverlapError, match="training seeds"):
        benchmark.main(["--run", *map(str, runs), "--tasks", "constraints", "--levels", "L1", "--size", "1",
                        "--episodes", "2", "--seed", "0", "--out", str(out)])
    res = benchmark.main(["--run", *map(str, runs), "--policy", "oracle-subgoal", "--tasks", "constraints",
                          "--levels", "L1", "--size", "1", "--episodes", "1", "--out", str(out), "--no-progress"])
    rows = {r["policy"]: r for r in res["rows"]}
    assert set(rows) == {"cotd (2 runs)", "oracle-subgoal+seed0"}  # the upper bound uses the first run's head
    g = rows["cotd (2 runs)"]
    rates = [r["success"] for r in sorted(res["run_rows"], key=lambda r: r["policy"])]
    assert [r["policy"] for r in sorted(res["run_rows"], key=lambda r: r["policy"])] == ["cotd:seed0", "cotd:seed1"]
    assert g["std_over"] == "runs" and g["runs"] == 2 and g["episodes"] == 2
    assert g["success"] == pytest.approx(sum(rates) / 2)
    assert g["std"] == pytest.approx(abs(rates[0] - rates[1]) / math.sqrt(2))  # ddof 1 over two runs
    with open(out / "benchmark.csv") as f:
        assert {r["policy"] for r in csv.DictReader(f)} == {"cotd (2 runs)", "oracle-subgoal+seed0", "cotd:seed0",
                                                           "cotd:seed1"}
    md = (out / "benchmark.md").read_text()
    assert "(2 runs)" in md and "### Per run" in md
    assert {p["group"] for p in json.loads((out / "benchmark.json").read_text())["policies"]} == \
        {"cotd (2 runs)", "oracle-subgoal+seed0"}


def test_runs_of_another_config_are_not_pooled_as_seeds(runs, tmp_path):
    """Runs of one method are one group only where their saved configs agree (the tokenizer's
    path aside); a run of another config is its own row, and the seeds' group is then named."""
    other = tmp_path / "other"
    shutil.copytree(runs[1], other)
    cfg_path = other / "policy" / "config.json"
    cfg = json.loads(cfg_path.read_text())
    cfg["inference"]["done_threshold"] = 0.9
    cfg_path.write_text(json.dumps(cfg))
    groups = {p.spec.label: p.group for p in cc.policy_specs([*map(str, runs), str(other)], ["cotd"])}
    assert groups == {"cotd:seed0": "cotd:seed0 (2 runs)", "cotd:seed1": "cotd:seed0 (2 runs)",
                      "cotd:other": "cotd:other"}
    # an older run's file lacks a field added since: it counts at its default, so the seeds still pool
    older = tmp_path / "older"
    shutil.copytree(runs[1], older)
    cfg = json.loads((older / "policy" / "config.json").read_text())
    assert cfg["planner"].pop("draft_from_demonstration") is False
    (older / "policy" / "config.json").write_text(json.dumps(cfg))
    groups = {p.spec.label: p.group for p in cc.policy_specs([str(runs[0]), str(older)], ["cotd"])}
    assert groups == {"cotd:seed0": "cotd (2 runs)", "cotd:older": "cotd (2 runs)"}


def test_main_table_rows_are_policies_and_the_best_method_is_bold():
    def row(policy, kind, level, success):
        return {"policy": policy, "kind": kind, "task": "SweepWithoutExceeding-v1", "level": level, "size": None,
                "success": success, "episodes": 50, "errors": 0}

    rows = [row("cotd", "cotd", "L1", 0.5), row("vima:v", "cotd", "L1", 0.3), row("oracle-subgoal+r", "oracle-subgoal",
                                                                             "L1", 0.9),
            row("cotd", "cotd", "L2", 0.2), row("vima:v", "cotd", "L2", 0.2)]
    lines = benchmark._table(rows, ["cotd", "vima:v", "oracle-subgoal+r"], lambda r: f"{100 * r['success']:.0f}",
                             mark_best=True)
    assert lines[0] == "| policy | SweepWithoutExceeding L1 | SweepWithoutExceeding L2 |"
    assert lines[2:] == ["| cotd | **50** | **20** |", "| vima:v | 30 | **20** |",  # ties: both
                         "| oracle-subgoal+r | 90 | – |"]  # the upper bound is not a method: never marked
