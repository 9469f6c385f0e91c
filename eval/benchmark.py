"""Success per task x level for each policy: the paper's tables.

    python -m eval.benchmark --run runs/seed0 runs/seed1 runs/seed2 --policy oracle-subgoal random \\
        --tasks rearrange reasoning constraints --levels L1 L2 L3 --episodes 50 --workers 2 --out eval/bench
    python -m eval.benchmark --policy oracle-subgoal random --low-level oracle \\
        --tasks reasoning --levels L1 --size 2 --episodes 5 --out /tmp/loop-check   # no trained run needed

Runs every (policy, task, level) on the evaluation seeds FIRST .. FIRST+N-1 (`--seed`, default
`eval.runner.DEFAULT_EVAL_SEED`; refused if they overlap a run's training seeds) at task size
`--size` (default: the task's own, possibly sampled per episode). Episode records go to
DIR/episodes.jsonl as they arrive, so a rerun with the same DIR runs only what is missing.
Records are keyed by policy label, task, level, size and seed: runs evaluated into separate DIRs
pool without a new episode when their episodes.jsonl files are concatenated into one DIR and
the command is given all the runs.

Policies: each `--run` is a `cotd` policy; `--policy oracle-subgoal` adds the upper bound (oracle
keyframes as subgoals, the FIRST run's learned low-level head acting; `--low-level oracle`: the
oracle's own primitive, no run needed: a check of the loop), `--policy random` the lower bound.

Computed per (policy, task, level), `eval.cli_common.aggregate`:

- one run (or a baseline): success = mean of the per-episode successes (0/1) over the N
  evaluation episodes, ± their std (population, sqrt(p (1 - p))), and the 95% Wilson score
  interval of successes / N;
- several runs (training seeds of one config, reported as "cotd (K runs)"): each run's success
  rate over its N episodes, then mean ± sample std (ddof 1) over the K rates; the Wilson interval
  is on the K x N pooled episodes; each run's own row is kept too (CSV/JSON, a second table);
- episodes/min per worker (60 / mean episode wall seconds, env builds not counted), mean
  primitives per episode (errored episodes left out), mean oracle horizon, errored episodes.

Writes DIR/benchmark.csv (one row per policy x task x level; several-run groups and their runs),
DIR/benchmark.json (the settings, the policies and the same rows), DIR/benchmark.md (the tables,
footnoted), and prints the Markdown and the paths.
"""

from __future__ import annotations

import csv
import json
import sys
import time
from pathlib import Path
from typing import Any, Sequence

from eval import cli_common as cc
from eval.runner import run_episodes

CSV_FIELDS = ("policy", "kind", "runs", "task", "level", "size", "episodes", "successes", "success", "std",
              "std_over", "se", "wilson_low", "wilson_high", "mean_primitives", "executed", "mean_horizon",
              "episodes_per_min_per_worker", "errors", "labels")
DEFAULT_TASKS = ("rearrange", "reasoning", "constraints")


def build_parser():
    p = cc.parser("python -m eval.benchmark", __doc__)
    cc.add_policy_args(p, default_kinds=("cotd",))
    g = p.add_argument_group("settings")
    g.add_argument("--tasks", nargs="+", default=list(DEFAULT_TASKS), metavar="TASK",
                   help="task ids or aliases (rearrange, reasoning, constraints)")
    g.add_argument("--levels", nargs="+", default=["L1", "L2", "L3"], metavar="LEVEL", help="train, L1, L2, L3")
    g.add_argument("--size", type=int, default=None,
                   help="task size (default: the task's own, possibly sampled per episode)")
    cc.add_episode_args(p, episodes_default=50)
    return p


# ---------------------------------------------------------------------------------- tables
def _cell(row: dict) -> str:
    if not row["episodes"]:
        return "n/a"
    if row["errors"] == row["episodes"]:  # nothing was measured: never a 0 % that reads as a result
        return f"error ({row['errors']}/{row['episodes']})"
    if row["errors"]:
        return f"{_rate(row)} ({row['errors']}/{row['episodes']} errored)"
    return _rate(row)


def _rate(row: dict) -> str:
    s = f"{cc.fmt_pct(row['success'])} ± {cc.fmt_pct(row['std'])}"
    if row["std_over"] == "runs":
        return f"{s} ({row['runs']} runs) [{cc.fmt_pct(row['wilson_low'], 0)}, {cc.fmt_pct(row['wilson_high'], 0)}]"
    return f"{s} [{cc.fmt_pct(row['wilson_low'], 0)}, {cc.fmt_pct(row['wilson_high'], 0)}]"


def _setting_name(task: str, level: str, size) -> str:
    return f"{task.removesuffix('-v1')} {level}" + ("" if size is None else f" size {size}")


def _table(rows: list[dict], policies: list[str], cell, mark_best: bool = False) -> list[str]:
    """Rows = policies, columns = (task, level, size) settings, as the reference's main table.
    `mark_best`: the highest success per column among the trained methods (kind "cotd": not the
    upper bound or random) in bold, ties included."""
    settings = list(dict.fromkeys((r["task"], r["level"], r["size"]) for r in rows))
    at = {(r["policy"], r["task"], r["level"], r["size"]): r for r in rows}
    best = {}
    if mark_best:
        for setting in settings:
            rates = [at[(p, *setting)]["success"] for p in policies
                     if (p, *setting) in at and at[(p, *setting)].get("kind") == "cotd"
                     and at[(p, *setting)]["success"] is not None]
            if len(rates) > 1:
                best[setting] = max(rates)
    head = ["policy", *(_setting_name(*s) for s in settings)]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] + [":---:"] * len(settings)) + "|"]
    for p in policies:
        cells = []
        for setting in settings:
            row = at.get((p, *setting))
            text = "–" if row is None else cell(row)
            if row is not None and row.get("kind") == "cotd" and setting in best and row["success"] == best[setting]:
                text = f"**{text}**"
            cells.append(text)
        lines.append("| " + " | ".join([p, *cells]) + " |")
    return lines


def markdown(rows: list[dict], run_rows: list[dict], episodes: int, first_seed: int) -> str:
    policies = list(dict.fromkeys(r["policy"] for r in rows))
    out = [f"### Success rate (%), {episodes} evaluation episodes per setting (seeds {first_seed}.."
           f"{first_seed + episodes - 1})", ""]
    out += _table(rows, policies, _cell, mark_best=True)
    out += ["", "Success = mean ± std [95% Wilson interval], in %; in bold the best trained method per column. "
            "One run (and the baselines): the mean over the "
            "evaluation episodes ± the std of the per-episode successes (0/1, population std sqrt(p(1-p))), "
            "not a spread over training seeds. \"(K runs)\": the mean ± sample std (ddof 1) over K runs' "
            "success rates (training seeds), the Wilson interval on their pooled episodes."]
    if run_rows:
        run_policies = list(dict.fromkeys(r["policy"] for r in run_rows))
        out += ["", "### Per run (success %, mean ± per-episode std [95% Wilson])", ""]
        out += _table(run_rows, run_policies, _cell)
    out += ["", "### Throughput: episodes/min per worker · mean primitives per episode · share executed", ""]
    out += _table(rows, policies, lambda r: f"{r['episodes_per_min_per_worker']:.1f} · {r['mean_primitives']:.2f}"
                  f" · {cc.fmt_pct(r['executed'], 0)}%" + (f" ({r['errors']} errors)" if r["errors"] else ""))
    return "\n".join(out) + "\n"


def write_csv(path: Path, rows: list[dict]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=CSV_FIELDS, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            r = cc.json_safe(r)  # NaN (nothing measured) as an empty field
            w.writerow({**r, "size": "" if r["size"] is None else r["size"], "labels": ";".join(r["labels"])})


# ---------------------------------------------------------------------------------- main
def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Run the benchmark; returns {"rows", "run_rows", "records", "paths", "markdown"}."""
    args = build_parser().parse_args(argv)
    if args.episodes < 1:
        raise ValueError(f"--episodes must be at least 1, got {args.episodes}")
    policies = cc.policy_specs(args.run, args.policy, args.low_level, args.sampler, args.sampling_steps,
                               args.subgoal_from, args.done_from)
    seeds = list(range(args.seed, args.seed + args.episodes))
    settings = cc.check_all(policies, [(t, lv, args.size) for t in dict.fromkeys(args.tasks) for lv in
                                       dict.fromkeys(args.levels)], seeds)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    jsonl = out / "episodes.jsonl"
    t0 = time.perf_counter()
    records = []
    for p in policies:
        cam = cc.camera_size_for(p.spec, policies, args.camera_size)
        for task, level, size in settings:
            records += run_episodes(p.spec, task, level, size, seeds, workers=args.workers, out=jsonl,
                                    camera_size=cam, progress=not args.no_progress)
    groups = {p.label: p.group for p in policies}
    kinds = {p.group: p.spec.kind for p in policies}
    rows = cc.aggregate(records, groups, kinds)
    multi = {g for g in groups.values() if list(groups.values()).count(g) > 1}
    run_rows = cc.aggregate([r for r in records if groups[r["policy"]] in multi],
                            kinds={p.label: p.spec.kind for p in policies}) if multi else []
    paths = {"csv": out / "benchmark.csv", "json": out / "benchmark.json", "md": out / "benchmark.md",
             "episodes": jsonl}
    md = markdown(rows, run_rows, args.episodes, args.seed)
    write_csv(paths["csv"], rows + run_rows)
    paths["md"].write_text(md)
    paths["json"].write_text(json.dumps(cc.json_safe({
        "settings": {"tasks": list(dict.fromkeys(t for t, _, _ in settings)),
                     "levels": list(dict.fromkeys(lv for _, lv, _ in settings)), "size": args.size,
                     "episodes": args.episodes, "first_seed": args.seed, "seeds": [seeds[0], seeds[-1]],
                     "workers": args.workers},
        "policies": [{**p.spec.to_dict(), "group": p.group} for p in policies],
        "rows": rows, "run_rows": run_rows, "wall_seconds": time.perf_counter() - t0,
    }), indent=1, default=str, allow_nan=False) + "\n")
    print(md)
    for k, v in paths.items():
        print(f"{k}: {v}")
    return {"rows": rows, "run_rows": run_rows, "records": records, "paths": paths, "markdown": md}


if __name__ == "__main__":
    sys.exit(cc.run_cli(main))
