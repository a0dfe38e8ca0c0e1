"""The type check: mypy over the package with the ``[tool.mypy]`` table of pyproject.toml.

The package ships ``py.typed``, so its annotations are a promise to the code that imports it.
mypy runs from the repository root as ``python -m mypy`` (its cache in ``.mypy_cache``,
ignored by git). The plant cannot import :mod:`immhil.config` (one level, docs/design.md
section 4) and names the fields it reads as protocols (:mod:`immhil.plant.params`); the
checks on small programs below hold the config dataclasses to them.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

pytest.importorskip("mypy", reason="mypy is not installed (pip install -e '.[test]')")

ROOT = Path(__file__).resolve().parent.parent


def _mypy(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "mypy", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=False,
    )


def test_the_package_type_checks():
    """mypy over immhil/ with the configuration of pyproject.toml: 0 errors. This is the type
    check of CI (.ci/run runs the suite)."""
    res = _mypy()
    out = res.stdout + res.stderr
    assert res.returncode == 0, out
    assert "Success" in out, out


def _check(tmp_path: Path, program: str) -> subprocess.CompletedProcess[str]:
    """mypy on one small program, its errors only (the package's are the test above's).

    A file, not ``-c``: that and the table's ``files`` exclude each other."""
    path = tmp_path / "program.py"
    path.write_text(textwrap.dedent(program))
    return _mypy("--follow-imports=silent", str(path))


def test_the_config_dataclasses_are_what_the_plant_reads(tmp_path):
    res = _check(
        tmp_path,
        """
        from immhil.config import load_machine, load_mold
        from immhil.plant.params import MachineLike, MoldLike

        machine: MachineLike = load_machine("default")
        mold: MoldLike = load_mold("plate")
        """,
    )
    assert res.returncode == 0, res.stdout + res.stderr


def test_the_checker_rejects_a_machine_given_as_a_mold(tmp_path):
    res = _check(
        tmp_path,
        """
        from immhil.config import load_machine
        from immhil.plant.model import pack_mold

        pack_mold(load_machine("default"))
        """,
    )
    assert res.returncode == 1, res.stdout + res.stderr
    assert '"MachineParams"; expected "MoldLike"' in res.stdout, res.stdout
