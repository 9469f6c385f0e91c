"""Oracle success per task x level x size (by default the default size and the largest).

    python -m tasks.check_oracles                       # 100 seeds default size, 50 largest
    python -m tasks.check_oracles --seeds 10 --largest-seeds 5 --tasks RearrangeThenRestore-v1
    python -m tasks.check_oracles --tasks constraints --levels L1 --sizes 5 --first-seed 500000

Prints a table (and writes it as JSON with --out) with success k/n, mean keyframes and primitive
calls (a failed primitive is a call without a keyframe), seconds per episode, the failure reasons
and, for every failed episode, its seed and the episode's parameters (e.g. the number of blocks
and the quantifier). --episodes-out writes one JSON line per episode. Seeds run in parallel
worker processes (--workers 1: in this process).
"""

from __future__ import annotations

import argparse
import collections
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
    from tasks.oracle import run_oracle

    env = cache[key]
    r = run_oracle(env, seed)
    extra = env.unwrapped.episode.extra
    # the episode's scalar parameters (sizes, quantifier, demand, ...) say which kind of scene failed
    params = {k: v for k, v in extra.items() if isinstance(v, (bool, int, float, str)) or v is None}
    return {"task": task_id, "level": level, "size": size, "seed": seed, "success": r.success,
            "keyframes": r.num_keyframes, "primitives": len(r.primitive_infos), "horizon": r.horizon,
            "seconds": r.seconds, "failure": r.failure, "episode": params}


def _reason(failure: str | None) -> str:
    """Failure text without numbers, so that equal causes group together."""
    return re.sub(r"-?\d+(\.\d+)?", "#", failure or "")[:160]


def _sizes(spec: list[str], cls) -> list[int | None]:
    """`--sizes` entries: "default" (None), "largest", "all" (1 .. largest) or an integer."""
    out: list[int | None] = []
    largest = cls.max_size_that_fits()
    for s in spec:
        if s == "default":
            out.append(None)
        elif s == "largest":
            out.append(largest)
        elif s == "all":
            out += list(range(cls.SIZE_RANGE[0], largest + 1))
        else:
            out.append(cls.check_size(int(s)))
    return list(dict.fromkeys(out))


def main(argv=None):
    from tasks import TASKS, check_task_id
    from cotd_maniskill.assets.partitions import LEVELS, check_level

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="*", default=None, help=f"task ids or aliases (default: all of {sorted(TASKS)})")
    parser.add_argument("--levels", nargs="*", default=list(LEVELS))
    parser.add_argument("--sizes", nargs="*", default=["default", "largest"],
                        help="sizes to run: default, largest, all (1 .. largest) or integers (default: default largest)")
    parser.add_argument("--seeds", type=int, default=100, help="seeds per task x level x size (but the largest)")
    parser.add_argument("--largest-seeds", type=int, default=50, help="seeds per task x level at the largest size")
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=max(1, (os.cpu_count() or 2)))
    parser.add_argument("--out", type=Path, default=None, help="write the table as JSON here")
    parser.add_argument("--episodes-out", type=Path, default=None, help="write every episode as a JSON line here")
    args = parser.parse_args(argv)
    task_ids = [check_task_id(t) for t in (args.tasks or sorted(TASKS))]
    levels = [check_level(lv) for lv in args.levels]

    jobs = []
    for task_id in task_ids:
        cls = TASKS[task_id]
        largest = cls.max_size_that_fits()
        for level in levels:
            for size in _sizes(args.sizes, cls):
                n = args.largest_seeds if size == largest else args.seeds
                jobs += [(task_id, level, size, args.first_seed + s) for s in range(n)]

    rows = collections.OrderedDict()
    episodes = []
    t0 = time.perf_counter()
    if args.workers == 1:
        results = map(_run_one, jobs)
        pool = None
    else:
        pool = mp.get_context("spawn").Pool(args.workers)
        results = pool.imap(_run_one, jobs, chunksize=5)
    try:
        for ep in tqdm(results, total=len(jobs), desc="oracle episodes"):
            episodes.append(ep)
            row = rows.setdefault((ep["task"], ep["level"], ep["size"]), {
                "n": 0, "ok": 0, "keyframes": 0, "primitives": 0, "seconds": 0.0, "horizon_mismatch": 0,
                "failures": collections.Counter(), "failed": []})
            row["n"] += 1
            row["ok"] += ep["success"]
            row["keyframes"] += ep["keyframes"]
            row["primitives"] += ep["primitives"]
            row["seconds"] += ep["seconds"]
            row["horizon_mismatch"] += ep["success"] and ep["keyframes"] != ep["horizon"]
            if not ep["success"]:
                row["failures"][_reason(ep["failure"])] += 1
                row["failed"].append(ep)
    finally:
        if pool is not None:
            pool.terminate()
        for env in _run_one.__dict__.pop("envs", {}).values():  # this process's (--workers 1)
            env.close()

    print(f"\n{'task':28s} {'level':5s} {'size':>7s} {'success':>9s} {'rate':>7s} {'keyframes':>9s} "
          f"{'prims':>6s} {'s/ep':>6s}")
    table = []
    for (task_id, level, size), row in rows.items():
        n = row["n"]
        size_name = "default" if size is None else str(size)
        print(f"{task_id:28s} {level:5s} {size_name:>7s} {row['ok']:>4d}/{n:<4d} {100 * row['ok'] / n:6.1f}% "
              f"{row['keyframes'] / n:9.2f} {row['primitives'] / n:6.2f} {row['seconds'] / n:6.2f}")
        table.append({"task": task_id, "level": level, "size": size_name, "success": row["ok"], "episodes": n,
                      "mean_keyframes": row["keyframes"] / n, "mean_primitives": row["primitives"] / n,
                      "seconds_per_episode": row["seconds"] / n,
                      "successes_with_keyframes_not_horizon": row["horizon_mismatch"],
                      "failures": dict(row["failures"]), "failed_seeds": [ep["seed"] for ep in row["failed"]],
                      "failed_episodes": [{k: ep[k] for k in ("seed", "episode", "failure")} for ep in row["failed"]]})
    for entry in table:
        where = f"{entry['task']} {entry['level']} size {entry['size']}"
        for reason, count in entry["failures"].items():
            print(f"  {where}: {count} x {reason}")
        for ep in entry["failed_episodes"]:
            params = " ".join(f"{k}={v}" for k, v in ep["episode"].items())
            print(f"    seed {ep['seed']}: {params}")
        if entry["successes_with_keyframes_not_horizon"]:
            print(f"  {where}: {entry['successes_with_keyframes_not_horizon']} successes with keyframes != horizon")
    print(f"{len(jobs)} episodes in {time.perf_counter() - t0:.0f} s with {args.workers} workers")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(table, indent=2))
        print(f"wrote {args.out}")
    if args.episodes_out:
        args.episodes_out.parent.mkdir(parents=True, exist_ok=True)
        args.episodes_out.write_text("".join(json.dumps(ep) + "\n" for ep in episodes))
        print(f"wrote {args.episodes_out}")
    return table


if __name__ == "__main__":
    main()
