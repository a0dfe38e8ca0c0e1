"""Metrics of a run, as in the paper's Tab. I/II, plus what commissioning engineers look at.

All metrics come from the signals as the gateway receives them, computed the same way in every
harness (docs/design.md section 5), so a run against a real machine reports the same figures and a
lockstep HIL run reports exactly those of the offline simulation. The screw velocity is not
measured: it is the central difference of the measured position over +-2 cycles (4 ms at
1 kHz), which keeps the noise of a 2 um position sensor at about 0.7 mm/s while resolving the
paper's velocity transients (tens of ms).

Edge units in the keys: mm/s, bar, rpm, s.

:func:`compute_metrics` works on plain signals; :func:`run_metrics` is the metrics object of a
run record (the received signals, the ``truth`` block where the record has the plant's true
states, the solver statistics), and :func:`interpolate_held` prepares a gateway record for it.
A phase that never ran has no metrics block (absent, not 0). :func:`phase_lines` and
:func:`limit_line` say them in words for the console and the reports.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from immhil.units import BAR, MM, RPM

if TYPE_CHECKING:
    from immhil.config import MachineParams, ScenarioParams


def screw_velocity(x_s: np.ndarray, T_s: float, half_width: int = 2) -> np.ndarray:
    """Central difference of ``x_s`` over ``+-half_width`` samples [m/s] (one-sided at ends)."""
    x = np.asarray(x_s, dtype=float)
    n = x.size
    v = np.zeros(n)
    if n < 2:
        return v
    i = np.arange(n)
    lo = np.clip(i - half_width, 0, n - 1)
    hi = np.clip(i + half_width, 0, n - 1)
    span = (hi - lo) * T_s
    ok = span > 0
    v[ok] = (x[hi[ok]] - x[lo[ok]]) / span[ok]
    return v


def _pos(a: np.ndarray) -> float:
    return float(np.max(np.maximum(a, 0.0))) if a.size else 0.0


def compute_metrics(
    *,
    T_s: float,
    phase: np.ndarray,
    x_s: np.ndarray,
    p_h: np.ndarray,
    v_d: np.ndarray,
    p_d: np.ndarray,
    p_limit: float,
    n_p: np.ndarray | None = None,
    tau_el: np.ndarray | None = None,
    t_pack: np.ndarray | None = None,
    v_s: np.ndarray | None = None,
    machine: MachineParams | None = None,
) -> dict:
    """The ``fill`` / ``pack`` metrics and the engineer's extras of one run.

    A phase that never ran has no block: a run stopped in filling has no ``pack`` metrics
    (and no switch-over extras) rather than zeros that would read as a perfect score.

    Parameters
    ----------
    T_s
        Cycle time [s].
    phase : (n,) int
        Phase code per cycle (0 fill, 1 pack, 2 done).
    x_s, p_h : (n,)
        Screw position [m] and hydraulic pressure [Pa] (as received, or true).
    v_d : (n,)
        ``v_s^d(x_s)`` at each cycle [m/s].
    p_d : (n,)
        ``p_h^d(t)`` at each cycle [Pa] (meaningful in packing).
    p_limit
        ``p_h^max`` during filling [Pa].
    n_p, tau_el : (n,), optional
        Pump speed [rev/s] and torque [Nm] for the limit checks (needs ``machine``).
    t_pack : (n,), optional
        Time since switch-over [s].
    v_s : (n,), optional
        The screw velocity to use instead of differentiating ``x_s`` (true velocity).
    """
    phase = np.asarray(phase)
    v = screw_velocity(x_s, T_s) if v_s is None else np.asarray(v_s)
    fill = phase == 0
    pack = phase == 1
    out: dict = {}
    ev = v - v_d
    if fill.any():  # a phase that never ran has no metrics (absent, not 0)
        out["fill"] = {
            "mean_abs_v_error_mm_s": float(np.mean(np.abs(ev[fill])) / MM),
            "max_v_violation_mm_s": _pos(v_d[fill] - v[fill]) / MM,
            "max_p_overshoot_bar": _pos(p_h[fill] - p_limit) / BAR,
            "duration_s": float(fill.sum() * T_s),
        }
    if pack.any():
        out["pack"] = {
            "mean_abs_p_error_bar": float(np.mean(np.abs(p_h[pack] - p_d[pack])) / BAR),
            "max_v_violation_mm_s": _pos(v_d[pack] - v[pack]) / MM,
            "duration_s": float(pack.sum() * T_s),
        }
    extra: dict = {}
    if pack.any():
        i = int(np.argmax(pack))
        extra["switchover_time_s"] = float(i * T_s)
        extra["switchover_position_mm"] = float(x_s[i] / MM)
        w = pack & (np.arange(phase.size) < i + int(0.3 / T_s))
        # the pressure peak after switch-over (mold full, drive still moving) ...
        extra["pack_p_rise_after_switchover_bar"] = _pos(p_h[w] - p_h[i]) / BAR
        # ... and the overshoot beyond p_h^d in the direction the pressure had to go
        if p_h[i] > p_d[i]:
            extra["pack_p_overshoot_bar"] = _pos(p_d[w] - p_h[w]) / BAR
        else:
            extra["pack_p_overshoot_bar"] = _pos(p_h[w] - p_d[w]) / BAR
        # settling: first time after switch-over from which |p_h - p_h^d| stays within 1 bar
        # until the packing profile next changes its value (or packing ends). A controller
        # with preview (the MPC sees p_h^d over its horizon) leaves the band early, toward the
        # next value: that trailing excursion is anticipation, not a failure to settle.
        seg_end = i
        while (
            seg_end + 1 < phase.size
            and pack[seg_end + 1]
            and abs(p_d[seg_end + 1] - p_d[i]) < 0.5 * BAR
        ):
            seg_end += 1
        dev = p_h[i : seg_end + 1] - p_d[i : seg_end + 1]
        err = np.abs(dev)
        nxt = seg_end + 1
        if nxt < phase.size and pack[nxt]:
            ahead = np.sign(p_d[nxt] - p_d[i])  # where the profile goes next
            n = err.size
            while n > 0 and err[n - 1] > 1.0 * BAR and np.sign(dev[n - 1]) == ahead:
                n -= 1
            err = err[:n]
        outside = np.nonzero(err > 1.0 * BAR)[0]
        if outside.size == 0:
            extra["pack_settling_time_s"] = 0.0
        elif outside[-1] < err.size - 1:
            extra["pack_settling_time_s"] = float((outside[-1] + 1) * T_s)
        else:
            extra["pack_settling_time_s"] = None  # never settled in this segment
    if machine is not None and n_p is not None:
        d = machine.drive
        dn = np.diff(n_p) / T_s
        extra["n_p_limit_violation_rpm"] = _pos(np.abs(n_p) - d.n_max) / RPM
        # dn_min..dn_max bound the drive's ramped speed REFERENCE (servo.py, 0x2201), which the
        # gateway does not see; the measured speed's rate is its speed loop's, which catches up
        # its ramp faster than the ramp (docs/mpc.md, "The drive's ramp and the measured
        # acceleration"): how far beyond, not a limit broken.
        extra["dn_p_beyond_ramp_rpm_s"] = max(_pos(dn - d.dn_max), _pos(d.dn_min - dn)) / RPM
        if tau_el is not None:
            extra["tau_el_limit_violation_Nm"] = _pos(np.abs(tau_el) - d.tau_max)
    out["extra"] = extra
    return out


def interpolate_held(cols: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The received signals with every held cycle (``fresh == 0``) interpolated linearly
    between the valid cycles around it, for the metrics: a held position repeated in the
    record would show as a stop and a jump of the screw (a velocity spike of tens of mm/s in
    the +-2 ms difference of :func:`screw_velocity`) that did not happen. ``cycles.csv`` keeps
    the values the controller was given."""
    fresh = cols.get("fresh")
    if fresh is None or fresh.size == 0:
        return cols
    ok = fresh > 0
    if ok.all() or not ok.any():
        return cols
    k = np.arange(fresh.size, dtype=float)
    out = dict(cols)
    for c in ("x_s", "p_h", "n_p", "tau_el"):
        out[c] = np.interp(k, k[ok], cols[c][ok])
    return out


def run_metrics(
    cols: dict[str, np.ndarray], machine: MachineParams, scenario: ScenarioParams, T_s: float
) -> dict:
    """Metrics of a run record (column -> SI array, :mod:`immhil.record.schema`): from the
    received signals, the solver statistics and, where the record has the plant's true
    states, the ``truth`` block."""
    vx = np.asarray(scenario.v_x)
    vv = np.asarray(scenario.v_v)
    p_d = np.nan_to_num(cols["p_d"])
    received = compute_metrics(
        T_s=T_s, phase=cols["phase"], x_s=cols["x_s"], p_h=cols["p_h"], v_d=cols["v_d"],
        p_d=p_d, p_limit=scenario.p_limit, n_p=cols["n_p"], tau_el=cols["tau_el"],
        t_pack=cols["t_pack"], machine=machine,
    )  # fmt: skip
    out = {k: received[k] for k in ("fill", "pack", "extra") if k in received}
    if "x_s_true" in cols and np.isfinite(cols["x_s_true"]).all():
        truth = compute_metrics(
            T_s=T_s, phase=cols["phase"], x_s=cols["x_s_true"], p_h=cols["p_h_true"],
            v_d=np.interp(cols["x_s_true"], vx, vv), p_d=p_d, p_limit=scenario.p_limit,
            v_s=cols["v_s_true"],
        )  # fmt: skip
        out["truth"] = {k: truth[k] for k in ("fill", "pack") if k in truth}
    us = cols["solve_us"][np.isfinite(cols["solve_us"])]
    it = cols["iterations"][np.isfinite(cols["iterations"])]
    out["solver"] = {
        "median_us": float(np.median(us)) if us.size else None,
        "p99_us": float(np.percentile(us, 99)) if us.size else None,
        "max_us": float(us.max()) if us.size else None,
        "max_iterations": int(it.max()) if it.size else None,
    }
    return out


def phase_lines(m: dict) -> list[str]:
    """The metrics of filling and packing (Tab. I/II) as one line each; a phase that never
    ran says so instead of showing zeros. Empty if no cycle ran (no ``fill`` block)."""
    if "fill" not in m:
        return []
    f = m["fill"]
    lines = [
        f"filling  {f['duration_s']:.3f} s: mean |v_s - v_s^d| "
        f"{f['mean_abs_v_error_mm_s']:.2f} mm/s, max v_s < v_s^d "
        f"{f['max_v_violation_mm_s']:.2f} mm/s, max p_h over p_h^max "
        f"{f['max_p_overshoot_bar']:.2f} bar"
    ]
    p = m.get("pack")
    if p:
        lines.append(
            f"packing  {p['duration_s']:.3f} s: mean |p_h - p_h^d| "
            f"{p['mean_abs_p_error_bar']:.3f} bar, max v_s < v_s^d "
            f"{p['max_v_violation_mm_s']:.2f} mm/s"
        )
    else:
        lines.append("packing  never reached: no packing metrics")
    return lines


def limit_line(extra: dict) -> str | None:
    """The drive limits the measured signals went beyond, in one line (None without the
    limit checks): ``n_p`` over ``n_max``, ``tau_el`` over ``tau_max``; then how far the
    measured acceleration (the difference of the measured speed over one cycle) went beyond
    the drive's ramp ``dn_min..dn_max``, which bounds the drive's speed reference, not its
    speed: the speed loop catching up its ramp, said as such (it was "dn_p/dt outside its
    limits by 6760 rpm/s" on every clean run)."""
    keys = (
        ("n_p_limit_violation_rpm", "|n_p| over n_max by {:.0f} rpm"),
        ("tau_el_limit_violation_Nm", "|tau_el| over tau_max by {:.1f} Nm"),
    )
    have = [(extra[k], text) for k, text in keys if extra.get(k) is not None]
    if not have:
        return None
    over = [text.format(v) for v, text in have if v > 0]
    line = (
        "drive limits (measured): " + ", ".join(over)
        if over
        else "drive limits: measured speed and torque within them"
    )
    ramp = extra.get("dn_p_beyond_ramp_rpm_s")
    if ramp:
        line += (
            f"; the speed loop accelerated the pump up to {ramp:.0f} rpm/s beyond the "
            "drive's ramp, catching up its reference"
        )
    return line
