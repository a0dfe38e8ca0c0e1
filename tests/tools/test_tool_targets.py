"""tools/soak.py and tools/bench_loop.py take the commands' one target group (issue 27):
``--bus``, ``--channel``, ``--devices``, ``--drive-node``, ``--sensor-node``, and start their
fake inverter for the same drive."""

from __future__ import annotations

import pytest

from immhil.bus.eds import resolve_devices_dir
from immhil.bus.target import device_options, target_of
from tools import bench_loop, soak

VENDOR = ["--devices", "vendor", "--drive-node", "5", "--sensor-node", "6"]


@pytest.mark.parametrize("tool", [soak, bench_loop], ids=["soak", "bench_loop"])
def test_the_tools_take_the_target_group(tool):
    args = tool.build_parser().parse_args(["--channel", "/tmp/x", *VENDOR])
    target = target_of(args, bus="local")
    assert (target.drive_node, target.sensor_node) == (5, 6)
    assert target.eds("drive") == resolve_devices_dir("vendor") / "drive.eds"
    assert target.channel_name == "/tmp/x"
    # the options of the fake inverter the tool starts for that drive
    assert device_options(args) == VENDOR


def test_the_defaults_are_immhils_drive_at_nodes_1_and_2():
    args = soak.build_parser().parse_args([])
    target = target_of(args, channel="/tmp/private")
    assert (target.drive_node, target.sensor_node, target.devices_dir) == (1, 2, None)
    assert target.channel_name == "/tmp/private"  # the tool's private channel
    assert device_options(args) == ["--drive-node", "1", "--sensor-node", "2"]
    assert bench_loop.build_parser().parse_args([]).bus is None  # every bus available


def test_bench_loop_refuses_another_bus():
    with pytest.raises(SystemExit):
        bench_loop.main(["--bus", "virtual"])
