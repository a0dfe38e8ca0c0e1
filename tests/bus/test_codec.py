"""Tests of the frame codec (immhil.bus.codec)."""

from __future__ import annotations

import contextlib
import math
import re
import shutil
import struct
from pathlib import Path

import canopen
import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from immhil.bus.codec import (
    SENSOR_POSITION_ERROR,
    SENSOR_POSITION_OVERRANGE,
    SENSOR_PRESSURE_ERROR,
    SENSOR_PRESSURE_OVERRANGE,
    FrameCodec,
)
from immhil.bus.eds import (
    PdoMappingError,
    default_devices_dir,
    load_device,
)
from immhil.errors import ConfigError, FrameError
from immhil.units import BAR, MM, RPM, UM

DEVICES = default_devices_dir()
RATED = 220.0
Q_X = 1 * UM  # position quantum, m
Q_P = 0.01 * BAR  # pressure quantum, Pa
Q_N = 0.01 * RPM  # speed quantum, rev/s
Q_TAU = 0.001 * RATED  # torque quantum (0.1 % of rated), Nm

CODEC = FrameCodec.from_devices()  # module level: hypothesis tests share it (it is immutable)


def _close(a: float, b: float, tol: float) -> bool:
    return abs(a - b) <= tol * (1 + 1e-9) + 1e-12 * abs(b)


# -- identity and resolution --------------------------------------------------------------------


def test_cob_ids_and_lengths() -> None:
    c = CODEC
    assert (c.sync_id, c.rpdo_id, c.drive_tpdo1_id, c.drive_tpdo2_id, c.sensor_tpdo_id) == (
        0x080,
        0x201,
        0x181,
        0x281,
        0x182,
    )
    assert {f.name: f.length for f in c.frames.values()} == {
        "sync": 1,
        "setpoint": 7,
        "drive_tpdo1": 7,
        "drive_tpdo2": 7,
        "sensor": 8,
    }
    assert c.sync_overflow == 240


def test_node_ids_move_the_cob_ids() -> None:
    c = FrameCodec.from_devices(drive_node=5, sensor_node=9)
    assert (c.rpdo_id, c.drive_tpdo1_id, c.drive_tpdo2_id, c.sensor_tpdo_id) == (
        0x205,
        0x185,
        0x285,
        0x189,
    )
    assert c.sync_id == 0x080


def test_resolution_is_at_least_the_required_one() -> None:
    scales = {f.name: f.si_per_raw for frame in CODEC.frames.values() for f in frame.fields}
    assert scales["x_s"] <= 1 * UM * (1 + 1e-12)
    assert scales["p_h"] <= 0.01 * BAR * (1 + 1e-12)
    assert scales["n_p"] <= 0.01 * RPM * (1 + 1e-12)
    assert scales["n_p_d"] <= 0.01 * RPM * (1 + 1e-12)
    assert scales["n_p_demand"] <= 0.01 * RPM * (1 + 1e-12)
    assert scales["tau_el"] <= 0.001 * RATED * (1 + 1e-12)


def test_rated_torque_scales_the_torque_field() -> None:
    c = FrameCodec.from_devices(rated_torque_Nm=100.0)
    tau, _, _ = c.decode_drive_tpdo2(c.encode_drive_tpdo2(50.0, 0.0, 0))
    assert tau == pytest.approx(50.0)
    assert struct.unpack_from("<h", c.encode_drive_tpdo2(50.0, 0.0, 0))[0] == 500  # 50 %
    with pytest.raises(ConfigError, match="rated torque"):
        FrameCodec.from_devices(rated_torque_Nm=0.0)


# -- round trips --------------------------------------------------------------------------------

positions = st.floats(-20 * MM, 400 * MM, allow_nan=False)
pressures = st.floats(0.0, 400 * BAR, allow_nan=False)
speeds = st.floats(-6000 * RPM, 6000 * RPM, allow_nan=False)
torques = st.floats(-3 * RATED, 3 * RATED, allow_nan=False)
counters = st.integers(0, 255)
words = st.integers(0, 0xFFFF)


@given(n=speeds, controlword=words, counter=counters)
def test_setpoint_round_trip(n: float, controlword: int, counter: int) -> None:
    data = CODEC.encode_setpoint(n, controlword, counter)
    assert len(data) == 7
    n2, cw2, c2 = CODEC.decode_setpoint(data)
    assert _close(n2, n, Q_N / 2) and (cw2, c2) == (controlword, counter)


@given(statusword=words, n=speeds, counter=counters)
def test_drive_tpdo1_round_trip(statusword: int, n: float, counter: int) -> None:
    sw2, n2, c2 = CODEC.decode_drive_tpdo1(CODEC.encode_drive_tpdo1(statusword, n, counter))
    assert _close(n2, n, Q_N / 2) and (sw2, c2) == (statusword, counter)


@given(tau=torques, n=speeds, counter=counters)
def test_drive_tpdo2_round_trip(tau: float, n: float, counter: int) -> None:
    tau2, n2, c2 = CODEC.decode_drive_tpdo2(CODEC.encode_drive_tpdo2(tau, n, counter))
    assert _close(tau2, tau, Q_TAU / 2) and _close(n2, n, Q_N / 2) and c2 == counter


@given(x=positions, p=pressures, status=st.integers(0, 3), counter=counters)
def test_sensor_round_trip(x: float, p: float, status: int, counter: int) -> None:
    x2, p2, s2, c2 = CODEC.decode_sensor(CODEC.encode_sensor(x, p, status, counter))
    assert _close(x2, x, Q_X / 2) and _close(p2, p, Q_P / 2)
    assert (s2, c2) == (status, counter)


@given(x=positions, p=pressures, n=speeds, tau=torques)
def test_quantize_measurement_is_encode_decode_and_idempotent(
    x: float, p: float, n: float, tau: float
) -> None:
    q = CODEC.quantize_measurement(x, p, n, tau)
    assert q[:2] == CODEC.decode_sensor(CODEC.encode_sensor(x, p, 0, 0))[:2]
    assert q[2] == CODEC.decode_drive_tpdo1(CODEC.encode_drive_tpdo1(0, n, 0))[1]
    assert q[3] == CODEC.decode_drive_tpdo2(CODEC.encode_drive_tpdo2(tau, 0.0, 0))[0]
    assert CODEC.quantize_measurement(*q) == q


def test_rounding_is_half_to_even() -> None:
    raw = [
        struct.unpack_from("<i", CODEC.encode_sensor(k * UM, 0.0, 0, 0))[0]
        for k in (0.5, 1.5, 2.5, 3.5, -0.5, -1.5)
    ]
    assert raw == [0, 2, 2, 4, 0, -2]


def test_decoded_values_are_exact_decimal_multiples() -> None:
    x, p, _, _ = CODEC.decode_sensor(CODEC.encode_sensor(0.4, 45.67 * BAR, 0, 0))
    assert x == 0.4 and p == 4567000.0
    _, n, _ = CODEC.decode_drive_tpdo1(CODEC.encode_drive_tpdo1(0, 1500 * RPM, 0))
    assert n == 25.0


# -- saturation, overrange, invalid values ------------------------------------------------------


def test_speed_and_torque_saturate() -> None:
    big = 1e12
    n_max = (2**31 - 1) * Q_N
    for value, expected in ((big, n_max), (-big, -(2**31) * Q_N), (math.inf, n_max)):
        n, _, _ = CODEC.decode_setpoint(CODEC.encode_setpoint(value, 0, 0))
        assert n == pytest.approx(expected, rel=1e-12)
    tau, _, _ = CODEC.decode_drive_tpdo2(CODEC.encode_drive_tpdo2(1e9, 0.0, 0))
    assert tau == pytest.approx(32767 * Q_TAU)
    tau, _, _ = CODEC.decode_drive_tpdo2(CODEC.encode_drive_tpdo2(-math.inf, 0.0, 0))
    assert tau == pytest.approx(-32768 * Q_TAU)


@pytest.mark.parametrize(
    ("x", "p", "x_expected", "p_expected", "bits"),
    [
        (0.1, 50 * BAR, 0.1, 50 * BAR, 0),
        (0.4, 400 * BAR, 0.4, 400 * BAR, 0),  # exactly at the range ends: no overrange
        (0.5, 50 * BAR, 0.4, 50 * BAR, SENSOR_POSITION_OVERRANGE),
        (-1.0, 50 * BAR, -0.02, 50 * BAR, SENSOR_POSITION_OVERRANGE),
        (0.1, 401 * BAR, 0.1, 400 * BAR, SENSOR_PRESSURE_OVERRANGE),
        (0.1, -1.0, 0.1, 0.0, SENSOR_PRESSURE_OVERRANGE),
        (math.inf, -math.inf, 0.4, 0.0, SENSOR_POSITION_OVERRANGE | SENSOR_PRESSURE_OVERRANGE),
    ],
)
def test_sensor_saturates_and_sets_overrange_bits(
    x: float, p: float, x_expected: float, p_expected: float, bits: int
) -> None:
    for given_status in (0, SENSOR_POSITION_ERROR | SENSOR_PRESSURE_ERROR):
        x2, p2, status, _ = CODEC.decode_sensor(CODEC.encode_sensor(x, p, given_status, 1))
        assert x2 == pytest.approx(x_expected) and p2 == pytest.approx(p_expected)
        assert status == given_status | bits


@pytest.mark.parametrize(
    "call",
    [
        lambda c: c.encode_setpoint(math.nan, 0, 0),
        lambda c: c.encode_setpoint(0.0, 0x10000, 0),
        lambda c: c.encode_setpoint(0.0, -1, 0),
        lambda c: c.encode_setpoint(0.0, 0, 256),
        lambda c: c.encode_setpoint(0.0, 0, 1.0),
        lambda c: c.encode_drive_tpdo1(0x10000, 0.0, 0),
        lambda c: c.encode_drive_tpdo2(math.nan, 0.0, 0),
        lambda c: c.encode_drive_tpdo2(0.0, 0.0, -1),
        lambda c: c.encode_sensor(math.nan, 0.0, 0, 0),
        lambda c: c.encode_sensor(0.0, math.nan, 0, 0),
        lambda c: c.encode_sensor(0.0, 0.0, 0x100, 0),
        lambda c: c.encode_sync(0),
        lambda c: c.encode_sync(241),
    ],
)
def test_invalid_values_raise_frame_error(call) -> None:
    with pytest.raises(FrameError):
        call(CODEC)


# -- SYNC ---------------------------------------------------------------------------------------


def test_sync_counter() -> None:
    assert CODEC.encode_sync(1) == b"\x01"
    assert CODEC.decode_sync(CODEC.encode_sync(240)) == 240
    assert CODEC.next_sync_counter(239) == 240
    assert CODEC.next_sync_counter(240) == 1
    seq = [1]
    for _ in range(480):
        seq.append(CODEC.next_sync_counter(seq[-1]))
    assert min(seq) == 1 and max(seq) == 240 and seq[240] == 1
    for bad in (b"\x00", b"\xf1"):
        with pytest.raises(FrameError, match="counter"):
            CODEC.decode_sync(bad)


# -- malformed frames ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("cob_id", "length"),
    [(0x080, 1), (0x201, 7), (0x181, 7), (0x281, 7), (0x182, 8)],
)
def test_wrong_dlc_raises_frame_error_with_cob_id_and_lengths(cob_id: int, length: int) -> None:
    for wrong in (0, length - 1, length + 1):
        with pytest.raises(FrameError) as info:
            CODEC.decode(cob_id, bytes(wrong))
        text = str(info.value)
        assert f"0x{cob_id:03X}" in text and str(wrong) in text and str(length) in text


def test_unknown_id_raises_frame_error() -> None:
    with pytest.raises(FrameError, match="0x123"):
        CODEC.decode(0x123, bytes(8))


def test_decode_dispatches_by_id() -> None:
    assert CODEC.decode(0x080, b"\x05") == 5
    assert CODEC.decode(0x201, CODEC.encode_setpoint(10.0, 0x0F, 7)) == pytest.approx(
        (10.0, 0x0F, 7)
    )
    assert CODEC.decode(0x182, CODEC.encode_sensor(0.1, 40 * BAR, 0, 3)) == pytest.approx(
        (0.1, 40 * BAR, 0, 3)
    )


KNOWN_IDS = [0x080, 0x201, 0x181, 0x281, 0x182]


@settings(max_examples=500)
@given(
    arbitration_id=st.one_of(st.sampled_from(KNOWN_IDS), st.integers(-1, 2**29)),
    data=st.binary(max_size=16),
)
def test_decode_raises_only_frame_error(arbitration_id: int, data: bytes) -> None:
    with contextlib.suppress(FrameError):
        CODEC.decode(arbitration_id, data)


# -- agreement with the DBC and the EDS ---------------------------------------------------------

DBC = cantools.database.load_file(str(DEVICES / "immhil.dbc"))
# DBC signal -> (codec output position, SI per DBC unit)
DBC_SIGNALS = {
    0x201: (
        "decode_setpoint",
        {"target_velocity": (0, RPM), "controlword": (1, 1), "setpoint_counter": (2, 1)},
    ),
    0x181: (
        "decode_drive_tpdo1",
        {"statusword": (0, 1), "velocity_actual_value": (1, RPM), "sync_counter_echo": (2, 1)},
    ),
    0x281: (
        "decode_drive_tpdo2",
        {
            "torque_actual_value": (0, RATED / 100),
            "velocity_demand_value": (1, RPM),
            "sync_counter_echo": (2, 1),
        },
    ),
    0x182: (
        "decode_sensor",
        {
            "screw_position": (0, UM),
            "hydraulic_pressure": (1, BAR),
            "sensor_status": (2, 1),
            "sync_counter_echo": (3, 1),
        },
    ),
}


@pytest.mark.parametrize("cob_id", sorted(DBC_SIGNALS))
@settings(max_examples=200)
@given(seed=st.randoms(use_true_random=False))
def test_codec_agrees_with_cantools_on_the_dbc(cob_id: int, seed) -> None:
    method, signals = DBC_SIGNALS[cob_id]
    message = DBC.get_message_by_frame_id(cob_id)
    data = bytes(seed.getrandbits(8) for _ in range(message.length))
    physical = message.decode(data, decode_choices=False, scaling=True)
    ours = getattr(CODEC, method)(data)
    assert set(physical) == set(signals)
    for name, (position, si_per_unit) in signals.items():
        assert ours[position] == pytest.approx(physical[name] * si_per_unit, rel=1e-12, abs=1e-12)


def test_codec_encoding_agrees_with_cantools() -> None:
    msg = DBC.get_message_by_frame_id(0x182)
    data = CODEC.encode_sensor(0.123456, 45.67 * BAR, SENSOR_PRESSURE_ERROR, 17)
    assert msg.decode(data) == pytest.approx(
        {"screw_position": 123456, "hydraulic_pressure": 45.67, "sensor_status": 2,
         "sync_counter_echo": 17}
    )  # fmt: skip
    sync = DBC.get_message_by_frame_id(0x080)
    assert sync.decode(CODEC.encode_sync(42)) == {"sync_counter": 42}


@pytest.fixture(scope="module")
def canopen_pdos() -> dict[int, object]:
    """canopen's own reading of the PDO maps of both EDS files, by COB-ID."""
    network = canopen.Network()
    maps = {}
    for name, node_id in (("drive", 1), ("sensor", 2)):
        node = network.add_node(canopen.RemoteNode(node_id, str(DEVICES / f"{name}.eds")))
        node.tpdo.read(from_od=True)
        node.rpdo.read(from_od=True)
        for pdo_map in (*node.tpdo.map.values(), *node.rpdo.map.values()):
            if pdo_map.cob_id is not None and pdo_map.enabled:
                maps[pdo_map.cob_id] = pdo_map
    return maps


def test_codec_layouts_match_the_eds_pdo_mapping(canopen_pdos: dict[int, object]) -> None:
    for frame in CODEC.frames.values():
        if frame.name == "sync":
            continue
        pdo_map = canopen_pdos[frame.cob_id]
        expected = [(v.index, v.subindex, v.offset, v.length) for v in pdo_map.map]
        ours = sorted(
            (f.entry.index, f.entry.subindex, f.entry.offset_bits, f.entry.bits)
            for f in frame.fields
        )
        assert ours == sorted(expected), frame.name
        assert frame.length * 8 == pdo_map.length
        assert frame.layout.size == frame.length
        # the struct's fields sit at the mapped offsets
        fmt = frame.layout.format
        starts = [struct.calcsize(fmt[: 1 + i]) for i in range(len(fmt) - 1)]
        assert starts == sorted(o // 8 for _, _, o, _ in expected)


def _copy_devices(tmp_path: Path) -> None:
    """The EDS files and their units files (immhil.bus.eds.UNITS_SUFFIX) into ``tmp_path``."""
    for name in ("drive.eds", "sensor.eds", "drive.units.yaml", "sensor.units.yaml"):
        shutil.copy(DEVICES / name, tmp_path / name)


def test_codec_follows_a_reordered_mapping(tmp_path: Path) -> None:
    _copy_devices(tmp_path)
    sensor = tmp_path / "sensor.eds"
    text = sensor.read_text()
    text = text.replace("DefaultValue=0x21000020", "DefaultValue=PLACEHOLDER")
    text = text.replace("DefaultValue=0x21010010", "DefaultValue=0x21000020")
    text = text.replace("DefaultValue=PLACEHOLDER", "DefaultValue=0x21010010")
    sensor.write_text(text)
    c = FrameCodec.from_devices(tmp_path)
    data = c.encode_sensor(0.1, 50 * BAR, 0, 3)
    assert data == struct.pack("<HiBB", 5000, 100000, 0, 3)
    assert c.decode_sensor(data) == pytest.approx((0.1, 50 * BAR, 0, 3))


def _edit(tmp_path: Path, name: str, old: str, new: str) -> None:
    _copy_devices(tmp_path)
    path = tmp_path / name
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new, 1))


def test_mapping_without_a_needed_object_is_a_config_error(tmp_path: Path) -> None:
    # TPDO1 of the drive maps the torque instead of the speed
    _edit(tmp_path, "drive.eds", "DefaultValue=0x606C0020", "DefaultValue=0x606B0020")
    with pytest.raises(ConfigError, match="must map exactly") as info:
        FrameCodec.from_devices(tmp_path)
    assert "drive.eds" in str(info.value)


def test_unknown_unit_is_a_config_error(tmp_path: Path) -> None:
    _edit(tmp_path, "sensor.units.yaml", "unit: bar", "unit: psi")
    with pytest.raises(ConfigError, match="psi"):
        FrameCodec.from_devices(tmp_path)


def test_missing_device_file_is_a_config_error(tmp_path: Path) -> None:
    shutil.copy(DEVICES / "drive.eds", tmp_path / "drive.eds")
    with pytest.raises(ConfigError, match=re.escape("sensor.eds")):
        FrameCodec.from_devices(tmp_path)


# -- compiled PDOs and codecs from a chosen mapping ----------------------------------------------


def test_cyclic_frames_are_compiled_pdo_layouts() -> None:
    for name, frame in CODEC.layouts.items():
        assert frame.pdo is not None and frame.layout is frame.pdo.packer, name
        assert frame.has_echo
    drive = load_device(DEVICES / "drive.eds", 1)
    tpdo1 = drive.pdo("TPDO1")
    assert tpdo1.mapping == (0x60410010, 0x606C0020, 0x20100008)
    data = tpdo1.pack(0x1237, -150000, 7)
    assert data == CODEC.encode_drive_tpdo1(0x1237, -1500.0 * RPM, 7)
    assert tpdo1.unpack(data) == (0x1237, -150000, 7)
    with pytest.raises(FrameError, match="0x181"):
        tpdo1.unpack(data[:-1])
    with pytest.raises(FrameError):
        tpdo1.pack(0x10000, 0, 0)


def test_codec_from_a_chosen_mapping_without_echo() -> None:
    """What a gateway does for a drive without SYNC counter echo: its own mapping."""
    codec = FrameCodec.from_devices(
        mappings={
            "setpoint": (0x60FF0020, 0x60400010),
            "drive_tpdo1": (0x606C0020, 0x60410010),
            "drive_tpdo2": (0x606B0020, 0x60770010),
        }
    )
    assert not codec.layouts["setpoint"].has_echo and codec.layouts["sensor"].has_echo
    data = codec.encode_setpoint(-1500.0 * RPM, 0x0F, 99)  # the counter has no field
    assert data == struct.pack("<iH", -150000, 0x0F)
    assert codec.decode_setpoint(data) == pytest.approx((-1500.0 * RPM, 0x0F, None))
    status, n, echo = codec.decode_drive_tpdo1(struct.pack("<iH", 150000, 0x1237))
    assert (status, echo) == (0x1237, None) and n == pytest.approx(1500.0 * RPM)
    assert codec.decode_drive_tpdo2(codec.encode_drive_tpdo2(22.0, 0.0, 5))[2] is None
    assert codec.frames[0x201].length == 6
    # the same codec from compiled layouts (a mapping from anywhere)
    drive = load_device(DEVICES / "drive.eds", 1)
    sensor = load_device(DEVICES / "sensor.eds", 2)
    again = FrameCodec.from_layouts(
        {
            "setpoint": drive.layout("RPDO1", (0x60FF0020, 0x60400010)),
            "drive_tpdo1": drive.layout("TPDO1", (0x606C0020, 0x60410010)),
            "drive_tpdo2": drive.layout("TPDO2", (0x606B0020, 0x60770010)),
            "sensor": sensor.pdo("TPDO1"),
        },
        rated_torque_Nm=RATED,
    )
    assert again.encode_setpoint(-1500.0 * RPM, 0x0F, 99) == data


def test_codec_mapping_errors() -> None:
    with pytest.raises(ConfigError, match="must map exactly"):
        FrameCodec.from_devices(mappings={"drive_tpdo1": (0x60410010, 0x60610008)})
    with pytest.raises(ConfigError, match="unknown frames"):
        FrameCodec.from_devices(mappings={"tpdo9": (0x60410010,)})
    with pytest.raises(PdoMappingError):
        FrameCodec.from_devices(mappings={"drive_tpdo1": (0x60410010, 0x60760020)})


def test_sync_without_counter() -> None:
    drive = load_device(DEVICES / "drive.eds", 1)
    sensor = load_device(DEVICES / "sensor.eds", 2)
    layouts = {
        "setpoint": drive.pdo("RPDO1"),
        "drive_tpdo1": drive.pdo("TPDO1"),
        "drive_tpdo2": drive.pdo("TPDO2"),
        "sensor": sensor.pdo("TPDO1"),
    }
    codec = FrameCodec.from_layouts(layouts, sync_overflow=0)
    assert codec.encode_sync(17) == b"" and codec.decode_sync(b"") is None
    assert codec.frames[0x080].length == 0
    assert codec.next_sync_counter(240) == 1 and codec.next_sync_counter(7) == 8
    with pytest.raises(FrameError):
        codec.decode_sync(b"\x01")
    for bad in (1, 241):
        with pytest.raises(ConfigError, match="0x1019"):
            FrameCodec.from_layouts(layouts, sync_overflow=bad)
