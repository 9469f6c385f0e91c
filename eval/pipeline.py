"""The whole pipeline on a small embedded default, CPU only (`make demo` runs it):

1. demonstrations (`cotd_maniskill.gen_demos`): oracle episodes of one task at every size of
   the sweep, train level, into OUT/demos/train; a few held-out L1 episodes into OUT/demos/heldout;
2. training (`agents.train`): every stage of CoTDiffusion at a small preset into OUT/run, the
   low-level head first and longest (`--low-level-steps`: it is cheap, and the upper-bound
   line of step 4 is only as good as the head);
3. subgoal quality (`eval.subgoal_quality`): generated subgoals vs the oracle's keyframes of
   the held-out episodes, per sampler, with latency, into OUT/subgoal_quality;
4. the horizon sweep (`eval.horizon_sweep`): closed-loop success vs horizon at L1 for the
   trained policy, the oracle-subgoal upper bound (the same low-level head driven by the
   oracle's keyframes), the loop's own ceiling (oracle keyframes and the oracle's primitives:
   it must solve what the oracle solves) and the random lower bound, into OUT/horizon_sweep
   (CSV, JSON, PNG).

Every step resumes: a rerun skips the demonstrations, training and episodes already done, so
an interrupted `make demo` continues where it stopped. The defaults are sized to finish in a
few minutes on a 2-core machine; they show that every part works end to end, not what the
method reaches: a cpu-tiny model trained for a few hundred steps on two dozen episodes at 32 px
solves nothing in the closed loop, its low-level head on the oracle's subgoals solves most
(the same head alone on 20 size-1 episodes: 17/20, docs/results.md), and the oracle ceiling
line is at 1. For real numbers: docs/results.md (the full-scale commands:
README.md#commands).

    python -m eval.pipeline                         # the default: reasoning, sizes 1 2 3, cpu-tiny
    python -m eval.pipeline --task constraints --sizes 1 2 --steps 400 --out outputs/sweep-demo
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

DEFAULTS = dict(task="reasoning", sizes=(1, 2, 3), train_episodes=8, heldout_episodes=3, eval_episodes=4,
                preset="cpu-tiny", steps=300, low_level_steps=1000, obs_res=32, workers=2)


def _step(title: str):
    print(f"\n=== {title}", flush=True)
    return time.perf_counter()


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="python -m eval.pipeline", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("outputs/pipeline"))
    p.add_argument("--task", default=DEFAULTS["task"], help="task id or alias")
    p.add_argument("--sizes", type=int, nargs="+", default=list(DEFAULTS["sizes"]),
                   help="task sizes: trained on all of them, swept over")
    p.add_argument("--train-episodes", type=int, default=DEFAULTS["train_episodes"], help="demonstration seeds per size")
    p.add_argument("--heldout-episodes", type=int, default=DEFAULTS["heldout_episodes"],
                   help="held-out L1 demonstration seeds per size (subgoal quality)")
    p.add_argument("--eval-episodes", type=int, default=DEFAULTS["eval_episodes"], help="closed-loop episodes per size")
    p.add_argument("--preset", default=DEFAULTS["preset"])
    p.add_argument("--steps", type=int, default=DEFAULTS["steps"], help="optimiser steps per training stage")
    p.add_argument("--low-level-steps", type=int, default=DEFAULTS["low_level_steps"],
                   help="optimiser steps of the low-level stage (at least --steps)")
    p.add_argument("--obs-res", type=int, default=DEFAULTS["obs_res"])
    p.add_argument("--workers", type=int, default=DEFAULTS["workers"])
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    for name in ("train_episodes", "heldout_episodes", "eval_episodes", "steps", "low_level_steps", "obs_res",
                 "workers"):
        if getattr(args, name) <= 0:
            p.error(f"--{name.replace('_', '-')} must be > 0")
    return args


def main(argv=None) -> dict:
    args = parse_args(argv)
    import tasks
    from agents import train
    from cotd_maniskill import gen_demos
    from eval import horizon_sweep, subgoal_quality
    from eval.runner import DEFAULT_EVAL_SEED, check_setting

    task = tasks.check_task_id(args.task)
    for size in args.sizes:
        check_setting(task, "L1", size)
    out = args.out
    demos, heldout, run = out / "demos" / "train", out / "demos" / "heldout", out / "run"
    timings = {}
    quiet = ["--no-progress"] if args.no_progress else []

    t = _step(f"1/4 demonstrations: {task}, sizes {args.sizes}, {args.train_episodes} train + "
              f"{args.heldout_episodes} held-out L1 seeds per size, {args.obs_res} px")
    for i, size in enumerate(args.sizes):
        # disjoint seed ranges per size, so that every training seed is a different episode
        common = ["--task", task, "--size", str(size), "--obs-res", str(args.obs_res), "--workers", str(args.workers)]
        gen_demos.main([*common, "--level", "train", "--num-episodes", str(args.train_episodes),
                        "--seed", str(i * 100_000), "--out", str(demos)])
        gen_demos.main([*common, "--level", "L1", "--num-episodes", str(args.heldout_episodes),
                        "--seed", str(DEFAULT_EVAL_SEED + 500_000 + i * 100_000), "--out", str(heldout)])
    timings["demonstrations"] = time.perf_counter() - t

    low_level_steps = max(args.low_level_steps, args.steps)
    t = _step(f"2/4 training: {args.preset}, the low-level head {low_level_steps} steps, the other stages "
              f"{args.steps} each, into {run}")
    common = ["--data", str(demos), "--out", str(run), "--preset", args.preset, "--resume", *quiet]
    train.main([*common, "--stage", "low-level", "--steps", str(low_level_steps)])
    train.main([*common, "--stage", "all", "--steps", str(args.steps)])  # the head: already trained, skipped
    timings["training"] = time.perf_counter() - t

    t = _step("3/4 subgoal quality on the held-out L1 episodes")
    subgoal_quality.main(["--policy", str(run / "policy"), "--data", str(heldout), "--samples", "6",
                          "--samplers", "ddim:50", "dpm++:10", "--out", str(out / "subgoal_quality")])
    timings["subgoal_quality"] = time.perf_counter() - t

    t = _step(f"4/4 horizon sweep at L1: sizes {args.sizes}, {args.eval_episodes} episodes each")
    horizon_sweep.main(["--run", str(run), "--task", task, "--level", "L1", "--sizes", *map(str, args.sizes),
                        "--episodes", str(args.eval_episodes), "--policy", "cotd", "oracle-subgoal", "random", "--low-level", "learned", "oracle",
                        "--workers", str(args.workers), "--out", str(out / "horizon_sweep")])
    timings["horizon_sweep"] = time.perf_counter() - t

    summary = {"task": task, "sizes": args.sizes, "run": str(run), "seconds": timings,
               "outputs": {"demonstrations": str(demos), "policy": str(run / "policy"),
                           "subgoal_quality": str(out / "subgoal_quality"), "horizon_sweep": str(out / "horizon_sweep")}}
    (out / "pipeline.json").write_text(json.dumps(summary, indent=2) + "\n")
    print("\n=== done in " + ", ".join(f"{k} {v:.0f} s" for k, v in timings.items()))
    for name, path in summary["outputs"].items():
        print(f"  {name:16s} {path}")
    print(f"  {'summary':16s} {out / 'pipeline.json'}")
    return summary


if __name__ == "__main__":
    main()
    sys.exit(0)
