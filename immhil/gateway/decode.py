"""The gateway side of one cycle, in frames: decode the TPDOs, encode (and hash) the setpoint.

:class:`GatewayCodec` is what the gateway does with the frames of cycle ``k`` (docs/design.md
section 2); :class:`~immhil.emulator.sync.DriveEmulation` is the drive side of the same SYNC.
The offline simulation calls both directly, the gateway and the fake inverter from their bus
loops, so the bus adds transport, never behaviour.
"""

from __future__ import annotations

import hashlib

from immhil.bus.cia402 import CONTROLWORD_ENABLE_OPERATION
from immhil.bus.codec import DriveFrames, FrameCodec
from immhil.control.controller import Measurement


def decode_cycle(codec: FrameCodec, k: int, frames: DriveFrames) -> tuple[Measurement, int]:
    """The measurement of cycle ``k`` from its three TPDOs, and the sensor status byte.

    Raises
    ------
    FrameError
        If a payload has the wrong length.
    """
    _, n_p, _ = codec.decode_drive_tpdo1(frames.drive1)
    tau, _, _ = codec.decode_drive_tpdo2(frames.drive2)
    x_s, p_h, status, _ = codec.decode_sensor(frames.sensor)
    return Measurement(k, x_s, p_h, n_p, tau), status


class GatewayCodec:
    """Decode a cycle's frames into a measurement; encode setpoints and hash them."""

    def __init__(self, codec: FrameCodec) -> None:
        self.codec = codec
        self._hash = hashlib.sha256()
        self.setpoints = 0

    def measurement(self, k: int, frames: DriveFrames) -> Measurement:
        """The :class:`~immhil.control.controller.Measurement` of cycle ``k`` from its TPDOs."""
        return decode_cycle(self.codec, k, frames)[0]

    def setpoint(
        self, n_p_d: float, counter: int, controlword: int = CONTROLWORD_ENABLE_OPERATION
    ) -> bytes:
        """The RPDO payload for ``n_p_d`` [rev/s]; it enters ``setpoints_sha256``."""
        data = self.codec.encode_setpoint(n_p_d, controlword, counter)
        self._hash.update(data)
        self.setpoints += 1
        return data

    @property
    def setpoints_sha256(self) -> str:
        """SHA-256 over every setpoint payload encoded so far, in order."""
        return self._hash.hexdigest()
