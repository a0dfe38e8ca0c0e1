"""HIL orchestration: the fake-inverter child process and one gateway run against a drive.

Used by ``immhil run``, ``immhil demo`` and the HIL tests. The fake inverter always runs as a
separate process (as a real drive is a separate device); :class:`FakeInverterProcess` starts
it and makes sure it ends on every exit path.
"""

from __future__ import annotations

import contextlib
import json
import logging
import signal
import subprocess
import sys
from collections.abc import Callable
from contextlib import AbstractContextManager, nullcontext
from pathlib import Path
from typing import TYPE_CHECKING, Any

from immhil.errors import DriveFault
from immhil.gateway.loop import LoopOptions
from immhil.gateway.session import Session
from immhil.rt import normal_scheduling, off_the_inverter

if TYPE_CHECKING:
    from immhil.config import ScenarioParams
    from immhil.control.controller import Controller

log = logging.getLogger(__name__)


_PR_SET_PDEATHSIG = 1
"""prctl(2) option: the signal a process gets when the thread that started it ends."""


def _child_setup() -> Callable[[], None]:
    """The ``preexec_fn`` of the fake inverter child: the default scheduling on every CPU
    (:func:`immhil.rt.normal_scheduling`), and SIGTERM when its parent dies.

    The child runs in a process group of its own, so that a terminal's Ctrl-C (SIGINT to the
    foreground group) reaches the gateway alone: the gateway ramps the cycle down, switches
    the drive's power stage off by SDO and then stops the child (:meth:`FakeInverterProcess.
    stop`). In the gateway's group the child stopped on the same Ctrl-C while the gateway
    still talked to it: ``could not switch the drive's power stage off ... No SDO response``
    ended every interrupted demo, which reads as a real fault (issue 28). Out of the group a
    terminal's SIGHUP or SIGQUIT no longer reaches it either; the parent-death signal (Linux
    ``prctl(PR_SET_PDEATHSIG)``; the thread that starts the child must outlive it, as the main
    thread of every command does) stops it when its parent dies, however it dies. libc is
    looked up here, in the parent: after a fork only plain calls are safe."""
    prctl = None
    with contextlib.suppress(OSError, AttributeError):
        import ctypes

        prctl = ctypes.CDLL(None, use_errno=True).prctl
    sigterm = int(signal.SIGTERM)

    def setup() -> None:
        normal_scheduling()
        if prctl is not None:
            prctl(_PR_SET_PDEATHSIG, sigterm, 0, 0, 0)

    return setup


class FakeInverterProcess:
    """``python -m immhil.emulator.fake_inverter`` as a child process (context manager).

    Parameters
    ----------
    bus
        Bus config name or path.
    machine, mold
        Names or paths of the emulated machine and mold.
    channel
        Override of the bus channel (tests use a private directory).
    seed, delay_cycles, record
        Passed through to the fake inverter.
    sync_timeout_ms
        The drive's SYNC watchdog. Lockstep runs have no wall-clock guarantee between two
        SYNCs (virtual time), so they pass a generous value; real time keeps the default.
    cpu, poll, policy, pace
        Overrides of the child's real-time placement (``--cpu N``, ``--poll``/``--block``,
        ``--policy``, ``--pace``/``--no-pace``); None each: the child decides
        (:func:`immhil.rt.decide`, docs/realtime.md).
    extra
        Further command-line arguments of the fake inverter (``--faults``, ...).
    """

    def __init__(
        self,
        bus: str,
        machine: str,
        mold: str,
        *,
        channel: str | None = None,
        seed: int | None = 0,
        delay_cycles: int | None = None,
        record: Path | None = None,
        sync_timeout_ms: float | None = None,
        cpu: int | None = None,
        poll: bool | None = None,
        policy: str | None = None,
        pace: bool | None = None,
        extra: list[str] | None = None,
    ) -> None:
        cmd = [
            sys.executable,
            "-m",
            "immhil.emulator.fake_inverter",
            "--bus",
            str(bus),
            "--machine",
            str(machine),
            "--mold",
            str(mold),
        ]
        if channel is not None:
            cmd += ["--channel", str(channel)]
        if seed is not None:
            cmd += ["--seed", str(seed)]
        if delay_cycles is not None:
            cmd += ["--delay-cycles", str(delay_cycles)]
        if record is not None:
            cmd += ["--record", str(record)]
        if sync_timeout_ms is not None:
            cmd += ["--sync-timeout-ms", str(sync_timeout_ms)]
        if cpu is not None:
            cmd += ["--cpu", "any" if cpu < 0 else str(cpu)]
        if poll is not None:
            cmd += ["--poll" if poll else "--block"]
        if pace is not None:
            cmd += ["--pace" if pace else "--no-pace"]
        if policy is not None:
            cmd += ["--policy", str(policy)]
        self.cmd = cmd + list(extra or [])
        self.proc: subprocess.Popen[str] | None = None
        self.stdout_text = ""
        """What the child wrote on stdout, read when :meth:`stop` closed its pipes."""
        self.stderr_text = ""
        """What the child wrote on stderr (its lines and its stop line), likewise."""

    def __enter__(self) -> FakeInverterProcess:
        self.proc = subprocess.Popen(
            self.cmd,
            preexec_fn=_child_setup(),  # not the parent's scheduling; ends with the parent
            process_group=0,  # a terminal's Ctrl-C reaches the gateway alone (_child_setup)
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        return self

    def check_alive(self) -> None:
        """Raise :class:`DriveFault` with the child's stderr if it has exited."""
        if self.proc is not None and self.proc.poll() is not None:
            err = self.proc.stderr.read() if self.proc.stderr else ""
            raise DriveFault(
                f"the fake inverter exited with status {self.proc.returncode}: "
                f"{err.strip()[-2000:]}"
            )

    def stop(self, timeout: float = 10.0) -> int | None:
        """SIGTERM, wait, SIGKILL if needed; returns the exit status."""
        p = self.proc
        if p is None:
            return None
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(timeout)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout)
        for name, f in (("stdout_text", p.stdout), ("stderr_text", p.stderr)):
            if f is not None and not f.closed:
                setattr(self, name, f.read())  # what it said, kept: the pipes close now
                f.close()
        return p.returncode

    def __exit__(self, *exc: object) -> None:
        self.stop()


def run_hil(
    session: Session,
    scenario: ScenarioParams,
    controller: Controller,
    options: LoopOptions,
    *,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """One HIL run in ``session``: nodes, warm-up, bring-up, one injection cycle; the
    session shuts the drive down on every exit (:class:`~immhil.gateway.session.Session`).

    The controller is warmed up (:meth:`~immhil.control.controller.Controller.warm_up`: the
    JIT or cache load) once, after the nodes answered and before the drive is enabled and
    its SYNC supervised. Returns the metrics (docs/design.md section 5; the caller writes
    ``metrics.json``): ``"bring_up"`` is what the bring-up read back, ``"shut_down"`` how
    the session ended and the drive's state after it, ``"frame_log"`` (with the session's
    ``log_dir``) where the frame log is, how many frames and error frames it holds;
    ``metrics["safety"]["stop_reason"]`` says whether and why the gateway stopped the
    machine. In real time (``options.placement`` set and not lockstep) the loop thread is
    placed as decided there and the run's other threads (the log writer) stay off the CPU
    the fake inverter polls on (:func:`immhil.rt.off_the_inverter`). A log file that could not
    be written (the logger's :attr:`~immhil.gateway.runlog.RunLogger.failure`: the cycle
    ramped down, or it came after the cycle) is ``"write_error"``: ``{"file", "error"}``.
    """
    placement = None if options.lockstep else options.placement
    away: AbstractContextManager[list[str]] = (
        off_the_inverter(placement) if placement is not None else nullcontext([])
    )
    with away as notes:  # the log writer and the other threads, off the poller's CPU
        for note in notes:
            log.warning("real time: %s", note)
        with session:
            controller.warm_up()
            info = session.bring_up()
            res = session.run(scenario, controller, options, progress=progress)
            metrics = res.metrics
            metrics["bring_up"] = info
        metrics["shut_down"] = session.summary()
        if session.logger is not None:
            metrics["frame_log"] = session.logger.summary()
            failure = session.logger.failure
            if failure is not None:
                metrics["write_error"] = {"file": failure.path, "error": str(failure)}
        return metrics


def write_metrics(metrics: dict, out_dir: Path) -> Path:
    """``metrics.json`` into ``out_dir``.

    Raises
    ------
    OutputError
        It could not be written (one line naming it: a full disk, a read-only directory).
    """
    from immhil.record.rundir import output_error

    out_dir = Path(out_dir)
    p = out_dir / "metrics.json"
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        p.write_text(json.dumps(metrics, indent=2, default=str) + "\n")
    except OSError as err:
        raise output_error(p, err) from None
    return p
