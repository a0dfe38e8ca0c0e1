"""Property-based fuzzing (hypothesis) of the config loaders, the frame codec, the gateway's
per-frame supervision and the fault injector.

The contract under test: bad input raises only the documented errors (ConfigError for
configuration files, FrameError for frames) with a one-line message that names the file, and
everything that is accepted yields the right, valid object. Runs are derandomized so CI is
reproducible; the example counts are modest so the module runs in well under a minute.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from immhil import config as cfg
from immhil.bus.busconfig import BusConfig, load_bus
from immhil.bus.codec import FrameCodec
from immhil.config import (
    FaultFrames,
    FaultKind,
    FaultPlan,
    FaultSignal,
    FaultSpec,
    SafetyParams,
    load_machine,
)
from immhil.control.controller import Measurement
from immhil.emulator.faults import FaultInjector
from immhil.errors import ConfigError, FrameError
from immhil.gateway.safety import SafetyMonitor

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
FUZZ = settings(
    max_examples=60,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
FUZZ_FILE = settings(FUZZ, max_examples=20)
"""For the tests parametrized over every config file (17 files)."""

# (directory under configs/, loader, the class a successful load must return)
LOADERS: dict[str, tuple[Any, tuple[type, ...]]] = {
    "machines": (cfg.load_machine, (cfg.MachineParams,)),
    "molds": (cfg.load_mold, (cfg.MoldParams,)),
    "scenarios": (cfg.load_scenario, (cfg.ScenarioParams,)),
    "controllers": (cfg.load_controller, (cfg.MPCParams, cfg.SOAParams)),
    "safety": (cfg.load_safety, (cfg.SafetyParams,)),
    "faults": (lambda p, overrides=None: cfg.load_faults(p), (cfg.FaultPlan,)),
    "bus": (lambda p, overrides=None: load_bus(p), (BusConfig,)),
}
FILES = sorted(
    (kind, p) for kind in LOADERS for p in (CONFIGS / kind).glob("*.yaml") if p.is_file()
)


@pytest.fixture(scope="module")
def workdir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("fuzz")


# --------------------------------------------------------------------------------------------
# Strategies
# --------------------------------------------------------------------------------------------

SCALARS = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(min_value=-(10**30), max_value=10**30),
    st.sampled_from([0, -1, 1, 2**63, -(2**64), 10**400]),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -0.0, 1e308, -1e308, 5e-324, math.nan, math.inf, -math.inf]),
    st.text(max_size=20),
    st.sampled_from(["", "1e5", "0.8e9", "-1e400", "nan", ".inf", "mpc", "soa", "all", "\n"]),
)
EXTREME = st.one_of(
    st.sampled_from([1e300, -1e300, 1e-300, -1e-300, 5e-324, 10**30, -(10**30), 2**63, 0, -1]),
    st.sampled_from([math.nan, math.inf, -math.inf, 1e-9, 1e9, 10**12]),
    st.floats(allow_nan=False),
)
YAML_VALUES = st.recursive(
    SCALARS,
    lambda inner: st.one_of(
        st.lists(inner, max_size=4),
        st.dictionaries(st.one_of(st.text(max_size=8), st.integers()), inner, max_size=4),
    ),
    max_leaves=8,
)


def _paths(node: Any, prefix: tuple = ()) -> list[tuple]:
    """Every path (tuple of keys / indices) to a value inside a YAML tree."""
    out = []
    if isinstance(node, dict):
        for k, v in node.items():
            out.append((*prefix, k))
            out.extend(_paths(v, (*prefix, k)))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            out.append((*prefix, i))
            out.extend(_paths(v, (*prefix, i)))
    return out


def _parent(tree: Any, path: tuple) -> Any:
    for key in path[:-1]:
        tree = tree[key]
    return tree


def _mutate(data: st.DataObject, tree: Any) -> Any:
    """Apply 1..3 random mutations (delete, add unknown key, replace value) to a YAML tree."""
    for _ in range(data.draw(st.integers(1, 3), label="mutations")):
        paths = _paths(tree)
        op = data.draw(
            st.sampled_from(["delete", "add", "replace", "number", "number", "top"]), label="op"
        )
        if op == "top" or not paths:
            tree = data.draw(YAML_VALUES, label="top level")
            continue
        if op == "number":  # a numeric leaf gets an extreme number
            leaves = [p for p in paths if type(_parent(tree, p)[p[-1]]) in (int, float)]
            if leaves:
                path = data.draw(st.sampled_from(leaves), label="numeric path")
                _parent(tree, path)[path[-1]] = data.draw(EXTREME, label="extreme")
            continue
        path = data.draw(st.sampled_from(paths), label="path")
        parent = _parent(tree, path)
        if op == "delete":
            del parent[path[-1]]
        elif op == "add":
            target = parent[path[-1]]
            if isinstance(target, dict):
                target[data.draw(st.text(max_size=12), label="new key")] = data.draw(YAML_VALUES)
            elif isinstance(target, list):
                target.append(data.draw(YAML_VALUES, label="new item"))
            else:
                parent[path[-1]] = data.draw(YAML_VALUES, label="value")
        else:
            parent[path[-1]] = data.draw(YAML_VALUES, label="value")
    return tree


def _check_error(err: ConfigError, path: Path) -> None:
    assert isinstance(err.message, str) and err.message
    text = str(err)
    assert "\n" not in text and "\r" not in text, text
    assert str(path) in text, text


def _load(kind: str, path: Path, overrides: Any = None) -> Any:
    loader, classes = LOADERS[kind]
    try:
        obj = loader(path, overrides=overrides) if overrides is not None else loader(path)
    except ConfigError as err:
        _check_error(err, path)
        return None
    assert isinstance(obj, classes), type(obj)
    return obj


# --------------------------------------------------------------------------------------------
# Config loaders
# --------------------------------------------------------------------------------------------


def test_every_kind_has_files() -> None:
    kinds = {kind for kind, _ in FILES}
    assert kinds == set(LOADERS)


@pytest.mark.parametrize(("kind", "source"), FILES, ids=[f"{k}/{p.stem}" for k, p in FILES])
def test_real_configs_load(kind: str, source: Path) -> None:
    _, classes = LOADERS[kind]
    assert isinstance(LOADERS[kind][0](source), classes)


@pytest.mark.parametrize(("kind", "source"), FILES, ids=[f"{k}/{p.stem}" for k, p in FILES])
@FUZZ_FILE
@given(data=st.data())
def test_mutated_configs(workdir: Path, kind: str, source: Path, data: st.DataObject) -> None:
    tree = _mutate(data, yaml.safe_load(source.read_text()))
    path = workdir / f"{kind}-{source.name}"
    try:
        text = yaml.safe_dump(tree, allow_unicode=True)
    except yaml.YAMLError:  # pragma: no cover - every drawn value is representable
        return
    path.write_text(text, encoding="utf-8")
    _load(kind, path)


@pytest.mark.parametrize("kind", sorted(LOADERS))
@FUZZ_FILE
@given(raw=st.one_of(st.binary(max_size=200), st.text(max_size=200).map(str.encode)))
def test_garbage_files(workdir: Path, kind: str, raw: bytes) -> None:
    """Random bytes, invalid UTF-8 and invalid YAML text."""
    path = workdir / f"garbage-{kind}.yaml"
    path.write_bytes(raw)
    _load(kind, path)


def _numeric_leaves(node: Any, prefix: tuple = ()) -> list[tuple]:
    return [
        p
        for p in _paths(node, prefix)
        if isinstance(_parent(node, p)[p[-1]], int | float)
        and not isinstance(_parent(node, p)[p[-1]], bool)
    ]


@pytest.mark.parametrize("value", [1e300, 1e-300])
def test_extreme_numbers_in_the_machine(workdir: Path, value: float) -> None:
    """Found by a sweep: D_s_mm: 1e300 raised OverflowError in a cross-field check."""
    source = CONFIGS / "machines" / "default.yaml"
    base = yaml.safe_load(source.read_text())
    path = workdir / "extreme-machine.yaml"
    for leaf in _numeric_leaves(base):
        tree = yaml.safe_load(source.read_text())
        _parent(tree, leaf)[leaf[-1]] = value
        path.write_text(yaml.safe_dump(tree))
        _load("machines", path)


def test_overflow_is_a_config_error(workdir: Path) -> None:
    with pytest.raises(ConfigError, match="outside any usable range") as info:
        cfg.load_machine("default", overrides={"screw": {"D_s_mm": 1e300}})
    assert "(with overrides)" in str(info.value)


NAMES = st.one_of(
    st.text(max_size=30),
    st.sampled_from(["", " ", ".", "..", "/", "a\nb", "x\x00y", "default\n", "../machines"]),
)


@pytest.mark.parametrize("kind", sorted(LOADERS))
@FUZZ_FILE
@given(name=NAMES)
def test_fuzzed_names(kind: str, name: str) -> None:
    """A config name or path from the command line: a config, or a one-line ConfigError."""
    try:
        LOADERS[kind][0](name)
    except ConfigError as err:
        assert err.message and "\n" not in str(err) and "\r" not in str(err), str(err)


def test_keys_with_line_breaks_stay_one_line(workdir: Path) -> None:
    """Found by the fuzzer: a key "a<newline>b" made a two-line error message."""
    path = workdir / "newline-key.yaml"
    path.write_text(yaml.safe_dump({"a\nb": 1}))
    for kind in LOADERS:
        with pytest.raises(ConfigError) as info:
            LOADERS[kind][0](path)
        _check_error(info.value, path)
        assert "a\\nb" in str(info.value)


def test_a_bus_file_that_is_no_mapping_is_not_echoed(workdir: Path) -> None:
    path = workdir / "text-bus.yaml"
    path.write_text("secret-looking text of some other file\n")
    with pytest.raises(ConfigError, match="got str") as info:
        load_bus(path)
    assert "secret" not in str(info.value)


YAML_SNIPPETS = [
    b"\xff\xfe\x00",  # invalid UTF-8
    b"a: [1, 2\n",  # unclosed flow sequence
    b"key: value\nkey: other\n",  # duplicate key
    b"? [1, 2]\n: 3\n",  # unhashable key
    b"a: 2020-13-45\n",  # a timestamp that is no date
    b"a: !!python/object:os.system ls\n",  # unsafe tag
    b"a: &x [*x]\n",  # recursive alias
    b"- 1\n- 2\n",  # top-level list
    b"",  # empty file
    b"a: b: c\n",  # mapping values are not allowed here
    b"\t- x\n",  # a tab
]


@pytest.mark.parametrize("kind", sorted(LOADERS))
@pytest.mark.parametrize("raw", YAML_SNIPPETS)
def test_bad_yaml_is_a_one_line_config_error(workdir: Path, kind: str, raw: bytes) -> None:
    path = workdir / f"bad-{kind}.yaml"
    path.write_bytes(raw)
    with pytest.raises(ConfigError) as info:
        LOADERS[kind][0](path)
    _check_error(info.value, path)


OVERRIDABLE = [
    (k, p) for k, p in FILES if k in ("machines", "molds", "scenarios", "controllers", "safety")
]


@pytest.mark.parametrize(
    ("kind", "source"), OVERRIDABLE, ids=[f"{k}/{p.stem}" for k, p in OVERRIDABLE]
)
@FUZZ_FILE
@given(data=st.data())
def test_fuzzed_overrides(kind: str, source: Path, data: st.DataObject) -> None:
    """The ``overrides=`` argument: mutated sections of the file itself, or garbage."""
    base = yaml.safe_load(source.read_text())
    if data.draw(st.booleans(), label="garbage"):
        overrides = data.draw(YAML_VALUES, label="overrides")
    else:
        overrides = _mutate(data, base)
    obj = _load(kind, source, overrides)
    if obj is not None and not overrides:
        assert obj == LOADERS[kind][0](source)


# --------------------------------------------------------------------------------------------
# Frame codec
# --------------------------------------------------------------------------------------------

CODEC = FrameCodec.from_devices()
DECODERS = {
    "sync": CODEC.decode_sync,
    "setpoint": CODEC.decode_setpoint,
    "drive_tpdo1": CODEC.decode_drive_tpdo1,
    "drive_tpdo2": CODEC.decode_drive_tpdo2,
    "sensor": CODEC.decode_sensor,
}
FRAME_DATA = st.one_of(st.binary(max_size=8), st.binary(min_size=9, max_size=64))
FLOATS = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -1e308, 0.0, -0.0]),
    st.sampled_from([0, 1, -1, 10**400, -(10**400), 2**1024]),  # ints are numbers too
)
FINITE = st.floats(allow_nan=False, allow_infinity=True)
INTS = st.one_of(st.integers(-(2**70), 2**70), st.integers(-2, 0x1_0001))


def _finite(values: Any) -> None:
    for v in values if isinstance(values, tuple) else (values,):
        assert isinstance(v, int | float)
        assert math.isfinite(v)


@pytest.mark.parametrize("name", sorted(DECODERS))
@FUZZ
@given(data=FRAME_DATA)
def test_decoders_return_values_or_frame_error(name: str, data: bytes) -> None:
    try:
        values = DECODERS[name](data)
    except FrameError as err:
        assert str(err) and "\n" not in str(err)
        return
    _finite(values)


@FUZZ
@given(aid=st.integers(0, 0x7FF) | st.integers(-(2**40), 2**40), data=FRAME_DATA)
def test_decode_dispatch(aid: int, data: bytes) -> None:
    try:
        values = CODEC.decode(aid, data)
    except FrameError:
        return
    assert aid in (
        CODEC.sync_id,
        CODEC.rpdo_id,
        CODEC.drive_tpdo1_id,
        CODEC.drive_tpdo2_id,
        CODEC.sensor_tpdo_id,
    )
    _finite(values)


ENCODERS = {
    # name: (encode, decode, COB-ID); arguments and decoded values are in field order
    "setpoint": (CODEC.encode_setpoint, CODEC.decode_setpoint, CODEC.rpdo_id),
    "drive_tpdo1": (CODEC.encode_drive_tpdo1, CODEC.decode_drive_tpdo1, CODEC.drive_tpdo1_id),
    "drive_tpdo2": (CODEC.encode_drive_tpdo2, CODEC.decode_drive_tpdo2, CODEC.drive_tpdo2_id),
    "sensor": (CODEC.encode_sensor, CODEC.decode_sensor, CODEC.sensor_tpdo_id),
}


@pytest.mark.parametrize("name", sorted(ENCODERS))
@FUZZ
@given(data=st.data())
def test_encoders_saturate_or_raise(name: str, data: st.DataObject) -> None:
    """Any float or int: bytes of the frame's length, or FrameError (NaN, integer overflow).

    Physical values saturate to the field range; in-range values round trip within half a
    quantisation step; integer fields round trip exactly.
    """
    encode, decode, cob_id = ENCODERS[name]
    fields = CODEC.frames[cob_id].fields
    args = [data.draw(INTS if f.si_per_raw is None else FLOATS, label=f.name) for f in fields]
    fits = [
        f.entry.raw_min <= a <= f.entry.raw_max
        for f, a in zip(fields, args, strict=True)
        if f.si_per_raw is None
    ]
    pairs = list(zip(fields, args, strict=True))
    nan = any(
        f.si_per_raw is not None and isinstance(a, float) and math.isnan(a) for f, a in pairs
    )
    try:
        raw = encode(*args)
    except FrameError as err:
        assert nan or not all(fits), err
        assert "\n" not in str(err)
        return
    assert not nan and all(fits)
    assert isinstance(raw, bytes) and len(raw) == CODEC.frames[cob_id].length <= 8
    values = decode(raw)
    for f, x, got in zip(fields, args, values, strict=True):
        if f.si_per_raw is None:
            if not (name == "sensor" and f.name == "status"):  # the overrange bits are added
                assert got == x
            continue
        step = f.si_per_raw
        lo, hi = f.entry.raw_min * step, f.entry.raw_max * step
        clipped = min(max(x, lo), hi)
        assert abs(got - clipped) <= step / 2 * (1 + 1e-9), (f.name, x, got, lo, hi)


@FUZZ
@given(counter=INTS | st.floats())
def test_encode_sync(counter: int) -> None:
    try:
        raw = CODEC.encode_sync(counter)
    except FrameError:
        assert not (isinstance(counter, int) and 1 <= counter <= CODEC.sync_overflow)
        return
    assert CODEC.decode_sync(raw) == counter


# --------------------------------------------------------------------------------------------
# The gateway's per-frame supervision
# --------------------------------------------------------------------------------------------

MACHINE = load_machine("default")
TPDO_IDS = (CODEC.drive_tpdo1_id, CODEC.drive_tpdo2_id, CODEC.sensor_tpdo_id)
FRAME = st.tuples(
    st.one_of(st.integers(0, 0x7FF), st.sampled_from(TPDO_IDS + (0x81, 0x82, 0x701, 0x702))),
    st.binary(max_size=8),
)


def _valid_tpdos(data: st.DataObject, counter: int) -> list[tuple[int, bytes]]:
    """This cycle's three TPDOs with drawn values (mostly plausible, sometimes not)."""
    x = data.draw(st.floats(-0.01, MACHINE.screw.x_max + 0.01), label="x")
    p = data.draw(st.floats(-1e6, 5e7), label="p")
    status = data.draw(st.sampled_from([0, 0, 0, 1, 2, 4, 8, 0x80]), label="status")
    sw = data.draw(st.sampled_from([0x0027, 0x0027, 0x0008, 0x0237]), label="statusword")
    return [
        (TPDO_IDS[0], CODEC.encode_drive_tpdo1(sw, data.draw(FINITE, label="n"), counter)),
        (TPDO_IDS[1], CODEC.encode_drive_tpdo2(data.draw(FINITE, label="tau"), 0.0, counter)),
        (TPDO_IDS[2], CODEC.encode_sensor(x, p, status, counter)),
    ]


@FUZZ
@given(data=st.data())
def test_safety_monitor_never_raises(data: st.DataObject) -> None:
    params = SafetyParams()
    mon = SafetyMonitor(params, MACHINE, CODEC)
    x_lo = -params.x_sensor_margin
    x_hi = MACHINE.screw.x_max + params.x_sensor_margin
    counter = 0
    for k in range(data.draw(st.integers(1, 25), label="cycles")):
        counter = CODEC.next_sync_counter(counter)
        mon.begin_cycle(k, counter)
        frames = data.draw(st.lists(FRAME, max_size=6), label="frames")
        if data.draw(st.booleans(), label="valid set"):
            frames += _valid_tpdos(data, counter)
            frames = data.draw(st.permutations(frames), label="order")
        for aid, payload in frames:
            assert mon.frame(aid, payload, k * 1e-3) in (0, 1, 2)
        m, sw = mon.measurement(k)
        assert isinstance(sw, int)
        if m is None:
            continue
        assert isinstance(m, Measurement)
        values = (m.x_s, m.p_h, m.n_p, m.tau_el)
        assert all(math.isfinite(v) for v in values), values
        if m.fresh:
            assert m.k == k
            assert x_lo <= m.x_s <= x_hi
            assert params.p_sensor_min <= m.p_h <= params.p_sensor_max
    mon.check_heartbeats(1.0)
    assert math.isfinite(mon.setpoint(data.draw(st.floats(), label="n_d"), 0.0, None))
    assert isinstance(mon.summary(), dict)


# --------------------------------------------------------------------------------------------
# Fault injection
# --------------------------------------------------------------------------------------------

T_S = MACHINE.drive.T_s


@st.composite
def fault_specs(draw: st.DrawFn) -> FaultSpec:
    start = draw(st.floats(0.0, 0.02))
    return FaultSpec(
        kind=draw(st.sampled_from(list(FaultKind))),
        start_s=start,
        end_s=start + draw(st.floats(0.0, 0.05)),
        rate=draw(st.floats(0.0, 1.0)),
        burst=draw(st.integers(1, 5)),
        frames=draw(st.sampled_from(list(FaultFrames))),
        late_cycles=draw(st.integers(1, 4)),
        dlc=draw(st.integers(0, 8)),
        signal=draw(st.sampled_from(list(FaultSignal))),
        value=draw(st.none() | st.floats(-1e9, 1e9)),
        emcy_code=draw(st.integers(0x1000, 0xFFFF)),
    )


@FUZZ
@given(
    faults=st.lists(fault_specs(), min_size=1, max_size=5),
    seed=st.integers(0, 2**32),
    data=st.data(),
)
def test_fault_injector_never_raises(faults: list[FaultSpec], seed: int, data: Any) -> None:
    plan = FaultPlan(name="fuzz", seed=seed, faults=tuple(faults))
    inj = FaultInjector(plan, CODEC, MACHINE.screw.x_max, T_S)
    lengths = [CODEC.frames[aid].length for aid in TPDO_IDS]
    for i in range(data.draw(st.integers(1, 40), label="syncs")):
        if i == 20:
            inj.start_cycle(1)
        if data.draw(st.booleans(), label="arbitrary payloads"):
            payloads = [data.draw(st.binary(max_size=8)) for _ in range(3)]
        else:
            payloads = [data.draw(st.binary(min_size=n, max_size=n)) for n in lengths]
        out = inj.on_sync(*payloads)
        for aid, frame in out.frames:
            assert aid in TPDO_IDS
            assert isinstance(frame, bytes) and len(frame) <= 8
        for event, spec in out.events:
            assert spec in faults and event.value == spec.kind.value
    assert inj.injected >= 0


@pytest.mark.parametrize("value", [10**400, -(10**400)])
def test_huge_int_saturates(value: int) -> None:
    """Found by the fuzzer: an int too large for a float raised OverflowError."""
    n, _, _ = CODEC.decode_setpoint(CODEC.encode_setpoint(value, 0, 0))
    fld = CODEC.frames[CODEC.rpdo_id].fields[0]
    limit = fld.entry.raw_max if value > 0 else fld.entry.raw_min
    assert n == pytest.approx(limit * fld.si_per_raw)
    with pytest.raises(FrameError, match="not an integer"):
        CODEC.encode_sync(1.5)


def test_safety_window_is_bounded() -> None:
    """A window of 10^12 cycles passed the loader and made the monitor allocate 1 TB."""
    with pytest.raises(ConfigError, match="missing_window.*1..1000000"):
        cfg.load_safety("default", overrides={"missing_window": 10**12})
    params = cfg.load_safety("default", overrides={"missing_window": 10**6})
    assert SafetyMonitor(params, MACHINE, CODEC)._window.size == 10**6


def test_sensor_fault_after_wrong_dlc_keeps_the_cut_frame() -> None:
    """Found by the fuzzer: a sensor fault listed after a wrong_dlc fault decoded the cut
    sensor frame and raised FrameError inside the fake inverter."""
    plan = FaultPlan(
        name="order",
        seed=0,
        faults=(
            FaultSpec(kind=FaultKind.WRONG_DLC, frames=FaultFrames.SENSOR, dlc=3),
            FaultSpec(kind=FaultKind.SENSOR_STUCK),
        ),
    )
    inj = FaultInjector(plan, CODEC, MACHINE.screw.x_max, T_S)
    sensor = CODEC.encode_sensor(0.01, 1e6, 0, 1)
    out = inj.on_sync(
        CODEC.encode_drive_tpdo1(0x27, 0.0, 1), CODEC.encode_drive_tpdo2(0.0, 0.0, 1), sensor
    )
    assert (CODEC.sensor_tpdo_id, sensor[:3]) in out.frames
