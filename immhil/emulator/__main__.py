"""``python -m immhil.emulator``: the fake inverter process (same as
``python -m immhil.emulator.fake_inverter``, see :mod:`immhil.emulator.process`)."""

import sys

from immhil.emulator.process import main

if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
