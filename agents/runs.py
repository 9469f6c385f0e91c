"""Training run directories: where `agents.train` writes by default and how evaluation finds them.

    runs/<method>-<YYYYmmdd-HHMMSS>/    a run: RUN/config.json, RUN/data.json, RUN/policy/, ...

`new_run_dir(method)` names a new run under `RUNS_DIR` (relative to the working directory, as
`cotd_maniskill.gen_demos` writes data/demos); `latest_run()` is the run whose trained policy
was written last; `run_manifest(run)` is its RUN/data.json (the training data, the method).
Only the standard library is imported here, so command lines can pick defaults cheaply.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

RUNS_DIR = Path("runs")
POLICY_DIR = "policy"
DATA_MANIFEST = "data.json"
#: RUN/policy/trained_steps.json: {stage: optimiser steps} of the stages `agents.train` trained.
TRAINED_STEPS = "trained_steps.json"
#: The method of a run whose data.json names none (runs from before methods were recorded).
DEFAULT_METHOD = "cotd"


def new_run_dir(method: str, root: str | Path = RUNS_DIR, now: float | None = None) -> Path:
    """root/<method>-<local time>, with -2, -3, ... appended if that exists already."""
    stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(now))
    path = Path(root) / f"{method}-{stamp}"
    n = 2
    while path.exists():
        path = Path(root) / f"{method}-{stamp}-{n}"
        n += 1
    return path


def trained_runs(root: str | Path = RUNS_DIR) -> list[Path]:
    """The runs under `root` that hold a trained policy (RUN/policy/model.safetensors), the one
    written last at the end."""
    root = Path(root)
    if not root.is_dir():
        return []
    found = [p for p in root.iterdir() if (p / POLICY_DIR / "model.safetensors").is_file()]
    return sorted(found, key=lambda p: ((p / POLICY_DIR / "model.safetensors").stat().st_mtime, p.name))


def latest_run(root: str | Path = RUNS_DIR) -> Path:
    """The run under `root` whose policy was written last; FileNotFoundError if there is none."""
    runs = trained_runs(root)
    if not runs:
        raise FileNotFoundError(f"no trained run under {root}/ (a run directory with {POLICY_DIR}/model.safetensors); "
                                f"train one with python -m agents.train, or name one with --run")
    return runs[-1]


def run_manifest(run: str | Path) -> dict[str, Any] | None:
    """RUN/data.json of a run directory, or of the run a policy directory RUN/policy is in; None
    if there is none."""
    run = Path(run)
    for candidate in (run / DATA_MANIFEST, run.parent / DATA_MANIFEST):
        if candidate.is_file():
            return json.loads(candidate.read_text())
    return None


def trained_policy_dir(run: str | Path) -> Path:
    """RUN/policy (or RUN itself when it is a policy directory): the directory holding config.json
    and model.safetensors. FileNotFoundError naming the run otherwise: no such directory, a run
    still training (its data.json or checkpoint/ written, no policy/ yet: `agents.train` writes
    that when its stages end), or nothing trained here."""
    run = Path(run)
    for candidate in (run / POLICY_DIR, run):
        if (candidate / "config.json").is_file() and (candidate / "model.safetensors").is_file():
            return candidate
    if not run.exists():
        raise FileNotFoundError(f"{run}: no such run directory")
    if (run / DATA_MANIFEST).is_file() or (run / "checkpoint").is_dir():  # what agents.train writes first
        raise FileNotFoundError(f"{run}: no policy/ yet (agents.train writes it when its stages end; "
                                f"its checkpoints are in {run / 'checkpoint'}, and --resume continues it)")
    raise FileNotFoundError(f"{run}: no trained policy here (expected {run}/{POLICY_DIR}/ with config.json and "
                            f"model.safetensors, as agents.train writes at the end of a run)")


def trained_steps(policy_dir: str | Path) -> dict[str, int] | None:
    """{stage: steps} a policy directory's stages were trained for; None if unrecorded."""
    path = Path(policy_dir) / TRAINED_STEPS
    return {k: int(v) for k, v in json.loads(path.read_text()).items()} if path.is_file() else None


def run_method(run: str | Path) -> str:
    """The method a run was trained with (its data.json's "method"; `DEFAULT_METHOD` if unrecorded)."""
    manifest = run_manifest(run)
    return str((manifest or {}).get("method", DEFAULT_METHOD))


__all__ = ["RUNS_DIR", "POLICY_DIR", "DATA_MANIFEST", "DEFAULT_METHOD", "new_run_dir", "trained_runs", "latest_run",
           "run_manifest", "run_method", "TRAINED_STEPS", "trained_steps", "trained_policy_dir"]
