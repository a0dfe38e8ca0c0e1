"""Benchmark: the HIL loop on the bus (socket transport; vcan0 too where the kernel has it).

Usage::

    python tools/bench_loop.py [--seconds 60] [--bus local] [--skip-realtime]

Prints, each as median, p99 and max:

1. one-way frame latency of the transport: half the round trip of a frame to an echo process
   that answers with three frames (as the drive answers SYNC with three TPDOs);
2. over a real-time run of ``--seconds`` (repeated form-injection cycles with the MPC against
   the fake-inverter process): SYNC period jitter (deviation of the SYNC period from 1 ms),
   SYNC -> last TPDO received, SYNC -> RPDO sent, and the deadline misses per 10^4 cycles;
3. lockstep throughput: cycles per second of one form-injection cycle.

Targets (issue 5, this 2-core machine): SYNC -> RPDO p99 <= 500 us, deadline misses <= 10 per
10^4 cycles, lockstep >= 1500 cycles/s.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import tempfile
import time

import can
import numpy as np

from immhil.bus.busconfig import load_bus, open_bus, vcan_available
from immhil.config import SafetyParams, load_machine, load_scenario
from immhil.experiments.sim import build_controller
from immhil.gateway.bringup import Gateway
from immhil.gateway.hil import FakeInverterProcess, open_gateway_buses
from immhil.gateway.loop import LoopOptions
from immhil.rt import realtime


def _stats(label: str, a: np.ndarray, unit: str = "us") -> None:
    a = np.asarray(a, dtype=float)
    a = a[np.isfinite(a)]
    if a.size == 0:
        print(f"  {label:<34} (no samples)")
        return
    print(
        f"  {label:<34} median {np.median(a):8.1f} {unit}   p99 {np.percentile(a, 99):8.1f} "
        f"{unit}   max {a.max():8.1f} {unit}   (n={a.size})"
    )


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


def _gateway(cfg_name: str, channel: str | None):
    cfg = load_bus(cfg_name)
    s, c = open_gateway_buses(cfg, channel)
    gw = Gateway(s, c, load_machine("default"))
    for _ in range(40):
        try:
            gw.wait_for_nodes(0.5)
            break
        except Exception:  # noqa: BLE001 - the child is still starting
            continue
    return gw, s, c


# timing only: the TPDO supervision would cut cycles short on a starved machine (the fault
# reactions are tested in tests/test_faults.py and soaked by tools/soak.py)
TIMING_ONLY = SafetyParams(max_missing=10**9, max_missing_rate=1.0, max_overruns=10**9)


def realtime_run(
    cfg_name: str, channel: str | None, seconds: float, fake_rt: bool = False, spin: bool = False
) -> dict:
    """Repeated real-time form-injection cycles for ``seconds``; the loop's timing figures."""
    machine = load_machine("default")
    sc = load_scenario("form-injection")
    with FakeInverterProcess(
        cfg_name, "default", "plate", channel=channel, seed=0, realtime=fake_rt, spin=spin
    ):
        gw, s, c = _gateway(cfg_name, channel)
        try:
            ctrl = build_controller("mpc", machine, sc)
            ctrl.warm_up()
            gw.bring_up()
            sync, lat, rpdo, cycles, misses, trips = [], [], [], 0, 0, []
            t_end = time.monotonic() + seconds
            with realtime() as notes:
                for note in notes:
                    print(f"  note: {note}")
                while time.monotonic() < t_end:
                    ctrl = build_controller("mpc", machine, sc)
                    ctrl.warm_up()
                    gw.enable()  # power stage off between shots: no SYNC runs meanwhile
                    res = gw.run(sc, ctrl, LoopOptions(safety=TIMING_ONLY))
                    gw.disable()
                    if res.safety["stop_reason"]:  # e.g. the drive's SYNC watchdog fired
                        trips.append(res.safety["stop_detail"])
                    rec = res.record
                    periods = np.diff(rec["sync_s"]) * 1e6
                    sync.append(periods[1:])  # the first period follows the long first cycle
                    lat.append(rec["rx_latency_us"])
                    rpdo.append(rec["rpdo_us"])
                    cycles += res.stats.cycles
                    misses += res.stats.deadline_misses
            gw.disable()
        finally:
            gw.close()
            s.shutdown()
            c.shutdown()
    return {
        "sync_period_us": np.concatenate(sync),
        "latency_us": np.concatenate(lat),
        "rpdo_us": np.concatenate(rpdo),
        "cycles": cycles,
        "misses": misses,
        "trips": trips,
    }


def lockstep_rate(cfg_name: str, channel: str | None) -> tuple[int, float]:
    """Cycles and wall time of one lockstep form-injection cycle."""
    machine = load_machine("default")
    sc = load_scenario("form-injection")
    with FakeInverterProcess(
        cfg_name, "default", "plate", channel=channel, seed=0, sync_timeout_ms=10000
    ):
        gw, s, c = _gateway(cfg_name, channel)
        try:
            ctrl = build_controller("mpc", machine, sc)
            ctrl.warm_up()
            gw.bring_up()
            t0 = time.perf_counter()
            m = gw.run(sc, ctrl, LoopOptions(lockstep=True, ramp_down_cycles=0)).metrics
            dt = time.perf_counter() - t0
            gw.disable()
        finally:
            gw.close()
            s.shutdown()
            c.shutdown()
    return m["cycles"], dt


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--seconds", type=float, default=60.0, help="length of the real-time run")
    ap.add_argument("--skip-realtime", action="store_true")
    ap.add_argument(
        "--fake-realtime", action="store_true", help="fake inverter with SCHED_FIFO on CPU 0"
    )
    ap.add_argument("--spin", action="store_true", help="fake inverter polls without blocking")
    args = ap.parse_args()
    buses = [("local", None)]
    if vcan_available():
        buses.append(("vcan", None))
    for name, _ in buses:
        channel = tempfile.mkdtemp(prefix="bench-loop-") if name == "local" else None
        print(f"bus '{name}'")
        _stats("one-way frame latency", transport_latency(name, channel))
        if not args.skip_realtime:
            r = realtime_run(name, channel, args.seconds, args.fake_realtime, args.spin)
            _stats("SYNC period jitter |T - 1 ms|", np.abs(r["sync_period_us"] - 1000.0))
            _stats("SYNC -> last TPDO received", r["latency_us"])
            _stats("SYNC -> RPDO sent", r["rpdo_us"])
            print(
                f"  deadline misses: {r['misses']} in {r['cycles']} cycles = "
                f"{r['misses'] / max(r['cycles'], 1) * 1e4:.0f} per 10^4 cycles"
            )
            if r["trips"]:
                print(f"  drive stops during the run: {len(r['trips'])} ({r['trips'][0]})")
        n, dt = lockstep_rate(name, channel)
        print(f"  lockstep: {n} cycles in {dt:.2f} s = {n / dt:.0f} cycles/s")


if __name__ == "__main__":
    main()
