"""Keyframe samples of the demonstrations (see `demo_format`) for training CoTDiffusion's models.

    ds = KeyframeDataset("data/demos")                  # one or many files or directories
    loader = DataLoader(ds, batch_size=32, shuffle=True, num_workers=4, collate_fn=collate)

One sample is one step i = 1..K of one episode (K keyframes after the initial scene x_0): the
images x_0, x_{i-1}, x_i and x_{i+1} (x_i again at the last step, `is_last`) in every view,
their segmentations, the residual mask of x_i against x_{i-1}, the prompt, and the primitive
that led from x_{i-1} to x_i. Keys (V views, in `views` order; H = W = the files' `obs_res`):

    x0, x_prev, x_cur, x_next       uint8   (V, 3, H, W)
    seg0, seg_prev, seg_cur, seg_next  int64  (V, H, W)   segmentation ids (see `objects`)
    residual_mask                   bool    (V, H, W)    where x_i differs from x_{i-1}
    is_last                         bool    ()           i == K (x_next is x_i)
    action                          float32 (6,)         pose0 x, y, yaw, pose1 x, y, yaw
    end_effector                    int64   ()           0 gripper, 1 spatula
    step, horizon                   int64   ()           i and K
    control_steps                   int64   ()           control steps the primitive took
    attempts                        int64   ()           primitives tried for this step (refused ones too)
    subprompt        str | None  the task's step-wise instruction for step i ("put the red heart
                     into the green bowl"); None in files made before demos stored them
    prompt_text      str    the template, words filled, image placeholders kept as "{name}"
    prompt_segments  list of ("text", str) and ("image", name), in reading order
    prompt_assets    {name: {rgb (V,3,H,W) uint8, segmentation (V,H,W) int64, kind, objects,
                     poses, segmentation_ids {id: object name}}}
    prompt           {template, words, text, segments, assets}  (the same, as one dict)
    objects          {segmentation id: {name, shape, texture, category, role}}
    task, level, size, seed, file, traj, index
    history_rgb, history_seg, history_actions   (with `with_fields(history=True)`) keyframes
                     x_0..x_{i-1} (i, V, 3, H, W) and their segmentations (i, V, H, W), the
                     primitives 1..i-1 between them float32 (i-1, 6)
    episode_seg      (with segmentations, unless `with_fields(episode=False)`) the segmentations
                     of all the episode's keyframes x_0..x_K (K + 1, V, H, W)

`dataset.with_fields(frames, segmentation, prompt)` gives a copy whose samples hold only some
of the images (and optionally no segmentations or prompt), for a consumer that needs less.

The dataset keeps only an index (a few numbers per episode) and opens the HDF5 files lazily,
in each process that reads them (DataLoader workers open their own; a handle is never used
across a fork), at most `max_open_files` at a time. Files are checked when the dataset is
built (their JSON, their HDF5 metadata and the few small per-episode arrays): a truncated or
malformed file raises `DemoFileError` naming it and its episodes there; damaged image data
only shows when it is read, and raises `DemoFileError` naming the file and the episode then.
"""

from __future__ import annotations

import copy
import json
import os
import string
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import h5py
import numpy as np
import torch
from torch.utils.data import Dataset

from cotd_maniskill.asset_styles import LEGACY_PROMPT_ASSETS
from cotd_maniskill.demo_format import (PRIMITIVE_KEYS, DemoFileError, check_episode, demo_files,
                                        open_demo_file, read_array)
from cotd_maniskill.residual import RESIDUAL_THRESHOLD, residual_mask

END_EFFECTORS = {"gripper": 0, "spatula": 1}
IMAGE_KEYS = ("x0", "x_prev", "x_cur", "x_next")
SEG_KEYS = ("seg0", "seg_prev", "seg_cur", "seg_next")


# ---------------------------------------------------------------------------------- helpers
def prompt_segments(template: str, words: dict[str, str]) -> list[tuple[str, str]]:
    """The prompt in reading order: ("text", str) pieces (words filled in, adjacent text joined)
    and ("image", placeholder) pieces."""
    out: list[tuple[str, str]] = []

    def text(piece: str):
        if not piece:
            return
        if out and out[-1][0] == "text":
            out[-1] = ("text", out[-1][1] + piece)
        else:
            out.append(("text", piece))

    for literal, name, _, _ in string.Formatter().parse(template):
        text(literal)
        if name is None:
            continue
        if name in words:
            text(str(words[name]))
        else:
            out.append(("image", name))
    return out


def _chw(rgb: np.ndarray) -> torch.Tensor:
    """(..., H, W, 3) uint8 -> (..., 3, H, W) uint8 tensor (contiguous)."""
    return torch.from_numpy(np.ascontiguousarray(np.moveaxis(rgb, -1, -3)))


def _seg(seg: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(seg.astype(np.int64))


def _as_list(paths) -> list:
    if isinstance(paths, (str, os.PathLike)):
        return [paths]
    return list(paths)


@dataclass(frozen=True)
class FileInfo:
    """What the index keeps per file."""

    path: str
    task: str
    level: str
    size: int | None
    views: tuple[str, ...]
    obs_res: int
    prompt_assets: str = LEGACY_PROMPT_ASSETS  # how its prompt object assets are framed


# ---------------------------------------------------------------------------------- dataset
class KeyframeDataset(Dataset):
    """Every step i = 1..K of every episode in `paths` (files or directories; see the module
    docstring for the samples).

    views: the cameras to give, in this order (default: the first file's, all of them; every
    file must have them). residual_threshold: see `residual_mask`. max_open_files: HDF5 handles
    kept open per process (least recently used closed first). cache_episodes: episodes whose
    attributes and prompt images are kept per process (consecutive steps of one episode share
    them). check: read each episode's small arrays at construction to validate it (default);
    without it only the JSON and the files' headers are looked at.
    """

    def __init__(self, paths, views: Sequence[str] | None = None, residual_threshold: int = RESIDUAL_THRESHOLD,
                 max_open_files: int = 16, cache_episodes: int = 8, check: bool = True):
        self.frames: tuple[str, ...] = IMAGE_KEYS
        self.segmentation = True
        self.prompt = True
        self.history = False
        self.episode = True
        roots = _as_list(paths)
        if not roots:
            raise DemoFileError("KeyframeDataset", "no paths given")
        files: list[Path] = []
        for root in roots:
            found = demo_files(root)
            if not found:
                raise DemoFileError(root, "no demonstration files here (a chunk is an .h5 with its .json; "
                                          "make some with python -m cotd_maniskill.gen_demos)")
            files += found
        self.residual_threshold = int(residual_threshold)
        self.max_open_files = max(1, int(max_open_files))
        self.cache_episodes = max(1, int(cache_episodes))
        self.views: tuple[str, ...] | None = tuple(views) if views is not None else None
        self.files: list[FileInfo] = []
        ep_file, ep_id, ep_k, ep_seed = [], [], [], []
        for path in files:
            info, episodes = self._index_file(path, check)
            if not episodes:
                continue  # every seed of the chunk failed: nothing to learn from
            fi = len(self.files)
            self.files.append(info)
            for episode_id, k, seed in episodes:
                ep_file.append(fi)
                ep_id.append(episode_id)
                ep_k.append(k)
                ep_seed.append(seed)
        if not ep_k:
            raise DemoFileError(", ".join(map(str, roots)), "no episodes with keyframes in these files")
        # the index: one row per episode, samples found by binary search over the offsets
        self._ep_file = np.asarray(ep_file, dtype=np.int32)
        self._ep_id = np.asarray(ep_id, dtype=np.int32)
        self._ep_k = np.asarray(ep_k, dtype=np.int32)
        self._ep_seed = np.asarray(ep_seed, dtype=np.int64)
        self._offsets = np.concatenate([[0], np.cumsum(self._ep_k, dtype=np.int64)])
        self._reset_process_state()

    def with_fields(self, frames: Sequence[str] = IMAGE_KEYS, segmentation: bool = True,
                    prompt: bool = True, history: bool = False, episode: bool = False) -> "KeyframeDataset":
        """A copy of this dataset (same index, files opened anew) whose samples hold only the
        images `frames` (a subset of x0, x_prev, x_cur, x_next), their segmentations only with
        `segmentation`, the residual mask only when both x_prev and x_cur are read, and the
        prompt only with `prompt`; everything else a sample holds stays. Reading less is what
        makes a training stage that needs two images not wait for the other two. `history`
        adds the episode so far (`history_rgb`, `history_seg`, `history_actions`), for a policy
        that reads the whole trajectory; `episode` (with `segmentation`) the segmentations of all
        the episode's keyframes (`episode_seg`)."""
        unknown = [f for f in frames if f not in IMAGE_KEYS]
        if unknown or not frames:
            raise ValueError(f"frames must be a non-empty subset of {list(IMAGE_KEYS)}, got {list(frames)}")
        other = copy.copy(self)
        other.frames = tuple(f for f in IMAGE_KEYS if f in frames)
        other.segmentation, other.prompt, other.history = bool(segmentation), bool(prompt), bool(history)
        other.episode = bool(episode) and other.segmentation
        other._reset_process_state()
        return other

    def seeds(self) -> dict[str, dict[str, list[int]]]:
        """{task: {level: sorted episode seeds}} of the episodes indexed (e.g. so an evaluation
        can refuse seeds a model was trained on)."""
        out: dict[str, dict[str, set]] = {}
        for e in range(self.num_episodes):
            info = self.files[self._ep_file[e]]
            out.setdefault(info.task, {}).setdefault(info.level, set()).add(int(self._ep_seed[e]))
        return {t: {lv: sorted(s) for lv, s in levels.items()} for t, levels in out.items()}

    def subprompts(self) -> tuple[list[str], list[str]]:
        """(the distinct sub-prompt texts of the episodes, in index order; the files holding an
        episode that stores none, made before demos stored them)."""
        texts, missing = {}, []
        for fi, info in enumerate(self.files):
            with h5py.File(info.path, "r") as h5:
                for e in np.flatnonzero(self._ep_file == fi):
                    attrs = h5[f"traj_{int(self._ep_id[e])}"].attrs
                    if "subprompts" not in attrs:
                        missing.append(info.path)
                        break
                    texts.update(dict.fromkeys(json.loads(attrs["subprompts"])))
        return list(texts), missing

    # ------------------------------------------------------------------ construction
    def _index_file(self, path: Path, check: bool):
        """(FileInfo, [(episode_id, K, seed)]) after checking the file; raises DemoFileError."""
        h5, meta = open_demo_file(path)
        try:
            cotd = meta["cotd"]
            if not cotd.get("images", False):
                raise DemoFileError(path, "stores no images (made with --no-images): a KeyframeDataset needs "
                                          "keyframe images; make the demonstrations without --no-images")
            file_views = tuple(cotd.get("views", ()))
            if self.views is None:
                self.views = file_views
            missing = [v for v in self.views if v not in file_views]
            if missing or not self.views:
                raise DemoFileError(path, f"has views {list(file_views)}, asked for {list(self.views)}")
            res = int(cotd["obs_res"])
            if self.files and res != self.files[0].obs_res:
                raise DemoFileError(path, f"images are {res} px, {self.files[0].path} has {self.files[0].obs_res} px: "
                                          f"one dataset needs one resolution")
            style = str(cotd.get("prompt_assets", LEGACY_PROMPT_ASSETS))
            if self.files and style != self.files[0].prompt_assets:
                raise DemoFileError(path, f"frames its prompt's object assets {style!r}, {self.files[0].path} "
                                          f"{self.files[0].prompt_assets!r}: one dataset needs one prompt_assets "
                                          f"style (make the demos again with one --prompt-assets)")
            info = FileInfo(str(path), str(cotd["task"]), str(cotd["level"]), cotd.get("size"), file_views, res,
                            style)
            episodes = []
            for entry in meta.get("episodes", []):
                traj = f"traj_{entry['episode_id']}"
                g = check_episode(path, h5, traj, True, self.views)
                k = self._check_episode(path, traj, g, entry, res, check)
                if k > 0:
                    episodes.append((int(entry["episode_id"]), k, int(entry.get("episode_seed", -1))))
            return info, episodes
        except (KeyError, TypeError, ValueError) as err:
            if isinstance(err, DemoFileError):
                raise
            raise DemoFileError(path, f"its JSON is malformed ({type(err).__name__}: {err})") from None
        finally:
            h5.close()

    def _check_episode(self, path, traj: str, g: h5py.Group, entry: dict, res: int, check: bool) -> int:
        try:
            k = int(g["keyframe_steps"].shape[0]) - 1
            if "num_keyframes" in entry and int(entry["num_keyframes"]) != k:
                raise DemoFileError(path, f"JSON says {entry['num_keyframes']} keyframes, keyframe_steps has {k}",
                                    traj)
            for v in self.views:
                shape = g[f"keyframes/{v}/rgb"].shape
                if tuple(shape[1:]) != (res, res, 3):
                    raise DemoFileError(path, f"keyframes/{v}/rgb is {shape}, expected (K+1, {res}, {res}, 3)", traj)
                if tuple(g[f"keyframes/{v}/segmentation"].shape) != (k + 1, res, res):
                    raise DemoFileError(path, f"keyframes/{v}/segmentation is "
                                              f"{g[f'keyframes/{v}/segmentation'].shape}", traj)
            if not check:
                return k
            prompt = json.loads(g.attrs["prompt"])
            json.loads(g.attrs["meta"])
            json.loads(g.attrs["objects"])
            for name in prompt.get("assets", {}):
                for v in self.views:
                    for m in ("rgb", "segmentation"):
                        if f"prompt/assets/{name}/{v}/{m}" not in g:
                            raise DemoFileError(path, f"missing prompt/assets/{name}/{v}/{m}", traj)
            if "subprompts" in g.attrs:
                subprompts = json.loads(g.attrs["subprompts"])
                if not (isinstance(subprompts, list) and len(subprompts) == k
                        and all(isinstance(t, str) and t for t in subprompts)):
                    raise DemoFileError(path, f"subprompts must be {k} non-empty strings, got {subprompts!r}", traj)
            kf = read_array(path, g["primitives/keyframe"], ())
            executed = read_array(path, g["primitives/executed"], ())
            got = sorted(int(x) for x, e in zip(kf, executed) if e)
            if got != list(range(1, k + 1)):
                raise DemoFileError(path, f"executed primitives lead to keyframes {got}, expected 1..{k}", traj)
            return k
        except DemoFileError:
            raise
        except (KeyError, OSError, RuntimeError, ValueError, TypeError) as err:
            raise DemoFileError(path, f"malformed episode ({type(err).__name__}: {err})", traj) from None

    # ------------------------------------------------------------------ per-process state
    def _reset_process_state(self):
        self._pid = os.getpid()
        self._handles: OrderedDict[int, h5py.File] = OrderedDict()
        self._episodes: OrderedDict[int, dict] = OrderedDict()

    def _check_process(self):
        if self._pid != os.getpid():
            # forked (a DataLoader worker): the parent's handles are left untouched, not closed
            # or used here; this process opens its own
            self._inherited = (self._handles, self._episodes, getattr(self, "_inherited", None))
            self._reset_process_state()

    def __getstate__(self):  # for spawned workers: no handles, no caches
        state = self.__dict__.copy()
        for key in ("_handles", "_episodes", "_inherited"):
            state.pop(key, None)
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._reset_process_state()

    def _file(self, fi: int) -> h5py.File:
        self._check_process()
        h5 = self._handles.get(fi)
        if h5 is not None:
            self._handles.move_to_end(fi)
            return h5
        while len(self._handles) >= self.max_open_files:
            _, old = self._handles.popitem(last=False)
            old.close()
        h5, _ = open_demo_file(self.files[fi].path)
        self._handles[fi] = h5
        return h5

    def close(self):
        """Close this process's HDF5 handles (they reopen when needed)."""
        self._check_process()
        for h5 in self._handles.values():
            h5.close()
        self._handles.clear()
        self._episodes.clear()

    def __del__(self):
        try:
            if getattr(self, "_pid", None) == os.getpid():
                for h5 in self._handles.values():
                    h5.close()
        except Exception:
            pass

    # ------------------------------------------------------------------ index
    def __len__(self) -> int:
        return int(self._offsets[-1])

    @property
    def num_episodes(self) -> int:
        return len(self._ep_k)

    def sample_tasks(self) -> tuple[list[str], np.ndarray]:
        """(the tasks in order of first appearance, each sample's index into them): what a
        training loader needs to weight the tasks of a mixed demo set (`data.task_mix`)."""
        names: list[str] = []
        per_episode = []
        for e in range(self.num_episodes):
            task = self.files[self._ep_file[e]].task
            if task not in names:
                names.append(task)
            per_episode.append(names.index(task))
        return names, np.repeat(np.asarray(per_episode, dtype=np.int64), self._ep_k)

    def locate(self, index: int) -> tuple[str, str, int]:
        """(file, traj, step i) of sample `index`."""
        e, step = self._split(index)
        return self.files[self._ep_file[e]].path, f"traj_{self._ep_id[e]}", step

    def episodes(self) -> Iterable[tuple[str, str, int]]:
        """(file, traj, K) of every episode, in index order."""
        for e in range(self.num_episodes):
            yield self.files[self._ep_file[e]].path, f"traj_{self._ep_id[e]}", int(self._ep_k[e])

    def episode_samples(self, file, traj: str) -> range:
        """The sample indices of one episode (steps 1..K)."""
        file = str(file)
        for e in range(self.num_episodes):
            if f"traj_{self._ep_id[e]}" == traj and self.files[self._ep_file[e]].path == file:
                return range(int(self._offsets[e]), int(self._offsets[e + 1]))
        raise KeyError(f"{file}: no episode {traj} in this dataset")

    def actions(self) -> torch.Tensor:
        """The primitive action of every sample, in index order: float32 (len(self), 6), equal to
        `self[i]["action"]` row by row, read from the small primitive arrays only (no image is
        decoded), e.g. to fit an action normaliser on the training data."""
        rows = []
        for e in range(self.num_episodes):
            fi = int(self._ep_file[e])
            path, traj = self.files[fi].path, f"traj_{self._ep_id[e]}"
            try:
                prims = self._file(fi)[traj]["primitives"]
                kf = read_array(path, prims["keyframe"])
                executed = read_array(path, prims["executed"])
                pose = np.concatenate([read_array(path, prims[k]).reshape(len(kf), -1) for k in PRIMITIVE_KEYS],
                                      axis=1)
            except DemoFileError:
                raise
            except (KeyError, OSError, RuntimeError, ValueError, TypeError) as err:
                raise DemoFileError(path, f"cannot read primitives ({type(err).__name__}: {err})", traj) from None
            by_step = {int(k): i for i, (k, x) in enumerate(zip(kf, executed)) if x and k > 0}
            for step in range(1, int(self._ep_k[e]) + 1):
                if step not in by_step:
                    raise DemoFileError(path, f"no executed primitive leads to keyframe {step}", traj)
                rows.append(pose[by_step[step]])
        return torch.from_numpy(np.stack(rows).astype(np.float32))

    def _split(self, index: int) -> tuple[int, int]:
        n = len(self)
        if index < 0:
            index += n
        if not 0 <= index < n:
            raise IndexError(f"sample {index} out of range (dataset of {n})")
        e = int(np.searchsorted(self._offsets, index, side="right")) - 1
        return e, int(index - self._offsets[e]) + 1

    # ------------------------------------------------------------------ reading
    def _episode(self, e: int, path: str, traj: str, g: h5py.Group) -> dict:
        """The episode's attributes, primitives and prompt images as stored (cached per process)."""
        cached = self._episodes.get(e)
        if cached is not None:
            self._episodes.move_to_end(e)
            return cached
        meta = json.loads(g.attrs["meta"])
        prompt = json.loads(g.attrs["prompt"])
        objects = {int(k): v for k, v in json.loads(g.attrs["objects"]).items()}
        prims = g["primitives"]
        kf = read_array(path, prims["keyframe"])
        executed = read_array(path, prims["executed"])
        pose = np.concatenate([read_array(path, prims[k]).reshape(len(kf), -1) for k in PRIMITIVE_KEYS], axis=1)
        steps = read_array(path, prims["control_steps"]) if "control_steps" in prims else np.zeros(len(kf), np.int32)
        by_step = {int(k): i for i, (k, x) in enumerate(zip(kf, executed)) if x and k > 0}
        # primitives tried for each step: the executed one and the refused/failed ones before it
        attempts, tried = {}, 0
        for k, x in zip(kf, executed):
            tried += 1
            if x and k > 0:
                attempts[int(k)], tried = tried, 0
        assets = {}
        for name, a in prompt.get("assets", {}).items():
            rgb = np.stack([read_array(path, g[f"prompt/assets/{name}/{v}/rgb"]) for v in self.views])
            seg = np.stack([read_array(path, g[f"prompt/assets/{name}/{v}/segmentation"]) for v in self.views])
            assets[name] = {"rgb": rgb, "segmentation": seg, "kind": a.get("kind"),
                            "objects": a.get("objects", []), "poses": a.get("poses", []),
                            "segmentation_ids": {int(k): v for k, v in a.get("segmentation_ids", {}).items()}}
        template, words = prompt.get("template", ""), prompt.get("words", {})
        text = prompt.get("text") or template.format(**words, **{k: "{" + k + "}" for k in assets})
        segments = prompt_segments(template, words)
        ee = meta.get("end_effector", "gripper")
        if ee not in END_EFFECTORS:
            raise DemoFileError(path, f"unknown end_effector {ee!r}", traj)
        subprompts = json.loads(g.attrs["subprompts"]) if "subprompts" in g.attrs else None
        ep = {"meta": meta, "objects": objects, "pose": pose.astype(np.float32), "by_step": by_step,
              "subprompts": subprompts,
              "attempts": attempts,
              "control_steps": steps,
              "end_effector": END_EFFECTORS[ee],
              "prompt": {"template": template, "words": dict(words), "text": text, "segments": segments,
                         "assets": assets}}
        self._episodes[e] = ep
        while len(self._episodes) > self.cache_episodes:
            self._episodes.popitem(last=False)
        return ep

    def __getitem__(self, index: int) -> dict:
        e, step = self._split(int(index))
        info = self.files[self._ep_file[e]]
        traj = f"traj_{self._ep_id[e]}"
        k = int(self._ep_k[e])
        try:
            g = self._file(int(self._ep_file[e]))[traj]
            ep = self._episode(e, info.path, traj, g)
            all_frames = dict(zip(IMAGE_KEYS, (0, step - 1, step, min(step + 1, k))))
            frames = [all_frames[key] for key in self.frames]
            wanted = sorted(set(frames) | (set(range(step)) if self.history else set()))
            seg_wanted = sorted(set(wanted) | (set(range(k + 1)) if self.episode else set()))
            rgb, seg = [], []
            for v in self.views:
                rgb.append(read_array(info.path, g[f"keyframes/{v}/rgb"], wanted))
                if self.segmentation:
                    seg.append(read_array(info.path, g[f"keyframes/{v}/segmentation"], seg_wanted))
        except DemoFileError:
            raise
        except (KeyError, OSError, RuntimeError, ValueError, TypeError) as err:
            raise DemoFileError(info.path, f"cannot read ({type(err).__name__}: {err})", traj) from None
        rgb = _chw(np.stack(rgb, axis=1))  # (F, V, 3, H, W)
        seg = _seg(np.stack(seg, axis=1)) if self.segmentation else None  # (F, V, H, W)
        at = {f: wanted.index(f) for f in wanted}
        at_seg = {f: seg_wanted.index(f) for f in seg_wanted}
        sample = {}
        for key, f in zip(self.frames, frames):
            sample[key] = rgb[at[f]]
            if seg is not None:
                sample[SEG_KEYS[IMAGE_KEYS.index(key)]] = seg[at_seg[f]]
        if seg is not None and self.episode:
            sample["episode_seg"] = seg[[at_seg[f] for f in range(k + 1)]]
        if self.history:  # keyframes 0..i-1 and the primitives 1..i-1 between them
            sample["history_rgb"] = rgb[[at[f] for f in range(step)]]
            if seg is not None:
                sample["history_seg"] = seg[[at_seg[f] for f in range(step)]]
            past = [ep["by_step"].get(s) for s in range(1, step)]
            if None in past:
                raise DemoFileError(info.path, f"no executed primitive leads to keyframe {past.index(None) + 1}", traj)
            sample["history_actions"] = torch.from_numpy(ep["pose"][past].reshape(step - 1, ep["pose"].shape[1]).copy())
        if seg is not None and "x_prev" in sample and "x_cur" in sample:
            sample["residual_mask"] = residual_mask(sample["x_prev"], sample["x_cur"], sample["seg_prev"],
                                                    sample["seg_cur"], self.residual_threshold)
        row = ep["by_step"].get(step)
        if row is None:
            raise DemoFileError(info.path, f"no executed primitive leads to keyframe {step}", traj)
        if self.prompt:
            # fresh tensors per sample (the cache keeps the compact arrays as stored)
            assets = {name: {**a, "rgb": _chw(a["rgb"]), "segmentation": _seg(a["segmentation"])}
                      for name, a in ep["prompt"]["assets"].items()}
            prompt = {**ep["prompt"], "assets": assets, "segments": list(ep["prompt"]["segments"])}
            sample.update({"prompt_text": prompt["text"], "prompt_segments": prompt["segments"],
                           "prompt_assets": prompt["assets"], "prompt": prompt})
        sample.update({
            "is_last": torch.tensor(step == k),
            "action": torch.from_numpy(ep["pose"][row].copy()),
            "end_effector": torch.tensor(ep["end_effector"], dtype=torch.int64),
            "step": torch.tensor(step, dtype=torch.int64),
            "horizon": torch.tensor(k, dtype=torch.int64),
            "control_steps": torch.tensor(int(ep["control_steps"][row]), dtype=torch.int64),
            "attempts": torch.tensor(ep["attempts"].get(step, 1), dtype=torch.int64),
            "subprompt": ep["subprompts"][step - 1] if ep["subprompts"] is not None else None,
            "objects": {k: dict(v) for k, v in ep["objects"].items()},
            "task": ep["meta"].get("task", info.task),
            "level": ep["meta"].get("level", info.level),
            "size": ep["meta"].get("size", info.size),
            "seed": int(ep["meta"].get("seed", self._ep_seed[e])),
            "file": info.path,
            "traj": traj,
            "index": int(index),
        })
        return sample


def collate(samples: list[dict]) -> dict:
    """Batch samples: tensors of one shape are stacked, everything else (prompt text, segments
    and images, object tables, names, the `history_*` tensors whose length is the step) is kept
    as a list, one entry per sample."""
    if not samples:
        return {}
    out = {}
    for key in samples[0]:
        values = [s[key] for s in samples]
        if isinstance(values[0], torch.Tensor) and len({tuple(v.shape) for v in values}) == 1:
            out[key] = torch.stack(values)
        else:
            out[key] = values
    return out
