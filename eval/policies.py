"""The policies the closed-loop runner evaluates, all behind one small interface:

    agent.reset(env, seed)      # a new episode (the env has just been reset)
    agent.act(env) -> dict | None   # the next primitive action, or None: "the chain is done"
    agent.last_subgoal          # uint8 (V, 3, H, W) subgoal image the action aims at, or None
    agent.subgoals              # subgoal images generated this episode

`env` is the task env behind `PrimitiveActionWrapper` (`tasks.oracle.make_task_env`); an agent
reads only what a real robot would have (the rendered views, the prompt) except the oracle
parts, which read the privileged task state by design.

Kinds (`PolicySpec.kind`), registered in `POLICY_KINDS` (a `PolicyKind` subclass each: whether
it needs a training run, its label, how its agent is built; the command lines' `--policy`
choices are the registered names):

- `cotd`: a trained run (`RUN` or `RUN/policy`), loaded through the method it was trained with
  (RUN/data.json, `agents.methods`); for CoTDiffusion the planner draws the next subgoal from the
  current observation, the low-level head acts towards it, the progress head stops the chain
  (`agents.policy.CoTDiffusionPolicy.act`).
- `oracle-subgoal`: the upper bound of a low-level head. The subgoal is the oracle's next
  keyframe: the task's oracle primitive executed in a twin env set to the same state, rendered
  there (the evaluated env is not touched). With `low_level="learned"` the run's low-level head
  maps (observation, subgoal) to the action; with `low_level="oracle"` the oracle's own
  primitive is executed (a check of the loop itself: it must solve what the oracle solves).
- `random`: a uniformly random primitive in the workspace (positions and yaws), never done:
  the lower bound.

Adding a kind: a `PolicyKind` subclass under `@POLICY_KINDS.register("name")` (and its `Agent`).
"""

from __future__ import annotations

import abc
import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch

from safetensors import safe_open

from agents.registry import Registry
from agents.runs import run_manifest, run_method, trained_policy_dir
from cotd_maniskill.asset_styles import DEFAULT_PROMPT_ASSETS, LEGACY_PROMPT_ASSETS
from eval.interface import observe, prompt_sample, to_primitive

POLICY_KINDS = Registry("policy kind")
LOW_LEVELS = ("learned", "oracle")


class PolicyError(ValueError):
    """A policy that cannot be built (bad kind, no checkpoint, ...)."""


@dataclass(frozen=True)
class PolicySpec:
    """A picklable description of a policy; each worker builds its own (`make_agent`).

    run: a training run directory (RUN, with RUN/policy) or a policy directory itself.
    sampler / sampling_steps / guidance_scale / subgoal_from / done_from: override the checkpoint's
    inference settings (`subgoal_from="draft"`: the subgoal drafted from the grounding maps, no
    planner; `done_from="never"`: the loop never stops itself, the episode ends at the task's
    success or failure or its budget).
    name: the label in tables and plots (default: derived from kind and run)."""

    kind: str
    run: str | None = None
    low_level: str = "learned"
    sampler: str | None = None
    sampling_steps: int | None = None
    guidance_scale: float | None = None
    subgoal_from: str | None = None
    done_from: str | None = None
    device: str = "cpu"
    name: str | None = None

    def __post_init__(self):
        if self.kind not in POLICY_KINDS:
            raise PolicyError(f"unknown policy kind {self.kind!r}; valid: {list(POLICY_KINDS)}")
        if self.low_level not in LOW_LEVELS:
            raise PolicyError(f"unknown low_level {self.low_level!r}; valid: {list(LOW_LEVELS)}")
        if self.kind_class.needs_run(self.low_level) and not self.run:
            raise PolicyError(f"policy {self.kind!r} (low_level {self.low_level!r}) needs a run directory")
        if self.run:
            from agents.methods import get_method  # torch, diffusers, transformers: only when a run is given

            # fails early, in the parent process, with the reason
            check_checkpoint(policy_dir(self.run), get_method(run_method(self.run)).config_class)

    @property
    def kind_class(self) -> type["PolicyKind"]:
        return POLICY_KINDS.get(self.kind)

    @property
    def label(self) -> str:
        return self.name or self.kind_class.label(self)

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "label": self.label}


def acting_mark(subgoal_from: str | None, done_from: str | None = None) -> str:
    """What a label adds for a run acting otherwise than its checkpoint says: "[draft]" (other
    subgoals than its planner's), "[done:never]" (another done source), "[draft,done:never]"."""
    marks = ([] if subgoal_from in (None, "planner") else [subgoal_from]) + \
        ([] if done_from is None else [f"done:{done_from}"])
    return f"[{','.join(marks)}]" if marks else ""


def check_checkpoint(path: Path, config_class=None) -> Path:
    """Refuse a damaged policy directory before any episode runs, naming the file: a config.json
    that is not a JSON object (or, given the method's `config_class`, not one this code reads: a
    field it does not know, a value it refuses), a model.safetensors whose header cannot be read
    (a truncated copy), so that a broken run is never scored as a policy that tried and failed."""
    config = path / "config.json"
    try:
        if not isinstance(json.loads(config.read_text()), dict):
            raise ValueError("not a JSON object")
    except (ValueError, UnicodeDecodeError) as err:
        raise PolicyError(f"{config}: not a readable policy config ({err})") from None
    if config_class is not None:
        try:
            config_class.load(config)
        except (ValueError, TypeError) as err:
            raise PolicyError(f"{config}: a config this code cannot read ({err})") from None
    weights = path / "model.safetensors"
    try:
        with safe_open(str(weights), framework="numpy") as f:
            f.keys()
    except Exception as err:  # safetensors raises its own SafetensorError for any bad header
        raise PolicyError(f"{weights}: damaged weights file ({type(err).__name__}: {err})") from None
    return path


def policy_dir(run: str | Path) -> Path:
    """RUN/policy (or RUN itself when it is a policy directory); a clear error otherwise."""
    try:
        return trained_policy_dir(run)
    except FileNotFoundError as err:
        raise PolicyError(str(err)) from None


def training_seeds(run: str | Path) -> dict[str, dict[str, list[int]]] | None:
    """{task: {level: seeds}} a run was trained on (RUN/data.json), or None if it has no record."""
    manifest = run_manifest(run)
    return None if manifest is None else manifest["seeds"]


def load_run_policy(spec: PolicySpec):
    """The trained policy of `spec.run`, loaded by the method it was trained with, with the
    spec's inference overrides, in eval mode."""
    from agents.methods import get_method  # torch, diffusers, transformers: only when a run is loaded

    policy = get_method(run_method(spec.run)).load(policy_dir(spec.run), device=spec.device)
    overrides = {}
    if spec.sampler is not None:
        overrides["inference.sampler"] = spec.sampler
    if spec.sampling_steps is not None:
        overrides["inference.sampling_steps"] = spec.sampling_steps
    if spec.guidance_scale is not None:
        overrides["planner.guidance_scale"] = spec.guidance_scale
    if spec.subgoal_from is not None:
        overrides["inference.subgoal_from"] = spec.subgoal_from
    if spec.done_from is not None:
        overrides["inference.done_from"] = spec.done_from
    if overrides:
        policy.cfg = policy.cfg.with_overrides(**overrides)
    policy.eval()
    return policy


def make_agent(spec: PolicySpec, make_env) -> "Agent":
    """Build the agent of `spec`. `make_env()` builds a fresh task env like the evaluated one
    (the oracle-subgoal agent's twin)."""
    return spec.kind_class.make_agent(spec, make_env)


def image_spec(spec: PolicySpec) -> tuple[int | None, tuple[str, ...]]:
    """(image size, views) the policy needs, from its checkpoint's config (None: any)."""
    if not spec.run:
        return None, ("front", "top")
    cfg = json.loads((policy_dir(spec.run) / "config.json").read_text())
    return int(cfg["data"]["image_size"]), tuple(cfg["data"]["views"])


def prompt_assets_of(spec: PolicySpec) -> str:
    """How the policy's prompts must be rendered: its training data's prompt asset style (from
    its checkpoint's config; "scene-scale" for configs saved before the field), the default for
    policies without a checkpoint."""
    if not spec.run:
        return DEFAULT_PROMPT_ASSETS
    cfg = json.loads((policy_dir(spec.run) / "config.json").read_text())
    return str(cfg["data"].get("prompt_assets", LEGACY_PROMPT_ASSETS))


class Agent(abc.ABC):
    """Base class: see the module docstring."""

    views: tuple[str, ...] = ("front", "top")

    def __init__(self):
        self.last_subgoal: torch.Tensor | None = None
        self.subgoals: list[torch.Tensor] = []
        self.last_info: dict[str, Any] = {}

    def reset(self, env, seed: int) -> None:
        self.last_subgoal, self.subgoals, self.last_info = None, [], {}

    @abc.abstractmethod
    def act(self, env) -> dict | None:
        """The next primitive action dict, or None when the chain is done."""


class RandomAgent(Agent):
    """A uniformly random primitive in the workspace; never says done."""

    def reset(self, env, seed: int) -> None:
        super().reset(env, seed)
        self.rng = np.random.default_rng([int(seed), 7])
        ws = env.unwrapped.workspace
        self.low, self.high = np.asarray(ws.low, dtype=np.float64), np.asarray(ws.high, dtype=np.float64)

    def act(self, env) -> dict:
        p0, p1 = (self.rng.uniform(self.low, self.high) for _ in range(2))
        y0, y1 = self.rng.uniform(-np.pi, np.pi, size=2)
        return to_primitive([p0[0], p0[1], y0, p1[0], p1[1], y1])


class CoTDiffusionAgent(Agent):
    """A trained CoTDiffusionPolicy in the closed loop (see `agents.policy.CoTDiffusionPolicy.act`)."""

    def __init__(self, policy):
        super().__init__()
        self.policy = policy
        self.views = tuple(policy.cfg.data.views)

    def reset(self, env, seed: int) -> None:
        super().reset(env, seed)
        base = env.unwrapped
        self.policy.reset(prompt_sample(base, self.views), self._observe(base), seed=seed)

    def _observe(self, base) -> dict:
        obs = observe(base, self.views)
        if getattr(self.policy, "reads_subprompts", False):  # privileged: SuSIE + sub-prompts
            obs["subprompt"] = base.subprompt()
        return obs

    def act(self, env) -> dict | None:
        action = self.policy.act(self._observe(env.unwrapped))
        self.last_info = dict(self.policy.last_info)
        if action is None:
            return None
        if self.policy.last_subgoal is not None:  # an end-to-end method draws none
            self.last_subgoal = self.policy.last_subgoal.cpu()
            self.subgoals.append(self.last_subgoal)
        return to_primitive(action)


class OracleSubgoalAgent(Agent):
    """The oracle's next keyframe as the subgoal; the learned low-level head (or the oracle's
    own primitive, `low_level=None`) acts towards it, away from the picks that already failed on
    the scene as it is (`agents.low_level.FailedPicks`). The keyframe is made in `twin`, an env of
    the same task, level and size, reset with the same seed and set to the evaluated env's state."""

    def __init__(self, twin, low_level_policy=None):
        super().__init__()
        self.twin = twin
        self.policy = low_level_policy
        if low_level_policy is not None:
            from agents.low_level import FailedPicks  # torch models: only when a run is loaded

            self.views = tuple(low_level_policy.cfg.data.views)
            self.failed_picks = FailedPicks(low_level_policy.low_level.cfg.top_view_index)

    def reset(self, env, seed: int) -> None:
        super().reset(env, seed)
        self.twin.reset(seed=seed)
        device = self.policy.device if self.policy is not None else "cpu"
        self.generator = torch.Generator(device=device).manual_seed(int(seed))
        if self.policy is not None:
            self.failed_picks.reset()

    def act(self, env) -> dict | None:
        base = env.unwrapped
        oracle = base.oracle_action()
        self.last_info = {"oracle_done": oracle is None}
        if oracle is None:
            return None
        twin = self.twin.unwrapped
        twin.set_state_dict(base.get_state_dict())
        _, _, _, _, info = self.twin.step(oracle)
        self.last_info["oracle_primitive"] = info["primitive"]
        self.last_subgoal = observe(twin, self.views)["rgb"]
        self.subgoals.append(self.last_subgoal)
        if self.policy is None:
            return oracle
        obs = observe(base, self.views)
        device = self.policy.device
        ee = torch.tensor([obs["end_effector"]], device=device)
        self.failed_picks.observe(obs["rgb"])
        with torch.no_grad():
            action = self.policy.low_level.act(obs["rgb"][None].to(device), self.last_subgoal[None].to(device), ee,
                                               generator=self.generator, failed_picks=self.failed_picks.tensor(device))
        self.failed_picks.acted(obs["rgb"], action[0])
        return to_primitive(action[0].float().cpu().numpy())


# ---------------------------------------------------------------------------------- the kinds
class PolicyKind(abc.ABC):
    """A kind of policy the runner evaluates (see the module docstring), registered by name in
    `POLICY_KINDS`. `summary` is its --help line; `line_style` and `legend_note` draw it in plots."""

    summary: ClassVar[str]
    #: True: the kind is the trained runs themselves, one policy per --run, the sampler overrides
    #: apply; False: a reference policy, added once when --policy names it.
    evaluates_runs: ClassVar[bool] = False
    #: Whether `PolicySpec.low_level` chooses something for this kind (else it stays "learned").
    takes_low_level: ClassVar[bool] = False
    line_style: ClassVar[str] = "-"
    legend_note: ClassVar[str] = ""

    @classmethod
    def needs_run(cls, low_level: str) -> bool:
        """Whether a spec of this kind with this `low_level` needs a training run."""
        return cls.evaluates_runs

    @classmethod
    @abc.abstractmethod
    def label(cls, spec: PolicySpec) -> str:
        """The spec's name in records, tables and plots (when it has no `name`)."""

    @classmethod
    @abc.abstractmethod
    def make_agent(cls, spec: PolicySpec, make_env) -> Agent:
        """The spec's agent; `make_env()` builds a fresh env like the evaluated one."""


@POLICY_KINDS.register("cotd")
class TrainedRunKind(PolicyKind):
    summary = "the --run runs (always evaluated when given), each loaded through its training method"
    evaluates_runs = True

    @classmethod
    def label(cls, spec: PolicySpec) -> str:
        # the method it was trained with, the run, and how it acts where not as its checkpoint says
        return f"{run_method(spec.run)}:{Path(spec.run).name}{acting_mark(spec.subgoal_from, spec.done_from)}"

    @classmethod
    def make_agent(cls, spec: PolicySpec, make_env) -> Agent:
        return CoTDiffusionAgent(load_run_policy(spec))


@POLICY_KINDS.register("oracle-subgoal")
class OracleSubgoalKind(PolicyKind):
    summary = ("the upper bound: oracle keyframes as subgoals, acted on by the first run's low-level head "
               "(or, with --low-level oracle, by the oracle's own primitive: no run needed)")
    takes_low_level = True
    line_style = "--"
    legend_note = "upper bound"

    @classmethod
    def needs_run(cls, low_level: str) -> bool:
        return low_level == "learned"

    @classmethod
    def label(cls, spec: PolicySpec) -> str:
        return f"{spec.kind}+oracle" if spec.low_level == "oracle" else f"{spec.kind}+{Path(spec.run).name}"

    @classmethod
    def make_agent(cls, spec: PolicySpec, make_env) -> Agent:
        learned = load_run_policy(spec) if spec.low_level == "learned" else None
        return OracleSubgoalAgent(make_env(), learned)


@POLICY_KINDS.register("random")
class RandomKind(PolicyKind):
    summary = "the lower bound: uniformly random primitives, never done"
    line_style = ":"

    @classmethod
    def label(cls, spec: PolicySpec) -> str:
        return spec.kind

    @classmethod
    def make_agent(cls, spec: PolicySpec, make_env) -> Agent:
        return RandomAgent()


__all__ = ["POLICY_KINDS", "LOW_LEVELS", "PolicyError", "PolicySpec", "PolicyKind", "policy_dir", "training_seeds",
           "load_run_policy", "make_agent", "image_spec", "prompt_assets_of", "Agent", "RandomAgent", "CoTDiffusionAgent",
           "OracleSubgoalAgent"]
