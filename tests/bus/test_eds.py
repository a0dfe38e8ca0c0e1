"""Tests of the EDS -> PDO compiler (immhil.bus.eds) on its own, without the frame codec."""

from __future__ import annotations

import pytest

from immhil.bus.eds import (
    ABORT_NO_OBJECT,
    ABORT_NOT_MAPPABLE,
    ABORT_PDO_LENGTH,
    PdoMappingError,
    compile_pdo,
    default_devices_dir,
    load_device,
)

DEVICES = default_devices_dir()


def test_compile_pdo_refuses_with_the_cia301_abort_codes() -> None:
    od = load_device(DEVICES / "drive.eds", 1).od
    for mapping, code in (
        ((0x50000008,), ABORT_NO_OBJECT),
        ((0x60760020,), ABORT_NOT_MAPPABLE),  # PDOMapping=0
        ((0x606C0010,), ABORT_NOT_MAPPABLE),  # 16 bits of an INTEGER32
        ((0x60410010,), ABORT_NOT_MAPPABLE),  # read-only object in an RPDO
        ((0x60FF0020, 0x60FF0020, 0x60FF0020), ABORT_PDO_LENGTH),  # 96 bits
    ):
        with pytest.raises(PdoMappingError) as info:
            compile_pdo(od, "RPDO", 1, mapping, cob_id=0x201)
        assert info.value.abort_code == code, mapping
    layout = compile_pdo(od, "TPDO", 3, (0x60410010, 0x60610008), cob_id=0x381)
    assert (layout.name, layout.length, layout.struct_format()) == ("TPDO3", 3, "<Hb")
