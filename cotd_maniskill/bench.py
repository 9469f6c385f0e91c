"""Benchmarks that print figures.

    python -m cotd_maniskill.bench primitives   # wall time and accuracy of pick_place / push, render time
    python -m cotd_maniskill.bench reach        # IK reachability over the workspace grid
    python -m cotd_maniskill.bench dataset      # KeyframeDataset memory and speed, 1x vs 20x episodes
    python -m cotd_maniskill.bench gen_demos    # demonstrations per minute, with / without images
    python -m cotd_maniskill.bench resets       # a task's reconfiguring reset, with and without the freeze
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from torch.utils.data import DataLoader

from cotd_maniskill import gen_demos
from cotd_maniskill.assets.shapes import ALL_SHAPES
from cotd_maniskill.dataset import KeyframeDataset, collate
from cotd_maniskill.demo_format import demo_files, load_json
from cotd_maniskill.primitives import (
    MotionPlanner,
    PrimitiveActionWrapper,
    object_xy,
    object_yaw,
    primitive_action as action,
    push_stroke,
    top_down_pose,
)
from cotd_maniskill.tabletop_env import ObjectSpec, TabletopEnv  # importing it registers CotdTabletop-v1
from cotd_maniskill.workspace import TRANSIT_HEIGHT, WORKSPACE
from tasks import check_task_id


def make_primitive_env(robot: str, objects, camera_size: int = 128):
    env = gym.make(
        "CotdTabletop-v1",
        robot_uids=robot,
        objects=objects,
        obs_mode="state",
        control_mode="pd_joint_pos",
        camera_size=camera_size,
    )
    return PrimitiveActionWrapper(env)


def random_target(rng, actor_xy, margin=0.05, min_dist=0.08):
    """A uniform xy in the workspace shrunk by `margin`, at least `min_dist` from `actor_xy`."""
    while True:
        xy = rng.uniform(WORKSPACE.low + margin, WORKSPACE.high - margin)
        if np.linalg.norm(xy - actor_xy) > min_dist:
            return xy


def bench_primitives(n: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    figures = {}

    env = make_primitive_env("panda", [ObjectSpec("block", "red")])
    times, ok = [], 0
    for i in range(n):
        env.reset(seed=seed + i)
        block = env.unwrapped.scene_objects[0]
        xy0, yaw0 = object_xy(block), object_yaw(block)
        xy1 = random_target(rng, xy0)
        t = time.perf_counter()
        _, _, _, _, info = env.step(action(xy0, yaw0, xy1, yaw0))
        times.append(time.perf_counter() - t)
        err = np.linalg.norm(object_xy(block) - xy1)
        ok += bool(info["primitive"]["executed"] and err < 0.01)
    figures["pick_place_median_s"] = statistics.median(times)
    figures["pick_place_within_1cm"] = f"{ok}/{n}"

    render_times = []
    for _ in range(n):
        t = time.perf_counter()
        env.unwrapped.render_views(("front", "top"))
        render_times.append(time.perf_counter() - t)
    figures["render_two_views_128px_median_s"] = statistics.median(render_times)
    env.close()

    # Push as the sweep oracle does: the spatula's blade from behind the block to where the
    # block's centre reaches the target.
    env = make_primitive_env("panda_spatula", [ObjectSpec("small_block", "green")])
    half = ALL_SHAPES["small_block"].footprint[0]
    times, ok = [], 0
    for i in range(n):
        env.reset(seed=seed + i)
        block = env.unwrapped.scene_objects[0]
        xy0 = object_xy(block)
        while True:  # the stroke starts behind the block: keep it inside the workspace
            xy1 = random_target(rng, xy0, margin=0.05)
            start, end = push_stroke(xy0, xy1, half)
            if WORKSPACE.contains(start) and WORKSPACE.contains(end):
                break
        t = time.perf_counter()
        _, _, _, _, info = env.step(action(start, 0.0, end, 0.0))
        times.append(time.perf_counter() - t)
        err = np.linalg.norm(object_xy(block) - xy1)
        ok += bool(info["primitive"]["executed"] and err < 0.02)
    figures["push_median_s"] = statistics.median(times)
    figures["push_within_2cm"] = f"{ok}/{n}"
    env.close()
    return figures


def bench_reach(robot: str, grid: int) -> dict:
    env = gym.make("CotdTabletop-v1", robot_uids=robot, objects=[], obs_mode="state",
                   control_mode="pd_joint_pos")
    env.reset(seed=0)
    planner = MotionPlanner(env.unwrapped)
    xs = np.linspace(WORKSPACE.x_min, WORKSPACE.x_max, grid)
    ys = np.linspace(WORKSPACE.y_min, WORKSPACE.y_max, grid)
    yaws = np.linspace(-np.pi / 2, np.pi / 2, 4, endpoint=False)
    total = reached = 0
    misses = []
    for x in xs:
        for y in ys:
            for z in (0.01, TRANSIT_HEIGHT):
                for yaw in yaws:
                    total += 1
                    # a parallel gripper or a stick is the same at yaw and yaw + pi
                    if any(planner.ik(top_down_pose((x, y, z), a)) is not None for a in (yaw, yaw + np.pi)):
                        reached += 1
                    else:
                        misses.append((round(x, 3), round(y, 3), z, round(float(yaw), 2)))
    env.close()
    return {"robot": robot, "poses": total, "reached": reached, "misses": misses[:10]}


def _rss_kb(field: str = "VmRSS") -> int:
    """This process's resident memory (VmRSS) or its peak (VmHWM), in kB."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    import resource  # not Linux: only the peak is known

    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)


def measure_dataset(root: str, workers: int = 0, batch_size: int = 16, max_open_files: int = 16,
                    min_samples: int = 0, seed: int = 0) -> dict:
    """Build a KeyframeDataset over `root` and read every sample through a DataLoader, once in
    order, then shuffled, as many times as it takes to read `min_samples` (so that a small and a
    large dataset do the same work); memory of this process (kB) and throughput. Run it in a
    fresh process."""
    rss_start = _rss_kb()
    t = time.perf_counter()
    ds = KeyframeDataset(root, max_open_files=max_open_files)
    build_s = time.perf_counter() - t
    figures = {"files": len(ds.files), "episodes": ds.num_episodes, "samples": len(ds), "build_s": build_s,
               "index_bytes": sum(a.nbytes for a in (ds._ep_file, ds._ep_id, ds._ep_k, ds._ep_seed, ds._offsets)),
               "rss_start_kb": rss_start, "rss_built_kb": _rss_kb()}
    passes = max(2, math.ceil(min_samples / len(ds)))
    read = {False: [0, 0.0], True: [0, 0.0]}
    generator = torch.Generator().manual_seed(seed)
    for p in range(passes):
        shuffle = p > 0
        loader = DataLoader(ds, batch_size=batch_size, shuffle=shuffle, num_workers=workers, collate_fn=collate,
                            generator=generator)
        t = time.perf_counter()
        for batch in loader:
            read[shuffle][0] += batch["x_cur"].shape[0]
        read[shuffle][1] += time.perf_counter() - t
        del batch, loader
    figures["samples_read"] = read[False][0] + read[True][0]
    figures["in_order_samples_per_s"] = read[False][0] / read[False][1]
    figures["shuffled_samples_per_s"] = read[True][0] / read[True][1]
    figures["rss_after_kb"] = _rss_kb()
    figures["rss_peak_kb"] = _rss_kb("VmHWM")
    figures["open_files"] = len(ds._handles)
    return figures


def _link_or_copy(src: Path, dst: Path):
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def bench_dataset(source: Path | None, copies: list[int], workers: int, batch_size: int,
                  max_open_files: int = 16) -> list[dict]:
    """The dataset over `c` links of every chunk of `source` for each c in `copies`, each measured
    in its own process (so that one's memory does not show in the other's)."""
    tmp = Path(tempfile.mkdtemp(prefix="cotd-bench-dataset-"))
    try:
        if source is None:
            source = tmp / "source"
            print(f"no --source: generating 3 RearrangeThenRestore-v1 episodes (64 px) in {source}", flush=True)
            gen_demos.main(["--task", "rearrange", "--num-episodes", "3", "--out", str(source), "--obs-res", "64",
                            "--chunk-size", "1"])
        files = demo_files(source)
        if not files:
            raise SystemExit(f"error: {source}: no demonstration files (an .h5 with its .json)")
        results = []
        # every size reads as many samples as two passes over the largest one
        per_copy = sum(int(e.get("num_keyframes", 0)) for f in files
                       for e in load_json(f.with_suffix(".json")).get("episodes", []))
        reads = 2 * max(copies) * per_copy
        for c in copies:
            root = tmp / f"x{c}"
            for j in range(c):
                d = root / f"copy-{j:04d}"
                d.mkdir(parents=True)
                for i, f in enumerate(files):
                    for src in (f, f.with_suffix(".json")):
                        _link_or_copy(src, d / f"{i:04d}-{src.name}")
            call = f"measure_dataset({str(root)!r}, {workers}, {batch_size}, {max_open_files}, {reads})"
            code = f"import json; from cotd_maniskill.bench import measure_dataset; print('RESULT', json.dumps({call}))"
            proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
            line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
            if proc.returncode or not line:
                raise SystemExit(f"error: measuring {c}x failed:\n{proc.stderr[-3000:]}")
            results.append({"copies": c, **json.loads(line[-1][len("RESULT "):])})
        return results
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def print_dataset_table(results: list[dict]) -> None:
    rows = [("files", "{}", "files"), ("episodes", "{}", "episodes"),
            ("samples (keyframe steps)", "{}", "samples"), ("index bytes", "{}", "index_bytes"),
            ("samples read", "{}", "samples_read"), ("build s", "{:.2f}", "build_s"),
            ("RSS at start MB", "{:.1f}", "rss_start_kb"),
            ("RSS after build MB", "{:.1f}", "rss_built_kb"), ("RSS after iterating MB", "{:.1f}", "rss_after_kb"),
            ("peak RSS MB", "{:.1f}", "rss_peak_kb"), ("RSS growth MB", "{:.1f}", "growth_kb"),
            ("samples/s in order", "{:.0f}", "in_order_samples_per_s"),
            ("samples/s shuffled", "{:.0f}", "shuffled_samples_per_s"), ("open HDF5 handles", "{}", "open_files")]
    for r in results:
        r["growth_kb"] = r["rss_after_kb"] - r["rss_start_kb"]
    print(f"{'measure':26s} " + " ".join(f"{str(r['copies']) + 'x':>12s}" for r in results))
    for label, fmt, key in rows:
        vals = [r[key] / 1024 if key.endswith("_kb") else r[key] for r in results]
        print(f"{label:26s} " + " ".join(f"{fmt.format(v):>12s}" for v in vals))


# VIMA-Bench's oracle on this machine, one process (episodes per minute; from the issue tracker's
# measurement): the reference the targets are stated against.
VIMA_ONE_PROCESS = {"RearrangeThenRestore-v1": (16, 18), "PickInOrderThenRestore-v1": (23, 29),
                    "SweepWithoutExceeding-v1": (48, 60)}


def bench_gen_demos(tasks: list[str], episodes: int, workers: int, obs_res: int) -> list[dict]:
    """gen_demos with and without images, back to back in one run, per task."""
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for task in map(check_task_id, tasks):
            row = {"task": task}
            for images in (True, False):
                out = Path(tmp) / f"{task}-{'img' if images else 'noimg'}"
                argv = ["--task", task, "--num-episodes", str(episodes), "--workers", str(workers),
                        "--obs-res", str(obs_res), "--out", str(out), "--chunk-size", str(max(1, episodes // (2 * workers)))]
                run = gen_demos.main(argv + ([] if images else ["--no-images"]))["this_run"]
                key = "images" if images else "no_images"
                row[f"{key}_eps_per_min"] = run["episodes_per_minute"]
                row[f"{key}_steady_eps_per_min"] = run["steady_episodes_per_minute"]
                row[f"{key}_succeeded"] = run["succeeded"]
                row[f"{key}_mb"] = sum(p.stat().st_size for p in out.glob("*.h5")) / 2 ** 20
            row["image_cost_ratio"] = row["no_images_steady_eps_per_min"] / row["images_steady_eps_per_min"]
            lo, hi = VIMA_ONE_PROCESS.get(task, (None, None))
            row["vima_one_process"] = f"{lo}-{hi}" if lo else "-"
            rows.append(row)
    return rows


def bench_resets(tasks: list[str], n: int) -> list[dict]:
    """Median seconds of a task's reset (every reset reconfigures: a new scene), each task's env
    built twice in this process: with `TabletopEnv._clear`'s freeze, and with ManiSkill's full
    garbage collection at every reset (the freeze held off). One oracle primitive between resets."""
    from tasks.oracle import make_task_env

    rows = []
    for task in map(check_task_id, tasks):
        row = {"task": task}
        for setting in ("freeze", "full collection"):
            gc.unfreeze()
            TabletopEnv._frozen = setting != "freeze"  # "already frozen": no freeze happens
            env = make_task_env(task, camera_size=64)
            times = []
            for seed in range(n + 1):
                t = time.perf_counter()
                env.reset(seed=seed)
                times.append(time.perf_counter() - t)
                env.step(env.unwrapped.oracle_action())
            env.close()
            row[setting] = statistics.median(times[1:])
        rows.append(row)
    return rows


def print_gen_demos_table(rows: list[dict], workers: int, episodes: int, obs_res: int) -> None:
    print(f"\ngen_demos, {episodes} episodes per task, --workers {workers}, both views {obs_res} px rgb + segmentation")
    print(f"{'task':28s} {'eps/min':>8s} {'steady':>8s} {'no-img':>8s} {'steady':>8s} {'img cost':>9s} "
          f"{'MB/ep':>6s} {'VIMA 1 proc':>11s}")
    for r in rows:
        print(f"{r['task']:28s} {r['images_eps_per_min']:8.1f} {r['images_steady_eps_per_min'] or 0:8.1f} "
              f"{r['no_images_eps_per_min']:8.1f} {r['no_images_steady_eps_per_min'] or 0:8.1f} "
              f"{r['image_cost_ratio']:8.2f}x {r['images_mb'] / max(1, r['images_succeeded']):6.2f} "
              f"{r['vima_one_process']:>11s}")
    print("eps/min includes start-up (spawning workers, imports, env creation, shader compilation); "
          "steady = from the first finished episode to the last. img cost = no-images / images steady rate "
          "(target <= 1.3x).")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="what", required=True)
    p = sub.add_parser("primitives", help="median wall time per primitive and per render")
    p.add_argument("-n", type=int, default=20, help="repetitions of each measurement")
    p.add_argument("--seed", type=int, default=0)
    r = sub.add_parser("reach", help="IK reachability of the workspace, top-down at every yaw")
    r.add_argument("--grid", type=int, default=6)
    d = sub.add_parser("dataset", help="KeyframeDataset memory (RSS) and samples/s over 1x and 20x the episodes")
    d.add_argument("--source", type=Path, default=None,
                   help="demonstration files to link (default: data/demos if it has any, else 3 generated episodes)")
    d.add_argument("--copies", default="1,20", help="comma-separated multiples of the source's episodes")
    d.add_argument("--workers", type=int, default=0, help="DataLoader workers (RSS is the main process's)")
    d.add_argument("--batch-size", type=int, default=16)
    d.add_argument("--max-open-files", type=int, default=16, help="the dataset's HDF5 handles per process")
    g = sub.add_parser("gen_demos", help="gen_demos episodes per minute, with and without images, per task")
    g.add_argument("--tasks", nargs="*", default=list(VIMA_ONE_PROCESS))
    g.add_argument("--episodes", type=int, default=40, help="seeds per task and image setting")
    g.add_argument("--workers", type=int, default=2)
    g.add_argument("--obs-res", type=int, default=128)
    rs = sub.add_parser("resets", help="median seconds of a task's reset, with and without the freeze")
    rs.add_argument("--tasks", nargs="*", default=["reasoning", "rearrange", "constraints"])
    rs.add_argument("-n", type=int, default=10, help="resets per task and setting")
    args = parser.parse_args(argv)
    if args.what == "resets":
        print(f"{'task':28s} {'freeze':>8s} {'full gc':>8s}  ratio   (median s of {args.n} resets)")
        for r in bench_resets(args.tasks, args.n):
            f, g = r["freeze"], r["full collection"]
            print(f"{r['task']:28s} {f:8.3f} {g:8.3f}  {g / f:5.1f}x")
        return
    if args.what == "gen_demos":
        rows = bench_gen_demos(args.tasks, args.episodes, args.workers, args.obs_res)
        print_gen_demos_table(rows, args.workers, args.episodes, args.obs_res)
        return
    if args.what == "primitives":
        figures = bench_primitives(args.n, args.seed)
        targets = {"pick_place_median_s": "<= 0.7 s", "render_two_views_128px_median_s": "<= 0.1 s"}
        print(f"{'measure':36s} {'value':>10s}  target")
        for k, v in figures.items():
            val = f"{v:10.3f}" if isinstance(v, float) else f"{v:>10s}"
            print(f"{k:36s} {val}  {targets.get(k, '')}".rstrip())
    elif args.what == "dataset":
        source = args.source
        if source is None and Path("data/demos").is_dir() and demo_files("data/demos"):
            source = Path("data/demos")
        copies = [int(c) for c in args.copies.split(",") if c.strip()]
        results = bench_dataset(source, copies, args.workers, args.batch_size, args.max_open_files)
        print(f"KeyframeDataset over {source or 'generated episodes'}, each size in a fresh process, "
              f"every sample read in order once, then shuffled until each size has read as "
              f"many (DataLoader batch {args.batch_size}, {args.workers} workers, "
              f"at most {args.max_open_files} open files)")
        print_dataset_table(results)
    else:
        for robot in ("panda", "panda_stick"):
            res = bench_reach(robot, args.grid)
            print(f"{robot:12s} reachable {res['reached']}/{res['poses']} top-down poses "
                  f"(x {WORKSPACE.x_min}..{WORKSPACE.x_max}, y {WORKSPACE.y_min}..{WORKSPACE.y_max}, "
                  f"z 0.01 and {TRANSIT_HEIGHT}, 4 yaws)")
            if res["misses"]:
                print("  first misses (x, y, z, yaw):", res["misses"])


if __name__ == "__main__":
    main()
