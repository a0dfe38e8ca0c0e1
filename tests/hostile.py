"""A hostile third node for the one-master tests (tests/hil/test_one_master.py), as a process.

``python tests/hostile.py MODE CHANNEL [AFTER [WAIT]]`` opens its own python-can bus on the
socket transport's ``CHANNEL`` and, once it has seen ``AFTER`` SYNCs of the gateway (0: at
once; WAIT ``poll``, the default, polls the bus so that it acts within a lockstep cycle,
``block`` waits in ``recv`` and leaves the CPU to the real-time loop and drive),

* ``sync``: produces SYNC (0x080, with a counter) at 1 kHz, as a second master would;
* ``rpdo``: answers every SYNC with an RPDO on the drive's id (0x201): a forged setpoint;
* ``tpdo``: answers every SYNC with a forged sensor TPDO (0x182) echoing that SYNC's counter,
  the last genuine sensor frame it saw with 8 bar more (a plausible value), racing the drive;
* ``ahead``: the same forged frame, but echoing the *next* SYNC's counter, sent at once: a
  frame that is on the bus before the SYNC it claims to answer (an old frame with the right
  counter).

It prints ``ready`` when its bus is open and runs until SIGTERM.
"""

from __future__ import annotations

import signal
import sys
import time

import can

from immhil.bus.codec import FrameCodec


def main(mode: str, channel: str, after: int, wait: str = "poll") -> None:
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    codec = FrameCodec.from_devices()
    sensor_id = codec.sensor_tpdo_id
    bus = can.Bus(interface="immhil_unix", channel=channel)
    print("ready", flush=True)
    syncs, counter = 0, 0
    x_s, p_h = 0.0, 0.0
    next_t = time.monotonic()
    try:
        while not stop:
            # acting: poll, so that a forged frame lands inside the gateway's cycle (a blocked
            # receiver wakes 0.2-0.4 ms late on a virtual machine, after a lockstep cycle)
            acting = syncs >= after
            if not acting or wait == "block":
                timeout = 0.0002 if acting and mode == "sync" else 0.05
            else:
                timeout = 0.0005 if mode == "sync" else 0.0
            msg = bus.recv(timeout)
            if msg is not None and msg.arbitration_id == sensor_id and msg.dlc == 8:
                x_s, p_h, _, _ = codec.decode_sensor(bytes(msg.data))
            sync = msg is not None and msg.arbitration_id == 0x080
            if sync:
                syncs += 1
            if syncs < after:
                continue
            echo = msg.data[0] if sync and msg.data else 0
            if mode == "sync" and time.monotonic() >= next_t:
                counter = counter % 240 + 1
                bus.send(can.Message(arbitration_id=0x080, data=[counter], is_extended_id=False))
                next_t += 1e-3
            elif mode == "rpdo" and sync:
                data = codec.encode_setpoint(-30.0, 0x0F, echo)
                bus.send(can.Message(arbitration_id=0x201, data=data, is_extended_id=False))
            elif mode in ("tpdo", "ahead") and sync and p_h > 0.0:
                if mode == "ahead":
                    echo = codec.next_sync_counter(echo)
                data = codec.encode_sensor(x_s, p_h + 8e5, 0, echo)
                bus.send(can.Message(arbitration_id=sensor_id, data=data, is_extended_id=False))
    finally:
        bus.shutdown()


if __name__ == "__main__":
    argv = sys.argv[1:]
    main(argv[0], argv[1], int(argv[2]) if len(argv) > 2 else 0, *argv[3:4])
