"""The sampler registry (`agents.samplers`) and the scheduler configs a checkpoint keeps
(`CoTDiffusionPolicy.save_pretrained` / `from_pretrained`), at the `cpu-tiny` preset."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
import torch

from agents import samplers
from agents.config import CoTDiffusionConfig, InferenceConfig
from agents.planner import planner_condition
from agents.policy import SAMPLERS_NAME, CoTDiffusionPolicy

STEPS = 4


@pytest.fixture(autouse=True, scope="module")
def _one_thread(one_torch_thread):
    """Every test here runs on one torch thread (see conftest)."""


@pytest.fixture(scope="module")
def policy() -> CoTDiffusionPolicy:
    torch.manual_seed(0)
    return CoTDiffusionPolicy(CoTDiffusionConfig.from_preset("cpu-tiny")).eval()


def subgoals(policy: CoTDiffusionPolicy) -> dict[str, torch.Tensor]:
    """One subgoal per registered sampler, from fixed images, condition and noise."""
    cfg = policy.cfg
    g = torch.Generator().manual_seed(1)
    rgb = torch.randint(0, 256, (1, len(cfg.data.views), 3, cfg.data.image_size, cfg.data.image_size),
                        dtype=torch.uint8, generator=g)
    prompt = torch.randn(1, 5, cfg.planner.embed_dim, generator=g)
    cond, mask = planner_condition(prompt, torch.ones(1, 5, dtype=torch.bool), torch.randn(1, cfg.planner.embed_dim,
                                                                                             generator=g))
    spatial = torch.rand(1, 2, cfg.data.image_size, cfg.data.image_size, generator=g)  # grounding maps
    return {name: policy.subgoal(rgb, cond, mask, generator=torch.Generator().manual_seed(2), sampler=name,
                                 steps=STEPS, spatial=spatial) for name in samplers.SAMPLERS}


def changed_code_defaults(monkeypatch):
    """Change every registered sampler's settings in the code, as a later edit of agents.samplers would."""
    changes = {"ddim": {"timestep_spacing": "leading"}, "dpm++": {"solver_order": 1}}
    assert set(changes) == set(samplers.SAMPLERS.names()), "give the new sampler a changed setting here"
    for name, change in changes.items():
        sampler = samplers.get_sampler(name)
        monkeypatch.setattr(sampler, "settings", {**sampler.settings, **change})


def test_registry_lists_its_names_and_refuses_others(policy):
    assert samplers.SAMPLERS.names() == ("ddim", "dpm++")
    assert samplers.get_sampler("ddim").default_steps == 50
    for bad in (lambda: samplers.get_sampler("euler"), lambda: InferenceConfig(sampler="euler"),
                lambda: policy.scheduler_config("euler")):
        with pytest.raises(ValueError, match=r"euler.*ddim.*dpm\+\+|ddim.*dpm\+\+.*euler"):
            bad()
    for name in samplers.SAMPLERS:  # every sampler builds on the planner's noise schedule
        scheduler = samplers.make_scheduler(policy.cfg.planner, name)
        assert {k: scheduler.config[k] for k in samplers.NOISE_SCHEDULE_FIELDS} == samplers.noise_schedule(
            policy.cfg.planner)


def test_registry_loads_without_torch_or_diffusers():
    code = ("import sys, agents.config, agents.samplers; "
            "print(sorted(m for m in ('torch', 'diffusers') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_a_checkpoint_samples_as_saved_after_the_code_defaults_change(policy, tmp_path, monkeypatch):
    before = subgoals(policy)
    policy.save_pretrained(tmp_path / "policy")
    saved = json.loads((tmp_path / "policy" / SAMPLERS_NAME).read_text())
    assert set(saved) == set(samplers.SAMPLERS.names())
    assert saved["dpm++"]["solver_order"] == 2 and saved["ddim"]["timestep_spacing"] == "trailing"

    changed_code_defaults(monkeypatch)
    fresh = CoTDiffusionPolicy(policy.cfg).eval()
    fresh.load_state_dict(policy.state_dict())
    now = subgoals(fresh)  # the same weights with the new code defaults: other samples
    assert all(not torch.equal(now[name], before[name]) for name in before)

    loaded = CoTDiffusionPolicy.from_pretrained(tmp_path / "policy").eval()
    after = subgoals(loaded)
    assert all(torch.equal(after[name], before[name]) for name in before)


def test_a_checkpoint_without_scheduler_configs_warns_and_samples_as_before(policy, tmp_path, monkeypatch):
    before = subgoals(policy)
    policy.save_pretrained(tmp_path / "old")
    (tmp_path / "old" / SAMPLERS_NAME).unlink()  # as checkpoints were saved before samplers.json
    changed_code_defaults(monkeypatch)
    with pytest.warns(UserWarning, match=rf"no {SAMPLERS_NAME}.*LEGACY_SETTINGS"):
        loaded = CoTDiffusionPolicy.from_pretrained(tmp_path / "old").eval()
    after = subgoals(loaded)
    assert all(torch.equal(after[name], before[name]) for name in before)


def test_a_saved_scheduler_config_off_the_planners_noise_schedule_is_refused(policy, tmp_path):
    policy.save_pretrained(tmp_path / "p")
    path = tmp_path / "p" / SAMPLERS_NAME
    saved = json.loads(path.read_text())
    saved["ddim"]["num_train_timesteps"] = 10
    path.write_text(json.dumps(saved))
    with pytest.raises(ValueError, match=r"sampler 'ddim'.*noise schedule.*num_train_timesteps"):
        CoTDiffusionPolicy.from_pretrained(tmp_path / "p")
