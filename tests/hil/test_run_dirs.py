"""Run directories and full disks, as a script sees them (issue 28): exit status, the one line,
and that no earlier data changed (every file of the earlier run hashed before and after).

- every command that writes a run directory refuses a non-empty ``--out`` (2) before it does
  anything, and leaves it as it was; ``--overwrite`` replaces it, with no stale file left;
- without ``--out`` a run gets a new directory of its own, said in a line;
- not enough space for the run (a 2 MB tmpfs) and a read-only ``--out``: one line, exit 5,
  before the bus is touched;
- the disk filling up during the run (a tmpfs filled by the test while ``immhil run`` writes
  to it, and an ``OSError(ENOSPC)`` injected into the log writer): the cycle ramps down, the
  drive is disabled, one line names the file, ``metrics.json`` and the outcome line are
  written, exit 5, no traceback.

The tmpfs cases mount one (``mount -t tmpfs``: root only) and are skipped where that is not
allowed; the injected ENOSPC runs everywhere.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from tooling import tmpfs

from immhil.errors import EXIT_OUTPUT, EXIT_USAGE
from immhil.record.cycles import CyclesWriter
from immhil.testing.hil import run_gateway, start_fake_inverter

SCENARIO = "form-injection"


def _immhil(*args: str, cwd: Path, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "immhil", *args],
        capture_output=True, text=True, timeout=timeout, cwd=cwd,
    )  # fmt: skip


def _hashes(root: Path) -> dict[str, str]:
    """Every file under ``root`` (hidden ones too) -> its SHA-256."""
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def _error_line(r: subprocess.CompletedProcess, status: int) -> str:
    assert r.returncode == status, (r.returncode, r.stdout[-2000:], r.stderr[-2000:])
    assert "Traceback" not in r.stderr
    lines = [ln for ln in r.stderr.splitlines() if "error:" in ln]
    assert len(lines) == 1, r.stderr
    return lines[0]


@pytest.fixture(scope="module")
def earlier_run(tmp_path_factory) -> Path:
    """A completed run directory of ``immhil sim`` (cycles.csv, metrics.json, run.png)."""
    root = tmp_path_factory.mktemp("earlier")
    r = _immhil("-q", "sim", "--no-noise", "--out", "run", cwd=root)
    assert r.returncode == 0, r.stderr
    return root / "run"


COMMANDS = {
    "run": ("run", "--bus", "local", "--lockstep", "--node-timeout", "0.3"),
    "demo": ("demo",),
    "sim": ("sim",),
    "compare": ("compare",),
    "identify": ("identify", "--bus", "local", "--node-timeout", "0.3"),
    "montecarlo": ("montecarlo", "--runs", "1", "--workers", "1"),
    "experiments": ("experiments",),
}


@pytest.mark.parametrize("command", COMMANDS)
def test_a_non_empty_out_is_refused_and_nothing_of_it_changes(command, earlier_run, tmp_path):
    before = _hashes(earlier_run)
    r = _immhil(*COMMANDS[command], "--out", str(earlier_run), cwd=tmp_path)
    line = _error_line(r, EXIT_USAGE)
    assert line == (
        f"immhil: error: --out {earlier_run} already holds an immhil run: give a new "
        "directory, or --overwrite to replace the run in it"
    )
    assert _hashes(earlier_run) == before
    assert not (tmp_path / "runs").exists()


def test_overwrite_replaces_the_run_and_leaves_no_stale_file(earlier_run, tmp_path):
    out = tmp_path / "run"
    r = _immhil("-q", "sim", "--no-noise", "--out", str(out), cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    (out / "report.md").write_text("the report of the earlier run\n")
    (out / "report.png").write_bytes(b"png")
    r = _immhil("-q", "sim", "--no-noise", "--controller", "soa", "--out", str(out),
                "--overwrite", cwd=tmp_path)  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in out.iterdir()) == [
        ".immhil-run", "cycles.csv", "metrics.json", "run.png",
    ]  # fmt: skip
    assert json.loads((out / "metrics.json").read_text())["controller"] == "soa"


def test_overwrite_refuses_a_directory_that_holds_no_run(tmp_path):
    home = tmp_path / "home"
    (home / ".ssh").mkdir(parents=True)
    (home / ".ssh" / "id_ed25519").write_text("key\n")
    (home / "thesis.tex").write_text("three years\n")
    before = _hashes(home)
    r = _immhil("sim", "--out", str(home), "--overwrite", cwd=tmp_path)
    assert "holds no immhil run" in _error_line(r, EXIT_USAGE)
    assert _hashes(home) == before


def test_without_out_a_run_gets_a_new_directory_and_says_which(tmp_path):
    """``immhil run`` with no drive on the bus: the new directory is said first, the frame
    log is in it (``--frame-log`` needs no ``--out``), and the status is still 4."""
    chan = tmp_path / "can"
    chan.mkdir()
    r = _immhil("run", "--bus", "local", "--channel", str(chan), "--lockstep",
                "--node-timeout", "0.3", "--frame-log", "x.log", cwd=tmp_path)  # fmt: skip
    assert r.returncode == 4 and "Traceback" not in r.stderr
    (made,) = (tmp_path / "runs").iterdir()
    assert made.name.startswith("run-") and made.name.endswith("Z")
    assert r.stdout.splitlines()[0] == f"run directory: {Path('runs') / made.name}"
    assert (made / "x.log").is_file() and (made / "metrics.json").is_file()


def test_not_enough_space_is_refused_before_bring_up(tmp_path):
    with tmpfs(tmp_path / "small", "2m") as disk:
        chan = tmp_path / "can"  # no drive: reaching the bus would give 4
        chan.mkdir()
        out = disk / "run"
        r = _immhil("run", "--bus", "local", "--channel", str(chan), "--lockstep",
                    "--out", str(out), cwd=tmp_path)  # fmt: skip
        line = _error_line(r, EXIT_OUTPUT)
        assert line.startswith(f"immhil: error: not enough space for {out}: 2.1 MB (")
        assert "bytes) free, " in line and "bytes) needed" in line
        assert not out.exists()


def test_a_read_only_out_is_one_line(tmp_path):
    with tmpfs(tmp_path / "ro", "1m", "ro") as disk:
        r = _immhil("run", "--bus", "local", "--lockstep", "--out", str(disk / "run"),
                    cwd=tmp_path)  # fmt: skip
        line = _error_line(r, EXIT_OUTPUT)
        assert line == f"immhil: error: creating {disk / 'run'} failed: Read-only file system"


def _fill(disk: Path) -> int:
    """Write a file on ``disk`` until it is full; returns its size."""
    n = 0
    with (disk / "filler").open("wb", buffering=0) as f:
        chunk = b"\0" * 65536
        while True:
            try:
                n += f.write(chunk)
            except OSError as err:
                assert err.errno == errno.ENOSPC
                return n


@pytest.mark.slow
def test_a_disk_that_fills_up_mid_run_ramps_down_and_says_so(fake_inverter, tmp_path):
    chan = fake_inverter(seed=0).channel
    with tmpfs(tmp_path / "disk", "12m") as disk:
        earlier = disk / "earlier"
        earlier.mkdir()
        (earlier / "metrics.json").write_text('{"completed": true}\n')
        before = _hashes(earlier)
        out = disk / "run"
        p = subprocess.Popen(
            [sys.executable, "-m", "immhil", "-q", "run", "--bus", "local", "--channel", chan,
             "--scenario", SCENARIO, "--lockstep", "--out", str(out)],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        deadline = time.monotonic() + 240
        while not ((out / "cycles.csv").is_file() and
                   (out / "cycles.csv").read_text().count("\n") > 300):  # fmt: skip
            assert p.poll() is None, p.communicate()
            assert time.monotonic() < deadline, "the cycle never started"
            time.sleep(0.02)
        _fill(disk)
        stdout, stderr = p.communicate(timeout=240)
        assert p.returncode == EXIT_OUTPUT, (stdout, stderr)
        assert "Traceback" not in stderr
        said = [ln for ln in stderr.splitlines() if "No space left on device" in ln]
        assert len(said) == 1
        assert said[0].startswith(f"ERROR immhil.gateway.runlog: writing {out}/")
        assert said[0].endswith("failed: No space left on device: the cycle stops (ramp-down)")
        m = json.loads((out / "metrics.json").read_text())
        last = stdout.strip().splitlines()[-1]
        assert last.startswith(f"outcome: writing {out}/") and last.endswith(
            f"failed: No space left on device: ramped down after {m['cycles']} cycles, the "
            "cycle did not complete"
        ), stdout
        assert m["completed"] is False and m["stop_reason"] == "write_failed"
        assert m["write_error"]["file"].startswith(str(out))
        assert 300 < m["cycles"] < 2700
        assert m["shut_down"] == {"ending": "done", "state": "ready to switch on"}
        assert _hashes(earlier) == before


@pytest.mark.slow
def test_an_injected_enospc_in_the_log_writer_ramps_down(fake_inverter, tmp_path, monkeypatch):
    real = CyclesWriter.write

    def write(self, cols, a, b):
        if b > a and self.rows >= 500:
            raise OSError(errno.ENOSPC, "No space left on device")
        real(self, cols, a, b)

    monkeypatch.setattr(CyclesWriter, "write", write)
    out = tmp_path / "run"
    r = run_gateway(fake_inverter(seed=0), out, scenario=SCENARIO)
    r.expect(EXIT_OUTPUT, stop_reason="write_failed")
    m = r.metrics
    last = r.output.strip().splitlines()[-1]
    assert last == (
        f"outcome: writing {out / 'cycles.csv'} failed: No space left on device: ramped "
        f"down after {m['cycles']} cycles, the cycle did not complete"
    )
    assert 500 <= len(r.cycles["k"]) < m["cycles"] < 2700
    assert m["shut_down"] == {"ending": "done", "state": "ready to switch on"}
    assert [e["kind"] for e in r.events][-1] == "stop:write_failed"
    assert os.path.getsize(out / ".immhil-run") < 200  # the reserve went to metrics.json


def test_a_full_disk_under_the_fake_inverters_record_leaves_the_drive_running(tmp_path):
    """The fake inverter writes its record of the plant where ``immhil demo`` puts it, in the
    run directory: a disk that fills up ends the record with one line, and the drive runs on
    (the run completes) instead of dying of the write error into a safe stop."""
    with tmpfs(tmp_path / "small", "64k") as disk:
        fake = start_fake_inverter(disk, mold="plate")
        try:
            r = run_gateway(fake, tmp_path / "run", scenario="form-injection")
        finally:
            status = fake.stop()
        assert r.exit_status == 0 and r.completed, r.describe()
        err = fake.process.stderr_text
        assert status == 143 and "stopped by SIGTERM" in err, err[-2000:]  # its normal end
        line = [ln for ln in err.splitlines() if "could not be written" in ln]
        assert len(line) == 1 and "plant.csv" in line[0] and "the drive runs on" in line[0], err
        rows = (disk / "plant.csv").read_text().splitlines()
        assert 50 < len(rows) < 2761  # the rows before the disk was full are there
