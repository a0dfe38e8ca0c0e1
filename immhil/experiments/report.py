"""``immhil report``: review a run later, from its logs alone.

A run directory of ``immhil sim``, ``immhil run`` or ``immhil demo`` holds ``cycles.csv``
(and ``metrics.json``, ``events.csv``, the frame log, for the demo the fake inverter's
``plant.csv``); a plain python-can frame log (candump ``.log``, ``.asc``, ``.blf``) of any bus
that carries immhil's cyclic frames works too: it is decoded with the frame codec, one record
per SYNC. Either way the report is regenerated: the Fig. 7-style plot and ``report.md`` with a
one-line verdict (how the run ended, whether its record is whole), the run's real-time quality
(mode, deadline misses, held cycles, receive latency), its events and trips, and the metrics
recomputed from the signals (docs/design.md section 5; the scenario gives the references when
they are not in the log). Metrics of a phase that never ran are left out, not shown as 0.

Any run directory gives a report: one cut by a crash (``cycles.csv`` ends mid-line, no
``metrics.json``) is reported as *partial*, one stopped before its first cycle (an empty frame
log, a header-only ``cycles.csv``) as *no cycle*, each with what its logs say.
"""

from __future__ import annotations

import csv
import json
import logging
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import can
import numpy as np

from immhil.bus.codec import FrameCodec
from immhil.control.references import Phase
from immhil.errors import ConfigError, FrameError
from immhil.record.cycles import read_cycles
from immhil.record.metrics import compute_metrics, interpolate_held, limit_line, phase_lines
from immhil.record.plots import plot_run, run_mode, run_title
from immhil.record.schema import PHASE_CODE
from immhil.units import BAR, CM3, MM, RPM

if TYPE_CHECKING:
    from immhil.config import MachineParams, ScenarioParams

log = logging.getLogger(__name__)

PHASE_NAMES = {0: "filling", 1: "packing", 2: "done"}

RUN_FILES = ("cycles.csv", "metrics.json", "events.csv", "frames.*")
"""What makes a directory a run directory (any one of them)."""


def read_frames(path: Path) -> Iterator[can.Message]:
    """The frames of a python-can log, up to the first unreadable record.

    A log cut by a crash ends in a partial line (candump ``.log``, ``.asc``) or a partial
    object (``.blf``); what comes before it is read, the rest is reported once in the log.
    """
    try:
        it = iter(can.LogReader(str(path)))
    except Exception as err:  # an empty or cut .blf fails on its file header
        log.warning("%s: unreadable (%s): no frames", path, err)
        return
    n = 0
    while True:
        try:
            msg = next(it)
        except StopIteration:
            return
        except Exception as err:  # python-can raises ValueError, struct.error, ...
            log.warning(
                "%s: unreadable after frame %d (%s): a cut log, reading stops", path, n, err
            )
            return
        n += 1
        yield msg


def cycles_from_frames(path: Path, codec: FrameCodec, T_s: float) -> dict[str, np.ndarray]:
    """Per-SYNC records from a python-can frame log decoded with the frame codec.

    A cycle is a SYNC and the TPDOs that echo its counter; the setpoint is the RPDO of that
    counter. Malformed frames are skipped (and counted in the ``rejected`` entry).
    """
    cycles: dict[int, dict] = {}
    order: list[int] = []
    seq = -1
    current: dict[int | None, int] = {}  # None: the SYNC without counter (sync_overflow 0)
    rejected = 0
    for msg in read_frames(path):
        aid = msg.arbitration_id
        data = bytes(msg.data)
        try:
            if aid == codec.sync_id:
                counter = codec.decode_sync(data)
                seq += 1
                current[counter] = seq
                cycles[seq] = {}
                order.append(seq)
                continue
            if aid == codec.sensor_tpdo_id:
                x, p, _, c = codec.decode_sensor(data)
                rec = cycles.get(current.get(c, -1))
                if rec is not None:
                    rec["x_s"], rec["p_h"] = x, p
            elif aid == codec.drive_tpdo1_id:
                _, n, c = codec.decode_drive_tpdo1(data)
                rec = cycles.get(current.get(c, -1))
                if rec is not None:
                    rec["n_p"] = n
            elif aid == codec.drive_tpdo2_id:
                tau, _, c = codec.decode_drive_tpdo2(data)
                rec = cycles.get(current.get(c, -1))
                if rec is not None:
                    rec["tau_el"] = tau
            elif aid == codec.rpdo_id:
                n_d, _, c = codec.decode_setpoint(data)
                rec = cycles.get(current.get(c, -1))
                if rec is not None:
                    rec["n_p_d"] = n_d
        except FrameError:
            rejected += 1
    keys = ("x_s", "p_h", "n_p", "tau_el", "n_p_d")
    complete = [cycles[s] for s in order if all(k in cycles[s] for k in keys[:4])]
    if not complete:
        raise ConfigError(
            "no complete cycle (SYNC with its three TPDOs) in the frame log", file=str(path)
        )
    cols = {k: np.array([r.get(k, np.nan) for r in complete]) for k in keys}
    n = len(complete)
    cols["k"] = np.arange(n, dtype=float)
    cols["t"] = cols["k"] * T_s
    cols["rejected"] = np.array([rejected])
    return cols


_SIGNALS = ("t", "x_s", "p_h", "n_p", "tau_el")
"""The columns a report needs (as received by the gateway)."""

PLANT_COLUMNS = {
    "x_s_mm": ("x_s_true", MM),
    "v_s_mm_s": ("v_s_true", MM),
    "p_ac_bar": ("p_ac_true", BAR),
    "p_h_bar": ("p_h_true", BAR),
    "n_p_rpm": ("n_p_true", RPM),
    "q_no_cm3_s": ("q_no_true", CM3),
}
"""Columns of the fake inverter's record CSV (:mod:`immhil.emulator.recorder`) -> the
record's plant-truth columns and their scale."""


@dataclass
class Loaded:
    """What a run directory or a frame log holds."""

    cols: dict[str, np.ndarray]
    kind: str
    """What the columns came from (``cycles.csv``, ``frame log frames.log``, ``nothing``)."""
    source: Path
    run_dir: Path | None
    """The run directory (None for a plain frame log)."""
    stored: dict | None = None
    """Its ``metrics.json`` (None: there is none, or it is cut)."""
    cut: str | None = None
    """Why the record is known to be cut (None: it is not)."""
    events: list[tuple[int | None, str, str]] = field(default_factory=list)
    frames_empty: bool = False
    """The run directory's frame log is empty (nothing was seen on the bus)."""
    truth: str | None = None
    """Where the plant's true states come from (``cycles.csv`` of a simulation, the fake
    inverter's ``plant.csv``), None: the record has none."""


def _csv_cut(path: Path, rows: int) -> str | None:
    """Why ``cycles.csv`` is known to be cut (its last line has no line end, or a line is
    unreadable), None if it is whole."""
    data = path.read_bytes()
    if not data:
        return None
    if not data.endswith((b"\n", b"\r")):
        return f"{path.name} ends in the middle of a line"
    lines = data.count(b"\n") - 1
    if rows < lines:
        return f"{path.name} is unreadable after {rows} of its {lines} cycles"
    return None


def read_events(path: Path) -> list[tuple[int | None, str, str]]:
    """``events.csv`` as ``(cycle, kind, detail)`` rows (a cut last row is dropped)."""
    if not path.exists():
        return []
    text = path.read_text(errors="replace")
    lines = text.splitlines()
    if lines and not text.endswith(("\n", "\r")):
        lines = lines[:-1]
    out = []
    for row in list(csv.reader(lines))[1:]:
        if len(row) < 2:
            continue
        try:
            k = int(row[0]) if row[0] not in ("", "None") else None
        except ValueError:
            k = None
        out.append((k, row[1], row[2] if len(row) > 2 else ""))
    return out


def with_plant_truth(cols: dict[str, np.ndarray], path: Path) -> dict[str, np.ndarray]:
    """The record with the plant's true states from the fake inverter's record CSV
    (``--record``, the demo's ``plant.csv``) as ``*_true`` columns, or unchanged if there is
    no such file or it does not belong to this record.

    The fake inverter's row ``k`` (SYNC number in the cycle, 1-based) is the gateway's cycle
    ``k - 1``; rows of fault reaction steps (SYNC counter 0) are left out; if the file holds
    several injection cycles, the last one is taken. A plant position further than 0.5 mm
    from the received one means a record of another run: it is not used.
    """
    path = Path(path)
    n = cols["t"].size if "t" in cols else 0
    if n == 0 or not path.exists():
        return cols
    text = path.read_text(errors="replace")
    lines = text.splitlines()
    if lines and not text.endswith(("\n", "\r")):
        lines = lines[:-1]  # cut while the fake inverter was writing it
    rows = list(csv.reader(lines))
    if len(rows) < 2 or not {"cycle", "k", "sync_counter", *PLANT_COLUMNS} <= set(rows[0]):
        log.warning("%s is not a fake inverter record: no plant truth", path)
        return cols
    head = {c: i for i, c in enumerate(rows[0])}
    try:
        body = [r for r in rows[1:] if len(r) == len(head) and float(r[head["sync_counter"]])]
        last = max(int(r[head["cycle"]]) for r in body)
    except ValueError as err:
        log.warning("%s unreadable (%s): no plant truth", path, err)
        return cols
    out = dict(cols)
    truth = {name: np.full(n, np.nan) for name, _ in PLANT_COLUMNS.values()}
    for r in body:
        if int(r[head["cycle"]]) != last:
            continue
        k = int(r[head["k"]]) - 1
        if 0 <= k < n:
            for c, (name, scale) in PLANT_COLUMNS.items():
                truth[name][k] = float(r[head[c]]) * scale
    ok = np.isfinite(truth["x_s_true"])
    if not ok.any() or np.nanmedian(np.abs(truth["x_s_true"][ok] - cols["x_s"][ok])) > 0.5 * MM:
        log.warning("%s does not match the record's positions: no plant truth", path)
        return cols
    out.update(truth)
    return out


def _load(source: Path, machine: MachineParams) -> Loaded:
    """The record of a run directory (its ``cycles.csv``, or its frame log if the CSV is
    missing or holds no cycle) or of a frame log, with what the directory says besides."""
    if not source.is_dir():
        if not source.exists():
            raise ConfigError("no such run directory or frame log", file=str(source))
        codec = FrameCodec.from_devices(rated_torque_Nm=machine.drive.tau_max)
        cols = cycles_from_frames(source, codec, machine.drive.T_s)
        return Loaded(cols, f"frame log {source.name}", source, None)
    if not any(any(source.glob(p)) for p in RUN_FILES):
        raise ConfigError(
            "not a run directory: neither cycles.csv, metrics.json, events.csv nor a frames.* "
            "log in it",
            file=str(source),
        )
    csv_path = source / "cycles.csv"
    frames = sorted(source.glob("frames.*"))
    res = Loaded({}, "nothing", source, source)
    res.stored = _stored_metrics(source / "metrics.json")
    if (res.stored or {}).get("kind") == "compare" and not csv_path.exists():
        raise ConfigError(
            "the output of immhil compare, not of one run: its metrics.json holds each "
            "controller's metrics and compare.png is its plot",
            file=str(source),
        )
    res.events = read_events(source / "events.csv")
    res.frames_empty = bool(frames) and frames[0].stat().st_size == 0
    if csv_path.exists():
        res.cols = _checked(read_cycles(csv_path), csv_path)
        res.kind = "cycles.csv"
        if _cycles(res.cols):
            res.cut = _csv_cut(csv_path, _cycles(res.cols))
    if not _cycles(res.cols) and frames and not res.frames_empty:
        if csv_path.exists():
            log.warning("%s holds no complete cycle: reading %s", csv_path, frames[0].name)
        codec = FrameCodec.from_devices(rated_torque_Nm=machine.drive.tau_max)
        try:
            res.cols = cycles_from_frames(frames[0], codec, machine.drive.T_s)
            res.kind = f"frame log {frames[0].name}"
        except ConfigError:
            res.cols = {}
    if "x_s_true" in res.cols:
        res.truth = "cycles.csv"
    elif _cycles(res.cols) and (source / "plant.csv").exists():
        res.cols = with_plant_truth(res.cols, source / "plant.csv")
        res.truth = "plant.csv" if "x_s_true" in res.cols else None
    return res


def _cycles(cols: dict[str, np.ndarray]) -> int:
    return int(cols["t"].size) if "t" in cols else 0


def _checked(cols: dict[str, np.ndarray], path: Path) -> dict[str, np.ndarray]:
    """``cols`` if it has the signals a report needs (or no column at all: an empty file),
    else a clear error."""
    missing = [c for c in _SIGNALS if c not in cols]
    if cols and missing:
        raise ConfigError(
            f"not the cycles.csv of a run: no column {', '.join(missing)}", file=str(path)
        )
    return cols


def _stored_metrics(path: Path) -> dict | None:
    """The ``metrics.json`` of the run, or None if there is none or it is cut."""
    if not path.exists():
        return None
    try:
        stored = json.loads(path.read_text())
    except ValueError as err:
        log.warning("%s unreadable (%s): ignored", path, err)
        return None
    return stored if isinstance(stored, dict) else None


def _with_references(
    cols: dict[str, np.ndarray], scenario: ScenarioParams | None, T_s: float
) -> None:
    """Fill in ``v_d``, ``p_limit`` and (for a frame log) the phases and ``p_d`` from the
    scenario; what cannot be known becomes NaN."""
    n = cols["t"].size
    if scenario is not None:
        vx, vv = np.asarray(scenario.v_x), np.asarray(scenario.v_v)
        cols.setdefault("v_d", np.interp(cols["x_s"], vx, vv))
        cols.setdefault("p_limit", np.full(n, scenario.p_limit))
        if "phase" not in cols:  # a frame log: replay the phase logic on the measurements
            from immhil.control.references import PhaseLogic, References

            logic = PhaseLogic(scenario, T_s)
            refs = References(scenario, T_s)
            phase = np.empty(n)
            p_d = np.full(n, np.nan)
            for k in range(n):
                ph = logic.update(k, float(cols["x_s"][k]), float(cols["p_h"][k]))
                phase[k] = PHASE_CODE[ph]
                if ph.value != "fill":
                    p_d[k] = refs.p_d(logic.t_pack(k))
            cols["phase"], cols["p_d"] = phase, p_d
    for name in ("phase", "v_d", "p_d", "p_limit", "q_no_hat", "n_p_d"):
        cols.setdefault(name, np.full(n, np.nan))


def _metrics(cols: dict[str, np.ndarray], machine: MachineParams, T_s: float) -> dict | None:
    """The paper's metrics, if the record has phases and references."""
    if not (np.isfinite(cols["phase"]).all() and np.isfinite(cols["v_d"]).all()):
        return None
    p_limit = cols["p_limit"]
    return compute_metrics(
        T_s=T_s, phase=cols["phase"], x_s=cols["x_s"], p_h=cols["p_h"], v_d=cols["v_d"],
        p_d=np.nan_to_num(cols["p_d"]),
        p_limit=float(np.nanmax(p_limit)) if np.isfinite(p_limit).any() else np.inf,
        n_p=cols["n_p"], tau_el=cols["tau_el"], machine=machine,
    )  # fmt: skip


MODES = {"lockstep": "lockstep HIL", "real-time": "real-time HIL"}
"""``metrics.json``'s ``mode`` -> how reports name it."""

END_REASONS = {
    "fill_timeout": "filling did not reach the switch-over in time (fill timeout)",
    "no_measurement": "no valid measurement to compute a setpoint from",
    "max_cycles": "the cycle budget of the record ran out",
    "not_started": "the cyclic phase never started",
}
"""``metrics.json``'s ``stop_reason`` of an incomplete cycle without a trip -> words."""


@dataclass(frozen=True)
class Outcome:
    """How a run ended, as its logs say."""

    status: str
    """``complete``, ``safe stop``, ``interrupted``, ``incomplete``, ``no cycle`` or ``record``
    (only the record says anything: a frame log, or a run without ``metrics.json``)."""
    partial: bool
    """The record does not hold the whole run (cut, or no ``metrics.json``)."""
    verdict: str
    """One line."""
    stop: tuple[int, str] | None = None
    """``(cycle, text)`` of a safe stop or an interruption (for the plot)."""


def _phase_at(cols: dict[str, np.ndarray], k: int | None) -> str:
    phase = cols.get("phase")
    if phase is None or not phase.size or k is None:
        return "phase unknown"
    v = phase[min(max(k, 0), phase.size - 1)]
    return PHASE_NAMES.get(int(v), "phase unknown") if np.isfinite(v) else "phase unknown"


def _partial_reasons(run: Loaded, n: int) -> list[str]:
    st = run.stored or {}
    why = []
    if run.cut:
        why.append(run.cut)
    if run.run_dir is not None and run.stored is None:
        why.append("no metrics.json (the run was killed, crashed or is still running)")
    if isinstance(st.get("cycles"), int) and st["cycles"] > n > 0:
        why.append(f"{run.kind} holds {n} of the run's {st['cycles']} cycles")
    return why


def _stop_of(run: Loaded, n: int) -> tuple[str | None, int | None, str | None, bool]:
    """Trip reason, its cycle and detail, and whether a signal stopped the run: from
    ``metrics.json`` and, where it is missing, ``events.csv``."""
    st = run.stored or {}
    safety = st.get("safety") or {}
    reason, k = safety.get("stop_reason"), safety.get("stop_cycle")
    detail = safety.get("stop_detail")
    if reason is None:
        trips = [(c, kind[5:], d) for c, kind, d in run.events if kind.startswith("trip:")]
        if trips:
            k, reason, detail = trips[0]
    signals = [c for c, kind, _ in run.events if kind == "stop:signal"]
    signalled = st.get("stop_reason") == "signal" or bool(signals)
    if signalled and reason is None:
        k = signals[0] if signals and signals[0] is not None else n - 1
    return reason, k, detail, signalled


def outcome(run: Loaded, cols: dict[str, np.ndarray]) -> Outcome:
    """The verdict of a run from what its directory holds (or a frame log)."""
    n = _cycles(cols)
    st = run.stored or {}
    reason, k, detail, signalled = _stop_of(run, n)
    why = _partial_reasons(run, n)
    phase = cols.get("phase", np.zeros(0))
    known = phase.size > 0 and bool(np.isfinite(phase).all())
    stop = None
    if n == 0:
        status, core = "no cycle", "NO CYCLE: the run stopped before its first cycle"
        end: Any = st.get("stop_reason")  # a value of metrics.json: anything JSON holds
        if reason:
            core += f" ({reason}{': ' + detail if detail else ''})"
        elif end and end != "not_started":
            core += f" ({END_REASONS.get(end, end)})"
        if run.frames_empty:
            core += (
                "; its frame log is empty: nothing was seen on the bus (was the drive or the "
                "fake inverter running?)"
            )
        elif run.run_dir is not None and run.stored is None:
            core += "; no metrics.json either"
        why = [w for w in why if not w.startswith("no metrics.json")]
    elif reason:
        status = "safe stop"
        core = f"SAFE STOP in cycle {k} ({_phase_at(cols, k)}): {reason}"
        core += f", {detail}" if detail else ""
        stop = (k if k is not None else n - 1, f"SAFE STOP in cycle {k}: {reason}")
    elif signalled:
        status = "interrupted"
        core = f"INTERRUPTED in cycle {k} ({_phase_at(cols, k)}): SIGINT/SIGTERM, ramped down"
        stop = (k if k is not None else n - 1, f"INTERRUPTED in cycle {k} (SIGINT/SIGTERM)")
    elif st.get("completed") is True and not why:
        status, core = "complete", f"COMPLETE: filling and packing ran to the end ({n} cycles)"
    elif st.get("completed") is False:
        end = st.get("stop_reason")
        status = "incomplete"
        core = f"INCOMPLETE: {END_REASONS.get(end, 'the cycle did not end')}, {n} cycles"
    else:
        status = "record"
        if not known:
            core = f"{n} cycles decoded; phases unknown (give --scenario for them)"
        elif phase[-1] == PHASE_CODE[Phase.DONE]:
            core = f"the record reaches the end of packing ({n} cycles)"
        else:
            core = f"the record ends in {_phase_at(cols, n - 1)} after {n} cycles"
        if st.get("completed") is True:  # the run did, its record does not hold all of it
            core = f"the run completed (metrics.json), {core}"
    if n and known and not (phase >= 1).any():
        core += "; packing never reached: no packing metrics"
    verdict = f"PARTIAL: {'; '.join(why)}; {core}" if why else core
    return Outcome(status, bool(why), verdict, stop)


def _per_1e4(count: int | None, n: int) -> str:
    if count is None:
        return "not recorded"
    return f"{count} ({count / n * 1e4:.1f} per 10^4 cycles)" if n else f"{count}"


def quality(run: Loaded, cols: dict[str, np.ndarray]) -> dict:
    """Real-time quality of the run: mode, deadline misses and held cycles (count and per
    10^4 cycles), receive latency, rejections, bus errors, the frame log: from
    ``metrics.json`` where it has them, else from the record's columns."""
    st = run.stored or {}
    safety = st.get("safety") or {}
    n = _cycles(cols)
    stored_mode: Any = st.get("mode")  # a value of metrics.json: anything JSON holds
    mode = MODES.get(stored_mode, stored_mode) or run_mode(cols)
    if mode is None and "controller" in st and "safety" not in st:
        mode = "simulation"
    fresh = cols.get("fresh")
    held = safety.get("held_cycles")
    if held is None and fresh is not None:
        held = int((fresh == 0).sum())
    misses = st.get("deadline_misses") if mode != "simulation" else None
    slack = cols.get("slack_us")
    if misses is None and slack is not None:
        misses = int((slack < 0).sum()) + (held or 0 if mode == "real-time HIL" else 0)
    q: dict = {"mode": mode, "cycles": n, "deadline_misses": misses, "held_cycles": held}
    q["deadline_misses_per_1e4"] = misses / n * 1e4 if misses is not None and n else None
    q["held_cycles_per_1e4"] = held / n * 1e4 if held is not None and n else None
    lat = cols.get("rx_latency_us")
    timing = st.get("timing") or {}
    if lat is not None and np.isfinite(lat).any():
        lat = lat[np.isfinite(lat)]
        q["rx_latency_median_us"] = float(np.median(lat))
        q["rx_latency_p99_us"] = float(np.percentile(lat, 99))
    elif "rx_latency_p99_us" in timing:
        q["rx_latency_median_us"] = timing.get("rx_latency_median_us")
        q["rx_latency_p99_us"] = timing["rx_latency_p99_us"]
    if mode == "real-time HIL" and slack is not None and slack.size:
        q["slack_median_us"] = float(np.median(slack))
        q["slack_min_us"] = float(slack.min())
    rejected = safety.get("rejected") or {}
    q["rejected"] = {k: v for k, v in rejected.items() if v}
    q["bus_errors"] = st.get("bus_errors")
    q["frame_log"] = st.get("frame_log")
    kinds: dict[str, list] = {}
    for c, kind, _ in run.events:
        kinds.setdefault(kind, []).append(c)
    q["events"] = {k: len(v) for k, v in kinds.items()}
    return q


def _fmt_us(v: float | None) -> str:
    return "-" if v is None else f"{v:.0f} us"


def _quality_rows(q: dict) -> list[str]:
    n = q["cycles"]
    rows = [
        "| item | value |",
        "|---|---|",
        f"| mode | {q['mode'] or 'not recorded'} |",
        f"| cycles | {n} |",
    ]
    if q["mode"] == "simulation":
        rows.append("| deadline misses | none: a simulation has no deadlines |")
    else:
        rows.append(f"| deadline misses | {_per_1e4(q['deadline_misses'], n)} |")
        rows.append(f"| held cycles | {_per_1e4(q['held_cycles'], n)} |")
    if "rx_latency_p99_us" in q:
        lockstep = " (lockstep: the loop waits for them, no deadline)"
        rows.append(
            f"| receive latency (SYNC to last TPDO) | median "
            f"{_fmt_us(q['rx_latency_median_us'])}, p99 {_fmt_us(q['rx_latency_p99_us'])}"
            f"{lockstep if q['mode'] == 'lockstep HIL' else ''} |"
        )
    if "slack_min_us" in q:
        rows.append(
            f"| deadline slack | median {_fmt_us(q['slack_median_us'])}, min "
            f"{_fmt_us(q['slack_min_us'])} |"
        )
    if q["rejected"]:
        rej = ", ".join(f"{k} {v}" for k, v in q["rejected"].items())
        rows.append(f"| rejected frames | {rej} |")
    if q["bus_errors"] is not None:
        rows.append(f"| bus errors | {q['bus_errors']} |")
    fl = q["frame_log"]
    if fl:
        rows.append(
            f"| frame log | {Path(str(fl.get('file', ''))).name}: {fl.get('frames')} frames, "
            f"{fl.get('error_frames')} error frames, {fl.get('rx_overruns')} receive "
            f"overruns, {fl.get('rx_lost')} lost |"
        )
    return rows


def _event_rows(events: list[tuple[int | None, str, str]]) -> list[str]:
    if not events:
        return ["No events (events.csv is empty or absent)."]
    lines = ["| kind | count | first cycle | last cycle |", "|---|---|---|---|"]
    kinds: dict[str, list] = {}
    for c, kind, _ in events:
        kinds.setdefault(kind, []).append(c)
    for kind, cs in kinds.items():
        known = [c for c in cs if c is not None]
        first = min(known) if known else "-"
        last = max(known) if known else "-"
        lines.append(f"| {kind} | {len(cs)} | {first} | {last} |")
    stops = [e for e in events if e[1].startswith(("trip:", "stop:"))]
    if stops:
        lines += ["", "Trips and stops:", "", "| cycle | kind | detail |", "|---|---|---|"]
        lines += [f"| {c} | {kind} | {d} |" for c, kind, d in stops]
    return lines


def _metric_rows(metrics: dict, stored: dict | None) -> list[str]:
    lines = ["| phase | metric | value |", "|---|---|---|"]
    f, p = metrics.get("fill"), metrics.get("pack")
    if f:
        lines += [
            f"| filling | duration | {f['duration_s']:.3f} s |",
            f"| filling | mean abs(v_s - v_s^d) | {f['mean_abs_v_error_mm_s']:.2f} mm/s |",
            f"| filling | max v_s < v_s^d | {f['max_v_violation_mm_s']:.2f} mm/s |",
            f"| filling | max p_h > p_h^max | {f['max_p_overshoot_bar']:.2f} bar |",
        ]
    if p:
        lines += [
            f"| packing | duration | {p['duration_s']:.3f} s |",
            f"| packing | mean abs(p_h - p_h^d) | {p['mean_abs_p_error_bar']:.3f} bar |",
            f"| packing | max v_s < v_s^d | {p['max_v_violation_mm_s']:.2f} mm/s |",
        ]
    else:
        lines.append("| packing | never reached | no packing metrics |")
    ex = metrics.get("extra", {})
    if "switchover_time_s" in ex:
        settle = ex.get("pack_settling_time_s")
        lines += [
            f"| switch-over | time, position | {ex['switchover_time_s']:.3f} s, "
            f"x_s {ex['switchover_position_mm']:.1f} mm |",
            f"| packing | pressure rise after switch-over | "
            f"{ex['pack_p_rise_after_switchover_bar']:.2f} bar |",
            f"| packing | overshoot beyond p_h^d | {ex['pack_p_overshoot_bar']:.2f} bar |",
            "| packing | settling within 1 bar | "
            + ("not settled |" if settle is None else f"{settle:.3f} s |"),
        ]
    solver = (stored or {}).get("solver") or {}
    if solver.get("median_us") is not None:
        lines.append(
            f"| controller | step time | median {solver['median_us']:.1f} us, p99 "
            f"{solver['p99_us']:.1f} us, max {solver['max_us']:.1f} us |"
        )
    lim = limit_line(ex)
    if lim:
        lines += ["", lim + "."]
    return lines


def _markdown(run: Loaded, res: dict, T_s: float) -> str:
    n, out, q, st = res["cycles"], res["outcome"], res["quality"], run.stored or {}
    name = run.source.name if run.run_dir is None else run.run_dir.name
    lines = [
        f"# Run report: {name}",
        "",
        f"**Verdict: {out.verdict}**",
        "",
        f"- run: {res['title']}",
        f"- source: {run.source} ({run.kind}, {n} cycles, {n * T_s:.3f} s at T_s = "
        f"{T_s * 1e3:g} ms)",
    ]
    if out.partial:
        lines.append("- this is a **partial** record: the metrics cover the cycles it holds")
    lines += ["", "## Real-time quality", "", *_quality_rows(q), ""]
    if run.run_dir is not None:
        lines += ["## Events and trips", "", *_event_rows(run.events), ""]
    lines += ["## Metrics", ""]
    if res["metrics"] is None:
        lines.append(
            "No cycle, or no phases and references in this log: nothing to compute"
            + ("" if n == 0 else " (give the scenario: `--scenario`)")
            + "."
        )
    else:
        lines += [
            "From the signals as the gateway received them, held cycles interpolated "
            "(docs/design.md section 5).",
            "",
            *_metric_rows(res["metrics"], run.stored),
        ]
    lines.append("")
    if st.get("setpoints_sha256"):
        lines += [f"setpoints_sha256 of the run: `{st['setpoints_sha256']}`", ""]
    lines += ["![run](report.png)", ""]
    return "\n".join(lines)


def _prepare(
    source: Path, machine: MachineParams, scenario: ScenarioParams | None
) -> tuple[Loaded, dict[str, np.ndarray], dict]:
    """Load a run, complete its references, judge it; the columns as recorded (to plot) and
    the summary (``cycles``, ``metrics``, ``outcome``, ``quality``, ``title``)."""
    run = _load(Path(source), machine)
    T_s = machine.drive.T_s
    cols = run.cols
    n = _cycles(cols)
    if n:
        _with_references(cols, scenario, T_s)
    metrics = _metrics(interpolate_held(cols), machine, T_s) if n else None
    st = run.stored or {}
    q = quality(run, cols)
    res = {
        "source": str(run.source),
        "cycles": n,
        "metrics": metrics,
        "outcome": outcome(run, cols),
        "quality": q,
        "plant_truth": run.truth,
        "title": run_title(
            st.get("scenario") or getattr(scenario, "name", None),
            st.get("mold"),
            st.get("controller"),
            q["mode"],
        ),
    }
    return run, cols, res


def _plot(
    run: Loaded, cols: dict[str, np.ndarray], res: dict, machine: MachineParams, path: Path
) -> Path:
    out = res["outcome"]
    return plot_run(
        cols, machine, res["title"], path,
        subtitle=out.verdict,
        stop=out.stop, cut=out.partial and bool(run.cut),
    )  # fmt: skip


def run_plot(
    source: Path, machine: MachineParams, path: Path, *, scenario: ScenarioParams | None = None
) -> Path:
    """The plot of a run directory as :func:`build_report` draws it (title, verdict, plant
    truth from ``plant.csv``, held cycles, the stop), into ``path``."""
    run, cols, res = _prepare(Path(source), machine, scenario)
    return _plot(run, cols, res, machine, Path(path))


def build_report(
    source: Path,
    out_dir: Path | None = None,
    *,
    machine: MachineParams,
    scenario: ScenarioParams | None = None,
) -> dict:
    """Regenerate plot and ``report.md`` of a run directory or a frame log.

    Any run directory gives a report, with a verdict: a record cut by a crash is reported
    as partial, with the cycles it holds; one without a single cycle as "no cycle". A path
    that is no run directory, or a frame log without a complete cycle, raises a
    :class:`~immhil.errors.ConfigError` that says so.

    Returns ``{"source", "cycles", "metrics", "verdict", "outcome", "partial", "quality",
    "plant_truth", "title", "files"}``.
    """
    run, cols, res = _prepare(Path(source), machine, scenario)
    src = run.source
    out_dir = Path(out_dir or (src if src.is_dir() else src.parent))
    out_dir.mkdir(parents=True, exist_ok=True)
    png = _plot(run, cols, res, machine, out_dir / "report.png")
    md = out_dir / "report.md"
    md.write_text(_markdown(run, res, machine.drive.T_s))
    out = res.pop("outcome")
    res.update(
        verdict=out.verdict, outcome=out.status, partial=out.partial, files=[str(png), str(md)]
    )
    return res


def console_lines(res: dict) -> list[str]:
    """What ``immhil report`` prints: the run, its metrics, its real-time quality and events;
    the verdict is the last line (after the files), printed by the command."""
    q = res["quality"]
    lines = [f"{res['title']}: {res['cycles']} cycles from {res['source']}"]
    if res["metrics"] is not None:
        lines += [f"  {line}" for line in phase_lines(res["metrics"])]
    n = q["cycles"]
    if q["mode"] != "simulation" and n:
        rt = (  # the mode as it was ("real time:" stood before a lockstep run's counts too)
            f"  {q['mode'] or 'mode not recorded'}: deadline misses "
            f"{_per_1e4(q['deadline_misses'], n)}, held cycles {_per_1e4(q['held_cycles'], n)}"
        )
        if "rx_latency_p99_us" in q and q["mode"] != "lockstep HIL":  # lockstep waits
            rt += f", receive latency p99 {_fmt_us(q['rx_latency_p99_us'])}"
        lines.append(rt)
    if q["events"]:
        ev = ", ".join(f"{k} x{v}" for k, v in q["events"].items())
        lines.append(f"  events: {ev}")
    return lines


__all__ = [
    "Loaded",
    "Outcome",
    "build_report",
    "console_lines",
    "cycles_from_frames",
    "outcome",
    "quality",
    "read_events",
    "read_frames",
    "run_plot",
    "with_plant_truth",
]
