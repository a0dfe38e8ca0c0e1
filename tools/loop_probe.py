"""Minimal probe of the HIL loop's exchange: raw AF_UNIX datagrams, two processes, no work.

Usage::

    python tools/loop_probe.py --seconds 20 --preset one-cpu
    python tools/loop_probe.py --seconds 20 --preset poll --json
    python tools/loop_probe.py --seconds 20 --master-cpu 1 --slave-cpu 0 --slave-mode spin

The master (this process) sends a SYNC frame at 1 kHz on absolute deadlines, with the loop's
own clock (:class:`immhil.gateway.loop.RealClock`: sleep to shortly before, then spin) and its
rule for a SYNC more than a period late (the missed slots are skipped, not sent as a burst). A
slave process answers each SYNC with three "TPDO" frames that echo the SYNC's counter; the
master polls for them until the loop's receive deadline (the protocol's: the next SYNC's slot
minus the loop's control budget, which for no work is its floor ``BUDGET_FLOOR_S``, 0.85 ms
after the slot) and then sends one "RPDO" frame, as
:class:`immhil.gateway.loop.CyclicLoop` does with the controller's setpoint. Frames are
SocketCAN ``can_frame`` structs (16 bytes) in preallocated bytearrays, sent with ``send`` and
received with ``recv_into`` on connected ``socket(AF_UNIX, SOCK_DGRAM)`` pairs.

Placement (``--preset`` or the single options; the same functions as a HIL run): the master
runs under :func:`immhil.rt.realtime` (SCHED_FIFO priority 50 when permitted, else the default
scheduler, with a note) or, with ``--master-policy other``, only pinned. The slave is started
like the fake inverter (``preexec_fn=normal_scheduling``) and then takes ``--slave-policy fifo``
(:func:`immhil.rt.try_realtime` with ``--slave-priority``) or stays SCHED_OTHER, pinned to
``--slave-cpu`` if given; ``--slave-mode block`` waits in ``recv``, ``spin`` polls without
blocking (a busy loop: as SCHED_OTHER it leaves the kernel its time, as FIFO it is throttled).

Counting (:func:`count_cycles`, shared with tools/bench_loop.py, which feeds it the loop's run
record): a cycle is a **miss** as immhil counts one (``CycleStats.deadline_misses``) if its
answer (the third TPDO) did not arrive before the receive deadline or its RPDO went out after
the next SYNC was due (a SYNC sent late makes its RPDO late too). Counted apart, per 10^4
cycles: **timeout** TPDOs (the set was incomplete at the deadline and nothing of it came later),
**late** TPDOs (incomplete at the deadline, but frames of it came later, in a following
cycle), **late RPDOs** (sent after SYNC k+1 was due) and **late SYNCs** (sent more than
:data:`LATE_SYNC_S` = 0.5 ms after their slot: half the period, far beyond any scheduling
jitter of a healthy cycle and the point after which the RPDO's budget of a 1 ms cycle is mostly
gone). The SYNC jitter is ``|T - 1 ms|`` of consecutive SYNCs. The first cycle of a run is left
out (the loop's first cycle waits like lockstep).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import gc
import json
import math
import os
import select
import socket
import struct
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterable, Mapping
from pathlib import Path

if not __package__:  # run as ``python tools/X.py``: import the tools as ``python -m`` does
    sys.path[0] = str(Path(__file__).resolve().parents[1])

import numpy as np

from immhil.rt import cpu_or_any
from tools.stats import summarize

T_S = 1e-3
"""SYNC period [s] (1 kHz)."""
LATE_SYNC_S = 0.5e-3
"""A SYNC sent more than this after its slot is a late SYNC."""

FRAME = struct.Struct("<IB3x8s")
"""SocketCAN's ``struct can_frame``: id, dlc, padding, 8 data bytes (the counter in byte 8)."""
SYNC_ID, RPDO_ID, STOP_ID, READY_ID = 0x080, 0x201, 0x7FF, 0x700
TPDO_IDS = (0x181, 0x281, 0x381)
_COUNTER = 8  # byte offset of data[0] in a frame

KEYS = (
    "sync_to_rpdo_us", "misses_per_1e4", "late_rpdo_per_1e4", "late_tpdo_per_1e4",
    "timeout_tpdo_per_1e4", "late_sync_per_1e4", "sync_jitter_us_p99",
)  # fmt: skip
"""The keys of a :func:`count_cycles` result that tools/bench_loop.py compares (``--json``)."""


# -- counting (one implementation for the probe and the loop) -----------------------------------
def classify(
    slot_s: np.ndarray, sync_s: np.ndarray, answer_us: np.ndarray, rpdo_us: np.ndarray,
    late: np.ndarray, *, T_s: float = T_S, late_sync_s: float = LATE_SYNC_S,
) -> dict[str, np.ndarray]:  # fmt: skip
    """Per-cycle flags of one run.

    Parameters
    ----------
    slot_s
        The SYNC slot (deadline) of each cycle [s].
    sync_s
        When the SYNC was sent [s] (same clock).
    answer_us
        SYNC sent -> third TPDO received [us]; NaN if the set was not complete at the receive
        deadline (the cycle held the last measurement).
    rpdo_us
        SYNC sent -> RPDO sent [us].
    late
        True where frames of an incomplete set came after the deadline (ignored where the set
        was complete).
    T_s, late_sync_s
        Period and late-SYNC threshold [s].

    Returns
    -------
    dict
        Boolean arrays ``miss``, ``incomplete``, ``late_tpdo``, ``timeout_tpdo``,
        ``late_rpdo``, ``late_sync``.
    """
    slot_s, sync_s = np.asarray(slot_s, float), np.asarray(sync_s, float)
    answer_us, rpdo_us = np.asarray(answer_us, float), np.asarray(rpdo_us, float)
    incomplete = ~np.isfinite(answer_us)
    late_tpdo = incomplete & np.asarray(late, bool)
    late_rpdo = sync_s + rpdo_us * 1e-6 > slot_s + T_s
    return {
        "miss": incomplete | late_rpdo,
        "incomplete": incomplete,
        "late_tpdo": late_tpdo,
        "timeout_tpdo": incomplete & ~late_tpdo,
        "late_rpdo": late_rpdo,
        "late_sync": sync_s - slot_s > late_sync_s,
    }


def percentiles(a: np.ndarray) -> dict:
    """p50 (the median), p99 and p99.9 of the finite values to 0.1 (None if there are none)."""
    s = summarize(a)
    figures = {"p50": s.median, "p99": s.p99, "p999": s.p999}
    return {k: round(v, 1) if s.n else None for k, v in figures.items()}


def count_cycles(
    runs: Iterable[Mapping[str, np.ndarray]], *, T_s: float = T_S,
    late_sync_s: float = LATE_SYNC_S, skip_first: int = 1,
) -> dict:  # fmt: skip
    """The figures of one or more runs (each a mapping of the :func:`classify` arrays
    ``slot_s``, ``sync_s``, ``answer_us``, ``rpdo_us``, ``late``), the first ``skip_first``
    cycles of each run left out.

    Returns the :data:`KEYS` (``sync_to_rpdo_us`` as p50/p99/p999), ``sync_to_tpdo_us`` (the
    complete answers), ``misses_with_late_sync_per_1e4``, ``cycles`` and the raw ``counts``.
    """
    flags: dict[str, list] = {}
    rpdo, answer, jitter = [], [], []
    for run in runs:
        cols = {k: np.asarray(run[k])[skip_first:] for k in
                ("slot_s", "sync_s", "answer_us", "rpdo_us", "late")}  # fmt: skip
        for name, f in classify(**cols, T_s=T_s, late_sync_s=late_sync_s).items():
            flags.setdefault(name, []).append(f)
        rpdo.append(cols["rpdo_us"].astype(float))
        answer.append(cols["answer_us"].astype(float))
        jitter.append(np.abs(np.diff(cols["sync_s"].astype(float)) * 1e6 - T_s * 1e6))
    f = {k: np.concatenate(v) for k, v in flags.items()}
    n = int(f["miss"].size) if f else 0
    counts = {k: int(v.sum()) for k, v in f.items()}
    counts["misses_with_late_sync"] = int((f["miss"] & f["late_sync"]).sum()) if n else 0

    def per(name: str) -> float | None:
        return round(counts.get(name, 0) / n * 1e4, 2) if n else None

    jit = summarize(np.concatenate(jitter) if jitter else np.zeros(0))
    return {
        "sync_to_rpdo_us": percentiles(np.concatenate(rpdo) if rpdo else np.zeros(0)),
        "misses_per_1e4": per("miss"),
        "late_rpdo_per_1e4": per("late_rpdo"),
        "late_tpdo_per_1e4": per("late_tpdo"),
        "timeout_tpdo_per_1e4": per("timeout_tpdo"),
        "late_sync_per_1e4": per("late_sync"),
        "sync_jitter_us_p99": round(jit.p99, 1) if jit.n else None,
        "misses_with_late_sync_per_1e4": per("misses_with_late_sync"),
        "sync_to_tpdo_us": percentiles(np.concatenate(answer) if answer else np.zeros(0)),
        "cycles": n,
        "counts": counts,
    }


# -- placement ----------------------------------------------------------------------------------
# The placement is immhil.rt's: ``inverter`` is the slave's side, ``gateway`` the master's.
def preset(name: str, facts: object | None = None) -> object:
    """A named placement (:data:`PRESETS`) decided by :func:`immhil.rt.decide` for this machine."""
    from immhil import rt

    facts = rt.probe() if facts is None else facts
    return rt.decide(facts, **PRESETS[name])


PRESETS = {
    "default": {},
    "one-cpu": {"inverter_cpu": 1, "gateway_cpu": 1},
    "poll": {"inverter_cpu": 0, "gateway_cpu": 1, "inverter_poll": True, "inverter_pace": False},
    "pace": {"inverter_cpu": 0, "gateway_cpu": 1, "inverter_pace": True},
    "block": {"inverter_cpu": -1, "inverter_poll": False, "inverter_policy": "other"},
}
"""Overrides of :func:`immhil.rt.decide` by name. ``default``: the default of a HIL run on
this machine; ``one-cpu``: both on CPU 1, the slave blocking with SCHED_FIFO above the
master (when permitted); ``poll``: the slave busy-polls as SCHED_OTHER on CPU 0, the master
SCHED_FIFO on CPU 1; ``block``: the slave blocks as SCHED_OTHER on any CPU (the fake
inverter's arrangement before issue 17)."""


def describe(placement: object) -> str:
    """One line: how the slave and the master run."""
    inv = placement.inverter
    return f"slave {inv.how} {inv.describe()}; master {placement.gateway.describe()}"


def observe(pid: int = 0, poll: bool = False) -> object:
    """The :class:`immhil.rt.Side` a thread (``pid`` 0: the caller) or process runs with now:
    CPU (if pinned to one), policy, priority and timer slack; ``poll`` as given."""
    from immhil import rt

    policy = os.sched_getscheduler(pid)
    prio = os.sched_getparam(pid).sched_priority
    cpus = os.sched_getaffinity(pid)
    cpu = next(iter(cpus)) if len(cpus) == 1 else None
    slack = rt.timer_slack_ns() if pid == 0 else None
    if pid:
        with contextlib.suppress(OSError, ValueError):
            slack = int(Path(f"/proc/{pid}/timerslack_ns").read_text())
    if not slack:  # 0: the kernel's figure for a real-time thread (setting 0 resets it)
        slack = None
    fifo = policy == os.SCHED_FIFO
    return rt.Side(cpu, rt.FIFO if fifo else rt.OTHER, prio if fifo else 0, poll, slack)


def cpu_seconds(pid: int) -> float:
    """CPU time used so far by process ``pid`` (all its threads) [s] (Linux ``/proc``)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime + stime


# -- the slave ----------------------------------------------------------------------------------
def _slave(directory: str, side: object) -> None:
    """Answer every SYNC with three TPDOs echoing its counter until the stop frame."""
    from immhil import rt
    from immhil.rt import apply

    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(os.path.join(directory, "slave.sock"))
    sock.connect(os.path.join(directory, "master.sock"))
    for note in apply(side):
        print(f"slave: {note}", flush=True)
    buf = bytearray(FRAME.size)
    tpdos = [bytearray(FRAME.pack(i, 8, bytes(8))) for i in TPDO_IDS]
    t1, t2, t3 = tpdos
    sock.send(bytearray(FRAME.pack(READY_ID, 0, bytes(8))))
    sock.setblocking(not side.poll)
    recv_into, send = sock.recv_into, sock.send
    pacer = rt.SyncPacer() if side.pace else None
    fifo = side.policy == rt.FIFO
    pc = time.perf_counter
    gc.disable()
    while True:
        if pacer is not None:  # as the fake inverter paces (FakeInverter.serve)
            w = pacer.wait(pc())
            if (w is not None) != fifo:  # SCHED_FIFO only while paced
                fifo = w is not None
                rt.set_policy(side.policy if fifo else rt.OTHER, side.priority)
            if w and not select.select([sock], [], [], None if w == math.inf else w)[0]:
                continue
        try:
            recv_into(buf)
        except BlockingIOError:
            continue
        if buf[0] != 0x80:  # the low byte of the id: SYNC 0x080, RPDO 0x201, STOP 0x7FF
            if buf[0] == 0xFF:
                break
            continue  # the RPDO: taken, not answered (as the drive latches it)
        c = buf[_COUNTER]
        t1[_COUNTER] = t2[_COUNTER] = t3[_COUNTER] = c
        send(t1)
        send(t2)
        send(t3)
        if pacer is not None:
            pacer.sync(pc())
    sock.close()
    if pacer is not None:
        print(f"slave: paced, {pacer.early} SYNCs came while it slept", flush=True)


def _start_slave(directory: str, side: object) -> subprocess.Popen:
    """The slave as a child process, started as :class:`immhil.gateway.hil.FakeInverterProcess`
    starts the fake inverter (default scheduling, then its own placement)."""
    from immhil.rt import normal_scheduling

    cmd = [sys.executable, str(Path(__file__).resolve()), "--slave", directory,
           json.dumps(dataclasses.asdict(side))]  # fmt: skip
    return subprocess.Popen(
        cmd, preexec_fn=normal_scheduling, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True,
    )  # fmt: skip


# -- the master ---------------------------------------------------------------------------------
def _cycles(sock: socket.socket, n: int, rx_deadline_s: float, clock: object) -> dict:
    """``n`` cycles of SYNC, three TPDOs (until ``rx_deadline_s`` after the SYNC's slot), RPDO;
    the columns."""
    pc = time.perf_counter
    wait_until = clock.wait_until
    slot, sent, answer, rpdo = [0.0] * n, [0.0] * n, [np.nan] * n, [0.0] * n
    late = [False] * n
    sync = bytearray(FRAME.pack(SYNC_ID, 1, bytes(8)))
    out = bytearray(FRAME.pack(RPDO_ID, 8, bytes(8)))
    buf = bytearray(FRAME.size)
    recv_into, send = sock.recv_into, sock.send
    pending: dict[int, int] = {}  # counter -> cycle of an incomplete set
    t0 = pc() + 2e-3
    for k in range(n):
        t_sync = t0 + k * T_S
        now = pc()
        if now > t_sync + T_S:  # the loop's rule: skip the missed slots, no burst
            t0 = now - k * T_S
            t_sync = now
        wait_until(t_sync)
        c = k & 0xFF
        pending.pop(c, None)
        sync[_COUNTER] = c
        out[_COUNTER] = c
        t_sent = pc()
        send(sync)
        deadline = t_sync + rx_deadline_s
        got = 0
        while True:
            now = pc()
            if now >= deadline:
                pending[c] = k
                break
            try:
                recv_into(buf)
            except BlockingIOError:
                continue
            e = buf[_COUNTER]
            if e == c:
                got += 1
                if got == 3:
                    answer[k] = (pc() - t_sent) * 1e6
                    break
            elif e in pending:
                late[pending[e]] = True
        send(out)
        t_done = pc()
        slot[k], sent[k], rpdo[k] = t_sync, t_sent, (t_done - t_sent) * 1e6
    # frames of the last cycles that are still on their way
    end = pc() + 0.05
    while pending and pc() < end:
        if select.select([sock], [], [], 0.01)[0]:
            recv_into(buf)
            if buf[_COUNTER] in pending:
                late[pending[buf[_COUNTER]]] = True
    return {"slot_s": np.array(slot), "sync_s": np.array(sent), "answer_us": np.array(answer),
            "rpdo_us": np.array(rpdo), "late": np.array(late)}  # fmt: skip


def probe_columns(seconds: float, placement: object) -> tuple[dict, list[str]]:
    """Run the exchange for ``seconds`` with ``placement`` (:class:`immhil.rt.Placement`);
    the per-cycle columns and the notes."""
    from immhil.gateway.loop import BUDGET_FLOOR_S, RealClock
    from immhil.rt import placed

    n = max(int(round(seconds / T_S)), 2)
    notes: list[str] = []
    with tempfile.TemporaryDirectory(prefix="loop-probe-") as d:
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        sock.bind(os.path.join(d, "master.sock"))
        proc = _start_slave(d, placement.inverter)
        try:
            ready = select.select([sock], [], [], 20.0)[0]
            if not ready:
                raise RuntimeError("the probe's slave process did not start within 20 s")
            sock.recv(FRAME.size)
            sock.connect(os.path.join(d, "slave.sock"))
            sock.setblocking(False)
            with placed(placement.gateway) as master_notes:
                notes += [f"master: {m}" for m in master_notes]
                gc.collect()
                gc.disable()
                try:
                    cols = _cycles(sock, n, T_S - BUDGET_FLOOR_S, RealClock())
                finally:
                    gc.enable()
            sock.send(bytearray(FRAME.pack(STOP_ID, 0, bytes(8))))
            out, err = proc.communicate(timeout=10)
            notes += [line for line in out.splitlines() if line.strip()]
            if proc.returncode:
                raise RuntimeError(f"the probe's slave exited with {proc.returncode}: {err}")
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            sock.close()
    return cols, notes


def run_probe(seconds: float, placement: object | None = None) -> dict:
    """The probe's figures (:func:`count_cycles`) for ``seconds`` of 1 kHz cycles.

    Parameters
    ----------
    seconds
        Length of the run (1000 cycles a second).
    placement
        :class:`immhil.rt.Placement`: ``inverter`` is the slave's side, ``gateway`` the
        master's; default: a HIL run's default on this machine (:func:`immhil.rt.decide`).

    Returns
    -------
    dict
        :func:`count_cycles`' figures, ``placement`` (the line) and ``notes`` (what could
        not be done, and the decision's notes).
    """
    placement = placement if placement is not None else preset("default")
    cols, notes = probe_columns(seconds, placement)
    res = count_cycles([cols])
    res["placement"] = describe(placement)
    res["notes"] = list(placement.notes) + notes
    return res


# -- the command --------------------------------------------------------------------------------
def print_figures(label: str, r: Mapping) -> None:
    """Human-readable lines of a :func:`count_cycles` result."""
    print(label)
    for name, key in (("SYNC -> RPDO sent", "sync_to_rpdo_us"),
                      ("SYNC -> third TPDO", "sync_to_tpdo_us")):  # fmt: skip
        p = r[key]
        if p["p50"] is None:
            print(f"  {name:<24} (no samples)")
        else:
            print(f"  {name:<24} p50 {p['p50']:7.1f} us  p99 {p['p99']:7.1f} us  "
                  f"p99.9 {p['p999']:7.1f} us")  # fmt: skip
    print(f"  SYNC jitter |T - 1 ms|   p99 {r['sync_jitter_us_p99']} us")
    print(
        f"  per 10^4 of {r['cycles']} cycles: misses {r['misses_per_1e4']} (with a late SYNC "
        f"{r['misses_with_late_sync_per_1e4']}), late RPDOs {r['late_rpdo_per_1e4']}, late "
        f"TPDOs {r['late_tpdo_per_1e4']}, TPDO time-outs {r['timeout_tpdo_per_1e4']}, late "
        f"SYNCs {r['late_sync_per_1e4']}"
    )


def placement_from(args: argparse.Namespace) -> object:
    """The placement of the command line: the preset, overridden by the single options."""
    from immhil import rt

    over = dict(PRESETS[args.preset])
    names = {"master_cpu": "gateway_cpu", "master_policy": "gateway_policy",
             "slave_cpu": "inverter_cpu", "slave_policy": "inverter_policy"}  # fmt: skip
    for opt, key in names.items():
        if hasattr(args, opt):
            over[key] = getattr(args, opt)
    if hasattr(args, "slave_mode"):
        over["inverter_poll"] = args.slave_mode != "block"
        over["inverter_pace"] = args.slave_mode == "pace"
    placement = rt.decide(rt.probe(), **over)  # ValueError: a one-line message
    if hasattr(args, "slave_priority") and placement.inverter.policy == rt.FIFO:
        inv = dataclasses.replace(placement.inverter, priority=args.slave_priority)
        placement = dataclasses.replace(placement, inverter=inv)
    return placement


def main(argv: list[str] | None = None) -> int:
    """The command (``--help``)."""
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--slave"]:  # internal: the slave process
        from immhil.rt import Side

        _slave(argv[1], Side(**json.loads(argv[2])))
        return 0
    ap = argparse.ArgumentParser(
        prog="loop_probe.py", description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )  # fmt: skip
    ap.add_argument("--seconds", type=float, default=20.0, help="length of the run (1000 SYNC/s)")
    ap.add_argument(
        "--preset", choices=sorted(PRESETS), default="default",
        help="a placement (default: a HIL run's default here); the options below override it",
    )  # fmt: skip
    sup = argparse.SUPPRESS  # given: overrides the preset
    ap.add_argument("--master-cpu", type=cpu_or_any, default=sup, help="master's CPU, or 'any'")
    ap.add_argument("--master-policy", choices=("fifo", "other"), default=sup)
    ap.add_argument("--slave-cpu", type=cpu_or_any, default=sup, help="CPU of the slave, or 'any'")
    ap.add_argument("--slave-policy", choices=("fifo", "other"), default=sup)
    ap.add_argument(
        "--slave-priority", type=int, default=sup, help="SCHED_FIFO priority of a fifo slave"
    )
    ap.add_argument(
        "--slave-mode", choices=("block", "poll", "pace"), default=sup,
        help="block in recv, busy-poll, or sleep until shortly before each SYNC and poll then "
        "(the fake inverter's --block / --poll / --pace)",
    )  # fmt: skip
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    if not args.seconds > 0:
        ap.error("--seconds must be positive")
    if not 1 <= getattr(args, "slave_priority", 1) <= 99:
        ap.error("--slave-priority must be 1..99")
    try:
        placement = placement_from(args)
    except ValueError as err:
        ap.error(str(err))
    try:
        res = run_probe(args.seconds, placement)
    except (RuntimeError, OSError) as err:
        print(f"loop_probe.py: {err}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(res))
    else:
        for note in res["notes"]:
            print(f"note: {note}")
        print_figures(f"probe: {res['placement']}", res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
