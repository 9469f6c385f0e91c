"""`python -m eval.pipeline` (what `make demo` runs) end to end at its smallest: every step's
outputs exist and parse, and a rerun resumes without redoing anything."""

from __future__ import annotations

import csv
import json

import pytest

from eval import pipeline


@pytest.fixture(autouse=True, scope="module")
def _one_thread(one_torch_thread):
    """Every test here runs on one torch thread (see conftest)."""


def test_pipeline_end_to_end_then_resumes(tmp_path, capsys):
    argv = ["--out", str(tmp_path), "--sizes", "1", "--train-episodes", "2", "--heldout-episodes", "1",
            "--eval-episodes", "1", "--steps", "2", "--low-level-steps", "3", "--workers", "1", "--no-progress"]
    summary = pipeline.main(argv)
    out = capsys.readouterr().out
    assert "=== done in" in out and str(tmp_path / "horizon_sweep") in out
    assert (tmp_path / "run" / "policy" / "model.safetensors").is_file()
    assert json.loads((tmp_path / "run" / "data.json").read_text())["episodes"] == 2
    trained = json.loads((tmp_path / "run" / "policy" / "trained_steps.json").read_text())
    assert trained["low-level"] == 3 and trained["planner"] == 2
    rows = list(csv.DictReader(open(tmp_path / "horizon_sweep" / "horizon_sweep.csv")))
    assert {r["policy"] for r in rows} == {"cotd:run", "oracle-subgoal+run", "oracle-subgoal+oracle", "random"}
    ceiling = next(r for r in rows if r["policy"] == "oracle-subgoal+oracle")
    assert float(ceiling["success"]) == 1.0  # the loop solves what the oracle solves
    assert (tmp_path / "horizon_sweep" / "horizon_sweep.png").stat().st_size > 10_000
    quality = json.loads((tmp_path / "subgoal_quality" / "subgoal_quality.json").read_text())
    assert [r["setting"] for r in quality["rows"]][:1] == ["copy x_(i-1)"]
    assert json.loads((tmp_path / "pipeline.json").read_text())["outputs"] == summary["outputs"]
    # a rerun: demonstrations, training and episodes are all found done
    episodes = (tmp_path / "horizon_sweep" / "episodes.jsonl").read_text()
    pipeline.main(argv)
    assert (tmp_path / "horizon_sweep" / "episodes.jsonl").read_text() == episodes
    assert "already has" in capsys.readouterr().err  # agents.train skipped the stages


def test_pipeline_bad_input(tmp_path):
    with pytest.raises(ValueError, match="out of range"):
        pipeline.main(["--out", str(tmp_path), "--sizes", "1", "99"])
    with pytest.raises(SystemExit):
        pipeline.main(["--out", str(tmp_path), "--steps", "0"])
    with pytest.raises(SystemExit):
        pipeline.main(["--out", str(tmp_path), "--low-level-steps", "0"])
