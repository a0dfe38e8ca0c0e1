"""Benchmark: the fake inverter's work per SYNC, in process (no bus, no scheduling).

Usage::

    python tools/bench_emulator.py [--cycles 2500] [--repeats 3] [--bus recording|unix]
        [--record] [--json]

Feeds :class:`immhil.emulator.inverter.FakeInverter` a SYNC and an RPDO per cycle, through
injection cycles of the default machine and the plate mold, and prints median, p99 and max
of: SYNC -> third TPDO sent, the whole handling of the SYNC, and of the RPDO. With
``--bus recording`` (the default) the bus only records send times: the emulator's own share of
the 1 kHz loop (docs/design.md section 2). With ``--bus unix`` the TPDOs go out on a real
``immhil_unix`` bus to a listener in a temporary directory (drained between the cycles, not
timed), so the transport's send path is in the figures. ``--record`` writes the record CSV
(``--record`` of the fake inverter) into a temporary directory. The operating system's
scheduling comes on top (``tools/bench_loop.py``).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import tempfile
import time
from pathlib import Path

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

    def drain(self) -> None:
        """Nothing to drain."""


class _UnixBus:
    """A real ``immhil_unix`` bus whose sends are timed, and a listener that takes them."""

    def __init__(self, directory: Path) -> None:
        from immhil.bus.unixcan import UnixCanBus

        self.bus = UnixCanBus(channel=str(directory / "bus"))
        self.peer = UnixCanBus(channel=str(directory / "bus"))
        self.sends: list[float] = []
        self.channel_info = self.bus.channel_info

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.bus.send(msg, timeout)
        self.sends.append(time.perf_counter())

    def recv(self, timeout: float | None = None) -> None:
        return None

    def drain(self) -> None:
        """Take what the listener got (so that the next SYNC's first send wakes it again)."""
        while self.peer.recv(0.0) is not None:
            pass

    def shutdown(self) -> None:
        self.bus.shutdown()
        self.peer.shutdown()

    def _recv_internal(self, timeout: float | None) -> tuple[None, bool]:
        return None, False


def measure(
    cycles: int, repeats: int, bus_kind: str = "recording", record: bool = False
) -> np.ndarray:
    """``(n, 3)`` microseconds: SYNC -> third TPDO sent, handle(SYNC), handle(RPDO)."""
    with tempfile.TemporaryDirectory(prefix="bench-emulator-") as tmp:
        bus = _UnixBus(Path(tmp)) if bus_kind == "unix" else _RecordingBus()
        try:
            return _measure(bus, cycles, repeats, Path(tmp) / "plant.csv" if record else None)
        finally:
            bus.shutdown()


def _measure(bus, cycles: int, repeats: int, record: Path | None) -> np.ndarray:
    now = [1000.0]
    inv = FakeInverter(
        bus, load_machine("default"), load_mold("plate"), sync_timeout_ms=1e6,
        clock=lambda: now[0], seed=5, record_path=record,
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
            bus.drain()
            bus.sends.clear()
            t0 = time.perf_counter()
            inv.handle(sync, now[0])
            t1 = time.perf_counter()
            inv.check(now[0])
            t2 = time.perf_counter()
            inv.handle(rpdo, now[0])
            t3 = time.perf_counter()
            third = bus.sends[2] - t0 if len(bus.sends) >= 3 else float("nan")
            out.append((third, t1 - t0, t3 - t2))
    inv.close()
    return np.array(out[cycles // 5 :]) * 1e6  # past the warm-up


WHAT = ("SYNC -> third TPDO sent", "handle(SYNC) total", "handle(RPDO)")
KEYS = ("sync_to_third_tpdo_us", "handle_sync_us", "handle_rpdo_us")


def figures(a: np.ndarray) -> dict[str, dict[str, float]]:
    """Median, p99 and max [us] of each column of :func:`measure`."""
    out = {}
    for i, key in enumerate(KEYS):
        x = a[:, i]
        x = x[np.isfinite(x)]
        out[key] = {
            "median": float(np.median(x)), "p99": float(np.percentile(x, 99)),
            "max": float(x.max()), "n": int(x.size),
        }  # fmt: skip
    return out


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        epilog="Example: python tools/bench_emulator.py --bus unix --cycles 2000 --json",
    )
    ap.add_argument("--cycles", type=int, default=2500, help="SYNCs per injection cycle")
    ap.add_argument("--repeats", type=int, default=3, help="injection cycles")
    ap.add_argument(
        "--bus", choices=("recording", "unix"), default="recording",
        help="recording: sends only timed (the emulator alone); unix: a real immhil_unix bus",
    )  # fmt: skip
    ap.add_argument("--record", action="store_true", help="write the record CSV (to a tmp dir)")
    ap.add_argument("--json", action="store_true", help="the figures as one JSON object")
    args = ap.parse_args()
    if args.cycles < 10 or args.repeats < 1:
        ap.error("--cycles must be at least 10 and --repeats at least 1")
    logging.basicConfig(level=logging.CRITICAL)
    with contextlib.redirect_stdout(None) if args.json else contextlib.nullcontext():
        res = figures(measure(args.cycles, args.repeats, args.bus, args.record))
    if args.json:
        print(json.dumps({"bus": args.bus, "record": args.record, **res}))
        return
    extra = ", record CSV" if args.record else ""
    print(f"fake inverter, in process, {args.bus} bus{extra} (microseconds per SYNC)")
    for what, key in zip(WHAT, KEYS, strict=True):
        f = res[key]
        print(
            f"  {what:<26} median {f['median']:7.1f} us   p99 {f['p99']:7.1f} us"
            f"   max {f['max']:8.1f} us   (n={f['n']})"
        )


if __name__ == "__main__":
    main()
