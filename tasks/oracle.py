"""Run a task's oracle closed-loop through the primitive wrapper and collect its keyframes."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Sequence

import gymnasium as gym
import numpy as np

from cotd_maniskill.primitives import PrimitiveActionWrapper
from cotd_maniskill.tabletop_env import VIEWS
from tasks import check_task_id


def make_task_env(task_id: str, *, level: str = "train", size: int | None = None,
                  camera_size: int = 128, obs_mode: str = "state", **kwargs) -> PrimitiveActionWrapper:
    """A task env in pd_joint_pos behind the primitive wrapper (one step = one primitive)."""
    task_id = check_task_id(task_id)
    env = gym.make(task_id, level=level, size=size, camera_size=camera_size, obs_mode=obs_mode,
                   control_mode="pd_joint_pos", **kwargs)
    return PrimitiveActionWrapper(env)


@dataclass
class OracleRollout:
    seed: int
    success: bool
    horizon: int  # what the env promised
    actions: list[dict] = field(default_factory=list)
    primitive_infos: list[dict] = field(default_factory=list)
    keyframe_steps: list[int] = field(default_factory=list)  # control step after each executed primitive
    keyframes: list[dict] = field(default_factory=list)  # rendered views: initial scene, then one per keyframe
    subprompts: list[str] = field(default_factory=list)  # the task's sub-prompt before each keyframe's primitive
    prompt: object = None  # the episode's MultimodalPrompt, rendered right after reset (with `render`)
    failure: str | None = None
    seconds: float = 0.0

    @property
    def num_keyframes(self) -> int:
        return len(self.keyframe_steps)


def run_oracle(env: PrimitiveActionWrapper, seed: int, render: bool = False,
               views: Sequence[str] = VIEWS) -> OracleRollout:
    """Reset with `seed`, then act with the task's oracle until success, failure, or budget.

    A keyframe is the scene after each executed primitive; with `render`, the prompt's images
    and `views` of the initial scene and of every keyframe are rendered (nothing in between)."""
    t0 = time.perf_counter()
    env.reset(seed=seed)
    base = env.unwrapped
    rollout = OracleRollout(seed=seed, success=False, horizon=base.horizon)
    if render:
        rollout.prompt = base.prompt
        rollout.keyframes.append(base.render_views(views))
    control_steps = 0
    info = base.get_info()
    while True:
        action = base.oracle_action()
        if action is None:
            rollout.failure = None if bool(info["success"][0]) else "oracle stopped before success"
            break
        subprompt = base.subprompt()
        _, _, terminated, truncated, info = env.step(action)
        prim = info["primitive"]
        control_steps += prim["control_steps"]
        rollout.actions.append({k: np.asarray(v).tolist() for k, v in action.items()})
        rollout.primitive_infos.append(prim)
        if prim["executed"]:
            rollout.keyframe_steps.append(control_steps)
            rollout.subprompts.append(subprompt or "")
            if render:
                rollout.keyframes.append(base.render_views(views))
        if bool(info["success"][0]):
            break
        if "fail" in info and bool(info["fail"][0]):
            rollout.failure = "task failed: " + _fail_reason(info)
            break
        if bool(np.asarray(truncated).reshape(-1)[0]):
            rollout.failure = f"primitive budget {env.primitive_budget} spent"
            break
    rollout.success = bool(info["success"][0])
    if not rollout.success and rollout.failure is None:
        rollout.failure = "not solved"
    failed = [p for p in rollout.primitive_infos if not p["executed"]]
    if failed and not rollout.success:
        rollout.failure += f" (primitive failures: {[p['failure'] + ': ' + p['detail'] for p in failed]})"
    rollout.seconds = time.perf_counter() - t0
    return rollout


def _fail_reason(info: dict) -> str:
    flags = [k for k, v in info.items() if k.startswith("fail_") and bool(np.asarray(v).reshape(-1)[0])]
    return ", ".join(flags) or "fail"
