"""tools/bench_cold.py reads the compile seconds per kernel from the run's own report: its
pattern must match what immhil.jit.compile_report says through the CLI's logging."""

from __future__ import annotations

import subprocess
import sys

from tools import bench_cold

COMPILE = """
import numpy as np
from immhil.cli import _setup_logging
from immhil.jit import compile_report
from immhil.control.references import _integrate_xd
_setup_logging(0, 0)  # as `immhil demo` sets it up: INFO of immhil.jit on stderr
with compile_report("the probe"):
    _integrate_xd(0.1, np.array([0.0, 1.0]), np.array([-0.02, -0.02]), 1e-3, 11)
"""


def test_the_kernel_seconds_are_read_from_the_report_the_cli_logs(tmp_path):
    env = {"NUMBA_CACHE_DIR": str(tmp_path / "cache"), "PATH": "/usr/bin:/bin"}
    done = subprocess.run([sys.executable, "-c", COMPILE], env=env, capture_output=True,
                          text=True, timeout=600, cwd=tmp_path)  # fmt: skip
    assert done.returncode == 0, done.stderr
    found = {m[1]: float(m[2]) for m in bench_cold._KERNEL_LINE.finditer(done.stderr)}
    assert list(found) == ["references._integrate_xd"], done.stderr
    assert 0.0 < found["references._integrate_xd"] < 600.0
    assert "INFO immhil.jit: compiled the probe: 1 kernels in " in done.stderr
