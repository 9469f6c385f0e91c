"""`python -m cotd_maniskill.bench`: the reset benchmark prints a row per task."""

from __future__ import annotations

import re

from cotd_maniskill import bench


def test_resets_prints_both_settings_per_task(capsys):
    bench.main(["resets", "--tasks", "constraints", "-n", "1"])
    out = capsys.readouterr().out
    row = re.search(r"^SweepWithoutExceeding-v1\s+([\d.]+)\s+([\d.]+)\s+([\d.]+)x$", out, re.M)
    assert row, out
    freeze, full, ratio = map(float, row.groups())
    assert freeze > 0 and full > 0 and abs(ratio - full / freeze) < 0.1 * ratio + 0.05
