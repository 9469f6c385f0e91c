"""Shared fixtures for the tabletop-world tests.

Building an env costs about a second once shaders are compiled (the first render in a process
costs a few seconds more), so each test module builds the envs it needs once, through
`make_tabletop`, and closes them when the module is done. Tests reset the envs with their own
seeds and so do not depend on one another's order.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import gymnasium as gym
import pytest
import torch
from filelock import FileLock

import cotd_maniskill.tabletop_env  # noqa: F401  (registers CotdTabletop-v1)
from cotd_maniskill.primitives import PrimitiveActionWrapper


def tabletop(primitives: bool = False, **kwargs):
    """`CotdTabletop-v1`, state-only, joint-position control, 64 px cameras unless overridden;
    wrapped in `PrimitiveActionWrapper` if `primitives`."""
    kwargs = {"obs_mode": "state", "control_mode": "pd_joint_pos", "camera_size": 64, **kwargs}
    env = gym.make("CotdTabletop-v1", **kwargs)
    return PrimitiveActionWrapper(env) if primitives else env


@pytest.fixture(scope="module")
def make_tabletop():
    """A factory of tabletop envs (see `tabletop`), all closed at the end of the module."""
    envs = []

    def make(**kwargs):
        env = tabletop(**kwargs)
        envs.append(env)
        return env

    yield make
    for env in envs:
        env.close()


@pytest.fixture(scope="session")
def made_once(tmp_path_factory, worker_id):
    """`made_once(name, make)`: the directory `make(path)` fills, made once per test run and
    shared by its xdist worker processes (the first to ask makes it, the others wait for it)."""
    root = tmp_path_factory.getbasetemp()
    shared = root if worker_id == "master" else root.parent

    def get(name: str, make) -> Path:
        path = shared / name
        with FileLock(str(path) + ".lock"):
            if not (path / ".made").exists():
                shutil.rmtree(path, ignore_errors=True)
                make(path)
                (path / ".made").touch()
        return path

    return get


@pytest.fixture(scope="session")
def sweep_demos(made_once):
    """Three SweepWithoutExceeding train-level demonstrations at 32 px, made once per test run
    (the tiny demo set of the training and baseline tests)."""
    from cotd_maniskill import gen_demos

    return made_once("sweep-demos", lambda out: gen_demos.main(
        ["--task", "constraints", "--num-episodes", "3", "--obs-res", "32", "--out", str(out)]))


@pytest.fixture(scope="session")
def tiny_sweep_run(made_once, sweep_demos):
    """A cpu-tiny run (every stage, 2 steps of batch 2, training seed 0) on `sweep_demos`, made
    once per test run (RUN/seed0: its label is "seed0"). Tests read it; one that changes a run
    changes a copy."""
    from agents import train

    def make(out):
        train.main(["--data", str(sweep_demos), "--out", str(out / "seed0"), "--preset", "cpu-tiny", "--stage", "all",
                    "--steps", "2", "--batch-size", "2", "--seed", "0", "--threads", "1", "--no-progress"])

    return made_once("tiny-sweep-run", make) / "seed0"


@pytest.fixture(scope="session")
def reasoning_demos(made_once):
    """Four PickInOrderThenRestore train-level demonstrations at 32 px, made once per test run
    (the grounding, draft and evaluation-runner tests)."""
    from cotd_maniskill import gen_demos

    return made_once("reasoning-demos", lambda out: gen_demos.main(
        ["--task", "reasoning", "--num-episodes", "4", "--obs-res", "32", "--out", str(out)]))


@pytest.fixture(scope="module")
def one_torch_thread():
    """Tiny models run several times faster on one thread than on two contended cores (on a
    loaded 2-core machine two threads were 5x slower)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def fit_steps(policy, batch, stage: str, steps: int, ema: bool = False) -> tuple[list[float], dict]:
    """`steps` optimiser steps of `policy`'s `stage` on one fixed batch (the same noise each
    step), as training sets it up: only the stage's module trainable, its preset's optimiser;
    with `ema`, the planner's EMA updated after each. Returns the losses and the last step's info."""
    from agents.methods import STAGE_PART
    from agents.planner import make_optimizer

    module = policy.set_stage(stage)
    optimizer = make_optimizer(module, policy.cfg.get(f"{STAGE_PART[stage]}.optim"))
    policy.train()
    history, info = [], {}
    for _ in range(steps):
        torch.manual_seed(0)
        loss, info = policy(batch, stage)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if ema:
            policy.update_ema()
        history.append(loss.item())
    return history, info


@pytest.fixture(scope="session")
def fit():
    """`fit_steps`: a few training steps of a policy's stage on one batch."""
    return fit_steps


@pytest.fixture(scope="module")
def make_task():
    """A factory of task envs (`tasks.oracle.make_task_env(task, **kwargs)`), all closed at the
    end of the module."""
    from tasks.oracle import make_task_env

    envs = []

    def make(task: str, **kwargs):
        env = make_task_env(task, **kwargs)
        envs.append(env)
        return env

    yield make
    for env in envs:
        env.close()
