"""The real-time placement (immhil.rt): the decision from the facts, its options, applying it.

The decision is a pure function of the facts, tested with the facts passed in; applying it
is tested on a thread of its own (scheduling and timer slack are per thread), where the test
restores what it changed.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import threading

import can
import numpy as np
import pytest

from immhil import rt
from immhil.errors import ConfigError
from immhil.rt import ANY_CPU, FIFO, OTHER, Facts, Side, decide

TWO = Facts((0, 1), True)
TWO_NO_FIFO = Facts((0, 1), False, "Operation not permitted")
ONE = Facts((3,), True)

linux = pytest.mark.skipif(
    not hasattr(os, "sched_getaffinity"), reason="CPU affinity is Linux only"
)


# -- the decision -------------------------------------------------------------------------------


def test_two_cpus_pacer_on_the_first_gateway_fifo_on_the_second():
    p = decide(TWO)
    assert p.inverter == Side(0, FIFO, rt.INVERTER_PRIORITY, poll=True, pace=True)
    assert p.gateway == Side(1, FIFO, rt.GATEWAY_PRIORITY)
    assert p.notes == ()
    assert p.line() == (
        "real time: fake inverter paces on CPU 0 (SCHED_FIFO 51); "
        "gateway loop on CPU 1 (SCHED_FIFO 50)"
    )


def test_two_cpus_poll_as_asked_on_the_first():
    p = decide(TWO, inverter_poll=True)
    assert p.inverter == Side(0, OTHER, 0, poll=True, timer_slack_ns=1)
    assert "fake inverter polls on CPU 0 (SCHED_OTHER, 1 ns timer slack)" in p.line()


def test_without_fifo_the_fake_inverter_polls_as_before_pacing():
    p = decide(TWO_NO_FIFO)
    assert p.inverter.how == "polls" and p.inverter.policy == OTHER


def test_without_fifo_the_gateway_gets_other_with_timer_slack_and_the_line_says_why():
    p = decide(TWO_NO_FIFO)
    assert p.gateway == Side(1, OTHER, 0, timer_slack_ns=1)
    assert p.inverter.poll and p.inverter.policy == OTHER
    assert "SCHED_FIFO not permitted (Operation not permitted)" in p.line()


def test_one_cpu_the_inverter_blocks_above_the_gateway():
    p = decide(ONE)
    assert not p.inverter.poll
    assert p.inverter.cpu == p.gateway.cpu == 3
    assert p.inverter.policy == p.gateway.policy == FIFO
    assert p.inverter.priority > p.gateway.priority
    assert "one CPU: the fake inverter blocks" in p.line()
    assert "blocks on CPU 3 (SCHED_FIFO 51)" in p.line()


def test_one_cpu_without_fifo_blocks_as_other_and_says_so():
    p = decide(Facts((0,), False, "no"))
    assert not p.inverter.poll
    assert p.inverter.policy == OTHER and p.inverter.timer_slack_ns == 1
    assert sum("not permitted" in n for n in p.notes) == 2


def test_the_first_two_cpus_of_a_larger_affinity_set():
    p = decide(Facts((2, 3, 5, 7), True))
    assert (p.inverter.cpu, p.gateway.cpu) == (2, 3)
    assert p.inverter.poll


def test_the_inverter_on_another_cpu_moves_the_gateway_to_the_first_free_one():
    p = decide(TWO, inverter_cpu=1)
    assert (p.inverter.cpu, p.gateway.cpu) == (1, 0)
    assert p.inverter.poll


def test_both_on_one_cpu_by_choice_blocks_by_default():
    p = decide(TWO, inverter_cpu=1, gateway_cpu=1)
    assert not p.inverter.poll
    assert "CPU 1 shared with the gateway loop" in p.line()


def test_a_forced_poll_on_a_shared_cpu_is_done_and_warned_about():
    p = decide(ONE, inverter_poll=True)
    assert p.inverter.poll and p.inverter.policy == OTHER
    assert any("may starve" in n for n in p.notes)


def test_block_on_two_cpus_takes_fifo_when_permitted():
    p = decide(TWO, inverter_poll=False)
    assert p.inverter == Side(0, FIFO, rt.INVERTER_PRIORITY, poll=False)
    assert p.notes == ()


def test_fifo_with_a_poll_is_done_only_when_asked_and_warned_about():
    p = decide(TWO, inverter_poll=True, inverter_policy=FIFO)
    assert p.inverter.policy == FIFO and p.inverter.poll
    assert any("throttles" in n for n in p.notes)


def test_policy_other_for_the_gateway_and_any_cpu_for_the_inverter():
    p = decide(TWO, inverter_cpu=ANY_CPU, gateway_policy=OTHER)
    assert p.inverter.cpu is None
    assert "not pinned" in p.line()
    assert p.gateway == Side(0, OTHER, 0, timer_slack_ns=1)


def test_no_affinity_leaves_everything_unpinned_and_blocking():
    p = decide(Facts((), False, "not Linux"))
    assert p.inverter.cpu is None and p.gateway.cpu is None
    assert not p.inverter.poll
    assert "CPU placement not available (not Linux)" in p.line()


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"inverter_cpu": 2}, "fake inverter: CPU 2 is not in this process's CPUs (0, 1)"),
        ({"gateway_cpu": 9}, "gateway loop: CPU 9 is not in this process's CPUs (0, 1)"),
        ({"gateway_policy": "rr"}, "gateway loop: policy 'rr' is not one of fifo, other"),
    ],
)
def test_bad_overrides_are_one_line_errors(kwargs, message):
    with pytest.raises(ValueError, match="^" + message.replace("(", r"\(").replace(")", r"\)")):
        decide(TWO, **kwargs)


# -- the fake inverter's options ----------------------------------------------------------------


def _inverter_args(*argv: str) -> argparse.Namespace:
    from immhil.emulator.process import add_arguments

    return add_arguments(argparse.ArgumentParser()).parse_args(list(argv))


@pytest.mark.parametrize(
    ("argv", "how", "policy"),
    [
        ((), "paces", FIFO),
        (("--poll",), "polls", OTHER),
        (("--block",), "blocks", FIFO),
        (("--poll", "--policy", "fifo"), "polls", FIFO),
        (("--pace",), "paces", FIFO),
        (("--policy", "other"), "polls", OTHER),
    ],
)
def test_fake_inverter_options(argv, how, policy):
    from immhil.emulator.process import placement_of

    p = placement_of(_inverter_args(*argv), TWO)
    assert (p.inverter.how, p.inverter.policy) == (how, policy)


def test_fake_inverter_cpu_option():
    from immhil.emulator.process import placement_of

    assert placement_of(_inverter_args("--cpu", "any"), TWO).inverter.cpu is None
    assert placement_of(_inverter_args("--cpu", "1"), TWO).inverter.cpu == 1
    with pytest.raises(ConfigError, match="CPU 5 is not in"):
        placement_of(_inverter_args("--cpu", "5"), TWO)
    for bad in (
        ("--cpu", "x"),
        ("--cpu", "-2"),
        ("--poll", "--block"),
        ("--realtime",),
        ("--spin",),
    ):
        with pytest.raises(SystemExit):
            _inverter_args(*bad)


def test_fake_inverter_process_passes_the_overrides_and_nothing_by_default():
    from immhil.gateway.hil import FakeInverterProcess

    default = FakeInverterProcess("local", "default", "plate").cmd
    assert not {"--cpu", "--poll", "--block", "--policy", "--realtime", "--spin"} & set(default)
    cmd = FakeInverterProcess("local", "default", "plate", cpu=1, poll=False, policy="other").cmd
    assert cmd[-5:] == ["--cpu", "1", "--block", "--policy", "other"]
    assert FakeInverterProcess("local", "d", "p", cpu=ANY_CPU, poll=True).cmd[-3:] == [
        "--cpu", "any", "--poll",
    ]  # fmt: skip


# -- the gateway's options (immhil run) ---------------------------------------------------------


class _Out:
    def __init__(self) -> None:
        self.lines: list[str] = []

    def text(self, line: str) -> None:
        self.lines.append(line)


def _run_args(*argv: str) -> argparse.Namespace:
    from immhil.cli.run import add_placement_arguments

    p = argparse.ArgumentParser()
    p.add_argument("--lockstep", action="store_true")
    add_placement_arguments(p)
    return p.parse_args(list(argv))


def test_run_default_passes_the_decision_to_the_loop_thread():
    from immhil.cli.run import gateway_placement

    out = _Out()
    placement = gateway_placement(_run_args(), out, TWO)
    assert placement == decide(TWO)  # LoopOptions.placement: the loop's rt.realtime() applies it
    # immhil run starts no fake inverter: its line says none runs (issue 28)
    assert out.lines == [
        "real time: gateway loop on CPU 1 (SCHED_FIFO 50); CPU 0 left to a fake inverter on "
        "this machine, if one runs"
    ]


def test_the_gateway_line_names_the_loop_and_its_own_notes_only():
    assert decide(ONE).gateway_line() == "real time: gateway loop on CPU 3 (SCHED_FIFO 50)"
    line = decide(TWO_NO_FIFO).gateway_line()
    assert line.startswith("real time: gateway loop on CPU 1 (SCHED_OTHER, 1 ns timer slack)")
    assert "gateway loop: SCHED_FIFO not permitted" in line and "fake inverter:" not in line


def test_run_lockstep_and_no_realtime_place_nothing():
    from immhil.cli.run import gateway_placement

    out = _Out()
    assert gateway_placement(_run_args("--lockstep"), out, TWO) is None
    assert out.lines == []
    assert gateway_placement(_run_args("--no-realtime"), out, TWO) is None
    assert out.lines == ["real time: gateway loop not placed (--no-realtime)"]
    with pytest.raises(ConfigError, match="--no-realtime"):
        gateway_placement(_run_args("--no-realtime", "--cpu", "0"), out, TWO)


def test_run_policy_other_places_the_loop_thread_as_sched_other():
    from immhil.cli.run import gateway_placement

    out = _Out()
    placement = gateway_placement(_run_args("--policy", "other", "--cpu", "0"), out, TWO)
    assert placement is not None
    assert placement.gateway == Side(0, OTHER, 0, timer_slack_ns=1)
    assert "gateway loop on CPU 0 (SCHED_OTHER, 1 ns timer slack)" in out.lines[0]
    with pytest.raises(ConfigError, match="CPU 4 is not in"):
        gateway_placement(_run_args("--cpu", "4"), out, TWO)


@linux
def test_run_cpu_reaches_the_loop_thread_only():
    from immhil.cli.run import gateway_placement

    cpus = sorted(os.sched_getaffinity(0))
    facts = Facts(tuple(cpus), False, "test")  # SCHED_OTHER: no permission needed
    placement = gateway_placement(_run_args("--cpu", str(cpus[-1])), _Out(), facts)
    assert placement is not None
    got = {}

    def body() -> None:
        with rt.realtime(placement):  # what the loop thread does with LoopOptions.placement
            got["inside"] = sorted(os.sched_getaffinity(0))
            got["process"] = sorted(os.sched_getaffinity(os.getpid()))  # the main thread
        got["after"] = sorted(os.sched_getaffinity(0))

    _in_thread(body)
    assert got == {"inside": [cpus[-1]], "process": cpus, "after": cpus}


# -- probing and applying -----------------------------------------------------------------------


def _in_thread(body) -> None:
    errors: list[BaseException] = []

    def run() -> None:
        try:
            body()
        except BaseException as err:  # re-raised in the test's thread
            errors.append(err)

    t = threading.Thread(target=run)
    t.start()
    t.join(30)
    if errors:
        raise errors[0]


@linux
def test_probe_finds_the_affinity_set_and_leaves_the_policy_alone():
    before = os.sched_getscheduler(0)
    facts = rt.probe()
    assert facts.cpus == tuple(sorted(os.sched_getaffinity(0)))
    assert os.sched_getscheduler(0) == before
    assert facts.fifo or facts.why_not


@linux
def test_placed_applies_affinity_and_timer_slack_and_restores_them():
    cpus = sorted(os.sched_getaffinity(0))
    got = {}

    def body() -> None:
        slack = rt.timer_slack_ns()
        with rt.placed(Side(cpus[-1], OTHER, timer_slack_ns=1)) as notes:
            got["notes"] = notes
            got["inside"] = (sorted(os.sched_getaffinity(0)), rt.timer_slack_ns())
        got["after"] = (sorted(os.sched_getaffinity(0)), rt.timer_slack_ns())
        got["slack"] = slack

    _in_thread(body)
    assert got["notes"] == []
    assert got["inside"] == ([cpus[-1]], 1)
    assert got["after"] == (cpus, got["slack"])


@linux
def test_realtime_places_the_loop_thread_as_decided_and_restores_it():
    facts = rt.probe()
    want = decide(facts).gateway
    got = {}

    def body() -> None:
        before = (os.sched_getscheduler(0), sorted(os.sched_getaffinity(0)))
        with rt.realtime(decide(facts)) as notes:
            got["notes"] = notes
            got["policy"] = os.sched_getscheduler(0)
            got["cpus"] = sorted(os.sched_getaffinity(0))
        got["restored"] = (os.sched_getscheduler(0), sorted(os.sched_getaffinity(0))) == before

    _in_thread(body)
    assert got["notes"] == []
    assert got["policy"] == (os.SCHED_FIFO if want.policy == FIFO else os.SCHED_OTHER)
    assert got["cpus"] == ([want.cpu] if want.cpu is not None else sorted(facts.cpus))
    assert got["restored"]


# -- the fake inverter's receive loop: poll while frames come, then block ----------------------


class _ScriptedBus(can.BusABC):
    """Receives one SYNC, then nothing; records every receive timeout; advances the clock."""

    def __init__(self, clock: list[float], stop: threading.Event, calls: int) -> None:
        super().__init__(channel="scripted")
        self.clock = clock
        self.stop = stop
        self.calls = calls
        self.timeouts: list[float | None] = []

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        pass

    def recv(self, timeout: float | None = None) -> can.Message | None:
        self.timeouts.append(timeout)
        self.clock[0] += 0.1
        if len(self.timeouts) >= self.calls:
            self.stop.set()
        if len(self.timeouts) == 1:
            # a SYNC with a counter byte (0x1019 = 0 asks for none): malformed, no TPDO
            return can.Message(arbitration_id=0x080, is_extended_id=False, data=b"\x01")
        return None

    def _recv_internal(self, timeout: float | None) -> tuple[None, bool]:
        return None, False


@pytest.mark.parametrize(("window", "polls"), [(0.35, 4), (0.0, 0)])
def test_serve_polls_for_the_window_after_a_frame_then_blocks(machine, mold, window, polls):
    from immhil.emulator.inverter import FakeInverter

    clock = [100.0]
    stop = threading.Event()
    bus = _ScriptedBus(clock, stop, calls=8)
    inv = FakeInverter(
        bus, machine, mold, clock=lambda: clock[0], poll_s=0.005, poll_window_s=window
    )
    with inv:
        inv.serve(stop)
    # the loop's 8 receives, then one that finds nothing received before the stop (the drain)
    assert bus.timeouts == [0.005] + [0.0] * polls + [0.005] * (7 - polls) + [0.0]
    assert inv.counters.bad_syncs == 1  # the SYNC was handled (a counter byte: malformed)
    assert math.isinf(inv.pdo.next_due)


def test_a_negative_poll_window_is_refused(machine, mold):
    from immhil.emulator.inverter import FakeInverter

    bus = _ScriptedBus([0.0], threading.Event(), calls=1)
    with pytest.raises(ConfigError):
        FakeInverter(bus, machine, mold, poll_window_s=-1.0)


@pytest.mark.skipif(
    not hasattr(os, "sched_getaffinity") or len(os.sched_getaffinity(0)) < 2,
    reason="needs an affinity set of two CPUs or more",
)
def test_off_the_inverter_keeps_the_thread_and_its_new_threads_off_the_pollers_cpu():
    """The gateway's helper threads (started inside the block) inherit an affinity without
    the CPU the fake inverter polls on; the caller's affinity comes back afterwards; a fake
    inverter that blocks or is not pinned changes nothing."""
    before = os.sched_getaffinity(0)
    cpus = tuple(sorted(before))
    p = decide(Facts(cpus, True), inverter_pace=False)
    assert p.inverter.how == "polls" and p.inverter.cpu == cpus[0]
    seen: list[set[int]] = []
    with rt.off_the_inverter(p) as notes:
        assert notes == []
        inside = os.sched_getaffinity(0)
        th = threading.Thread(target=lambda: seen.append(os.sched_getaffinity(0)))
        th.start()
        th.join()
    assert inside == before - {cpus[0]}
    assert seen == [inside]
    assert os.sched_getaffinity(0) == before
    blocking = decide(Facts(cpus, True), inverter_poll=False)
    assert not blocking.inverter.poll
    with rt.off_the_inverter(blocking):
        assert os.sched_getaffinity(0) == before
    pacing = decide(Facts(cpus, True))
    assert pacing.inverter.how == "paces"
    with rt.off_the_inverter(pacing):
        assert os.sched_getaffinity(0) == before


# -- the pacer ----------------------------------------------------------------------------------


def _fed(times, **kw):
    p = rt.SyncPacer(**kw)
    for t in times:
        p.sync(t)
    return p


def test_the_pacer_sleeps_until_the_lead_before_the_next_sync_then_polls():
    p = _fed([k * 1e-3 for k in range(10)])  # the SYNCs of slots 0..9
    assert p.paced and p.period_s == pytest.approx(1e-3)
    assert p.next_sync == pytest.approx(10e-3)
    assert p.wait(9.1e-3) == pytest.approx(10e-3 - rt.PACE_LEAD_S - 9.1e-3)
    assert p.wait(10e-3 - rt.PACE_LEAD_S + 1e-6) == 0.0  # from the lead on: poll
    assert p.wait(11.5e-3) == 0.0  # a SYNC later than expected: still polling for it


def test_one_late_sync_moves_neither_the_period_nor_the_phase():
    times = [k * 1e-3 for k in range(10)]
    times[8] += 0.45e-3  # sent late: the next one comes on its slot again
    p = _fed(times)
    assert p.period_s == pytest.approx(1e-3)
    assert p.next_sync == pytest.approx(10e-3)


def test_a_master_that_skipped_slots_keeps_the_grid():
    times = [k * 1e-3 for k in range(6)] + [k * 1e-3 for k in range(8, 13)]  # slots 6, 7 lost
    p = _fed(times)
    assert p.paced and p.next_sync == pytest.approx(13e-3)


def test_lockstep_syncs_faster_than_lead_plus_sleep_are_not_paced():
    period = 0.8 * (rt.PACE_LEAD_S + rt.PACE_MIN_SLEEP_S)
    p = _fed([k * period for k in range(20)])
    assert not p.paced and p.wait(20 * period) is None


def test_irregular_syncs_are_not_paced():
    gaps = [1e-3, 3e-3, 1.5e-3, 0.7e-3, 2.2e-3, 1e-3, 4e-3, 0.9e-3, 1.7e-3]
    times = [sum(gaps[:i]) for i in range(len(gaps) + 1)]
    assert not _fed(times).paced


def test_a_sync_late_beyond_the_give_up_makes_the_pacer_wake_on_the_next_frame():
    p = _fed([k * 1e-3 for k in range(10)])
    last_poll = 10e-3 + rt.PACE_GIVE_UP_PERIODS * 1e-3
    assert p.wait(last_poll - 1e-6) == 0.0
    assert p.wait(last_poll + 1e-6) == math.inf and not p.paced  # a master held up
    p.sync(14e-3)  # it sends again on its grid (slots 10-13 skipped)
    p.sync(15e-3)
    assert p.paced and p.next_sync == pytest.approx(16e-3)  # the history was kept


def test_the_pacer_stops_when_the_syncs_stop_and_paces_again_after_a_history():
    p = _fed([k * 1e-3 for k in range(10)])
    gone = 9e-3 + rt.PACE_WAKE_S + 1e-6
    assert p.wait(gone) == math.inf and not p.paced  # stopped: it blocks until a frame
    times = [1.0 + k * 1e-3 for k in range(rt.PACE_HISTORY)]
    for t in times:
        p.sync(t)
    assert not p.paced  # the old SYNCs are not part of the new history
    assert p.mode(times[-1] + 0.5e-3) is rt.PaceMode.WAKE
    p.sync(1.0 + rt.PACE_HISTORY * 1e-3)
    assert p.paced


def test_a_sync_that_came_while_the_pacer_slept_counts_as_early():
    p = _fed([k * 1e-3 for k in range(10)])
    assert p.wait(9.2e-3) > 0
    p.sync(9.3e-3)  # a second producer, or a master that moved its grid
    assert p.early == 1
    p.wait(10.1e-3 - rt.PACE_LEAD_S)  # polling for the next one: what comes now is expected
    p.sync(10.1e-3)
    assert p.early == 1


def test_pacer_arguments_are_checked():
    with pytest.raises(ValueError, match="history"):
        rt.SyncPacer(history=1)
    with pytest.raises(ValueError, match="learn_syncs"):
        rt.SyncPacer(learn_syncs=rt.PACE_HISTORY)


def test_pacing_is_decided_with_two_cpus_and_fifo_and_said_in_the_line():
    p = decide(TWO, inverter_pace=True)
    assert p.inverter == Side(0, FIFO, rt.INVERTER_PRIORITY, poll=True, pace=True)
    assert p.inverter.how == "paces"
    assert "fake inverter paces on CPU 0 (SCHED_FIFO 51)" in p.line()
    assert p.notes == ()


def test_pacing_without_fifo_says_that_load_may_delay_it():
    p = decide(TWO_NO_FIFO, inverter_pace=True)
    assert p.inverter.pace and p.inverter.policy == OTHER
    assert "paces as SCHED_OTHER: ordinary load may delay it" in p.line()


@pytest.mark.parametrize(
    ("facts", "kw", "match"),
    [
        (ONE, {}, "a CPU of its own, not one CPU"),
        (TWO, {"inverter_cpu": 1, "gateway_cpu": 1}, "not the gateway loop's CPU 1"),
        (TWO, {"inverter_poll": False}, "cannot block"),
    ],
)
def test_pacing_is_refused_where_it_cannot_work(facts, kw, match):
    with pytest.raises(ValueError, match=match):
        decide(facts, inverter_pace=True, **kw)


def test_pace_option_of_the_fake_inverter():
    from immhil.emulator.process import add_placement_arguments, placement_of

    ap = argparse.ArgumentParser()
    add_placement_arguments(ap)
    args = ap.parse_args(["--pace"])
    assert placement_of(args, TWO).inverter.pace
    with pytest.raises(ConfigError, match="cannot block"):
        placement_of(ap.parse_args(["--pace", "--block"]), TWO)
    with pytest.raises(ConfigError, match="a CPU of its own"):
        placement_of(args, ONE)
    with pytest.raises(SystemExit):
        ap.parse_args(["--pace", "--no-pace"])
    assert placement_of(ap.parse_args(["--no-pace"]), TWO).inverter.how == "polls"
    assert placement_of(ap.parse_args(["--no-pace"]), ONE).inverter.how == "blocks"


def test_the_fake_inverter_process_passes_pace_on():
    from immhil.gateway.hil import FakeInverterProcess

    assert FakeInverterProcess("local", "d", "p", pace=False).cmd[-1] == "--no-pace"
    assert FakeInverterProcess("local", "d", "p", pace=True).cmd[-1] == "--pace"
    cmd = FakeInverterProcess("local", "d", "p").cmd
    assert "--pace" not in cmd and "--no-pace" not in cmd


def test_until_the_syncs_are_regular_the_pacer_wakes_on_every_frame():
    p = rt.SyncPacer()
    assert p.mode(0.0) is rt.PaceMode.WAKE  # no SYNC yet: it blocks as SCHED_FIFO
    p.sync(0.0)
    assert p.mode(0.5e-3) is rt.PaceMode.WAKE and p.wait(0.5e-3) == math.inf
    for t in (1.3e-3, 1.9e-3, 3.4e-3):  # irregular, as received late on a loaded CPU
        p.sync(t)
    assert p.mode(3.5e-3) is rt.PaceMode.WAKE
    assert p.mode(3.4e-3 + rt.PACE_WAKE_S + 1e-6) is rt.PaceMode.WAKE  # they stopped
    p.sync(1.0)
    p.sync(1.0003)  # fast again, and the old SYNCs forgotten: lockstep
    assert p.mode(1.0004) is rt.PaceMode.FREE


def test_syncs_that_keep_no_pace_are_left_to_the_caller_after_the_learning_syncs():
    """A lockstep master slower than the lead (a loaded machine: SYNCs 0.5-3 ms apart, as they
    are computed) is not woken for as SCHED_FIFO for ever: its fake inverter's work as
    SCHED_FIFO 51 took the pacing CPU from a real-time run beside it."""
    spread = np.array([0.6, 1.4, 2.6, 0.9, 1.9, 3.0, 0.7, 1.2, 2.2]) * 1e-3  # no pace in any 8
    times = np.cumsum(np.resize(spread, rt.PACE_LEARN_SYNCS + 5))
    p = rt.SyncPacer()
    modes = []
    for t in times:
        p.sync(float(t))
        modes.append(p.mode(float(t) + 0.1e-3))
    assert not p.paced
    assert set(modes[: rt.PACE_LEARN_SYNCS - 1]) == {rt.PaceMode.WAKE}  # learning
    assert set(modes[rt.PACE_LEARN_SYNCS - 1 :]) == {rt.PaceMode.FREE}
    assert p.wait(float(times[-1]) + 0.1e-3) is None
    t0 = float(times[-1])
    for k in range(1, rt.PACE_HISTORY + 2):  # the master keeps a pace again: paced at once
        p.sync(t0 + k * 1e-3)
    assert p.paced and p.mode(t0 + (rt.PACE_HISTORY + 1) * 1e-3 + 0.1e-3) is rt.PaceMode.PACED
    p2 = rt.SyncPacer()  # SYNCs that stop and start again are learnt afresh
    for t in times:
        p2.sync(float(t))
    restart = float(times[-1]) + rt.PACE_WAKE_S + 1e-3
    assert p2.mode(restart) is rt.PaceMode.WAKE
    p2.sync(restart)
    assert p2.mode(restart + 0.1e-3) is rt.PaceMode.WAKE


def test_lockstep_syncs_are_left_to_the_caller_from_the_second_one_on():
    p = rt.SyncPacer()
    p.sync(0.0)
    assert p.mode(0.1e-3) is rt.PaceMode.WAKE  # one SYNC tells no pace
    p.sync(0.3e-3)
    assert p.mode(0.4e-3) is rt.PaceMode.FREE


@linux
@pytest.mark.skipif(not rt.probe().fifo, reason="SCHED_FIFO is not permitted here")
def test_background_threads_run_above_ordinary_load_while_the_loop_is_placed():
    ready, done = threading.Event(), threading.Event()
    tid = []

    def worker():
        tid.append(threading.get_native_id())
        ready.set()
        done.wait(10)

    th = threading.Thread(target=worker)
    th.start()
    try:
        ready.wait(10)
        assert os.sched_getscheduler(tid[0]) == os.SCHED_OTHER
        with rt.background_above_load() as notes:
            assert notes == []
            assert os.sched_getscheduler(tid[0]) == os.SCHED_FIFO
            assert os.sched_getparam(tid[0]).sched_priority == rt.BACKGROUND_PRIORITY
            assert os.sched_getscheduler(0) == os.SCHED_OTHER  # not the caller itself
        assert os.sched_getscheduler(tid[0]) == os.SCHED_OTHER
    finally:
        done.set()
        th.join()


def test_only_a_fifo_loop_raises_the_background_threads(monkeypatch):
    raised = []

    @contextlib.contextmanager
    def spy():
        raised.append(True)
        yield []

    monkeypatch.setattr(rt, "background_above_load", spy)
    monkeypatch.setattr(rt, "apply", lambda side: [])
    with rt.realtime(decide(TWO_NO_FIFO)):
        pass
    assert raised == []
    with rt.realtime(decide(TWO)):
        pass
    assert raised == [True]
