"""The drive parameters the machine YAML defines and the drive holds: one table.

The gateway's bring-up writes them (:func:`download`), ``immhil params download|upload|
verify`` writes, reads and compares them. Each :class:`DriveParameter` names its YAML key
(``drive.n_max_rpm``), the CANopen objects that hold it and the conversion between the SI
value of :class:`~immhil.config.MachineParams` and the raw integers on the drive:

===========  ==================  ==========================================================
YAML key     object              raw value
===========  ==================  ==========================================================
n_max_rpm    0x6080 u32          rpm
tau_max_Nm   0x6072 u16          per mille of the rated torque 0x6076 (mNm, read only: a
                                 property of the motor, not of the machine YAML)
T_s_ms       0x60C2 sub1 u8,     ``T_s = value * 10**index`` s (the interpolation period)
             sub2 i8
dn_min_rpm_s 0x2201 sub1 i32     rpm/s
dn_max_rpm_s 0x2201 sub2 i32     rpm/s
delay_cycles 0x2202 u8           SYNC cycles (HIL emulation only, see below)
===========  ==================  ==========================================================

0x2202 (the setpoint delay line of the fake inverter) is marked ``emulation``: a real drive
has no such object, its delay is what it is. The machine YAML's ``delay_cycles`` is the
controller's model of that delay (N_td, eq. (21)), so :func:`verify` compares it when the
drive has the object (a different emulated delay is a real model mismatch), and reports it as
absent otherwise; :func:`download` does not write it, because the emulated delay is chosen
when the fake inverter starts (``--delay-cycles``), e.g. on purpose different from the model.

Comparison is on the raw integers: the YAML value is converted with the same rounding as a
download, so "ok" means a download would not change the drive.
"""

from __future__ import annotations

import enum
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

from immhil.bus.sdo import SdoAbsent, sdo_read, sdo_write_verify
from immhil.errors import ConfigError
from immhil.units import RPM

if TYPE_CHECKING:
    from canopen import RemoteNode

    from immhil.config import MachineParams

RATED_TORQUE = (0x6076, 0)
"""Motor rated torque [mNm] (u32): read from the drive, it scales 0x6072 and 0x6077."""


@dataclass(frozen=True)
class Entry:
    """One CANopen object (sub-index) that holds a raw integer."""

    index: int
    subindex: int
    size: int
    """Bytes."""
    signed: bool

    def __str__(self) -> str:
        return f"0x{self.index:04X}:{self.subindex}"


@dataclass(frozen=True)
class DriveContext:
    """What a conversion needs from the drive besides the parameter itself."""

    rated_torque_Nm: float
    """Rated torque 0x6076 [Nm]."""


@dataclass(frozen=True)
class DriveParameter:
    """One machine YAML value held by the drive in one or more objects.

    ``to_raw(machine, ctx)`` gives the raw integers (one per entry) a download writes;
    ``to_yaml(raws, ctx)`` gives the value in the YAML key's unit from raws read.
    """

    key: str
    """YAML key in the ``drive`` section (``n_max_rpm``)."""
    unit: str
    """Unit of the YAML value (what is printed)."""
    entries: tuple[Entry, ...]
    raw_unit: str
    """What the raw integers mean (for the reader of ``--json``)."""
    to_raw: Callable[[MachineParams, DriveContext], tuple[int, ...]]
    to_yaml: Callable[[tuple[int, ...], DriveContext], float]
    emulation: bool = False
    """Only the HIL emulation has it: verified if present, never written by a download."""

    @property
    def yaml_key(self) -> str:
        """Dotted key in the machine YAML (``drive.n_max_rpm``)."""
        return f"drive.{self.key}"

    @property
    def objects(self) -> str:
        """The objects as text (``0x60C2:1, 0x60C2:2``)."""
        return ", ".join(str(e) for e in self.entries)


def period_to_60c2(period: float) -> tuple[int, int]:
    """A period [s] as 0x60C2 (value u8, index i8): ``period = value * 10**index``."""
    for index in (-3, -4, -5, -6, -2, -1, 0):
        value = period / 10.0**index
        if abs(value - round(value)) < 1e-6 * max(1.0, value) and 1 <= round(value) <= 255:
            return round(value), index
    raise ConfigError("interpolation period not representable in 0x60C2", value=period)


def _torque_permille(machine: MachineParams, ctx: DriveContext) -> tuple[int, ...]:
    if not ctx.rated_torque_Nm > 0:
        return (1000,)
    return (int(round(1000.0 * machine.drive.tau_max / ctx.rated_torque_Nm)),)


DRIVE_PARAMETERS: tuple[DriveParameter, ...] = (
    DriveParameter(
        "n_max_rpm",
        "rpm",
        (Entry(0x6080, 0, 4, False),),
        "rpm",
        lambda m, ctx: (int(round(m.drive.n_max / RPM)),),
        lambda r, ctx: float(r[0]),
    ),
    DriveParameter(
        "tau_max_Nm",
        "Nm",
        (Entry(0x6072, 0, 2, False),),
        "per mille of rated torque 0x6076",
        _torque_permille,
        lambda r, ctx: r[0] * ctx.rated_torque_Nm / 1000.0,
    ),
    DriveParameter(
        "T_s_ms",
        "ms",
        (Entry(0x60C2, 1, 1, False), Entry(0x60C2, 2, 1, True)),
        "value, index: value * 10^index s",
        lambda m, ctx: period_to_60c2(m.drive.T_s),
        lambda r, ctx: r[0] * 10.0 ** r[1] * 1e3,
    ),
    DriveParameter(
        "dn_min_rpm_s",
        "rpm/s",
        (Entry(0x2201, 1, 4, True),),
        "rpm/s",
        lambda m, ctx: (int(round(m.drive.dn_min / RPM)),),
        lambda r, ctx: float(r[0]),
    ),
    DriveParameter(
        "dn_max_rpm_s",
        "rpm/s",
        (Entry(0x2201, 2, 4, True),),
        "rpm/s",
        lambda m, ctx: (int(round(m.drive.dn_max / RPM)),),
        lambda r, ctx: float(r[0]),
    ),
    DriveParameter(
        "delay_cycles",
        "cycles",
        (Entry(0x2202, 0, 1, False),),
        "SYNC cycles",
        lambda m, ctx: (int(m.drive.delay_cycles),),
        lambda r, ctx: float(r[0]),
        emulation=True,
    ),
)


def _same_period(a: tuple[int, ...], b: tuple[int, ...]) -> bool:
    return abs(a[0] * 10.0 ** a[1] - b[0] * 10.0 ** b[1]) <= 1e-9 * abs(b[0] * 10.0 ** b[1])


def raws_equal(p: DriveParameter, drive: tuple[int, ...], want: tuple[int, ...]) -> bool:
    """Whether the drive's raws hold the value ``want`` (0x60C2: the same period)."""
    if p.key == "T_s_ms":
        return _same_period(drive, want)
    return drive == want


class Verdict(enum.Enum):
    """Outcome of comparing one parameter on the drive with the machine YAML."""

    OK = "ok"
    MISMATCH = "mismatch"
    ABSENT = "absent"
    """The drive has no such object (only allowed for emulation parameters)."""


@dataclass(frozen=True)
class ParamValue:
    """One parameter: the drive's raws and value, the YAML's raws and value, the verdict."""

    key: str
    unit: str
    objects: str
    drive_raw: tuple[int, ...] | None
    drive_value: float | None
    yaml_raw: tuple[int, ...] | None
    yaml_value: float | None
    verdict: Verdict | None
    """None when there was no YAML to compare with."""
    emulation: bool

    def as_dict(self) -> dict:
        """JSON-friendly."""
        return {
            "key": f"drive.{self.key}",
            "unit": self.unit,
            "objects": self.objects,
            "drive_raw": list(self.drive_raw) if self.drive_raw is not None else None,
            "drive": self.drive_value,
            "yaml_raw": list(self.yaml_raw) if self.yaml_raw is not None else None,
            "yaml": self.yaml_value,
            "verdict": self.verdict.value if self.verdict is not None else None,
            "emulation": self.emulation,
        }


def read_context(node: RemoteNode) -> DriveContext:
    """The rated torque 0x6076 of the drive."""
    return DriveContext(sdo_read(node, *RATED_TORQUE) / 1000.0)


def read_raws(node: RemoteNode, p: DriveParameter) -> tuple[int, ...]:
    """The raw integers of ``p`` on the drive (:class:`SdoAbsent` if it has no such object)."""
    return tuple(sdo_read(node, e.index, e.subindex, signed=e.signed) for e in p.entries)


def download(
    node: RemoteNode, machine: MachineParams, ctx: DriveContext | None = None
) -> DriveContext:
    """Write every non-emulation parameter of ``machine`` and read it back.

    Raises
    ------
    DriveFault
        If a write is refused or a read-back differs.
    """
    ctx = ctx or read_context(node)
    for p in DRIVE_PARAMETERS:
        if p.emulation:
            continue
        for e, raw in zip(p.entries, p.to_raw(machine, ctx), strict=True):
            sdo_write_verify(node, e.index, e.subindex, raw, e.size, signed=e.signed)
    return ctx


def compare(
    node: RemoteNode, machine: MachineParams | None, ctx: DriveContext | None = None
) -> list[ParamValue]:
    """Read every parameter from the drive and compare it with ``machine`` (if given).

    An emulation parameter the drive lacks is ``ABSENT``; a missing regular one raises.
    """
    ctx = ctx or read_context(node)
    rows = []
    for p in DRIVE_PARAMETERS:
        try:
            raw: tuple[int, ...] | None = read_raws(node, p)
        except SdoAbsent:
            if not p.emulation:
                raise
            raw = None
        want = p.to_raw(machine, ctx) if machine is not None else None
        if want is None:  # no machine to compare with
            verdict = None
        elif raw is None:
            verdict = Verdict.ABSENT
        else:
            verdict = Verdict.OK if raws_equal(p, raw, want) else Verdict.MISMATCH
        rows.append(
            ParamValue(
                p.key,
                p.unit,
                p.objects,
                raw,
                p.to_yaml(raw, ctx) if raw is not None else None,
                want,
                p.to_yaml(want, ctx) if want is not None else None,
                verdict,
                p.emulation,
            )
        )
    return rows


def yaml_fragment(rows: list[ParamValue], header: str = "") -> str:
    """A machine YAML fragment (``drive:`` section) with the drive's values.

    It merges over a machine file with :func:`immhil.config.load_machine`'s ``overrides``.
    """
    lines = [f"# {line}" for line in header.splitlines()] + ["drive:"]
    for r in rows:
        if r.drive_value is None:
            continue
        v = int(r.drive_value) if r.key == "delay_cycles" else r.drive_value
        note = f"  # {r.objects}" + (" (HIL emulation)" if r.emulation else "")
        lines.append(f"  {r.key}: {v!r}{note}")
    return "\n".join(lines) + "\n"
