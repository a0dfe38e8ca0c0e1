"""The fake inverter: emulated servo drive, sensor interface and injection unit on CANopen.

The process is ``python -m immhil.emulator`` (or ``python -m immhil.emulator.fake_inverter``);
:mod:`immhil.emulator.fake_inverter` maps the modules of this package.
"""
