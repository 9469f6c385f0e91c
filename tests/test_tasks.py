"""The contract every registered task keeps, swept over `tasks.TASKS`: a new task module is
tested here without new code. Task-specific rules are tested in tests/test_tasks_<task>.py.

One env per task (train, default size) and one per task x other level are built for the module
and reused across seeds with `reset(seed=...)`. The oracle runs at train and L3 (a novel demand);
L1 and L2 change only what the sampler draws from (`python -m tasks.check_oracles` measures every
level).
"""

from __future__ import annotations

import json
import weakref

import numpy as np
import pytest
import torch

from cotd_maniskill.assets.partitions import LEVELS
from tasks import TASK_MODULES, TASKS, check_task_id
from tasks.oracle import make_task_env, run_oracle

from helpers import first_seed_where

TASK_IDS = sorted(TASKS)
#: The contract's larger size: min(this, the largest that fits) (the largest sizes take minutes;
#: `python -m tasks.check_oracles` measures them).
LARGER_SIZE_CAP = 4


def solved(rollout) -> bool:
    return rollout.success and rollout.num_keyframes == rollout.horizon


# --------------------------------------------------------------------------------------------- #
# registry and class
# --------------------------------------------------------------------------------------------- #
def test_every_task_module_registers_a_task():
    assert len(TASKS) == len(TASK_MODULES) >= 3


def test_unknown_task_lists_valid_ones():
    with pytest.raises(ValueError, match="RearrangeThenRestore-v1"):
        check_task_id("Rearrange-v0")


@pytest.mark.parametrize("task_id", TASK_IDS)
def test_docstring_sections(task_id):
    doc = TASKS[task_id].__doc__ or ""
    for section in ("**Task Description:**", "**Randomizations:**", "**Success Conditions:**", "**Subgoals:**"):
        assert section in doc, f"{task_id} docstring lacks {section}"


@pytest.mark.parametrize("task_id", TASK_IDS)
def test_bad_level_and_size_are_refused(task_id):
    cls = TASKS[task_id]
    with pytest.raises(ValueError, match="valid levels: train, L1, L2, L3"):
        make_task_env(task_id, level="L9")
    lo, hi = cls.SIZE_RANGE
    for bad in (lo - 1, hi + 1):
        with pytest.raises(ValueError, match=rf"valid range is \[{lo}, {hi}\]"):
            make_task_env(task_id, size=bad)
    fits = cls.max_size_that_fits()
    assert lo <= fits <= hi
    if fits < hi:  # a size in range that does not fit is refused with an answer of its own
        with pytest.raises(ValueError, match=f"maximum that fits is {fits}"):
            make_task_env(task_id, size=fits + 1)
    with pytest.raises(ValueError, match="must be an integer"):
        make_task_env(task_id, size=2.5)


# --------------------------------------------------------------------------------------------- #
# one env per task: train, default size
# --------------------------------------------------------------------------------------------- #
@pytest.fixture(scope="module", params=TASK_IDS)
def task_env(request):
    env = make_task_env(request.param, camera_size=128)  # a 6 mm line needs ~1 px
    yield request.param, env
    env.close()


def test_reset_prompt_and_not_solved_without_acting(task_env):
    task_id, env = task_env
    base = env.unwrapped
    for seed in range(3):
        env.reset(seed=seed)
        info = {k: bool(v[0]) for k, v in base.get_info().items() if k == "success" or k.startswith("fail")}
        assert not any(info.values()), f"{task_id} seed {seed}: {info} before anything was done"
        assert 1 <= base.horizon <= base.max_primitives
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


def test_oracle_solves_and_is_deterministic(task_env):
    task_id, env = task_env
    seed = first_seed_where(env, lambda b: b.horizon >= 2, start=5)
    rollout = run_oracle(env, seed)
    assert solved(rollout), f"{task_id} seed {seed}: {rollout.failure}"
    env.reset(seed=seed + 1)  # another episode in between
    again = run_oracle(env, seed)
    assert again.actions == rollout.actions and again.keyframe_steps == rollout.keyframe_steps
    # a sub-prompt per keyframe, naming an object of the scene; none once the task is done
    base = env.unwrapped
    names = [base.describe(n) for n in base.object_info] + list(getattr(base, "PART_NAMES", ()))
    assert len(rollout.subprompts) == rollout.num_keyframes and again.subprompts == rollout.subprompts
    assert all(any(n in text for n in names) for text in rollout.subprompts), rollout.subprompts
    assert base.subprompt() is None


def test_state_round_trip_after_one_primitive(task_env):
    task_id, env = task_env
    base = env.unwrapped
    seed = first_seed_where(env, lambda b: b.horizon >= 2, start=7)
    env.step(base.oracle_action())
    saved = base.get_state_dict()
    snapshot = base.get_state()

    def check_restored(where: str):
        assert torch.allclose(base.get_state(), snapshot, atol=1e-5), f"{task_id}: scene not restored {where}"
        for key, value in saved["task"].items():
            assert torch.equal(base.task_state[key], value), f"{task_id}: task state {key} not restored {where}"

    env.step(base.oracle_action())
    base.set_state_dict(saved)
    check_restored("in the same episode")
    env.reset(seed=seed)
    base.set_state_dict(saved)
    check_restored("into a freshly reset env")
    # the oracle carries on from the restored state
    info = base.get_info()
    for _ in range(base.max_primitives):
        action = base.oracle_action()
        if action is None:
            break
        _, _, _, _, info = env.step(action)
        if bool(info["success"][0]):
            break
    assert bool(info["success"][0]), f"{task_id}: the oracle did not finish from a restored state"


def test_a_reset_frees_the_previous_scene(task_env):
    """Nothing outside the scene keeps it alive once a primitive has run: the actors a task
    keeps are in its `SCENE_ATTRIBUTES` (its oracle's, in the oracle's)."""
    task_id, env = task_env
    base = env.unwrapped
    env.reset(seed=3)
    env.step(base.oracle_action())
    old = weakref.ref(base.scene)
    env.reset(seed=4)
    assert old() is None, (f"{task_id}: the previous scene outlived the reset; name the attributes that "
                           f"hold its actors in the task's (or its oracle's) SCENE_ATTRIBUTES")


# --------------------------------------------------------------------------------------------- #
# the other levels, and a larger size
# --------------------------------------------------------------------------------------------- #
@pytest.fixture(scope="module", params=[(t, lv) for t in TASK_IDS for lv in LEVELS if lv != "train"],
                ids=lambda p: f"{p[0]}-{p[1]}")
def level_env(request):
    task_id, level = request.param
    env = make_task_env(task_id, level=level, camera_size=32)
    yield task_id, level, env
    env.close()


def test_every_level_resets_and_the_oracle_solves_l3(level_env):
    task_id, level, env = level_env
    base = env.unwrapped
    horizons = {}
    for seed in range(4):
        env.reset(seed=seed)
        assert base.level == level and base.prompt.text
        assert not bool(base.get_info()["success"][0])
        horizons[seed] = base.horizon
    if level == "L3":
        # the shortest of those with two steps or more (the train env runs longer ones)
        seed = min(horizons, key=lambda s: (horizons[s] < 2, horizons[s]))
        rollout = run_oracle(env, seed)
        assert solved(rollout), f"{task_id} {level} seed {seed}: {rollout.failure}"
        assert len(rollout.subprompts) == rollout.num_keyframes and all(rollout.subprompts)


@pytest.mark.parametrize("task_id", TASK_IDS)
def test_oracle_solves_a_larger_size(task_id):
    size = min(TASKS[task_id].max_size_that_fits(), LARGER_SIZE_CAP)
    env = make_task_env(task_id, size=size, camera_size=32)
    try:
        rollout = run_oracle(env, 3)
        # (a retried primitive may add a keyframe: the budget allows for two)
        assert rollout.success, f"{task_id} size {size}: {rollout.failure}"
        assert rollout.horizon <= rollout.num_keyframes <= env.unwrapped.max_primitives
    finally:
        env.close()
