"""Run directories (immhil/record/rundir.py, issue 28): a new one per run, an earlier run never
overwritten, ``--overwrite`` only for a run directory, the free space checked first."""

from __future__ import annotations

import datetime as dt
import errno
import hashlib
import json
import shutil
from pathlib import Path

import pytest

from immhil.errors import EXIT_OUTPUT, EXIT_USAGE, ConfigError, OutputError, exit_status
from immhil.record import rundir
from immhil.record.rundir import MARKER, claim_run_dir, looks_like_a_run

T0 = dt.datetime(2026, 12, 21, 15, 4, 5, tzinfo=dt.UTC)


def _hashes(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def _old_run(path: Path) -> Path:
    path.mkdir(parents=True)
    (path / "metrics.json").write_text('{"completed": true}\n')
    (path / "cycles.csv").write_text("k\r\n0\r\n")
    (path / "sub").mkdir()
    (path / "sub" / "frames.log").write_text("(0.0) x 080# R\n")
    return path


def test_without_out_each_run_gets_a_new_directory_named_by_command_and_utc_time(tmp_path):
    a = claim_run_dir(None, "run", now=T0, root=tmp_path / "runs")
    b = claim_run_dir(None, "run", now=T0, root=tmp_path / "runs")
    c = claim_run_dir(None, "run", now=T0, root=tmp_path / "runs")
    assert [d.path.name for d in (a, b, c)] == [
        "run-20261221-150405Z", "run-20261221-150405Z-2", "run-20261221-150405Z-3",
    ]  # fmt: skip
    assert a.new and b.new
    head = json.loads(a.marker.read_text().splitlines()[0])
    assert head["command"] == "run"


def test_a_non_empty_out_is_refused_and_left_as_it_was(tmp_path):
    old = _old_run(tmp_path / "hil1")
    before = _hashes(old)
    with pytest.raises(ConfigError, match="already holds an immhil run") as e:
        claim_run_dir(old, "run")
    assert exit_status(e.value) == EXIT_USAGE and "--overwrite" in str(e.value)
    assert "\n" not in str(e.value)
    assert _hashes(old) == before


def test_overwrite_clears_the_earlier_run_first(tmp_path):
    old = _old_run(tmp_path / "hil1")
    (old / "report.md").write_text("the MPC run's report\n")
    rd = claim_run_dir(old, "run", overwrite=True)
    assert sorted(p.name for p in old.iterdir()) == [MARKER]  # no stale file survives
    assert not rd.new


def test_overwrite_refuses_a_directory_that_holds_no_run(tmp_path):
    home = tmp_path / "home"
    home.mkdir()
    (home / "thesis.tex").write_text("three years\n")
    before = _hashes(home)
    with pytest.raises(ConfigError, match="holds no immhil run"):
        claim_run_dir(home, "run", overwrite=True)
    assert _hashes(home) == before


def test_overwrite_refuses_the_working_and_the_home_directory(tmp_path, monkeypatch):
    work = _old_run(tmp_path / "work")  # looks like a run, and yet
    monkeypatch.chdir(work)
    for out in (work, tmp_path, Path(".")):
        with pytest.raises(ConfigError, match="root, the home or the working directory"):
            claim_run_dir(out, "run", overwrite=True)
    assert (work / "metrics.json").is_file()


def test_an_out_that_is_a_file_is_refused(tmp_path):
    f = tmp_path / "f"
    f.write_text("x")
    with pytest.raises(ConfigError, match="is a file"):
        claim_run_dir(f, "run")


def test_not_enough_space_is_refused_naming_path_free_and_needed(tmp_path, monkeypatch):
    usage = shutil.disk_usage(tmp_path)._replace(free=1_000_000)
    monkeypatch.setattr(rundir.shutil, "disk_usage", lambda p: usage)
    out = tmp_path / "a" / "b"
    with pytest.raises(OutputError) as e:
        claim_run_dir(out, "run", needed=5_000_000)
    msg = str(e.value)
    assert exit_status(e.value) == EXIT_OUTPUT and e.value.errno == errno.ENOSPC
    assert str(out) in msg and "1.0 MB (1000000 bytes) free" in msg
    assert f"{5_000_000 + rundir.RESERVE_BYTES} bytes) needed" in msg
    assert not out.exists()  # nothing made


def test_a_directory_that_cannot_be_written_is_one_output_error(tmp_path, monkeypatch):
    def refuse(self, *a, **kw):
        raise OSError(errno.EROFS, "Read-only file system", str(self))

    monkeypatch.setattr(Path, "open", refuse)
    with pytest.raises(OutputError, match="Read-only file system") as e:
        claim_run_dir(tmp_path / "ro", "run")
    assert exit_status(e.value) == EXIT_OUTPUT and str(tmp_path / "ro") in str(e.value)


def test_the_reserve_is_held_by_the_marker_and_handed_back(tmp_path):
    rd = claim_run_dir(tmp_path / "r", "run", reserve=50_000)
    assert rd.marker.stat().st_size == 50_000 and looks_like_a_run(rd.path)
    rd.release()
    text = rd.marker.read_text()
    assert text.endswith("\n") and len(text) < 200 and json.loads(text)["command"] == "run"
    rd.release()  # idempotent
    assert rd.marker.read_text() == text
