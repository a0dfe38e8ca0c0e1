"""The run record on its own: schema, preallocated record, cycles.csv writer and reader, the
log writer thread following a record, and reports of empty or cut records."""

from __future__ import annotations

import math

import numpy as np
import pytest

from immhil.config import load_machine, load_scenario
from immhil.control.references import References
from immhil.errors import ConfigError
from immhil.experiments.report import build_report
from immhil.record.cycles import CyclesWriter, read_cycles, write_cycles
from immhil.record.run import ReferenceColumns, RunRecord
from immhil.record.schema import (
    CSV_UNITS,
    GATEWAY_COLUMNS,
    REFERENCE_COLUMNS,
    SIM_COLUMNS,
    csv_columns,
)
from immhil.units import BAR, MM, RPM

MACHINE = load_machine("default")
SCENARIO = load_scenario("form-injection")
T_S = MACHINE.drive.T_s
CYCLE = tuple(c for c in GATEWAY_COLUMNS if c not in REFERENCE_COLUMNS)


def _record(n: int, max_cycles: int = 50) -> RunRecord:
    """A gateway-like record of ``n`` cycles: filling, then packing from cycle 10."""
    rec = RunRecord(CYCLE, max_cycles, ReferenceColumns.of(SCENARIO, T_S))
    for k in range(n):
        pack = k >= 10
        values = {
            "phase": 1.0 if pack else 0.0, "x_s": 0.1 - k * 1e-5, "p_h": (30 + k) * BAR,
            "n_p": -k * RPM, "tau_el": 0.5 * k, "p_h_hat": math.nan, "q_no_hat": 1e-6 * k,
            "c_no_hat": 2.0, "n_p_d": -k * RPM, "iterations": 3.0, "solve_us": 12.5,
            "t_pack": (k - 10) * T_S if pack else 0.0, "slack_us": 0.0, "rx_latency_us": 80.0,
            "fresh": 1.0,
        }  # fmt: skip
        rec.row(k, tuple(values[c] for c in CYCLE))
    return rec


def test_schema_has_one_table_for_both_harnesses():
    assert SIM_COLUMNS[:3] == ("k", "t", "phase")
    assert all(not c.endswith("_true") for c in GATEWAY_COLUMNS)
    assert GATEWAY_COLUMNS[-3:] == ("slack_us", "rx_latency_us", "fresh")
    assert set(SIM_COLUMNS) | set(GATEWAY_COLUMNS) == set(CSV_UNITS)
    assert CSV_UNITS["x_s"] == ("x_s_mm", MM) and CSV_UNITS["p_h"] == ("p_h_bar", BAR)
    assert csv_columns(["fresh", "sync_s", "k"]) == ("k", "fresh")  # file order, CSV only


def test_record_rows_and_derived_references():
    rec = _record(20)
    assert len(rec) == 20 and rec.max_cycles == 50
    cols = rec.columns()
    assert list(cols) == list(GATEWAY_COLUMNS)  # file order
    assert all(a.shape == (20,) for a in cols.values())
    refs = References(SCENARIO, T_S)
    for k in (0, 9, 10, 19):
        assert cols["k"][k] == k and cols["t"][k] == k * T_S
        assert cols["x_d"][k] == refs.x_d(k * T_S)
        assert cols["v_d"][k] == refs.v_d(cols["x_s"][k])
        assert cols["p_limit"][k] == SCENARIO.p_limit
    assert np.isnan(cols["p_d"][:10]).all()  # no p_h^d while filling
    assert cols["p_d"][15] == refs.p_d(5 * T_S)
    assert np.isnan(rec.arrays()["x_s"][20:]).all()  # preallocated, not written
    rec.row(20, tuple(range(len(CYCLE))))  # later rows: derived when read
    assert rec["k"][-1] == 20 and rec.derive() == 21


def test_writer_round_trip_and_incremental_writes(tmp_path):
    rec = _record(30)
    whole = write_cycles(tmp_path / "whole.csv", rec.columns())
    w = CyclesWriter(tmp_path / "parts.csv", rec.names)
    for a, b in ((0, 7), (7, 7), (7, 30)):
        w.write(rec.arrays(), a, b)
    w.close()
    assert w.rows == 30
    assert (tmp_path / "parts.csv").read_bytes() == whole.read_bytes()
    lines = whole.read_text().splitlines()
    assert lines[0].split(",") == [CSV_UNITS[c][0] for c in GATEWAY_COLUMNS]
    assert len(lines) == 31
    back = read_cycles(whole)
    assert list(back) == list(GATEWAY_COLUMNS)
    for c, a in rec.columns().items():
        np.testing.assert_allclose(back[c], a, rtol=1e-5, atol=1e-12, equal_nan=True)


def test_reader_survives_empty_and_cut_records(tmp_path):
    p = tmp_path / "cycles.csv"
    p.write_text("")
    assert read_cycles(p) == {}
    p.write_text("k,t_s,pha")  # cut inside the header
    assert read_cycles(p) == {}
    write_cycles(p, _record(0).columns())  # header only
    cols = read_cycles(p)
    assert list(cols) == list(GATEWAY_COLUMNS) and all(a.size == 0 for a in cols.values())
    write_cycles(p, _record(12).columns())
    text = p.read_text()
    p.write_text(text[:-5])  # the last line cut (no line end)
    assert read_cycles(p)["k"].size == 11
    lines = text.splitlines()
    p.write_text("\r\n".join(lines[:5] + [lines[5][:10]] + lines[6:]) + "\r\n")
    assert read_cycles(p)["k"].size == 4  # reading stops at the damaged line
    p.write_text("\r\n".join(lines[:5] + ["1,2,x" + lines[5][5:]]) + "\r\n")
    assert read_cycles(p)["k"].size == 4


def test_run_logger_follows_records(tmp_path):
    from immhil.gateway.runlog import RunLogger

    logger = RunLogger(tmp_path)
    a, b = _record(0, 40), _record(0, 40)
    logger.follow(a)
    full = _record(25)
    for k in range(25):  # the loop writes rows while the writer thread reads them
        a.row(k, tuple(full.arrays()[c][k] for c in CYCLE))
    logger.follow(None)
    logger.follow(b)
    for k in range(5):
        b.row(k, tuple(full.arrays()[c][k] for c in CYCLE))
    logger.follow(None)
    logger.close()
    assert logger.rows_logged == 30
    back = read_cycles(tmp_path / "cycles.csv")
    assert back["k"].tolist() == list(range(25)) + list(range(5))


def test_report_of_a_cut_record_and_of_an_empty_one(tmp_path):
    """A record of one cycle, a header alone, an empty file: each gives a report with a
    verdict (tests/experiments/test_report.py has the other kinds of run)."""
    run = tmp_path / "run"
    run.mkdir()
    write_cycles(run / "cycles.csv", _record(1).columns())  # a single cycle
    r = build_report(run, machine=MACHINE)
    assert r["cycles"] == 1 and (run / "report.png").exists()
    assert r["partial"] and "no metrics.json" in r["verdict"]
    write_cycles(run / "cycles.csv", _record(0).columns())  # header only
    (run / "frames.log").write_text("")
    r = build_report(run, machine=MACHINE)
    assert r["cycles"] == 0 and r["verdict"].startswith("NO CYCLE")
    (run / "frames.log").unlink()
    (run / "metrics.json").write_text('{"cycles": ')  # cut as well
    assert build_report(run, machine=MACHINE)["outcome"] == "no cycle"
    (run / "cycles.csv").write_text("")
    r = build_report(run, machine=MACHINE)
    assert r["outcome"] == "no cycle" and "no metrics.json" in r["verdict"]
    assert "NO CYCLE" in (run / "report.md").read_text()
    (run / "cycles.csv").write_text("a,b\r\n1,2\r\n")  # not a run's record
    with pytest.raises(ConfigError, match="not the cycles.csv of a run"):
        build_report(run, machine=MACHINE)
