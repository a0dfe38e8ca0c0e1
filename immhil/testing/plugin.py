"""immhil's pytest plugin: the ``fake_inverter`` and ``hil_run`` fixtures (docs/testing.md).

Registered by installing immhil (``[project.entry-points.pytest11]`` in pyproject.toml), so a
user's test directory needs no conftest. Each fixture starts the fake inverters it needs on
private channels under the test's ``tmp_path`` and stops them at teardown; a fake inverter that
died on its own fails the test.

Real-time runs (``hil_run(..., realtime=True)``) must carry the marker ``realtime``, so that a
CI on a shared machine can leave them out with ``-m "not realtime"``; lockstep runs (the
default) are deterministic on any machine.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pytest

if TYPE_CHECKING:  # imported when a fixture is used: pytest's start-up stays light
    from immhil.testing.hil import FakeInverterHandle, HilResult

REALTIME_MARKER = "realtime"


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers",
        f"{REALTIME_MARKER}: a HIL run paced by the wall clock (immhil's hil_run(realtime=True));"
        ' deselect with -m "not realtime" on a machine that cannot keep 1 kHz',
    )


@pytest.fixture
def fake_inverter(tmp_path: Path) -> Iterator[Callable[..., FakeInverterHandle]]:
    """A factory of fake-inverter processes, each on a private channel of its own.

    ``fake_inverter(machine="default", mold="plate", faults=None, devices=None,
    drive_node=None, sensor_node=None, bus="local", channel=None, lockstep=True, record=True,
    **options)`` returns a :class:`~immhil.testing.hil.FakeInverterHandle`: ``channel`` (for
    ``can.Bus(interface="immhil_unix", channel=...)``), ``bus`` (what ``--bus`` takes),
    ``record`` (None with ``record=False``), ``fault_log``, ``process`` (the raw process, for
    a test that signals it itself), ``stop() -> exit status``. Options are ``immhil
    fake-inverter``'s (``seed=3``, ``sync_timeout_ms=100``, ``pace=True``); for lockstep the
    SYNC watchdog is relaxed and the fake inverter does not pace unless given
    (``lockstep=False`` keeps the drive's default and the default placement). Every one still
    running is stopped at teardown; one that died on its own (not by its ``stop()``) fails the
    test.
    """
    from immhil.testing.hil import start_fake_inverter

    made: list[FakeInverterHandle] = []

    def start(**kw: Any) -> FakeInverterHandle:
        handle = start_fake_inverter(tmp_path / f"fake-inverter-{len(made)}", **kw)
        made.append(handle)
        return handle

    yield start
    died = []
    for handle in made:
        try:
            handle.check()
        except AssertionError as err:
            died.append(str(err))
        handle.stop()
    if died:
        pytest.fail("; ".join(died), pytrace=False)


@pytest.fixture
def hil_run(request: pytest.FixtureRequest, tmp_path: Path) -> Callable[..., HilResult]:
    """Run the gateway against a fake inverter of its own, as ``immhil run`` does.

    ``hil_run(scenario=..., controller="mpc", machine="default", mold=None, faults=None,
    safety=None, devices=None, drive_node=None, sensor_node=None, realtime=False,
    **run_options)`` returns a :class:`~immhil.testing.hil.HilResult`. Names and paths are
    looked up as the CLI looks them up (shipped names, ``./configs/<kind>/``, a path). ``mold``
    is the fake inverter's (default: the scenario's), ``faults`` its fault plan;
    ``run_options`` are further options of ``immhil run`` (``node_timeout=5``). The run
    directory is under the test's ``tmp_path`` (``result.out``).
    """
    from immhil.testing.hil import run_gateway, start_fake_inverter

    runs = {"n": 0}

    def run(
        scenario: str,
        controller: str = "mpc",
        machine: str = "default",
        mold: str | None = None,
        faults: str | None = None,
        safety: str | None = None,
        devices: str | None = None,
        drive_node: int | None = None,
        sensor_node: int | None = None,
        realtime: bool = False,
        **run_options: Any,
    ) -> HilResult:
        if realtime and request.node.get_closest_marker(REALTIME_MARKER) is None:
            pytest.fail(
                "hil_run(realtime=True) needs the test marked @pytest.mark.realtime (so a CI "
                'can leave real-time runs out with -m "not realtime")',
                pytrace=False,
            )
        if mold is None:
            from immhil.config import load_scenario

            mold = load_scenario(scenario).mold or "plate"
        root = tmp_path / f"hil-{runs['n']}"
        runs["n"] += 1
        # a real-time run without the record: a CSV row per SYNC costs the fake inverter time
        # its 1 ms answers need on a shared machine (a lockstep run has the time)
        fake = start_fake_inverter(
            root, machine=machine, mold=mold, faults=faults, devices=devices,
            drive_node=drive_node, sensor_node=sensor_node, lockstep=not realtime,
            record=not realtime,
        )  # fmt: skip
        return run_gateway(
            fake, root / "run", scenario=scenario, controller=controller, machine=machine,
            safety=safety, devices=devices, drive_node=drive_node, sensor_node=sensor_node,
            realtime=realtime, **run_options,
        )  # fmt: skip

    return run
