"""Oracle success per task x level, at the default size and at the largest size.

    python -m tasks.check_oracles                       # 100 seeds default size, 50 largest
    python -m tasks.check_oracles --seeds 10 --largest-seeds 5 --tasks RearrangeThenRestore-v1

Prints a table (and writes it as JSON with --out) with success k/n, mean horizon, seconds per
episode, and the failure reasons of what failed. Seeds run in parallel worker processes.
"""

from __future__ import annotations

import argparse
import collections
import gc
import json
import multiprocessing as mp
import os
import re
import time
from pathlib import Path

from tqdm import tqdm


def _run_one(job):
    task_id, level, size, seed = job
    # one env per (task, level, size) per worker process, reused across seeds
    key = (task_id, level, size)
    cache = _run_one.__dict__.setdefault("envs", {})
    if key not in cache:
        from tasks.oracle import make_task_env

        for env in cache.values():
            env.close()
        cache.clear()
        cache[key] = make_task_env(task_id, level=level, size=size, camera_size=64)
        gc.freeze()  # ManiSkill's gc.collect() at every reconfiguring reset: 0.25 s -> 0.04 s
    from tasks.oracle import run_oracle

    r = run_oracle(cache[key], seed)
    return key, seed, r.success, r.num_keyframes, r.horizon, r.seconds, r.failure


def _reason(failure: str | None) -> str:
    """Failure text without numbers, so that equal causes group together."""
    return re.sub(r"-?\d+(\.\d+)?", "#", failure or "")[:160]


def main(argv=None):
    from tasks import TASKS, check_task_id
    from cotd_maniskill.assets.partitions import LEVELS, check_level

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="*", default=None, help=f"task ids (default: all of {sorted(TASKS)})")
    parser.add_argument("--levels", nargs="*", default=list(LEVELS))
    parser.add_argument("--seeds", type=int, default=100, help="seeds per task x level at the default size")
    parser.add_argument("--largest-seeds", type=int, default=50, help="seeds per task x level at the largest size")
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=max(1, (os.cpu_count() or 2)))
    parser.add_argument("--out", type=Path, default=None, help="write the table as JSON here")
    args = parser.parse_args(argv)
    task_ids = [check_task_id(t) for t in (args.tasks or sorted(TASKS))]
    levels = [check_level(lv) for lv in args.levels]

    jobs = []
    for task_id in task_ids:
        largest = TASKS[task_id].max_size_that_fits()
        for level in levels:
            jobs += [(task_id, level, None, args.first_seed + s) for s in range(args.seeds)]
            jobs += [(task_id, level, largest, args.first_seed + s) for s in range(args.largest_seeds)]

    rows = collections.OrderedDict()
    t0 = time.perf_counter()
    ctx = mp.get_context("spawn")
    with ctx.Pool(args.workers) as pool:
        for key, seed, ok, keyframes, horizon, seconds, failure in tqdm(
            pool.imap(_run_one, jobs, chunksize=5), total=len(jobs), desc="oracle episodes"
        ):
            row = rows.setdefault(key, {"n": 0, "ok": 0, "keyframes": 0, "seconds": 0.0,
                                        "horizon_mismatch": 0, "failures": collections.Counter(), "failed_seeds": []})
            row["n"] += 1
            row["ok"] += ok
            row["keyframes"] += keyframes
            row["seconds"] += seconds
            row["horizon_mismatch"] += ok and keyframes != horizon
            if not ok:
                row["failures"][_reason(failure)] += 1
                row["failed_seeds"].append(seed)

    print(f"\n{'task':28s} {'level':5s} {'size':>7s} {'success':>9s} {'rate':>7s} {'keyframes':>9s} {'s/ep':>6s}")
    table = []
    for (task_id, level, size), row in rows.items():
        n = row["n"]
        size_name = "default" if size is None else str(size)
        print(f"{task_id:28s} {level:5s} {size_name:>7s} {row['ok']:>4d}/{n:<4d} {100 * row['ok'] / n:6.1f}% "
              f"{row['keyframes'] / n:9.2f} {row['seconds'] / n:6.2f}")
        table.append({"task": task_id, "level": level, "size": size_name, "success": row["ok"], "episodes": n,
                      "mean_keyframes": row["keyframes"] / n, "seconds_per_episode": row["seconds"] / n,
                      "successes_with_keyframes_not_horizon": row["horizon_mismatch"],
                      "failures": dict(row["failures"]), "failed_seeds": row["failed_seeds"]})
    for entry in table:
        for reason, count in entry["failures"].items():
            print(f"  {entry['task']} {entry['level']} size {entry['size']}: {count} x {reason}")
        if entry["successes_with_keyframes_not_horizon"]:
            print(f"  {entry['task']} {entry['level']} size {entry['size']}: "
                  f"{entry['successes_with_keyframes_not_horizon']} successes with keyframes != horizon")
    print(f"{len(jobs)} episodes in {time.perf_counter() - t0:.0f} s with {args.workers} workers")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(table, indent=2))
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
