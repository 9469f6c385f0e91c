"""A benchmark of CoTDiffusion training that prints a table.

    python -m agents.bench train --data data/demos --preset cpu-small --steps 20 --workers 2
    python -m agents.bench train --data data/demos --preset cpu-small --steps 10 --mixed-precision no bf16

`train`: each stage (align, planner, low-level) run for --steps optimiser steps by the trainer
itself (`python -m agents.train` into a temporary run directory, --stage all), then per stage: the
batch, seconds per step, samples per second and the share of the step spent waiting for the
DataLoader's next batch (target <= 5 %), from the run's metrics.jsonl (`step_s`, `data_wait_s`).
The first step of a stage (worker start-up, first allocations) is reported apart: s/step and
samples/s are over steps 2..N; the data wait is given over all steps and over steps 2..N.
With several --mixed-precision settings the stages run once per setting, one after the other
in one process, and a last table gives each stage's s/step relative to the first setting.

    python -m agents.bench low-level --run runs/reasoning --data data/reasoning-L1

`low-level`: the run's low-level head on held-out demonstrations (each sample's observation
x_(i-1) and keyframe x_i): how far its pick / push-start and place / push-end land from the
demonstrated ones (median cm, share within 1 and 2 cm) and how far its object turn is from the
demonstrated one (median degrees; pick-and-place only), per task (`agents.low_level_metrics`).
Closed-loop success and the share of primitives executed are `python -m eval.benchmark
--policy oracle-subgoal`'s.

    python -m agents.bench grounding --run runs/reasoning --data data/reasoning-L1

`grounding`: the run's grounding module (`agents.grounding`) on held-out demonstrations, per task:
the share of samples whose most likely source / destination pixel lies on the object that moved
(before / after), against a pixel drawn at random (the target's area share), and the accuracy
of its done signal.

Sampler latency and the quality of the generated subgoals are measured by
`python -m eval.subgoal_quality`.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

from agents.config import head_names
from agents.policy import STAGE_PART, STAGES
from agents.runs import trained_policy_dir

DATA_WAIT_TARGET = 0.05


# ---------------------------------------------------------------------------------- train
def bench_train(data: list[str], preset: str, steps: int, workers: int, threads: int | None,
                batch_size: int | None = None, low_level: str = "gcbc", extra: list[str] | None = None,
                out: Path | None = None, mixed_precision: str = "no") -> list[dict[str, Any]]:
    """Run `python -m agents.train` (--stage all, `steps` per stage) into `out` (default: a
    temporary directory) and return one row per stage from its metrics.jsonl. A subprocess per
    call: accelerate fixes the mixed-precision setting once per process."""
    with tempfile.TemporaryDirectory(prefix="agents-bench-train-") as tmp:
        run = Path(out) if out is not None else Path(tmp) / "run"
        argv = ["--data", *map(str, data), "--out", str(run), "--preset", preset, "--stage", "all",
                "--steps", str(steps), "--workers", str(workers), "--low-level", low_level, "--no-progress",
                "--save-every", str(10 ** 9), "--mixed-precision", mixed_precision]
        if threads is not None:
            argv += ["--threads", str(threads)]
        if batch_size is not None:
            argv += ["--batch-size", str(batch_size)]
        if extra:
            argv += ["--set", *extra]
        done = subprocess.run([sys.executable, "-m", "agents.train", *argv], stdout=subprocess.PIPE, text=True)
        if done.returncode != 0:
            raise SystemExit(f"agents.bench: agents.train failed (exit {done.returncode}); its error is above")
        records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
        cfg = json.loads((run / "config.json").read_text())
    rows = []
    for stage in STAGES:
        recs = sorted((r for r in records if r["stage"] == stage), key=lambda r: r["step"])
        if not recs:
            continue
        steady = recs[1:] or recs
        step_s = sum(r["step_s"] for r in steady)
        rows.append({
            "stage": stage,
            "batch": cfg[STAGE_PART[stage]]["optim"]["batch_size"],
            "steps": len(recs),
            "first_step_s": recs[0]["step_s"],
            "s_per_step": step_s / len(steady),
            "samples_per_s": sum(r["batch"] for r in steady) / step_s if step_s > 0 else float("nan"),
            "data_wait": sum(r["data_wait_s"] for r in recs) / max(1e-12, sum(r["step_s"] for r in recs)),
            "data_wait_steady": sum(r["data_wait_s"] for r in steady) / max(1e-12, step_s),
            "stage_seconds": recs[-1]["time"] - recs[0]["time"] + recs[0]["step_s"],
        })
    return rows


def print_train_table(rows: list[dict[str, Any]], preset: str, workers: int, threads: int | None,
                      mixed_precision: str = "no") -> None:
    shown = threads if threads is not None else "1 (the trainer's CPU default)"
    print(f"agents.train per stage, preset {preset}, {workers} DataLoader workers, {shown} torch threads, "
          f"mixed precision {mixed_precision}")
    print(f"{'stage':10s} {'batch':>5s} {'steps':>5s} {'step 1 s':>8s} {'s/step':>8s} {'samples/s':>9s} "
          f"{'wait all':>8s} {'wait 2..N':>9s}  target")
    for r in rows:
        ok = "ok" if r["data_wait_steady"] <= DATA_WAIT_TARGET else "OVER"
        print(f"{r['stage']:10s} {r['batch']:5d} {r['steps']:5d} {r['first_step_s']:8.3f} {r['s_per_step']:8.3f} "
              f"{r['samples_per_s']:9.1f} {100 * r['data_wait']:7.1f}% {100 * r['data_wait_steady']:8.1f}%  "
              f"<= {100 * DATA_WAIT_TARGET:.0f}% {ok}")
    print("s/step and samples/s over steps 2..N (step 1 starts the workers); wait = time waiting for the "
          "DataLoader's next batch / step time (data wait + compute), over all steps and over steps 2..N.")


# ---------------------------------------------------------------------------------- low level
def bench_low_level(run: Path, data: list[str], samples: int | None, threads: int) -> dict[str, dict[str, float]]:
    """{"task level": summary} of the run's low-level head on each held-out demonstration set of `data`."""
    import torch

    from agents.low_level_metrics import primitive_errors, summarize
    from agents.policy import CoTDiffusionPolicy
    from cotd_maniskill.dataset import KeyframeDataset

    torch.set_num_threads(threads)
    policy = CoTDiffusionPolicy.from_pretrained(trained_policy_dir(run)).eval()
    out = {}
    for path in data:
        dataset = KeyframeDataset(path)
        seeds = dataset.seeds()  # one row per data path: "task level", so two levels of one task stay apart
        name = ",".join(f"{task} {','.join(sorted(levels))}" for task, levels in sorted(seeds.items()))
        out[name] = summarize(primitive_errors(policy.low_level, dataset, max_samples=samples))
    return out


def print_low_level_table(run: Path, cfg_low_level: dict[str, Any], results: dict[str, dict[str, float]]) -> None:
    print(f"low-level head of {run}: {cfg_low_level['head']} on {cfg_low_level['encoder']}, held-out samples")
    print(f"{'task level':32s} {'samples':>7s} {'pick cm':>7s} {'place cm':>8s} {'pick<=1':>7s} {'place<=1':>8s} "
          f"{'pick<=2':>7s} {'place<=2':>8s} {'both<=2':>7s} {'turn deg':>8s}")
    for task, r in results.items():
        print(f"{task:32s} {r['samples']:7d} {r['pick_median_cm']:7.2f} {r['place_median_cm']:8.2f} "
              f"{100 * r['pick_within_1cm']:6.0f}% {100 * r['place_within_1cm']:7.0f}% {100 * r['pick_within_2cm']:6.0f}% "
              f"{100 * r['place_within_2cm']:7.0f}% {100 * r['both_within_2cm']:6.0f}% {r['turn_median_deg']:8.1f}")
    print("cm: median distance to the demonstrated pick / place (push start / end); <=1, <=2: share of samples "
          "within 1 / 2 cm; turn: median |(yaw1 - yaw0) - demonstrated| modulo the picked object's symmetry, "
          "pick-and-place only.")


# ---------------------------------------------------------------------------------- grounding
def bench_grounding(run: Path, data: list[str], samples: int | None, threads: int) -> dict[str, dict[str, float]]:
    """{task: {samples, source_hit, destination_hit, *_chance, done_acc}} of the run's grounding
    module on the held-out demonstrations `data` (both streams of each sample, as in training)."""
    import torch
    from torch.utils.data import DataLoader, Subset

    from agents.policy import CoTDiffusionPolicy
    from cotd_maniskill.dataset import KeyframeDataset, collate

    torch.set_num_threads(threads)
    policy = CoTDiffusionPolicy.from_pretrained(trained_policy_dir(run)).eval()
    if policy.alignment.grounding is None:
        raise SystemExit(f"{run}: its policy has no grounding module (grounding.enabled=false)")
    keys = ("x0", "seg0", "x_prev", "x_cur", "seg_prev", "seg_cur", "seg_next", "step", "is_last")
    out = {}
    for path in data:
        dataset = KeyframeDataset(path)
        task = ",".join(sorted(dataset.seeds()))
        n = len(dataset) if samples is None else min(samples, len(dataset))
        sums: dict[str, float] = {}
        counted = 0
        with torch.no_grad():
            for batch in DataLoader(Subset(dataset, range(n)), batch_size=16, collate_fn=collate):
                _, info = policy.alignment.grounding_loss(batch, {k: batch[k] for k in keys}, teacher_forced=False)
                size = len(batch["index"])
                for key, value in info.items():
                    sums[key] = sums.get(key, 0.0) + value * size
                counted += size
        out[task] = {"samples": n, **{k: v / counted for k, v in sums.items()}}
    return out


def print_grounding_table(run: Path, results: dict[str, dict[str, float]]) -> None:
    print(f"grounding module of {run}, held-out samples (both streams of each)")
    print(f"{'task level':32s} {'samples':>7s} {'source':>7s} {'dest':>7s} {'chance':>7s} {'done acc':>8s}")
    for task, r in results.items():
        print(f"{task:32s} {r['samples']:7d} {100 * r.get('source_hit', float('nan')):6.0f}% "
              f"{100 * r.get('destination_hit', float('nan')):6.0f}% {100 * r.get('source_chance', float('nan')):6.1f}% "
              f"{100 * r['done_acc']:7.0f}%")
        if "source_demo_hit" in r:
            print(f"{'':32s} {'':7s} {100 * r['source_demo_hit']:6.0f}% (source: the demonstrated object)")
        if "phase_acc" in r:
            print(f"{'':32s} {'':7s} {100 * r['phase_acc']:6.0f}% (phase: the next step's phase, grounding.progress=phase)")
        if "pointer_destination_hit" in r:
            print(f"{'':32s} {'':7s} {100 * r.get('pointer_source_hit', float('nan')):6.0f}% "
                  f"{100 * r['pointer_destination_hit']:6.0f}% (pointer: its most read prior covers the target)")
        if "step_hit" in r:
            print(f"{'':32s} {'':7s} {100 * r['step_hit']:6.0f}% (step: the source on an object the demonstration "
                  f"moves in the rest of the phase, the destination where that object lands)")
    print("source / dest: share of samples whose most likely pixel is on the moved object before / after "
          "(source, with grounding.source_any_unplaced: on any object the demonstration moves in the rest of the "
          "phase); "
          "chance: a random pixel's; done acc: the done signal's accuracy.")


# ---------------------------------------------------------------------------------- CLI
def main(argv=None) -> dict[str, Any]:
    """`train`: the rows of each --mixed-precision setting, {setting: [one row per stage]};
    `low-level` and `grounding`: {task: summary}."""
    parser = argparse.ArgumentParser(prog="python -m agents.bench", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="what", required=True)
    t = sub.add_parser("train", help="s/step, samples/s and data-wait share of each training stage")
    t.add_argument("--data", required=True, nargs="+", help="demonstration files or directories")
    t.add_argument("--preset", default="cpu-small")
    t.add_argument("--steps", type=int, default=20, help="optimiser steps per stage")
    t.add_argument("--workers", type=int, default=2, help="DataLoader worker processes")
    t.add_argument("--threads", type=int, default=None, help="torch threads (the trainer's default: 1 on CPU)")
    t.add_argument("--batch-size", type=int, default=None, help="per-process batch (default: the preset's)")
    t.add_argument("--low-level", default="gcbc", choices=head_names(), help="low-level head (agents.heads)")
    t.add_argument("--set", nargs="*", action="extend", default=[], metavar="KEY=VALUE",
                   help="config overrides (agents.train --set; repeatable)")
    t.add_argument("--out", type=Path, default=None,
                   help="keep the run here, OUT/<setting> for several --mixed-precision settings "
                        "(default: a temporary directory)")
    t.add_argument("--mixed-precision", nargs="+", default=["no"], choices=("no", "bf16", "fp16"),
                   help="autocast setting(s) of the trainer; several are run one after the other and compared")
    ll = sub.add_parser("low-level", help="held-out per-primitive errors of a run's low-level head")
    ll.add_argument("--run", required=True, type=Path, help="a training run (RUN or RUN/policy)")
    ll.add_argument("--data", required=True, nargs="+", help="held-out demonstrations, one directory per task")
    ll.add_argument("--samples", type=int, default=None, help="at most this many samples per task (default: all)")
    ll.add_argument("--threads", type=int, default=1, help="torch threads")
    gr = sub.add_parser("grounding", help="held-out hit rates of a run's grounding module")
    gr.add_argument("--run", required=True, type=Path, help="a training run (RUN or RUN/policy)")
    gr.add_argument("--data", required=True, nargs="+", help="held-out demonstrations, one directory per task")
    gr.add_argument("--samples", type=int, default=None, help="at most this many samples per task (default: all)")
    gr.add_argument("--threads", type=int, default=1, help="torch threads")
    args = parser.parse_args(argv)
    if args.what in ("grounding", "low-level"):
        try:
            trained_policy_dir(args.run)
        except FileNotFoundError as err:
            parser.error(str(err))
    if args.what == "grounding":
        results = bench_grounding(args.run, args.data, args.samples, args.threads)
        print_grounding_table(args.run, results)
        return results
    if args.what == "low-level":
        results = bench_low_level(args.run, args.data, args.samples, args.threads)
        cfg = json.loads((trained_policy_dir(args.run) / "config.json").read_text())
        print_low_level_table(args.run, cfg["low_level"], results)
        return results
    for name in ("steps", "threads", "batch_size"):
        value = getattr(args, name, None)
        if value is not None and value <= 0:
            parser.error(f"--{name.replace('_', '-')} must be > 0, got {value}")
    results = {}
    for setting in args.mixed_precision:
        # several settings keep their runs side by side: OUT/<setting>
        out = args.out / setting if args.out is not None and len(args.mixed_precision) > 1 else args.out
        results[setting] = bench_train(args.data, args.preset, args.steps, args.workers, args.threads,
                                       args.batch_size, args.low_level, args.set, out, setting)
    sys.stderr.flush()
    for setting, rows in results.items():
        print_train_table(rows, args.preset, args.workers, args.threads, setting)
    if len(results) > 1:
        first, *others = args.mixed_precision
        base = {r["stage"]: r["s_per_step"] for r in results[first]}
        print(f"s/step relative to mixed precision {first}:")
        for setting in others:
            print(f"  {setting}: " + ", ".join(f"{r['stage']} {r['s_per_step'] / base[r['stage']]:.2f}x"
                                              for r in results[setting]))
    return results


if __name__ == "__main__":
    main()
