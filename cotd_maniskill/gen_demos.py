"""Motion-planned oracle demonstrations of the task packs, to HDF5 + JSON (see `demo_format`).

    python -m cotd_maniskill.gen_demos                 # 4 episodes per task into data/demos/<task>
    python -m cotd_maniskill.gen_demos --task rearrange --level L1 --num-episodes 200 \\
        --out data/demos/rearrange --workers 2
    python -m cotd_maniskill.gen_demos --task all --num-episodes 1000 --shard 3 --num-shards 8
    python -m cotd_maniskill.gen_demos --task reasoning --size default 1 3 4 --num-episodes 150

Seeds `--seed` .. `--seed + --num-episodes - 1` are attempted (split into disjoint ranges with
`--shard i --num-shards n`; with several `--size`s, the j-th size on the j-th block of
`--num-episodes` seeds); only successful episodes are written, failed seeds are listed in
`summary.json` with their reasons. Work is done in chunks of `--chunk-size` seeds, each written
to a temporary name and renamed when complete: an interrupted run resumes with the same command
and skips every seed already attempted. One output directory holds one task (any levels and
sizes) at one image format; `--task all` writes one sub-directory per task.

Between keyframes the simulation runs state-only; images are rendered only for what is stored
(each keyframe's views and the prompt's assets).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import queue
import sys
import time
import traceback
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import h5py
import numpy as np
import torch
from tqdm import tqdm

from cotd_maniskill.asset_styles import DEFAULT_PROMPT_ASSETS, LEGACY_PROMPT_ASSETS, PROMPT_ASSET_STYLES
from cotd_maniskill.assets.partitions import check_level
from cotd_maniskill.demo_format import (CHECKSUM, FORMAT_NAME, FORMAT_VERSION, PRIMITIVE_KEYS, load_json,
                                        write_state_tree, write_views)
from cotd_maniskill.primitives import PrimitiveActionWrapper
from cotd_maniskill.tabletop_env import VIEWS
from tasks import TASKS, check_task_id  # importing tasks registers the task packs
from tasks.oracle import run_oracle

DEFAULT_OUT = Path("data/demos")
DEFAULT_EPISODES = 4  # per task, for the no-argument run
SUMMARY = "summary.json"


# ---------------------------------------------------------------------------------- recording
class StepRecorder(gym.Wrapper):
    """Records every control step below the primitive wrapper: the action, the env state after
    it (ManiSkill's `get_state_dict`, batch dimension dropped) and the step's flags."""

    def reset(self, **kwargs):
        out = self.env.reset(**kwargs)
        self.actions: list[np.ndarray] = []
        self.states: list[dict] = [self._state()]
        _check_same_state(self.states[0], _unbatch(self.env.unwrapped.get_state_dict()))
        self.flags: dict[str, list[bool]] = {k: [] for k in ("terminated", "truncated", "success", "fail")}
        return out

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.actions.append(np.asarray(action, dtype=np.float32).reshape(-1))
        self.states.append(self._state())
        if len(self.states) % STATE_CHECK_EVERY == 0:
            _check_same_state(self.states[-1], _unbatch(self.env.unwrapped.get_state_dict()))
        for key, value in (("terminated", terminated), ("truncated", truncated),
                           ("success", info.get("success", False)), ("fail", info.get("fail", False))):
            self.flags[key].append(bool(torch.as_tensor(value).reshape(-1)[0]))
        return obs, reward, terminated, truncated, info

    def _state(self) -> dict:
        """`get_state_dict()` of the one CPU env, read straight from SAPIEN (5x faster than
        ManiSkill's per-actor tensors; checked equal to it at every reset)."""
        base = self.env.unwrapped
        if base.scene.gpu_sim_enabled:
            return _unbatch(base.get_state_dict())
        actors, arts = {}, {}
        for actor in base.scene.state_dict_registry.actors.values():
            if actor.px_body_type == "static":
                continue
            pose = actor._objs[0].pose
            if actor.px_body_type == "dynamic":
                body = actor._bodies[0]
                vel, ang = body.linear_velocity, body.angular_velocity
            else:
                vel = ang = _ZERO3
            actors[actor.name] = np.concatenate([pose.p, pose.q, vel, ang]).astype(np.float32)
        for art in base.scene.state_dict_registry.articulations.values():
            px = art._objs[0]
            root = px.links[0]
            pose = root.entity_pose
            arts[art.name] = np.concatenate([pose.p, pose.q, root.linear_velocity, root.angular_velocity,
                                             px.qpos, px.qvel]).astype(np.float32)
        state = {}
        if actors:
            state["actors"] = actors
        if arts:
            state["articulations"] = arts
        state.update(_task_extras(base))
        return state


_ZERO3 = np.zeros(3, dtype=np.float32)
STATE_CHECK_EVERY = 100  # control steps between checks of the fast state reader


def _unbatch(x):
    if isinstance(x, dict):
        return {k: _unbatch(v) for k, v in x.items()}
    return torch.as_tensor(x).cpu().numpy()[0]


def _task_extras(base) -> dict:
    """The task's additions to `get_state_dict` (its phase flags), unbatched."""
    return {"task": {k: v.cpu().numpy()[0] for k, v in base.task_state.items()}} if hasattr(base, "task_state") else {}


def _check_same_state(fast: dict, reference: dict, path: str = "") -> None:
    if isinstance(reference, dict):
        if not isinstance(fast, dict) or list(fast) != list(reference):
            raise RuntimeError(f"state reader: keys of {path or 'the state'} {list(fast)} != "
                               f"get_state_dict's {list(reference)}")
        for k in reference:
            _check_same_state(fast[k], reference[k], f"{path}/{k}")
    elif not np.array_equal(np.asarray(fast), np.asarray(reference)):
        raise RuntimeError(f"state reader: {path} differs from get_state_dict")


@dataclass(frozen=True)
class Setting:
    """What one output directory's files share (checked against existing files on resume)."""

    task: str
    views: tuple[str, ...]
    obs_res: int
    images: bool
    prompt_assets: str = DEFAULT_PROMPT_ASSETS

    def mismatch(self, other: dict) -> str | None:
        theirs = {"task": other.get("task"), "views": tuple(other.get("views", ())),
                  "obs_res": other.get("obs_res"), "images": other.get("images"),
                  "prompt_assets": other.get("prompt_assets", LEGACY_PROMPT_ASSETS)}
        for key, value in theirs.items():
            if getattr(self, key) != value:
                return f"{key}={value!r} there, {getattr(self, key)!r} asked"
        return None


def make_recording_env(task_id: str, level: str, size: int | None, obs_res: int,
                       prompt_assets: str = DEFAULT_PROMPT_ASSETS):
    """A task env in pd_joint_pos, state-only (obs_mode none), recorder under the primitives."""
    kwargs = dict(level=level, size=size, camera_size=obs_res, obs_mode="none", control_mode="pd_joint_pos",
                  sim_backend="physx_cpu", prompt_assets=prompt_assets)
    env = PrimitiveActionWrapper(StepRecorder(gym.make(task_id, **kwargs)))
    return env, kwargs


def write_episode(h5: h5py.File, episode_id: int, env, rollout, setting: Setting, level: str, size) -> dict:
    """One successful rollout as `traj_<episode_id>`; returns its JSON entry."""
    rec: StepRecorder = env.env
    base = env.unwrapped
    g = h5.create_group(f"traj_{episode_id}", track_order=True)
    g.create_dataset("actions", data=np.stack(rec.actions).astype(np.float32), **CHECKSUM)
    for key, values in rec.flags.items():
        g.create_dataset(key, data=np.asarray(values, dtype=bool), **CHECKSUM)
    write_state_tree(g, "env_states", rec.states)
    g.create_dataset("keyframe_steps", data=np.asarray([0] + rollout.keyframe_steps, dtype=np.int32), **CHECKSUM)
    if setting.images:
        write_views(g.create_group("keyframes"), rollout.keyframes, setting.views)

    prims = g.create_group("primitives")
    for key in PRIMITIVE_KEYS:
        width = 1 if key.endswith("rotation") else 2
        prims.create_dataset(key, data=np.asarray([np.asarray(a[key], dtype=np.float32).reshape(-1)[:width]
                                                   for a in rollout.actions], dtype=np.float32), **CHECKSUM)
    executed = [bool(p["executed"]) for p in rollout.primitive_infos]
    prims.create_dataset("executed", data=np.asarray(executed, dtype=bool), **CHECKSUM)
    prims.create_dataset("control_steps", data=np.asarray([p["control_steps"] for p in rollout.primitive_infos],
                                                          dtype=np.int32), **CHECKSUM)
    prims.create_dataset("keyframe", data=np.where(executed, np.cumsum(executed), -1).astype(np.int32), **CHECKSUM)

    episode = base.episode
    prompt_meta = {"template": episode.template, "words": dict(episode.words),
                   "text": episode.template.format(**episode.words, **{k: "{" + k + "}" for k in episode.assets})}
    if rollout.prompt is not None:
        prompt_meta["assets"] = rollout.prompt.meta()["assets"]
        pa = g.create_group("prompt/assets")
        for name, asset in rollout.prompt.assets.items():
            write_views(pa.create_group(name), asset.images, setting.views)
    else:
        prompt_meta["assets"] = episode.meta()["assets"]
    objects = {str(i): o for i, o in base.object_table().items()}
    meta = {"task": setting.task, "level": level, "size": size, "seed": rollout.seed, "horizon": rollout.horizon,
            "robot": base.robot_uids, "end_effector": "gripper" if base.robot_uids == "panda" else "spatula",
            "num_keyframes": rollout.num_keyframes, "episode": episode.meta()}
    g.attrs["meta"] = json.dumps(meta)
    g.attrs["subprompts"] = json.dumps(rollout.subprompts)
    g.attrs["prompt"] = json.dumps(prompt_meta)
    g.attrs["objects"] = json.dumps(objects)
    return {"episode_id": episode_id, "episode_seed": rollout.seed, "reset_kwargs": {"seed": rollout.seed},
            "control_mode": "pd_joint_pos", "elapsed_steps": len(rec.actions), "success": True, "fail": False,
            "task": setting.task, "level": level, "size": size, "horizon": rollout.horizon,
            "num_keyframes": rollout.num_keyframes, "prompt": prompt_meta["text"]}


# ---------------------------------------------------------------------------------- chunks
@dataclass(frozen=True)
class Chunk:
    setting: Setting
    level: str
    size: int | None
    seeds: tuple[int, ...]
    out_dir: str

    @property
    def stem(self) -> str:
        size = "default" if self.size is None else str(self.size)
        return f"{self.level}.size-{size}.seeds-{self.seeds[0]:07d}-{self.seeds[-1]:07d}"


_WORKER: dict = {}


class _Callback:
    """A progress sink with a queue's `put`, for the in-process path."""

    def __init__(self, fn):
        self.put = fn


def _init_worker(progress):
    _WORKER["progress"] = progress
    _WORKER.setdefault("envs", {})
    torch.set_num_threads(1)


def _close_envs():
    for env, _ in _WORKER.pop("envs", {}).values():
        env.close()


def _env_for(chunk: Chunk):
    key = (chunk.setting.task, chunk.level, chunk.size, chunk.setting.obs_res, chunk.setting.prompt_assets)
    envs = _WORKER.setdefault("envs", {})
    if key not in envs:
        _close_envs()
        envs = _WORKER["envs"] = {key: make_recording_env(*key)}
    return envs[key]


def run_chunk(chunk: Chunk) -> dict:
    """Generate a chunk's seeds and write its files (temporary names, renamed when complete)."""
    t0 = time.perf_counter()
    env, env_kwargs = _env_for(chunk)
    progress = _WORKER.get("progress")
    out = Path(chunk.out_dir)
    h5_tmp, json_tmp = out / f"{chunk.stem}.h5.tmp", out / f"{chunk.stem}.json.tmp"
    episodes, failed = [], {}
    with h5py.File(h5_tmp, "w") as h5:
        for seed in chunk.seeds:
            try:
                rollout = run_oracle(env, seed, render=chunk.setting.images, views=chunk.setting.views)
                if rollout.success:
                    episodes.append(write_episode(h5, len(episodes), env, rollout, chunk.setting, chunk.level,
                                                  chunk.size))
                else:
                    failed[str(seed)] = rollout.failure
            except Exception as err:  # one broken episode must not end the run: record it
                failed[str(seed)] = f"exception: {type(err).__name__}: {err}"
                traceback.print_exc(file=sys.stderr)
                _close_envs()  # the env may be in any state: rebuild it
                env, env_kwargs = _env_for(chunk)
            if progress is not None:
                progress.put(str(seed) not in failed)
    spec = env.unwrapped.spec
    meta = {
        "env_info": {"env_id": f"tasks:{chunk.setting.task}", "env_kwargs": env_kwargs,
                     "max_episode_steps": spec.max_episode_steps if spec else None},
        "source_type": "motionplanning",
        "source_desc": "cotd_maniskill task oracle (privileged state, motion-planned primitives)",
        "episodes": episodes,
        "cotd": {"format": FORMAT_NAME, "version": FORMAT_VERSION, "task": chunk.setting.task, "level": chunk.level,
                 "size": chunk.size, "views": list(chunk.setting.views), "obs_res": chunk.setting.obs_res,
                 "images": chunk.setting.images, "prompt_assets": chunk.setting.prompt_assets,
                 "seeds": list(chunk.seeds), "failed": failed,
                 "seconds": time.perf_counter() - t0},
    }
    json_tmp.write_text(json.dumps(meta, indent=1))
    # the JSON is what marks a chunk complete: rename the HDF5 first
    os.replace(h5_tmp, out / f"{chunk.stem}.h5")
    os.replace(json_tmp, out / f"{chunk.stem}.json")
    return {"stem": chunk.stem, "succeeded": len(episodes), "failed": failed, "seconds": meta["cotd"]["seconds"]}


# ---------------------------------------------------------------------------------- directory
def scan_directory(out: Path, setting: Setting) -> dict[tuple[str, int | None], set[int]]:
    """Seeds already attempted per (level, size) in `out`; refuses a directory of another kind."""
    done: dict[tuple[str, int | None], set[int]] = {}
    if not out.exists():
        return done
    for h5_path in sorted(out.glob("*.h5")):
        if not h5_path.with_suffix(".json").exists():
            raise SystemExit(f"{out} holds {h5_path.name} without its JSON: not a {FORMAT_NAME} directory "
                             f"(or a chunk renamed by hand); use another --out")
    for json_path in sorted(out.glob("*.json")):
        if json_path.name == SUMMARY:
            continue
        meta = load_json(json_path)
        info = meta.get("cotd") if isinstance(meta, dict) else None
        if not info or info.get("format") != FORMAT_NAME:
            raise SystemExit(f"{out} holds {json_path.name}, which is not a {FORMAT_NAME} file: use another --out")
        if info.get("version") != FORMAT_VERSION:
            raise SystemExit(f"{out}/{json_path.name} is format version {info.get('version')}, "
                             f"this code writes {FORMAT_VERSION}: use another --out")
        why = setting.mismatch(info)
        if why:
            raise SystemExit(f"{out} holds demonstrations made differently ({json_path.name}: {why}); "
                             f"use another --out or the same options")
        if not json_path.with_suffix(".h5").exists():
            continue  # HDF5 gone: the chunk is redone
        done.setdefault((info["level"], info["size"]), set()).update(int(s) for s in info["seeds"])
    return done


def summarize(out: Path, run: dict | None = None) -> dict:
    """Totals over every completed chunk in `out` (all runs), plus this run's timing."""
    attempted = succeeded = 0
    failed: dict[str, str] = {}
    by: dict[str, dict] = {}
    for json_path in sorted(out.glob("*.json")):
        if json_path.name == SUMMARY or not json_path.with_suffix(".h5").exists():
            continue
        meta = load_json(json_path)
        info, n_ok = meta["cotd"], len(meta["episodes"])
        key = f"{info['level']}/size-{'default' if info['size'] is None else info['size']}"
        row = by.setdefault(key, {"attempted": 0, "succeeded": 0})
        row["attempted"] += len(info["seeds"])
        row["succeeded"] += n_ok
        attempted += len(info["seeds"])
        succeeded += n_ok
        failed.update({f"{key}/seed-{s}": r for s, r in info["failed"].items()})
    summary = {"attempted": attempted, "succeeded": succeeded, "failed": failed, "by_level_and_size": by}
    if run:
        summary.update(run)
    (out / SUMMARY).write_text(json.dumps(summary, indent=2))
    return summary


def _size(text: str) -> int | None:
    if text == "default":
        return None
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"a size is an integer or 'default', got {text!r}") from None


def plan_seeds(first: int, count: int, shard: int, num_shards: int) -> list[int]:
    """This shard's disjoint, contiguous share of seeds first .. first + count - 1."""
    if not 0 <= shard < num_shards:
        raise SystemExit(f"--shard must be in [0, {num_shards - 1}], got {shard}")
    return [first + int(i) for i in np.array_split(np.arange(count), num_shards)[shard]]


# ---------------------------------------------------------------------------------- main
def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default=None, help="task id, alias (rearrange, reasoning, constraints) or 'all' "
                                                "(default with no arguments: all)")
    p.add_argument("--level", default="train", help="train, L1, L2 or L3")
    p.add_argument("--num-episodes", type=int, default=None, help=f"seeds to attempt (default {DEFAULT_EPISODES} "
                                                                   f"with no --task, else 100)")
    p.add_argument("--out", type=Path, default=None, help=f"output directory (default {DEFAULT_OUT}[/<task>])")
    p.add_argument("--seed", type=int, default=0, help="first seed; successive seeds follow")
    p.add_argument("--size", type=_size, nargs="+", default=[None], metavar="SIZE",
                   help="task size (objects / containers / blocks), or 'default' (the task's own, maybe "
                        "sampled per episode); several sizes make a mixed-size set, size j (in the order "
                        "given) on the j-th block of --num-episodes seeds")
    p.add_argument("--workers", type=int, default=1, help="worker processes on this machine")
    p.add_argument("--shard", type=int, default=0)
    p.add_argument("--num-shards", type=int, default=1)
    p.add_argument("--obs-res", type=int, default=128, help="image side in pixels")
    p.add_argument("--views", default=",".join(VIEWS), help="comma-separated cameras to store")
    p.add_argument("--no-images", action="store_true", help="store no images (states, actions, keyframe steps)")
    p.add_argument("--chunk-size", type=int, default=10, help="seeds per file (the unit of resumption)")
    p.add_argument("--prompt-assets", default=DEFAULT_PROMPT_ASSETS, choices=PROMPT_ASSET_STYLES,
                   help="how prompt object assets are framed (cotd_maniskill.asset_styles; default "
                        f"{DEFAULT_PROMPT_ASSETS}; scene-scale: as demos made before the option)")
    args = p.parse_args(argv)
    args.defaults_chosen = []  # printed by main, in one line
    if args.num_episodes is None:
        args.num_episodes = DEFAULT_EPISODES if args.task is None else 100
        args.defaults_chosen.append(f"--num-episodes {args.num_episodes}")
    if args.task is None:
        args.task = "all"
        args.defaults_chosen.append("--task all")
    if args.out is None:
        args.defaults_chosen.append(f"--out {DEFAULT_OUT} (a directory per task)")
    for name in ("num_episodes", "workers", "num_shards", "obs_res", "chunk_size"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1")
    return args


def main(argv=None) -> dict:
    args = parse_args(argv)
    if args.defaults_chosen:
        print("gen_demos: defaults: " + " ".join(args.defaults_chosen), flush=True)

    try:
        level = check_level(args.level)
        task_ids = sorted(TASKS) if args.task == "all" else [check_task_id(args.task)]
        views = tuple(v.strip() for v in args.views.split(",") if v.strip())
        bad = [v for v in views if v not in VIEWS]
        if bad or not views:
            raise ValueError(f"unknown views {bad or views}; valid views: {list(VIEWS)}")
        if len(set(args.size)) < len(args.size):
            raise ValueError(f"--size lists a size twice: {args.size}")
        for task_id in task_ids:
            for size in args.size:
                TASKS[task_id].check_size(size)
    except ValueError as err:
        raise SystemExit(f"error: {err}") from None
    root = args.out or DEFAULT_OUT
    # several sizes: disjoint seed blocks, so no two episodes of the set can be one scene
    seeds = {size: plan_seeds(args.seed + j * args.num_episodes, args.num_episodes, args.shard, args.num_shards)
             for j, size in enumerate(args.size)}

    chunks, dirs = [], {}
    for task_id in task_ids:
        out = root / task_id if (args.task == "all") else (root if args.out else root / task_id)
        setting = Setting(task_id, views, args.obs_res, not args.no_images, args.prompt_assets)
        attempted = scan_directory(out, setting)
        out.mkdir(parents=True, exist_ok=True)
        for tmp in out.glob("*.tmp"):  # left by an interrupted run
            tmp.unlink()
        already = 0
        for size, size_seeds in seeds.items():
            done = attempted.get((level, size), set())
            todo = [s for s in size_seeds if s not in done]
            already += len(size_seeds) - len(todo)
            for i in range(0, len(todo), args.chunk_size):
                chunks.append(Chunk(setting, level, size, tuple(todo[i:i + args.chunk_size]), str(out)))
        dirs[task_id] = (out, already)

    total = sum(len(c.seeds) for c in chunks)
    skipped = sum(n for _, n in dirs.values())
    if skipped:
        print(f"resuming: {skipped} seeds already attempted, {total} to go")
    t0 = time.perf_counter()
    finished: list[float] = []  # when each episode finished (for the steady-state rate)
    kept = []
    with tqdm(total=total, desc="episodes", unit="ep", dynamic_ncols=True) as bar:
        def on_episode(succeeded: bool):
            finished.append(time.perf_counter())
            kept.append(succeeded)
            bar.update()
            bar.set_postfix(succeeded=sum(kept))

        if args.workers == 1 or len(chunks) <= 1:
            _init_worker(_Callback(on_episode))
            try:
                for chunk in chunks:
                    run_chunk(chunk)
            finally:
                _close_envs()
        else:
            ctx = mp.get_context("spawn")
            progress = ctx.Manager().Queue()
            with ProcessPoolExecutor(args.workers, mp_context=ctx, initializer=_init_worker,
                                     initargs=(progress,)) as pool:
                pending = [pool.submit(run_chunk, c) for c in chunks]
                while not all(f.done() for f in pending) or not progress.empty():
                    try:
                        on_episode(progress.get(timeout=0.5))
                    except queue.Empty:
                        pass
                try:
                    for f in pending:
                        f.result()
                except BrokenProcessPool as err:
                    raise SystemExit(f"a worker process died ({err}); completed chunks are kept: "
                                     f"run the same command again to resume") from None
    wall = time.perf_counter() - t0
    ok = sum(kept)
    run = {"this_run": {"attempted": total, "succeeded": ok, "wall_seconds": round(wall, 2), "workers": args.workers,
                        "episodes_per_minute": round(60 * total / wall, 2) if total and wall > 0 else None,
                        # without the start-up (imports, env creation, shader compilation)
                        "steady_episodes_per_minute": round(60 * (len(finished) - 1) / (finished[-1] - finished[0]), 2)
                        if len(finished) > 2 and finished[-1] > finished[0] else None}}
    summaries = {}
    for task_id, (out, _) in dirs.items():
        summaries[task_id] = s = summarize(out, run if len(dirs) == 1 else None)
        print(f"{task_id}: {s['succeeded']}/{s['attempted']} episodes kept in {out} "
              f"({len(s['failed'])} failed seeds; see {out / SUMMARY})")
    if len(dirs) > 1:
        (root / SUMMARY).write_text(json.dumps({"tasks": summaries, **run}, indent=2))
    r = run["this_run"]
    print(f"summary: attempted {r['attempted']}, succeeded {r['succeeded']}, failed {r['attempted'] - r['succeeded']}, "
          f"{r['episodes_per_minute']} episodes/min, {r['wall_seconds']} s wall, {args.workers} workers")
    return {"tasks": summaries, **run}


if __name__ == "__main__":
    main()
