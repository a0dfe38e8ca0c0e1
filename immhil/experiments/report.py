"""``immhil report``: review a run later, from its logs alone.

A run directory of ``immhil sim``, ``immhil run`` or ``immhil demo`` holds ``cycles.csv``
(and ``metrics.json``); a plain python-can frame log (candump ``.log``, ``.asc``, ``.blf``) of
any bus that carries immhil's cyclic frames works too: it is decoded with the frame codec,
one record per SYNC. Either way the report is regenerated: the Fig. 7-style plot and
``report.md`` with the metrics recomputed from the signals (docs/design.md section 5), which need
the scenario for the references when they are not in the log.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterator
from pathlib import Path

import can
import numpy as np

from immhil.bus.codec import FrameCodec
from immhil.errors import ConfigError, FrameError
from immhil.record.cycles import read_cycles
from immhil.record.metrics import compute_metrics, interpolate_held
from immhil.record.plots import plot_run
from immhil.record.schema import PHASE_CODE

log = logging.getLogger(__name__)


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
    current: dict[int, int] = {}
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


def _load(source: Path, machine: object) -> tuple[dict[str, np.ndarray], str, Path, dict | None]:
    """The record of a run directory (its ``cycles.csv``, or its frame log if the CSV is
    missing or holds no cycle) or of a frame log: columns, what they came from, the file, and
    the stored ``metrics.json`` of the directory (None if there is none)."""
    stored = None
    if source.is_dir():
        csv_path = source / "cycles.csv"
        frames = sorted(source.glob("frames.*"))
        cols = read_cycles(csv_path) if csv_path.exists() else {}
        if _cycles(cols) > 0 or not frames:
            if not csv_path.exists():
                raise ConfigError(
                    "neither cycles.csv nor a frames.* log in the directory", file=str(source)
                )
            stored = _stored_metrics(source / "metrics.json")
            return _checked(cols, csv_path), "cycles.csv", source, stored
        if csv_path.exists():
            log.warning("%s holds no complete cycle: reading %s", csv_path, frames[0].name)
        source = frames[0]
    if not source.exists():
        raise ConfigError("no such run directory or frame log", file=str(source))
    codec = FrameCodec.from_devices(rated_torque_Nm=machine.drive.tau_max)
    cols = cycles_from_frames(source, codec, machine.drive.T_s)
    return cols, f"frame log {source.name}", source, stored


def _cycles(cols: dict[str, np.ndarray]) -> int:
    return int(cols["t"].size) if "t" in cols else 0


def _checked(cols: dict[str, np.ndarray], path: Path) -> dict[str, np.ndarray]:
    """``cols`` if it has a cycle and the signals a report needs, else a clear error."""
    missing = [c for c in _SIGNALS if c not in cols]
    if cols and missing:
        raise ConfigError(
            f"not the cycles.csv of a run: no column {', '.join(missing)}", file=str(path)
        )
    if _cycles(cols) == 0:
        raise ConfigError(
            "no complete cycle in the record (the file is empty, holds only its header or is "
            "cut before the end of its first line): nothing to report",
            file=str(path),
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


def _with_references(cols: dict[str, np.ndarray], scenario: object | None, T_s: float) -> None:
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


def _metrics(cols: dict[str, np.ndarray], machine: object, T_s: float) -> dict | None:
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


def _markdown(
    source: Path, kind: str, n: int, T_s: float, metrics: dict | None, stored: dict | None
) -> str:
    lines = [
        f"# Run report: {source}",
        "",
        f"Source: {kind}, {n} cycles ({n * T_s:.3f} s at T_s = {T_s * 1e3:g} ms).",
        "",
    ]
    if metrics is not None:
        f, p = metrics["fill"], metrics["pack"]
        lines += [
            "| phase | metric | value |",
            "|---|---|---|",
            f"| filling | duration | {f['duration_s']:.3f} s |",
            f"| filling | mean abs(v_s - v_s^d) | {f['mean_abs_v_error_mm_s']:.2f} mm/s |",
            f"| filling | max v_s < v_s^d | {f['max_v_violation_mm_s']:.2f} mm/s |",
            f"| filling | max p_h > p_h^max | {f['max_p_overshoot_bar']:.2f} bar |",
            f"| packing | mean abs(p_h - p_h^d) | {p['mean_abs_p_error_bar']:.3f} bar |",
            "",
        ]
    else:
        lines += [
            "Phases or references are not in this log: give the scenario to get the "
            "paper's metrics (`--scenario`).",
            "",
        ]
    if stored is not None:
        lines += [f"setpoints_sha256 of the run: `{stored.get('setpoints_sha256')}`", ""]
    lines += ["![run](report.png)", ""]
    return "\n".join(lines)


def build_report(
    source: Path, out_dir: Path | None = None, *, machine: object, scenario: object | None = None
) -> dict:
    """Regenerate plot and ``report.md`` of a run directory or a frame log.

    A record cut by a crash gives the report of the cycles it holds; one without a single
    complete cycle (an empty ``cycles.csv`` and frame log) raises a
    :class:`~immhil.errors.ConfigError` that says so.
    """
    source = Path(source)
    cols, kind, source, stored = _load(source, machine)
    out_dir = Path(out_dir or (source if source.is_dir() else source.parent))
    out_dir.mkdir(parents=True, exist_ok=True)
    T_s = machine.drive.T_s
    n = cols["t"].size
    _with_references(cols, scenario, T_s)
    cols = interpolate_held(cols)  # as the gateway computed them (held cycles interpolated)
    metrics = _metrics(cols, machine, T_s)
    png = plot_run(cols, machine, f"report: {source.name}", out_dir / "report.png")
    md = out_dir / "report.md"
    md.write_text(_markdown(source, kind, n, T_s, metrics, stored))
    return {"source": str(source), "cycles": n, "metrics": metrics, "files": [str(png), str(md)]}
