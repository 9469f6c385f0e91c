"""Benchmarks that print figures.

    python -m cotd_maniskill.bench primitives   # wall time and accuracy of pick_place / push, render time
    python -m cotd_maniskill.bench reach        # IK reachability over the workspace grid
"""

from __future__ import annotations

import argparse
import statistics
import time

import gymnasium as gym
import numpy as np

import cotd_maniskill  # noqa: F401  (registers the envs)
from cotd_maniskill.assets.shapes import ALL_SHAPES
from cotd_maniskill.primitives import (
    MotionPlanner,
    PrimitiveActionWrapper,
    object_xy,
    object_yaw,
    primitive_action as action,
    push_stroke,
    top_down_pose,
)
from cotd_maniskill.tabletop_env import ObjectSpec
from cotd_maniskill.workspace import TRANSIT_HEIGHT, WORKSPACE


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


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="what", required=True)
    p = sub.add_parser("primitives", help="median wall time per primitive and per render")
    p.add_argument("-n", type=int, default=20, help="repetitions of each measurement")
    p.add_argument("--seed", type=int, default=0)
    r = sub.add_parser("reach", help="IK reachability of the workspace, top-down at every yaw")
    r.add_argument("--grid", type=int, default=6)
    args = parser.parse_args(argv)
    if args.what == "primitives":
        figures = bench_primitives(args.n, args.seed)
        targets = {"pick_place_median_s": "<= 0.7 s", "render_two_views_128px_median_s": "<= 0.1 s"}
        print(f"{'measure':36s} {'value':>10s}  target")
        for k, v in figures.items():
            val = f"{v:10.3f}" if isinstance(v, float) else f"{v:>10s}"
            print(f"{k:36s} {val}  {targets.get(k, '')}".rstrip())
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
