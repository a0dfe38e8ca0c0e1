"""Offline simulation: a scenario with a controller against the complete plant and the drive.

It runs exactly the cycle schedule of the HIL loop (docs/design.md section 2) through the frame
codec: on SYNC ``k`` the drive side advances, samples and encodes (:class:`DriveEmulation`),
the gateway side decodes, runs the controller and encodes the setpoint
(:class:`GatewayCodec`), and the setpoint is latched at SYNC ``k+1``. The HIL harnesses call
the same two objects from their bus loops, so a lockstep HIL run reproduces the simulation's
setpoint frames bit for bit (``setpoints_sha256``).
"""

from __future__ import annotations

import csv
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from immhil.bus.codec import FrameCodec
from immhil.control.references import Phase, References, max_cycles
from immhil.emulator.sync import DriveEmulation
from immhil.gateway.decode import GatewayCodec
from immhil.record.metrics import compute_metrics
from immhil.units import BAR, CM3, MM, RPM

PHASE_CODE = {Phase.FILL: 0, Phase.PACK: 1, Phase.DONE: 2}

# per-cycle columns (SI) of a run, in CSV order
COLUMNS = (
    "k", "t", "phase",
    "x_s", "p_h", "n_p", "tau_el",  # as received by the gateway
    "x_s_true", "v_s_true", "p_ac_true", "p_h_true", "n_p_true", "q_no_true",
    "x_d", "v_d", "p_d", "p_limit",
    "p_h_hat", "q_no_hat", "c_no_hat",
    "n_p_d", "iterations", "solve_us", "t_pack",
)  # fmt: skip

# CSV header and scale (SI -> edge unit) per column
CSV_UNITS = {
    "k": ("k", 1.0), "t": ("t_s", 1.0), "phase": ("phase", 1.0),
    "x_s": ("x_s_mm", MM), "p_h": ("p_h_bar", BAR), "n_p": ("n_p_rpm", RPM),
    "tau_el": ("tau_el_Nm", 1.0), "x_s_true": ("x_s_true_mm", MM),
    "v_s_true": ("v_s_true_mm_s", MM), "p_ac_true": ("p_ac_true_bar", BAR),
    "p_h_true": ("p_h_true_bar", BAR), "n_p_true": ("n_p_true_rpm", RPM),
    "q_no_true": ("q_no_true_cm3_s", CM3), "x_d": ("x_d_mm", MM), "v_d": ("v_d_mm_s", MM),
    "p_d": ("p_d_bar", BAR), "p_limit": ("p_limit_bar", BAR), "p_h_hat": ("p_h_hat_bar", BAR),
    "q_no_hat": ("q_no_hat_cm3_s", CM3), "c_no_hat": ("c_no_hat_SI", 1.0),
    "n_p_d": ("n_p_d_rpm", RPM), "iterations": ("iterations", 1.0),
    "solve_us": ("solve_us", 1.0), "t_pack": ("t_pack_s", 1.0),
}  # fmt: skip


def build_controller(
    name: str, machine: object, scenario: object, params: object | None = None
) -> object:
    """A controller from its file in ``configs/controllers`` (by name or path): ``"mpc"``
    (immhil's tuning of the paper's MPC), ``"mpc-paper"`` (Tab. III/IV as printed) or
    ``"soa"`` (the industrial baseline). The file's ``type`` picks the class; ``params``
    (already loaded) replaces the file."""
    from immhil.config import MPCParams, load_controller

    params = params if params is not None else load_controller(name)
    if isinstance(params, MPCParams):
        from immhil.control.mpc import MPCController

        return MPCController(machine, scenario, params)
    from immhil.control.baseline import SOAController

    return SOAController(machine, scenario, params)


@dataclass
class SimResult:
    """Per-cycle signals (SI, :data:`COLUMNS`) and the metrics object of one run."""

    columns: dict[str, np.ndarray]
    metrics: dict
    latched_cycles: list[int] = field(default_factory=list)

    def write_csv(self, path: Path) -> Path:
        """Write ``cycles.csv`` with edge units (mm, bar, rpm, cm^3/s)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        names = [c for c in COLUMNS if c in self.columns]
        cols = [self.columns[c] / CSV_UNITS[c][1] for c in names]
        with path.open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow([CSV_UNITS[c][0] for c in names])
            for row in zip(*cols, strict=True):
                w.writerow([f"{v:.6g}" for v in row])
        return path


def simulate(
    machine: object,
    mold: object,
    scenario: object,
    controller: object,
    *,
    plant: object | None = None,
    seed: int | None = None,
    codec: FrameCodec | None = None,
    fill_timeout: float = 10.0,
    progress: Callable[[int, int], None] | None = None,
) -> SimResult:
    """Run one injection cycle (filling and packing) and return signals and metrics.

    Parameters
    ----------
    machine
        The machine the controller was built with (used for the metrics' limits).
    mold, scenario
        The plant's mold and the scenario.
    controller
        An object with ``step(Measurement) -> n_p^d`` and ``phase`` (see
        :func:`build_controller`).
    plant
        The true machine (default: ``machine``); differs in model-mismatch studies.
    seed
        Seed of the sensor noise (``None``: noise free).
    fill_timeout
        Filling longer than this [s] ends the run (a mold that never fills).
    progress
        Called as ``progress(k, k_max)`` every 100 cycles.
    """
    plant = plant or machine
    T_s = plant.drive.T_s
    codec = codec or FrameCodec.from_devices(rated_torque_Nm=plant.drive.tau_max)
    drive = DriveEmulation(plant, mold, codec, scenario.x_start, seed=seed)
    gw = GatewayCodec(codec)
    refs = References(scenario, T_s)
    k_max = max_cycles(scenario, T_s, fill_timeout)
    cols = {c: np.full(k_max, np.nan) for c in COLUMNS}
    unit = drive.unit
    counter = 0
    k = 0
    warm_up = getattr(controller, "warm_up", None)
    if warm_up is not None:
        warm_up()  # JIT / cache load outside the timed cycles
    for k in range(k_max):
        counter = codec.next_sync_counter(counter)
        frames = drive.sync(counter)
        m = gw.measurement(k, frames)
        n_d = controller.step(m)
        drive.receive_setpoint(gw.setpoint(n_d, counter))
        ph = controller.phase
        last = getattr(controller, "last", None)
        logic = getattr(controller, "logic", None)
        t_pack = logic.t_pack(k) if logic is not None else 0.0
        s = drive.last_sample
        row = (
            k, k * T_s, PHASE_CODE[ph],
            m.x_s, m.p_h, m.n_p, m.tau_el,
            s.x_s, unit.v_s, unit.p_ac, s.p_h, s.n_p, unit.q_no,
            refs.x_d(k * T_s), refs.v_d(m.x_s),
            refs.p_d(t_pack) if ph is not Phase.FILL else np.nan, scenario.p_limit,
            getattr(last, "p_h_hat", np.nan), getattr(last, "q_no_hat", np.nan),
            getattr(last, "c_no_hat", np.nan),
            n_d, getattr(last, "iterations", np.nan), getattr(last, "solve_us", np.nan), t_pack,
        )  # fmt: skip
        for name, v in zip(COLUMNS, row, strict=True):
            cols[name][k] = v
        if progress is not None and k % 100 == 0:
            progress(k, k_max)
        if ph is Phase.FILL and k * T_s >= fill_timeout:
            break
        if ph is Phase.DONE:
            break
    n = k + 1
    cols = {c: a[:n] for c, a in cols.items()}
    metrics = run_metrics(cols, machine, scenario, T_s)
    metrics.update(
        {
            "controller": getattr(controller, "name", "?"),
            "scenario": scenario.name,
            "mold": mold.name,
            "cycles": n,
            "deadline_misses": 0,
            "setpoints_sha256": gw.setpoints_sha256,
            "completed": bool(cols["phase"][-1] == PHASE_CODE[Phase.DONE]),
        }
    )
    return SimResult(cols, metrics, list(drive.latched_cycles))


def run_metrics(
    cols: dict[str, np.ndarray], machine: object, scenario: object, T_s: float
) -> dict:
    """Metrics from the received signals, the solver statistics and the ``truth`` block."""
    vx = np.asarray(scenario.v_x)
    vv = np.asarray(scenario.v_v)
    p_d = np.nan_to_num(cols["p_d"])
    received = compute_metrics(
        T_s=T_s, phase=cols["phase"], x_s=cols["x_s"], p_h=cols["p_h"], v_d=cols["v_d"],
        p_d=p_d, p_limit=scenario.p_limit, n_p=cols["n_p"], tau_el=cols["tau_el"],
        t_pack=cols["t_pack"], machine=machine,
    )  # fmt: skip
    out = {"fill": received["fill"], "pack": received["pack"], "extra": received["extra"]}
    if "x_s_true" in cols and np.isfinite(cols["x_s_true"]).all():
        truth = compute_metrics(
            T_s=T_s, phase=cols["phase"], x_s=cols["x_s_true"], p_h=cols["p_h_true"],
            v_d=np.interp(cols["x_s_true"], vx, vv), p_d=p_d, p_limit=scenario.p_limit,
            v_s=cols["v_s_true"],
        )  # fmt: skip
        out["truth"] = {"fill": truth["fill"], "pack": truth["pack"]}
    us = cols["solve_us"][np.isfinite(cols["solve_us"])]
    it = cols["iterations"][np.isfinite(cols["iterations"])]
    out["solver"] = {
        "median_us": float(np.median(us)) if us.size else None,
        "p99_us": float(np.percentile(us, 99)) if us.size else None,
        "max_us": float(us.max()) if us.size else None,
        "max_iterations": int(it.max()) if it.size else None,
    }
    return out


def write_run(res: SimResult, out_dir: Path, machine: object, title: str) -> list[Path]:
    """Write ``cycles.csv``, ``metrics.json`` and ``run.png`` of a run into ``out_dir``."""
    import json

    from immhil.record.plots import plot_run

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    files = [res.write_csv(out_dir / "cycles.csv")]
    mpath = out_dir / "metrics.json"
    mpath.write_text(json.dumps(res.metrics, indent=2) + "\n")
    files.append(mpath)
    files.append(plot_run(res.columns, machine, title, out_dir / "run.png"))
    return files
