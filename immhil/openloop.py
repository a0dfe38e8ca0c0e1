"""Open-loop feedforward injection: the plant and drive without a feedback controller.

The speed setpoint is what the pump must deliver for the desired screw velocity if oil and
melt were incompressible, ``n_p^d = 2 A_ci v_s^d(x_s) / (V_th eta_vol)`` (from (4) and (5)
in steady state), with the measured position. It is the plainest thing a machine can do and
shows the plant, the drive limits and the mold; it is not one of the paper's controllers.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from immhil.drive import InjectionUnit
from immhil.model import interp_table
from immhil.units import BAR, MM, RPM


@dataclass(frozen=True)
class OpenLoopResult:
    """Per-cycle signals of an open-loop run (SI), shape (n,) each."""

    t: np.ndarray
    x_s: np.ndarray
    v_s: np.ndarray
    v_d: np.ndarray
    p_h: np.ndarray
    n_p: np.ndarray
    n_d: np.ndarray
    tau_el: np.ndarray


def run_open_loop(machine: object, mold: object, scenario: object) -> OpenLoopResult:
    """Fill with the feedforward setpoint until the scenario's switch-over position or 2 s."""
    unit = InjectionUnit(machine, mold, scenario.x_start)
    vx = np.asarray(scenario.v_x)
    vv = np.asarray(scenario.v_v)
    A_ci, V_th = machine.screw.A_ci, machine.pump.V_th
    x_end = scenario.switchover.value if scenario.switchover.kind.name == "POSITION" else 0.0
    rows = []
    n_d = 0.0
    for k in range(int(2.0 / machine.drive.T_s)):
        unit.advance()
        s = unit.sample()
        v_d = float(interp_table(s.x_s, vx, vv))
        eta = 1.0 - machine.pump.c_vol * s.p_h
        n_d = 2.0 * A_ci * v_d / (V_th * eta) if s.x_s > x_end else 0.0
        unit.latch(n_d)
        rows.append((k * machine.drive.T_s, s.x_s, unit.v_s, v_d, s.p_h, s.n_p, n_d, s.tau_el))
        if s.x_s <= x_end:
            break
    a = np.array(rows)
    return OpenLoopResult(*(a[:, i] for i in range(8)))


def write_open_loop(res: OpenLoopResult, out_dir: Path, title: str) -> list[Path]:
    """Write ``openloop.csv`` and ``openloop.png`` (edge units) into ``out_dir``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    csv_path = out_dir / "openloop.csv"
    with csv_path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(
            ["t_s", "x_s_mm", "v_s_mm_s", "v_d_mm_s", "p_h_bar", "n_p_rpm", "n_d_rpm", "tau_el_Nm"]
        )
        for i in range(len(res.t)):
            w.writerow(
                [
                    f"{res.t[i]:.3f}",
                    f"{res.x_s[i] / MM:.4f}",
                    f"{res.v_s[i] / MM:.3f}",
                    f"{res.v_d[i] / MM:.3f}",
                    f"{res.p_h[i] / BAR:.3f}",
                    f"{res.n_p[i] / RPM:.2f}",
                    f"{res.n_d[i] / RPM:.2f}",
                    f"{res.tau_el[i]:.2f}",
                ]
            )
    fig, ax = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
    ax[0].plot(res.t, res.v_s / MM, label="v_s")
    ax[0].plot(res.t, res.v_d / MM, "--", label="v_s^d(x_s)")
    ax[0].set_ylabel("screw velocity [mm/s]")
    ax[0].legend()
    ax[1].plot(res.t, res.p_h / BAR, color="C3")
    ax[1].set_ylabel("p_h [bar]")
    ax[2].plot(res.t, res.n_p / RPM, label="n_p")
    ax[2].plot(res.t, res.n_d / RPM, "--", label="n_p^d")
    ax[2].set_ylabel("pump speed [rpm]")
    ax[2].set_xlabel("t [s]")
    ax[2].legend()
    for a in ax:
        a.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    png = out_dir / "openloop.png"
    fig.savefig(png, dpi=110)
    plt.close(fig)
    return [csv_path, png]
