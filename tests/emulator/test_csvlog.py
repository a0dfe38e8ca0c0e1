"""The emulated drive's CSV files on a disk that fails: one line, the drive runs on."""

from __future__ import annotations

import csv
import errno
import logging

import pytest
from tooling import tmpfs

from immhil.emulator.csvlog import CsvLog
from immhil.errors import ConfigError


class _FullDisk:
    """A file whose writes fail with ENOSPC after ``room`` bytes (an injected full disk)."""

    def __init__(self, room: int) -> None:
        self.room, self.closed, self.data = room, False, ""

    def write(self, s: str) -> int:
        if len(self.data) + len(s) > self.room:
            raise OSError(errno.ENOSPC, "No space left on device")
        self.data += s
        return len(s)

    def flush(self) -> None:
        pass

    def close(self) -> None:
        self.closed = True


def test_an_injected_enospc_ends_the_file_with_one_line(tmp_path, caplog):
    log = CsvLog(tmp_path / "x.csv", ("a", "b"), what="record")
    full = _FullDisk(100)
    log._file = full
    log._writer = csv.writer(full)
    with caplog.at_level(logging.ERROR):
        for i in range(100):
            log.row((i, "x" * 5))  # never raises
        log.flush()
        log.close()
    assert isinstance(log.failed, OSError) and log.failed.errno == errno.ENOSPC
    assert 5 < log.rows < 100 and full.data.count("\n") == log.rows
    (msg,) = [r.getMessage() for r in caplog.records]
    assert "the record" in msg and "x.csv" in msg and "No space left on device" in msg
    assert f"ends after {log.rows} rows" in msg and "the drive runs on" in msg


def test_a_real_full_disk_keeps_the_rows_written_before(tmp_path, caplog):
    with tmpfs(tmp_path / "disk", "16k") as disk:
        log = CsvLog(disk / "plant.csv", ("k", "p_h_bar"), what="record", flush_rows=10)
        with caplog.at_level(logging.ERROR):
            for k in range(5000):
                log.row((k, 12.5))
            log.close()
        assert log.failed is not None and log.failed.errno == errno.ENOSPC
        rows = list(csv.reader((disk / "plant.csv").open()))
        whole = rows[1:-1]  # the last line may be cut by the failing write
        assert len(whole) >= 100 and all(r[1] == "12.5" for r in whole)
        assert [int(r[0]) for r in whole] == list(range(len(whole)))
        assert len([r for r in caplog.records if "could not be written" in r.getMessage()]) == 1


def test_a_file_that_cannot_be_created_is_a_config_error(tmp_path):
    (tmp_path / "f").write_text("")
    with pytest.raises(ConfigError, match="cannot write the fault log file"):
        CsvLog(tmp_path / "f" / "x.csv", ("a",), what="fault log")
