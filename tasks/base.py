"""What every long-horizon task pack shares: level and size handling, a per-episode
configuration sampled from the seed, a lazily rendered multimodal prompt, task-phase state
that survives `get_state_dict` / `set_state_dict`, the oracle interface, and the primitive
budget.

A task subclasses `LongHorizonTask` and implements:

- `_sample_episode(rng) -> Episode`: every random choice of the episode (objects, poses,
  prompt), from the numpy RNG it is given and nothing else;
- `_initialize_task()`: put the scene in its start state from `self.episode` and reset the
  task-phase tensors in `self.task_state`;
- `evaluate()`: `success`, `fail` and task-specific flags; it may advance `self.task_state`
  (called after every control step);
- `oracle_action()`: the next primitive action from privileged state, or None when done;
- `subprompt()`: the text of the step the task asks for next, from privileged state (SuSIE +
  sub-prompts' step-wise instruction; demonstrations store one per keyframe);
- class attributes `TASK_ID`, `ROBOT`, `SIZE_NAME`, `SIZE_RANGE`, `PROMPT_TEMPLATE`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
import torch

from cotd_maniskill.assets.partitions import LEVELS, Partition, check_level, load_partition
from cotd_maniskill.prompt import MultimodalPrompt, PromptAsset, render_asset
from cotd_maniskill.tabletop_env import ObjectSpec, TabletopEnv

# Episode configurations of different levels come from different random streams, so an
# evaluation level never replays a training placement even for the same seed.
LEVEL_SALT = {level: i + 1 for i, level in enumerate(LEVELS)}

#: VIMA-Bench's tolerances for "an object is at a pose": position (metres) and yaw (modulo the
#: shape's symmetry). Each task's docstring says how it measures them.
POSITION_TOLERANCE = 0.03
YAW_TOLERANCE = np.deg2rad(15.0)


@dataclass
class AssetSpec:
    """An image placeholder: which scene objects to show, and where (x, y, yaw). An "object"
    asset shows one object (VIMA: alone at the workspace centre), a "scene" several."""

    kind: str  # "object" | "scene"
    placements: dict[str, tuple[float, float, float]]


@dataclass
class Episode:
    """All random choices of one episode."""

    objects: list[ObjectSpec]  # every object to build, with unique names
    roles: dict[str, str]  # object name -> role ("target", "distractor", "container", ...)
    poses: dict[str, tuple[float, ...]]  # start (x, y, yaw[, z]) of every object; no z: on the table
    template: str
    words: dict[str, str] = field(default_factory=dict)
    assets: dict[str, AssetSpec] = field(default_factory=dict)
    horizon: int = 0  # number of oracle keyframes
    extra: dict = field(default_factory=dict)  # task-specific (goals, order, demand, ...)

    def meta(self) -> dict:
        return {
            "objects": [vars(o) for o in self.objects],
            "roles": dict(self.roles),
            "poses": {k: list(map(float, v)) for k, v in self.poses.items()},
            "template": self.template,
            "words": dict(self.words),
            "assets": {k: {"kind": a.kind, "placements": {n: list(map(float, p)) for n, p in a.placements.items()}}
                       for k, a in self.assets.items()},
            "horizon": self.horizon,
            "extra": _jsonable(self.extra),
        }


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    return x


class LongHorizonTask(TabletopEnv):
    """Base class of the task packs (not registered itself)."""

    TASK_ID: ClassVar[str] = ""
    ROBOT: ClassVar[str] = "panda"
    SIZE_NAME: ClassVar[str] = "size"
    SIZE_RANGE: ClassVar[tuple[int, int]] = (1, 1)  # supported sizes, inclusive
    # Control steps allowed per primitive budget unit (a primitive takes ~150-250 steps).
    CONTROL_STEPS_PER_PRIMITIVE: ClassVar[int] = 600

    def __init__(self, *args, level: str = "train", size: int | None = None,
                 robot_uids: str | None = None, reconfiguration_freq: int = 1, **kwargs):
        self.level = check_level(level)
        self.partition: Partition = load_partition(self.level)
        self.size = self.check_size(size)
        robot = self.ROBOT if robot_uids is None else robot_uids
        if robot != self.ROBOT:
            raise ValueError(f"{self.TASK_ID} is played with robot_uids={self.ROBOT!r}, got {robot!r}")
        self.episode: Episode | None = None
        self.task_state: dict[str, torch.Tensor] = {}
        self._prompt: MultimodalPrompt | None = None
        kwargs.setdefault("objects", ())
        super().__init__(*args, robot_uids=robot, reconfiguration_freq=reconfiguration_freq, **kwargs)

    def _clear(self):
        # an oracle's caches of the scene (its `SCENE_ATTRIBUTES`) go with it, see TabletopEnv._clear
        oracle = getattr(self, "oracle", None)
        for name in getattr(oracle, "SCENE_ATTRIBUTES", ()):
            setattr(oracle, name, None)
        super()._clear()

    # ------------------------------------------------------------------ size
    @classmethod
    def max_size_that_fits(cls) -> int:
        """The largest size whose layout fits the workspace (subclasses compute it)."""
        return cls.SIZE_RANGE[1]

    @classmethod
    def check_size(cls, size: int | None) -> int | None:
        """None keeps VIMA-Bench's default (which may be sampled per episode)."""
        if size is None:
            return None
        lo, hi = cls.SIZE_RANGE
        if isinstance(size, bool) or not isinstance(size, (int, np.integer)):
            raise ValueError(f"{cls.TASK_ID}: {cls.SIZE_NAME} must be an integer in [{lo}, {hi}], got {size!r}")
        if not lo <= size <= hi:
            raise ValueError(f"{cls.TASK_ID}: {cls.SIZE_NAME}={size} is out of range; valid range is [{lo}, {hi}]")
        fits = cls.max_size_that_fits()
        if size > fits:
            raise ValueError(
                f"{cls.TASK_ID}: {cls.SIZE_NAME}={size} does not fit the workspace; the maximum that fits is {fits}"
            )
        return int(size)

    # ------------------------------------------------------------------ episode
    def _config_rng(self) -> np.random.RandomState:
        seed = int(self._episode_seed[0]) if self._episode_seed is not None else 0
        state = np.random.SeedSequence([LEVEL_SALT[self.level], seed]).generate_state(1)[0]
        return np.random.RandomState(int(state))

    def _sample_episode(self, rng: np.random.RandomState) -> Episode:
        raise NotImplementedError  # abstract: every task implements it

    def _object_specs_for_scene(self) -> list[ObjectSpec]:
        # Reconfiguration runs at every reset (reconfiguration_freq=1) with the episode seed
        # already set, so the objects of the scene follow the seed.
        self.episode = self._sample_episode(self._config_rng())
        self._prompt = None
        return list(self.episode.objects)

    def _initialize_objects(self, env_idx: torch.Tensor, options: dict):
        if self.episode is None:
            raise RuntimeError("no episode sampled: reset the env")
        self._prompt = None
        for actor in self.scene_objects:
            x, y, yaw, *z = self.episode.poses[actor.name]
            self.set_object_pose(actor, (x, y), yaw, *z)
        self.task_state = {}
        self._initialize_task()

    def _initialize_task(self):
        """Reset task-phase tensors (and anything not covered by `episode.poses`)."""

    def actor(self, name: str):
        for a in self.scene_objects:
            if a.name == name:
                return a
        raise KeyError(f"no object {name!r}; the scene has {sorted(self.object_info)}")

    def objects_with_role(self, role: str) -> list[str]:
        return [n for n, r in self.episode.roles.items() if r == role]

    def object_table(self) -> dict[int, dict]:
        """{segmentation id: {name, shape, texture, category, role}} of every object in the scene
        (what demonstrations store as `objects` and what a policy is told about an observation)."""
        return {int(i): {**vars(o), "role": self.episode.roles.get(o.name, "")}
                for i, o in self.segmentation_map.items()}

    def xy(self, name: str) -> np.ndarray:
        return self.actor(name).pose.p[0, :2].cpu().numpy().astype(np.float64)

    def yaw(self, name: str) -> float:
        m = self.actor(name).pose.to_transformation_matrix()[0].cpu().numpy()
        return float(np.arctan2(m[1, 0], m[0, 0]))

    # ------------------------------------------------------------------ prompt
    @property
    def prompt(self) -> MultimodalPrompt:
        """The episode's multimodal prompt; its images are rendered on first use."""
        if self._prompt is None:
            assets: dict[str, PromptAsset] = {}
            for key, spec in self.episode.assets.items():
                assets[key] = render_asset(self, spec.kind, spec.placements)
            self._prompt = MultimodalPrompt(self.episode.template, assets=assets, words=dict(self.episode.words))
        return self._prompt

    # ------------------------------------------------------------------ horizon and budget
    @property
    def horizon(self) -> int:
        """Number of oracle keyframes (primitives) this episode needs."""
        return self.episode.horizon

    @property
    def max_primitives(self) -> int:
        """The primitive budget: VIMA-Bench's 8 while the horizon allows, else horizon + 2."""
        return max(8, self.horizon + 2)

    # ------------------------------------------------------------------ state
    def get_state_dict(self):
        state = super().get_state_dict()
        state["task"] = {k: v.clone() for k, v in self.task_state.items()}
        return state

    def set_state_dict(self, state: dict, env_idx: torch.Tensor = None):
        state = dict(state)
        task = state.pop("task", None)
        super().set_state_dict(state, env_idx)
        if task is not None:
            for k, v in task.items():
                self.task_state[k] = torch.as_tensor(v, device=self.device).clone().reshape(self.task_state[k].shape) \
                    if k in self.task_state else torch.as_tensor(v, device=self.device).clone()

    # ------------------------------------------------------------------ oracle
    def oracle_action(self) -> dict | None:
        raise NotImplementedError  # abstract: every task implements it

    # ------------------------------------------------------------------ sub-prompts
    def subprompt(self) -> str | None:
        """A short text of the step the task asks for next from the current state ("put the red
        heart into the green bowl"), None when nothing is left to do. Privileged (it reads the
        task's state): the step-wise sub-prompts SuSIE + sub-prompts is given, stored by the demos
        for every keyframe (the text before that keyframe's primitive)."""
        raise NotImplementedError  # abstract: every task implements it

    def describe(self, name: str) -> str:
        """An object in words: "the red heart" (texture, then shape, underscores as spaces)."""
        info = self.object_info[name]
        return f"the {info.texture} {info.shape}".replace("_", " ")

    def place_words(self, xy) -> str:
        """Where a table point lies in the workspace, in words of a 3 x 3 grid seen from the robot:
        "far left", "middle centre", "near right" (x away from the robot, +y to its left)."""
        ws = self.workspace
        u = (float(xy[0]) - ws.x_min) / (ws.x_max - ws.x_min)
        v = (float(xy[1]) - ws.y_min) / (ws.y_max - ws.y_min)
        row = ("near", "middle", "far")[min(max(int(u * 3), 0), 2)]
        col = ("right", "centre", "left")[min(max(int(v * 3), 0), 2)]
        return f"{row} {col}"

    def _get_obs_extra(self, info: dict):
        return {}


def as_bool(flag) -> torch.Tensor:
    return torch.as_tensor(flag, dtype=torch.bool).reshape(1)

