"""Success vs horizon: each task at one level, swept over task sizes, for each policy.

    python -m eval.horizon_sweep            # the latest run under runs/, its tasks, 3 sizes, 5 episodes
    python -m eval.horizon_sweep --run runs/seed0 --task reasoning --sizes 1 2 3 4 5 6 --episodes 50 \\
        --level L1 --workers 2 --out eval/sweep-reasoning
    python -m eval.horizon_sweep --policy oracle-subgoal random --low-level oracle --task reasoning \\
        --sizes 1 2 --episodes 3 --out /tmp/sweep-check          # no trained run needed

Defaults: when the policies need a run and no `--run` is given, the run under runs/ whose policy
was written last (`agents.runs.latest_run`, where `python -m agents.train` writes); `--task`: the
tasks of that run's training data (RUN/data.json); `--sizes`: each task's 3 smallest sizes that
fit; `--episodes`: 50 with `--task`, 5 without (a first look); `--out`: RUN/horizon_sweep/<task>
(an explicit `--out` with several tasks: OUT/<task>). The defaults taken are printed in one line.

For each task, each size (the task's size knob, e.g. PickInOrderThenRestore's number of target containers)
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

from agents.runs import latest_run, run_manifest
from eval import cli_common as cc
from eval.policies import LOW_LEVELS, POLICY_KINDS
from eval.runner import check_setting, run_episodes

CSV_FIELDS = ("policy", "kind", "runs", "task", "level", "size", "horizon", "episodes", "successes", "success",
              "err", "err_kind", "std", "wilson_low", "wilson_high", "mean_primitives",
              "episodes_per_min_per_worker", "errors", "labels")
#: Sizes swept per task without --sizes: the task's smallest ones that fit.
DEFAULT_SIZE_COUNT = 3
EPISODES_WITH_TASK, EPISODES_BARE = 50, 5
SWEEP_DIR = "horizon_sweep"


def build_parser():
    p = cc.parser("python -m eval.horizon_sweep", __doc__)
    cc.add_policy_args(p, default_kinds=("cotd", "oracle-subgoal"),
                       run_default="when a policy needs a run, the latest under runs/ (agents.runs.latest_run)")
    g = p.add_argument_group("settings")
    g.add_argument("--task", nargs="+", default=None, metavar="TASK",
                   help="task ids or aliases (rearrange, reasoning, constraints); default: the tasks of the "
                        "run's training data (RUN/data.json)")
    g.add_argument("--sizes", type=int, nargs="+", default=None, metavar="N",
                   help=f"task sizes to sweep (the task's SIZE_RANGE; e.g. target containers, blocks); default: "
                        f"each task's {DEFAULT_SIZE_COUNT} smallest that fit")
    g.add_argument("--level", default="L1", help="train, L1, L2 or L3 (default L1)")
    cc.add_episode_args(p, defaults_help={
        "episodes": f"{EPISODES_WITH_TASK} with --task, {EPISODES_BARE} without",
        "out": f"RUN/{SWEEP_DIR}/<task> of the first run; with several tasks an explicit --out holds OUT/<task>"})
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
        kind = POLICY_KINDS.get(pr[0]["kind"])
        err = "± std over runs" if pr[0]["std_over"] == "runs" else "± s.e."
        ax.errorbar([r["horizon"] for r in pr], [r["success"] for r in pr], yerr=[r["err"] for r in pr],
                    linestyle=kind.line_style, marker="o", capsize=3,
                    label=f"{policy}: {kind.legend_note + ', ' if kind.legend_note else ''}{err}")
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


def policies_need_run(kinds: Sequence[str], low_levels: Sequence[str]) -> bool:
    """Whether any policy the command names needs a training run."""
    return any(POLICY_KINDS.get(k).needs_run(low)
               for k in kinds for low in (low_levels if POLICY_KINDS.get(k).takes_low_level else LOW_LEVELS[:1]))


def default_sizes(task_cls) -> list[int]:
    """The task's `DEFAULT_SIZE_COUNT` smallest sizes that fit the workspace."""
    lo = task_cls.SIZE_RANGE[0]
    return list(range(lo, min(lo + DEFAULT_SIZE_COUNT, task_cls.max_size_that_fits() + 1)))


def resolve_defaults(args) -> tuple[dict[str, list[int]], dict[str, Path], dict[str, str]]:
    """Fill the flags left out (see the module docstring) into `args` (--run, --task as task ids,
    --episodes); returns ({task: sizes}, {task: output directory}, {flag: default taken, as printed})."""
    import tasks

    chosen: dict[str, str] = {}
    if not args.run and policies_need_run(args.policy, args.low_level):
        args.run = [str(latest_run())]
        chosen["run"] = args.run[0]
    if args.task is None:
        manifest = run_manifest(args.run[0]) if args.run else None
        if not manifest or not manifest.get("seeds"):
            raise ValueError("give --task: " + ("no run named (the default tasks are a run's training data)"
                                                if not args.run else f"{args.run[0]} records no training data "
                                                                     f"(RUN/data.json)"))
        args.task = sorted(manifest["seeds"])
        chosen["task"] = " ".join(args.task)
    args.task = list(dict.fromkeys(tasks.check_task_id(t) for t in args.task))
    if args.sizes is None:
        sizes = {t: default_sizes(tasks.TASKS[t]) for t in args.task}
        chosen["sizes"] = ", ".join(f"{' '.join(map(str, v))} ({t})" for t, v in sizes.items())
    else:
        sizes = {t: list(dict.fromkeys(args.sizes)) for t in args.task}
    if args.episodes is None:
        args.episodes = EPISODES_WITH_TASK if "task" not in chosen else EPISODES_BARE
        chosen["episodes"] = str(args.episodes)
    if args.out is None:
        if not args.run:
            raise ValueError("give --out: no run named (the default output directory is under the run)")
        outs = {t: Path(args.run[0]) / SWEEP_DIR / t for t in args.task}
        chosen["out"] = str(Path(args.run[0]) / SWEEP_DIR / "<task>")
    else:
        outs = {t: Path(args.out) if len(args.task) == 1 else Path(args.out) / t for t in args.task}
    return sizes, outs, chosen


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Run the sweep of every task; returns {"rows" (of all tasks), "records", "paths" {task: {csv,
    json, png, episodes}}}."""
    args = build_parser().parse_args(argv)
    if args.episodes is not None and args.episodes < 1:
        raise ValueError(f"--episodes must be at least 1, got {args.episodes}")
    sizes, outs, chosen = resolve_defaults(args)
    if chosen:
        print("eval.horizon_sweep: defaults: " + " ".join(f"--{k} {v}" for k, v in chosen.items()), file=sys.stderr,
              flush=True)
    seeds = list(range(args.seed, args.seed + args.episodes))
    # the settings first: an unknown task / level or a size out of range says so before a run is read
    settings = {t: [check_setting(t, args.level, size) for size in task_sizes] for t, task_sizes in sizes.items()}
    policies = cc.policy_specs(args.run, args.policy, args.low_level, args.sampler, args.sampling_steps,
                               args.subgoal_from, args.done_from)
    settings = {t: cc.check_all(policies, s, seeds) for t, s in settings.items()}
    result: dict[str, Any] = {"rows": [], "records": [], "paths": {}}
    for task, task_settings in settings.items():
        swept = sweep_task(args, task, task_settings, policies, seeds, outs[task])
        result["rows"] += swept["rows"]
        result["records"] += swept["records"]
        result["paths"][task] = swept["paths"]
    return result


def sweep_task(args, task: str, settings: list[tuple[str, str, int | None]], policies: list[cc.Policy],
               seeds: list[int], out: Path) -> dict[str, Any]:
    """One task's sweep into `out`; returns {"rows", "records", "paths"}."""
    import tasks

    level = settings[0][1]
    sizes = [size for _, _, size in settings]
    out.mkdir(parents=True, exist_ok=True)
    jsonl = out / "episodes.jsonl"
    t0 = time.perf_counter()
    records = []
    for size in sizes:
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
        for r in map(cc.json_safe, rows):  # NaN (nothing measured) as an empty field
            w.writerow({**r, "labels": ";".join(r["labels"])})
    size_name = tasks.TASKS[task].SIZE_NAME
    paths["json"].write_text(json.dumps(cc.json_safe({
        "settings": {"task": task, "level": level, "sizes": sizes, "size_name": size_name,
                     "episodes": args.episodes, "first_seed": args.seed, "workers": args.workers},
        "policies": [{**p.spec.to_dict(), "group": p.group} for p in policies],
        "rows": rows, "wall_seconds": time.perf_counter() - t0}), indent=1, allow_nan=False) + "\n")
    plot(rows, paths["png"], task, level, size_name)
    print(f"{task}, level {level}:")
    print(f"{'policy':32s} {size_name:>22s} {'horizon':>8s} {'success':>8s} {'± err':>7s}  episodes")
    for r in rows:
        if r["errors"] == r["episodes"]:  # nothing was measured: never a 0 that reads as a result
            print(f"{r['policy']:32s} {r['size']:22d} {'':8s} {'error':>8s} {'':7s}  {r['errors']}/{r['episodes']} errored")
            continue
        print(f"{r['policy']:32s} {r['size']:22d} {r['horizon']:8.2f} {r['success']:8.3f} {r['err']:7.3f}  "
              f"{r['episodes']}" + (f" ({r['runs']} runs)" if r["runs"] > 1 else "")
              + (f" ({r['errors']} errored)" if r["errors"] else ""))
    for k, v in paths.items():
        print(f"{k}: {v}")
    return {"rows": rows, "records": records, "paths": paths}


if __name__ == "__main__":
    sys.exit(cc.run_cli(main))
