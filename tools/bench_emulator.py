"""Benchmark: the fake inverter's work per SYNC, in process (no scheduling).

Usage::

    python tools/bench_emulator.py [--cycles 2500] [--repeats 3] [--bus recording|unix]
        [--feed handle|raw|serve] [--record] [--json]

Feeds :class:`immhil.emulator.inverter.FakeInverter` a SYNC and an RPDO per cycle, through
injection cycles of the default machine and the plate mold, and prints median, p99 and max
of: SYNC -> third TPDO sent, the whole handling of the SYNC, and of the RPDO. With
``--bus recording`` (the default) the bus only records send times: the emulator's own share of
the 1 kHz loop (docs/design.md section 2). With ``--bus unix`` the inverter is on a real
``immhil_unix`` bus and its TPDOs take the transport's direct path
(:meth:`~immhil.bus.unixcan.UnixCanBus.send_raw`) to a listener in a temporary directory
(drained between the cycles with python-can's ``recv``, so the first TPDO of a SYNC wakes it;
not timed), so the transport's send path is in the figures. ``--record`` writes the record CSV
(``--record`` of the fake inverter) into a temporary directory.

How the frames come in (``--feed``):

- ``handle`` (default): a :class:`can.Message` per frame into
  :meth:`~immhil.emulator.inverter.FakeInverter.handle`;
- ``raw``: ``(can_id, data, timestamp)`` into ``handle_raw``, the dispatch of the receive loop;
- ``serve`` (needs ``--bus unix``): the listener's bus sends the SYNC and the RPDO, and
  :meth:`~immhil.emulator.inverter.FakeInverter.serve` receives and handles them as in the
  fake inverter process; the figures are serve's loop iterations (receive, handle, check),
  the first from before the SYNC's receive. The frames are queued before serve runs: the
  wake-up of a blocked receiver is not in them (``tools/bench_loop.py`` has the scheduling).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

if not __package__:  # run as ``python tools/X.py``: import the tools as ``python -m`` does
    sys.path[0] = str(Path(__file__).resolve().parents[1])

import can
import numpy as np

from immhil.config import load_machine, load_mold
from immhil.emulator.inverter import FakeInverter
from tools.stats import Summary, summarize

SYNC_ID, RPDO_ID = 0x080, 0x201


class _RecordingBus(can.BusABC):
    """A bus that keeps the time of every send and receives nothing."""

    def __init__(self) -> None:
        super().__init__(channel="bench")
        self.sends: list[float] = []
        self.bus = self

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sends.append(time.perf_counter())

    def drain(self) -> None:
        """Nothing to drain."""

    def _recv_internal(self, timeout: float | None) -> tuple[None, bool]:
        return None, False


class _UnixBus:
    """A real ``immhil_unix`` bus for the inverter, whose direct sends are timed, and a
    listener on the same channel that takes them (and sends the frames of ``--feed serve``)."""

    def __init__(self, directory: Path) -> None:
        from immhil.bus.unixcan import UnixCanBus

        self.bus = UnixCanBus(channel=str(directory / "bus"))
        self.peer = UnixCanBus(channel=str(directory / "bus"))
        self.sends: list[float] = []
        send_raw, sends, clock = self.bus.send_raw, self.sends, time.perf_counter

        def timed(arbitration_id: int, data: bytes | bytearray) -> None:
            send_raw(arbitration_id, data)
            sends.append(clock())

        # on the instance before the inverter takes it: still the direct path (direct_path
        # looks at send and recv only)
        self.bus.send_raw = timed  # type: ignore[method-assign]

    def drain(self) -> None:
        """Take what the listener got (so that the next SYNC's first send wakes it again)."""
        while self.peer.recv(0.0) is not None:
            pass

    def shutdown(self) -> None:
        self.bus.shutdown()
        self.peer.shutdown()


class _Iterations:
    """The ``stop`` of :meth:`FakeInverter.serve`: notes the time of every loop iteration and
    stops once the inverter's bus has received ``n`` more frames (or after 2 s: lost)."""

    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus
        self.marks: list[tuple[float, int]] = []
        self.target = 0
        self.deadline = 0.0

    def arm(self, n: int) -> None:
        self.marks.clear()
        self.target = self.bus.rx_frames + n
        self.deadline = time.perf_counter() + 2.0

    def is_set(self) -> bool:
        t = time.perf_counter()
        got = self.bus.rx_frames
        self.marks.append((t, got))
        if got >= self.target:
            return True
        if t > self.deadline:
            raise RuntimeError("serve did not receive the frames within 2 s")
        return False

    def took(self, frame: int) -> float:
        """How long the iteration that received the ``frame``-th frame (1, 2) took [s]."""
        want = self.target - 2 + frame
        for i in range(1, len(self.marks)):
            if self.marks[i][1] >= want:
                return self.marks[i][0] - self.marks[i - 1][0]
        return float("nan")


def measure(
    cycles: int,
    repeats: int,
    bus_kind: str = "recording",
    record: bool = False,
    feed: str = "handle",
) -> np.ndarray:
    """``(n, 3)`` microseconds: SYNC -> third TPDO sent, handle(SYNC), handle(RPDO)."""
    if feed == "serve" and bus_kind != "unix":
        raise ValueError("feed 'serve' needs the unix bus")
    with tempfile.TemporaryDirectory(prefix="bench-emulator-") as tmp:
        bus = _UnixBus(Path(tmp)) if bus_kind == "unix" else _RecordingBus()
        try:
            plant = Path(tmp) / "plant.csv" if record else None
            return _measure(bus, cycles, repeats, plant, feed)
        finally:
            bus.shutdown()


def _feeder(inv: FakeInverter, feed: str, now: list[float]) -> Callable[[int, bytes], None]:
    """Hand one frame to the inverter the way ``feed`` says (serve: as handle_raw does)."""
    if feed == "handle":

        def frame(cob: int, data: bytes) -> None:
            msg = can.Message(arbitration_id=cob, is_extended_id=False, data=data)
            inv.handle(msg, now[0])

        return frame
    handle_raw = inv.handle_raw

    def raw(cob: int, data: bytes) -> None:
        handle_raw(cob, data, time.time(), now[0])

    return raw


def _measure(bus, cycles: int, repeats: int, record: Path | None, feed: str) -> np.ndarray:
    now = [1000.0]
    inv = FakeInverter(
        bus.bus, load_machine("default"), load_mold("plate"), sync_timeout_ms=1e6,
        clock=lambda: now[0], seed=5, record_path=record,
    )  # fmt: skip
    setup = _feeder(inv, "handle", now)
    frame = None if feed == "serve" else _feeder(inv, feed, now)
    serving = _Iterations(bus.bus) if feed == "serve" else None

    def sdo_write(node: int, index: int, sub: int, value: int, n: int = 4) -> None:
        raw = (value & ((1 << (8 * n)) - 1)).to_bytes(n, "little") + bytes(4 - n)
        setup(0x600 + node, bytes([0x23 | ((4 - n) << 2), index & 0xFF, index >> 8, sub]) + raw)

    inv.boot()
    setup(0x000, bytes([0x01, 0]))  # NMT start all
    for node in (1, 2):  # no heartbeats: check() (in serve's iterations) sends nothing
        sdo_write(node, 0x1017, 0, 0, 2)
        sdo_write(node, 0x1006, 0, 0, 4)  # the SYNC counter, as the gateway's bring-up:
        sdo_write(node, 0x1019, 0, 240, 1)  # 0x1019 (default 0) only while 0x1006 is 0
    for word in (0x06, 0x07, 0x0F):  # CiA 402 to OPERATION ENABLED
        sdo_write(1, 0x6040, 0, word, 2)
    codec = inv.codec
    out = []
    for _ in range(repeats):
        sdo_write(1, 0x2200, 0, 120000, 4)  # a new injection cycle
        for i in range(cycles):
            k = i % 240 + 1
            now[0] += 0.001
            sync = bytes([k])
            rpdo = codec.encode_setpoint(-10.0, 0x0F, k)
            bus.drain()
            bus.sends.clear()
            if serving is not None:
                bus.peer.send_raw(SYNC_ID, sync)
                bus.peer.send_raw(RPDO_ID, rpdo)
                serving.arm(2)
                inv.serve(serving)
                t0 = serving.marks[0][0]
                got = (serving.took(1), serving.took(2))
            else:
                t0 = time.perf_counter()
                frame(SYNC_ID, sync)
                t1 = time.perf_counter()
                inv.check(now[0])
                t2 = time.perf_counter()
                frame(RPDO_ID, rpdo)
                t3 = time.perf_counter()
                got = (t1 - t0, t3 - t2)
            third = bus.sends[2] - t0 if len(bus.sends) >= 3 else float("nan")
            out.append((third, *got))
    inv.close()
    return np.array(out[cycles // 5 :]) * 1e6  # past the warm-up


WHAT = ("SYNC -> third TPDO sent", "handle(SYNC) total", "handle(RPDO)")
WHAT_SERVE = ("SYNC -> third TPDO sent", "serve(SYNC) iteration", "serve(RPDO) iteration")
KEYS = ("sync_to_third_tpdo_us", "handle_sync_us", "handle_rpdo_us")


def figures(a: np.ndarray) -> dict[str, Summary]:
    """The summary [us] of each column of :func:`measure` (its finite samples)."""
    return {key: summarize(a[:, i]) for i, key in enumerate(KEYS)}


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        epilog="Example: python tools/bench_emulator.py --bus unix --feed serve --cycles 2000",
    )
    ap.add_argument("--cycles", type=int, default=2500, help="SYNCs per injection cycle")
    ap.add_argument("--repeats", type=int, default=3, help="injection cycles")
    ap.add_argument(
        "--bus", choices=("recording", "unix"), default="recording",
        help="recording: sends only timed (the emulator alone); unix: a real immhil_unix bus",
    )  # fmt: skip
    ap.add_argument(
        "--feed", choices=("handle", "raw", "serve"), default="handle",
        help="handle: can.Message into handle(); raw: tuples into handle_raw(); serve: sent "
        "on the unix bus and received by serve() (needs --bus unix)",
    )  # fmt: skip
    ap.add_argument("--record", action="store_true", help="write the record CSV (to a tmp dir)")
    ap.add_argument("--json", action="store_true", help="the figures as one JSON object")
    args = ap.parse_args()
    if args.cycles < 10 or args.repeats < 1:
        ap.error("--cycles must be at least 10 and --repeats at least 1")
    if args.feed == "serve" and args.bus != "unix":
        ap.error("--feed serve receives on a real bus: add --bus unix")
    logging.basicConfig(level=logging.CRITICAL)
    with contextlib.redirect_stdout(None) if args.json else contextlib.nullcontext():
        res = figures(measure(args.cycles, args.repeats, args.bus, args.record, args.feed))
    if args.json:
        figs = {k: s.as_dict(("median", "p99", "max", "n")) for k, s in res.items()}
        print(json.dumps({"bus": args.bus, "feed": args.feed, "record": args.record, **figs}))
        return
    extra = ", record CSV" if args.record else ""
    print(
        f"fake inverter, in process, {args.bus} bus, {args.feed} feed{extra} "
        "(microseconds per SYNC)"
    )
    for what, key in zip(WHAT_SERVE if args.feed == "serve" else WHAT, KEYS, strict=True):
        print(f"  {what:<26} {res[key].line(digits=1)}")


if __name__ == "__main__":
    main()
