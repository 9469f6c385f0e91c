"""Benchmarks of CoTDiffusion training and sampling that print tables.

    python -m agents.bench train --data data/demos --preset cpu-small --steps 20 --workers 2
    python -m agents.bench samplers --policy runs/small/policy --data data/heldout --samples 8

`train`: each stage (align, planner, low-level) run for --steps optimiser steps by the trainer
itself (`agents.train.main` into a temporary run directory, --stage all), then per stage: the
batch, seconds per step, samples per second and the share of the step spent waiting for the
DataLoader's next batch (target <= 5 %), from the run's metrics.jsonl (`step_s`, `data_wait_s`).
The first step of a stage (worker start-up, first allocations) is reported apart: s/step and
samples/s are over steps 2..N; the data wait is given over all steps and over steps 2..N.

`samplers`: a trained policy directory (`save_pretrained`, e.g. RUN/policy) and K samples of a
data directory (spread evenly over it; pass demonstrations the policy was not trained on). For
each sampler setting, the next subgoal is generated from x_{i-1} of every sample, one at a time
(a batch of one, as in the closed loop), with the planner the policy acts with (the EMA copy
when `inference.use_ema`), its guidance scale, and the condition of
`CoTDiffusionPolicy.frozen_condition` (prompt tokens + z_align of S(x_0, x_{i-1}, P), the encoder
and alignment module in eval mode) on the observation as `CoTDiffusionPolicy._observation`
builds it from an obs dict. The noise generator is seeded with `inference.seed` for every
subgoal, as `reset` does. Reported: mean wall time per subgoal (condition + sampling), pixel MSE
of the subgoal vs the true x_i (images scaled to [0, 1]), and the MSE of copying x_{i-1}.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from agents.policy import STAGE_PART, STAGES, CoTDiffusionPolicy
from agents.samplers import sample

#: The sampler settings of `samplers`: (name, sampler, steps).
SAMPLER_SETTINGS = (("DDIM-50", "ddim", 50), ("DDIM-10", "ddim", 10), ("DPM++-10", "dpm++", 10),
                    ("DPM++-20", "dpm++", 20))
DATA_WAIT_TARGET = 0.05


# ---------------------------------------------------------------------------------- train
def bench_train(data: list[str], preset: str, steps: int, workers: int, threads: int | None,
                batch_size: int | None = None, low_level: str = "gcbc", extra: list[str] | None = None,
                out: Path | None = None) -> list[dict[str, Any]]:
    """Run `agents.train.main` (--stage all, `steps` per stage) into `out` (default: a temporary
    directory) and return one row per stage from its metrics.jsonl."""
    from agents import train

    with tempfile.TemporaryDirectory(prefix="agents-bench-train-") as tmp:
        run = Path(out) if out is not None else Path(tmp) / "run"
        argv = ["--data", *map(str, data), "--out", str(run), "--preset", preset, "--stage", "all",
                "--steps", str(steps), "--workers", str(workers), "--low-level", low_level, "--no-progress",
                "--save-every", str(10 ** 9)]
        if threads is not None:
            argv += ["--threads", str(threads)]
        if batch_size is not None:
            argv += ["--batch-size", str(batch_size)]
        if extra:
            argv += ["--set", *extra]
        summary = train.main(argv)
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
            "stage_seconds": summary.get(stage, {}).get("seconds"),
        })
    return rows


def print_train_table(rows: list[dict[str, Any]], preset: str, workers: int, threads: int | None) -> None:
    shown = threads if threads is not None else "1 (the trainer's CPU default)"
    print(f"agents.train per stage, preset {preset}, {workers} DataLoader workers, {shown} torch threads")
    print(f"{'stage':10s} {'batch':>5s} {'steps':>5s} {'step 1 s':>8s} {'s/step':>8s} {'samples/s':>9s} "
          f"{'wait all':>8s} {'wait 2..N':>9s}  target")
    for r in rows:
        ok = "ok" if r["data_wait_steady"] <= DATA_WAIT_TARGET else "OVER"
        print(f"{r['stage']:10s} {r['batch']:5d} {r['steps']:5d} {r['first_step_s']:8.3f} {r['s_per_step']:8.3f} "
              f"{r['samples_per_s']:9.1f} {100 * r['data_wait']:7.1f}% {100 * r['data_wait_steady']:8.1f}%  "
              f"<= {100 * DATA_WAIT_TARGET:.0f}% {ok}")
    print("s/step and samples/s over steps 2..N (step 1 starts the workers); wait = time waiting for the "
          "DataLoader's next batch / step time (data wait + compute), over all steps and over steps 2..N.")


# ---------------------------------------------------------------------------------- samplers
def held_out_samples(data: list[str], k: int, views=None) -> list[dict[str, Any]]:
    """`k` samples spread evenly over the KeyframeDataset of `data`."""
    from cotd_maniskill.dataset import KeyframeDataset

    dataset = KeyframeDataset(data, views=views)
    n = len(dataset)
    if n == 0:
        raise ValueError(f"{data}: no samples")
    idx = sorted({int(i) for i in np.linspace(0, n - 1, num=min(k, n))})
    return [dataset[i] for i in idx]


def _obs(sample: dict[str, Any], which: str) -> dict[str, Any]:
    rgb, seg = {"0": ("x0", "seg0"), "prev": ("x_prev", "seg_prev")}[which]
    return {"rgb": sample[rgb], "segmentation": sample[seg], "end_effector": int(sample["end_effector"]),
            "objects": sample["objects"]}


def _mse(a: torch.Tensor, b: torch.Tensor) -> float:
    return float(((a.float() - b.float()) / 255.0).pow(2).mean())


@torch.no_grad()
def next_subgoal(policy: CoTDiffusionPolicy, s: dict[str, Any], sampler: str, steps: int) -> torch.Tensor:
    """The subgoal the policy generates from x_{i-1} of sample `s` (uint8 (V, 3, H, W))."""
    cfg = policy.cfg
    o0, o = policy._observation(_obs(s, "0")), policy._observation(_obs(s, "prev"))
    cond, cond_mask = policy.frozen_condition(o0["rgb"], o0["seg"], o["rgb"], o["seg"], o["end_effector"],
                                              [s["prompt"]], o["object_ids"])
    planner = policy.planner_ema.module if cfg.inference.use_ema else policy.planner
    generator = torch.Generator(device=policy.device).manual_seed(cfg.inference.seed)
    out = sample(planner, o["rgb"], cond, cond_mask, sampler=sampler, steps=steps,
                 guidance_scale=cfg.planner.guidance_scale, generator=generator)
    return out[0]


def bench_samplers(policy_dir: Path, data: list[str], k: int, settings=SAMPLER_SETTINGS,
                   device: str = "cpu") -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """One row per sampler setting; plus the run's facts (samples, guidance, copy baseline)."""
    policy = CoTDiffusionPolicy.from_pretrained(policy_dir, device=device)
    policy.eval()
    samples = held_out_samples(data, k, views=list(policy.cfg.data.views))
    copy_mse = statistics.fmean(_mse(s["x_prev"], s["x_cur"]) for s in samples)
    rows = []
    for name, sampler, steps in settings:
        times, errs = [], []
        for s in samples:
            t0 = time.perf_counter()
            subgoal = next_subgoal(policy, s, sampler, steps)
            times.append(time.perf_counter() - t0)
            errs.append(_mse(subgoal.cpu(), s["x_cur"]))
        rows.append({"setting": name, "sampler": sampler, "steps": steps, "samples": len(samples),
                     "latency_s": statistics.fmean(times), "mse": statistics.fmean(errs), "copy_mse": copy_mse})
    facts = {"samples": len(samples), "guidance_scale": policy.cfg.planner.guidance_scale,
             "use_ema": policy.cfg.inference.use_ema, "image_size": policy.cfg.data.image_size,
             "views": list(policy.cfg.data.views), "copy_mse": copy_mse}
    return rows, facts


def print_samplers_table(rows: list[dict[str, Any]], facts: dict[str, Any], policy_dir: Path) -> None:
    print(f"next subgoal from x_(i-1), policy {policy_dir}, {facts['samples']} samples, "
          f"guidance {facts['guidance_scale']}, {'EMA' if facts['use_ema'] else 'raw'} planner, "
          f"{facts['image_size']} px x {len(facts['views'])} views, {torch.get_num_threads()} torch threads")
    print(f"{'setting':10s} {'sampler':>7s} {'steps':>5s} {'s/subgoal':>9s} {'MSE vs x_i':>10s} {'copy MSE':>9s}")
    for r in rows:
        print(f"{r['setting']:10s} {r['sampler']:>7s} {r['steps']:5d} {r['latency_s']:9.3f} {r['mse']:10.5f} "
              f"{r['copy_mse']:9.5f}")
    print("MSE on pixels scaled to [0, 1]; copy MSE = copying x_(i-1) as the subgoal, on the same samples.")


# ---------------------------------------------------------------------------------- CLI
def main(argv=None) -> list[dict[str, Any]]:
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
    t.add_argument("--low-level", default="gcbc", choices=("gcbc", "dp"))
    t.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="config overrides (agents.train --set)")
    t.add_argument("--out", type=Path, default=None, help="keep the run here (default: a temporary directory)")
    s = sub.add_parser("samplers", help="latency and pixel MSE of the next subgoal per sampler setting")
    s.add_argument("--policy", required=True, type=Path, help="a save_pretrained directory (RUN/policy)")
    s.add_argument("--data", required=True, nargs="+", help="held-out demonstration files or directories")
    s.add_argument("--samples", type=int, default=8)
    s.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    s.add_argument("--device", default="cpu")
    args = parser.parse_args(argv)
    for name in ("steps", "samples", "threads", "batch_size"):
        value = getattr(args, name, None)
        if value is not None and value <= 0:
            parser.error(f"--{name.replace('_', '-')} must be > 0, got {value}")
    if args.what == "train":
        rows = bench_train(args.data, args.preset, args.steps, args.workers, args.threads, args.batch_size,
                           args.low_level, args.set, args.out)
        sys.stderr.flush()
        print_train_table(rows, args.preset, args.workers, args.threads)
        return rows
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    rows, facts = bench_samplers(args.policy, args.data, args.samples, device=args.device)
    print_samplers_table(rows, facts, args.policy)
    return rows


if __name__ == "__main__":
    main()
