"""Benchmark: the HIL loop on the bus (socket transport; vcan0 too where the kernel has it),
and in the same run a minimal probe of the same exchange for comparison (tools/loop_probe.py).

Usage::

    python tools/bench_loop.py [--seconds 60] [--bus local] [--json] [--skip-probe]
        [--devices vendor --drive-node 5 --sensor-node 6]

Example: ``python tools/bench_loop.py --seconds 20 --json`` prints one JSON object with the
loop's figures, the probe's, their ratio and the lockstep rate.

Prints, each as median, p99 and max:

1. one-way frame latency of the transport: half the round trip of a frame to an echo process
   that answers with three frames (as the drive answers SYNC with three TPDOs);
2. over a real-time run of ``--seconds`` (repeated form-injection cycles with the MPC against
   the fake-inverter process): SYNC period jitter (deviation of the SYNC period from 1 ms),
   SYNC -> last TPDO received (cycles whose TPDOs came complete; the time-outs are counted
   apart), SYNC -> RPDO sent, and the deadline misses per 10^4 cycles (the loop's own count);
3. the counted figures of that run and of the probe, run right after it for ``--seconds``
   with the placement the run had (the fake inverter's and the gateway loop's CPU, policy,
   priority and timer slack as observed while they ran; poll or block from the fake
   inverter's CPU time), counted by one function (``loop_probe.count_cycles``): misses as
   immhil counts them (TPDOs incomplete at the receive deadline, or the RPDO after the next
   SYNC was due), TPDO time-outs (nothing more came) and late TPDOs (came after the deadline:
   the loop's own ``tpdo_late`` column), late RPDOs, late SYNCs (> 0.5 ms after the slot),
   SYNC -> RPDO p50/p99/p99.9 and the SYNC jitter p99; and the ratio loop / probe;
4. lockstep throughput: cycles per second of one form-injection cycle.

Targets (issue 17, this 2-core machine): misses at most 2x the probe's plus 5 per 10^4 in
the same run, SYNC -> RPDO p99 <= 450 us, lockstep >= 2500 cycles/s (``targets`` in the
JSON). The machine may be shared: compare the loop with the probe of the same run, not with
a figure of another day.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import re
import shlex
import shutil
import sys
import tempfile
import time
from pathlib import Path

if not __package__:  # run as ``python tools/X.py``: import the tools as ``python -m`` does
    sys.path[0] = str(Path(__file__).resolve().parents[1])

import can
import numpy as np

from immhil import rt
from immhil.bus.busconfig import load_bus, open_bus, vcan_available
from immhil.bus.target import Target, add_target_arguments, device_options, target_of
from immhil.config import SafetyParams, load_machine, load_scenario
from immhil.control.factory import build_controller
from immhil.emulator.process import POLL_WINDOW_S
from immhil.gateway.hil import FakeInverterProcess
from immhil.gateway.loop import LoopOptions
from immhil.gateway.session import Session
from immhil.rt import Placement, realtime
from tools import load, loop_probe  # the load; the probe's counting and the probe
from tools.stats import summarize

OWN_COUNTS = ("tpdo_timeouts", "tpdo_late", "rpdo_late", "sync_late")
"""The loop's own timing counts (``CycleStats``) besides ``deadline_misses``."""
_STALE = re.compile(r"echoes SYNC (\d+), not (\d+)")


def _stats(label: str, a: np.ndarray) -> None:
    print(f"  {label:<34} {summarize(a).line(digits=1)}")


def _echo(cfg_name: str, channel: str | None) -> None:
    bus = open_bus(load_bus(cfg_name), **({"channel": channel} if channel else {}))
    try:
        while True:
            m = bus.recv(1.0)
            if m is None:
                continue
            if m.arbitration_id == 0x7FF:
                break
            for i in range(3):
                bus.send(can.Message(arbitration_id=0x181 + i, data=m.data, is_extended_id=False))
    finally:
        bus.shutdown()


def transport_latency(cfg_name: str, channel: str | None, n: int = 3000) -> np.ndarray:
    """One-way latency [us] = half the round trip (1 frame out, 3 back), a spinning receiver."""
    p = mp.get_context("spawn").Process(target=_echo, args=(cfg_name, channel), daemon=True)
    p.start()
    bus = open_bus(load_bus(cfg_name), **({"channel": channel} if channel else {}))
    try:
        time.sleep(2.5)  # the echo process imports and binds
        out = []
        for k in range(n):
            t0 = time.perf_counter()
            bus.send(can.Message(arbitration_id=0x080, data=[k % 240 + 1], is_extended_id=False))
            got = 0
            while got < 3 and time.perf_counter() - t0 < 0.1:
                if bus.recv(0.0) is not None:
                    got += 1
            out.append((time.perf_counter() - t0) / 2 * 1e6 if got == 3 else np.nan)
        bus.send(can.Message(arbitration_id=0x7FF, data=[], is_extended_id=False))
    finally:
        bus.shutdown()
        p.join(5)
    return np.array(out[100:])


def _target(cfg_name: str, channel: str | None, args: argparse.Namespace | None) -> Target:
    """The target on bus ``cfg_name``: the drive of ``--devices``, ``--drive-node``,
    ``--sensor-node`` (immhil's own at nodes 1 and 2 without ``args``)."""
    if args is None:
        return Target(load_bus(cfg_name), channel=channel)
    return target_of(args, bus=cfg_name, channel=channel)


def _session(target: Target, fake: FakeInverterProcess) -> Session:
    """The gateway's session with the fake inverter on the target's channel."""
    return Session(
        target, load_machine("default"), node_timeout=20.0, check_alive=fake.check_alive
    )


# timing only: the TPDO supervision would cut cycles short on a starved machine (the fault
# reactions are tested in tests/hil/test_faults.py and soaked by tools/soak.py)
TIMING_ONLY = SafetyParams(max_missing=10**9, max_missing_rate=1.0, max_overruns=10**9)


def _own_columns(rec: object) -> dict | None:
    """The loop's own timing columns (``LOOP_TIMING_COLUMNS``), None in an older record."""
    try:
        return {c: np.asarray(rec[c][: rec.n], float) for c in ("slot_s", "rx_complete",
                                                                 "tpdo_late")}  # fmt: skip
    except KeyError:
        return None


def loop_columns(rec: object, stale: list[tuple[int, str]], overflow: int, T_s: float) -> dict:
    """The :func:`loop_probe.count_cycles` columns of one injection cycle's run record.

    The loop records its SYNC slot, whether the TPDOs came complete before the receive
    deadline and whether they came later (``slot_s``, ``rx_complete``, ``tpdo_late``): they
    are taken as they are, so that the counts are the loop's own (``CycleStats``). In a
    record without them (a loop before issue 17 item 3) they are derived: the SYNC slot is
    the one the loop computed the slack to: ``slack = slot + T_s - t_rpdo``; a held (not
    fresh) cycle has no answer; it is late if a stale TPDO echoing its SYNC came in a later
    cycle (``stale``: the gateway's ``(k, detail)`` stale-frame events).
    """
    n = rec.n
    sync_s = np.asarray(rec["sync_s"][:n], float)
    rpdo_us = np.asarray(rec["rpdo_us"][:n], float)
    own = _own_columns(rec)
    if own is not None:
        complete = own["rx_complete"] > 0.5
        answer = np.where(complete, np.asarray(rec["rx_latency_us"][:n], float), np.nan)
        return {"slot_s": own["slot_s"], "sync_s": sync_s, "answer_us": answer,
                "rpdo_us": rpdo_us, "late": own["tpdo_late"] > 0.5}  # fmt: skip
    slot_s = sync_s + (rpdo_us + np.asarray(rec["slack_us"][:n], float)) * 1e-6 - T_s
    fresh = np.asarray(rec["fresh"][:n]) > 0.5
    # rx_latency_us is 0 when the TPDOs never came complete (the loop returns t_sent then)
    answer = np.where(fresh, np.asarray(rec["rx_latency_us"][:n], float), np.nan)
    late = np.zeros(n, bool)
    for k, detail in stale:
        m = _STALE.search(detail)
        if m and overflow:
            i = k - (int(m.group(2)) - int(m.group(1))) % overflow
        else:  # no echo to tell: the last held cycle before
            held = np.flatnonzero(~fresh[:k])
            i = int(held[-1]) if held.size else -1
        if 0 <= i < n and not fresh[i]:
            late[i] = True
    return {"slot_s": slot_s, "sync_s": sync_s, "answer_us": answer, "rpdo_us": rpdo_us,
            "late": late}  # fmt: skip


def realtime_run(
    cfg_name: str, channel: str | None, seconds: float, fake_rt: bool = False, spin: bool = False,
    inverter_args: list[str] | None = None, args: argparse.Namespace | None = None,
    probe: bool = True, pace: bool | None = None,
) -> dict:  # fmt: skip
    """Repeated real-time form-injection cycles until the loop has run ``seconds``, each
    followed by a segment of the probe (:func:`loop_probe.probe_columns`) as long as that
    cycle, with the same placement, so that the loop and the probe see the same host (each
    gets ``seconds``: the run takes twice as long); the loop's timing figures, the probe's
    columns and the placement.

    The fake inverter's placement is the child's own decision with the overrides
    (``fake_rt``: it blocks at SCHED_FIFO; ``spin``: it polls; ``pace``: True paces, False
    does not); ``placement`` in the result is that decision (:func:`immhil.rt.decide` with the
    same facts and overrides), ``observed`` the policies seen while the loop ran.
    """
    machine = load_machine("default")
    sc = load_scenario("form-injection")
    runs, sync, lat, rpdo, cycles, misses, timeouts, trips = [], [], [], [], 0, 0, 0, []
    probes: list[dict] = []
    probe_notes: list[str] = []
    own = dict.fromkeys(OWN_COUNTS, 0)
    # --fake-realtime: the fake inverter blocks at SCHED_FIFO; --spin: it polls
    poll = False if fake_rt else (True if spin else None)
    policy = "fifo" if fake_rt else None
    if poll is not None and pace is None:
        pace = False
    placement = rt.decide(
        rt.probe(), inverter_poll=poll, inverter_policy=policy, inverter_pace=pace
    )
    target = _target(cfg_name, channel, args)
    extra = [*(device_options(args) if args is not None else []), *(inverter_args or [])]
    loop_cpu, loop_s = 0.0, 0.0  # the fake inverter's CPU time and the wall time of the loop
    with FakeInverterProcess(
        cfg_name, "default", "plate", channel=channel, seed=0, poll=poll, policy=policy,
        pace=pace, extra=extra,
    ) as fake:  # fmt: skip
        pid = fake.proc.pid
        with _session(target, fake) as session:
            gw = session.gateway
            ctrl = build_controller("mpc", machine, sc)
            ctrl.warm_up()
            session.bring_up()
            with realtime(placement) as notes:
                gateway_side = loop_probe.observe(0)
                fake_side = loop_probe.observe(pid)
                while loop_s < seconds:  # the loop's own time; the probe's segments apart
                    ctrl = build_controller("mpc", machine, sc)
                    ctrl.warm_up()
                    session.enable()  # power stage off between shots: no SYNC runs meanwhile
                    cpu0, t0 = loop_probe.cpu_seconds(pid), time.monotonic()
                    res = session.run(sc, ctrl, LoopOptions(safety=TIMING_ONLY))
                    loop_cpu += loop_probe.cpu_seconds(pid) - cpu0
                    loop_s += time.monotonic() - t0
                    session.disable()
                    if res.safety["stop_reason"]:  # e.g. the drive's SYNC watchdog fired
                        trips.append(res.safety["stop_detail"])
                    rec = res.record
                    stale = [(e.k, e.detail) for e in gw.monitor.events if e.kind == "stale"]
                    runs.append(
                        loop_columns(rec, stale, gw.codec.sync_overflow, machine.drive.T_s)
                    )
                    periods = np.diff(rec["sync_s"]) * 1e6
                    sync.append(periods[1:])  # the first period follows the long first cycle
                    fresh = rec["fresh"] > 0.5  # a time-out records latency 0: left out
                    lat.append(rec["rx_latency_us"][fresh])
                    rpdo.append(rec["rpdo_us"])
                    cycles += res.stats.cycles
                    misses += res.stats.deadline_misses
                    timeouts += res.stats.rx_timeouts
                    for key in own:
                        own[key] += getattr(res.stats, key, 0)
                    if probe:  # as many cycles of the probe, right after, on the same host
                        time.sleep(POLL_WINDOW_S + 0.1)  # the idle fake inverter stops polling
                        cols, pn = loop_probe.probe_columns(
                            res.stats.cycles * machine.drive.T_s, placement
                        )
                        probes.append(cols)
                        probe_notes += [n for n in pn if n not in probe_notes]
    share = loop_cpu / loop_s if loop_s else 0.0
    return {
        "sync_period_us": np.concatenate(sync),
        "latency_us": np.concatenate(lat),
        "rpdo_us": np.concatenate(rpdo),
        "cycles": cycles,
        "misses": misses,
        "rx_timeouts": timeouts,
        "own_counts": own,
        "trips": trips,
        "runs": runs,
        "probes": probes,
        "probe_notes": probe_notes,
        "placement": placement,
        "observed": Placement(fake_side, gateway_side),
        "inverter_cpu_share": share,
        "notes": notes,
    }


def lockstep_rate(
    cfg_name: str, channel: str | None, args: argparse.Namespace | None = None
) -> tuple[int, float]:
    """Cycles and wall time of one lockstep form-injection cycle."""
    machine = load_machine("default")
    sc = load_scenario("form-injection")
    with (
        FakeInverterProcess(
            cfg_name, "default", "plate", channel=channel, seed=0, sync_timeout_ms=10000,
            pace=False, extra=device_options(args) if args is not None else None,
        ) as fake,
        _session(_target(cfg_name, channel, args), fake) as session,
    ):  # fmt: skip
        ctrl = build_controller("mpc", machine, sc)
        ctrl.warm_up()
        session.bring_up()
        t0 = time.perf_counter()
        m = session.run(sc, ctrl, LoopOptions(lockstep=True, ramp_down_cycles=0)).metrics
        dt = time.perf_counter() - t0
    return m["cycles"], dt


def _ratio(a: float | None, b: float | None) -> float | None:
    return None if a is None or not b else round(a / b, 2)


P99_TARGET_US = 450.0
"""SYNC -> RPDO p99 target on a quiet machine [us] (issue 17)."""
P99_LOADED_TARGET_US = 600.0
"""SYNC -> RPDO p99 target with ``--load`` (issue 31) [us]."""


def compare(
    loop: dict | None, probe: dict | None, lockstep: float | None, loaded: int = 0
) -> dict:
    """Ratio loop / probe and the targets of issues 17 and 31 (None where a side is missing;
    the SYNC -> RPDO p99 target is :data:`P99_LOADED_TARGET_US` with a load)."""
    have = loop is not None and probe is not None
    ratio = None
    if have:
        ratio = {
            "misses": _ratio(loop["misses_per_1e4"], probe["misses_per_1e4"]),
            "late_sync": _ratio(loop["late_sync_per_1e4"], probe["late_sync_per_1e4"]),
            "sync_to_rpdo_p99": _ratio(
                loop["sync_to_rpdo_us"]["p99"], probe["sync_to_rpdo_us"]["p99"]
            ),
        }
    p99 = loop["sync_to_rpdo_us"]["p99"] if loop is not None else None
    p99_target = P99_LOADED_TARGET_US if loaded else P99_TARGET_US
    targets = {
        "misses": (loop["misses_per_1e4"] <= 2 * probe["misses_per_1e4"] + 5) if have else None,
        "sync_to_rpdo_p99": None if p99 is None else p99 <= p99_target,
        "lockstep": None if lockstep is None else lockstep >= 2500.0,
    }
    return {"ratio": ratio, "targets": targets, "sync_to_rpdo_p99_target_us": p99_target}


def method(args: argparse.Namespace) -> dict:
    """How the run was measured (the JSON's ``method``)."""
    return {
        "seconds": args.seconds,
        "alternating": None if args.skip_probe or args.skip_realtime else (
            "each real-time injection cycle of the loop is followed by a segment of the probe "
            "with as many 1 ms cycles and the same placement"
        ),
        "load": load.describe(args.load) if args.load else None,
        "pace": args.pace,
    }  # fmt: skip


def bench_bus(name: str, channel: str | None, args: argparse.Namespace) -> dict:
    """Everything for one bus; prints the human lines unless ``--json``; the JSON object."""
    say = (lambda *a, **k: None) if args.json else print
    out: dict = {"bus": name, "loop": None, "probe": None, "lockstep_cycles_s": None,
                 "method": method(args)}  # fmt: skip
    say(f"bus '{name}'")
    if not args.probe_only:
        lat = transport_latency(name, channel)
        out["transport_one_way_us"] = loop_probe.percentiles(lat)
        if not args.json:
            _stats("one-way frame latency", lat)
    if not (args.skip_realtime or args.probe_only):
        r = realtime_run(
            name, channel, args.seconds, args.fake_realtime, args.spin, args.inverter_args, args,
            probe=not args.skip_probe, pace=args.pace,
        )  # fmt: skip
        for note in r["notes"]:
            say(f"  note: {note}")
        if not args.json:
            _stats("SYNC period jitter |T - 1 ms|", np.abs(r["sync_period_us"] - 1000.0))
            _stats("SYNC -> last TPDO received", r["latency_us"])
            _stats("SYNC -> RPDO sent", r["rpdo_us"])
        oc = r["own_counts"]
        say(
            f"  deadline misses: {r['misses']} in {r['cycles']} cycles = "
            f"{r['misses'] / max(r['cycles'], 1) * 1e4:.0f} per 10^4 cycles (the loop's "
            f"count: {oc['tpdo_timeouts']} TPDO time-outs, {oc['tpdo_late']} late TPDOs, "
            f"{oc['rpdo_late']} late RPDOs; {oc['sync_late']} late SYNCs)"
        )
        if r["trips"]:
            say(f"  drive stops during the run: {len(r['trips'])} ({r['trips'][0]})")
        placement = r["placement"]
        loop = loop_probe.count_cycles(r["runs"], T_s=load_machine("default").drive.T_s)
        loop.update(
            placement=loop_probe.describe(placement), notes=r["notes"],
            observed_at_start=loop_probe.describe(r["observed"]),
            immhil_deadline_misses_per_1e4=round(r["misses"] / max(r["cycles"], 1) * 1e4, 2),
            **{f"immhil_{k}_per_1e4": round(v / max(r["cycles"], 1) * 1e4, 2)
               for k, v in r["own_counts"].items()},  # fmt: skip
            drive_stops=len(r["trips"]), inverter_cpu_share=round(r["inverter_cpu_share"], 2),
            segments=len(r["runs"]),
        )  # fmt: skip
        out["loop"] = loop
        if not args.json:
            loop_probe.print_figures(f"  loop, counted: {loop['placement']}", loop)
        if r["probes"]:
            probe = loop_probe.count_cycles(r["probes"])
            probe.update(
                placement=loop_probe.describe(placement),
                notes=list(placement.notes) + r["probe_notes"], segments=len(r["probes"]),
            )  # fmt: skip
            out["probe"] = probe
            if not args.json:
                for note in probe["notes"]:
                    print(f"  note: {note}")
                loop_probe.print_figures(
                    f"  probe, same placement, alternating: {probe['placement']}", probe
                )
    elif args.probe_only:  # a HIL run's default placement here
        probe = loop_probe.run_probe(args.seconds, loop_probe.preset("default"))
        out["probe"] = probe
        if not args.json:
            for note in probe["notes"]:
                print(f"  note: {note}")
            loop_probe.print_figures(f"  probe: {probe['placement']}", probe)
    if not args.probe_only:
        n, dt = lockstep_rate(name, channel, args)
        out["lockstep_cycles_s"] = round(n / dt, 1)
        say(f"  lockstep: {n} cycles in {dt:.2f} s = {n / dt:.0f} cycles/s")
    out.update(compare(out["loop"], out["probe"], out["lockstep_cycles_s"], args.load))
    if not args.json and out["ratio"] is not None:
        q = out["ratio"]
        print(
            f"  loop / probe: misses {q['misses']}, late SYNCs {q['late_sync']}, "
            f"SYNC -> RPDO p99 {q['sync_to_rpdo_p99']}"
        )
    return out


BUSES = ("local", "vcan", "all")
"""What ``--bus`` takes here: the socket transport, vcan0, or each one available."""


def build_parser() -> argparse.ArgumentParser:
    """The benchmark's options: its own and the target's group (``--bus`` of :data:`BUSES`,
    ``--channel``, ``--devices``, ``--drive-node``, ``--sensor-node``)."""
    ap = argparse.ArgumentParser(
        prog="bench_loop.py", description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )  # fmt: skip
    add_target_arguments(
        ap, bus_default=None,
        bus_help="the bus: local, vcan or all (default: every one available; with --json: "
        "local)",
        devices_help="drive.eds and sensor.eds of the drive the benchmark's fake inverter "
        "emulates (a shipped name such as 'vendor', or a path; default immhil's own)",
    )  # fmt: skip
    ap.add_argument("--seconds", type=float, default=60.0, help="length of the real-time run")
    ap.add_argument("--skip-realtime", action="store_true", help="no real-time run, no probe")
    ap.add_argument("--skip-probe", action="store_true", help="no probe after the run")
    ap.add_argument(
        "--probe-only", action="store_true",
        help="only the probe, with a HIL run's default placement (tools/loop_probe.py has "
        "options for others)",
    )  # fmt: skip
    ap.add_argument(
        "--fake-realtime", action="store_true", help="fake inverter with SCHED_FIFO on CPU 0"
    )
    ap.add_argument("--spin", action="store_true", help="fake inverter polls without blocking")
    ap.add_argument(
        "--inverter-args", type=shlex.split, default=None, metavar="ARGS",
        help="more options of the fake inverter, e.g. --inverter-args '--cpu 0 --poll'",
    )  # fmt: skip
    pace = ap.add_mutually_exclusive_group()
    pace.add_argument(
        "--pace", dest="pace", action="store_const", const=True, default=None,
        help="the fake inverter paces (sleeps until shortly before each SYNC, then polls)",
    )  # fmt: skip
    pace.add_argument(
        "--no-pace", dest="pace", action="store_const", const=False,
        help="the fake inverter does not pace (it polls as SCHED_OTHER, as before issue 31)",
    )  # fmt: skip
    ap.add_argument(
        "--load", type=int, default=0, metavar="N",
        help="run N CPU-bound processes of ordinary priority for the whole run (tools/load.py)",
    )  # fmt: skip
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    return ap


def main(argv: list[str] | None = None) -> int:
    """The command (``--help``)."""
    ap = build_parser()
    args = ap.parse_args(argv)
    if args.bus not in (None, *BUSES):
        ap.error(f"--bus is one of {', '.join(BUSES)} here")
    if not args.seconds > 0:
        ap.error("--seconds must be positive")
    if args.probe_only and (args.skip_probe or args.skip_realtime):
        ap.error("--probe-only with --skip-probe or --skip-realtime leaves nothing to run")
    if args.json and args.bus == "all":
        ap.error("--json prints one object: choose --bus local or --bus vcan")
    if args.bus == "vcan" and not vcan_available():
        ap.error("no vcan0 on this machine: use --bus local")
    if args.bus in ("local", "vcan"):
        names = [args.bus]
    else:
        names = ["local"] + (["vcan"] if vcan_available() and not args.json else [])
    if args.load < 0:
        ap.error("--load is 0 or more processes")
    with load.cpu_load(args.load):
        for name in names:
            private = tempfile.mkdtemp(prefix="bench-loop-") if name == "local" else None
            channel = args.channel if args.channel and name == "local" else private
            try:
                out = bench_bus(name, channel, args)
            finally:
                if private is not None:  # the channel's directory, its sockets and ring
                    shutil.rmtree(private, ignore_errors=True)
            if args.json:
                print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
