"""A user's HIL tests of their own mold and scenario, against immhil's fake inverter.

No conftest and no immhil internals: installing immhil registers the fixtures ``hil_run`` and
``fake_inverter``. Run from this directory (it holds ./configs/): ``python -m pytest -q``.
"""

import can


def test_the_mpc_fills_my_mold_and_holds_the_packing_pressure(hil_run):
    r = hil_run(scenario="short-shot", controller="mpc")
    r.expect(0)  # the cycle completed; a failure shows the trip, the stop cycle, the events
    assert r.completed and r.stop_reason is None
    assert r.metrics["scenario"] == "short-shot"
    pack = r.cycles["phase"] == 1
    assert abs(r.cycles["p_h_bar"][pack][-50:].mean() - 25.0) < 1.0  # held at 25 bar


def test_the_baseline_controller_fills_it_too(hil_run):
    r = hil_run(scenario="short-shot", controller="soa").expect(0)
    assert r.metrics["controller"] == "soa"
    assert r.metrics["fill"]["max_p_overshoot_bar"] < 5.0


def test_lost_sensor_frames_stop_the_machine(hil_run):
    # a shipped fault plan: a burst of 20 lost sensor TPDOs at 0.3 s
    r = hil_run(scenario="form-injection", faults="tpdo-loss")
    r.expect(3, stop_reason="tpdo_loss")  # a safe stop, exit status 3
    assert 300 <= r.stop_cycle <= 320
    assert any(e["kind"] == "trip:tpdo_loss" for e in r.events)  # events.csv says so


def test_my_own_listener_sees_the_drive(fake_inverter):
    drive = fake_inverter(mold="thick-plate")
    with can.Bus(interface="immhil_unix", channel=drive.channel) as bus:
        ids = set()
        for _ in range(200):
            msg = bus.recv(1.0)
            if msg is not None:
                ids.add(msg.arbitration_id)
            if {0x701, 0x702} <= ids:
                break
    assert {0x701, 0x702} <= ids  # the heartbeats of the drive (node 1) and its sensor (node 2)
    assert drive.stop() == 143  # it ended on the SIGTERM by itself
