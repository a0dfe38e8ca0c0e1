"""The drive's SYNC watchdog.

While the power stage is on (OPERATION_ENABLED, QUICK_STOP_ACTIVE) and no SYNC arrived for
``sync_timeout_ms`` since the last one, the connection is lost (:class:`WatchdogAlarm.SYNC_LOST`,
once per gap between two SYNCs): the drive reacts as its abort connection option code 0x6007
says (default: a fault, :meth:`immhil.emulator.servo.ServoDrive.abort_connection`).
The watchdog is armed by the first SYNC after entering OPERATION_ENABLED, not by the enable
itself: a gateway enables the drive during bring-up by SDO and starts the SYNC only when the
cycle starts (controller warm-up and the 0x2200 dosing stroke come in between), and a SYNC that
never ran cannot be lost (CANopenNode, too, monitors the SYNC only once one has been received).
Once armed, stopping the SYNC while enabled is a fault: a gateway pausing between cycles
disables operation first (or keeps the SYNC running). The check runs in the receive loop at
least every ``poll_s`` (the receive timeout), so it does not depend on any frame arriving.

A fault reaction that sees no SYNC for 0.1 s (or the SYNC timeout, if shorter) is finished on
the drive's own clock (:class:`WatchdogAlarm.REACTION_STALLED`,
:meth:`immhil.emulator.servo.StopRamp.finish_without_sync`).
"""

from __future__ import annotations

import enum
import math

from immhil.bus.cia402 import DriveState

__all__ = ["SyncWatchdog", "WatchdogAlarm"]


class WatchdogAlarm(enum.Enum):
    """What the watchdog found."""

    SYNC_LOST = "sync_lost"
    """The power stage is on and the SYNC stopped: the abort connection reaction (default a
    fault, EMCY 0x8700)."""
    REACTION_STALLED = "reaction_stalled"
    """A fault reaction is waiting for SYNCs that do not come: finish it without them."""


class SyncWatchdog:
    """When the last SYNC came, when the watch was armed, and whether that is too long ago.

    Parameters
    ----------
    timeout_s
        SYNC timeout while the power stage is on [s]; None disables the watchdog.
    """

    def __init__(self, timeout_s: float | None) -> None:
        self.timeout = timeout_s
        # a fault reaction without SYNCs for this long finishes on the drive's own clock
        self._reaction_wait = min(0.1, timeout_s or 0.1)
        self.last_sync = -math.inf
        """Time of the last good SYNC [s]."""
        self.counter = 0
        """Counter of the last good SYNC (0x2010)."""
        self.armed_at = -math.inf
        """Time of the last enable or fault [s]; only a SYNC after it arms the watch."""
        self._lost = -math.inf  # last_sync when SYNC_LOST was reported for its gap

    def arm(self, now: float) -> None:
        """Operation enabled or fault at ``now``: watch from the next SYNC on."""
        self.armed_at = now

    def ms_since_sync(self, now: float) -> float:
        """Milliseconds since the last SYNC (inf before the first one)."""
        return (now - self.last_sync) * 1e3 if math.isfinite(self.last_sync) else math.inf

    def alarm(self, now: float, state: DriveState) -> WatchdogAlarm | None:
        """The alarm at ``now`` in CiA 402 state ``state``, if any."""
        timeout = self.timeout
        if timeout is not None and (
            state is DriveState.OPERATION_ENABLED or state is DriveState.QUICK_STOP_ACTIVE
        ):
            # armed by the first SYNC after operation was enabled
            last = self.last_sync
            if last > self.armed_at and now - last > timeout and last != self._lost:
                self._lost = last
                return WatchdogAlarm.SYNC_LOST
        elif (
            state is DriveState.FAULT_REACTION_ACTIVE
            and now - max(self.last_sync, self.armed_at) > self._reaction_wait
        ):
            return WatchdogAlarm.REACTION_STALLED
        return None
