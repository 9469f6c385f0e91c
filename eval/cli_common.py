"""What the evaluation commands (`eval.benchmark`, `eval.horizon_sweep`, `eval.media`) share:
the policy arguments, the list of policies they name, and the statistics of success.

Policies from the command line (`policy_specs`), of the kinds registered in
`eval.policies.POLICY_KINDS`: every `--run` is a `cotd` policy; each other kind named with
`--policy` is added once (once per `--low-level` for a kind that takes one), in registration
order: `oracle-subgoal` (the upper bound: oracle keyframes as subgoals, acted on by the FIRST
run's learned low-level head, or by the oracle's own primitive with `--low-level oracle`, which
needs no run), `random` (the lower bound). Several runs of one method and config (`recipe_key`)
form one group, "cotd (N runs)", whose success is the mean ± std over the runs (several training
seeds); runs of one method in several configs make one group per config, each named after its
first run ("cotd:run-a (2 runs)").

Statistics (`success_stats`, `aggregate`), per (group, task, level, size):

- one policy: success = mean of the per-episode successes (0/1) over the evaluation episodes;
  std = their population std (ddof 0), sqrt(p (1 - p)); se = the binomial standard error
  sqrt(p (1 - p) / n); a 95% Wilson score interval on successes / episodes;
- several runs: each run's success rate over its episodes; success = the mean of those rates,
  std = their sample std (ddof 1) and se = std too (the error bar of a plot); the Wilson interval
  is then on the pooled episodes of all runs;
- mean primitives (steps used, errored episodes left out), mean oracle horizon, episodes/min per
  worker = 60 / mean episode wall seconds (the env build of a worker is not counted), errors.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections import Counter, defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np

from agents.runs import TRAINED_STEPS, run_method, trained_steps
from agents.config import DONE_SOURCES, SUBGOAL_SOURCES
from agents.samplers import SAMPLERS
from eval.policies import (LOW_LEVELS, POLICY_KINDS, PolicyError, PolicySpec, image_spec, policy_dir,
                           acting_mark)
from eval.runner import DEFAULT_EVAL_SEED, LEVELS, SeedOverlapError, check_seeds, check_setting

#: z of a two-sided 95% interval.
Z95 = 1.959963984540054


# ---------------------------------------------------------------------------------- argparse
class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """The module docstring verbatim (it holds the examples)."""


def parser(prog: str, doc: str | None) -> argparse.ArgumentParser:
    return argparse.ArgumentParser(prog=prog, description=doc, formatter_class=HelpFormatter)


def add_policy_args(p: argparse.ArgumentParser, default_kinds: Sequence[str], run_default: str | None = None) -> None:
    """--run, --policy, --low-level, --sampler, --sampling-steps, --subgoal-from, --done-from,
    --camera-size. `run_default`: what the command takes without --run, for its help."""
    g = p.add_argument_group("policies")
    g.add_argument("--run", action="extend", nargs="+", default=[], metavar="RUN",
                   help="training run directories (RUN/policy holds the checkpoint); each is a cotd policy, "
                        "several runs of one config (training seeds) are aggregated as mean ± std over runs; "
                        "repeat or list several" + (f"; default: {run_default}" if run_default else ""))
    g.add_argument("--policy", nargs="+", choices=POLICY_KINDS.names(), default=list(default_kinds), metavar="KIND",
                   help=f"policy kinds {list(POLICY_KINDS)} (default {' '.join(default_kinds)}): " +
                        "; ".join(f"{name} = {POLICY_KINDS.get(name).summary}" for name in POLICY_KINDS))
    g.add_argument("--low-level", nargs="+", choices=LOW_LEVELS, default=["learned"], metavar="HEAD",
                   help="low-level of oracle-subgoal: learned (the first run's head) and/or oracle (the "
                        "oracle's own primitive: a check of the loop, needs no run); default learned")
    g.add_argument("--sampler", default=None, choices=SAMPLERS.names(), help="override the runs' subgoal sampler")
    g.add_argument("--sampling-steps", type=int, default=None, help="override the runs' sampling steps")
    g.add_argument("--subgoal-from", default=None, choices=SUBGOAL_SOURCES,
                   help="override what the runs' low-level head is given: the planner's subgoal, or draft, the "
                        "subgoal drafted from the grounding maps with no planner (agents.drafts; the ablation)")
    g.add_argument("--done-from", default=None, choices=DONE_SOURCES,
                   help="override which head ends the runs' closed loop: progress_head, grounding, or never (the "
                        "loop never stops itself; an episode ends at the task's success or failure or its budget)")
    g.add_argument("--camera-size", type=int, default=None,
                   help="render size of policies without a checkpoint (default: the first run's image size, "
                        "else 64); checkpointed policies render at their training size")


def add_episode_args(p: argparse.ArgumentParser, episodes_default: int | None = 50,
                     defaults_help: dict[str, str] | None = None) -> None:
    """--episodes, --seed, --workers, --out, --no-progress. `defaults_help` {"episodes" / "out":
    what the command takes when the flag is not given}: the flag is then optional (default None)
    and its help says so."""
    defaults_help = defaults_help or {}
    g = p.add_argument_group("episodes")
    if "episodes" in defaults_help:
        g.add_argument("--episodes", type=int, default=None,
                       help=f"evaluation episodes per setting: seeds FIRST .. FIRST+N-1 (default: "
                            f"{defaults_help['episodes']})")
    else:
        g.add_argument("--episodes", type=int, default=episodes_default, required=episodes_default is None,
                       help="evaluation episodes per setting: seeds FIRST .. FIRST+N-1"
                            + ("" if episodes_default is None else f" (default {episodes_default})"))
    g.add_argument("--seed", type=int, default=DEFAULT_EVAL_SEED,
                   help=f"FIRST evaluation seed (default {DEFAULT_EVAL_SEED}; must be disjoint from the runs' "
                        f"training seeds)")
    g.add_argument("--workers", type=int, default=1, help="worker processes, one env and agent each (default 1)")
    g.add_argument("--out", type=Path, required="out" not in defaults_help, default=None,
                   help="output directory (DIR/episodes.jsonl: a rerun resumes where it stopped)"
                        + (f"; default: {defaults_help['out']}" if "out" in defaults_help else ""))
    g.add_argument("--no-progress", action="store_true", help="no tqdm progress bars")


# ---------------------------------------------------------------------------------- policies
@dataclass(frozen=True)
class Policy:
    """A policy to evaluate and the group its results are reported under."""

    spec: PolicySpec
    group: str

    @property
    def label(self) -> str:
        return self.spec.label


def make_spec(**kwargs) -> PolicySpec:
    """`PolicySpec(**kwargs)`, its error completed with the command-line fix."""
    try:
        return PolicySpec(**kwargs)
    except PolicyError as err:
        name = kwargs.get("kind")
        kind = POLICY_KINDS.get(name) if name in POLICY_KINDS else None
        if kind is not None and not kind.evaluates_runs and not kwargs.get("run"):
            runless = [low for low in LOW_LEVELS if kind.takes_low_level and not kind.needs_run(low)]
            raise PolicyError(f"{err}: --policy {name} with --low-level {kwargs.get('low_level', 'learned')} uses "
                              f"the first --run; give a --run" +
                              "".join(f", or --low-level {low} (no run needed)" for low in runless)) from None
        raise


def planner_trained(run: str) -> bool:
    """False only for a run whose record says the stage its method acts with (`Method.acting_stage`:
    CoTDiffusion's planner) was never trained (a run that trained the low-level head alone);
    runs without the record count as trained."""
    from agents.methods import get_method  # torch and the models: only when runs are evaluated

    steps = trained_steps(policy_dir(run))
    return steps is None or steps.get(get_method(run_method(run)).acting_stage, 0) > 0


def alignment_trained(run: str) -> bool:
    """As `planner_trained`, for the alignment stage (the grounding maps that drafts are read off)."""
    steps = trained_steps(policy_dir(run))
    return steps is None or steps.get("align", 0) > 0


def recipe_key(run: str, method: str) -> str:
    """What two runs of `method` must share to count as training seeds of one config: their
    saved policy config as the method's config class reads it (so a field added since, absent
    from an older run's file, counts at its default), less the paths that name the run itself
    (the tokenizer's)."""
    from agents.methods import get_method  # torch and the models: only when runs are evaluated

    def strip(d):
        return {k: strip(v) if isinstance(v, dict) else v for k, v in d.items() if k != "tokenizer_path"}
    try:
        cfg = get_method(method).config_class.load(policy_dir(run) / "config.json").to_dict()
        return json.dumps(strip(cfg), sort_keys=True)
    except (OSError, ValueError, TypeError):
        return run  # unreadable: a group of its own, and `make_spec` then names the file


def policy_specs(runs: Sequence[str], kinds: Sequence[str], low_levels: Sequence[str] = ("learned",),
                 sampler: str | None = None, sampling_steps: int | None = None,
                 subgoal_from: str | None = None, done_from: str | None = None) -> list[Policy]:
    """The policies named on a command line (see the module docstring). A run without a
    checkpoint raises `PolicyError` (from `policy_dir`), before anything runs."""
    runs = [str(r) for r in runs]
    for run in runs:
        policy_dir(run)
    kinds = list(dict.fromkeys(kinds))
    if len(set(Path(r).name for r in runs)) != len(runs):
        raise PolicyError(f"runs must have distinct directory names (their labels): {runs}")
    out: list[Policy] = []
    for name in POLICY_KINDS:
        kind = POLICY_KINDS.get(name)
        if kind.evaluates_runs:
            # drafted subgoals need the alignment stage and the head, not the planner
            planned = [r for r in runs if (alignment_trained(r) if subgoal_from == "draft" else planner_trained(r))]
            for r in sorted(set(runs) - set(planned)):
                print(f"{r}: its planner was never trained (policy/{TRAINED_STEPS}): not evaluated as {name} "
                      f"(--subgoal-from draft needs only the alignment stage); its low-level head still serves "
                      f"--policy oracle-subgoal", file=sys.stderr)
            # the runs of one method and config (training seeds) form one group: a row "cotd (3 runs)";
            # where one method comes in several configs, each group is named after its first run
            by_recipe: dict[tuple[str, str], list[str]] = {}
            for r in planned:
                method = run_method(r)
                by_recipe.setdefault((method, recipe_key(r, method)), []).append(r)
            recipes_of = Counter(method for method, _ in by_recipe)
            for (method, _), recipe_runs in by_recipe.items():
                trained = [make_spec(kind=name, run=r, sampler=sampler, sampling_steps=sampling_steps,
                                     subgoal_from=subgoal_from, done_from=done_from)
                           for r in recipe_runs]
                named = method if recipes_of[method] == 1 else f"{method}:{Path(recipe_runs[0]).name}"
                group = f"{named}{acting_mark(subgoal_from, done_from)} ({len(trained)} runs)" if len(trained) > 1 else None
                out += [Policy(s, group or s.label) for s in trained]
        elif name in kinds:
            for low in dict.fromkeys(low_levels if kind.takes_low_level else ("learned",)):
                s = make_spec(kind=name, run=runs[0] if runs and kind.needs_run(low) else None, low_level=low)
                out.append(Policy(s, s.label))
    if not out:
        others = " / ".join(n for n in POLICY_KINDS if not POLICY_KINDS.get(n).evaluates_runs)
        raise PolicyError(f"no policy to evaluate: give --run RUN (cotd) and/or --policy {others}")
    return out


def camera_size_for(spec: PolicySpec, policies: Sequence[Policy], camera_size: int | None) -> int | None:
    """The camera size to evaluate `spec` at: its checkpoint's (None lets the runner read it), or
    `camera_size`, or the first checkpointed policy's image size (so baselines see the same
    images), or None (the runner's 64)."""
    if spec.run:
        return camera_size
    if camera_size is not None:
        return camera_size
    for p in policies:
        if p.spec.run:
            return image_spec(p.spec)[0]
    return None


def check_all(policies: Sequence[Policy], settings: Iterable[tuple[str, str, int | None]],
              seeds: Sequence[int]) -> list[tuple[str, str, int | None]]:
    """Every (task, level, size) validated (clear errors) and every run's seeds checked held
    out, before any episode runs; returns the settings with canonical task ids."""
    checked = [check_setting(t, lv, s) for t, lv, s in settings]
    for p in policies:
        for task in dict.fromkeys(t for t, _, _ in checked):
            check_seeds(p.spec, task, seeds)
    return checked


def run_cli(main: Callable[[Sequence[str] | None], Any], argv: Sequence[str] | None = None) -> int:
    """`main(argv)` as a command: a bad task, level, size, run or seed prints `error: ...` (exit 2)."""
    try:
        main(argv)
    except (PolicyError, SeedOverlapError, ValueError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


# ---------------------------------------------------------------------------------- statistics
def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion (nan, nan for n = 0)."""
    if n <= 0:
        return float("nan"), float("nan")
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    lo = 0.0 if successes == 0 else max(0.0, centre - half)  # exact at the ends (no rounding residue)
    hi = 1.0 if successes == n else min(1.0, centre + half)
    return lo, hi


def success_stats(successes: Sequence[bool | int]) -> dict[str, Any]:
    """Mean, population std, binomial standard error and 95% Wilson interval of 0/1 outcomes."""
    x = np.asarray([float(bool(s)) for s in successes])
    n, k = len(x), int(x.sum())
    if n == 0:
        nan = float("nan")
        return {"episodes": 0, "successes": 0, "success": nan, "std": nan, "se": nan, "wilson_low": nan,
                "wilson_high": nan}
    p = k / n
    lo, hi = wilson_interval(k, n)
    return {"episodes": n, "successes": k, "success": p, "std": float(x.std()), "se": math.sqrt(p * (1 - p) / n),
            "wilson_low": lo, "wilson_high": hi}


def _mean(values: Iterable[Any]) -> float:
    v = [float(x) for x in values if x is not None]
    return float(np.mean(v)) if v else float("nan")


def aggregate(records: Sequence[Mapping[str, Any]], groups: Mapping[str, str] | None = None,
              kinds: Mapping[str, str] | None = None) -> list[dict[str, Any]]:
    """One row per (group, task, level, size) of episode records (see the module docstring).

    groups: {policy label: group name}; a label not in it is its own group. A group of several
    labels (runs) is reported as mean ± std over the labels' success rates.
    kinds: {group: policy kind}, copied into the rows."""
    groups = dict(groups or {})
    by: dict[tuple, dict[str, list]] = defaultdict(lambda: defaultdict(list))
    for r in records:
        g = groups.get(r["policy"], r["policy"])
        by[(g, r["task"], r["level"], r["size"])][r["policy"]].append(r)
    rows = []
    for (g, task, level, size), per_label in by.items():
        recs = [r for rs in per_label.values() for r in rs]
        pooled = success_stats([r["success"] for r in recs])
        row: dict[str, Any] = {"policy": g, "kind": (kinds or {}).get(g), "runs": len(per_label),
                               "labels": sorted(per_label), "task": task, "level": level, "size": size}
        if len(per_label) == 1:
            row.update(pooled, std_over="episodes")
        else:
            rates = {lab: success_stats([r["success"] for r in rs])["success"] for lab, rs in per_label.items()}
            v = np.asarray(list(rates.values()))
            std = float(v.std(ddof=1))
            row.update(pooled, success=float(v.mean()), std=std, se=std, std_over="runs",
                       per_run={k: rates[k] for k in sorted(rates)})
        secs = [r["seconds"] for r in recs if r.get("seconds") is not None]
        done = [r for r in recs if r.get("primitives") and r.get("executed") is not None]
        row.update(mean_primitives=_mean(r.get("primitives") for r in recs),
                   # the share of the primitives tried that the motion planner executed (reachable, grasped)
                   executed=sum(r["executed"] for r in done) / sum(r["primitives"] for r in done) if done
                   else float("nan"),
                   mean_horizon=_mean(r.get("horizon") for r in recs),
                   episodes_per_min_per_worker=60.0 / float(np.mean(secs)) if secs and np.mean(secs) > 0
                   else float("nan"),
                   errors=sum(r.get("error") is not None for r in recs))
        if row["errors"] == len(recs):  # nothing was measured: no rate, not a 0 % that reads as one
            row.update({k: float("nan") for k in ("success", "std", "se", "wilson_low", "wilson_high")},
                       successes=None)
        rows.append(row)
    return rows


def json_safe(x: Any) -> Any:
    """`x` with NaN and infinite floats as None (strict JSON) and paths / numpy scalars as plain values."""
    if isinstance(x, dict):
        return {str(k): json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_safe(v) for v in x]
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, Path):
        return str(x)
    return x


def fmt_pct(x: float, digits: int = 1) -> str:
    return "n/a" if x is None or not np.isfinite(x) else f"{100 * x:.{digits}f}"


__all__ = ["Z95", "HelpFormatter", "parser", "add_policy_args", "add_episode_args", "Policy", "policy_specs",
           "make_spec", "camera_size_for", "check_all", "run_cli", "wilson_interval", "success_stats", "aggregate", "json_safe",
           "fmt_pct", "LEVELS"]
