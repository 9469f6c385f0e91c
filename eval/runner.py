"""The closed-loop runner: a policy in a task env, episode after episode, one JSON line each.

    from eval.policies import PolicySpec
    from eval.runner import run_episodes
    records = run_episodes(PolicySpec("cotd", run="runs/small"), "reasoning", "L1", size=None,
                           seeds=range(1_000_000, 1_000_050), workers=2, out="eval/pick-L1.jsonl")

An episode: reset the env with the seed, give the agent the prompt and the first observation,
then step one primitive at a time until the task succeeds, fails (a latched failure, e.g. a
wrong container visited), the primitive budget is spent (`max_primitives`), or the agent says
the chain is done (`act` returns None). Success is the env's own `success` at that point.

A record (`EPISODE_FIELDS`): policy, task, level, size, seed, success, failure (None, or why:
"task failed: fail_...", "primitive budget N spent", "policy said done before success",
"error: ..."), primitives (steps used), executed (primitives that executed), subgoals
(generated), horizon (the oracle's keyframes for this episode), budget, seconds (wall), policy_s
(time inside the agent), error (the traceback's last lines, or None). An exception in an
episode is recorded as a failed episode and the run goes on (the env is rebuilt).

Seeds must be disjoint from every seed the run was trained on (RUN/data.json, any level of the
task): an overlap is refused (`SeedOverlapError`). Results are appended to `out` as they
arrive, and a rerun with the same `out` skips the (policy, task, level, size, seed) already
there, so an interrupted evaluation resumes. Workers are spawned processes, each with its own
env (and agent), at one torch thread each.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import time
import warnings
import traceback
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np
from tqdm.auto import tqdm

from cotd_maniskill.asset_styles import DEFAULT_PROMPT_ASSETS
from eval.interface import from_primitive, observe
from eval.policies import PolicySpec, image_spec, make_agent, prompt_assets_of, training_seeds

EPISODE_FIELDS = ("policy", "task", "level", "size", "seed", "success", "failure", "primitives", "executed",
                  "subgoals", "horizon", "budget", "seconds", "policy_s", "error")
LEVELS = ("train", "L1", "L2", "L3")
#: The first evaluation seed by default: far above the seeds demonstrations are made from.
DEFAULT_EVAL_SEED = 1_000_000


class SeedOverlapError(ValueError):
    """Evaluation seeds that the policy was trained on."""


@dataclass(frozen=True)
class EvalSetting:
    task: str
    level: str
    size: int | None
    camera_size: int
    prompt_assets: str = DEFAULT_PROMPT_ASSETS  # as the policy's training data framed them

    def make_env(self):
        import tasks  # noqa: F401  (registers the packs)
        from tasks.oracle import make_task_env

        return make_task_env(self.task, level=self.level, size=self.size, camera_size=self.camera_size,
                             obs_mode="none", sim_backend="physx_cpu", prompt_assets=self.prompt_assets)


def check_setting(task: str, level: str, size: int | None) -> tuple[str, str, int | None]:
    """(task id, level, size) validated: an unknown task or level lists the valid ones, a size
    out of the task's range says the range."""
    import tasks

    task = tasks.check_task_id(task)
    if level not in LEVELS:
        raise ValueError(f"unknown level {level!r}; valid: {list(LEVELS)}")
    tasks.TASKS[task].check_size(size)
    return task, level, size


def check_seeds(spec: PolicySpec, task: str, seeds: Sequence[int]) -> None:
    """Refuse evaluation seeds the policy was trained on (any level of this task)."""
    if not spec.run:
        return
    trained = training_seeds(spec.run)
    if trained is None:
        raise SeedOverlapError(f"{spec.run}: no data.json (the record of its training seeds, written by "
                               f"agents.train); cannot check that the evaluation seeds are held out")
    if trained and task not in trained:
        warnings.warn(f"{spec.run} was trained on {sorted(trained)}, never on {task}: its results there measure "
                      f"transfer to an unseen task", stacklevel=2)
    used = set()
    for seeds_of_level in trained.get(task, {}).values():
        used.update(seeds_of_level)
    overlap = sorted(used.intersection(int(s) for s in seeds))
    if overlap:
        raise SeedOverlapError(f"{len(overlap)} evaluation seeds of {task} were training seeds of {spec.run} "
                               f"(e.g. {overlap[:5]}); evaluate on held-out seeds (default from "
                               f"{DEFAULT_EVAL_SEED}: --seed)")


# ---------------------------------------------------------------------------------- one episode
def run_episode(env, agent, spec: PolicySpec, setting: EvalSetting, seed: int,
                on_step: Callable[[dict], None] | None = None) -> dict[str, Any]:
    """One closed-loop episode; returns its record. `on_step(frame)` (for recording) gets every
    observation: {"obs": uint8 (V, 3, H, W), "subgoal": the subgoal the agent drew for the next
    primitive or None, "action": that primitive (6 floats) or None, "info": the agent's
    last_info, "final": bool}, one before each primitive and one of the final scene
    (primitives + 1 frames)."""
    t0 = time.perf_counter()
    rec: dict[str, Any] = {"policy": spec.label, "task": setting.task, "level": setting.level, "size": setting.size,
                           "seed": int(seed), "success": False, "failure": None, "primitives": 0, "executed": 0,
                           "subgoals": 0, "horizon": None, "budget": None, "seconds": 0.0, "policy_s": 0.0,
                           "error": None}
    env.reset(seed=int(seed))
    base = env.unwrapped
    rec["horizon"], rec["budget"] = int(base.horizon), env.primitive_budget
    tp = time.perf_counter()
    agent.reset(env, int(seed))
    rec["policy_s"] += time.perf_counter() - tp
    info = base.get_info()
    while True:
        tp = time.perf_counter()
        action = agent.act(env)
        rec["policy_s"] += time.perf_counter() - tp
        rec["subgoals"] = len(agent.subgoals)
        if on_step is not None:
            on_step({"obs": observe(base, agent.views)["rgb"], "subgoal": agent.last_subgoal if action else None,
                     "action": None if action is None else from_primitive(action), "info": dict(agent.last_info),
                     "final": action is None})
        if action is None:
            rec["failure"] = None if bool(info["success"][0]) else "policy said done before success"
            break
        _, _, _, truncated, info = env.step(action)
        rec["primitives"] += 1
        rec["executed"] += int(bool(info["primitive"]["executed"]))
        if bool(info["success"][0]):
            break
        if "fail" in info and bool(info["fail"][0]):
            flags = [k for k, v in info.items() if k.startswith("fail_") and bool(np.asarray(v).reshape(-1)[0])]
            rec["failure"] = "task failed: " + (", ".join(flags) or "fail")
            break
        if bool(np.asarray(truncated).reshape(-1)[0]):
            rec["failure"] = f"primitive budget {env.primitive_budget} spent"
            break
    if on_step is not None and action is not None:  # ended by the env: the final scene too
        on_step({"obs": observe(base, agent.views)["rgb"], "subgoal": None, "action": None, "info": {},
                 "final": True})
    rec["success"] = bool(info["success"][0])
    rec["seconds"] = time.perf_counter() - t0
    return rec


# ---------------------------------------------------------------------------------- workers
WORKER: dict[str, Any] = {}


def init_worker(threads: int):
    """A spawned evaluation worker: `threads` torch threads, no env or agent yet."""
    import torch

    torch.set_num_threads(threads)
    WORKER.clear()


def _episode_job(spec: PolicySpec, setting: EvalSetting, seed: int) -> dict[str, Any]:
    """One episode in this process, with this process's env and agent (built on first use, and
    rebuilt after an episode raised)."""
    key = (spec, setting)
    t0 = time.perf_counter()
    try:
        if WORKER.get("key") != key:
            close_worker()
            env = setting.make_env()
            WORKER.update(key=key, env=env, agent=make_agent(spec, setting.make_env))
        return run_episode(WORKER["env"], WORKER["agent"], spec, setting, seed)
    except Exception as err:  # recorded, not fatal: the run goes on with a fresh env
        close_worker()
        tb = traceback.format_exc().strip().splitlines()
        return {"policy": spec.label, "task": setting.task, "level": setting.level, "size": setting.size,
                "seed": int(seed), "success": False, "failure": f"error: {type(err).__name__}: {err}",
                "primitives": None, "executed": None, "subgoals": None, "horizon": None, "budget": None,
                "seconds": time.perf_counter() - t0, "policy_s": None, "error": "\n".join(tb[-6:])}


def close_worker():
    """Close this process's env and the agent's twin env (if any)."""
    agent = WORKER.get("agent")
    for env in (WORKER.get("env"), getattr(agent, "twin", None)):
        if env is not None:
            try:
                env.close()
            except Exception:  # closing a broken env must not hide the episode's own error
                pass
    WORKER.clear()


# ---------------------------------------------------------------------------------- many episodes
def read_records(path: str | Path) -> list[dict[str, Any]]:
    """The records of a JSONL file (a torn last line, from a killed run, is ignored)."""
    path = Path(path)
    if not path.exists():
        return []
    out = []
    lines = path.read_text().splitlines()
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            if i == len(lines) - 1:
                continue
            raise ValueError(f"{path}: line {i + 1} is not JSON (a corrupt results file)") from None
    return out


def record_key(rec: dict[str, Any]) -> tuple:
    return rec["policy"], rec["task"], rec["level"], rec["size"], int(rec["seed"])


def run_episodes(spec: PolicySpec, task: str, level: str, size: int | None, seeds: Iterable[int], *,
                 workers: int = 1, out: str | Path | None = None, camera_size: int | None = None,
                 threads: int = 1, progress: bool = True) -> list[dict[str, Any]]:
    """Evaluate `spec` on the seeds; returns the records in seed order (those already in `out`
    included). See the module docstring."""
    task, level, size = check_setting(task, level, size)
    seeds = [int(s) for s in seeds]
    if len(set(seeds)) != len(seeds):
        raise ValueError("evaluation seeds repeat")
    check_seeds(spec, task, seeds)
    res, _ = image_spec(spec)
    if camera_size is not None and res is not None and camera_size != res:
        raise ValueError(f"camera_size {camera_size} differs from the policy's image size {res}")
    setting = EvalSetting(task, level, size, int(camera_size or res or 64), prompt_assets_of(spec))
    done: dict[tuple, dict] = {}
    if out is not None:
        done = {record_key(r): r for r in open_results(out)}
    todo = [s for s in seeds if (spec.label, task, level, size, s) not in done]
    records = {s: done[(spec.label, task, level, size, s)] for s in seeds if s not in todo}
    bar = tqdm(total=len(seeds), initial=len(records), desc=f"{spec.label} {task} {level} size {size}",
               unit="ep", disable=not progress, leave=False)

    def finish(rec):
        records[rec["seed"]] = rec
        append_result(out, rec)
        bar.update(1)
        bar.set_postfix(success=sum(r["success"] for r in records.values()))

    try:
        run_jobs(_episode_job, [(spec, setting, s) for s in todo], workers, threads, finish)
    finally:
        bar.close()
    return [records[s] for s in seeds]


def run_jobs(job: Callable, jobs: Sequence[tuple], workers: int, threads: int, finish: Callable[[Any], None]) -> None:
    """`finish(job(*args))` for every args of `jobs`: in this process (one worker or one job), or
    in `workers` spawned processes (`init_worker`), as they complete."""
    if workers <= 1 or len(jobs) <= 1:
        import torch

        before = torch.get_num_threads()
        torch.set_num_threads(threads)  # as in a worker: one thread is the fast setting on a busy CPU
        try:
            for args in jobs:
                finish(job(*args))
        finally:
            close_worker()
            torch.set_num_threads(before)
        return
    with ProcessPoolExecutor(min(workers, len(jobs)), mp_context=mp.get_context("spawn"), initializer=init_worker,
                             initargs=(threads,)) as pool:
        for fut in as_completed([pool.submit(job, *args) for args in jobs]):
            finish(fut.result())


def append_result(out: str | Path | None, rec: dict[str, Any]) -> None:
    """One record as a line of the results file `out` (nothing without one)."""
    if out is not None:
        with open(out, "a") as f:
            f.write(json.dumps(rec) + "\n")


def open_results(out: str | Path) -> list[dict[str, Any]]:
    """The records already in a results file `out` (made with its folder if new), which is left
    ending in a newline: a torn last line from a killed run ends there, not inside a new record."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    records = read_records(out)
    with open(out, "a") as f:
        if out.stat().st_size and not out.read_bytes().endswith(b"\n"):
            f.write("\n")
    return records


def summarize(records: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Success rate and timing of a list of records."""
    n = len(records)
    ok = sum(bool(r["success"]) for r in records)
    secs = [r["seconds"] for r in records if r.get("seconds") is not None]
    failures: dict[str, int] = {}
    for r in records:
        if not r["success"]:
            reason = (r["failure"] or "unknown").split(" (")[0]
            failures[reason] = failures.get(reason, 0) + 1
    return {"episodes": n, "successes": ok, "success_rate": ok / n if n else float("nan"),
            "errors": sum(r.get("error") is not None for r in records),
            "mean_seconds": float(np.mean(secs)) if secs else float("nan"),
            "episodes_per_min_per_worker": 60.0 / float(np.mean(secs)) if secs else float("nan"),
            "failures": failures}


__all__ = ["EPISODE_FIELDS", "LEVELS", "DEFAULT_EVAL_SEED", "SeedOverlapError", "EvalSetting", "check_setting",
           "check_seeds", "run_episode", "read_records", "record_key", "run_episodes", "summarize"]
