"""`python -m agents.bench train` on the session's 32 px sweep demonstrations (cpu-tiny, 2 steps
per stage). The sampler comparison is `eval.subgoal_quality` (tests/test_eval_subgoal_quality.py)."""

from __future__ import annotations

import re

import pytest

from agents import bench
from agents.policy import STAGES


@pytest.fixture(autouse=True, scope="module")
def _one_thread(one_torch_thread):
    """Every test here runs on one torch thread (see conftest)."""


@pytest.fixture(scope="module")
def demos(sweep_demos):
    return sweep_demos


def test_train_table_and_mixed_precision_settings_side_by_side(demos, tmp_path, capsys):
    results = bench.main(["train", "--data", str(demos), "--preset", "cpu-tiny", "--steps", "2", "--workers", "0",
                          "--batch-size", "2", "--threads", "1", "--mixed-precision", "no", "bf16",
                          "--out", str(tmp_path / "run")])
    out = capsys.readouterr().out
    assert list(results) == ["no", "bf16"] and all(len(rows) == len(STAGES) for rows in results.values())
    assert "mixed precision no" in out and "mixed precision bf16" in out
    assert re.search(r"bf16: align [\d.]+x, planner [\d.]+x, low-level [\d.]+x", out), out
    rows = results["no"]
    assert [r["stage"] for r in rows] == list(STAGES)
    assert re.search(r"stage\s+batch\s+steps\s+step 1 s\s+s/step\s+samples/s\s+wait all\s+wait 2..N\s+target", out), out
    for r in rows:
        assert r["batch"] == 2 and r["steps"] == 2 and r["first_step_s"] > 0 and r["s_per_step"] > 0
        assert r["samples_per_s"] > 0 and 0 <= r["data_wait"] <= 1 and 0 <= r["data_wait_steady"] <= 1
        assert re.search(rf"^{re.escape(r['stage'])}\s+2\s+2\s", out, re.M), out
    # --out keeps each setting's run
    assert all((tmp_path / "run" / setting / "metrics.jsonl").exists() for setting in ("no", "bf16"))


def test_train_rejects_nonpositive_steps(demos, capsys):
    with pytest.raises(SystemExit) as err:
        bench.main(["train", "--data", str(demos), "--steps", "0"])
    assert err.value.code == 2 and "--steps must be > 0" in capsys.readouterr().err


@pytest.mark.parametrize("what, written", [("grounding", "checkpoint"), ("low-level", "data.json")])
def test_a_run_still_training_is_refused_by_name(what, written, demos, tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text("{}")
    if written == "checkpoint":
        (run / "checkpoint").mkdir()
    else:
        (run / "data.json").write_text("{}")
    with pytest.raises(SystemExit) as err:
        bench.main([what, "--run", str(run), "--data", str(demos)])
    assert err.value.code == 2 and f"{run}: no policy/ yet" in capsys.readouterr().err


def test_no_samplers_subcommand(capsys):
    with pytest.raises(SystemExit):
        bench.main(["samplers", "--policy", "p", "--data", "d"])
    assert "invalid choice" in capsys.readouterr().err
