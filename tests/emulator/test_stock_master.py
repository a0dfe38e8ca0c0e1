"""A stock canopen master against ``immhil fake-inverter`` out of the box (issue 27).

canopen's own CiA 402 node (``BaseNode402``) with its own SYNC producer (no counter: CiA 301's
default 0x1019 = 0), no set-up of 0x1019 or of the mapping: it reads the PDO configuration,
gets the TPDOs, steps the state machine to OPERATION ENABLED by its RPDO, and its list of
active EMCYs empties when a condition clears (EMCY 0x0000).
"""

from __future__ import annotations

import time

import canopen
import pytest

from immhil.bus.eds import default_devices_dir


@pytest.mark.realtime
def test_a_stock_master_gets_tpdos_and_enables_the_drive(fake_inverter):
    # the drive's own SYNC watchdog (100 ms), as a user runs it
    handle = fake_inverter(seed=0, lockstep=False, record=False)
    net = canopen.Network()
    net.connect(interface="immhil_unix", channel=handle.channel)
    try:
        node = canopen.BaseNode402(1, str(default_devices_dir() / "drive.eds"))
        net.add_node(node)
        node.nmt.wait_for_heartbeat(10)
        node.setup_402_state_machine()  # reads the PDO configuration by SDO
        assert node.sdo[0x1019].raw == 0  # SYNC without counter, out of the box
        net.sync.start(0.005)  # canopen's producer: no counter byte
        node.nmt.state = "OPERATIONAL"
        node.rpdo[1].start(0.005)
        assert node.tpdo[1].wait_for_reception(2) is not None
        assert node.tpdo[2].wait_for_reception(2) is not None
        node.state = "OPERATION ENABLED"
        assert node.state == "OPERATION ENABLED"
        assert node.emcy.active == []
        # a SYNC with a counter byte is not the length 0x1019 = 0 asks for: EMCY 0x8240 ...
        net.send_message(0x080, b"\x05")
        t_end = time.monotonic() + 2.0
        while not node.emcy.log and time.monotonic() < t_end:
            time.sleep(0.01)
        # ... and the next good SYNC ends it: EMCY 0x0000, nothing active
        while len(node.emcy.log) < 2 and time.monotonic() < t_end:
            time.sleep(0.01)
        assert [e.code for e in node.emcy.log] == [0x8240, 0x0000]
        assert node.emcy.active == []
        assert node.state == "OPERATION ENABLED"  # an event, not a fault
        node.state = "SWITCH ON DISABLED"
        assert node.state == "SWITCH ON DISABLED"
    finally:
        net.sync.stop()
        for pdo in node.rpdo.values():
            pdo.stop()
        net.disconnect()
