"""Spies on the gateway's buses during a lockstep HIL run (tests of the frame log and of the
bus as third-party listeners see it)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import yaml


class BusSpy:
    """Wraps a bus's ``send`` and ``recv``: what it really sent and received (error frames
    apart), with an optional callback after each send."""

    def __init__(self, bus: Any, after_send: Callable[[Any], None] | None = None) -> None:
        self.sent: list[tuple[int, bytes]] = []
        self.received: list[tuple[int, bytes]] = []
        send, recv = bus.send, bus.recv

        def spy_send(msg: Any, timeout: float | None = None) -> None:
            send(msg, timeout)
            self.sent.append((msg.arbitration_id, bytes(msg.data)))
            if after_send is not None:
                after_send(msg)

        def spy_recv(timeout: float | None = None) -> Any:
            msg = recv(timeout)
            if msg is not None and not msg.is_error_frame:
                self.received.append((msg.arbitration_id, bytes(msg.data)))
            return msg

        bus.send, bus.recv = spy_send, spy_recv


def spied_lockstep_run(
    chan: str, out_dir: Any, scenario: str, after_send: Callable[[Any], None] | None = None
) -> tuple[dict, dict[str, BusSpy]]:
    """One lockstep HIL run (fake-inverter process on ``chan``, seed 3, MPC) with ``out_dir``,
    the gateway's service and cyclic buses spied on (``after_send`` on the cyclic one). The
    fake inverter's record is in ``out_dir`` + ``-fake-inverter``, a sibling.

    Returns the metrics and the spies ``{"service": ..., "cyclic": ...}``.
    """
    from immhil.bus.busconfig import load_bus
    from immhil.bus.target import Target
    from immhil.config import load_machine, load_scenario
    from immhil.control.factory import build_controller
    from immhil.gateway import bringup
    from immhil.gateway.hil import run_hil
    from immhil.gateway.loop import LoopOptions
    from immhil.gateway.session import Session
    from immhil.testing.hil import start_fake_inverter

    machine, sc, cfg = load_machine("default"), load_scenario(scenario), load_bus("local")
    spies: dict[str, BusSpy] = {}
    real_gateway = bringup.Gateway

    def spied_gateway(service: Any, cyclic: Any, *args: Any, **kw: Any) -> Any:
        spies["service"], spies["cyclic"] = BusSpy(service), BusSpy(cyclic, after_send)
        return real_gateway(service, cyclic, *args, **kw)  # the spies patched them in place

    out_dir = Path(out_dir)
    fake = start_fake_inverter(
        out_dir.with_name(out_dir.name + "-fake-inverter"), mold=sc.mold, channel=chan, seed=3
    )
    try:
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(bringup, "Gateway", spied_gateway)
            session = Session(
                Target(cfg, channel=chan), machine, log_dir=out_dir,
                check_alive=fake.process.check_alive,
            )  # fmt: skip
            m = run_hil(
                session, sc, build_controller("mpc", machine, sc), LoopOptions(lockstep=True)
            )
    finally:
        fake.stop()
    return m, spies


def assert_causal_order(frames: list[Any], codec: Any) -> int:
    """Every TPDO after the SYNC it echoes, every SDO response (0x581/0x582) after its request
    (0x601/0x602; one outstanding per node), timestamps non-decreasing; returns the SYNCs."""
    tpdo_ids = (codec.drive_tpdo1_id, codec.drive_tpdo2_id, codec.sensor_tpdo_id)
    last_sync: dict[int, int] = {}  # SYNC counter -> number of the latest SYNC with it
    n_sync = 0
    outstanding = {1: 0, 2: 0}
    for f in frames:
        aid = f.arbitration_id
        if f.is_error_frame:
            continue
        if aid == codec.sync_id:
            n_sync += 1
            last_sync[codec.decode_sync(bytes(f.data))] = n_sync
        elif aid in tpdo_ids:
            echo = bytes(f.data)[-1]
            assert echo in last_sync, f"TPDO 0x{aid:03X} before the SYNC {echo} it echoes"
            # a TPDO before its SYNC would echo the counter of the previous round
            assert n_sync - last_sync[echo] < codec.sync_overflow // 2, "TPDO before its SYNC"
        elif aid in (0x601, 0x602):
            assert outstanding[aid - 0x600] == 0, "a second SDO request before the response"
            outstanding[aid - 0x600] = 1
        elif aid in (0x581, 0x582):
            assert outstanding[aid - 0x580] == 1, "an SDO response before its request"
            outstanding[aid - 0x580] = 0
    ts = [f.timestamp for f in frames]
    assert all(a <= b for a, b in zip(ts, ts[1:], strict=False))
    return n_sync


def wait_until(predicate: Callable[[], bool], timeout: float = 3.0) -> bool:
    """Poll ``predicate`` until it is true or ``timeout`` passes; return its last value."""
    import time

    end = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > end:
            return predicate()
        time.sleep(0.002)
    return True


LONG_PACK_S = 20.0
"""Packing time of the scenario that tests interrupt mid-run: lockstep runs the 2761 cycles of
form-injection in under a second, faster than cycles.csv is flushed (0.2 s) and read here,
so a test could find the run already over when it acts."""


def long_scenario(tmp_path: Path, scenario: str = "form-injection") -> str:
    """``scenario`` with LONG_PACK_S s of packing (21 000 cycles of
    form-injection), as a file in ``tmp_path``; its path."""
    src = Path(__file__).resolve().parents[1] / "configs" / "scenarios" / f"{scenario}.yaml"
    sc = yaml.safe_load(src.read_text())
    sc["name"] = f"{scenario}-long"
    sc["packing_profile"] = [[0.0, 30.0], [LONG_PACK_S, 30.0]]
    path = tmp_path / "long.yaml"
    path.write_text(yaml.safe_dump(sc))
    return str(path)


class Wrapped:
    """A controller that is ``inner`` but for its ``step`` (the tests' faulty controllers):
    ``logic``, ``last``, ``phase``, ``warm_up`` and ``predicted_p_h`` are the inner one's."""

    def __init__(self, inner: Any, name: str | None = None) -> None:
        self.inner = inner
        self.name = inner.name if name is None else name
        self.logic = inner.logic

    @property
    def last(self) -> Any:
        return self.inner.last

    @property
    def phase(self) -> Any:
        return self.inner.phase

    def warm_up(self) -> None:
        self.inner.warm_up()

    def predicted_p_h(self) -> float:
        return self.inner.predicted_p_h()

    def step(self, m: Any) -> float:
        return self.inner.step(m)


def placement_of(lockstep: bool) -> Any:
    """The placement ``immhil run`` decides for a real-time run (the loop thread SCHED_FIFO on
    a CPU of its own where it can be, :func:`immhil.rt.decide`); None in lockstep. An
    in-process real-time run without it ran its loop as SCHED_OTHER, and the rest of the
    suite running beside it held the loop 1-10 ms in many cycles (safe stops)."""
    from immhil.rt import decide, probe

    return None if lockstep else decide(probe())
