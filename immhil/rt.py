"""Real-time scheduling of the processes of a HIL run (Linux; best effort).

The gateway's cyclic loop runs with SCHED_FIFO on one CPU when permitted; the fake inverter
may take the other CPU with SCHED_FIFO (``immhil fake-inverter --realtime``), as a real
drive's firmware runs on its own processor. Without the permission (a normal user, a
container without CAP_SYS_NICE) both run with the default scheduler and a clear log line says
so. Child processes get :func:`normal_scheduling` so that they never inherit the parent's
real-time policy by accident.
"""

from __future__ import annotations

import contextlib
import os

GATEWAY_CPU = 1
"""CPU of the gateway's loop (the last of a 2-core machine)."""
DRIVE_CPU = 0
"""CPU of a real-time fake inverter."""


def try_realtime(cpu: int | None = GATEWAY_CPU, priority: int = 50) -> list[str]:
    """SCHED_FIFO and CPU affinity when permitted; returns what could not be done.

    Prefer :func:`realtime`, which restores the previous settings afterwards (child
    processes started meanwhile would inherit them).
    """
    notes = []
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (PermissionError, OSError, AttributeError) as err:
        notes.append(f"SCHED_FIFO not permitted ({err}); running with the default scheduler")
    if cpu is not None:
        try:
            if cpu in os.sched_getaffinity(0):
                os.sched_setaffinity(0, {cpu})
            else:
                notes.append(f"CPU {cpu} not available for affinity")
        except (PermissionError, OSError, AttributeError) as err:
            notes.append(f"CPU affinity not permitted ({err})")
    return notes


@contextlib.contextmanager
def realtime(cpu: int | None = GATEWAY_CPU):
    """Real-time scheduling for the duration of a ``with`` block; yields the notes."""
    try:
        policy = os.sched_getscheduler(0)
        param = os.sched_getparam(0)
        affinity = os.sched_getaffinity(0)
    except (OSError, AttributeError):  # pragma: no cover - not Linux
        yield ["real-time scheduling is not available on this platform"]
        return
    try:
        yield try_realtime(cpu)
    finally:
        with contextlib.suppress(OSError):
            os.sched_setscheduler(0, policy, param)
        with contextlib.suppress(OSError):
            os.sched_setaffinity(0, affinity)


def normal_scheduling() -> None:
    """For child processes (``preexec_fn``): default policy on every CPU of the machine."""
    with contextlib.suppress(OSError, AttributeError):
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    with contextlib.suppress(OSError, AttributeError):
        os.sched_setaffinity(0, range(os.cpu_count() or 1))


__all__ = ["DRIVE_CPU", "GATEWAY_CPU", "normal_scheduling", "realtime", "try_realtime"]
