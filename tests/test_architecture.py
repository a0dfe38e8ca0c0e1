"""The package layout of docs/design.md section 4, checked on the source.

* Imports go one way: a subpackage imports only from its own level or below, never from a
  level above, and the two subpackages of one level never import each other.
* At most 12 top-level modules in ``immhil/``.
* No function over 120 lines outside the numba kernels and the argparse tree.
* Nothing in the repository cites a file outside it.
"""

from __future__ import annotations

import ast
import re
import subprocess
from pathlib import Path

import pytest

from immhil._compat import MOVED

ROOT = Path(__file__).resolve().parent.parent
PKG = ROOT / "immhil"

LEAVES = ("errors", "units", "rt", "endpoints", "progress", "signals", "unowned", "_compat")
LEVELS: tuple[tuple[str, ...], ...] = (
    LEAVES,
    ("config", "plant"),
    ("bus", "control"),
    ("record",),
    ("emulator", "gateway"),
    ("commissioning", "experiments"),
    ("cli",),
)
"""Bottom to top (docs/design.md section 4)."""
LEVEL = {name: i for i, names in enumerate(LEVELS) for name in names}


def _modules() -> list[Path]:
    return sorted(p for p in PKG.rglob("*.py") if "__pycache__" not in p.parts)


def _unit(path: Path) -> str:
    """The top-level unit of a module: its subpackage, or the leaf module's name."""
    rel = path.relative_to(PKG)
    return rel.parts[0] if len(rel.parts) > 1 else rel.stem


def _imported_units(tree: ast.AST) -> set[str]:
    """The ``immhil`` units a module imports (anywhere in it, function-local imports too)."""
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
            if node.module == "immhil":
                names = [f"immhil.{a.name}" for a in node.names]
        else:
            continue
        for name in names:
            parts = name.split(".")
            if parts[0] == "immhil" and len(parts) > 1:
                out.add(parts[1])
    return out


def test_every_unit_has_a_level():
    units = {_unit(p) for p in _modules()} - {"__init__", "__main__", "_configs", "_devices"}
    assert units <= set(LEVEL), f"not placed in a level: {sorted(units - set(LEVEL))}"


def test_imports_go_one_way():
    wrong = []
    for path in _modules():
        unit = _unit(path)
        if unit not in LEVEL:
            continue
        for target in _imported_units(ast.parse(path.read_text())):
            if target == unit or target not in LEVEL:
                continue
            if LEVEL[target] >= LEVEL[unit]:
                wrong.append(f"{path.relative_to(ROOT)} imports immhil.{target}")
    assert not wrong, "\n".join(wrong)


def test_the_import_check_sees_function_local_imports():
    tree = ast.parse("def f():\n    from immhil.cli import main\n    import immhil.gateway.loop\n")
    assert _imported_units(tree) == {"cli", "gateway"}
    assert _imported_units(ast.parse("from immhil import units, rt\n")) == {"units", "rt"}


def _imported_modules(path: Path) -> set[str]:
    """The ``immhil`` modules a module imports (absolute imports, anywhere in it)."""
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name.startswith("immhil"))
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.update([node.module] if node.module.startswith("immhil") else [])
    return out


# inside a subpackage: the generic half of a split module never imports the specific half
_INNER_RULES = (
    # (modules, the immhil modules they may import: prefixes)
    (("bus/eds.py",), ("immhil.bus.cia402", "immhil.config", "immhil.errors")),
    (("bus/unixcan",), ("immhil.bus.unixcan", "immhil.bus.errframes", "immhil.errors")),
    (("control/layout.py",), ()),
)


@pytest.mark.parametrize(("where", "allowed"), _INNER_RULES)
def test_the_generic_halves_import_nothing_of_the_specific_ones(where, allowed):
    """``bus/eds.py`` (any EDS) knows nothing of immhil's frames (``bus/codec.py``), the
    ``immhil_unix`` transport nothing of CANopen (its python-can entry point loads no more than
    it), ``control/layout.py`` (flat buffers) nothing of the MPC."""
    paths = [p for p in _modules() if p.relative_to(PKG).as_posix().startswith(where)]
    assert paths, where
    wrong = [
        f"{p.relative_to(ROOT)} imports {m}"
        for p in paths
        for m in sorted(_imported_modules(p))
        if not any(m == a or m.startswith(a + ".") for a in allowed)
    ]
    assert not wrong, "\n".join(wrong)


def test_at_most_twelve_top_level_modules():
    top = sorted(p.name for p in PKG.glob("*.py"))
    assert len(top) <= 12, top


def _is_numba_kernel(fn: ast.FunctionDef) -> bool:
    return any("jit" in ast.unparse(d) for d in fn.decorator_list)


def _is_argparse_tree(path: Path, fn: ast.FunctionDef) -> bool:
    return path.relative_to(PKG).parts[0] == "cli" and (
        fn.name.startswith("build_parser") or fn.name.startswith("add_")
    )


def test_no_function_over_120_lines():
    long = []
    for path in _modules():
        for fn in ast.walk(ast.parse(path.read_text())):
            if not isinstance(fn, ast.FunctionDef | ast.AsyncFunctionDef):
                continue
            n = fn.end_lineno - fn.lineno + 1
            if n > 120 and not _is_numba_kernel(fn) and not _is_argparse_tree(path, fn):
                long.append(f"{path.relative_to(ROOT)}:{fn.lineno} {fn.name} ({n} lines)")
    assert not long, "\n".join(long)


# the patterns are assembled so that this file does not match them itself
_OUTSIDE = re.compile(
    "|".join(
        (
            "/" + "work/",
            r"\.\./" + "shared",
            "DESIGN" + r"\.md",
            "reference/" + "plant-parameters",
        )
    )
)


def _tracked_text_files() -> list[Path]:
    try:
        out = subprocess.run(
            ["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True
        ).stdout.split()
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout: the tracked files are unknown")
    keep = (".py", ".md", ".yaml", ".toml", ".eds", ".dbc", ".txt", ".cfg")
    return [ROOT / f for f in out if f.endswith(keep) or "/" not in f]


def test_nothing_cites_a_file_outside_the_repository():
    hits = []
    for path in _tracked_text_files():
        if not path.is_file():
            continue
        for i, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
            if _OUTSIDE.search(line):
                hits.append(f"{path.relative_to(ROOT)}:{i}: {line.strip()[:80]}")
    assert not hits, "\n".join(hits)


def test_the_outside_pattern_matches_what_it_should():
    assert _OUTSIDE.search("see ../" + "shared/x") and _OUTSIDE.search("DESIGN" + ".md sec")
    assert not _OUTSIDE.search("docs/design.md section 3")


@pytest.mark.parametrize("old", sorted(MOVED))
def test_an_old_flat_module_path_imports_the_moved_module_with_a_warning(old, monkeypatch):
    import importlib
    import sys

    monkeypatch.delitem(sys.modules, old, raising=False)
    with pytest.warns(DeprecationWarning, match=MOVED[old].replace(".", r"\.")):
        module = importlib.import_module(old)
    assert module is importlib.import_module(MOVED[old])


def test_every_module_of_the_flat_layout_still_imports():
    """The modules of the flat layout before the move (0.1.0): each is a moved module or a
    subpackage of the same name that re-exports its public names."""
    flat = {
        "analysis", "baseline", "cia402", "cli", "commissioning", "config", "controller",
        "demo", "drive", "driveparams", "emulation", "endpoints", "errors", "estimator",
        "experiments", "fake_inverter", "faults", "gateway", "hil", "identify", "metrics",
        "model", "montecarlo", "mpc", "plots", "progress", "references", "report", "riccati",
        "rt", "safety", "sim", "units",
    }  # fmt: skip
    here = {_unit(p) for p in _modules()}
    missing = {m for m in flat if f"immhil.{m}" not in MOVED and m not in here}
    assert not missing


# the public names of the flat layout's modules whose name is now a subpackage
_OLD_PUBLIC = {
    "immhil.gateway": ("Gateway", "RealClock", "RunLogger", "CycleStats", "interpolate_held"),
    "immhil.experiments": (
        "Run", "run_one", "compare", "metrics_rows", "format_table", "validation_suite",
        "results_markdown",
    ),
    "immhil.commissioning": (
        "CheckItem", "frame_bits", "cyclic_bus_load", "bus_check", "drive_command", "connected",
        "params_command", "SensorTolerances", "sensor_check",
    ),
}  # fmt: skip


@pytest.mark.parametrize("package", sorted(_OLD_PUBLIC))
def test_a_subpackage_keeps_the_names_of_the_module_it_replaced(package):
    import importlib

    pkg = importlib.import_module(package)
    for name in _OLD_PUBLIC[package]:
        assert name in pkg.__all__, name
        assert callable(getattr(pkg, name)), name
    with pytest.raises(AttributeError):
        pkg.no_such_name  # noqa: B018
