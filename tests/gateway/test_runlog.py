"""The log writer thread when a write fails (immhil/gateway/runlog.py, issue 28): an injected
``OSError(ENOSPC)`` kills no thread and raises nothing; the file that failed is written no
more, the others go on, the first failure is kept (one line naming the file) for the loop."""

from __future__ import annotations

import errno
import logging
import time

import pytest

from immhil.config import load_machine, load_scenario
from immhil.errors import EXIT_OUTPUT, exit_status
from immhil.gateway.runlog import RunLogger, log_bytes
from immhil.gateway.safety import SafetyEvent
from immhil.record.cycles import CyclesWriter, read_cycles, row_bytes
from immhil.record.run import ReferenceColumns, RunRecord
from immhil.record.schema import GATEWAY_COLUMNS, REFERENCE_COLUMNS

MACHINE = load_machine("default")
SCENARIO = load_scenario("form-injection")
CYCLE = tuple(c for c in GATEWAY_COLUMNS if c not in REFERENCE_COLUMNS)


def _rows(rec: RunRecord, a: int, b: int) -> None:
    for k in range(a, b):
        rec.row(k, tuple(0.0 if c != "x_s" else 0.1 for c in CYCLE))


def _until(cond, timeout: float = 10.0) -> None:
    end = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < end, "timed out"
        time.sleep(0.005)


def _full_disk_after(monkeypatch: pytest.MonkeyPatch, rows: int) -> None:
    """``CyclesWriter.write`` fails with ENOSPC once ``rows`` rows are written."""
    real = CyclesWriter.write

    def write(self, cols, a, b):
        if b > a and self.rows >= rows:
            raise OSError(errno.ENOSPC, "No space left on device")
        real(self, cols, a, b)

    monkeypatch.setattr(CyclesWriter, "write", write)


def test_a_full_disk_stops_cycles_csv_not_the_thread(tmp_path, monkeypatch, caplog):
    _full_disk_after(monkeypatch, rows=10)
    logger = RunLogger(tmp_path, flush_s=0.01, batch_s=0.001)
    rec = RunRecord(CYCLE, 100, ReferenceColumns.of(SCENARIO, MACHINE.drive.T_s))
    logger.follow(rec)
    _rows(rec, 0, 10)
    _until(lambda: logger.rows_logged == 10)
    assert logger.failure is None
    with caplog.at_level(logging.ERROR, logger="immhil.gateway.runlog"):
        _rows(rec, 10, 20)
        _until(lambda: logger.failure is not None)
        logger.event(SafetyEvent(20, "stop:write_failed", "ramp-down"))  # events.csv goes on
        _rows(rec, 20, 30)
        logger.follow(None)
        logger.close()  # raises nothing
    f = logger.failure
    assert f is not None and exit_status(f) == EXIT_OUTPUT and f.errno == errno.ENOSPC
    assert str(f) == f"writing {tmp_path / 'cycles.csv'} failed: No space left on device"
    assert f.path == str(tmp_path / "cycles.csv")
    assert [r.getMessage() for r in caplog.records] == [f"{f}: the cycle stops (ramp-down)"]
    assert logger.rows_logged == 10  # what was written before stays readable
    assert read_cycles(tmp_path / "cycles.csv")["k"].tolist() == list(range(10))
    events = (tmp_path / "events.csv").read_text().splitlines()
    assert events[1] == "20,stop:write_failed,ramp-down"


def test_a_failure_when_the_files_close_is_kept_too(tmp_path, monkeypatch, caplog):
    logger = RunLogger(tmp_path)

    def close():
        raise OSError(errno.EIO, "Input/output error")

    monkeypatch.setattr(logger._events_file, "close", close)
    with caplog.at_level(logging.ERROR, logger="immhil.gateway.runlog"):
        logger.close()
    f = f"writing {tmp_path / 'events.csv'} failed: Input/output error"
    assert str(logger.failure) == f
    assert [r.getMessage() for r in caplog.records] == [f"{f}: the logs are incomplete"]


def test_a_read_only_directory_is_one_output_error(tmp_path, monkeypatch):
    from immhil.errors import OutputError

    def refuse(self, *a, **kw):
        raise OSError(errno.EROFS, "Read-only file system", str(tmp_path / "cycles.csv"))

    monkeypatch.setattr(CyclesWriter, "__init__", refuse)
    with pytest.raises(OutputError, match="Read-only file system"):
        RunLogger(tmp_path)


def test_the_size_estimate_counts_rows_frames_and_the_channel():
    rows = row_bytes(GATEWAY_COLUMNS)
    assert rows == 21 * 8 + 2  # 118 bytes measured per row
    no_frames = log_bytes(1000, None)
    assert no_frames == 1000 * (rows + 8)
    assert log_bytes(1000, "frames.log", "c" * 20) - no_frames == (9000 + 2000) * 60
    assert log_bytes(1000, "frames.asc", "c" * 20) - no_frames == (9000 + 2000) * 80
    # a 2761-cycle run over the bus wrote 327 kB of cycles.csv and 1.31 MB of frames.log
    # (20-character channel): the estimate of its cycles is above both
    assert log_bytes(2761, "frames.log", "c" * 20) > 327_199 + 1_307_612
