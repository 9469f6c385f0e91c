"""tasks.check_oracles: the oracle table, in-process (--workers 1), with a failed episode."""

from __future__ import annotations

import json

import tasks.oracle
from tasks import check_oracles


def test_table_per_level_and_size_with_failed_episodes(tmp_path, monkeypatch, capsys):
    real = tasks.oracle.run_oracle

    def fail_seed_1(env, seed, **kwargs):
        r = real(env, seed, **kwargs)
        if seed == 1:
            r.success, r.failure = False, "oracle stopped before success"
        return r

    monkeypatch.setattr(tasks.oracle, "run_oracle", fail_seed_1)
    out, episodes = tmp_path / "table.json", tmp_path / "episodes.jsonl"
    table = check_oracles.main(["--tasks", "constraints", "--levels", "L1", "--sizes", "1", "--seeds", "2",
                                "--workers", "1", "--out", str(out), "--episodes-out", str(episodes)])
    (row,) = table
    assert (row["task"], row["level"], row["size"], row["success"], row["episodes"]) == \
        ("SweepWithoutExceeding-v1", "L1", "1", 1, 2)
    assert row["failures"] == {"oracle stopped before success": 1} and row["failed_seeds"] == [1]
    assert row["failed_episodes"][0]["episode"]["num_blocks"] == 1
    assert json.loads(out.read_text()) == table
    assert [json.loads(line)["seed"] for line in episodes.read_text().splitlines()] == [0, 1]
    printed = capsys.readouterr().out
    assert "seed 1: num_blocks=1" in printed and "1/2" in printed
