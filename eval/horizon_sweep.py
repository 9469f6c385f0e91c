"""Success vs horizon: one task at one level, swept over task sizes, for each policy.

    python -m eval.horizon_sweep --run runs/seed0 --task reasoning --sizes 1 2 3 4 5 6 --episodes 50 \\
        --level L1 --workers 2 --out eval/sweep-reasoning
    python -m eval.horizon_sweep --policy oracle-subgoal random --low-level oracle --task reasoning \\
        --sizes 1 2 --episodes 3 --out /tmp/sweep-check          # no trained run needed

For each size (the task's size knob, e.g. PickInOrderThenRestore's number of target containers)
and each policy, runs the evaluation seeds FIRST .. FIRST+N-1 (`--seed`, default
`eval.runner.DEFAULT_EVAL_SEED`) at `--level` (default L1); records go to DIR/episodes.jsonl, so
a rerun resumes. Every size is validated (`eval.runner.check_setting`) before anything runs.

Policies: each `--run` is a `cotd` policy (several runs: one line, mean ± std over runs); by
default the oracle-subgoal upper bound (the first run's low-level head on oracle keyframes) is
added; `--policy` names the kinds instead (cotd, oracle-subgoal, random; `--low-level oracle`
for the oracle's own primitive, which needs no run).

Computed per (policy, size), `eval.cli_common.aggregate`: the success rate (mean of the 0/1
episode successes; several runs: the mean of the runs' rates); its error bar: the binomial
standard error sqrt(p (1 - p) / n) for one run, the sample std (ddof 1) of the runs' rates for
several; the 95% Wilson interval; and x = the horizon: the mean over that size's episodes (all
policies, same seeds) of the oracle's keyframe count `record["horizon"]`, the size reported too.

Writes DIR/horizon_sweep.csv (policy, size, horizon, success, error bar, ...),
DIR/horizon_sweep.json (settings, policies, rows) and DIR/horizon_sweep.png: success vs mean
horizon with error bars, one line per policy, the oracle-subgoal upper bound dashed, random
dotted, each point's size on the top axis.
"""

from __future__ import annotations

import csv
import json
import sys
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from eval import cli_common as cc
from eval.runner import check_setting, run_episodes

CSV_FIELDS = ("policy", "kind", "runs", "task", "level", "size", "horizon", "episodes", "successes", "success",
              "err", "err_kind", "std", "wilson_low", "wilson_high", "mean_primitives",
              "episodes_per_min_per_worker", "errors", "labels")
STYLE = {"cotd": "-", "oracle-subgoal": "--", "random": ":"}


def build_parser():
    p = cc.parser("python -m eval.horizon_sweep", __doc__)
    cc.add_policy_args(p, default_kinds=("cotd", "oracle-subgoal"))
    g = p.add_argument_group("settings")
    g.add_argument("--task", required=True, help="task id or alias (rearrange, reasoning, constraints)")
    g.add_argument("--sizes", type=int, nargs="+", required=True, metavar="N",
                   help="task sizes to sweep (the task's SIZE_RANGE; e.g. target containers, blocks)")
    g.add_argument("--level", default="L1", help="train, L1, L2 or L3 (default L1)")
    cc.add_episode_args(p, episodes_default=50)
    return p


def sweep_rows(records: list[dict], policies: list[cc.Policy]) -> list[dict]:
    """The aggregate rows of the sweep, each with `horizon` (the size's mean oracle horizon over
    all policies' episodes), `err` and `err_kind`, sorted by policy then size."""
    groups = {p.label: p.group for p in policies}
    kinds = {p.group: p.spec.kind for p in policies}
    rows = cc.aggregate(records, groups, kinds)
    horizon = {}
    for size in {r["size"] for r in records}:
        h = [r["horizon"] for r in records if r["size"] == size and r.get("horizon") is not None]
        horizon[size] = float(np.mean(h)) if h else float("nan")
    order = list(dict.fromkeys(p.group for p in policies))
    for r in rows:
        r["horizon"] = horizon[r["size"]]
        r["err"] = r["se"]
        r["err_kind"] = "std over runs" if r["std_over"] == "runs" else "binomial standard error"
    return sorted(rows, key=lambda r: (order.index(r["policy"]), r["size"]))


def plot(rows: list[dict], path: Path, task: str, level: str, size_name: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.4), layout="constrained")
    for policy in dict.fromkeys(r["policy"] for r in rows):
        pr = sorted((r for r in rows if r["policy"] == policy), key=lambda r: r["size"])
        kind = pr[0]["kind"]
        err = "± std over runs" if pr[0]["std_over"] == "runs" else "± s.e."
        ax.errorbar([r["horizon"] for r in pr], [r["success"] for r in pr], yerr=[r["err"] for r in pr],
                    linestyle=STYLE.get(kind, "-"), marker="o", capsize=3,
                    label=f"{policy}: {'upper bound, ' if kind == 'oracle-subgoal' else ''}{err}")
    sizes = sorted({(r["size"], r["horizon"]) for r in rows})
    top = ax.secondary_xaxis("top")
    top.set_xticks([h for _, h in sizes if np.isfinite(h)], labels=[str(s) for s, h in sizes if np.isfinite(h)])
    top.set_xlabel(size_name)
    ax.set_xlabel("horizon: mean oracle keyframes per episode")
    ax.set_ylabel("success rate")
    ax.set_ylim(-0.05, 1.05)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    n = max(r["episodes"] // max(r["runs"], 1) for r in rows)
    ax.set_title(f"{task}, level {level}: success vs horizon ({n} episodes per point)", fontsize=10)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Run the sweep; returns {"rows", "records", "paths"}."""
    import tasks

    args = build_parser().parse_args(argv)
    if args.episodes < 1:
        raise ValueError(f"--episodes must be at least 1, got {args.episodes}")
    sizes = list(dict.fromkeys(args.sizes))
    seeds = list(range(args.seed, args.seed + args.episodes))
    # the setting first: an unknown task / level or a size out of range says so before a run is read
    settings = [check_setting(args.task, args.level, s) for s in sizes]
    policies = cc.policy_specs(args.run, args.policy, args.low_level, args.sampler, args.sampling_steps)
    settings = cc.check_all(policies, settings, seeds)
    task, level = settings[0][0], settings[0][1]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    jsonl = out / "episodes.jsonl"
    t0 = time.perf_counter()
    records = []
    for _, _, size in settings:
        for p in policies:
            records += run_episodes(p.spec, task, level, size, seeds, workers=args.workers, out=jsonl,
                                    camera_size=cc.camera_size_for(p.spec, policies, args.camera_size),
                                    progress=not args.no_progress)
    rows = sweep_rows(records, policies)
    paths = {"csv": out / "horizon_sweep.csv", "json": out / "horizon_sweep.json", "png": out / "horizon_sweep.png",
             "episodes": jsonl}
    with open(paths["csv"], "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=CSV_FIELDS, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({**r, "labels": ";".join(r["labels"])})
    size_name = tasks.TASKS[task].SIZE_NAME
    paths["json"].write_text(json.dumps(cc.json_safe({
        "settings": {"task": task, "level": level, "sizes": sizes, "size_name": size_name,
                     "episodes": args.episodes, "first_seed": args.seed, "workers": args.workers},
        "policies": [{**p.spec.to_dict(), "group": p.group} for p in policies],
        "rows": rows, "wall_seconds": time.perf_counter() - t0}), indent=1, allow_nan=False) + "\n")
    plot(rows, paths["png"], task, level, size_name)
    print(f"{'policy':32s} {size_name:>22s} {'horizon':>8s} {'success':>8s} {'± err':>7s}  episodes")
    for r in rows:
        print(f"{r['policy']:32s} {r['size']:22d} {r['horizon']:8.2f} {r['success']:8.3f} {r['err']:7.3f}  "
              f"{r['episodes']}" + (f" ({r['runs']} runs)" if r["runs"] > 1 else ""))
    for k, v in paths.items():
        print(f"{k}: {v}")
    return {"rows": rows, "records": records, "paths": paths}


if __name__ == "__main__":
    sys.exit(cc.run_cli(main))
