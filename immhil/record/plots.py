"""Plots of runs in the spirit of the paper's figures (PNG, matplotlib, edge units).

* :func:`plot_run`: one run like Fig. 7: screw velocity with ``v_s^d`` and the measured
  (differentiated) velocity, hydraulic pressure with ``p_h^max`` and ``p_h^d``, pump speed and
  setpoint with the speed limits and the acceleration limits shaded, motor torque, melt flow
  ``q_no`` and its estimate.
* :func:`plot_compare`: several runs of one scenario on one figure (Fig. 8: MPC vs SOA;
  Figs. 9-11: families over pressure limits or molds; Figs. 12-13: melt cushion).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from immhil.record.metrics import screw_velocity
from immhil.units import BAR, CM3, MM, RPM


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _switch_time(cols: dict[str, np.ndarray]) -> float | None:
    pack = np.nonzero(cols["phase"] >= 1)[0]
    return float(cols["t"][pack[0]]) if pack.size else None


def _finish(plt, fig, ax, title: str, path: Path, t_switch: float | None) -> Path:
    """Grid, legends, the switch-over line, title; save the PNG and close the figure."""
    for a in ax:
        a.grid(alpha=0.3)
        if a.get_legend_handles_labels()[0]:
            a.legend(loc="best", fontsize=8)
        if t_switch is not None:
            a.axvline(t_switch, color="grey", lw=0.8, ls="-.")
    fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot_run(cols: dict[str, np.ndarray], machine: object, title: str, path: Path) -> Path:
    """Fig. 7-style overview of one run; returns the PNG path."""
    plt = _plt()
    t = cols["t"]
    T_s = machine.drive.T_s
    v_meas = screw_velocity(cols["x_s"], T_s)
    fig, ax = plt.subplots(5, 1, figsize=(9, 12), sharex=True)
    if "v_s_true" in cols:
        ax[0].plot(t, cols["v_s_true"] / MM, label="v_s (plant)", lw=1.2)
    ax[0].plot(t, v_meas / MM, label="v_s (from measured x_s)", lw=0.6, alpha=0.7)
    ax[0].plot(t, cols["v_d"] / MM, "--", color="k", label="v_s^d(x_s)", lw=1.0)
    ax[0].set_ylabel("screw velocity [mm/s]")
    ax[1].plot(t, cols["p_h"] / BAR, label="p_h (measured)", lw=1.0)
    fill = cols["phase"] == 0
    ax[1].plot(t[fill], cols["p_limit"][fill] / BAR, ":", color="r", label="p_h^max")
    ax[1].plot(t, cols["p_d"] / BAR, "--", color="k", label="p_h^d", lw=1.0)
    ax[1].set_ylabel("hydraulic pressure [bar]")
    d = machine.drive
    ax[2].plot(t, cols["n_p_d"] / RPM, label="n_p^d (setpoint)", lw=1.0)
    ax[2].plot(t, cols["n_p"] / RPM, label="n_p (measured)", lw=1.0)
    ax[2].axhspan(d.n_max / RPM, 1.15 * d.n_max / RPM, color="r", alpha=0.12)
    ax[2].axhspan(
        -1.15 * d.n_max / RPM, -d.n_max / RPM, color="r", alpha=0.12, label="speed limit"
    )
    # np.gradient needs two samples: a record cut after its first cycle has no acceleration
    dn = np.gradient(cols["n_p"], T_s) if t.size >= 2 else np.zeros(t.size)
    at_acc = (dn <= 0.95 * d.dn_min) | (dn >= 0.95 * d.dn_max)
    if at_acc.any():
        ax[2].fill_between(
            t,
            -1.15 * d.n_max / RPM,
            1.15 * d.n_max / RPM,
            where=at_acc,
            color="orange",
            alpha=0.2,
            label="at acceleration limit",
        )
    ax[2].set_ylabel("pump speed [rpm]")
    ax[3].plot(t, cols["tau_el"], label="tau_el (measured)", lw=1.0)
    ax[3].axhline(d.tau_max, color="r", ls=":", lw=0.8)
    ax[3].axhline(-d.tau_max, color="r", ls=":", lw=0.8, label="torque limit")
    ax[3].set_ylabel("motor torque [Nm]")
    if "q_no_true" in cols:
        ax[4].plot(t, cols["q_no_true"] / CM3, label="q_no (plant)", lw=1.0)
    if np.isfinite(cols["q_no_hat"]).any():
        ax[4].plot(t, cols["q_no_hat"] / CM3, label="q_no estimate", lw=1.0)
    ax[4].set_ylabel("melt flow [cm^3/s]")
    ax[4].set_xlabel("t [s]")
    return _finish(plt, fig, ax, title, path, _switch_time(cols))


def plot_compare(
    runs: Sequence[tuple[str, dict[str, np.ndarray]]], machine: object, title: str, path: Path
) -> Path:
    """Several runs on one figure: velocity, pressure, pump speed (Figs. 8-13)."""
    plt = _plt()
    fig, ax = plt.subplots(3, 1, figsize=(9, 9), sharex=True)
    for i, (label, c) in enumerate(runs):
        color = f"C{i}"
        t = c["t"]
        v = c["v_s_true"] if "v_s_true" in c else screw_velocity(c["x_s"], machine.drive.T_s)
        ax[0].plot(t, v / MM, color=color, label=label, lw=1.1)
        ax[0].plot(t, c["v_d"] / MM, "--", color=color, lw=0.7, alpha=0.8)
        ax[1].plot(t, c["p_h"] / BAR, color=color, label=label, lw=1.1)
        fill = c["phase"] == 0
        ax[1].plot(t[fill], c["p_limit"][fill] / BAR, ":", color=color, lw=0.8)
        ax[1].plot(t, c["p_d"] / BAR, "--", color=color, lw=0.7, alpha=0.8)
        ax[2].plot(t, c["n_p"] / RPM, color=color, label=label, lw=1.1)
    ax[0].set_ylabel("v_s [mm/s] (dashed: v_s^d)")
    ax[1].set_ylabel("p_h [bar] (dotted: p_h^max, dashed: p_h^d)")
    ax[2].set_ylabel("n_p [rpm]")
    ax[2].set_xlabel("t [s]")
    return _finish(plt, fig, ax, title, path, None)
