"""The samplers of the visual planner: a registry of diffusers schedulers and their settings.

A sampler is a `Sampler` subclass registered in `SAMPLERS` under its name; it says which
diffusers scheduler steps the planner's sampling loop (`agents.sampling.sample`), with which
settings, on the planner's training noise schedule (`num_train_timesteps`, `beta_schedule`,
`prediction_type` of `PlannerConfig`). Both registered samplers clip the predicted x_0 to the
image range [-1, 1], as suits pixel-space diffusion:

- `ddim`: DDIM (the paper: 50 steps, eta = 0);
- `dpm++`: DPM-Solver++, 2nd order multistep (the reference's "future work" for faster sampling).

Measured on an undertrained epsilon model (a one-pair overfit), DPM-Solver++ does much worse
than DDIM: it rebuilds the noise from the clipped x_0, where DDIM keeps the model's noise
(DDIM with `use_clipped_model_output` is as bad). With v-prediction the two are alike.

Adding a sampler: a `Sampler` subclass here (or in any module imported with this one) under
`@SAMPLERS.register("name")`. `InferenceConfig.sampler` and the command lines' `--sampler`
accept exactly the registered names.

Checkpoints keep the full scheduler configs they sample with (`scheduler_configs`, written by
`CoTDiffusionPolicy.save_pretrained` as samplers.json) and `make_scheduler` builds from such a
saved config, so a later change of the settings here does not change how an old checkpoint
samples. Checkpoints saved before that get `LEGACY_SETTINGS`, the settings of that time.

Nothing heavy is imported here (configs and command lines read the registry); diffusers is
imported when a scheduler is built.
"""

from __future__ import annotations

import json
from typing import TYPE_CHECKING, Any, ClassVar, Mapping

from agents.registry import Registry

if TYPE_CHECKING:
    from agents.config import PlannerConfig

SAMPLERS = Registry("sampler")
#: The fields of a scheduler config that must equal the planner's (its training noise schedule).
NOISE_SCHEDULE_FIELDS = ("num_train_timesteps", "beta_schedule", "prediction_type")


class Sampler:
    """A registered sampler: the diffusers scheduler class (by name), its settings beyond the
    planner's noise schedule, and the step count `agents.sampling.sample` uses when given none."""

    scheduler_class: ClassVar[str]
    default_steps: ClassVar[int]
    settings: ClassVar[Mapping[str, Any]]


@SAMPLERS.register("ddim")
class DDIM(Sampler):
    scheduler_class = "DDIMScheduler"
    default_steps = 50  # the paper's
    # "trailing" starts at t = T-1, the noise level x_T is drawn at (Lin et al., WACV 2024, "Common
    # diffusion noise schedules and sample steps are flawed"); it also measured better here.
    settings = {"clip_sample": True, "clip_sample_range": 1.0, "timestep_spacing": "trailing"}


@SAMPLERS.register("dpm++")
class DPMSolverPlusPlus(Sampler):
    scheduler_class = "DPMSolverMultistepScheduler"
    default_steps = 20
    # DPM-Solver has no plain clipping; thresholding at ratio 1.0 with max value 1.0 is exactly
    # clamping x_0 to [-1, 1].
    settings = {"algorithm_type": "dpmsolver++", "solver_order": 2, "thresholding": True,
                "dynamic_thresholding_ratio": 1.0, "sample_max_value": 1.0}


#: What `make_scheduler` built before checkpoints kept their scheduler configs: the settings a
#: checkpoint without samplers.json was sampled with. Frozen: never follow later changes above.
LEGACY_SETTINGS: dict[str, dict[str, Any]] = {
    "ddim": {"_class_name": "DDIMScheduler", "clip_sample": True, "clip_sample_range": 1.0,
             "timestep_spacing": "trailing"},
    "dpm++": {"_class_name": "DPMSolverMultistepScheduler", "algorithm_type": "dpmsolver++", "solver_order": 2,
              "thresholding": True, "dynamic_thresholding_ratio": 1.0, "sample_max_value": 1.0},
}


def get_sampler(name: str) -> type[Sampler]:
    """The registered sampler `name`; an unknown name raises a ValueError listing the registered ones."""
    return SAMPLERS.get(name)


def noise_schedule(cfg: PlannerConfig) -> dict[str, Any]:
    return {name: getattr(cfg, name) for name in NOISE_SCHEDULE_FIELDS}


def scheduler_config(cfg: PlannerConfig, name: str) -> dict[str, Any]:
    """The full diffusers config (every field, `_class_name` included) of sampler `name` on the
    planner `cfg`'s noise schedule, as the settings here give it now: what a checkpoint saves."""
    sampler = get_sampler(name)
    scheduler = _scheduler_class(sampler.scheduler_class)(**noise_schedule(cfg), **sampler.settings)
    return json.loads(scheduler.to_json_string())


def scheduler_configs(cfg: PlannerConfig) -> dict[str, dict[str, Any]]:
    """{sampler name: `scheduler_config`} of every registered sampler."""
    return {name: scheduler_config(cfg, name) for name in SAMPLERS}


def legacy_scheduler_configs(cfg: PlannerConfig) -> dict[str, dict[str, Any]]:
    """{sampler name: config} that a checkpoint saved without scheduler configs was sampled with."""
    return {name: {**settings, **noise_schedule(cfg)} for name, settings in LEGACY_SETTINGS.items()}


def check_scheduler_config(config: Mapping[str, Any], cfg: PlannerConfig, where: str) -> None:
    """Raise a ValueError (naming `where`) if a saved scheduler config is not one this module can
    build, or its noise schedule is not the planner's."""
    if not isinstance(config, Mapping) or "_class_name" not in config:
        raise ValueError(f"{where}: a scheduler config must be a dict with a '_class_name', got {config!r}")
    _scheduler_class(config["_class_name"])
    wrong = {k: (config.get(k), v) for k, v in noise_schedule(cfg).items() if config.get(k) != v}
    if wrong:
        raise ValueError(f"{where}: the scheduler's noise schedule differs from the planner's (saved, planner): "
                         f"{wrong}")


def make_scheduler(cfg: PlannerConfig, name: str, config: Mapping[str, Any] | None = None):
    """A fresh (stateful) scheduler of sampler `name`: from `config` (a saved `scheduler_config`)
    when given, else from the settings here on the planner's noise schedule."""
    get_sampler(name)
    config = scheduler_config(cfg, name) if config is None else config
    check_scheduler_config(config, cfg, f"sampler {name!r}")
    return _scheduler_class(config["_class_name"]).from_config(dict(config))


def _scheduler_class(class_name: str):
    import diffusers  # here, not at the top: the registry loads without it

    cls = getattr(diffusers, str(class_name), None)
    if not (isinstance(cls, type) and issubclass(cls, diffusers.SchedulerMixin)):
        raise ValueError(f"{class_name!r} is not a diffusers scheduler class")
    return cls


__all__ = ["SAMPLERS", "Sampler", "DDIM", "DPMSolverPlusPlus", "LEGACY_SETTINGS", "NOISE_SCHEDULE_FIELDS",
           "get_sampler", "noise_schedule", "scheduler_config", "scheduler_configs", "legacy_scheduler_configs",
           "check_scheduler_config", "make_scheduler"]
