"""`make demo`: the main job on a small embedded default, on the CPU, in about a minute.

Builds the tabletop world, renders both views, runs pick_place and push primitives and prints
what each took, and writes the images to outputs/demo/.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import gymnasium as gym
import imageio.v3 as iio
import numpy as np

from cotd_maniskill.assets.shapes import ALL_SHAPES
from cotd_maniskill.primitives import PrimitiveActionWrapper, object_xy, primitive_action, push_stroke
from cotd_maniskill.prompt import MultimodalPrompt, render_object_asset
from cotd_maniskill.tabletop_env import ObjectSpec  # importing it registers CotdTabletop-v1

DEMO_OBJECTS = [
    ObjectSpec("block", "red"), ObjectSpec("star", "stripes"), ObjectSpec("ring", "polka_dots"),
    ObjectSpec("heart", "checkerboard"), ObjectSpec("bowl", "green"),
]


def views_strip(views: dict) -> np.ndarray:
    return np.concatenate([views[v]["rgb"] for v in ("front", "top")], axis=1)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, default=Path("outputs/demo"))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--camera-size", type=int, default=128)
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)

    t0 = time.perf_counter()
    env = PrimitiveActionWrapper(gym.make(
        "CotdTabletop-v1", objects=DEMO_OBJECTS, obs_mode="state", control_mode="pd_joint_pos",
        camera_size=args.camera_size,
    ))
    env.reset(seed=args.seed)
    base = env.unwrapped
    print(f"world built and reset in {time.perf_counter() - t0:.1f} s: "
          f"{len(base.scene_objects)} objects in workspace {base.workspace}")

    t = time.perf_counter()
    before = base.render_views()
    print(f"two views rendered in {time.perf_counter() - t:.3f} s (the first render compiles shaders); "
          f"objects seen from the top: "
          f"{base.objects_in_mask(before['top']['segmentation'])}")

    block, bowl = base.scene_objects[0], base.scene_objects[4]
    prompt = MultimodalPrompt("Put {dragged} into {container}.", assets={
        "dragged": render_object_asset(env, block.name), "container": render_object_asset(env, bowl.name),
    })
    iio.imwrite(args.out / "prompt_assets.png", np.concatenate(
        [views_strip(a.images) for a in prompt.assets.values()], axis=0))
    print(f"prompt: {prompt.text!r} with object assets {list(prompt.assets)}")

    t = time.perf_counter()
    _, _, _, _, info = env.step(primitive_action(object_xy(block), 0.0, object_xy(bowl), np.pi / 2))
    p = info["primitive"]
    print(f"pick_place block -> bowl: executed={p['executed']} in {time.perf_counter() - t:.2f} s "
          f"({p['control_steps']} control steps), block now "
          f"{np.linalg.norm(object_xy(block) - object_xy(bowl)) * 100:.1f} cm from the bowl centre")
    after = base.render_views()
    env.close()

    spatula = PrimitiveActionWrapper(gym.make(
        "CotdTabletop-v1", robot_uids="panda_spatula", objects=[ObjectSpec("small_block", "purple")],
        obs_mode="state", control_mode="pd_joint_pos", camera_size=args.camera_size,
    ))
    spatula.reset(seed=args.seed)
    cube = spatula.unwrapped.scene_objects[0]
    start = object_xy(cube)
    goal = start + np.array([0.0, 0.12 if start[1] < 0 else -0.12])
    t = time.perf_counter()
    stroke = push_stroke(start, goal, block_half_size=ALL_SHAPES["small_block"].footprint[0])
    _, _, _, _, info = spatula.step(primitive_action(stroke[0], 0.0, stroke[1], 0.0))
    print(f"push small block {np.round(start, 3).tolist()} -> {np.round(goal, 3).tolist()}: "
          f"executed={info['primitive']['executed']} in {time.perf_counter() - t:.2f} s, "
          f"{np.linalg.norm(object_xy(cube) - goal) * 100:.1f} cm from the target")
    pushed = spatula.unwrapped.render_views()
    spatula.close()

    image = np.concatenate([views_strip(before), views_strip(after), views_strip(pushed)], axis=0)
    iio.imwrite(args.out / "scene.png", image)
    print(f"wrote {args.out / 'scene.png'} (rows: scene, after pick_place, after push; "
          f"columns: front, top) and {args.out / 'prompt_assets.png'}")
    print(f"demo done in {time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":
    main()
