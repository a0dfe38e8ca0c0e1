"""``python -m immhil.cli``: the immhil command line."""

import sys

from immhil.cli import main

sys.exit(main())
