"""tools/loop_probe.py and tools/bench_loop.py: the shared cycle counting (on synthetic
timestamps), the loop's columns from a run record, and a short probe run (no timing asserted)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tools import bench_loop, loop_probe

T = 1e-3


def _run(n: int) -> dict:
    """n healthy cycles: SYNC on its slot, answer after 50 us, RPDO after 100 us."""
    slot = 10.0 + np.arange(n) * T
    return {
        "slot_s": slot.copy(), "sync_s": slot.copy(), "answer_us": np.full(n, 50.0),
        "rpdo_us": np.full(n, 100.0), "late": np.zeros(n, bool),
    }  # fmt: skip


def test_healthy_cycles_count_nothing():
    r = loop_probe.count_cycles([_run(101)])
    assert r["cycles"] == 100  # the first cycle of a run is left out
    for key in ("misses", "late_rpdo", "late_tpdo", "timeout_tpdo", "late_sync"):
        assert r[f"{key}_per_1e4"] == 0.0
    assert r["sync_to_rpdo_us"]["p99"] == pytest.approx(100.0)
    assert r["sync_jitter_us_p99"] == pytest.approx(0.0, abs=1e-3)
    assert set(loop_probe.KEYS) <= set(r)


def test_each_kind_is_counted_apart_and_a_miss_is_a_cycle():
    run = _run(11)
    run["answer_us"][2] = np.nan  # held, nothing came later: a time-out
    run["answer_us"][3] = np.nan  # held, its TPDOs came in a later cycle: late
    run["late"][3] = True
    run["late"][4] = True  # a late flag on a complete cycle says nothing
    run["rpdo_us"][5] = 1200.0  # RPDO after the next SYNC was due
    run["sync_s"][6] += 0.6e-3  # SYNC late, RPDO after the next slot: one miss, both kinds
    run["rpdo_us"][6] = 500.0
    run["sync_s"][7] += 0.3e-3  # a little late: no late SYNC, RPDO still in time
    run["answer_us"][8] = np.nan  # held and RPDO late: one miss, counted under both kinds
    run["rpdo_us"][8] = 1100.0
    r = loop_probe.count_cycles([run], skip_first=0)
    c = r["counts"]
    assert c["timeout_tpdo"] == 2  # cycles 2 and 8
    assert c["late_tpdo"] == 1
    assert c["incomplete"] == 3
    assert c["late_rpdo"] == 3  # 5, 6, 8
    assert c["late_sync"] == 1
    assert c["misses_with_late_sync"] == 1
    assert c["miss"] == 5  # 2, 3, 5, 6, 8: the union, not the sum
    assert r["misses_per_1e4"] == pytest.approx(5 / 11 * 1e4, abs=0.01)
    # the complete answers only: the held cycles are no latency 0
    assert r["sync_to_tpdo_us"]["p50"] == pytest.approx(50.0)


def test_jitter_is_per_run_not_across_runs():
    a, b = _run(50), _run(50)
    for k in ("slot_s", "sync_s"):
        b[k] += 7.0  # the next shot starts seconds later
    b["sync_s"][20] += 0.2e-3  # one SYNC 200 us late: two periods off by 200 us
    r = loop_probe.count_cycles([a, b])
    assert r["cycles"] == 98
    assert r["sync_jitter_us_p99"] == pytest.approx(200.0, rel=0.05)
    assert r["late_sync_per_1e4"] == 0.0


def test_the_threshold_of_a_late_sync():
    run = _run(3)
    run["sync_s"][1] += loop_probe.LATE_SYNC_S * 0.99
    run["sync_s"][2] += loop_probe.LATE_SYNC_S * 1.01
    f = loop_probe.classify(**run)
    assert f["late_sync"].tolist() == [False, False, True]


class _Record:
    """The columns of a :class:`immhil.record.run.RunRecord` that bench_loop reads."""

    def __init__(self, cols: dict) -> None:
        self.cols, self.n = cols, len(cols["sync_s"])

    def __getitem__(self, name: str) -> np.ndarray:
        return self.cols[name]


def test_loop_columns_recover_slot_answer_and_late_from_the_record():
    n = 6
    slot = 5.0 + np.arange(n) * T
    sync = slot + np.array([0, 10, 0, 0, 600, 0]) * 1e-6
    rpdo = np.array([150.0, 150.0, 820.0, 810.0, 500.0, 150.0])
    t_done = sync + rpdo * 1e-6
    rec = _Record({
        "sync_s": sync, "rpdo_us": rpdo, "slack_us": (slot + T - t_done) * 1e6,
        "fresh": np.array([1, 1, 0, 0, 1, 1.0]),
        "rx_latency_us": np.array([60.0, 70.0, 0.0, 0.0, 80.0, 90.0]),  # 0: a time-out
    })  # fmt: skip
    # the TPDOs of cycle 2 (counter 3) came in cycle 3 (counter 4); counters 1..240
    stale = [(3, "0x181 echoes SYNC 3, not 4"), (3, "0x281 echoes SYNC 3, not 4")]
    cols = bench_loop.loop_columns(rec, stale, 240, T)
    np.testing.assert_allclose(cols["slot_s"], slot, atol=1e-9)
    assert np.isnan(cols["answer_us"][2]) and np.isnan(cols["answer_us"][3])
    assert cols["answer_us"][1] == 70.0
    assert cols["late"].tolist() == [False, False, True, False, False, False]
    c = bench_loop.loop_probe.count_cycles([cols], skip_first=0)["counts"]
    assert (c["late_tpdo"], c["timeout_tpdo"], c["late_rpdo"], c["late_sync"]) == (1, 1, 1, 1)
    assert c["miss"] == 3  # 2, 3 (held), 4 (late SYNC -> RPDO after the next slot)


def test_loop_columns_take_the_loops_own_timing_columns():
    n = 4
    slot = 7.0 + np.arange(n) * T
    rec = _Record({
        "sync_s": slot + 20e-6, "rpdo_us": np.full(n, 200.0), "slack_us": np.full(n, 780.0),
        "fresh": np.array([1, 0, 0, 1.0]),  # cycle 2 held for a rejection, not for timing
        "rx_latency_us": np.array([50.0, 0.0, 60.0, 55.0]),
        "slot_s": slot, "rx_complete": np.array([1, 0, 1, 1.0]),
        "tpdo_late": np.array([0, 1, 0, 0.0]),
    })  # fmt: skip
    cols = bench_loop.loop_columns(rec, [], 240, T)  # the stale events are not needed
    np.testing.assert_array_equal(cols["slot_s"], slot)
    assert np.isnan(cols["answer_us"][1]) and cols["answer_us"][2] == 60.0
    assert cols["late"].tolist() == [False, True, False, False]
    c = bench_loop.loop_probe.count_cycles([cols], skip_first=0)["counts"]
    assert (c["miss"], c["late_tpdo"], c["timeout_tpdo"]) == (1, 1, 0)


def test_a_stale_frame_across_the_counter_wrap_marks_the_right_cycle():
    n = 4
    slot = np.arange(n) * T
    rec = _Record({
        "sync_s": slot.copy(), "rpdo_us": np.full(n, 100.0),
        "slack_us": np.full(n, 900.0), "fresh": np.array([1, 0, 0, 1.0]),
        "rx_latency_us": np.array([50.0, 0.0, 0.0, 50.0]),
    })  # fmt: skip
    cols = bench_loop.loop_columns(rec, [(3, "0x181 echoes SYNC 240, not 2")], 240, T)
    assert cols["late"].tolist() == [False, True, False, False]


def test_a_short_probe_counts_every_cycle():
    from immhil import rt

    placement = rt.decide(
        rt.probe(), inverter_cpu=rt.ANY_CPU, inverter_poll=False, inverter_policy=rt.OTHER,
        gateway_cpu=rt.ANY_CPU, gateway_policy=rt.OTHER,
    )  # fmt: skip
    r = loop_probe.run_probe(0.3, placement)
    assert r["cycles"] == 299
    c = r["counts"]
    assert c["incomplete"] == c["late_tpdo"] + c["timeout_tpdo"]
    assert max(c["incomplete"], c["late_rpdo"]) <= c["miss"] <= c["incomplete"] + c["late_rpdo"]
    assert "blocks" in r["placement"]


ROOT = Path(loop_probe.__file__).resolve().parents[1]


@pytest.mark.parametrize("command", [["tools/loop_probe.py"], ["-m", "tools.loop_probe"]])
def test_bad_options_give_one_line(command):
    """As a script and as a module of the tools package, from the repository root."""
    for args in (["--slave-cpu", "x"], ["--seconds", "0"], ["--master-cpu", "99"]):
        p = subprocess.run(
            [sys.executable, *command, *args], cwd=ROOT, capture_output=True, text=True,
            timeout=60,
        )  # fmt: skip
        assert p.returncode == 2, p.stderr
        assert "Traceback" not in p.stderr
        assert p.stderr.strip().splitlines()[-1].startswith("loop_probe.py: error:")
