"""Every registered task, swept: a new task module is tested here without new code."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from cotd_maniskill.assets.partitions import LEVELS
from tasks import TASK_MODULES, TASKS, check_task_id
from tasks.oracle import make_task_env, run_oracle

TASK_IDS = sorted(TASKS)


def test_every_task_module_registers_a_task():
    assert len(TASKS) == len(TASK_MODULES) >= 3


def test_unknown_task_lists_valid_ones():
    with pytest.raises(ValueError, match="RearrangeThenRestore-v1"):
        check_task_id("Rearrange-v0")


@pytest.fixture(scope="module", params=TASK_IDS)
def task_env(request):
    env = make_task_env(request.param, camera_size=128)  # a 6 mm line needs ~1 px
    yield request.param, env
    env.close()


def test_docstring_sections(task_env):
    task_id, _ = task_env
    doc = TASKS[task_id].__doc__ or ""
    for section in ("Task Description", "Randomizations", "Success Conditions", "Subgoals"):
        assert section in doc, f"{task_id} docstring lacks {section}"


def test_reset_prompt_and_no_success_without_acting(task_env):
    task_id, env = task_env
    env.reset(seed=3)
    base = env.unwrapped
    prompt = base.prompt
    assert set(prompt.placeholders) == set(prompt.assets) | set(prompt.words)
    for name, asset in prompt.assets.items():
        for view in ("front", "top"):
            rgb = asset.images[view]["rgb"]
            assert rgb.shape == (128, 128, 3) and rgb.std() > 1.0, f"{task_id}: asset {name} {view} is blank"
            seen = set(np.unique(asset.images[view]["segmentation"]).tolist())
            assert seen & set(asset.segmentation_ids), f"{task_id}: asset {name} shows none of its objects"
    json.dumps(prompt.meta())
    json.dumps(base.episode.meta())
    assert base.horizon >= 1
    info = base.get_info()
    assert not bool(info["success"][0]), f"{task_id} counts as solved before anything was done"


def test_oracle_solves_and_keyframes_match_horizon(task_env):
    task_id, env = task_env
    rollout = run_oracle(env, seed=5)
    assert rollout.success, f"{task_id}: {rollout.failure}"
    assert rollout.num_keyframes == rollout.horizon


def test_same_seed_same_episode(task_env):
    task_id, env = task_env
    env.reset(seed=11)
    first = (env.unwrapped.episode.meta(), env.unwrapped.prompt.text, env.unwrapped.get_state())
    env.reset(seed=12)
    other = env.unwrapped.episode.meta()
    env.reset(seed=11)
    again = (env.unwrapped.episode.meta(), env.unwrapped.prompt.text, env.unwrapped.get_state())
    assert first[0] == again[0] and first[1] == again[1]
    assert torch.equal(first[2], again[2])
    assert other != first[0]


def test_state_round_trip_after_one_primitive(task_env):
    task_id, env = task_env
    base = env.unwrapped
    # an episode that needs at least two primitives (some have horizon 1)
    seed = next(s for s in range(7, 40) if env.reset(seed=s) and base.horizon >= 2)
    env.reset(seed=seed)
    env.step(base.oracle_action())
    saved = base.get_state_dict()
    snapshot = base.get_state()
    env.step(base.oracle_action())
    base.set_state_dict(saved)
    assert torch.allclose(base.get_state(), snapshot, atol=1e-5)
    for key, value in saved["task"].items():
        assert torch.equal(base.task_state[key], value), f"{task_id}: task state {key} not restored"


@pytest.mark.parametrize("level", LEVELS)
def test_every_level_resets(level):
    for task_id in TASK_IDS:
        env = make_task_env(task_id, level=level, camera_size=64)
        try:
            env.reset(seed=0)
            assert env.unwrapped.level == level
            assert env.unwrapped.prompt.text
        finally:
            env.close()


def test_bad_level_and_size_are_refused():
    for task_id, cls in TASKS.items():
        with pytest.raises(ValueError, match="L2"):
            make_task_env(task_id, level="L4")
        lo, hi = cls.SIZE_RANGE
        with pytest.raises(ValueError, match=rf"\[{lo}, {hi}\]"):
            make_task_env(task_id, size=hi + 1)
