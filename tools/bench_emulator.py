"""Benchmark: the fake inverter's work per SYNC, in process (no bus, no scheduling).

Usage::

    python tools/bench_emulator.py [--cycles 2500] [--repeats 3]

Feeds :class:`immhil.emulator.inverter.FakeInverter` a SYNC and an RPDO per cycle on a bus
that only records send times, through injection cycles of the default machine and the plate
mold, and prints median, p99 and max of: SYNC -> third TPDO sent, and the whole handling of the
SYNC. This is the emulator's share of the 1 kHz loop (docs/design.md section 2); the bus and
the operating system come on top (``tools/bench_loop.py``).
"""

from __future__ import annotations

import argparse
import logging
import time

import can
import numpy as np

from immhil.config import load_machine, load_mold
from immhil.emulator.inverter import FakeInverter


class _RecordingBus(can.BusABC):
    """A bus that keeps the time of every send and receives nothing."""

    def __init__(self) -> None:
        super().__init__(channel="bench")
        self.sends: list[float] = []

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sends.append(time.perf_counter())

    def _recv_internal(self, timeout: float | None) -> tuple[None, bool]:
        return None, False


def measure(cycles: int, repeats: int) -> np.ndarray:
    """``(n, 2)`` microseconds: SYNC -> third TPDO sent, handle(SYNC) total."""
    bus = _RecordingBus()
    now = [1000.0]
    inv = FakeInverter(
        bus, load_machine("default"), load_mold("plate"), sync_timeout_ms=1e6,
        clock=lambda: now[0], seed=5,
    )  # fmt: skip

    def frame(cob: int, data: bytes) -> None:
        inv.handle(can.Message(arbitration_id=cob, is_extended_id=False, data=data), now[0])

    def sdo_write(node: int, index: int, sub: int, value: int, n: int = 4) -> None:
        raw = (value & ((1 << (8 * n)) - 1)).to_bytes(n, "little") + bytes(4 - n)
        frame(0x600 + node, bytes([0x23 | ((4 - n) << 2), index & 0xFF, index >> 8, sub]) + raw)

    inv.boot()
    frame(0x000, bytes([0x01, 0]))  # NMT start all
    for word in (0x06, 0x07, 0x0F):  # CiA 402 to OPERATION ENABLED
        sdo_write(1, 0x6040, 0, word, 2)
    codec = inv.codec
    out = []
    for _ in range(repeats):
        sdo_write(1, 0x2200, 0, 120000, 4)  # a new injection cycle
        for i in range(cycles):
            k = i % 240 + 1
            now[0] += 0.001
            sync = can.Message(arbitration_id=0x080, is_extended_id=False, data=bytes([k]))
            rpdo = can.Message(
                arbitration_id=0x201, is_extended_id=False,
                data=codec.encode_setpoint(-10.0, 0x0F, k),
            )  # fmt: skip
            bus.sends.clear()
            t0 = time.perf_counter()
            inv.handle(sync, now[0])
            t1 = time.perf_counter()
            inv.check(now[0])
            inv.handle(rpdo, now[0])
            third = bus.sends[2] - t0 if len(bus.sends) >= 3 else float("nan")
            out.append((third, t1 - t0))
    inv.close()
    return np.array(out[cycles // 5 :]) * 1e6  # past the warm-up


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cycles", type=int, default=2500, help="SYNCs per injection cycle")
    ap.add_argument("--repeats", type=int, default=3, help="injection cycles")
    args = ap.parse_args()
    logging.basicConfig(level=logging.CRITICAL)
    a = measure(args.cycles, args.repeats)
    print("fake inverter, in process (microseconds per SYNC)")
    for i, what in enumerate(("SYNC -> third TPDO sent", "handle(SYNC) total")):
        x = a[:, i]
        x = x[np.isfinite(x)]
        print(
            f"  {what:<26} median {np.median(x):7.1f} us   p99 {np.percentile(x, 99):7.1f} us"
            f"   max {x.max():8.1f} us   (n={x.size})"
        )


if __name__ == "__main__":
    main()
