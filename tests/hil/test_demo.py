"""The README's main command, end to end: ``immhil demo`` as a user runs it."""

from __future__ import annotations

import json
import subprocess
import sys

import can
import pytest


def test_demo_end_to_end(tmp_path):
    out = tmp_path / "demo"
    proc = subprocess.run(
        [sys.executable, "-m", "immhil.cli", "--quiet", "demo", "--out", str(out), "--json"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads(proc.stdout)
    assert set(res["tests"]) == {"form-injection", "melt-cushion-stiff"}
    for name, m in res["tests"].items():
        assert m["completed"], name
        d = out / name
        for f in ("frames.log", "cycles.csv", "metrics.json", "run.png", "plant.csv"):
            assert (d / f).stat().st_size > 0, (name, f)
        assert (
            json.loads((d / "metrics.json").read_text())["setpoints_sha256"]
            == m["setpoints_sha256"]
        )
        n_sync = sum(1 for f in can.LogReader(str(d / "frames.log")) if f.arbitration_id == 0x80)
        assert n_sync >= m["cycles"]
    fi = res["tests"]["form-injection"]
    assert fi["fill"]["max_p_overshoot_bar"] < 5.0
    assert (out / "report.md").read_text().count("setpoints_sha256") == 2
    # the fake-inverter child of each test was stopped by SIGTERM and exited cleanly with 143
    assert all(m["fake_inverter_exit"] == 143 for m in res["tests"].values())


# processes on the bus: deselect with -m "not slow" for a quick run (README)
pytestmark = pytest.mark.slow
