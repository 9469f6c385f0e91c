"""KeyframeDataset and `python -m cotd_maniskill.inspect` on small generated demonstrations.

The demonstrations are made once per module (32 px): one RearrangeThenRestore episode (gripper),
two SweepWithoutExceeding episodes in two files (spatula) and one --no-images episode.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from cotd_maniskill import inspect as inspect_cli
from cotd_maniskill.dataset import KeyframeDataset, collate, prompt_segments, residual_mask
from cotd_maniskill.demo_format import DemoFileError, demo_files
from cotd_maniskill.gen_demos import main as gen_demos

RES = 32


@pytest.fixture(scope="module")
def demos(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("demos")
    common = ["--obs-res", str(RES), "--chunk-size", "1"]
    gen_demos(["--task", "rearrange", "--num-episodes", "1", "--out", str(root / "rearrange"), *common])
    gen_demos(["--task", "constraints", "--num-episodes", "2", "--out", str(root / "sweep"), *common])
    gen_demos(["--task", "constraints", "--num-episodes", "1", "--out", str(root / "noimg"), "--no-images", *common])
    return {"root": root, "rearrange": root / "rearrange", "sweep": root / "sweep", "noimg": root / "noimg"}


@pytest.fixture(scope="module")
def dataset(demos):
    ds = KeyframeDataset([demos["rearrange"], demos["sweep"]])
    yield ds
    ds.close()


def stored(path, traj: str, key: str, index=()):
    with h5py.File(path, "r") as h5:
        return h5[traj][key][index]


def test_index_and_lazy_handles(dataset, demos):
    files = demo_files(demos["rearrange"]) + demo_files(demos["sweep"])
    assert [Path(f.path) for f in dataset.files] == files
    ks = [k for _, _, k in dataset.episodes()]
    assert dataset.num_episodes == 3 and len(dataset) == sum(ks)
    assert dataset.views == ("front", "top")
    assert len(dataset._handles) == 0  # construction keeps no HDF5 handle open


def test_sample_shapes_and_dtypes(dataset):
    for index in range(len(dataset)):
        s = dataset[index]
        for key in ("x0", "x_prev", "x_cur", "x_next"):
            assert s[key].shape == (2, 3, RES, RES) and s[key].dtype == torch.uint8, key
        for key in ("seg0", "seg_prev", "seg_cur", "seg_next"):
            assert s[key].shape == (2, RES, RES) and s[key].dtype == torch.int64, key
        assert s["residual_mask"].shape == (2, RES, RES) and s["residual_mask"].dtype == torch.bool
        assert s["action"].shape == (6,) and s["action"].dtype == torch.float32
        assert 1 <= int(s["step"]) <= int(s["horizon"])
        assert bool(s["is_last"]) == (int(s["step"]) == int(s["horizon"]))
        assert set(s["objects"]) and all(isinstance(k, int) for k in s["objects"])
        assert {"name", "shape", "texture", "category", "role"} <= set(next(iter(s["objects"].values())))
        for name, asset in s["prompt_assets"].items():
            assert "{" + name + "}" in s["prompt_text"]
            assert ("image", name) in s["prompt_segments"]
            assert asset["rgb"].shape == (2, 3, RES, RES) and asset["rgb"].dtype == torch.uint8
            assert asset["segmentation"].shape == (2, RES, RES) and asset["segmentation"].dtype == torch.int64
            assert asset["kind"] in ("object", "scene") and asset["objects"]
            assert all(isinstance(k, int) for k in asset["segmentation_ids"])
        ee = int(s["end_effector"])
        assert ee == (1 if s["task"] == "SweepWithoutExceeding-v1" else 0)


def test_frames_are_the_stored_keyframes(dataset):
    for index in range(len(dataset)):
        s = dataset[index]
        path, traj, i = dataset.locate(index)
        assert (s["file"], s["traj"], int(s["step"])) == (path, traj, i)
        k = int(s["horizon"])
        for vi, view in enumerate(dataset.views):
            rgb = stored(path, traj, f"keyframes/{view}/rgb")
            seg = stored(path, traj, f"keyframes/{view}/segmentation")
            assert rgb.shape[0] == k + 1
            for key, skey, f in (("x0", "seg0", 0), ("x_prev", "seg_prev", i - 1), ("x_cur", "seg_cur", i),
                                 ("x_next", "seg_next", min(i + 1, k))):
                np.testing.assert_array_equal(s[key][vi].permute(1, 2, 0).numpy(), rgb[f], err_msg=key)
                np.testing.assert_array_equal(s[skey][vi].numpy(), seg[f], err_msg=skey)
            np.testing.assert_array_equal(s["episode_seg"][:, vi].numpy(), seg, err_msg="episode_seg")


def test_residual_mask(dataset):
    for index in range(len(dataset)):
        s = dataset[index]
        moved = s["seg_prev"] != s["seg_cur"]
        assert moved.any(), "every primitive of these tasks moves an object"
        # the mask covers every pixel whose segmentation changed, and some of every moved object
        assert bool((s["residual_mask"] | ~moved).all())
        assert s["residual_mask"].any()
        mask = residual_mask(s["x_cur"], s["x_cur"].clone(), s["seg_cur"], s["seg_cur"].clone())
        assert mask.shape == (2, RES, RES) and not mask.any()
        same = residual_mask(s["x_cur"].numpy(), s["x_cur"].numpy(), s["seg_cur"].numpy(), s["seg_cur"].numpy())
        assert isinstance(same, np.ndarray) and not same.any()
    # an rgb change alone counts only above the threshold
    a = torch.zeros(1, 3, 4, 4, dtype=torch.uint8)
    b = a.clone()
    b[0, 1, 2, 2] = 3
    b[0, 0, 0, 0] = 200
    seg = torch.zeros(1, 4, 4, dtype=torch.int64)
    assert residual_mask(a, b, seg, seg).nonzero().tolist() == [[0, 0, 0]]


def test_action_is_the_stored_primitive(dataset):
    for index in range(len(dataset)):
        s = dataset[index]
        path, traj, i = dataset.locate(index)
        with h5py.File(path, "r") as h5:
            p = h5[traj]["primitives"]
            row = [j for j, (k, e) in enumerate(zip(p["keyframe"][:], p["executed"][:])) if e and k == i]
            assert len(row) == 1
            want = np.concatenate([p["pose0_position"][row[0]], p["pose0_rotation"][row[0]],
                                   p["pose1_position"][row[0]], p["pose1_rotation"][row[0]]])
            meta = json.loads(h5[traj].attrs["meta"])
        np.testing.assert_array_equal(s["action"].numpy(), want.astype(np.float32))
        assert (s["task"], s["level"], s["seed"]) == (meta["task"], meta["level"], meta["seed"])


def test_with_fields_reads_only_what_is_asked(dataset):
    full = dataset[3]
    lean = dataset.with_fields(frames=("x_prev", "x_cur"), segmentation=False, prompt=False)
    assert len(lean) == len(dataset) and lean.files == dataset.files
    s = lean[3]
    assert {"x_prev", "x_cur"} <= set(s) and not {"x0", "x_next", "seg_prev", "episode_seg", "residual_mask",
                                                   "prompt"} & set(s)
    for key in ("x_prev", "x_cur", "action", "end_effector", "step"):
        assert torch.equal(s[key], full[key]), key
    planner = dataset.with_fields(frames=("x0", "x_prev", "x_cur"))
    p = planner[3]
    assert "x_next" not in p and torch.equal(p["seg0"], full["seg0"]) and p["prompt"]["text"] == full["prompt"]["text"]
    assert torch.equal(p["residual_mask"], full["residual_mask"]) and "episode_seg" not in p
    aligned = dataset.with_fields(episode=True)[3]
    assert torch.equal(aligned["episode_seg"], full["episode_seg"])
    assert torch.equal(aligned["episode_seg"][int(full["step"]) - 1], full["seg_prev"])
    assert "x_next" in dataset[3]  # the original is unchanged
    batch = collate([lean[0], lean[1]])
    assert batch["x_cur"].shape[0] == 2
    with pytest.raises(ValueError, match="subset of"):
        dataset.with_fields(frames=("x_later",))


def test_seeds_by_task_and_level(dataset):
    assert dataset.seeds() == {"RearrangeThenRestore-v1": {"train": [0]}, "SweepWithoutExceeding-v1": {"train": [0, 1]}}


def test_a_mixed_demo_set_keeps_every_tasks_share(dataset):
    """The training loader over two tasks: "proportional" (`data.task_mix`) draws each sample
    once per epoch, "equal" each task as often as the largest, every sample of the smaller used."""
    from agents.train import ResumableBatches

    names, task_of = dataset.sample_tasks()
    assert names == ["RearrangeThenRestore-v1", "SweepWithoutExceeding-v1"]
    counts = np.bincount(task_of)
    assert len(task_of) == len(dataset) and counts.min() > 0 and counts[0] != counts[1]
    for groups in (None, task_of):
        batches = ResumableBatches(len(dataset), 2, seed=0, stage="align", groups=groups)
        stream = iter(batches)
        epoch = np.concatenate([next(stream) for _ in range(-(-batches.epoch_length // 2))])
        assert len(epoch) == batches.epoch_length
        drawn = np.bincount(task_of[epoch], minlength=2)
        if groups is None:
            assert sorted(epoch) == list(range(len(dataset))) and list(drawn) == list(counts)
        else:
            assert list(drawn) == [counts.max()] * 2 and set(epoch) == set(range(len(dataset)))


def test_mixed_resolutions_or_missing_views_are_refused_naming_the_files(demos, tmp_path):
    gen_demos(["--task", "constraints", "--num-episodes", "1", "--obs-res", "16", "--out", str(tmp_path / "small")])
    small = demo_files(tmp_path / "small")[0]
    with pytest.raises(DemoFileError, match=rf"{small.name}.*16 px.*{RES} px.*one resolution"):
        KeyframeDataset([demos["sweep"], tmp_path / "small"])
    with pytest.raises(DemoFileError, match=r"has views \['front', 'top'\], asked for \['front', 'wrist'\]"):
        KeyframeDataset(demos["sweep"], views=("front", "wrist"))


def test_prompt_segments():
    assert prompt_segments("Sweep {quantifier} {object} into {bounds}.", {"quantifier": "all"}) == [
        ("text", "Sweep all "), ("image", "object"), ("text", " into "), ("image", "bounds"), ("text", ".")]


def test_dataloader_workers_match(dataset):
    def batches(workers):
        loader = DataLoader(dataset, batch_size=3, shuffle=False, num_workers=workers, collate_fn=collate)
        return list(loader)

    serial, parallel = batches(0), batches(2)
    assert len(serial) == len(parallel) == -(-len(dataset) // 3)
    for a, b in zip(serial, parallel):
        assert a.keys() == b.keys()
        for key in a:
            if isinstance(a[key], torch.Tensor):
                assert a[key].shape[0] <= 3
                assert torch.equal(a[key], b[key]), key
            elif key not in ("prompt_assets", "prompt"):
                assert a[key] == b[key], key
        for pa, pb in zip(a["prompt_assets"], b["prompt_assets"]):
            assert pa.keys() == pb.keys()
            assert all(torch.equal(pa[n]["rgb"], pb[n]["rgb"]) for n in pa)
    assert serial[0]["x_cur"].shape == (3, 2, 3, RES, RES)


def test_bounded_open_files(demos):
    ds = KeyframeDataset([demos["rearrange"], demos["sweep"]], max_open_files=1)
    assert len(ds.files) == 3
    for index in range(len(ds)):
        ds[index]
        assert len(ds._handles) == 1
    ds.close()


def test_truncated_file(demos, tmp_path):
    src = demo_files(demos["rearrange"])[0]
    for f in (src, src.with_suffix(".json")):
        shutil.copy(f, tmp_path / f.name)
    bad = tmp_path / src.name
    with open(bad, "r+b") as fh:
        fh.truncate(bad.stat().st_size // 2)
    with pytest.raises(DemoFileError, match=bad.name) as err:
        KeyframeDataset(tmp_path)
    assert "truncated" in str(err.value) and "traj_0" in str(err.value)


def test_damaged_image_data_names_the_episode(demos, tmp_path):
    src = demo_files(demos["rearrange"])[0]
    for f in (src, src.with_suffix(".json")):
        shutil.copy(f, tmp_path / f.name)
    bad = tmp_path / src.name
    with h5py.File(bad, "r") as h5:  # the bytes of keyframe 1's front rgb chunk
        info = h5["traj_0/keyframes/front/rgb"].id.get_chunk_info_by_coord((1, 0, 0, 0))
    with open(bad, "r+b") as fh:
        fh.seek(info.byte_offset)
        fh.write(b"\xff" * info.size)
    ds = KeyframeDataset(tmp_path)  # only data is damaged: construction does not read it
    with pytest.raises(DemoFileError, match=rf"{bad.name}, episode traj_0: cannot read"):
        ds[0]
    # raised again in the main process, with its type, from a DataLoader worker
    with pytest.raises(DemoFileError, match="traj_0"):
        next(iter(DataLoader(ds, batch_size=1, num_workers=1, collate_fn=collate)))
    ds.close()


def test_refuses_no_images_and_empty(demos, tmp_path):
    with pytest.raises(DemoFileError, match="no images"):
        KeyframeDataset(demos["noimg"])
    with pytest.raises(DemoFileError, match="no demonstration files"):
        KeyframeDataset(tmp_path)
    with pytest.raises(FileNotFoundError):
        KeyframeDataset(tmp_path / "missing")


def test_inspect_summary_and_sheet(demos, tmp_path, capsys):
    out = tmp_path / "sheet.png"
    assert inspect_cli.main([str(demos["root"]), "--out", str(out), "--file", "1", "--episode", "traj_0"]) == 0
    text = capsys.readouterr().out
    assert "4 files, 4 episodes" in text and "episodes: 4" in text
    assert "no images" in text and f"{RES}x{RES} px, views front, top" in text
    assert "contact sheet:" in text
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    from PIL import Image

    with Image.open(out) as im:
        assert im.width > 400 and im.height > 300


def test_inspect_broken_file(demos, tmp_path, capsys):
    src = demo_files(demos["sweep"])[1]
    for f in (src, src.with_suffix(".json")):
        shutil.copy(f, tmp_path / f.name)
    with open(tmp_path / src.name, "r+b") as fh:
        fh.truncate((tmp_path / src.name).stat().st_size // 2)
    assert inspect_cli.main([str(tmp_path), "--no-sheet"]) == 1
    captured = capsys.readouterr()
    assert f"{src.name}, episode traj_0: truncated HDF5" in captured.err
    assert "Traceback" not in captured.err + captured.out


def test_the_prompt_asset_style_is_recorded_and_one_per_dataset(demos, dataset, tmp_path):
    assert {f.prompt_assets for f in dataset.files} == {"zoomed"}  # gen_demos' default, from the JSON
    older = tmp_path / "older"
    shutil.copytree(demos["sweep"], older)
    for json_path in older.glob("*.json"):
        if json_path.name != "summary.json":  # a file made before the option names no style
            meta = json.loads(json_path.read_text())
            del meta["cotd"]["prompt_assets"]
            json_path.write_text(json.dumps(meta))
    assert {f.prompt_assets for f in KeyframeDataset(older).files} == {"scene-scale"}
    with pytest.raises(DemoFileError, match=r"'scene-scale'.*'zoomed': one dataset needs one prompt_assets style"):
        KeyframeDataset([demos["sweep"], older])
    # gen_demos will not add episodes of another style to a directory
    with pytest.raises(SystemExit, match=r"prompt_assets='zoomed' there, 'scene-scale' asked"):
        gen_demos(["--task", "constraints", "--num-episodes", "3", "--obs-res", str(RES), "--chunk-size", "1",
                   "--out", str(demos["sweep"]), "--prompt-assets", "scene-scale"])
