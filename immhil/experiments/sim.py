"""Offline simulation: a scenario with a controller against the complete plant and the drive.

It runs exactly the cycle schedule of the HIL loop (docs/design.md section 2) through the frame
codec: on SYNC ``k`` the drive side advances, samples and encodes (:class:`DriveEmulation`),
the gateway side decodes, runs the controller and encodes the setpoint
(:class:`GatewayCodec`), and the setpoint is latched at SYNC ``k+1``. The HIL harnesses call
the same two objects from their bus loops, so a lockstep HIL run reproduces the simulation's
setpoint frames bit for bit (``setpoints_sha256``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from immhil.bus.codec import FrameCodec
from immhil.control.references import Phase, expected_cycles, max_cycles, progress_total
from immhil.emulator.sync import DriveEmulation, warm_up_plant
from immhil.gateway.decode import GatewayCodec
from immhil.record.cycles import write_cycles
from immhil.record.metrics import run_metrics
from immhil.record.run import ReferenceColumns, RunRecord, controller_values
from immhil.record.schema import CONTROLLER_COLUMNS, CSV_UNITS, PHASE_CODE, SIM_COLUMNS

if TYPE_CHECKING:
    from immhil.config import MachineParams, MoldParams, ScenarioParams
    from immhil.control.controller import Controller

COLUMNS = SIM_COLUMNS
"""The per-cycle columns (SI) of a simulated run, in CSV order (:mod:`immhil.record.schema`)."""

CYCLE_COLUMNS = (
    "phase", "x_s", "p_h", "n_p", "tau_el",
    "x_s_true", "v_s_true", "p_ac_true", "p_h_true", "n_p_true", "q_no_true",
    "n_p_d", *CONTROLLER_COLUMNS,
)  # fmt: skip
"""The columns :func:`simulate` writes per cycle, in row order (the references are derived)."""


@dataclass
class SimResult:
    """Per-cycle signals (SI, :data:`COLUMNS`) and the metrics object of one run."""

    columns: dict[str, np.ndarray]
    metrics: dict
    latched_cycles: list[int] = field(default_factory=list)

    def write_csv(self, path: Path) -> Path:
        """Write ``cycles.csv`` with edge units (mm, bar, rpm, cm^3/s)."""
        return write_cycles(path, self.columns)


def simulate(
    machine: MachineParams,
    mold: MoldParams,
    scenario: ScenarioParams,
    controller: Controller,
    *,
    plant: MachineParams | None = None,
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
        :func:`~immhil.control.factory.build_controller`).
    plant
        The true machine (default: ``machine``); differs in model-mismatch studies.
    seed
        Seed of the sensor noise (``None``: noise free).
    fill_timeout
        Filling longer than this [s] ends the run (a mold that never fills).
    progress
        Called as ``progress(k, total)`` every 100 cycles (``total``:
        :func:`~immhil.control.references.progress_total`), and once at the end as
        ``progress(n, n)`` with the cycles that ran.
    """
    plant = plant or machine
    T_s = plant.drive.T_s
    codec = codec or FrameCodec.from_devices(rated_torque_Nm=plant.drive.tau_max)
    drive = DriveEmulation(plant, mold, codec, scenario.x_start, seed=seed)
    gw = GatewayCodec(codec)
    k_max = max_cycles(scenario, T_s, fill_timeout)
    expected = expected_cycles(scenario, T_s, k_max)  # the progress total while it holds
    rec = RunRecord(CYCLE_COLUMNS, k_max, ReferenceColumns.of(scenario, T_s))
    unit = drive.unit
    logic = controller.logic
    counter = 0
    warm_up_plant(plant, mold, codec, scenario.x_start)  # JIT / cache load outside the
    controller.warm_up()  # timed cycles, each said while it compiles
    for k in range(k_max):
        counter = codec.next_sync_counter(counter)
        frames = drive.sync(counter)
        m = gw.measurement(k, frames)
        n_d = controller.step(m)
        drive.receive_setpoint(gw.setpoint(n_d, counter))
        ph = controller.phase
        s = drive.last_sample
        assert s is not None  # drive.sync sampled the plant
        rec.row(k, (
            PHASE_CODE[ph], m.x_s, m.p_h, m.n_p, m.tau_el,
            s.x_s, unit.v_s, unit.p_ac, s.p_h, s.n_p, unit.q_no,
            n_d, *controller_values(controller, logic, k),
        ))  # fmt: skip
        if progress is not None and k % 100 == 0:
            progress(k, progress_total(k, expected, k_max))
        if ph is Phase.FILL and k * T_s >= fill_timeout:
            break
        if ph is Phase.DONE:
            break
    n = rec.n
    if progress is not None:  # the last count: a bar closes at the cycles that ran
        progress(n, n)
    cols = rec.columns()
    metrics = run_metrics(cols, machine, scenario, T_s)
    metrics.update(
        {
            "controller": controller.name,
            "scenario": scenario.name,
            "mold": mold.name,
            "cycles": n,
            "deadline_misses": 0,
            "setpoints_sha256": gw.setpoints_sha256,
            "completed": bool(cols["phase"][-1] == PHASE_CODE[Phase.DONE]),
            # as the gateway's metrics say it (EndReason): None, or why the cycle ended early
            "stop_reason": None
            if cols["phase"][-1] == PHASE_CODE[Phase.DONE]
            else (
                "fill_timeout" if cols["phase"][-1] == PHASE_CODE[Phase.FILL] else "cycle_limit"
            ),
        }
    )
    return SimResult(cols, metrics, list(drive.latched_cycles))


def write_run(res: SimResult, out_dir: Path, machine: MachineParams, title: str) -> list[Path]:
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


__all__ = [
    "COLUMNS",
    "CSV_UNITS",
    "CYCLE_COLUMNS",
    "PHASE_CODE",
    "SimResult",
    "run_metrics",
    "simulate",
    "write_run",
]
