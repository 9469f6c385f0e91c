"""eval.chains: CALVIN's protocol on the chain pack (the instruction of each subtask alone, the
chain stopping at its first failure), its statistics and tables, resumption and bad input."""

from __future__ import annotations

import json

import pytest

from eval import chains


def record(completed: int, chain: list[str], failure: str | None = None) -> dict:
    return {"policy": "p", "level": "L1", "length": len(chain), "seed": 0, "chain": chain, "completed": completed,
            "failure": failure, "error": None}


def test_positions_avg_len_and_subtask_rates_follow_the_records():
    chain = ["open_drawer", "put_in_drawer(block_a)", "turn_on_led"]
    recs = [record(3, chain), record(1, chain, "put_in_drawer(block_a): fail_budget (block_a is at table)"),
            record(0, chain, "open_drawer: fail_budget (the drawer is closed, not open)"), record(2, chain, "x: y")]
    s = chains.summarize_chains(recs, 3)
    assert [round(p["success"], 2) for p in s["positions"].values()] == [0.75, 0.5, 0.25]
    assert s["avg_len"] == pytest.approx(6 / 4)
    # a kind counts as reached up to the failing one; the ones after it were never tried
    assert s["subtasks"] == {"open_drawer": {"reached": 4, "completed": 3},
                             "put_in_drawer": {"reached": 3, "completed": 2},
                             "turn_on_led": {"reached": 2, "completed": 1}}
    assert s["failures"]["fail_budget"] == 2


def test_the_protocol_runs_the_oracle_and_random_resumes_and_writes_tables(tmp_path, capsys):
    out = tmp_path / "chains"
    args = ["--policy", "oracle-subgoal", "random", "--low-level", "oracle", "--chains", "2", "--length", "2",
            "--seed", "1000001", "--out", str(out), "--no-progress"]
    summaries = chains.main(args)
    oracle, rand = summaries["oracle-subgoal+oracle"], summaries["random"]
    assert oracle["avg_len"] > rand["avg_len"] == 0.0
    records = [json.loads(line) for line in (out / "chains.jsonl").read_text().splitlines()]
    assert len(records) == 4 and all(r["error"] is None for r in records)
    for r in records:
        assert len(r["chain"]) == 2 and (r["failure"] is None) == (r["completed"] == 2)
    same = {r["seed"]: r["chain"] for r in records if r["policy"] == "random"}
    assert same == {r["seed"]: r["chain"] for r in records if r["policy"] != "random"}  # one evaluation set
    table = (out / "table.md").read_text()
    assert "avg. len" in table and "oracle-subgoal+oracle" in table and "1/2" in table
    assert (out / "subtasks.md").exists() and (out / "table.csv").read_text().startswith("policy,chains")
    chains.main(args)  # everything is already there: read back, nothing run again
    assert len((out / "chains.jsonl").read_text().splitlines()) == 4


def test_bad_input_is_refused_before_running(tmp_path):
    with pytest.raises(ValueError, match=r"valid range is \[1, 11\]"):
        chains.main(["--policy", "random", "--length", "12", "--out", str(tmp_path)])
    with pytest.raises(ValueError, match="valid levels"):
        chains.main(["--policy", "random", "--level", "L7", "--out", str(tmp_path)])


def test_a_fixed_chain_is_evaluated_from_start_states_it_is_possible_from(tmp_path):
    out = tmp_path / "fixed"
    summaries = chains.main(["--policy", "oracle-subgoal", "--low-level", "oracle", "--chain",
                             "take_out_of_bowl(block_b)", "--chains", "2", "--out", str(out), "--no-progress"])
    records = [json.loads(line) for line in (out / "chains.jsonl").read_text().splitlines()]
    assert [r["chain"] for r in records] == [["take_out_of_bowl(block_b)"]] * 2
    assert all(r["fixed"] == ["take_out_of_bowl(block_b)"] and r["error"] is None for r in records)
    assert summaries["oracle-subgoal+oracle"]["avg_len"] == 1.0  # the oracle takes it out both times
    assert json.loads((out / "summary.json").read_text())["length"] == 1
    with pytest.raises(ValueError, match="valid subtasks"):
        chains.main(["--policy", "random", "--chain", "open_box", "--out", str(tmp_path)])
