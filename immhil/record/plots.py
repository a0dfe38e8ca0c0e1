"""Plots of runs in the spirit of the paper's figures (PNG, matplotlib, edge units).

* :func:`plot_run`: one run like Fig. 7: screw velocity, hydraulic pressure, pump speed with
  its setpoint and limits, motor torque, melt flow ``q_no`` and its estimate.
* :func:`plot_compare`: several runs on one figure (Fig. 8: MPC vs SOA; Figs. 9-11: families
  over pressure limits or molds; Figs. 12-13: melt cushion).

How to read them (docs/results/README.md says the same):

* the background is shaded by phase, filling blue and packing green, and named at the top;
  the dash-dot line is the switch-over, labelled with its time and screw position;
* black dashed lines are references and setpoints, drawn only where they apply:
  ``v_s^d(x_s)`` during filling, ``p_h^d(t)`` during packing, the setpoint ``n_p^d`` the
  gateway sent (steps); red dotted lines and red bands are limits: ``p_h^max`` during filling,
  ``v_s^d(x_s)`` during packing (the screw must not be faster than it: Tab. II's "max v_s <
  v_s^d in packing"), the speed and torque limits; orange bands: the pump accelerating at
  the drive's ramp rate ``dn_min``/``dn_max`` or beyond (the ramp bounds the drive's speed
  reference; its speed loop catches up faster);
* where the run has the plant's true states (the offline simulation, or the fake inverter's
  record of a HIL run) they are the solid line, "plant", and what the gateway received is
  the thin line;
* purple ticks at the bottom of each panel are held cycles (no valid measurement arrived, the
  last one was held and the controller predicted); the velocity from the received position
  and the acceleration band interpolate over them, as the metrics do (differenced, a held
  position made spikes that looked real); a red line is the safe stop, a grey one the end of
  a record that was cut.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from immhil.record.metrics import interpolate_held, screw_velocity
from immhil.units import BAR, CM3, MM, RPM

if TYPE_CHECKING:
    from immhil.config import DriveParams, MachineParams

FILL_COLOR = "#cfe2f3"
PACK_COLOR = "#d9efd3"
HELD_COLOR = "tab:purple"
STOP_COLOR = "tab:red"

CONTROLLER_NAMES = {
    "mpc": "MPC",
    "mpc-paper": "MPC (paper's Tab. IV)",
    "soa": "SOA baseline",
}
"""Controller file name -> how titles and legends name it."""

GLOSSARY = {
    "SOA": "SOA: state of the art, the paper's industrial\nbaseline (PID velocity control, "
    "override PI\npressure limiter, PI packing control)",
    "MPC": "MPC: the paper's model-predictive controller",
}
"""Abbreviations a legend explains when a title or a label uses them."""


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def controller_name(name: str | None) -> str:
    """How a plot names a controller file (``"soa"`` -> ``"SOA baseline"``)."""
    if not name:
        return "controller not recorded"
    return CONTROLLER_NAMES.get(name, name)


def run_title(
    scenario: str | None,
    mold: str | None = None,
    controller: str | None = None,
    mode: str | None = None,
) -> str:
    """``"form-injection / plate, MPC, lockstep HIL"``: what a run's plot title says; a
    piece its logs do not hold is named as missing, not left out. A gateway run (``mode``
    ``... HIL``) without a mold is ``immhil run``'s: the mold is the plant's (the fake
    inverter's, or the machine's), which the gateway cannot know, so the title says that,
    not that a record lost it."""
    head = scenario or "scenario not recorded"
    if mold:
        head += f" / {mold}"
    elif mode is not None and mode.endswith("HIL"):
        head += " (mold: the plant's, not known to the gateway)"
    else:
        head += " (mold not recorded)"
    parts = [head, controller_name(controller)]
    if mode:
        parts.append(mode)
    return ", ".join(parts)


def run_mode(cols: dict[str, np.ndarray]) -> str | None:
    """The harness of a record, read from its columns: ``"simulation"``, ``"lockstep HIL"``
    (the gateway's deadline slack is 0 in every cycle), ``"real-time HIL"``; None for a
    record that does not say (a decoded frame log)."""
    slack = cols.get("slack_us")
    if slack is not None and slack.size:
        return "lockstep HIL" if np.all(slack == 0) else "real-time HIL"
    if "x_s_true" in cols:
        return "simulation"
    return None


def _segments(mask: np.ndarray) -> list[tuple[int, int]]:
    """Index ranges ``[a, b)`` where ``mask`` is true."""
    m = np.r_[False, np.asarray(mask, dtype=bool), False]
    d = np.diff(m.astype(int))
    return list(zip(np.nonzero(d == 1)[0], np.nonzero(d == -1)[0], strict=True))


def _only(mask: np.ndarray, a: np.ndarray) -> np.ndarray:
    """``a`` where ``mask``, NaN elsewhere (a line drawn only where it applies)."""
    return np.where(mask, a, np.nan)


def _band(ax):
    """Transform: x in data, y in axes fraction (for marks at the top or bottom of a panel)."""
    import matplotlib.transforms as mtransforms

    return mtransforms.blended_transform_factory(ax.transData, ax.transAxes)


def _has(cols: dict[str, np.ndarray], name: str) -> bool:
    return name in cols and bool(np.isfinite(cols[name]).any())


def _save(plt, fig, path: Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _title(fig, title: str, subtitle: str | None) -> None:
    """Title and subtitle (wrapped) above the panels; the figure's constrained layout keeps
    room for them and for the legends outside the panels."""
    import textwrap

    sub: list[str] = []
    for part in (subtitle or "").split("; "):  # a verdict breaks between its clauses
        if sub and len(sub[-1]) + len(part) + 2 <= 110:
            sub[-1] += f"; {part}"
        elif part:
            sub += textwrap.wrap(part, 110)
    fig.suptitle("\n".join(textwrap.wrap(title, 110) + sub), fontsize=11)


def _legend(ax, handles=None, labels=None) -> None:
    """The legend outside the panel, on its right: it never hides a trace."""
    if handles is None:
        handles, labels = ax.get_legend_handles_labels()
    if handles:
        ax.legend(
            handles, labels, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8,
            borderaxespad=0.0, frameon=False,
        )  # fmt: skip


def _phase_strip(ax, cols, *, T_s, switch, stop, cut) -> None:
    """The strip above the panels: the phases, named; the switch-over, the stop and the cut
    end labelled (their lines run through every panel)."""
    t = cols["t"]
    span = t[-1] + T_s - t[0]
    tr = _band(ax)
    for code, color, label in ((0, FILL_COLOR, "filling"), (1, PACK_COLOR, "packing")):
        for a, b in _segments(cols["phase"] == code):
            t0, t1 = t[a], t[b - 1] + T_s
            ax.axvspan(t0, t1, color=color, lw=0)
            wide = (t1 - t0) > 0.12 * span
            ax.text(
                0.5 * (t0 + t1) if wide else t0, 0.78, label if wide else f" {label}",
                transform=tr, ha="center" if wide else "left", va="center", fontsize=9,
                fontweight="bold", color="0.25",
            )  # fmt: skip
    if switch is not None:
        ax.text(t[switch[0]], 0.45, f" {switch[1]}", transform=tr, ha="left", va="center",
                fontsize=8, color="0.2")  # fmt: skip
    if stop is not None:
        ax.text(_stop_time(t, stop[0], T_s), 0.14, f"{stop[1]} ", transform=tr, ha="right",
                va="center", fontsize=8, color=STOP_COLOR, fontweight="bold")  # fmt: skip
    if cut:
        ax.text(t[-1], 0.45, "record cut here ", transform=tr, ha="right", va="center",
                fontsize=8, color="0.35")  # fmt: skip
    ax.set_ylim(0, 1)
    ax.set_yticks([])
    for side in ("left", "right", "top"):
        ax.spines[side].set_visible(False)


def _stop_time(t: np.ndarray, k: int, T_s: float) -> float:
    """Time of cycle ``k`` of the record (the last recorded one if the record ends before)."""
    return float(t[0] + min(max(k, 0), t.size - 1) * T_s)


def _switch_over(cols: dict[str, np.ndarray]) -> tuple[int, str] | None:
    """Cycle and description of the switch-over (the first packing cycle), if any."""
    pack = np.nonzero(cols["phase"] == 1)[0]
    if not pack.size:
        return None
    i = int(pack[0])
    return i, f"switch-over at {cols['t'][i]:.3f} s, x_s {cols['x_s'][i] / MM:.1f} mm"


def _marks(ax, cols, *, switch, stop, cut, T_s) -> list:
    """Phase shading, switch-over, held cycles, safe stop and the cut end in one panel;
    returns the handles for a legend."""
    t = cols["t"]
    for code, color in ((0, FILL_COLOR), (1, PACK_COLOR)):
        for a, b in _segments(cols["phase"] == code):
            ax.axvspan(t[a], t[b - 1] + T_s, color=color, alpha=0.45, lw=0, zorder=0)
    handles = []
    if switch is not None:
        h = ax.axvline(t[switch[0]], color="0.3", lw=1.0, ls="-.", zorder=5)
        h.set_label(switch[1])
        handles.append(h)
    fresh = cols.get("fresh")
    if fresh is not None and (fresh == 0).any():
        held = t[fresh == 0]
        (h,) = ax.plot(
            held, np.full(held.size, 0.02), "|", transform=_band(ax), color=HELD_COLOR,
            ms=8, mew=1.0, zorder=6,
        )  # fmt: skip
        h.set_label(f"held cycles ({held.size}): no valid measurement,\nthe last one held")
        handles.append(h)
    if stop is not None:
        h = ax.axvline(_stop_time(t, stop[0], T_s), color=STOP_COLOR, lw=1.8, zorder=5)
        h.set_label(stop[1])
        handles.append(h)
    if cut:
        h = ax.axvline(t[-1], color="0.35", lw=1.4, ls=":", zorder=5)
        h.set_label("end of the record: its file was cut")
        handles.append(h)
    return handles


def _empty_figure(plt, title: str, subtitle: str | None, path: Path) -> Path:
    fig, ax = plt.subplots(figsize=(11, 3), layout="constrained")
    ax.axis("off")
    ax.text(0.5, 0.5, "no cycle recorded: nothing to plot", ha="center", va="center", size=14)
    _title(fig, title, subtitle)
    return _save(plt, fig, path)


def plot_run(
    cols: dict[str, np.ndarray],
    machine: MachineParams,
    title: str,
    path: Path,
    *,
    subtitle: str | None = None,
    stop: tuple[int, str] | None = None,
    cut: bool = False,
) -> Path:
    """Fig. 7-style overview of one run; returns the PNG path.

    Parameters
    ----------
    cols
        The record (column -> SI array, :mod:`immhil.record.schema`); plant truth columns
        (``*_true``) are drawn where present, held cycles (``fresh == 0``) are marked.
    machine
        For the cycle time and the drive's limits.
    title
        First line of the title (:func:`run_title`).
    subtitle
        Second line (the verdict of a report); default: the number of cycles and, unless the
        title says it, the mode read from the record (:func:`run_mode`).
    stop
        ``(cycle, text)`` of a safe stop or an interruption: a red line, labelled.
    cut
        The record ends where its file was cut: the end is marked.
    """
    from matplotlib.lines import Line2D

    plt = _plt()
    t = cols.get("t", np.zeros(0))
    d = machine.drive
    T_s = d.T_s
    n = t.size
    if subtitle is None:
        mode = run_mode(cols)
        subtitle = f"{n} cycles ({n * T_s:.3f} s)"
        if mode and mode not in title:
            subtitle = f"{mode}, {subtitle}"
    if n == 0:
        return _empty_figure(plt, title, subtitle, path)
    cols = dict(cols)
    cols.setdefault("phase", np.full(n, np.nan))
    fill, pack = cols["phase"] == 0, cols["phase"] == 1
    fig, axes = plt.subplots(
        6, 1, figsize=(12, 13.5), sharex=True, layout="constrained",
        gridspec_kw={"height_ratios": (0.6, 3, 3, 3, 2.4, 2.4)},
    )  # fmt: skip
    strip, ax = axes[0], axes[1:]
    _velocity_panel(ax[0], cols, T_s, fill, pack)
    _pressure_panel(ax[1], cols, fill, pack)
    _pump_panel(ax[2], cols, d)
    ax[3].plot(t, cols["tau_el"], color="C0", lw=1.0, label="tau_el (measured by the drive)")
    ax[3].axhline(d.tau_max, color=STOP_COLOR, ls=":", lw=1.0)
    ax[3].axhline(-d.tau_max, color=STOP_COLOR, ls=":", lw=1.0, label="torque limit")
    ax[3].set_ylabel("motor torque [Nm]")
    if _has(cols, "q_no_true"):
        ax[4].plot(t, cols["q_no_true"] / CM3, color="C0", lw=1.3, label="q_no (plant)")
    if _has(cols, "q_no_hat"):
        ax[4].plot(t, cols["q_no_hat"] / CM3, color="C1", lw=1.0, label="q_no (estimate)")
    if not ax[4].lines:
        ax[4].text(0.5, 0.5, "no melt flow in this record (neither plant nor estimate)",
                   transform=ax[4].transAxes, ha="center", va="center", color="0.4")  # fmt: skip
    ax[4].set_ylabel("melt flow [cm^3/s]")
    ax[4].set_xlabel("t [s]")
    switch = _switch_over(cols)
    for i, a in enumerate(ax):
        handles, labels = a.get_legend_handles_labels()
        extra = _marks(a, cols, switch=switch, stop=stop, cut=cut, T_s=T_s)
        if i == 0:  # the marks and the abbreviations are explained once, at the top
            handles += extra
            labels += [h.get_label() for h in extra]
            for text in _glossary(title, []):
                handles.append(Line2D([], [], lw=0))
                labels.append(text)
        a.grid(alpha=0.3)
        _legend(a, handles, labels)
    _phase_strip(strip, cols, T_s=T_s, switch=switch, stop=stop, cut=cut)
    for x, style in ((switch, "-."), (stop, "-")):
        if x is not None:
            strip.axvline(_stop_time(t, x[0], T_s), color="0.3" if x is switch else STOP_COLOR,
                          ls=style, lw=1.0)  # fmt: skip
    span = t[-1] + T_s - t[0]
    strip.set_xlim(t[0] - 0.005 * span, t[-1] + T_s + 0.01 * span)
    _title(fig, title, subtitle)
    return _save(plt, fig, path)


def _held(cols: dict[str, np.ndarray]) -> np.ndarray:
    """True for the held cycles of a record (``fresh == 0``), False for all without ``fresh``."""
    fresh = cols.get("fresh")
    n = cols["t"].size
    return np.zeros(n, bool) if fresh is None or fresh.size != n else np.asarray(fresh) == 0


def _received_velocity(cols: dict[str, np.ndarray], T_s: float) -> np.ndarray:
    """The screw velocity from the received position with the held cycles interpolated
    (:func:`~immhil.record.metrics.interpolate_held`, as the metrics do): a held position
    repeated and then the jump to the next valid one differenced into spikes down to
    -105 mm/s that looked real (issue 28). The held cycles are marked in every panel."""
    return screw_velocity(interpolate_held(cols)["x_s"], T_s)


def _velocity_panel(ax, cols, T_s: float, fill: np.ndarray, pack: np.ndarray) -> None:
    """Screw velocity: plant truth solid, from the received position thin (held cycles
    interpolated); v_s^d as the reference in filling and as the speed limit in packing."""
    t = cols["t"]
    truth = _has(cols, "v_s_true")
    if truth:  # over the noisy differentiated velocity, so that both show
        ax.plot(t, cols["v_s_true"] / MM, color="C0", lw=1.3, zorder=3, label="v_s (plant)")
    label = "v_s (from the received x_s"
    label += ", held cycles interpolated)" if _held(cols).any() else ")"
    ax.plot(
        t, _received_velocity(cols, T_s) / MM, color="C1" if truth else "C0",
        lw=0.7 if truth else 1.0, alpha=0.85, label=label,
    )  # fmt: skip
    if _has(cols, "v_d"):
        v_d = cols["v_d"] / MM
        if fill.any():
            ax.plot(t, _only(fill, v_d), "--", color="k", lw=1.1, zorder=4,
                    label="v_s^d(x_s): reference (filling)")  # fmt: skip
        if pack.any():
            ax.plot(t, _only(pack, v_d), ":", color=STOP_COLOR, lw=1.4, zorder=4,
                    label="v_s^d(x_s): speed limit (packing)")  # fmt: skip
    ax.set_ylabel("screw velocity [mm/s]")


def _pressure_panel(ax, cols, fill: np.ndarray, pack: np.ndarray) -> None:
    """Hydraulic pressure: plant truth solid where known; p_h^max in filling, p_h^d in
    packing."""
    t = cols["t"]
    if _has(cols, "p_h_true"):
        ax.plot(t, cols["p_h_true"] / BAR, color="C0", lw=1.3, zorder=3, label="p_h (plant)")
        ax.plot(t, cols["p_h"] / BAR, color="C1", lw=0.7, alpha=0.85, label="p_h (received)")
    else:
        ax.plot(t, cols["p_h"] / BAR, color="C0", lw=1.0, label="p_h (received)")
    if _has(cols, "p_limit") and fill.any():
        ax.plot(t, _only(fill, cols["p_limit"]) / BAR, ":", color=STOP_COLOR, lw=1.4,
                zorder=4, label="p_h^max: limit (filling)")  # fmt: skip
    if _has(cols, "p_d") and pack.any():
        ax.plot(t, _only(pack, cols["p_d"]) / BAR, "--", color="k", lw=1.1, zorder=4,
                label="p_h^d(t): reference (packing)")  # fmt: skip
    ax.set_ylabel("hydraulic pressure [bar]")


def _pump_panel(ax, cols: dict[str, np.ndarray], d: DriveParams) -> None:
    """Pump speed: the measured speed solid, the setpoint sent black dashed steps, the
    speed limits as red bands and the cycles at the ramp's rate or beyond in orange."""
    t = cols["t"]
    ax.plot(t, cols["n_p"] / RPM, color="C0", lw=1.3, label="n_p (measured by the drive)")
    if _has(cols, "n_p_d"):
        ax.plot(t, cols["n_p_d"] / RPM, "--", color="k", lw=0.9, drawstyle="steps-post",
                zorder=4, label="n_p^d (setpoint sent)")  # fmt: skip
    lim = d.n_max / RPM
    ax.axhspan(lim, 1.15 * lim, color=STOP_COLOR, alpha=0.12)
    ax.axhspan(-1.15 * lim, -lim, color=STOP_COLOR, alpha=0.12, label="beyond the speed limit")
    # np.gradient needs two samples: a record cut after its first cycle has no acceleration
    n_p = interpolate_held(cols)["n_p"]  # a held speed and its jump are no acceleration
    dn = np.gradient(n_p, d.T_s) if t.size >= 2 else np.zeros(t.size)
    at_acc = (dn <= 0.95 * d.dn_min) | (dn >= 0.95 * d.dn_max)
    if at_acc.any():
        ax.fill_between(
            t, -1.15 * lim, 1.15 * lim, where=at_acc, color="orange", alpha=0.25, lw=0,
            label="accelerating at the drive's ramp rate or beyond",
        )  # fmt: skip
    ax.set_ylabel("pump speed [rpm]")


def _glossary(title: str, labels: Sequence[str]) -> list[str]:
    """The :data:`GLOSSARY` entries for the abbreviations that title or labels use."""
    words = " ".join([title, *labels]).replace(":", " ").replace(",", " ").split()
    return [text for abbr, text in GLOSSARY.items() if abbr in words]


def _shared_references(runs: Sequence[tuple[str, dict[str, np.ndarray]]]) -> bool:
    """True if every run has the same references (one scenario): the same ``p_h^max``, the
    same values of ``p_h^d`` and the same profile ``v_s^d(x_s)`` in filling."""

    def key(c: dict[str, np.ndarray]) -> tuple:
        p_d = c["p_d"][np.isfinite(c["p_d"])]
        p_lim = c["p_limit"][np.isfinite(c["p_limit"])]
        return (
            tuple(np.unique(np.round(p_lim / BAR, 2))),
            tuple(np.unique(np.round(p_d / BAR, 2))),
        )

    c0 = runs[0][1]
    f0 = c0["phase"] == 0
    for _, c in runs[1:]:
        if key(c) != key(c0):
            return False
        f = c["phase"] == 0
        if not (f.any() and f0.any()):
            continue
        order = np.argsort(c["x_s"][f])
        v = np.interp(c0["x_s"][f0], c["x_s"][f][order], c["v_d"][f][order])
        if np.max(np.abs(v - c0["v_d"][f0])) > 1.0 * MM:
            return False
    return True


def plot_compare(
    runs: Sequence[tuple[str, dict[str, np.ndarray]]],
    machine: MachineParams,
    title: str,
    path: Path,
    *,
    subtitle: str | None = None,
) -> Path:
    """Several runs on one figure: velocity, pressure, pump speed (Figs. 8-13).

    References are drawn over the traces, only where they apply, with a white edge that keeps
    them visible where a trace follows them: black if all runs share them (one scenario),
    else in the colour of their run. Each run's switch-over is a dash-dot line in its colour.
    Abbreviations of controllers in the title or the labels (SOA, MPC) are explained in the
    legend.
    """
    import matplotlib.patheffects as pe
    from matplotlib.lines import Line2D

    plt = _plt()
    runs = [(label, c) for label, c in runs if c["t"].size]
    fig, ax = plt.subplots(3, 1, figsize=(12, 10), sharex=True, layout="constrained")
    shared = bool(runs) and _shared_references(runs)
    ref = {"lw": 1.1, "zorder": 4, "path_effects": [pe.withStroke(linewidth=2.6, foreground="w")]}
    t_end = 0.0
    for i, (label, c) in enumerate(runs):
        color = f"C{i}"
        rc = "k" if shared else color
        t = c["t"]
        t_end = max(t_end, float(t[-1]))
        fill, pack = c["phase"] == 0, c["phase"] == 1
        v = c["v_s_true"] if _has(c, "v_s_true") else _received_velocity(c, machine.drive.T_s)
        ax[0].plot(t, v / MM, color=color, label=label, lw=1.3)
        ax[0].plot(t, _only(fill, c["v_d"]) / MM, "--", color=rc, **ref)
        ax[0].plot(t, _only(pack, c["v_d"]) / MM, ":", color=rc, **ref)
        ax[1].plot(t, c["p_h"] / BAR, color=color, label=label, lw=1.3)
        ax[1].plot(t, _only(fill, c["p_limit"]) / BAR, ":", color=rc, **ref)
        ax[1].plot(t, _only(pack, c["p_d"]) / BAR, "--", color=rc, **ref)
        ax[2].plot(t, c["n_p"] / RPM, color=color, label=label, lw=1.3)
        sw = _switch_over(c)
        if sw is not None:
            for a in ax:
                a.axvline(t[sw[0]], color=color, lw=0.9, ls="-.", zorder=3)
    whose = "" if shared else ", in its run's colour"
    key_color = "k" if shared else "0.4"

    def key_line(ls: str) -> Line2D:
        return Line2D([], [], ls=ls, color=key_color, lw=1.2)

    keys = [
        (key_line("--"), f"v_s^d(x_s): reference (filling){whose}"),
        (key_line(":"), f"v_s^d(x_s): speed limit (packing){whose}"),
        (Line2D([], [], ls="-.", color="0.4", lw=1.0), "switch-over, in its run's colour"),
    ]
    keys += [(Line2D([], [], lw=0), text) for text in _glossary(title, [r[0] for r in runs])]
    h, lab = ax[0].get_legend_handles_labels()
    _legend(ax[0], h + [k for k, _ in keys], lab + [s for _, s in keys])
    h, lab = ax[1].get_legend_handles_labels()
    _legend(
        ax[1],
        h + [key_line(":"), key_line("--")],
        lab + [f"p_h^max: limit (filling){whose}", f"p_h^d(t): reference (packing){whose}"],
    )
    _legend(ax[2])
    ax[0].set_ylabel("screw velocity v_s [mm/s]")
    ax[1].set_ylabel("hydraulic pressure p_h [bar]")
    ax[2].set_ylabel("pump speed n_p [rpm]")
    ax[2].set_xlabel("t [s]")
    for a in ax:
        a.grid(alpha=0.3)
    ax[0].set_xlim(0.0, t_end + machine.drive.T_s)
    mode = next((m for m in (run_mode(c) for _, c in runs) if m), None)
    if subtitle is None and mode and mode not in title:
        subtitle = mode
    _title(fig, title, subtitle)
    return _save(plt, fig, path)


__all__ = [
    "CONTROLLER_NAMES",
    "GLOSSARY",
    "controller_name",
    "plot_compare",
    "plot_run",
    "run_mode",
    "run_title",
]
