"""Soak test: a long real-time HIL run with random faults at a low rate.

Usage::

    python tools/soak.py [--minutes 10] [--faults soak] [--out DIR]
        [--bus local] [--channel C] [--devices vendor --drive-node 5 --sensor-node 6]

The fake inverter runs as a separate process with the seeded fault plan ``--faults`` (default
``configs/faults/soak.yaml``: single lost, late, duplicated, stale, corrupted and cut TPDOs at
0.1-0.2 % per cycle each) and a fault log; the gateway (this process) brings the drive up once
and runs form-injection cycles with the MPC in real time, back to back, with the default safety
supervision, until the time is up. The power stage is off between two shots (no SYNC runs
while the next one is set up). A safe stop is counted by its reason.

Prints:

* cycles run, deadline misses, held cycles, safe stops by reason;
* faults injected (from the fake inverter's fault log, within the cycles the gateway ran)
  against detected: every injected fault that damages a cycle's set of TPDOs (lost, late,
  stale, corrupted, cut) must show up as a held cycle of that cycle in the gateway's record;
  duplicates must be rejected; held cycles without an injected fault are the real-time loop's
  own receive deadline misses;
* the frame log (every frame on the bus, read by a tap of its own opened before the
  gateway's buses) against the frames the cyclic bus sent and received: nothing lost means no
  error frame (receiver overrun) in it and at least every frame of the cyclic bus;
* resident memory of both processes (median, p99, max of the samples, and the growth in the
  first and in the second half of the run: a leak grows in both, a heap that settles only in
  the first).
"""

from __future__ import annotations

import argparse
import csv
import resource
import shutil
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path

if not __package__:  # run as ``python tools/X.py``: import the tools as ``python -m`` does
    sys.path[0] = str(Path(__file__).resolve().parents[1])

import numpy as np

from immhil.bus.target import add_target_arguments, device_options, target_of
from immhil.config import load_faults, load_machine, load_safety, load_scenario
from immhil.control.factory import build_controller
from immhil.gateway.hil import FakeInverterProcess
from immhil.gateway.loop import LoopOptions, LoopResult
from immhil.gateway.session import Session
from immhil.rt import decide, off_the_inverter, probe, realtime
from tools import load
from tools.stats import summarize

DAMAGING = {"tpdo_loss", "tpdo_late", "stale", "corrupt", "wrong_dlc"}


def _rss_kb(pid: int | str = "self") -> int:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        pass
    return 0


class _MemorySampler(threading.Thread):
    """RSS of this process and of the fake inverter every ``period`` seconds."""

    def __init__(self, pid: int, period: float = 1.0) -> None:
        super().__init__(daemon=True, name="soak-memory")
        self.pid = pid
        self.period = period
        self.samples: list[tuple[float, int, int]] = []
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.wait(self.period):
            self.samples.append((time.monotonic(), _rss_kb(), _rss_kb(self.pid)))


def _mem_line(label: str, t: np.ndarray, kb: np.ndarray) -> str:
    if kb.size < 2:
        return f"  {label:<22} (too few samples)"
    span = t[-1] - t[0]

    def at(frac: float) -> float:  # median RSS of the tenth of the run around ``frac``
        sel = np.abs(t - (t[0] + frac * span)) <= 0.05 * span
        return float(np.median(kb[sel])) if sel.any() else float(kb[-1])

    early, mid, late = at(0.05), at(0.5), at(0.95)
    return (
        f"  {label:<22} {summarize(kb / 1024.0).line('MB', digits=1)}   growth "
        f"{(mid - early) / 1024.0:+.1f} MB in the first half, {(late - mid) / 1024.0:+.1f} MB "
        "in the second"
    )


def _gateway_cycle(sync: int, counter: int, overflow: int) -> int:
    """The gateway cycle ``k >= sync`` whose SYNC carried ``counter`` (the gateway's cycle
    ``k`` sends counter ``k % overflow + 1``)."""
    return sync + (counter - 1 - sync) % overflow


def _enable(session: Session, attempts: int = 5) -> None:
    """Enable the drive for the next shot (an SDO may time out on a starved machine)."""
    for i in range(attempts):
        try:
            session.enable()
            return
        except Exception as err:  # noqa: BLE001 - DriveFault from SDO; retried, then raised
            print(f"  enabling the drive failed ({err}); retry {i + 1}", flush=True)
            time.sleep(0.5)
    session.enable()


class _Tally:
    """What the soak counts, per injection cycle ``c``. The held cycles are kept as compact
    arrays: the soak's own bookkeeping must not grow the process whose memory it measures (a
    set of tuples costs ~100 bytes a cycle)."""

    def __init__(self) -> None:
        self.held_by_shot: dict[int, np.ndarray] = {}
        self.ran: dict[int, int] = {}  # injection cycle -> cycles the gateway ran
        self.stops: Counter[str] = Counter()
        self.rejected: Counter[str] = Counter()
        self.cycles = 0
        self.misses = 0

    def add(self, c: int, res: LoopResult) -> None:
        """Count the gateway's run ``res`` of injection cycle ``c``."""
        sv, cols = res.safety, res.columns
        n = int(res.metrics["cycles"])
        self.ran[c] = n + (1 if sv["stop_reason"] else 0)  # the tripping cycle too
        if cols:
            self.held_by_shot[c] = np.flatnonzero(cols["fresh"] == 0.0).astype(np.int32)
        if sv["stop_reason"]:
            self.stops[sv["stop_reason"]] += 1
            self.held_by_shot[c] = np.append(
                self.held_by_shot.get(c, np.zeros(0, np.int32)), int(sv["stop_cycle"])
            ).astype(np.int32)
        self.rejected.update({k: v for k, v in sv["rejected"].items() if v})
        self.cycles += n
        self.misses += int(res.metrics["deadline_misses"])

    def held(self) -> set[tuple[int, int]]:
        """(injection cycle, gateway cycle) of every held cycle."""
        return {(c, int(k)) for c, ks in self.held_by_shot.items() for k in ks}


def _injected(
    fault_log: Path, ran: dict[int, int], overflow: int
) -> tuple[Counter[str], set[tuple[int, int]], int]:
    """Faults injected within the cycles the gateway ran: by kind, the (injection cycle,
    gateway cycle) they damaged, and the duplicates."""
    injected: Counter[str] = Counter()
    expected_held: set[tuple[int, int]] = set()
    dups = 0
    with fault_log.open() as f:
        for row in csv.DictReader(f):
            c, kind = int(row["cycle"]), row["kind"]
            # the fake inverter counts the SYNCs it got: a SYNC lost on the way (a receiver
            # queue overflow, counted in tx_dropped) shifts its count against the gateway's
            # cycle k; the SYNC counter it echoes tells which k it was
            i = _gateway_cycle(int(row["sync"]), int(row["counter"]), overflow)
            if i >= ran.get(c, 0):
                continue  # during the ramp-down or the stop, after the gateway's last cycle
            injected[kind] += 1
            if kind in DAMAGING:
                expected_held.add((c, i))
            elif kind == "duplicate":
                dups += 1
    return injected, expected_held, dups


def build_parser() -> argparse.ArgumentParser:
    """The soak's options: its own, and the target's (``--bus``, ``--channel``,
    ``--devices``, ``--drive-node``, ``--sensor-node``: the one group of the commands)."""
    ap = argparse.ArgumentParser(
        prog="soak.py", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    add_target_arguments(
        ap,
        devices_help="drive.eds and sensor.eds of the drive the soak's fake inverter emulates "
        "(a shipped name such as 'vendor', or a path; default immhil's own)",
    )
    ap.add_argument("--minutes", type=float, default=10.0, help="length of the soak")
    ap.add_argument("--faults", default="soak", help="fault plan name or YAML path")
    ap.add_argument("--safety", default="default", help="safety supervision name or YAML path")
    ap.add_argument("--out", default=None, help="directory for the logs (default: a temp dir)")
    ap.add_argument(
        "--fake-realtime", action="store_true", help="fake inverter with SCHED_FIFO on CPU 0"
    )
    ap.add_argument(
        "--load", type=int, default=0, metavar="N",
        help="run N CPU-bound processes of ordinary priority for the whole soak (tools/load.py)",
    )  # fmt: skip
    return ap


TIMING_STOPS = {"tpdo_loss", "tpdo_rate", "controller_overrun", "emcy", "drive_fault"}
"""Safe stops that say the timing failed (answers missing, the loop late, the drive's SYNC
watchdog: EMCY 0x8700); under the soak's fault plan none is expected, since its faults are
single and far apart."""


def main(argv: list[str] | None = None) -> int:
    """The command (``--help``); exit status 0 when nothing was lost, every damaging fault
    was detected and no safe stop came from timing (:data:`TIMING_STOPS`)."""
    ap = build_parser()
    args = ap.parse_args(argv)
    if args.load < 0:
        ap.error("--load is 0 or more processes")
    # a private channel of the socket transport unless --channel names one; removed after
    private = None if args.channel or args.bus != "local" else tempfile.mkdtemp(prefix="soak-can-")
    try:
        with load.cpu_load(args.load):
            return _soak(args, args.channel or private)
    finally:
        if private is not None:
            shutil.rmtree(private, ignore_errors=True)


def _soak(args: argparse.Namespace, chan: str | None) -> int:

    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="immhil-soak-"))
    out.mkdir(parents=True, exist_ok=True)
    target = target_of(args, channel=chan)
    plan = load_faults(args.faults)
    safety = load_safety(args.safety)
    machine = load_machine("default")
    sc = load_scenario("form-injection")
    fault_log = out / "faults.csv"
    print(
        f"soak: {args.minutes:g} min real time, faults '{plan.name}', logs in {out}; drive "
        f"node {target.drive_node} ({target.eds('drive')}) on {target.where()}"
        + (f"; {args.load} CPU-bound processes beside" if args.load else "")
    )
    tally = _Tally()
    t_start = time.monotonic()
    # decided once: with --fake-realtime the fake inverter blocks at SCHED_FIFO (no poller's
    # CPU to keep off), else it polls on its own CPU and the gateway's threads (log writer,
    # memory sampler) stay off it
    fifo = {"inverter_policy": "fifo", "inverter_poll": False} if args.fake_realtime else {}
    placement = decide(probe(), **fifo)
    print(f"  {placement.line()}")
    with FakeInverterProcess(
        args.bus, "default", "plate", channel=chan, seed=0,
        poll=False if args.fake_realtime else None, policy="fifo" if args.fake_realtime else None,
        extra=["--faults", str(plan.source), "--fault-log", str(fault_log),
               *device_options(args)],
    ) as fake, off_the_inverter(placement) as away_notes:  # fmt: skip
        for note in away_notes:
            print(f"  note: {note}")
        mem = _MemorySampler(fake.proc.pid)
        session = Session(
            target, machine, node_timeout=30.0, log_dir=out, check_alive=fake.check_alive
        )
        try:
            with session:
                cyclic = session.cyclic
                ctrl = build_controller("mpc", machine, sc)
                ctrl.warm_up()
                session.bring_up()
                mem.start()
                t_end = time.monotonic() + 60.0 * args.minutes
                c = 0
                last_print = 0.0
                with realtime(placement) as notes:
                    for note in notes:
                        print(f"  note: {note}")
                    while time.monotonic() < t_end:
                        ctrl = build_controller("mpc", machine, sc)
                        ctrl.warm_up()
                        # between two shots no SYNC runs (controller set-up, metrics, the
                        # 0x2200 write): the power stage is off then, else the drive's SYNC
                        # watchdog (100 ms) would fault it, as on a real machine
                        _enable(session)
                        res = session.run(sc, ctrl, LoopOptions(safety=safety))
                        session.disable()
                        tally.add(c, res)
                        c += 1
                        now = time.monotonic()
                        if now - last_print > 30.0:
                            last_print = now
                            print(
                                f"  {now - t_start:6.0f} s: {c} injection cycles, "
                                f"{tally.cycles} cycles, {sum(tally.stops.values())} safe stops",
                                flush=True,
                            )
        finally:
            mem.stop.set()
        logger = session.logger
        assert logger is not None  # log_dir was given
        sent, received = cyclic.tx_frames, cyclic.rx_frames
        tx_dropped = getattr(cyclic, "tx_dropped", 0)
    wall = time.monotonic() - t_start
    held = tally.held()
    cycles, misses, stops, rejected = tally.cycles, tally.misses, tally.stops, tally.rejected
    overflow = session.gateway.codec.sync_overflow
    injected, expected_held, dups = _injected(fault_log, tally.ran, overflow)
    detected = expected_held & held
    own = held - expected_held
    print(f"\nran {wall / 60:.1f} min: {len(tally.ran)} injection cycles, {cycles} control cycles")
    print(
        f"  deadline misses {misses} ({misses / max(cycles, 1) * 1e4:.0f} per 10^4 cycles), "
        f"held cycles {len(held)}, safe stops {dict(stops) or 0}"
    )
    print(f"  faults injected: {dict(injected)}")
    print(
        f"  cycles damaged by an injected fault: {len(expected_held)}, held by the gateway: "
        f"{len(detected)} ({len(detected) / max(len(expected_held), 1):.1%}); held without an "
        f"injected fault (receive deadline misses of the loop): {len(own)}"
    )
    print(
        f"  duplicates injected {dups} (frames: x3 for 'all'), rejected as duplicate/stale: "
        f"{rejected.get('duplicate', 0)} / {rejected.get('stale', 0)}; rejected: {dict(rejected)}"
    )
    complete = logger.error_frames == 0 and logger.frames_logged >= sent + received
    print(
        f"  frames: cyclic bus sent {sent} + received {received} = {sent + received}, "
        f"logged {logger.frames_logged} (the whole bus), {logger.error_frames} error frames "
        f"({'nothing lost' if complete else 'FRAMES LOST'})"
    )
    if mem.samples:
        s = np.array(mem.samples, dtype=float)
        print(_mem_line("gateway RSS", s[:, 0], s[:, 1]))
        print(_mem_line("fake inverter RSS", s[:, 0], s[:, 2]))
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print(f"  gateway peak RSS (getrusage) {peak:.1f} MB")
    print(f"  frames the cyclic bus could not deliver (receiver queue full): {tx_dropped}")
    timing = {k: v for k, v in stops.items() if k in TIMING_STOPS}
    print(f"  safe stops from timing: {sum(timing.values())} {dict(timing) or ''}".rstrip())
    ok = complete and detected == expected_held and not timing
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
