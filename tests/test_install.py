"""Packaging: the wheel holds every subpackage and the shipped configs/ and devices/ files.

``configs/`` and ``devices/`` stay at the top of the repository and are installed inside the
package as ``immhil._configs`` and ``immhil._devices`` (docs/design.md section 4), so an
installed immhil finds its files from any directory.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

from immhil.bus.busconfig import load_bus
from immhil.bus.eds import default_devices_dir
from immhil.config import available_configs, load_machine, resolve_config
from immhil.config.files import CONFIGS_PACKAGE, DEVICES_PACKAGE, shipped_dir

ROOT = Path(__file__).resolve().parent.parent
DATA = {"configs": "immhil/_configs", "devices": "immhil/_devices"}
"""Source directory at the top of the repository -> its place in the wheel."""


def _subpackages() -> set[str]:
    """Every package of the source tree: immhil/**/__init__.py as dotted names."""
    inits = (ROOT / "immhil").rglob("__init__.py")
    return {".".join(init.parent.relative_to(ROOT).parts) for init in inits}


def _data_files(directory: str) -> set[str]:
    """The files of a top-level data directory, relative to it (caches left out)."""
    base = ROOT / directory
    return {
        p.relative_to(base).as_posix()
        for p in base.rglob("*")
        if p.is_file() and "__pycache__" not in p.parts and p.suffix != ".pyc"
    }


def test_every_subpackage_is_listed_in_pyproject() -> None:
    """pyproject.toml lists its packages explicitly: a new subpackage must be added there."""
    setuptools = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed = set(setuptools["packages"])
    missing = _subpackages() - listed
    assert not missing, f"add to [tool.setuptools] packages in pyproject.toml: {sorted(missing)}"
    assert {CONFIGS_PACKAGE, DEVICES_PACKAGE} <= listed
    assert setuptools["package-dir"][CONFIGS_PACKAGE] == "configs"
    assert setuptools["package-dir"][DEVICES_PACKAGE] == "devices"
    assert listed - _subpackages() == {CONFIGS_PACKAGE, DEVICES_PACKAGE}  # no stale names


def test_shipped_files_are_found_from_an_empty_directory(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)  # no ./configs here
    shipped = shipped_dir(CONFIGS_PACKAGE).resolve()
    path = resolve_config("scenarios", "form-injection")
    assert path == shipped / "scenarios" / "form-injection.yaml" and path.is_file()
    assert load_machine("default").name
    assert load_bus("local").source == shipped / "bus" / "local.yaml"
    assert {"default", "default-off30"} <= set(available_configs("machines"))
    assert (default_devices_dir() / "drive.eds").is_file()
    assert default_devices_dir() == shipped_dir(DEVICES_PACKAGE)


def _build_wheel(tmp_path: Path) -> Path:
    """A wheel of a copy of the checkout (the build leaves nothing in the working tree)."""
    src = tmp_path / "src"
    shutil.copytree(
        ROOT,
        src,
        ignore=shutil.ignore_patterns(
            ".git", ".venv", "venv", "build", "dist", "*.egg-info", "__pycache__", "*.pyc",
            ".*_cache", ".hypothesis", "runs", "out",
        ),
    )  # fmt: skip
    out = tmp_path / "wheel"
    proc = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(out), str(src)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    (wheel,) = out.glob("immhil-*.whl")
    return wheel


@pytest.mark.slow
def test_wheel_holds_the_packages_and_the_shipped_files(tmp_path: Path) -> None:
    wheel = _build_wheel(tmp_path)
    with zipfile.ZipFile(wheel) as zf:
        names = set(zf.namelist())
        entry_points = next(
            zf.read(n).decode() for n in names if n.endswith(".dist-info/entry_points.txt")
        )
    for directory, target in DATA.items():
        files = _data_files(directory)
        assert files, directory
        missing = {f"{target}/{f}" for f in files} - names
        assert not missing, f"not in the wheel: {sorted(missing)}"
    modules = {p.relative_to(ROOT).as_posix() for p in (ROOT / "immhil").rglob("*.py")}
    assert not modules - names, f"modules not in the wheel: {sorted(modules - names)}"
    assert not [n for n in names if n.startswith("tools/")], "the benchmarks are not shipped"
    assert "immhil/py.typed" in names
    assert "immhil_unix = immhil.bus.unixcan:UnixCanBus" in entry_points
    assert "immhil = immhil.cli:main" in entry_points
