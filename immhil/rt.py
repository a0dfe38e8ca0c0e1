"""Real-time placement of the processes of a HIL run: which CPU, which policy, poll or block.

One decision (:func:`decide`) from the facts of the machine (:func:`probe`: the CPUs of the
affinity set, whether SCHED_FIFO is permitted), made at start by both processes and printed
as one line (:meth:`Placement.line`). The default, measured in docs/realtime.md:

* two CPUs or more: the fake inverter busy-polls the bus as SCHED_OTHER pinned to the first
  CPU (a poller pays no wake-up; SCHED_OTHER leaves the kernel and other threads their time,
  where a SCHED_FIFO spinner is throttled by the kernel 50 ms a second and starves them); the
  gateway's loop runs SCHED_FIFO 50 on the second CPU when permitted;
* one CPU: the fake inverter blocks in receive (a poller would starve the gateway), with
  SCHED_FIFO above the gateway's loop when permitted, so that it answers at once;
* without the permission for SCHED_FIFO: SCHED_OTHER with a 1 ns timer slack (prctl
  ``PR_SET_TIMERSLACK``) instead, so that the loop's sleeps end when asked.

Options of ``immhil fake-inverter`` and ``immhil run`` override each part (arguments of
:func:`decide`); nothing is read from the environment. Child processes get
:func:`normal_scheduling` so that they never inherit the parent's placement by accident.
Linux only; elsewhere everything stays as it is and the line says so.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import ctypes.util
import enum
import errno
import math
import os
import threading
from collections.abc import Iterator
from dataclasses import dataclass

GATEWAY_CPU = 1
"""CPU of the gateway's loop on a 2-core machine (the second CPU of the affinity set)."""
DRIVE_CPU = 0
"""CPU of the fake inverter on a 2-core machine (the first CPU of the affinity set)."""
ANY_CPU = -1
"""A CPU override meaning "do not pin" (``--cpu any``)."""
FIFO = "fifo"
OTHER = "other"
POLICIES = (FIFO, OTHER)
"""The scheduling policies of a placement: SCHED_FIFO, SCHED_OTHER (the default scheduler)."""
GATEWAY_PRIORITY = 50
"""SCHED_FIFO priority of the gateway's loop."""
INVERTER_PRIORITY = 51
"""SCHED_FIFO priority of a fake inverter that shares the gateway's CPU (above the loop: it
answers at once and blocks again, the best arrangement of the probes on one CPU)."""
TIMER_SLACK_NS = 1
"""Timer slack of a SCHED_OTHER side (the kernel default 50 us delays every sleep's end)."""

_PR_SET_TIMERSLACK = 29
_PR_GET_TIMERSLACK = 30


@dataclass(frozen=True)
class Facts:
    """What the machine offers a process, as :func:`probe` finds it.

    Attributes
    ----------
    cpus
        The CPUs of the process's affinity set, sorted (empty: affinity not available).
    fifo
        Whether SCHED_FIFO (priority 51) is permitted.
    why_not
        Why SCHED_FIFO is not permitted (the error), or why nothing is available.
    """

    cpus: tuple[int, ...]
    fifo: bool
    why_not: str = ""


@dataclass(frozen=True)
class Side:
    """Where and how one process (or the gateway's loop thread) runs.

    Attributes
    ----------
    cpu
        The CPU it is pinned to, or None (not pinned).
    policy
        :data:`FIFO` or :data:`OTHER`.
    priority
        SCHED_FIFO priority (0 for SCHED_OTHER).
    poll
        Busy-poll the bus instead of blocking in receive (the fake inverter only).
    timer_slack_ns
        Timer slack to set, or None (leave it).
    pace
        With ``poll``: sleep on a timer until shortly before the next SYNC expected and poll
        only then (:class:`SyncPacer`), as ``policy`` (SCHED_FIFO) while the SYNCs are
        regular, learning their pace or absent, as SCHED_OTHER while they come faster than a
        sleep is worth (lockstep).
    """

    cpu: int | None
    policy: str
    priority: int = 0
    poll: bool = False
    timer_slack_ns: int | None = None
    pace: bool = False

    @property
    def how(self) -> str:
        """``paces``, ``polls`` or ``blocks``: how it waits for frames."""
        return "paces" if self.pace and self.poll else ("polls" if self.poll else "blocks")

    def describe(self) -> str:
        """``SCHED_FIFO 50 on CPU 1`` and the like."""
        policy = f"SCHED_FIFO {self.priority}" if self.policy == FIFO else "SCHED_OTHER"
        if self.timer_slack_ns is not None:
            policy += f", {self.timer_slack_ns} ns timer slack"
        where = "not pinned" if self.cpu is None else f"on CPU {self.cpu}"
        return f"{where} ({policy})"


@dataclass(frozen=True)
class Placement:
    """The real-time arrangement of a HIL run: the fake inverter and the gateway's loop.

    Attributes
    ----------
    inverter, gateway
        The two sides (:class:`Side`).
    notes
        What fell back and why, and warnings about an override (empty: the default held).
    """

    inverter: Side
    gateway: Side
    notes: tuple[str, ...] = ()

    def line(self) -> str:
        """The one log line of the decision."""
        inv = self.inverter
        text = (
            f"real time: fake inverter {inv.how} {inv.describe()}; gateway loop "
            f"{self.gateway.describe()}"
        )
        if self.notes:
            text += " -- " + "; ".join(self.notes)
        return text

    def gateway_line(self) -> str:
        """The one line of a command that runs the gateway alone (``immhil run``: the drive,
        a fake inverter or a real one, is another process it did not start): where its loop
        runs, the CPU it leaves to a fake inverter on this machine, and the notes about the
        loop; nothing that says a fake inverter runs."""
        text = f"real time: gateway loop {self.gateway.describe()}"
        inv = self.inverter
        if inv.poll and inv.cpu is not None and inv.cpu != self.gateway.cpu:
            text += f"; CPU {inv.cpu} left to a fake inverter on this machine, if one runs"
        notes = [n for n in self.notes if "fake inverter" not in n]
        if notes:
            text += " -- " + "; ".join(notes)
        return text


def cpu_or_any(value: str) -> int:
    """argparse type of a ``--cpu`` that may be ``any`` (:data:`ANY_CPU`: not pinned)."""
    if value.strip().lower() == "any":
        return ANY_CPU
    try:
        cpu = int(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a CPU number or 'any': {value!r}") from None
    if cpu < 0:
        raise argparse.ArgumentTypeError(f"a CPU number is 0 or more, got {cpu}")
    return cpu


def cpu_number(value: str) -> int:
    """argparse type of a ``--cpu`` that must name a CPU: a number, 0 or more."""
    try:
        cpu = int(value)
    except ValueError:
        cpu = -1
    if cpu < 0:
        raise argparse.ArgumentTypeError(f"{value!r} is not a CPU number (0, 1, ...)")
    return cpu


def _check_cpu(cpu: int | None, cpus: tuple[int, ...], what: str) -> None:
    if cpu is not None and cpu != ANY_CPU and cpu not in cpus:
        offered = ", ".join(map(str, cpus)) or "none"
        raise ValueError(f"{what}: CPU {cpu} is not in this process's CPUs ({offered})")


def _check_policy(policy: str | None, what: str) -> None:
    if policy is not None and policy not in POLICIES:
        raise ValueError(f"{what}: policy {policy!r} is not one of {', '.join(POLICIES)}")


def _policy(
    wanted: str | None, facts: Facts, priority: int, who: str, notes: list[str]
) -> tuple[str, int, int | None]:
    """(policy, priority, timer slack) of one side: FIFO when wanted or by default and
    permitted, else OTHER with 1 ns timer slack."""
    if wanted == OTHER:
        return OTHER, 0, TIMER_SLACK_NS
    if facts.fifo:
        return FIFO, priority, None
    notes.append(f"{who}: SCHED_FIFO not permitted ({facts.why_not or 'no permission'})")
    return OTHER, 0, TIMER_SLACK_NS


PACE_BY_DEFAULT = True
"""With two CPUs and SCHED_FIFO permitted, the fake inverter paces (:class:`SyncPacer`)
unless told otherwise (measured against polling, quiet and under load: docs/realtime.md)."""


def decide(  # noqa: PLR0913
    facts: Facts,
    *,
    inverter_cpu: int | None = None,
    inverter_poll: bool | None = None,
    inverter_policy: str | None = None,
    gateway_cpu: int | None = None,
    gateway_policy: str | None = None,
    inverter_pace: bool | None = None,
) -> Placement:
    """The placement of a HIL run from the facts of the machine and the overrides.

    Parameters
    ----------
    facts
        What the machine offers (:func:`probe`).
    inverter_cpu, gateway_cpu
        CPU of the fake inverter / of the gateway's loop; None: decide; :data:`ANY_CPU`: do
        not pin.
    inverter_poll
        Busy-poll (True) or block (False); None: poll with two CPUs or more, block with one.
    inverter_pace
        Pace (True: sleep until shortly before each SYNC, then poll, :class:`SyncPacer`);
        False: not; None: decide (see :data:`PACE_BY_DEFAULT`).
    inverter_policy, gateway_policy
        :data:`FIFO` or :data:`OTHER`; None: decide (the fake inverter SCHED_OTHER when it
        polls; SCHED_FIFO otherwise, when permitted).

    Returns
    -------
    Placement
        The decision; :meth:`Placement.line` says it in one line.

    Raises
    ------
    ValueError
        For a CPU outside ``facts.cpus`` or an unknown policy (a one-line message).
    """
    cpus = facts.cpus
    _check_cpu(inverter_cpu, cpus, "fake inverter")
    _check_cpu(gateway_cpu, cpus, "gateway loop")
    _check_policy(inverter_policy, "fake inverter")
    _check_policy(gateway_policy, "gateway loop")
    notes: list[str] = []
    if not cpus:
        notes.append(f"CPU placement not available ({facts.why_not or 'not Linux'})")
    inv_cpu = cpus[0] if inverter_cpu is None and cpus else inverter_cpu
    if gateway_cpu is None and cpus:
        others = [c for c in cpus if c != inv_cpu]
        gateway_cpu = others[0] if others else cpus[0]
    inv_cpu = None if inv_cpu == ANY_CPU else inv_cpu
    gw_cpu = None if gateway_cpu == ANY_CPU else gateway_cpu
    shared = len(cpus) < 2 or (inv_cpu is not None and inv_cpu == gw_cpu)
    pace = inverter_pace
    if pace and inverter_poll is False:
        raise ValueError("fake inverter: pacing polls (before each SYNC), it cannot block")
    if pace is None:
        pace = (
            PACE_BY_DEFAULT and inverter_poll is None and not shared and facts.fifo
            and inverter_policy != OTHER
        )  # fmt: skip
    if pace and shared:  # its poll before a SYNC would keep the loop that sends it waiting
        where = "one CPU" if len(cpus) < 2 else f"the gateway loop's CPU {inv_cpu}"
        raise ValueError(f"fake inverter: pacing needs a CPU of its own, not {where}")
    if pace and inverter_policy is None:
        inverter_policy = FIFO
    poll = True if pace else inverter_poll
    if poll is None:
        poll = not shared
        if shared and cpus:
            why = "one CPU" if len(cpus) < 2 else f"CPU {inv_cpu} shared with the gateway loop"
            notes.append(f"{why}: the fake inverter blocks (a poller would starve the gateway)")
    elif poll and shared:
        notes.append("the fake inverter polls on the gateway loop's CPU: it may starve it")
    if inverter_policy is None and poll:
        inverter_policy = OTHER  # never SCHED_FIFO with a 100 % poll: RT throttling
    inv_policy, inv_prio, inv_slack = _policy(
        inverter_policy, facts, INVERTER_PRIORITY, "fake inverter", notes
    )
    if pace and inv_policy != FIFO:
        notes.append("the fake inverter paces as SCHED_OTHER: ordinary load may delay it")
    if poll and not pace and inv_policy == FIFO:
        notes.append(
            "SCHED_FIFO with a busy poll: the kernel throttles it ~50 ms a second and it "
            "starves the other threads of its CPU"
        )
    gw_policy, gw_prio, gw_slack = _policy(
        gateway_policy, facts, GATEWAY_PRIORITY, "gateway loop", notes
    )
    return Placement(
        Side(inv_cpu, inv_policy, inv_prio, poll, inv_slack, pace),
        Side(gw_cpu, gw_policy, gw_prio, False, gw_slack),
        tuple(notes),
    )


def probe() -> Facts:
    """The facts of this process now: its CPUs and whether SCHED_FIFO is permitted (tried on
    the calling thread and undone at once)."""
    try:
        cpus = tuple(sorted(os.sched_getaffinity(0)))
        policy = os.sched_getscheduler(0)
        param = os.sched_getparam(0)
    except (OSError, AttributeError) as err:
        return Facts((), False, f"not available on this platform: {err}")
    if policy == os.SCHED_FIFO and param.sched_priority >= INVERTER_PRIORITY:
        return Facts(cpus, True)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(INVERTER_PRIORITY))
    except OSError as err:
        return Facts(cpus, False, err.strerror or str(err))
    with contextlib.suppress(OSError):
        os.sched_setscheduler(0, policy, param)
    return Facts(cpus, True)


def _libc() -> ctypes.CDLL | None:
    try:
        return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    except OSError:  # pragma: no cover - no C library
        return None


def timer_slack_ns() -> int | None:
    """The calling thread's timer slack [ns], or None where prctl is not available."""
    libc = _libc()
    if libc is None or not hasattr(libc, "prctl"):
        return None
    value = libc.prctl(_PR_GET_TIMERSLACK, 0, 0, 0, 0)
    return None if value < 0 else int(value)


def set_timer_slack(ns: int) -> str | None:
    """Set the calling thread's timer slack [ns]; returns what failed, or None."""
    libc = _libc()
    if libc is None or not hasattr(libc, "prctl"):
        return "timer slack not available on this platform"
    if libc.prctl(_PR_SET_TIMERSLACK, ctypes.c_ulong(ns), 0, 0, 0) != 0:
        return f"timer slack not set ({os.strerror(ctypes.get_errno())})"
    return None


def apply(side: Side) -> list[str]:
    """Put the calling thread (and the threads it starts later) where ``side`` says; returns
    what could not be done."""
    notes = []
    if side.cpu is not None:
        try:
            os.sched_setaffinity(0, {side.cpu})
        except (OSError, AttributeError) as err:
            notes.append(f"CPU {side.cpu} affinity not set ({err})")
    failed = _set_policy(side.policy, side.priority)
    if failed is not None:
        notes.append(f"SCHED_FIFO not permitted ({failed}); running with the default scheduler")
    if side.timer_slack_ns is not None:
        note = set_timer_slack(side.timer_slack_ns)
        if note:
            notes.append(note)
    return notes


def try_realtime(cpu: int | None = GATEWAY_CPU, priority: int = GATEWAY_PRIORITY) -> list[str]:
    """SCHED_FIFO and CPU affinity when permitted; returns what could not be done.

    Prefer :func:`realtime`, which decides the placement and restores the previous settings
    afterwards (child processes started meanwhile would inherit them).
    """
    if cpu is not None:
        with contextlib.suppress(OSError, AttributeError):
            if cpu not in os.sched_getaffinity(0):
                return [f"CPU {cpu} not available for affinity"] + apply(
                    Side(None, FIFO, priority)
                )
    return apply(Side(cpu, FIFO, priority))


def _set_policy(policy: str, priority: int) -> Exception | None:
    """The calling thread's policy (:data:`FIFO` with ``priority``, or :data:`OTHER`);
    the error, or None."""
    try:
        if policy == FIFO:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        else:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (OSError, AttributeError) as err:
        return err
    return None


def set_policy(policy: str, priority: int = 0) -> str | None:
    """The calling thread's scheduling policy alone (:data:`FIFO` with ``priority``, or
    :data:`OTHER`), its CPU and timer slack as they are: what a pacer switches between
    (:class:`SyncPacer`); returns what failed, or None."""
    err = _set_policy(policy, priority)
    return None if err is None else f"scheduling policy {policy} not set ({err})"


@contextlib.contextmanager
def placed(side: Side) -> Iterator[list[str]]:
    """``side`` for the calling thread for the duration of a ``with`` block (policy,
    affinity and timer slack restored afterwards); yields what could not be done."""
    try:
        policy = os.sched_getscheduler(0)
        param = os.sched_getparam(0)
        affinity = os.sched_getaffinity(0)
    except (OSError, AttributeError):  # pragma: no cover - not Linux
        yield ["real-time scheduling is not available on this platform"]
        return
    slack = timer_slack_ns()
    try:
        yield apply(side)
    finally:
        with contextlib.suppress(OSError):
            os.sched_setscheduler(0, policy, param)
        with contextlib.suppress(OSError):
            os.sched_setaffinity(0, affinity)
        if slack is not None and side.timer_slack_ns is not None:
            set_timer_slack(slack)


@contextlib.contextmanager
def realtime(placement: Placement) -> Iterator[list[str]]:
    """The gateway's loop placed for the duration of a ``with`` block; yields the notes.

    Parameters
    ----------
    placement
        The decision of the run (:func:`decide`, made once by the command: by default
        SCHED_FIFO 50 on the second CPU of the affinity set when permitted, else
        SCHED_OTHER with 1 ns timer slack).

    With a SCHED_FIFO loop the process's other threads (the log writer, python-can's
    notifier of the service bus, the progress display) run as SCHED_FIFO
    :data:`BACKGROUND_PRIORITY` meanwhile (:func:`background_above_load`).
    """
    with placed(placement.gateway) as notes:
        if placement.gateway.policy == FIFO:
            with background_above_load() as more:
                yield notes + more
        else:
            yield notes


BACKGROUND_PRIORITY = 1
"""SCHED_FIFO priority of the gateway's other threads while its loop runs as SCHED_FIFO
(:func:`background_above_load`): the lowest, below the loop (50) and a fake inverter (51)."""


def _threads() -> list[int]:
    """The ids of the calling process's threads (Linux ``/proc/self/task``; empty elsewhere)."""
    try:
        return [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:  # pragma: no cover - not Linux
        return []


@contextlib.contextmanager
def background_above_load() -> Iterator[list[str]]:
    """The calling process's other threads of the default policy as SCHED_FIFO
    :data:`BACKGROUND_PRIORITY` for the duration of a ``with`` block (SCHED_OTHER again
    after; threads that ended meanwhile are skipped); yields what could not be done.

    Why: the threads of one interpreter share its GIL. A thread of the default policy that
    holds it when a process of ordinary priority takes its CPU keeps the loop waiting for the
    GIL until the scheduler gives the CPU back, a slice of several milliseconds (with two
    CPU-bound processes beside, runs of 4 and 5 cycles in a row held while the log writer
    waited: docs/realtime.md, "Under load"). As SCHED_FIFO 1 such a thread runs whenever it
    is ready and no higher priority wants its CPU: the loop (50) and a fake inverter (51)
    still preempt it, ordinary load no longer does. The threads only wait between their bits
    of work (a queue, a receive with a time-out, a sleep), so they never spin at this
    priority. A thread the caller starts inside the block inherits the caller's placement.
    """
    me = threading.get_native_id()
    raised, notes = [], []
    for tid in _threads():
        if tid == me:
            continue
        try:
            if os.sched_getscheduler(tid) != os.SCHED_OTHER:
                continue
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(BACKGROUND_PRIORITY))
        except OSError as err:
            if err.errno != errno.ESRCH:  # ESRCH: the thread ended meanwhile
                notes.append(f"thread {tid} not raised to SCHED_FIFO {BACKGROUND_PRIORITY}: {err}")
            continue
        raised.append(tid)
    try:
        yield notes
    finally:
        for tid in raised:
            with contextlib.suppress(OSError):
                os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))


@contextlib.contextmanager
def off_the_inverter(placement: Placement) -> Iterator[list[str]]:
    """The calling thread, and every thread it starts meanwhile, kept off the CPU the fake
    inverter polls on, for the duration of a ``with`` block (the affinity restored after);
    yields what could not be done.

    The gateway's other threads (the log writer, the memory sampler of the soak) are
    SCHED_OTHER like the fake inverter's poller: on its CPU the scheduler hands them slices of
    several milliseconds, in which the fake inverter answers no SYNC: soaks with the log
    writer free to run on the fake inverter's CPU stopped on ``tpdo_loss`` without an injected
    fault (the soaks and the late answers: docs/realtime.md, "The default arrangement"). Off
    it they run on the gateway's CPU while its loop (SCHED_FIFO) waits for the next SYNC. Nothing
    changes when the fake inverter does not poll on a CPU of its own (one CPU, ``--block``,
    no pinning), when it paces (:attr:`Side.pace`: as SCHED_FIFO 51 it preempts them, and
    they run on both CPUs, as SCHED_FIFO 1 while the loop runs, :func:`background_above_load`)
    or the affinity set has no other CPU.

    Parameters
    ----------
    placement
        The decision of the run (:func:`decide`; the fake inverter started without
        overrides makes the same one for its side).
    """
    inv = placement.inverter
    try:
        affinity = os.sched_getaffinity(0)
    except (OSError, AttributeError):  # pragma: no cover - not Linux
        yield ["CPU affinity is not available on this platform"]
        return
    polls = inv.poll and not inv.pace  # a SCHED_FIFO pacer: no thread of ours can delay it
    rest = affinity - {inv.cpu} if polls and inv.cpu is not None else affinity
    if not rest or rest == affinity:
        yield []
        return
    try:
        os.sched_setaffinity(0, rest)
    except OSError as err:
        yield [f"could not keep the gateway off CPU {inv.cpu}: {err}"]
        return
    try:
        yield []
    finally:
        with contextlib.suppress(OSError):
            os.sched_setaffinity(0, affinity)


PACE_LEAD_S = 0.3e-3
"""A pacing fake inverter (:attr:`Side.pace`) stops sleeping this long before the SYNC it
expects and polls from then on: longer than the timer's wake-up on a virtual machine (the
0.2-0.4 ms of a blocked receiver, docs/realtime.md) plus the SYNC's own jitter."""
PACE_MIN_SLEEP_S = 0.2e-3
"""A sleep shorter than this is not worth a timer: SYNCs faster than ``PACE_LEAD_S +
PACE_MIN_SLEEP_S`` apart, as in lockstep, are not paced but polled for."""
PACE_HISTORY = 8
"""SYNC intervals the pacer looks at: their median is the period, the earliest of the SYNCs
projected onto the last one's slot is the phase."""
PACE_TOLERANCE = 0.25
"""An interval within this share of the period is regular; the SYNCs are paced while at
least 3 in 4 of the last :data:`PACE_HISTORY` intervals are."""
PACE_GIVE_UP_PERIODS = 3.0
"""No SYNC this many periods after the one expected: the SYNCs have stopped (the end of a
run, a gateway that waits), the pacer stops polling for them."""
PACE_WAKE_S = 0.05
"""No SYNC for this long after the last: the SYNCs have stopped, the pacer forgets them."""
PACE_LEARN_SYNCS = 64
"""SYNCs that may come without a pace before the pacer stops waking for them as SCHED_FIFO:
a master that has not sent :data:`PACE_HISTORY` regular intervals in 64 SYNCs keeps no pace
(a lockstep master slower than the lead, on a loaded machine: its SYNCs 0.5-3 ms apart, as
they are computed), and its fake inverter's work as SCHED_FIFO 51 took 30-60 % of the CPU
from a real-time run pacing beside it. A real-time master is paced after 9 SYNCs."""


class PaceMode(enum.Enum):
    """What a pacer (:class:`SyncPacer`) does until the next frame."""

    PACED = "paced"
    """Regular SYNCs: sleep until :data:`PACE_LEAD_S` before the next one, then poll; as
    SCHED_FIFO."""
    WAKE = "wake"
    """No SYNC lately, or SYNCs not yet (or no longer) regular: block until the next frame as
    SCHED_FIFO, so that the first SYNC of a run, the bring-up's SDO requests and the SYNCs
    whose pace it learns are received on time whatever else runs."""
    FREE = "free"
    """SYNCs faster than a sleep is worth, or :data:`PACE_LEARN_SYNCS` of them without a pace
    (lockstep): the caller's own rule (poll while frames come, then block) as SCHED_OTHER."""


class SyncPacer:
    """When a process that answers SYNC sleeps and when it polls (:attr:`Side.pace`).

    A poller answers a SYNC at once because it pays no wake-up, but it burns its CPU: as
    SCHED_FIFO the kernel throttles it, as SCHED_OTHER any other process of its CPU takes
    slices of milliseconds from it. A pacer sleeps on a timer until :data:`PACE_LEAD_S` before
    the SYNC it expects, polls until the SYNC has come, and sleeps again: at 1 kHz it polls
    about a third of the time, far below the kernel's real-time budget, so that it can poll as
    SCHED_FIFO and no process of ordinary priority delays it.

    The expectation comes from the SYNCs themselves (:meth:`sync`): the period is the median
    of the last :data:`PACE_HISTORY` intervals, the phase the earliest of the last SYNCs
    projected onto the slot of the last one (one SYNC sent late moves nothing). :meth:`wait`
    says what to do now (:class:`PaceMode`): paced while the SYNCs are regular; until then
    (the first SYNCs of a run, or a master that changed its pace) it wakes on every frame as
    SCHED_FIFO, so that the SYNCs are received on time even on a loaded CPU (received late
    as SCHED_OTHER they would never look regular), and so it does when a paced SYNC is later
    than :data:`PACE_GIVE_UP_PERIODS` periods (a master held up); SYNCs faster than the lead
    plus :data:`PACE_MIN_SLEEP_S` (a lockstep master) are left to the caller, and so are SYNCs
    that kept no pace for :data:`PACE_LEARN_SYNCS` SYNCs (a lockstep master slower than that,
    on a loaded machine), until they are regular again or stop. With no SYNC
    for :data:`PACE_WAKE_S` it forgets them and blocks as SCHED_FIFO until the next frame: an
    idle poll as SCHED_OTHER on a loaded CPU received the first SYNC of a run 10 ms late and
    more (a soak's shot stopped on ``tpdo_loss`` after 11 cycles).

    Counters: ``early`` -- SYNCs that came while it slept, paced (the expectation was wrong:
    such a SYNC paid the wake-up).
    """

    __slots__ = ("_asleep", "_fast", "_last", "_n", "_next", "_period", "_t", "_unpaced",
                 "early", "give_up_periods", "history", "lead_s", "learn_syncs", "min_sleep_s",
                 "wake_s")  # fmt: skip

    def __init__(
        self,
        lead_s: float = PACE_LEAD_S,
        min_sleep_s: float = PACE_MIN_SLEEP_S,
        history: int = PACE_HISTORY,
        give_up_periods: float = PACE_GIVE_UP_PERIODS,
        wake_s: float = PACE_WAKE_S,
        learn_syncs: int = PACE_LEARN_SYNCS,
    ) -> None:
        if not (lead_s >= 0 and min_sleep_s >= 0 and history >= 2 and give_up_periods > 0
                and wake_s > 0 and learn_syncs > history):  # fmt: skip
            raise ValueError(
                "lead_s, min_sleep_s >= 0, history >= 2, give_up_periods and wake_s > 0, "
                "learn_syncs > history"
            )
        self.lead_s = float(lead_s)
        self.min_sleep_s = float(min_sleep_s)
        self.history = int(history)
        self.give_up_periods = float(give_up_periods)
        self.wake_s = float(wake_s)
        self.learn_syncs = int(learn_syncs)
        self._unpaced = 0  # SYNCs since the pacer was last paced (or gave up)
        self._t = [0.0] * (self.history + 1)  # the last SYNCs' times, a ring
        self._n = 0  # SYNCs seen since the pacer last gave up
        self._last = -math.inf  # the last SYNC's time
        self._period: float | None = None  # the period while paced, else None
        self._next = math.inf  # the next SYNC expected (while paced)
        self._fast = False  # the SYNCs come faster than a sleep is worth
        self._asleep = False  # the last wait() said sleep, paced
        self.early = 0

    @property
    def paced(self) -> bool:
        """The SYNCs came regularly and slowly enough to sleep between them."""
        return self._period is not None

    @property
    def period_s(self) -> float | None:
        """The SYNC period [s] while paced, else None."""
        return self._period

    @property
    def next_sync(self) -> float:
        """When the next SYNC is expected [s] (inf while not paced)."""
        return self._next

    def sync(self, t: float) -> None:
        """A SYNC came at ``t`` (the receiver's clock) [s]."""
        if self._asleep:
            self.early += 1
        self._asleep = False
        self._t[self._n % len(self._t)] = t
        self._n += 1
        self._last = t
        self._expect()
        self._unpaced = 0 if self._period is not None else self._unpaced + 1

    def _expect(self) -> None:
        """Period and next SYNC from the last :attr:`history` + 1 SYNCs (class docstring)."""
        self._period, self._next = None, math.inf
        size = len(self._t)
        n = min(self._n, size)
        if n < 2:
            self._fast = False
            return
        ts = sorted(self._t[:n])  # oldest first (the times only grow)
        intervals = sorted(ts[i + 1] - ts[i] for i in range(n - 1))
        period = intervals[len(intervals) // 2]
        self._fast = not period >= self.lead_s + self.min_sleep_s
        if self._fast or n < size:
            return
        tol = PACE_TOLERANCE * period
        regular = sum(1 for d in intervals if abs(d - period) <= tol)
        if 4 * regular < 3 * len(intervals):
            return
        t_last = ts[-1]
        phase = min(t + round((t_last - t) / period) * period for t in ts)
        self._period, self._next = period, phase + period

    def mode(self, now: float) -> PaceMode:
        """What to do at ``now`` until the next frame (:class:`PaceMode`); gives up on
        SYNCs that stopped."""
        if self._period is not None:
            if now <= self._next + self.give_up_periods * self._period:
                return PaceMode.PACED
            # late beyond the give-up (a master held up): not paced, but SYNCs came lately:
            # wake on the next frame as SCHED_FIFO, the history kept (it paces again as soon
            # as the intervals are regular again)
            self._period, self._next = None, math.inf
        if self._n:
            if now - self._last <= self.wake_s:
                free = self._fast or self._unpaced >= self.learn_syncs
                return PaceMode.FREE if free else PaceMode.WAKE
            self._give_up()
        return PaceMode.WAKE  # no SYNC lately: block until a frame comes, as SCHED_FIFO

    def _give_up(self) -> None:
        """The SYNCs stopped: forget them (the next ones are learnt afresh)."""
        self._period, self._next, self._fast, self._n = None, math.inf, False, 0
        self._unpaced = 0

    def wait(self, now: float) -> float | None:
        """How long to wait for a frame from ``now`` [s], as SCHED_FIFO: 0.0 poll; a time to
        sleep before polling (paced); inf block until a frame comes (no SYNC lately, or
        learning the pace). None: :attr:`PaceMode.FREE`, the caller's own rule as
        SCHED_OTHER."""
        mode = self.mode(now)
        self._asleep = False
        if mode is PaceMode.FREE:
            return None
        if mode is PaceMode.WAKE:
            return math.inf
        wake = self._next - self.lead_s
        if now < wake:
            self._asleep = True
            return wake - now
        return 0.0


def normal_scheduling() -> None:
    """For child processes (``preexec_fn``): default policy on every CPU of the machine."""
    with contextlib.suppress(OSError, AttributeError):
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    with contextlib.suppress(OSError, AttributeError):
        os.sched_setaffinity(0, range(os.cpu_count() or 1))


__all__ = [
    "ANY_CPU",
    "DRIVE_CPU",
    "FIFO",
    "GATEWAY_CPU",
    "OTHER",
    "PaceMode",
    "Facts",
    "Placement",
    "Side",
    "SyncPacer",
    "BACKGROUND_PRIORITY",
    "apply",
    "background_above_load",
    "decide",
    "normal_scheduling",
    "off_the_inverter",
    "placed",
    "probe",
    "realtime",
    "set_policy",
    "set_timer_slack",
    "timer_slack_ns",
    "try_realtime",
]
