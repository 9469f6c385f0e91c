"""The training side of the project loads no simulator: `agents.train` and the data layer it reads
(`cotd_maniskill.demo_format`, `cotd_maniskill.dataset`, `cotd_maniskill.residual`) import
without SAPIEN or ManiSkill, so a training machine needs neither a renderer nor Vulkan."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

LOADED_SIMULATOR = """
import json, sys
import agents.train, cotd_maniskill.dataset, cotd_maniskill.demo_format, cotd_maniskill.residual
print(json.dumps(sorted(m for m in sys.modules if m.startswith(("sapien", "mani_skill")))))
"""


def test_training_imports_no_simulator():
    proc = subprocess.run([sys.executable, "-c", LOADED_SIMULATOR], cwd=REPO, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert json.loads(proc.stdout.splitlines()[-1]) == []
