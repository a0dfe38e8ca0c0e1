"""``python -m immhil``: the immhil command line (the same as the ``immhil`` command)."""

import sys

from immhil.cli import main

sys.exit(main())
