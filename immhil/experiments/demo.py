"""``immhil demo``: the whole HIL loop on one PC, with no kernel modules.

For each of two tests, a form-injection cycle into the plate mold and a melt-cushion test with
a closed nozzle, it starts the fake inverter as a separate process on a private channel of the
socket transport, brings the drive up over CANopen, runs the cycle with the MPC over the bus,
shuts the drive down and stops the child process (on every exit path). It leaves the frame
log, the cycle CSV, ``metrics.json`` and the plots of each test, and a short ``report.md``.

By default the bus runs in lockstep (virtual time): the result is deterministic, identical to
the offline simulation, on any machine. ``realtime=True`` paces SYNC by the wall clock.
"""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Callable
from contextlib import AbstractContextManager, nullcontext
from pathlib import Path
from typing import TYPE_CHECKING

from immhil.bus.busconfig import load_bus
from immhil.bus.target import Target
from immhil.config import load_machine, load_mold, load_scenario
from immhil.control.factory import build_controller
from immhil.errors import OutputError
from immhil.experiments.report import run_plot
from immhil.gateway.hil import FakeInverterProcess, run_hil, write_metrics
from immhil.gateway.loop import LoopOptions
from immhil.gateway.session import Session
from immhil.record.metrics import phase_lines
from immhil.record.rundir import RunDir, output_error

if TYPE_CHECKING:
    from immhil.rt import Placement
    from immhil.signals import StopRequest

__all__ = ["DEMO_TESTS", "run_demo"]

DEMO_TESTS = (("form-injection", "plate"), ("melt-cushion-stiff", "melt-cushion"))

PLANT_ROW_BYTES = 250
"""Bytes per SYNC of the fake inverter's ``plant.csv`` (200 measured: 554 kB for 2761 cycles)."""
PLOT_BYTES = 500_000
"""A test's ``run.png``, generously."""


def demo_bytes(frame_log: str = "frames.log") -> int:
    """What :func:`run_demo` writes at most [bytes]: per test the gateway's logs of its
    longest cycle (:func:`~immhil.gateway.runlog.log_bytes`), ``plant.csv`` and the plot."""
    from immhil.control.references import max_cycles
    from immhil.gateway.runlog import log_bytes

    T_s = load_machine("default").drive.T_s
    total = 0
    for scenario_name, _ in DEMO_TESTS:
        k = max_cycles(load_scenario(scenario_name), T_s, LoopOptions().fill_timeout)
        total += log_bytes(k, frame_log, "/tmp/immhil-demo-xxxxxxxx/bus0") + k * PLANT_ROW_BYTES
        total += PLOT_BYTES
    return total


def run_demo(
    out_dir: Path,
    *,
    realtime: bool = False,
    placement: Placement | None = None,
    seed: int = 0,
    say: Callable[[str], None] = print,
    stop: StopRequest | None = None,
    bars: Callable[[str], AbstractContextManager[Callable[[int, int], None]]] | None = None,
    frame_log: str = "frames.log",
) -> dict:
    """Run the demo tests; returns ``{"tests": {name: metrics}, "files": [...]}``.

    ``bars(desc)`` gives a context manager yielding a ``progress(k, k_max)`` callback per
    test (:func:`immhil.progress.bar_factory`); None: no progress bars. ``frame_log`` is the
    file name of each test's frame log (``.log``, ``.asc`` or ``.blf``). ``placement`` is the
    real-time placement of the gateway loop when ``realtime`` (decided once by the command,
    :func:`immhil.rt.decide`; None: not placed). A test whose logs could not be written (its
    metrics' ``"write_error"``: a full disk) ends the demo after it; what can still be written
    is (its ``metrics.json`` first, in the space ``out_dir``'s run marker held).
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    machine = load_machine("default")
    cfg = load_bus("local")
    options = LoopOptions(lockstep=not realtime, placement=placement if realtime else None)
    # compile (or load from the numba cache) the plant and the controller once, here, so
    # that on a fresh install the child processes find a warm cache instead of compiling
    # concurrently with the gateway
    say("preparing the compiled plant and controller code (the first run compiles them)")
    from immhil.bus.codec import FrameCodec
    from immhil.emulator.sync import warm_up_plant

    codec = FrameCodec.from_devices(rated_torque_Nm=machine.drive.tau_max)
    warm_up_plant(machine, load_mold(DEMO_TESTS[0][1]), codec, 0.1)
    build_controller("mpc", machine, load_scenario(DEMO_TESTS[0][0])).warm_up()
    chan_root = Path(tempfile.mkdtemp(prefix="immhil-demo-"))
    results: dict[str, dict] = {}
    files: list[Path] = []
    try:
        for i, (scenario_name, mold_name) in enumerate(DEMO_TESTS):
            if stop is not None and stop.is_set():
                break
            sc = load_scenario(scenario_name)
            load_mold(mold_name)  # fail early with a clear error
            test_dir = out_dir / scenario_name
            test_dir.mkdir(parents=True, exist_ok=True)
            channel = str(chan_root / f"bus{i}")
            say(
                f"[{i + 1}/{len(DEMO_TESTS)}] {scenario_name}: fake inverter ({mold_name}) on "
                f"{channel}, MPC over the bus ({'real time' if realtime else 'lockstep'})"
            )
            with FakeInverterProcess(
                "local",
                "default",
                mold_name,
                channel=channel,
                seed=seed,
                sync_timeout_ms=None if realtime else 10000.0,
                pace=None if realtime else False,  # lockstep keeps no pace (docs/realtime.md)
                record=test_dir / "plant.csv",
            ) as fake:
                ctrl = build_controller("mpc", machine, sc)
                session = Session(
                    Target(cfg, channel=channel), machine, log_dir=test_dir,
                    frame_log=frame_log, stop=stop, check_alive=fake.check_alive,
                )  # fmt: skip
                with bars(scenario_name) if bars else nullcontext(None) as progress:
                    m = run_hil(session, sc, ctrl, options, progress=progress)
            m["fake_inverter_exit"] = fake.proc.returncode if fake.proc else None
            m["mold"] = mold_name
            results[scenario_name] = m
            if "write_error" in m:
                RunDir(out_dir, False).release()
            try:
                files.append(write_metrics(m, test_dir))
            except OutputError as err:
                m.setdefault("write_error", {"file": err.path, "error": str(err)})
            if "write_error" in m:
                break  # a full disk: no next test
            files.append(test_dir / frame_log)
            files.append(test_dir / "cycles.csv")
            # the report's plot: mode and verdict in the title, the plant's true states from
            # plant.csv, held cycles and a stop marked (immhil.experiments.report)
            files.append(run_plot(test_dir, machine, test_dir / "run.png", scenario=sc))
        report = out_dir / "report.md"
        interrupted = stop is not None and stop.is_set()
        try:
            report.write_text(_report(results, realtime, interrupted))
            files.append(report)
        except OSError as err:
            say(str(output_error(report, err)))
    finally:
        shutil.rmtree(chan_root, ignore_errors=True)
    return {"tests": results, "files": [str(f) for f in files]}


def _report(results: dict[str, dict], realtime: bool, interrupted: bool = False) -> str:
    lines = [
        "# immhil demo",
        "",
        f"MPC over the CANopen bus against the fake inverter "
        f"({'real time' if realtime else 'lockstep, virtual time'}).",
        "",
    ]
    if interrupted:
        done = ", ".join(results) or "none"
        lines += [
            f"**PARTIAL: the demo was interrupted (SIGINT/SIGTERM) after {len(results)} of "
            f"{len(DEMO_TESTS)} tests (ran: {done}); the last one ramped down early.**",
            "",
        ]
    for name, m in results.items():
        if "fill" not in m:  # stopped before its first cycle
            lines += [f"## {name} (mold {m.get('mold')})", "", "- no cycle ran", ""]
            continue
        s = m["solver"]
        lines += [
            f"## {name} (mold {m.get('mold')})",
            "",
            f"- cycles: {m['cycles']}, completed: {m['completed']}, deadline misses: "
            f"{m['deadline_misses']}",
            # a phase that never ran has no metrics (phase_lines says so)
            *(f"- {line}" for line in phase_lines(m)),
            f"- controller step: median {s['median_us']:.1f} us, p99 {s['p99_us']:.1f} us",
            f"- setpoints_sha256: `{m['setpoints_sha256']}`",
            "",
            f"![{name}]({name}/run.png)",
            "",
        ]
    return "\n".join(lines)
