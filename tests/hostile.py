"""A hostile third node for the one-master tests (tests/test_one_master.py), as a process.

``python tests/hostile.py MODE CHANNEL [AFTER]`` opens its own python-can bus on the socket
transport's ``CHANNEL`` and, once it has seen ``AFTER`` SYNCs of the gateway (0: at once),

* ``sync``: produces SYNC (0x080, with a counter) at 1 kHz, as a second master would;
* ``rpdo``: answers every SYNC with an RPDO on the drive's id (0x201): a forged setpoint;
* ``tpdo``: answers every SYNC with a sensor TPDO (0x182) that echoes the SYNC's counter (it
  looks fresh) but says 5 bar less than the last genuine one.

It prints ``ready`` when its bus is open and runs until SIGTERM.
"""

from __future__ import annotations

import signal
import sys
import time

import can

from immhil.bus.codec import FrameCodec
from immhil.units import BAR


def main(mode: str, channel: str, after: int) -> None:
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    codec = FrameCodec.from_devices()
    bus = can.Bus(interface="immhil_unix", channel=channel)
    print("ready", flush=True)
    syncs, last_sensor, counter = 0, None, 0
    next_t = time.monotonic()
    try:
        while not stop:
            msg = bus.recv(0.0005 if mode == "sync" and syncs >= after else 0.05)
            if msg is not None and msg.arbitration_id == 0x182 and len(msg.data) == 8:
                last_sensor = bytes(msg.data)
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
            elif mode == "tpdo" and sync and last_sensor is not None and msg.data:
                x_s, p_h, status, _ = codec.decode_sensor(last_sensor)
                data = codec.encode_sensor(x_s, max(p_h - 5 * BAR, 0.0), status, msg.data[0])
                bus.send(can.Message(arbitration_id=0x182, data=data, is_extended_id=False))
    finally:
        bus.shutdown()


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], int(sys.argv[3]) if len(sys.argv) > 3 else 0)
