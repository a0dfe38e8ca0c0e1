"""The fake inverter: emulated servo drive, sensor interface and injection unit on CANopen.

The process is ``immhil fake-inverter``, or ``python -m immhil.emulator.fake_inverter`` (the
same entry: :mod:`immhil.emulator.process`); :mod:`immhil.emulator.fake_inverter` maps the
modules of this package.
"""
