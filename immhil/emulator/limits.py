"""The emulated drive's configurable limits: what its SDO objects set, as one frozen value.

======  =========================================================================
0x6072  max torque, per mille of 0x6076: ``tau_max = 0x6072 * 0x6076`` (starts at the
        machine's ``tau_max``)
0x6076  rated torque [mNm]; the torque fields of the frames scale with it
0x6080  max motor speed [rpm]: ``n_max``
0x60C2  interpolation period ``value * 10^index`` s: the plant time ``T_s`` of one SYNC
0x2201  slew limits ``dn_min`` < 0 < ``dn_max`` of the reference ramp [rpm/s]
0x2202  setpoint delay line ``D``
======  =========================================================================

:class:`DriveLimits` holds them in SI (plus the raw 0x6072 and 0x6076, which the torque limit
is computed from); the object dictionary (:mod:`immhil.emulator.od`) replaces it on every
write and hands it to the plant with :meth:`immhil.plant.drive.InjectionUnit.set_limits`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from immhil.config import DriveParams
from immhil.plant.drive import InjectionUnit

__all__ = ["DriveLimits"]


@dataclass(frozen=True)
class DriveLimits:
    """The drive's limits as its parameter objects set them.

    Attributes
    ----------
    tau_max : float
        Torque limit [Nm].
    n_max : float
        Speed limit [rev/s].
    dn_min, dn_max : float
        Slew limits of the speed reference [rev/s^2].
    T_s : float
        Interpolation period, the plant time of one SYNC [s].
    delay_cycles : int
        Setpoint delay line length ``D``.
    rated_mNm : int
        Rated torque 0x6076 [mNm].
    tau_permille : int
        Max torque 0x6072 [per mille of the rated torque].
    """

    tau_max: float
    n_max: float
    dn_min: float
    dn_max: float
    T_s: float
    delay_cycles: int
    rated_mNm: int
    tau_permille: int

    @classmethod
    def from_machine(
        cls, drive: DriveParams, rated_torque_Nm: float, delay_cycles: int
    ) -> DriveLimits:
        """The limits of the machine's drive section (``machine.drive``) with a rated torque
        [Nm] (the frame codec's) and a delay line length."""
        tau_max = float(drive.tau_max)
        return cls(
            tau_max=tau_max,
            n_max=float(drive.n_max),
            dn_min=float(drive.dn_min),
            dn_max=float(drive.dn_max),
            T_s=float(drive.T_s),
            delay_cycles=int(delay_cycles),
            rated_mNm=round(rated_torque_Nm * 1000.0),
            tau_permille=round(1000.0 * tau_max / rated_torque_Nm),
        )

    def with_torque(
        self, *, tau_permille: int | None = None, rated_mNm: int | None = None
    ) -> DriveLimits:
        """A new 0x6072 and/or 0x6076; the torque limit follows as their product."""
        permille = self.tau_permille if tau_permille is None else int(tau_permille)
        rated = self.rated_mNm if rated_mNm is None else int(rated_mNm)
        return dataclasses.replace(
            self, tau_permille=permille, rated_mNm=rated, tau_max=permille * rated * 1e-6
        )

    def apply(self, unit: InjectionUnit) -> None:
        """Set these limits on the emulated drive."""
        unit.set_limits(
            tau_max=self.tau_max,
            n_max=self.n_max,
            dn_min=self.dn_min,
            dn_max=self.dn_max,
            T_s=self.T_s,
            delay_cycles=self.delay_cycles,
        )
