"""The method registry (`agents.methods`) as `agents.train` and the evaluation read it, and the
run directories (`agents.runs`)."""

from __future__ import annotations

import json
import os

import pytest
from safetensors.torch import save_file

from agents import train
from agents.methods import METHODS, get_method
from agents.policy import STAGES, CoTDiffusionPolicy
from agents.runs import latest_run, new_run_dir, run_method, trained_runs
from eval.policies import POLICY_KINDS, PolicyError, PolicySpec, load_run_policy


def test_the_registered_methods_are_trains_choices():
    assert METHODS.names() == ("cotd", "susie", "susie-subprompts", "vima", "gato", "flamingo")
    cotd = get_method("cotd")
    assert cotd.policy_class is CoTDiffusionPolicy and cotd.stages == STAGES
    with pytest.raises(ValueError, match=r"unknown method 'rt1'; registered: \['cotd', 'susie', 'susie-subprompts', 'vima', "
                                         r"'gato', 'flamingo'\]"):
        get_method("rt1")
    with pytest.raises(SystemExit):
        train.parse_args(["--method", "rt1"])
    for name in METHODS:  # every method's config is its policy's, and its acting stage one of its stages
        m = get_method(name)
        assert m.policy_class.CONFIG_CLASS is m.config_class and m.acting_stage in m.stages
        assert set(m.policy_class.STAGE_PART) >= set(m.stages)
    assert train.parse_args([]).method == "cotd"


def fake_run(root, name: str, manifest: dict | None, mtime: float):
    """A run directory with (empty but readable) policy files, as far as finding and naming runs looks."""
    run = root / name
    (run / "policy").mkdir(parents=True)
    (run / "policy" / "config.json").write_text("{}")
    save_file({}, str(run / "policy" / "model.safetensors"))
    for file in ("config.json", "model.safetensors"):
        os.utime(run / "policy" / file, (mtime, mtime))
    if manifest is not None:
        (run / "data.json").write_text(json.dumps(manifest))
    return run


def test_runs_are_found_by_their_policys_age_and_loaded_by_their_method(tmp_path):
    with pytest.raises(FileNotFoundError, match="no trained run under"):
        latest_run(tmp_path)
    old = fake_run(tmp_path, "cotd-b", None, 1_000)
    new = fake_run(tmp_path, "cotd-a", {"method": "rt1", "seeds": {}}, 2_000)
    (tmp_path / "unfinished").mkdir()  # no policy: not a trained run
    assert trained_runs(tmp_path) == [old, new] and latest_run(tmp_path) == new
    assert run_method(old) == "cotd" and run_method(old / "policy") == "cotd"  # runs from before methods were kept
    assert run_method(new / "policy") == "rt1"
    with pytest.raises(ValueError, match=r"unknown method 'rt1'; registered: \['cotd', "):
        load_run_policy(PolicySpec("cotd", run=str(new)))
    name = new_run_dir("cotd", tmp_path, now=0)
    name.mkdir()
    assert new_run_dir("cotd", tmp_path, now=0) == name.with_name(name.name + "-2")


@pytest.mark.parametrize("kind", POLICY_KINDS.names())
def test_every_policy_kind_says_when_it_needs_a_run(kind, tmp_path):
    cls = POLICY_KINDS.get(kind)
    for low in ("learned", "oracle") if cls.takes_low_level else ("learned",):
        if cls.needs_run(low):
            with pytest.raises(PolicyError, match="needs a run directory"):
                PolicySpec(kind, low_level=low)
        else:
            assert PolicySpec(kind, low_level=low).label
    with pytest.raises(PolicyError, match=r"unknown policy kind 'vima'; valid: \['cotd', 'oracle-subgoal', 'random'\]"):
        PolicySpec("vima")
