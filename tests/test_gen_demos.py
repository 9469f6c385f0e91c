"""gen_demos: files in ManiSkill's layout that its replay tool reproduces, resumption after
kill -9 without duplicates, determinism across chunks and workers, bad input refused."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from cotd_maniskill import gen_demos
from cotd_maniskill.demo_format import FORMAT_NAME, open_demo_file

REPO = Path(__file__).resolve().parents[1]
SWEEP = "SweepWithoutExceeding-v1"  # the cheapest episodes


def _gen(out: Path, *extra: str) -> dict:
    return gen_demos.main(["--out", str(out), "--obs-res", "32", *extra])


def _episodes(out: Path) -> dict[int, tuple[Path, str]]:
    """seed -> (file, traj) over every completed chunk in `out`."""
    found = {}
    for json_path in sorted(out.glob("*.json")):
        if json_path.name == "summary.json":
            continue
        meta = json.loads(json_path.read_text())
        for ep in meta["episodes"]:
            assert ep["episode_seed"] not in found, f"seed {ep['episode_seed']} written twice"
            found[ep["episode_seed"]] = (json_path.with_suffix(".h5"), f"traj_{ep['episode_id']}")
    return found


@pytest.fixture(scope="module")
def sweep_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep")
    _gen(out, "--task", "constraints", "--num-episodes", "3", "--chunk-size", "2")
    return out


def test_files_summary_and_layout(sweep_dir):
    summary = json.loads((sweep_dir / "summary.json").read_text())
    assert summary["attempted"] == 3
    assert summary["succeeded"] + len(summary["failed"]) == 3 and summary["succeeded"] >= 2
    assert summary["this_run"]["episodes_per_minute"] > 0
    eps = _episodes(sweep_dir)
    assert len(eps) == summary["succeeded"]
    assert len(list(sweep_dir.glob("*.h5"))) == 2  # chunks of 2 seeds
    path, traj = next(iter(eps.values()))
    h5, meta = open_demo_file(path)
    with h5:
        assert meta["env_info"]["env_id"] == f"tasks:{SWEEP}"
        assert meta["cotd"]["format"] == FORMAT_NAME
        g = h5[traj]
        steps = g["actions"].shape[0]
        assert g["actions"].dtype == np.float32 and g["success"][-1]
        assert g["env_states/articulations"][list(g["env_states/articulations"])[0]].shape[0] == steps + 1
        k = g["keyframe_steps"][:]
        assert k[0] == 0 and np.all(np.diff(k) > 0) and k[-1] <= steps
        m = json.loads(g.attrs["meta"])
        assert len(k) == m["num_keyframes"] + 1 == m["horizon"] + 1
        for view in ("front", "top"):
            rgb, seg = g[f"keyframes/{view}/rgb"], g[f"keyframes/{view}/segmentation"]
            assert rgb.shape == (len(k), 32, 32, 3) and rgb.dtype == np.uint8
            assert seg.dtype in (np.uint8, np.uint16) and rgb.compression == "gzip"
            # a keyframe shows the scene at its step: consecutive keyframes differ (something moved)
            assert np.any(rgb[0] != rgb[-1])
        executed = g["primitives/executed"][:]
        assert np.array_equal(g["primitives/keyframe"][:][executed], np.arange(1, len(k)))
        subprompts = json.loads(g.attrs["subprompts"])  # the task's step-wise instruction per keyframe
        assert len(subprompts) == len(k) - 1 and all(t.startswith("sweep the ") for t in subprompts)
        prompt = json.loads(g.attrs["prompt"])
        assert prompt["template"].startswith("Sweep") and set(prompt["assets"]) == set(g["prompt/assets"])


def test_maniskill_replay_reproduces_episodes(sweep_dir, capsys):
    """ManiSkill's own replay tool, by env states and by actions, ends every episode in success.
    Its `main` runs in this process; the tool as a fresh `python -m` process, which finds the
    task from the file's env id alone, runs in tests/test_tasks_desk_instruction_chain.py."""
    from mani_skill.trajectory import replay_trajectory

    path = sorted(sweep_dir.glob("*.h5"))[0]
    n = len(json.loads(path.with_suffix(".json").read_text())["episodes"])
    for extra in (["--use-env-states"], []):
        replay_trajectory.main(replay_trajectory.parse_args(["--traj-path", str(path), *extra]))
        printed = capsys.readouterr()
        assert f"{n}/{n}=100.00%" in printed.out, printed.out[-2000:] + printed.err[-2000:]


def test_same_seed_same_episode_in_any_chunk_and_worker(sweep_dir, tmp_path):
    """Seed 2 alone, in a 2-worker run, matches seed 2 generated after seed ... in a chunk."""
    _gen(tmp_path / "w2", "--task", SWEEP, "--seed", "1", "--num-episodes", "2", "--chunk-size", "1",
         "--workers", "2")
    a, b = _episodes(sweep_dir), _episodes(tmp_path / "w2")
    assert 2 in a and 2 in b
    with h5py.File(a[2][0]) as fa, h5py.File(b[2][0]) as fb:
        ga, gb = fa[a[2][1]], fb[b[2][1]]
        for key in ("actions", "keyframe_steps", "keyframes/top/rgb", "keyframes/front/segmentation",
                    "primitives/pose1_position", "prompt/assets/object/top/rgb"):
            assert np.array_equal(ga[key][:], gb[key][:]), key
        assert ga.attrs["meta"] == gb.attrs["meta"]


def test_resume_after_kill_9_has_no_duplicates(tmp_path):
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "cotd_maniskill.gen_demos", "--task", SWEEP, "--num-episodes", "4",
           "--chunk-size", "1", "--obs-res", "32", "--out", str(out)]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    try:
        deadline = time.time() + 240
        while not list(out.glob("*.json")) and time.time() < deadline and proc.poll() is None:
            time.sleep(0.2)
        assert list(out.glob("*.json")), "no chunk completed before the deadline"
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    chunks_done = len([p for p in out.glob("*.json") if p.name != "summary.json"])  # one seed each
    assert chunks_done < 4, "the run finished before it was killed: nothing to resume"
    result = _gen(out, "--task", SWEEP, "--num-episodes", "4", "--chunk-size", "1")
    assert result["this_run"]["attempted"] == 4 - chunks_done
    eps = _episodes(out)  # asserts no seed is written twice
    summary = json.loads((out / "summary.json").read_text())
    assert summary["attempted"] == 4 and set(eps) | {int(s.rsplit("-", 1)[1]) for s in summary["failed"]} == {0, 1, 2, 3}
    assert not list(out.glob("*.tmp"))
    for path in out.glob("*.h5"):  # every file left is complete and readable
        h5, _ = open_demo_file(path)
        h5.close()
    # the same command again has nothing left to do
    again = _gen(out, "--task", SWEEP, "--num-episodes", "4", "--chunk-size", "1")
    assert again["this_run"]["attempted"] == 0


def test_no_images_and_several_sizes_in_one_set(tmp_path):
    _gen(tmp_path, "--task", SWEEP, "--num-episodes", "1", "--no-images", "--size", "2", "1", "--seed", "5")
    eps = _episodes(tmp_path)
    assert sorted(eps) == [5, 6]  # the second size on the next block of seeds
    sizes = {}
    for seed, (path, traj) in eps.items():
        with h5py.File(path) as h5:
            assert "keyframes" not in h5[traj] and "prompt" not in h5[traj]
            assert h5[traj]["keyframe_steps"].shape[0] >= 2
            assert json.loads(h5[traj].attrs["prompt"])["assets"]
            sizes[seed] = json.loads(h5[traj].attrs["meta"])["size"]
    assert sizes == {5: 2, 6: 1}
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert set(summary["by_level_and_size"]) == {"train/size-1", "train/size-2"}
    # the same command again: every seed of both sizes already attempted
    again = _gen(tmp_path, "--task", SWEEP, "--num-episodes", "1", "--no-images", "--size", "2", "1", "--seed", "5")
    assert again["this_run"]["attempted"] == 0


def test_bad_input(tmp_path, sweep_dir, capsys):
    with pytest.raises(SystemExit, match="RearrangeThenRestore-v1"):
        _gen(tmp_path, "--task", "stack_blocks", "--num-episodes", "1")
    with pytest.raises(SystemExit, match="L3"):
        _gen(tmp_path, "--task", SWEEP, "--level", "L9", "--num-episodes", "1")
    with pytest.raises(SystemExit, match="front"):
        _gen(tmp_path, "--task", SWEEP, "--views", "side", "--num-episodes", "1")
    with pytest.raises(SystemExit, match="range"):
        _gen(tmp_path, "--task", SWEEP, "--size", "99", "--num-episodes", "1")
    with pytest.raises(SystemExit, match="twice"):
        _gen(tmp_path, "--task", SWEEP, "--size", "2", "default", "2", "--num-episodes", "1")
    with pytest.raises(SystemExit):
        _gen(tmp_path, "--task", SWEEP, "--size", "two", "--num-episodes", "1")
    assert "an integer or 'default'" in capsys.readouterr().err
    # a directory of another task, or of another image format, is refused with the reason
    with pytest.raises(SystemExit, match="task="):
        _gen(sweep_dir, "--task", "rearrange", "--num-episodes", "1")
    with pytest.raises(SystemExit, match="obs_res="):
        gen_demos.main(["--out", str(sweep_dir), "--obs-res", "64", "--task", SWEEP, "--num-episodes", "1"])
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    with h5py.File(foreign / "trajectory.h5", "w"):
        pass
    (foreign / "trajectory.json").write_text(json.dumps({"env_info": {}, "episodes": []}))
    with pytest.raises(SystemExit, match="not a cotd-maniskill-demos file"):
        _gen(foreign, "--task", SWEEP, "--num-episodes", "1")
