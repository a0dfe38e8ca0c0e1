"""The benchmarks and helpers of the repository (not shipped: pyproject.toml lists only immhil).

Each is run as ``python tools/X.py`` or, from the repository root, as ``python -m tools.X``;
the tests import them as ``tools.X``. A tool run as a script puts the repository root at the
head of ``sys.path`` (two lines after its standard-library imports), so that it imports its
siblings as ``tools.<name>`` either way. :mod:`tools.stats` is the one summary of a set of
samples (median, p99, max) that every benchmark prints.
"""
