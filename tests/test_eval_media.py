"""`python -m eval.media`: a contact sheet (PNG) and a GIF of one closed-loop episode, for the
loop-check policy (oracle subgoals + the oracle's own primitive) and random."""

from __future__ import annotations

import json

import pytest
from PIL import Image

from eval import media
from eval.policies import PolicyError

RES = 32


@pytest.fixture(autouse=True, scope="module")
def _one_thread(one_torch_thread):
    """Every test here runs on one torch thread (see conftest)."""


def check_media(res, n_steps):
    paths, rec = res["paths"], res["record"]
    assert res["frames"] == rec["primitives"] + 1 == n_steps + 1
    with Image.open(paths["gif"]) as gif:
        assert gif.format == "GIF" and gif.n_frames == rec["primitives"] + 1
        assert gif.width >= 2 * 128  # observation | subgoal, upscaled
    with Image.open(paths["png"]) as png:
        png.load()
        assert png.format == "PNG" and png.width >= 600
        # prompt header + assets + one row per step + the final row (each >= 128 px)
        assert png.height >= 128 * (rec["primitives"] + 1)
    saved = json.loads(paths["json"].read_text())
    assert saved["success"] == rec["success"] and saved["frames"] == rec["primitives"] + 1 and saved["prompt"]


def test_media_oracle_subgoal(tmp_path, capsys):
    res = media.main(["--policy", "oracle-subgoal", "--low-level", "oracle", "--task", "reasoning", "--level", "L1",
                      "--size", "1", "--seed", "1000000", "--camera-size", str(RES), "--out", str(tmp_path)])
    rec = res["record"]
    assert rec["success"] and rec["primitives"] == rec["horizon"] == 2  # K = 1: into the target, back
    check_media(res, 2)
    assert res["paths"]["png"].name == "oracle-subgoal+oracle_PickInOrderThenRestore-v1_L1_size1_seed1000000.png"
    assert str(res["paths"]["gif"]) in capsys.readouterr().out


def test_media_random_constraints(tmp_path):
    res = media.main(["--policy", "random", "--task", "constraints", "--level", "L1", "--size", "1",
                      "--seed", "1000001", "--camera-size", str(RES), "--out", str(tmp_path)])
    assert not res["record"]["success"]
    check_media(res, res["record"]["primitives"])


def test_media_errors(tmp_path):
    with pytest.raises(PolicyError, match="needs a run directory"):
        media.main(["--policy", "cotd", "--task", "reasoning", "--level", "L1", "--out", str(tmp_path)])
    with pytest.raises(ValueError, match="unknown task 'nope'"):
        media.main(["--policy", "random", "--task", "nope", "--level", "L1", "--out", str(tmp_path)])
    with pytest.raises(PolicyError, match="no trained policy here"):
        media.main(["--policy", "cotd", "--run", str(tmp_path), "--task", "reasoning", "--level", "L1",
                    "--out", str(tmp_path)])
    assert "python -m eval.media --policy" in media.build_parser().format_help()
