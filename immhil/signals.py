"""Stop requests from SIGINT and SIGTERM that a signal handler can make without any lock.

A signal handler runs in the main thread between two bytecodes, wherever that thread is: inside
``threading.Event.set()`` too, whose lock the handler would then wait for forever if it set an
event itself (three SIGTERMs in a row hung the fake inverter that way, issue 15).
:class:`StopRequest` is set with plain attribute stores and read without a lock, so any number
of signals in any order only records the request; the work (ramp-down, closing the logs)
happens in the code that polls it. A second signal does not escalate: the stop that the first
one started is already as short as a controlled stop can be (the ramp-down takes 20 cycles).

The exit status of an interrupted command is ``128 + signal number`` (130 for SIGINT, 143 for
SIGTERM), as a shell reports a process killed by that signal; of the first signal, in the order
the signals arrived. CPython runs the Python handlers of signals that are pending together in
the order of their numbers, not of their arrival (SIGINT before SIGTERM): signals that come
while the main thread is in a long C call (a numba kernel, or a thread the host descheduled)
are all pending when it returns; CI saw a run end with the wrong status that way (docs/design.md
section 5).
The arrival order is what CPython's C handler writes, at each delivery, to the wakeup file
descriptor (:func:`signal.set_wakeup_fd`); :func:`stop_on_signals` installs one and reads the
first signal from it.
"""

from __future__ import annotations

import contextlib
import os
import signal
import time
from collections.abc import Iterator
from types import FrameType

__all__ = ["StopRequest", "stop_on_signals"]


class StopRequest:
    """A stop request: :meth:`is_set` polls it, a signal handler sets it.

    Attributes
    ----------
    signum : int or None
        The first signal that asked for the stop (None: set by code, or not set).
    count : int
        How many times it was set (signals included).
    """

    __slots__ = ("count", "signum")

    def __init__(self) -> None:
        self.count = 0
        self.signum: int | None = None

    def set(self, signum: int | None = None) -> None:
        """Request the stop (plain stores only: safe inside a signal handler)."""
        if self.signum is None and signum is not None:
            self.signum = signum
        self.count += 1

    def is_set(self) -> bool:
        """Whether a stop was requested."""
        return self.count > 0

    def wait(self, timeout: float | None = None) -> bool:
        """Poll until the stop is requested or ``timeout`` passes; returns :meth:`is_set`."""
        end = None if timeout is None else time.monotonic() + timeout
        while not self.is_set():
            if end is not None and time.monotonic() >= end:
                break
            time.sleep(0.01)
        return self.is_set()

    @property
    def name(self) -> str:
        """``SIGINT``/``SIGTERM``, or ``stop`` when no signal set it."""
        if self.signum is None:
            return "stop"
        return signal.Signals(self.signum).name

    @property
    def exit_status(self) -> int:
        """``128 + signal number`` (130 for SIGINT, 143 for SIGTERM; 130 without a signal)."""
        return 128 + (self.signum if self.signum is not None else signal.SIGINT)


@contextlib.contextmanager
def stop_on_signals(*, ignore_after_stop: bool = False) -> Iterator[StopRequest]:
    """SIGINT and SIGTERM set the yielded :class:`StopRequest` instead of raising.

    On exit the previous handlers come back; with ``ignore_after_stop`` and a stop requested,
    SIGINT and SIGTERM are ignored instead. A command that ends because of a signal then
    finishes and exits with the status of that signal. A second signal in the last
    microseconds cannot kill it with another status, or before its last line.
    """
    stop = StopRequest()
    sigs = (signal.SIGINT, signal.SIGTERM)
    r, w = os.pipe()  # the wakeup fd: the signals' numbers in the order they arrived
    os.set_blocking(r, False)
    os.set_blocking(w, False)

    def on_signal(signum: int, frame: FrameType | None) -> None:  # noqa: ARG001 - handler signature
        if stop.signum is None:  # the first handler to run: which signal came first?
            try:
                arrived = os.read(r, 64)  # a system call, no lock
            except OSError:  # nothing written (a signal raised by code, signal.raise_signal)
                arrived = b""
            signum = next((s for s in arrived if s in sigs), signum)
        stop.set(signum)

    old = {s: signal.signal(s, on_signal) for s in sigs}
    old_fd = signal.set_wakeup_fd(w, warn_on_full_buffer=False)
    try:
        yield stop
    finally:
        for s, h in old.items():
            signal.signal(s, signal.SIG_IGN if ignore_after_stop and stop.is_set() else h)
        signal.set_wakeup_fd(old_fd)
        os.close(r)
        os.close(w)
