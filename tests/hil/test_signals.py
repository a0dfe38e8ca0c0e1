"""immhil.signals: the stop request keeps the first signal in the order the signals arrived."""

from __future__ import annotations

import os
import signal
import threading
import time

import numpy as np

from immhil.signals import stop_on_signals


def _in_a_long_c_call(sigs: list[int]) -> None:
    """The signals sent to this process 3 ms apart by another thread while the main thread
    is in one C call of about 0.65 s here (no Python handler can run before it returns)."""
    a = np.random.default_rng(0).random((1800, 1800))
    started = threading.Event()

    def send() -> None:
        started.wait()
        time.sleep(0.05)  # the main thread is inside the C call by now
        for s in sigs:
            os.kill(os.getpid(), s)
            time.sleep(0.003)

    t = threading.Thread(target=send)
    t.start()
    started.set()
    np.linalg.matrix_power(a, 40)  # 0.65 s of BLAS: the signals stay pending until it returns
    t.join()


def test_the_first_signal_is_the_first_to_arrive_not_the_lowest_number() -> None:
    """CPython runs the handlers of signals pending together in the order of their numbers
    (SIGINT = 2 before SIGTERM = 15): CI saw SIGTERM, SIGINT, SIGTERM end a run with the
    status of SIGINT. The stop keeps SIGTERM, which came first. (The second SIGTERM, pending
    with the first, runs no handler of its own: two handler calls.)"""
    before = signal.getsignal(signal.SIGINT)
    with stop_on_signals() as stop:
        _in_a_long_c_call([signal.SIGTERM, signal.SIGINT, signal.SIGTERM])
        deadline = time.monotonic() + 5
        while stop.count < 2 and time.monotonic() < deadline:
            time.sleep(0.01)  # the handlers run here, in the main thread
        assert stop.count == 2
        assert stop.name == "SIGTERM" and stop.exit_status == 143
    assert signal.getsignal(signal.SIGINT) is before  # restored
    assert signal.set_wakeup_fd(-1) == -1  # and no wakeup fd left behind


def test_a_single_signal_and_one_raised_by_code_are_recorded() -> None:
    with stop_on_signals() as stop:
        os.kill(os.getpid(), signal.SIGINT)
        deadline = time.monotonic() + 5
        while not stop.is_set() and time.monotonic() < deadline:
            time.sleep(0.01)
        assert stop.name == "SIGINT" and stop.exit_status == 130
    with stop_on_signals() as stop:
        signal.raise_signal(signal.SIGTERM)
        time.sleep(0.01)
        assert stop.name == "SIGTERM" and stop.count == 1
