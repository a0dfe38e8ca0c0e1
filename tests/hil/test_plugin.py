"""immhil's pytest plugin from a user's side: an empty directory, no conftest (docs/testing.md).

Each test writes a user's test directory into ``tmp_path`` and runs pytest there in a process
of its own, so the plugin is found through its ``pytest11`` entry point, as after ``pip install
immhil``, not through this repository's conftest.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "hil-tests"


def _pytest(cwd: Path, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *args],
        cwd=cwd, capture_output=True, text=True, timeout=900, check=False,
    )  # fmt: skip


def test_the_example_directory_passes_on_its_own(tmp_path):
    user = tmp_path / "my-hil-tests"
    shutil.copytree(EXAMPLE, user)
    assert not (user / "conftest.py").exists()
    r = _pytest(user)
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-2000:]
    assert "4 passed" in r.stdout


def test_an_unmarked_realtime_run_is_refused_and_a_dead_fake_inverter_fails(tmp_path):
    (tmp_path / "test_user.py").write_text(
        "import signal\n"
        "def test_unmarked(hil_run):\n"
        "    hil_run(scenario='form-injection', realtime=True)\n"
        "def test_dies(fake_inverter):\n"
        "    drive = fake_inverter()\n"
        "    drive.process.proc.send_signal(signal.SIGKILL)\n"
        "    drive.process.proc.wait(30)\n"
    )
    r = _pytest(tmp_path, "-rA")
    out = r.stdout
    assert r.returncode == 1, out[-4000:]
    assert "needs the test marked @pytest.mark.realtime" in out
    assert "the fake inverter died on its own with exit status -9" in out
    assert "1 failed" in out and "1 error" in out  # the refusal; the dead drive at teardown
