"""CALVIN's long-horizon protocol on the chain pack (`DeskInstructionChain-v1`).

    python -m eval.chains --policy oracle-subgoal random --low-level oracle --chains 100 --out eval/chains
    python -m eval.chains --run runs/desk --policy oracle-subgoal --chains 1000 --length 5 --workers 2 \\
        --out eval/chains-desk
    python -m eval.chains --policy oracle-subgoal --low-level oracle --chain "take_out_of_drawer(block_a)" \\
        --chains 50 --out eval/chains-take-out

The evaluation set is `--chains` episodes from seed `--seed` on (each seed fixes its start state
and its chain, CALVIN's `get_sequences`, at `--level`; the same seeds give the same chains to
every policy). `--chain` fixes the chain instead (CALVIN's evaluation of one task: each seed
samples a start state from which it is possible; its length is the chain's). Per chain the env is reset once; before every subtask the agent is reset with that
subtask's instruction alone (the env's `prompt_mode="subtask"`: its text and its blocks' images),
and acts one primitive at a time until the subtask is done, the env fails it (its budget of
primitives or control steps spent, or impossible from the state the previous one left), or the
agent says done. The chain stops at its first failure.

Written to `--out`: chains.jsonl (one record per chain and policy: its subtasks, how many were
completed, where and why it stopped; a rerun resumes), summary.json, table.md and table.csv
(success at positions 1..L with 95 % Wilson intervals, and the average length: the mean number
of subtasks completed in a row, CALVIN's "avg. len"), and subtasks.md (each subtask kind's
success when reached).
"""

from __future__ import annotations

import csv
import json
import time
import traceback
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from tqdm.auto import tqdm

from eval.cli_common import (
    add_policy_args,
    camera_size_for,
    parser,
    policy_specs,
    run_cli,
    success_stats,
)
from eval.policies import PolicySpec, image_spec, make_agent, prompt_assets_of
from eval.runner import DEFAULT_EVAL_SEED, WORKER, append_result, check_seeds, close_worker, open_results, run_jobs

TASK = "DeskInstructionChain-v1"
DEFAULT_CHAINS = 1000
DEFAULT_LENGTH = 5


def make_chain_env(level: str, length: int, camera_size: int, prompt_assets: str, chain: Sequence[str] | None = None):
    import tasks  # noqa: F401  (registers the packs)
    from tasks.oracle import make_task_env

    return make_task_env(TASK, level=level, size=length, camera_size=camera_size, obs_mode="none",
                         sim_backend="physx_cpu", prompt_assets=prompt_assets, prompt_mode="subtask",
                         chain=None if chain is None else list(chain))


def run_chain(env, agent, spec: PolicySpec, level: str, seed: int) -> dict[str, Any]:
    """One chain under the protocol (see the module docstring); its record."""
    t0 = time.perf_counter()
    env.reset(seed=int(seed))
    base = env.unwrapped
    chain = base.chain
    fixed = base.fixed_chain
    rec: dict[str, Any] = {"policy": spec.label, "level": level, "length": len(chain), "seed": int(seed),
                           "fixed": None if fixed is None else [str(t) for t in fixed],
                           "chain": [str(t) for t in chain], "completed": 0, "failure": None,
                           "primitives": 0, "seconds": 0.0, "error": None}
    info = base.get_info()
    for k, subtask in enumerate(chain):
        agent.reset(env, int(seed))  # a new instruction: the agent starts over from it
        why = None
        while base.position == k:
            if bool(info["fail"][0]):
                flags = [n for n, v in info.items() if n.startswith("fail_") and bool(np.asarray(v).reshape(-1)[0])]
                why = f"{', '.join(flags) or 'fail'} ({base.subtask_done(subtask)[1]})"
                break
            action = agent.act(env)
            if action is None:
                why = "policy said done before success"
                break
            _, _, _, _, info = env.step(action)
            rec["primitives"] += 1
        if base.position == k:
            rec["failure"] = f"{subtask}: {why}"
            break
        rec["completed"] = k + 1
    rec["seconds"] = time.perf_counter() - t0
    return rec


def _chain_job(spec: PolicySpec, setting: tuple, seed: int) -> dict[str, Any]:
    level, length, camera_size, prompt_assets, fixed = setting
    t0 = time.perf_counter()
    try:
        if WORKER.get("key") != (spec, setting):
            close_worker()

            def make_env():
                return make_chain_env(level, length, camera_size, prompt_assets, fixed)

            WORKER.update(key=(spec, setting), env=make_env(), agent=make_agent(spec, make_env))
        return run_chain(WORKER["env"], WORKER["agent"], spec, level, seed)
    except Exception as err:  # recorded, not fatal: the evaluation goes on with a fresh env
        close_worker()
        tb = traceback.format_exc().strip().splitlines()
        return {"policy": spec.label, "level": level, "length": length, "seed": int(seed),
                "fixed": None if fixed is None else list(fixed), "chain": None,
                "completed": 0, "failure": f"error: {type(err).__name__}: {err}", "primitives": None,
                "seconds": time.perf_counter() - t0, "error": "\n".join(tb[-6:])}


def run_chains(spec: PolicySpec, level: str, length: int, seeds: Sequence[int], *, out: Path | None = None,
               workers: int = 1, camera_size: int | None = None, progress: bool = True,
               chain: Sequence[str] | None = None) -> list[dict[str, Any]]:
    """Every chain of `seeds` under `spec` (sampled, or the fixed `chain`: its length is the
    chain's), resuming from `out` (chains.jsonl) if given."""
    check_seeds(spec, TASK, seeds)
    res, _ = image_spec(spec)
    fixed = None if chain is None else tuple(str(t) for t in chain)
    length = len(fixed) if fixed else int(length)
    setting = (level, length, int(camera_size or res or 64), prompt_assets_of(spec), fixed)
    key = (spec.label, level, length, None if fixed is None else list(fixed))
    done = {}
    if out is not None:
        done = {int(r["seed"]): r for r in open_results(out)
                if (r["policy"], r["level"], r["length"], r.get("fixed")) == key}
    records = {s: done[s] for s in seeds if s in done}
    todo = [s for s in seeds if s not in done]
    bar = tqdm(total=len(seeds), initial=len(records), desc=f"{spec.label} {level} length {length}", unit="chain",
               disable=not progress, leave=False)

    def finish(rec):
        records[rec["seed"]] = rec
        append_result(out, rec)
        bar.update(1)

    try:
        run_jobs(_chain_job, [(spec, setting, s) for s in todo], workers, 1, finish)
    finally:
        bar.close()
    return [records[s] for s in seeds]


def summarize_chains(records: Sequence[dict[str, Any]], length: int) -> dict[str, Any]:
    """Success at positions 1..length (the share of chains with at least k subtasks completed in
    a row, with 95 % Wilson intervals), the average length, each subtask kind's success when
    reached, the failure reasons and the errors."""
    completed = [int(r["completed"]) for r in records]
    positions = {k: success_stats([c >= k for c in completed]) for k in range(1, length + 1)}
    kinds: dict[str, dict[str, int]] = {}
    failures: dict[str, int] = {}
    for r in records:
        for k, name in enumerate(r.get("chain") or []):
            if k > r["completed"]:
                break
            kind = name.split("(")[0]
            row = kinds.setdefault(kind, {"reached": 0, "completed": 0})
            row["reached"] += 1
            row["completed"] += int(k < r["completed"])
        if r["failure"]:
            reason = r["failure"].split(": ", 1)[-1].split(" (")[0]
            failures[reason] = failures.get(reason, 0) + 1
    return {"chains": len(records), "avg_len": float(np.mean(completed)) if completed else float("nan"),
            "avg_len_std": float(np.std(completed)) if completed else float("nan"),
            "positions": positions, "subtasks": dict(sorted(kinds.items())), "failures": failures,
            "errors": sum(r.get("error") is not None for r in records)}


def write_tables(out: Path, summaries: dict[str, dict[str, Any]], length: int, level: str) -> str:
    """table.md, table.csv and subtasks.md in `out`; returns the Markdown table."""
    head = ["policy", "chains", *[f"{k}/{length}" for k in range(1, length + 1)], "avg. len"]
    rows = []
    for label, s in summaries.items():
        cells = [f"{100 * p['success']:.1f} [{100 * p['wilson_low']:.0f}, {100 * p['wilson_high']:.0f}]"
                 for p in s["positions"].values()]
        rows.append([label, str(s["chains"]), *cells, f"{s['avg_len']:.2f}"])
    md = [f"Chains of {length} at {level}: success (%) at each position [95 % Wilson], average length", "",
          "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    md += ["| " + " | ".join(r) + " |" for r in rows]
    text = "\n".join(md) + "\n"
    (out / "table.md").write_text(text)
    with open(out / "table.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["policy", "chains", *[f"success_{k}" for k in range(1, length + 1)], "avg_len"])
        for label, s in summaries.items():
            w.writerow([label, s["chains"], *[f"{p['success']:.4f}" for p in s["positions"].values()],
                        f"{s['avg_len']:.4f}"])
    sub = ["| subtask | " + " | ".join(summaries) + " |", "|---|" + "---|" * len(summaries)]
    kinds = sorted({k for s in summaries.values() for k in s["subtasks"]})
    for kind in kinds:
        cells = []
        for s in summaries.values():
            row = s["subtasks"].get(kind)
            cells.append(f"{row['completed']}/{row['reached']}" if row else "-")
        sub.append(f"| {kind} | " + " | ".join(cells) + " |")
    (out / "subtasks.md").write_text("Each subtask kind: completed / reached\n\n" + "\n".join(sub) + "\n")
    return text


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    p = parser("python -m eval.chains", __doc__)
    add_policy_args(p, default_kinds=("oracle-subgoal", "random"))
    g = p.add_argument_group("chains")
    g.add_argument("--chains", type=int, default=DEFAULT_CHAINS, help=f"chains to evaluate (default {DEFAULT_CHAINS})")
    g.add_argument("--length", type=int, default=DEFAULT_LENGTH, help=f"subtasks per chain (default {DEFAULT_LENGTH})")
    g.add_argument("--chain", nargs="+", metavar="SUBTASK",
                   help='a fixed chain instead of sampled ones, e.g. open_drawer "put_in_drawer(block_a)" '
                        "(its length is the chain's; each seed samples a start state it is possible from)")
    g.add_argument("--level", default="L1", help="train, L1, L2 or L3 (default L1)")
    g.add_argument("--seed", type=int, default=DEFAULT_EVAL_SEED, help=f"first chain seed (default {DEFAULT_EVAL_SEED})")
    g.add_argument("--workers", type=int, default=1)
    g.add_argument("--out", type=Path, required=True, help="output directory (chains.jsonl resumes)")
    g.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    import tasks

    cls = tasks.TASKS[TASK]
    cls.check_size(args.length)
    from cotd_maniskill.assets.partitions import check_level

    level = check_level(args.level)
    if args.chains < 1:
        p.error("--chains must be >= 1")
    if args.chain:
        from tasks.desk_instruction_chain.scene import BLOCKS
        from tasks.desk_instruction_chain.subtasks import Subtask

        args.chain = [str(Subtask.parse(t, BLOCKS)) for t in args.chain]  # unknown names list the valid ones
        args.length = len(args.chain)
        cls.check_size(args.length)
    policies = policy_specs(args.run, args.policy, args.low_level, args.sampler, args.sampling_steps,
                            args.subgoal_from, args.done_from)
    seeds = list(range(args.seed, args.seed + args.chains))
    for pol in policies:
        check_seeds(pol.spec, TASK, seeds)
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "chains.jsonl"
    summaries = {}
    for pol in policies:
        records = run_chains(pol.spec, level, args.length, seeds, out=path, workers=args.workers,
                             camera_size=camera_size_for(pol.spec, policies, args.camera_size),
                             progress=not args.no_progress, chain=args.chain)
        summaries[pol.label] = summarize_chains(records, args.length)
    (args.out / "summary.json").write_text(json.dumps({"task": TASK, "level": level, "length": args.length,
                                                        "chain": args.chain,
                                                        "seeds": [seeds[0], seeds[-1]], "policies": summaries},
                                                       indent=1) + "\n")
    print(write_tables(args.out, summaries, args.length, level))
    return summaries


if __name__ == "__main__":
    raise SystemExit(run_cli(main))
