"""DeskInstructionChain-v1: the subtask library and chain sampler (symbolic, fast), every
subtask's success check against scenes where it was and was not achieved, fixed chains, the
parts' state round trip, and ManiSkill's replay of a chain episode (and its conversion to
`pd_ee_delta_pose`). The contract every task
keeps (oracle solves, determinism, levels) is swept in tests/test_tasks.py."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from cotd_maniskill import gen_demos
from cotd_maniskill.assets.shapes import ALL_SHAPES
from tasks.desk_instruction_chain.env import OPEN_AT
from tasks.desk_instruction_chain.oracle import DRAWER_SLOTS, SHELF_SLOTS, SHELF_X, quarter
from tasks.desk_instruction_chain.scene import (
    BLOCKS,
    BOWL,
    DOOR_TRAVEL,
    DRAWER_TRAVEL,
    SHELF,
    SWITCH_TRAVEL,
    TRAY_FLOOR_Z,
)
from tasks.desk_instruction_chain.subtasks import (
    CATEGORIES,
    KINDS,
    DeskState,
    Subtask,
    apply,
    held_out_pair,
    instances,
    sample_chain,
    sample_start,
)
from tasks.oracle import make_task_env, run_oracle

TASK = "DeskInstructionChain-v1"
REPO = Path(__file__).resolve().parents[1]
REST = ALL_SHAPES["block"].rest_z()


def start_state(**flags) -> DeskState:
    base = dict(drawer_open=False, door_left=False, led_on=False, light_on=False)
    base.update(flags)
    return DeskState(**base, where=tuple((b, "table") for b in BLOCKS))


# --------------------------------------------------------------------------------------------- #
# the library and the sampler (no simulator)
# --------------------------------------------------------------------------------------------- #
def test_the_library_has_twenty_kinds_in_categories_with_instructions():
    assert len(KINDS) >= 20 and len(CATEGORIES) >= 10
    for kind in KINDS.values():
        fields = {f for f in ("{block}", "{other}") if f in kind.instruction}
        assert len(fields) == kind.arity, kind.name


def test_chains_are_possible_step_by_step_from_different_categories_and_reproducible():
    for seed in range(40):
        rng = np.random.RandomState(seed)
        flags = {k: bool(v) for k, v in zip(("drawer_open", "door_left", "led_on", "light_on"), rng.randint(2, size=4))}
        start = start_state(**flags)
        chain = sample_chain(np.random.RandomState(seed), start, 5, "train")
        assert chain == sample_chain(np.random.RandomState(seed), start, 5, "train")
        assert len({KINDS[t.kind].category for t in chain}) == 5
        state = start
        for t in chain:
            assert t in instances(state), f"{t} is not possible in {state}"
            state = apply(state, t)
        assert not any(held_out_pair(a.kind, b.kind) for a, b in zip(chain, chain[1:]))
        l3 = sample_chain(np.random.RandomState(seed), start, 5, "L3")
        assert any(held_out_pair(a.kind, b.kind) for a, b in zip(l3, l3[1:]))


def test_start_states_put_blocks_everywhere_and_every_kind_occurs_in_sampled_chains():
    seen, kinds = set(), set()
    for seed in range(400):
        rng = np.random.RandomState(seed)
        s = sample_start(rng, BLOCKS)
        places = [p for _, p in s.where]
        assert places.count("drawer") <= 1 and places.count("bowl") <= 1, s
        stacks = [p for p in places if p.startswith("on:")]
        assert len(stacks) == len(set(stacks)), s  # one block on a block
        for p in stacks:  # a stack stands on a block on the table, two high at most
            assert s.place(p[3:]) == "table", s
        assert s.origin == s.where
        seen.update(p if not p.startswith("on:") else "on" for p in places)
        kinds.update(t.kind for t in sample_chain(rng, s, 5, "train"))
    assert seen == {"table", "drawer", "shelf", "bowl", "on"}
    assert kinds == set(KINDS), f"never sampled: {sorted(set(KINDS) - kinds)}"


def test_only_a_block_that_started_on_the_table_is_put_back():
    s = sample_start(np.random.RandomState(0), BLOCKS)
    s = DeskState(**{**vars(s), "where": (("block_a", "bowl"), ("block_b", "table"), ("block_c", "table")),
                     "origin": (("block_a", "bowl"), ("block_b", "table"), ("block_c", "table"))})
    s = apply(s, Subtask("take_out_of_bowl", "block_a"))
    s = apply(s, Subtask("push_left", "block_b"))
    assert "block_a" in s.moved and Subtask("put_back", "block_a") not in instances(s)
    assert Subtask("put_back", "block_b") in instances(s)


def test_effects_and_preconditions_follow_the_desk():
    s = start_state()
    assert Subtask("put_in_drawer", "block_a") not in instances(s)  # the drawer is closed
    s = apply(s, Subtask("open_drawer"))
    s = apply(s, Subtask("put_in_drawer", "block_a"))
    assert s.place("block_a") == "drawer" and "block_a" in s.moved
    s = apply(s, Subtask("stack_block", "block_b", "block_c"))
    assert Subtask("stack_block", "block_c", "block_b") not in instances(s)  # block_c is covered
    assert Subtask("unstack_block", "block_b") in instances(s)
    with pytest.raises(ValueError, match="is not possible"):
        apply(s, Subtask("open_drawer"))


def test_bad_chains_and_names_are_refused_with_the_valid_ones():
    with pytest.raises(ValueError, match=r"chain length 12 is out of range: \[1, 11\]"):
        sample_chain(np.random.RandomState(0), start_state(), 12, "train")
    with pytest.raises(ValueError, match="at least 2"):
        sample_chain(np.random.RandomState(0), start_state(), 1, "L3")
    with pytest.raises(ValueError, match=r"unknown subtask 'open_box'; valid subtasks: \['close_drawer'"):
        Subtask.parse("open_box", BLOCKS)
    with pytest.raises(ValueError, match=r"unknown blocks \['block_z'\]; valid blocks"):
        Subtask.parse("put_on_shelf(block_z)", BLOCKS)
    with pytest.raises(ValueError, match="names 2 block"):
        Subtask.parse("stack_block(block_a)", BLOCKS)
    assert str(Subtask.parse("stack_block(block_a, block_b)", BLOCKS)) == "stack_block(block_a,block_b)"


# --------------------------------------------------------------------------------------------- #
# the scene: success checks, fixed chains, state round trip
# --------------------------------------------------------------------------------------------- #
@pytest.fixture(scope="module")
def env():
    env = make_task_env(TASK, camera_size=32)
    yield env
    env.close()


def achieve(base, t: Subtask):
    """Put the scene where `t` is done, without the robot (what its oracle would leave)."""
    desk = base.desk
    target = {"open_drawer": ("drawer", DRAWER_TRAVEL), "close_drawer": ("drawer", 0.0),
              "move_door_left": ("door", DOOR_TRAVEL), "move_door_right": ("door", 0.0),
              "turn_on_light": ("switch", SWITCH_TRAVEL), "turn_off_light": ("switch", 0.0)}
    if t.kind in target:
        joint, q = target[t.kind]
        inside = [b for b in BLOCKS if base.place_of(b) == "drawer"] if joint == "drawer" else []
        shift = np.array([desk.qpos()["drawer"] - q, 0.0]) if inside else None
        desk.set_qpos({joint: q})
        for b in inside:  # what is in the drawer moves with it
            z = float(base.actor(b).pose.p[0, 2])
            base.set_object_pose(base.actor(b), base.xy(b) + shift, base.yaw(b), z)
        return
    if t.kind in ("turn_on_led", "turn_off_led"):
        base.task_state["led_on"][:] = t.kind == "turn_on_led"
        return
    b = base.actor(t.block)
    xy, yaw = base.xy(t.block), base.yaw(t.block)
    if t.kind == "put_in_drawer":  # squared to the tray, as the oracle puts it
        base.set_object_pose(b, base.tray_centre() + np.array([0.0, DRAWER_SLOTS[0]]), yaw - quarter(yaw),
                             TRAY_FLOOR_Z + REST)
    elif t.kind == "put_on_shelf":
        base.set_object_pose(b, (SHELF_X, SHELF_SLOTS[0]), yaw, SHELF["z"][1] + REST)
    elif t.kind == "put_in_bowl":
        base.set_object_pose(b, base.xy(BOWL), yaw, ALL_SHAPES["block"].place_z(container=ALL_SHAPES["bowl"]))
    elif t.kind == "stack_block":
        base.set_object_pose(b, base.xy(t.other), base.yaw(t.other), 3 * REST)
    elif t.kind in ("rotate_left", "rotate_right"):
        base.set_object_pose(b, xy, yaw + (0.5 if t.kind == "rotate_left" else -0.5))
    elif t.kind in ("push_left", "push_right"):
        base.set_object_pose(b, xy + np.array([0.0, 0.09 if t.kind == "push_left" else -0.09]), yaw)
    elif t.kind == "put_back":
        i = BLOCKS.index(t.block)
        base.set_object_pose(b, base.blocks_xyz("start")[i, :2], yaw)
    else:  # out of somewhere, onto the table
        base.set_object_pose(b, (-0.25, -0.2 if xy[1] > 0 else 0.2), yaw)


#: Subtasks that need another one first, and what each test names. The "take ... out" kinds and
#: unstack start from a sampled start state with the block already there.
SETUP = {"put_back": "push_left(block_a)"}
SUBTASKS = {"stack_block": "stack_block(block_a,block_b)"}


def start_subtask(env, kind: str, seed: int = 0):
    """An env whose current subtask is one of `kind` (after its set-up subtask, achieved
    without the robot)."""
    text = SUBTASKS.get(kind, kind if KINDS[kind].arity == 0 else f"{kind}(block_a)")
    setup = SETUP.get(kind)
    env.reset(seed=seed, options={"chain": [setup, text] if setup else [text]})
    base = env.unwrapped
    if setup:
        achieve(base, base.current_subtask)
        base.evaluate()
    t = base.current_subtask
    assert str(t) == text, f"{kind}: the set-up {setup} was not counted done"
    return base, t


@pytest.mark.parametrize("kind", sorted(KINDS))
def test_each_subtask_is_done_only_when_achieved_and_nothing_else_changed(env, kind):
    base, t = start_subtask(env, kind)
    text = str(t)
    assert base.instruction == base.instruction_text(t) and base.prompt.text
    assert not bool(base.evaluate_quietly()["fail"][0]), f"{text}: impossible from its own start state"
    done, why = base.subtask_done(t)
    assert not done and why, f"{text} counted done before anything happened"
    achieve(base, t)
    done, why = base.subtask_done(t)
    assert done, f"{text} not counted done once achieved: {why}"
    # something it must not change: a block it does not name, or a part it does not move
    bystander = next(b for b in BLOCKS if b not in (t.block, t.other))
    xy = base.xy(bystander)
    base.set_object_pose(base.actor(bystander), xy + np.array([0.06, 0.0]), base.yaw(bystander))
    done, why = base.subtask_done(t)
    assert not done and bystander in why, f"{text}: {bystander} moved, yet done ({why})"
    base.set_object_pose(base.actor(bystander), xy, base.yaw(bystander))
    other_part = "door" if KINDS[kind].category != "door" else "drawer"
    q = base.desk.qpos()[other_part]
    base.desk.set_qpos({other_part: 0.05})  # half way: neither state
    done, why = base.subtask_done(t)
    assert not done and other_part in why, f"{text}: the {other_part} moved, yet done ({why})"
    base.desk.set_qpos({other_part: q})


def test_the_scene_starts_where_the_start_state_puts_the_blocks(env):
    base = env.unwrapped
    off_table = set()
    for seed in range(12):
        env.reset(seed=seed, options={"chain": None})
        places = base.episode.extra["places"]
        assert dict(base.desk_state().where) == places, f"seed {seed}"
        base.scene.step()  # and they stay there once the physics runs
        assert {b: base.place_of(b) for b in BLOCKS} == places, f"seed {seed}"
        off_table.update(p for p in places.values() if p != "table")
    assert off_table, "no block started off the table in 12 episodes"


def test_a_fixed_chain_is_played_and_a_broken_one_fails_at_its_position(env):
    base = env.unwrapped
    env.reset(seed=3, options={"chain": ["open_drawer", "put_in_drawer(block_b)"]})
    assert [str(t) for t in base.chain] == ["open_drawer", "put_in_drawer(block_b)"]
    assert base.horizon == 2 and base.desk.qpos()["drawer"] < OPEN_AT  # started where the chain is possible
    rollout = run_oracle(env, 3)
    assert rollout.success and base.position == 2 and base.subprompt() is None
    # a chain whose second subtask the first one made impossible: a failure at position 1, no crash
    env.reset(seed=3)
    env.step(base.oracle_action())
    base.desk.set_qpos({"drawer": 0.0})  # someone closed the drawer again
    base.evaluate()
    assert base.position == 1
    with pytest.raises(ValueError, match="unknown subtask"):
        env.reset(seed=0, options={"chain": ["open_box"]})


def test_parts_and_led_round_trip_through_the_state_dict(env):
    env.reset(seed=1, options={"chain": ["turn_on_led"]})
    base = env.unwrapped
    base.desk.set_qpos({"drawer": 0.07, "door": 0.03, "switch": 0.05})
    base.task_state["led_on"][:] = True
    saved = base.get_state_dict()
    q = base.desk.qpos()
    base.desk.set_qpos({"drawer": 0.0, "door": 0.0, "switch": 0.0})
    base.task_state["led_on"][:] = False
    base.set_state_dict(saved)
    assert all(abs(base.desk.qpos()[k] - q[k]) < 1e-6 for k in q)
    assert base.part_states()["led"] == "on" and base.desk.led_state
    assert torch.equal(base.task_state["subtask_parts"], saved["task"]["subtask_parts"])


def test_maniskill_converts_a_chain_episode_to_ee_control(tmp_path):
    out = tmp_path / "chains"
    gen_demos.main(["--out", str(out), "--obs-res", "32", "--task", "chains", "--num-episodes", "1", "--size", "2",
                    "--no-images"])
    (path,) = sorted(out.glob("*.h5"))
    meta = json.loads(path.with_suffix(".json").read_text())
    assert meta["episodes"] and meta["episodes"][0]["success"]
    # converted to pd_ee_delta_pose by ManiSkill's own tool: it replays the recorded pd_joint_pos
    # actions step by step in one env and tracks that env's end-effector in another, keeping the
    # conversion only if the tracking env succeeds (the replay by actions alone is
    # tests/test_gen_demos.py's, on the sweep, which calls the tool's main in its own process; this
    # one runs it as `python -m`, a fresh process that finds the task from the file's env id alone)
    proc = subprocess.run([sys.executable, "-m", "mani_skill.trajectory.replay_trajectory", "--traj-path",
                           str(path), "-c", "pd_ee_delta_pose", "--save-traj"],
                          capture_output=True, text=True, cwd=REPO, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "1/1=100.00%" in proc.stdout, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert list(out.glob("*pd_ee_delta_pose*.h5"))


@pytest.mark.slow
@pytest.mark.parametrize("kind", sorted(KINDS))
def test_every_subtask_oracle_solves_it_from_several_start_states(kind):
    """(slow: the contract test and the fixed-chain test run the oracle on sampled chains)"""
    env = make_task_env(TASK, camera_size=32)
    for seed in range(3):
        base, t = start_subtask(env, kind, seed)
        _, _, _, _, info = env.step(base.oracle_action())
        assert bool(info["success"][0]), f"{t} seed {seed}: {base.subtask_done(t)[1]}"
    env.close()


def test_the_oracle_stops_and_says_why_when_one_primitive_cannot_do_it(env):
    env.reset(seed=2, options={"chain": ["push_right(block_a)"]})
    base = env.unwrapped
    base.set_object_pose(base.actor("block_a"), (-0.2, -0.265), 0.0)  # at the workspace's right edge
    assert base.oracle_action() is None and "no free table to move block_a right" in base.oracle.stopped


def test_a_slide_whose_stroke_has_no_plan_takes_the_knob_the_other_way(env, monkeypatch):
    from cotd_maniskill.primitives import Failure, PrimitiveExecutor, PrimitiveFailed

    env.reset(seed=4, options={"chain": ["move_door_left"]})
    base = env.unwrapped
    real, strokes = PrimitiveExecutor._move, []

    def move(self, pose, what, *args, **kwargs):
        if what == "the door's stroke":
            strokes.append(np.asarray(pose, float).copy())
            if len(strokes) == 1:  # the first grasp of the knob: its stroke has no plan
                raise PrimitiveFailed(Failure.PLANNING_FAILED, f"no motion plan to {what}")
        return real(self, pose, what, *args, **kwargs)

    monkeypatch.setattr(PrimitiveExecutor, "_move", move)
    _, _, _, _, info = env.step(base.oracle_action())
    assert info["primitive"]["executed"] and bool(info["success"][0]), info["primitive"]
    assert len(strokes) == 2 and not np.allclose(strokes[0][3:], strokes[1][3:])  # the other yaw
