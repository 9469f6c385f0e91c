"""`python -m eval.horizon_sweep`: success vs horizon on PickInOrderThenRestore sizes 1..2 with the
loop-check policies (oracle subgoals + the oracle's own primitive, random), the rows' arithmetic
on hand-made records, and the errors raised before anything runs."""

from __future__ import annotations

import csv
import json
import math

import pytest
from PIL import Image

from eval import cli_common as cc
from eval import horizon_sweep
from eval.policies import PolicyError, PolicySpec

RES = 32


@pytest.fixture(autouse=True, scope="module")
def _one_thread(one_torch_thread):
    """Every test here runs on one torch thread (see conftest)."""


def rec(policy, size, success, horizon, seed):
    return {"policy": policy, "task": "T", "level": "L1", "size": size, "seed": seed, "success": success,
            "failure": None, "primitives": 1, "horizon": horizon, "seconds": 1.0, "error": None}


def test_sweep_rows_arithmetic():
    """x = the size's mean oracle horizon over all policies; error bar = binomial s.e. for one
    run, the std over runs for several."""
    pols = [cc.Policy(PolicySpec("random"), "random"),
            cc.Policy(PolicySpec("oracle-subgoal", low_level="oracle"), "oracle-subgoal+oracle")]
    records = ([rec("random", 1, s, h, i) for i, (s, h) in enumerate([(0, 2), (1, 2), (0, 2), (0, 2)])]
               + [rec("random", 2, 0, h, i) for i, h in enumerate([3, 4, 3, 4])]
               + [rec("oracle-subgoal+oracle", 1, 1, 2, i) for i in range(4)]
               + [rec("oracle-subgoal+oracle", 2, 1, 3, i) for i in range(4)])
    rows = horizon_sweep.sweep_rows(records, pols)
    assert [(r["policy"], r["size"]) for r in rows] == [("random", 1), ("random", 2), ("oracle-subgoal+oracle", 1),
                                                         ("oracle-subgoal+oracle", 2)]
    assert [r["horizon"] for r in rows] == [2.0, 3.25, 2.0, 3.25]
    assert rows[0]["success"] == 0.25 and rows[0]["err"] == pytest.approx(math.sqrt(0.25 * 0.75 / 4))
    assert rows[0]["err_kind"] == "binomial standard error"
    # several runs of one kind: the std over the runs' rates
    class FakeSpec:
        kind = "cotd"

        def __init__(self, label):
            self.label = label
    pols = [cc.Policy(FakeSpec("cotd:a"), "cotd (2 runs)"), cc.Policy(FakeSpec("cotd:b"), "cotd (2 runs)")]
    records = ([rec("cotd:a", 1, s, 2, i) for i, s in enumerate([1, 1, 0, 0])]
               + [rec("cotd:b", 1, s, 2, i) for i, s in enumerate([1, 0, 0, 0])])
    (row,) = horizon_sweep.sweep_rows(records, pols)
    assert row["runs"] == 2 and row["success"] == pytest.approx(0.375)
    assert row["err"] == pytest.approx(0.25 / math.sqrt(2)) and row["err_kind"] == "std over runs"


def test_errors_before_running(tmp_path):
    out = tmp_path / "sweep"
    common = ["--policy", "random", "--episodes", "2", "--out", str(out), "--no-progress"]
    with pytest.raises(ValueError, match=r"num_target_containers=9 is out of range; valid range is \[1, 8\]"):
        horizon_sweep.main(["--task", "reasoning", "--sizes", "1", "2", "9", *common])
    with pytest.raises(ValueError, match="does not fit the workspace; the maximum that fits is 6"):
        horizon_sweep.main(["--task", "reasoning", "--sizes", "1", "7", *common])
    with pytest.raises(ValueError, match=r"unknown task 'nope'; valid tasks: \[.*'PickInOrderThenRestore-v1'"):
        horizon_sweep.main(["--task", "nope", "--sizes", "1", *common])
    with pytest.raises(ValueError, match="unknown level"):
        horizon_sweep.main(["--task", "reasoning", "--level", "L7", "--sizes", "1", *common])
    (tmp_path / "empty-run").mkdir()
    with pytest.raises(PolicyError, match="no trained policy here"):
        horizon_sweep.main(["--run", str(tmp_path / "empty-run"), "--task", "reasoning", "--sizes", "1",
                            "--episodes", "2", "--out", str(out)])
    assert not out.exists()  # nothing ran


def test_help_has_an_example():
    text = horizon_sweep.build_parser().format_help()
    assert "python -m eval.horizon_sweep --run" in text and "--sizes" in text and "binomial" in text


def test_sweep_reasoning_sizes_1_2(tmp_path, capsys):
    out = tmp_path / "sweep"
    res = horizon_sweep.main(["--policy", "oracle-subgoal", "random", "--low-level", "oracle", "--task", "reasoning",
                              "--sizes", "1", "2", "--episodes", "2", "--camera-size", str(RES), "--out", str(out),
                              "--no-progress"])
    printed = capsys.readouterr().out
    rows = {(r["policy"], r["size"]): r for r in res["rows"]}
    assert set(rows) == {(p, s) for p in ("oracle-subgoal+oracle", "random") for s in (1, 2)}
    for s in (1, 2):
        assert rows[("oracle-subgoal+oracle", s)]["successes"] == 2
        assert rows[("random", s)]["successes"] <= 1
    # x is the horizon, and it grows with the size (K target containers: K + 1 keyframes)
    assert rows[("random", 1)]["horizon"] == 2 and rows[("random", 2)]["horizon"] == 3
    assert rows[("oracle-subgoal+oracle", 2)]["horizon"] > rows[("oracle-subgoal+oracle", 1)]["horizon"]
    with open(out / "horizon_sweep.csv") as f:
        table = list(csv.DictReader(f))
    assert len(table) == 4
    for r in table:
        p, n = float(r["success"]), int(r["episodes"])
        assert n == 2 and float(r["err"]) == pytest.approx(math.sqrt(p * (1 - p) / n))
        assert float(r["horizon"]) == int(r["size"]) + 1
    data = json.loads((out / "horizon_sweep.json").read_text())
    assert data["settings"]["task"] == "PickInOrderThenRestore-v1" and data["settings"]["sizes"] == [1, 2]
    assert data["settings"]["size_name"] == "num_target_containers" and len(data["rows"]) == 4
    with Image.open(out / "horizon_sweep.png") as im:
        assert im.format == "PNG" and im.width >= 400 and im.height >= 300
        assert sum(1 for c in im.convert("L").histogram() if c) > 20  # not a blank canvas
    assert str(out / "horizon_sweep.png") in printed
