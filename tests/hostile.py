"""A hostile third node for the one-master tests (tests/hil/test_one_master.py), as a process.

``python tests/hostile.py MODE CHANNEL [AFTER]`` opens its own python-can bus on the socket
transport's ``CHANNEL`` and, once it has seen ``AFTER`` SYNCs of the gateway (0: at once),

* ``sync``: produces SYNC (0x080, with a counter) at 1 kHz, as a second master would;
* ``rpdo``: answers every SYNC with an RPDO on the drive's id (0x201): a forged setpoint;

It prints ``ready`` when its bus is open and runs until SIGTERM.
"""

from __future__ import annotations

import signal
import sys
import time

import can

from immhil.bus.codec import FrameCodec


def main(mode: str, channel: str, after: int) -> None:
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    codec = FrameCodec.from_devices()
    bus = can.Bus(interface="immhil_unix", channel=channel)
    print("ready", flush=True)
    syncs, counter = 0, 0
    next_t = time.monotonic()
    try:
        while not stop:
            # acting: poll, so that a forged frame lands inside the gateway's cycle (a blocked
            # receiver wakes 0.2-0.4 ms late on a virtual machine, after a lockstep cycle)
            acting = syncs >= after
            msg = bus.recv(0.0 if acting and mode != "sync" else 0.0005 if acting else 0.05)
            sync = msg is not None and msg.arbitration_id == 0x080
            if sync:
                syncs += 1
            if syncs < after:
                continue
            if mode == "sync" and time.monotonic() >= next_t:
                counter = counter % 240 + 1
                bus.send(can.Message(arbitration_id=0x080, data=[counter], is_extended_id=False))
                next_t += 1e-3
            elif mode == "rpdo" and sync:
                data = codec.encode_setpoint(-30.0, 0x0F, msg.data[0] if msg.data else 0)
                bus.send(can.Message(arbitration_id=0x201, data=data, is_extended_id=False))
    finally:
        bus.shutdown()


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], int(sys.argv[3]) if len(sys.argv) > 3 else 0)
