"""The demonstration file format: ManiSkill's `RecordEpisode` layout plus keyframes and prompts.

One chunk of episodes is an HDF5 file and a JSON file of the same stem (`X.h5`, `X.json`), as
ManiSkill writes them, so `python -m mani_skill.trajectory.replay_trajectory --traj-path X.h5`
replays them. The JSON's `env_info.env_id` is `"tasks:<TaskId>"`: gymnasium imports the module
`tasks` (which registers the task packs) before making the env.

HDF5, per episode `traj_<episode_id>` (T control steps; K keyframes after the initial scene):

    actions                (T, A) float32   pd_joint_pos targets, one per control step
    terminated, truncated, success, fail   (T,) bool
    env_states/actors/<name>              (T+1, 13) float32      as `get_state_dict()`, batch
    env_states/articulations/<name>       (T+1, 13 + 2 dof)      dimension dropped
    env_states/task/<flag>                (T+1,)                 task-phase flags
    keyframe_steps         (K+1,) int32    index into env_states of each keyframe (0 = initial)
    keyframes/<view>/rgb           (K+1, H, W, 3) uint8 gzip      (absent with --no-images)
    keyframes/<view>/segmentation  (K+1, H, W) uint8|uint16 gzip
    primitives/pose0_position, pose1_position (P, 2) float32; pose0_rotation, pose1_rotation (P, 1)
    primitives/executed    (P,) bool   False = refused or failed (a retry follows)
    primitives/control_steps (P,) int32
    primitives/keyframe    (P,) int32  keyframe it led to (1..K), -1 if not executed
    prompt/assets/<placeholder>/<view>/rgb, segmentation   (H, W, 3) / (H, W)   (absent with --no-images)
    attrs: meta (JSON: task, level, size, seed, horizon, num_keyframes, robot, end_effector
           ("gripper" | "spatula"), episode = the task's Episode.meta()), prompt (JSON: template, text,
           words, assets' kinds/objects/poses/segmentation ids), objects (JSON: segmentation id ->
           {name, shape, texture, category, role}), subprompts (JSON list of K strings: the task's
           `subprompt()` before each keyframe's primitive, "put the red heart into the green
           bowl"; absent in files made before it was stored)

JSON: `env_info` {env_id, env_kwargs, max_episode_steps}, `source_type`, `source_desc`,
`episodes` [{episode_id, episode_seed, reset_kwargs, control_mode, elapsed_steps, success, fail,
task, level, size, horizon, num_keyframes, prompt}], and `cotd` {format, version, task, level,
size, views, obs_res, images, prompt_assets (how object assets are framed,
`cotd_maniskill.asset_styles`; absent = "scene-scale", files made before the option), seeds
(attempted), failed {seed: reason}}.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import h5py
import numpy as np

FORMAT_NAME = "cotd-maniskill-demos"
FORMAT_VERSION = 1
#: Datasets every episode group must have (images only when the file says it stores them).
REQUIRED = ("actions", "success", "env_states", "keyframe_steps", "primitives/executed",
            "primitives/keyframe", "primitives/pose0_position", "primitives/pose1_position")
PRIMITIVE_KEYS = ("pose0_position", "pose0_rotation", "pose1_position", "pose1_rotation")
GZIP = dict(compression="gzip", compression_opts=4, fletcher32=True)
#: Small uncompressed arrays still get a checksum, so a corrupt byte is an error, not data.
CHECKSUM = dict(fletcher32=True)


class DemoFileError(ValueError):
    """A demonstration file that is missing, truncated or not in this format (names the file,
    and the episode where one is at fault; `episode` may name several, comma-separated).

    `DemoFileError(message)` with one argument keeps the message as it is: that is how a
    DataLoader worker's error is raised again, with its type, in the main process."""

    def __init__(self, path, reason: str | None = None, episode: str | None = None):
        if reason is None:
            super().__init__(str(path))
        else:
            label = "episodes" if episode and "," in episode else "episode"
            where = f"{path}" + (f", {label} {episode}" if episode else "")
            super().__init__(f"{where}: {reason}")
        self.path, self.reason, self.episode = str(path), reason, episode

    def __reduce__(self):
        return type(self), (self.path, self.reason, self.episode)


def seg_dtype(segmentation: np.ndarray) -> np.dtype:
    """The smallest unsigned type that holds the segmentation ids (never int64 on disk)."""
    hi = int(segmentation.max(initial=0))
    if int(segmentation.min(initial=0)) < 0 or hi > np.iinfo(np.uint16).max:
        raise ValueError(f"segmentation ids out of range [0, 65535]: {segmentation.min()}..{hi}")
    return np.dtype(np.uint8) if hi <= np.iinfo(np.uint8).max else np.dtype(np.uint16)


def write_views(group: h5py.Group, frames: list[dict[str, dict[str, np.ndarray]]] | dict, views) -> None:
    """Write {view: {rgb, segmentation}} (one frame) or a list of them (stacked) under `group`."""
    stacked = isinstance(frames, list)
    for view in views:
        vg = group.create_group(view)
        rgb = np.stack([f[view]["rgb"] for f in frames]) if stacked else frames[view]["rgb"]
        seg = np.stack([f[view]["segmentation"] for f in frames]) if stacked else frames[view]["segmentation"]
        # one chunk per frame: a sample reads single keyframes
        vg.create_dataset("rgb", data=np.asarray(rgb, dtype=np.uint8), **GZIP,
                          chunks=(1, *rgb.shape[1:]) if stacked else None)
        vg.create_dataset("segmentation", data=seg.astype(seg_dtype(seg)), **GZIP,
                          chunks=(1, *seg.shape[1:]) if stacked else None)


def write_state_tree(group: h5py.Group, key: str, states: list[dict]) -> None:
    """Stack a list of (nested) state dicts into datasets of shape (T+1, ...)."""
    first = states[0]
    if isinstance(first, dict):
        sub = group.create_group(key, track_order=True)
        for k in first:
            write_state_tree(sub, k, [s[k] for s in states])
        return
    arr = np.stack([np.asarray(s) for s in states])
    if arr.dtype == np.float64:
        arr = arr.astype(np.float32)
    group.create_dataset(key, data=arr, **GZIP)


def load_json(path: Path) -> dict:
    path = Path(path)
    if not path.exists():
        raise DemoFileError(path, "its companion JSON is missing (the chunk was not completed)")
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise DemoFileError(path, f"not valid JSON ({err})") from None


def open_demo_file(path) -> tuple[h5py.File, dict]:
    """Open one chunk (`.h5`) read-only and check its format; returns (h5 file, JSON dict).

    Raises `DemoFileError` naming the file (and the episode) for anything missing or corrupt."""
    path = Path(path)
    if path.suffix != ".h5":
        raise DemoFileError(path, "expected an .h5 demonstration file")
    if not path.exists():
        raise DemoFileError(path, "no such file")
    meta = load_json(path.with_suffix(".json"))
    info = meta.get("cotd") if isinstance(meta, dict) else None
    if not info or info.get("format") != FORMAT_NAME:
        raise DemoFileError(path, f"its JSON is not a {FORMAT_NAME} file (no 'cotd' format entry)")
    if info.get("version") != FORMAT_VERSION:
        raise DemoFileError(path, f"format version {info.get('version')}, this code reads {FORMAT_VERSION}")
    try:
        h5 = h5py.File(path, "r")
    except OSError as err:
        names = episode_names(meta)
        lost = ", ".join(names) if names else None
        cut = re.search(r"truncated file: eof = (\d+).*stored_eof = (\d+)", str(err))
        if cut:
            have, want = int(cut.group(1)), int(cut.group(2))
            reason = (f"truncated HDF5 ({have} of {want} bytes, {100 * have / max(want, 1):.0f}%): none of its "
                      f"{len(names)} episodes can be read; delete it and rerun gen_demos with the same "
                      f"arguments to make the chunk again")
        else:
            reason = f"unreadable HDF5 ({err})"
        raise DemoFileError(path, reason, lost) from None
    return h5, meta


def episode_names(meta: dict) -> list[str]:
    """The `traj_<id>` groups a chunk's JSON lists."""
    episodes = meta.get("episodes") if isinstance(meta, dict) else None
    return [f"traj_{e['episode_id']}" for e in episodes or () if isinstance(e, dict) and "episode_id" in e]


def check_episode(path, h5: h5py.File, traj: str, images: bool, views) -> h5py.Group:
    """The episode group `traj`, after checking that its datasets are there and consistent."""
    try:
        g = h5[traj]
    except (KeyError, OSError, RuntimeError) as err:
        raise DemoFileError(path, f"missing or unreadable ({err})", traj) from None
    try:
        missing = [k for k in REQUIRED if k not in g]
        if images:
            missing += [f"keyframes/{v}/{m}" for v in views for m in ("rgb", "segmentation")
                        if f"keyframes/{v}/{m}" not in g]
        if missing:
            raise DemoFileError(path, f"missing datasets {missing}", traj)
        k1 = g["keyframe_steps"].shape[0]
        if images:
            for v in views:
                if g[f"keyframes/{v}/rgb"].shape[0] != k1:
                    raise DemoFileError(path, f"{v} keyframes ({g[f'keyframes/{v}/rgb'].shape[0]}) != "
                                              f"keyframe_steps ({k1})", traj)
    except (OSError, RuntimeError) as err:
        raise DemoFileError(path, f"corrupt data ({err})", traj) from None
    return g


def read_array(path, dataset: h5py.Dataset, index=()) -> np.ndarray:
    """dataset[index], with h5py's read errors (a truncated file) turned into DemoFileError."""
    try:
        return dataset[index]
    except (OSError, RuntimeError, ValueError) as err:
        episode = dataset.name.split("/")[1] if dataset.name.count("/") > 1 else None
        raise DemoFileError(path, f"cannot read {dataset.name} ({err})", episode) from None


def demo_files(root) -> list[Path]:
    """Completed chunk files under a directory (recursively), or the file itself."""
    root = Path(root)
    if root.is_file():
        return [root]
    if not root.exists():
        raise FileNotFoundError(f"{root}: no such file or directory")
    return sorted(p for p in root.rglob("*.h5") if p.with_suffix(".json").exists())
