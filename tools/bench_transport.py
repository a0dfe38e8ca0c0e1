"""Benchmark: the costs of the ``immhil_unix`` transport that decided its design.

Usage::

    python tools/bench_transport.py [--frames 20000]

Prints, each as median, p99 and max (microseconds, in one process, no wake-ups waited for):

1. ``send`` per frame with 1, 2 and 4 receivers on the channel (bus lock, one slot write per
   receiver, the wake-up of a receiver that has read everything);
2. ``recv(0)`` per frame of a frame that is already buffered;
3. the alternative of one ring shared by all receivers: what a receiver with filters (the
   gateway's SDO bus) pays to skip a cyclic frame it does not want, per frame, and per second
   at 5 frames per millisecond. With a ring per receiver, senders never write such frames into
   its ring (the filters are published), so it pays nothing.

The one-way latency between two processes is in ``tools/bench_loop.py``. docs/design.md
section 3.1 gives what these figures decided.
"""

from __future__ import annotations

import argparse
import struct
import sys
import tempfile
import time
from pathlib import Path

if not __package__:  # run as ``python tools/X.py``: import the tools as ``python -m`` does
    sys.path[0] = str(Path(__file__).resolve().parents[1])

import can
import numpy as np

from immhil.bus.unixcan import SLOT_FORMAT, UnixCanBus
from tools.stats import Summary, summarize


def _stats(label: str, a_us: np.ndarray) -> Summary:
    s = summarize(a_us)
    print(f"  {label:<44} {s.line()}")
    return s


def send_cost(n_receivers: int, frames: int) -> np.ndarray:
    chan = tempfile.mkdtemp(prefix="bt")
    tx = UnixCanBus(chan)
    rx = [UnixCanBus(chan, rx_buffer_frames=1 << 16) for _ in range(n_receivers)]
    msg = can.Message(arbitration_id=0x181, data=bytes(7), is_extended_id=False)
    out = np.empty(frames)
    try:
        time.sleep(0.1)  # past the directory's racy window: the peer list is settled
        tx.send(msg)  # maps the rings
        for b in rx:
            while b.recv(0) is not None:
                pass
        for k in range(frames):
            t0 = time.perf_counter()
            tx.send(msg)
            out[k] = time.perf_counter() - t0
            if k % 1000 == 999:  # keep the buffers from filling: read what is there
                for b in rx:
                    while b.recv(0) is not None:
                        pass
    finally:
        for b in (tx, *rx):
            b.shutdown()
    return out * 1e6


def recv_cost(frames: int) -> np.ndarray:
    chan = tempfile.mkdtemp(prefix="bt")
    tx, rx = UnixCanBus(chan), UnixCanBus(chan, rx_buffer_frames=1 << 16)
    msg = can.Message(arbitration_id=0x181, data=bytes(7), is_extended_id=False)
    out = np.empty(frames)
    try:
        time.sleep(0.1)  # past the directory's racy window: the peer list is settled
        for k in range(0, frames, 1000):
            n = min(1000, frames - k)
            for _ in range(n):
                tx.send(msg)
            for i in range(n):
                t0 = time.perf_counter()
                rx.recv(0)
                out[k + i] = time.perf_counter() - t0
    finally:
        tx.shutdown()
        rx.shutdown()
    return out * 1e6


def shared_ring_skip_cost(frames: int) -> np.ndarray:
    """Per frame: read a slot's id from a shared ring and reject it by a filter (the least a
    filtered receiver must do per foreign frame if all receivers shared one ring)."""
    slot = SLOT_FORMAT.size
    mm = bytearray(64 + frames * slot)
    for k in range(frames):
        SLOT_FORMAT.pack_into(mm, 64 + k * slot, 0, 0.0, 1, 1, 1, 0, 7, 0, 0x181, bytes(64))
    aid_at = struct.Struct("<I")
    filters = ((0x581, 0x7FF), (0x582, 0x7FF), (0x701, 0x7FF), (0x702, 0x7FF))
    out = np.empty(frames)
    off_id = 64 + 28  # the arbitration id inside a slot
    for k in range(frames):
        t0 = time.perf_counter()
        aid = aid_at.unpack_from(mm, off_id + k * slot)[0]
        any((aid ^ fid) & mask == 0 for fid, mask in filters)
        out[k] = time.perf_counter() - t0
    return out * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=20000, help="frames per measurement")
    args = ap.parse_args()
    print("immhil_unix transport (one process; microseconds per frame)")
    for n in (1, 2, 4):
        _stats(f"send, {n} receiver(s)", send_cost(n, args.frames))
    _stats("recv(0) of a buffered frame", recv_cost(args.frames))
    skip = _stats("shared ring: skip a foreign frame", shared_ring_skip_cost(args.frames))
    print(
        f"  shared ring at 5 frames/ms: {skip.median * 5000 / 1000:.2f} ms of CPU (GIL) per "
        "second for each filtered receiver; a ring per receiver: 0"
    )


if __name__ == "__main__":
    main()
