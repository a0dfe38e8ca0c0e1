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
from immhil.experiments.sim import CSV_UNITS
from immhil.gateway.bringup import GW_UNITS, interpolate_held
from immhil.record.metrics import compute_metrics
from immhil.record.plots import plot_run

log = logging.getLogger(__name__)


def read_cycles(path: Path) -> dict[str, np.ndarray]:
    """``cycles.csv`` (edge units) back into SI columns; tolerates a truncated last line."""
    inverse = {v[0]: (k, v[1]) for k, v in {**CSV_UNITS, **GW_UNITS}.items()}
    lines = Path(path).read_text().splitlines()
    if not lines:
        raise ConfigError("empty cycles file", file=str(path))
    head = lines[0].split(",")
    rows = []
    for line in lines[1:]:
        cells = line.split(",")
        if len(cells) != len(head):
            break  # a crash can cut the last line
        try:
            rows.append([float(c) for c in cells])
        except ValueError:
            break
    data = np.array(rows, dtype=float).reshape(-1, len(head))
    cols = {}
    for i, name in enumerate(head):
        key, scale = inverse.get(name, (name, 1.0))
        cols[key] = data[:, i] * scale
    return cols


def read_frames(path: Path) -> Iterator[can.Message]:
    """The frames of a python-can log, up to the first unreadable record.

    A log cut by a crash ends in a partial line (candump ``.log``, ``.asc``) or a partial
    object (``.blf``); what comes before it is read, the rest is reported once in the log.
    """
    it = iter(can.LogReader(str(path)))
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


def build_report(
    source: Path, out_dir: Path | None = None, *, machine: object, scenario: object | None = None
) -> dict:
    """Regenerate plot and ``report.md`` of a run directory or a frame log."""
    source = Path(source)
    if source.is_dir():
        csv_path = source / "cycles.csv"
        if not csv_path.exists():
            frames = sorted(source.glob("frames.*"))
            if not frames:
                raise ConfigError(
                    "neither cycles.csv nor a frames.* log in the directory", file=str(source)
                )
            source = frames[0]
        out_dir = out_dir or (source if source.is_dir() else source.parent)
    else:
        out_dir = out_dir or source.parent
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    T_s = machine.drive.T_s
    if source.is_dir():
        cols = read_cycles(source / "cycles.csv")
        kind = "cycles.csv"
        old = source / "metrics.json"
        stored = json.loads(old.read_text()) if old.exists() else None
    elif source.exists():
        codec = FrameCodec.from_devices(rated_torque_Nm=machine.drive.tau_max)
        cols = cycles_from_frames(source, codec, T_s)
        kind = f"frame log {source.name}"
        stored = None
    else:
        raise ConfigError("no such run directory or frame log", file=str(source))
    n = cols["t"].size
    if scenario is not None:
        vx, vv = np.asarray(scenario.v_x), np.asarray(scenario.v_v)
        cols.setdefault("v_d", np.interp(cols["x_s"], vx, vv))
        cols.setdefault("p_limit", np.full(n, scenario.p_limit))
        if "phase" not in cols:  # a frame log: replay the phase logic on the measurements
            from immhil.control.references import PhaseLogic, References
            from immhil.experiments.sim import PHASE_CODE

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
    for name in ("phase", "v_d", "p_d", "p_limit", "q_no_hat"):
        cols.setdefault(name, np.full(n, np.nan))
    metrics = None
    cols = interpolate_held(cols)  # as the gateway computed them (held cycles interpolated)
    if np.isfinite(cols["phase"]).all() and np.isfinite(cols["v_d"]).all():
        metrics = compute_metrics(
            T_s=T_s,
            phase=cols["phase"],
            x_s=cols["x_s"],
            p_h=cols["p_h"],
            v_d=cols["v_d"],
            p_d=np.nan_to_num(cols["p_d"]),
            p_limit=float(np.nanmax(cols["p_limit"]))
            if np.isfinite(cols["p_limit"]).any()
            else np.inf,
            n_p=cols["n_p"],
            tau_el=cols["tau_el"],
            machine=machine,
        )
    png = plot_run(cols, machine, f"report: {source.name}", out_dir / "report.png")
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
    md = out_dir / "report.md"
    md.write_text("\n".join(lines))
    return {"source": str(source), "cycles": n, "metrics": metrics, "files": [str(png), str(md)]}
