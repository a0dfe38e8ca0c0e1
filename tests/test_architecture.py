"""The package layout of docs/design.md section 4, checked on the source.

* Imports go one way: a subpackage imports only from its own level or below, never from a
  level above, and the two subpackages of one level never import each other.
* No two modules import each other (``TYPE_CHECKING`` imports included).
* At most 12 top-level modules in ``immhil/``.
* No function over 120 lines outside the numba kernels and the argparse tree.
* Nothing in the repository cites a file outside it.
* Configuration files are read in one place (``immhil.config.read_yaml``).
* The package never imports ``tools`` (the benchmarks are not shipped), and the tools compute
  their statistics in one module, ``tools/stats.py``.
"""

from __future__ import annotations

import ast
import importlib
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PKG = ROOT / "immhil"

LEAVES = ("errors", "units", "rt", "endpoints", "progress", "signals", "unowned", "lazy", "jit")
LEVELS: tuple[tuple[str, ...], ...] = (
    LEAVES,
    ("config", "plant"),
    ("bus", "control"),
    ("record",),
    ("emulator", "gateway"),
    ("commissioning", "experiments"),
    ("cli",),
    ("testing",),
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


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(parts)


_MODULES = {_module_name(p) for p in _modules()}


def _imported_modules(tree: ast.AST) -> set[str]:
    """The ``immhil`` modules a module imports, anywhere in it (``TYPE_CHECKING`` blocks and
    function-local imports too): ``from immhil.a import b`` imports the module ``immhil.a.b``
    if there is one, else the names of ``immhil.a``."""
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name.startswith("immhil"))
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            if node.module.split(".")[0] != "immhil":
                continue
            for alias in node.names:
                sub = f"{node.module}.{alias.name}"
                out.add(sub if sub in _MODULES else node.module)
    return out


def test_no_two_modules_import_each_other():
    imports = {_module_name(p): _imported_modules(ast.parse(p.read_text())) for p in _modules()}
    pairs = sorted(
        f"{a} <-> {b}" for a, targets in imports.items() for b in targets
        if a < b and a in imports.get(b, ())
    )  # fmt: skip
    assert not pairs, "\n".join(pairs)


def test_the_circle_check_sees_type_checking_imports():
    tree = ast.parse(
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n"
        "    from immhil.emulator.cycles import InjectionCycles\n"
        "from immhil.emulator import recorder\nfrom immhil.bus import FrameCodec\n"
    )
    assert _imported_modules(tree) == {
        "immhil.emulator.cycles", "immhil.emulator.recorder", "immhil.bus",
    }  # fmt: skip


def _imported_names(tree: ast.AST) -> set[str]:
    """Every module name a module imports (anywhere in it)."""
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.add(node.module)
    return out


def test_the_package_never_imports_the_tools():
    wrong = [
        str(path.relative_to(ROOT))
        for path in _modules()
        if any(m.split(".")[0] == "tools" for m in _imported_names(ast.parse(path.read_text())))
    ]
    assert not wrong, f"tools/ is not shipped, yet imported by: {wrong}"


_PERCENTILES = {"percentile", "nanpercentile", "quantile", "nanquantile"}


def test_the_tools_compute_percentiles_only_in_tools_stats():
    """One summary of samples (tools/stats.py): no tool computes a percentile of its own."""
    wrong = []
    for path in sorted((ROOT / "tools").glob("*.py")):
        if path.name == "stats.py":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Attribute) and node.attr in _PERCENTILES:
                wrong.append(f"{path.relative_to(ROOT)}:{node.lineno} {ast.unparse(node)}")
    assert not wrong, "use tools.stats.summarize:\n" + "\n".join(wrong)


def _immhil_imports(path: Path) -> set[str]:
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
    (("bus/eds.py",), ("immhil.bus.cia301", "immhil.config", "immhil.errors")),
    (("bus/unixcan",), ("immhil.bus.unixcan", "immhil.bus.errframes", "immhil.errors")),
    (("control/layout.py",), ("immhil.jit",)),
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
        for m in sorted(_immhil_imports(p))
        if not any(m == a or m.startswith(a + ".") for a in allowed)
    ]
    assert not wrong, "\n".join(wrong)


def test_at_most_twelve_top_level_modules():
    top = sorted(p.name for p in PKG.glob("*.py"))
    assert len(top) <= 12, top


def _is_numba_kernel(fn: ast.FunctionDef) -> bool:
    return any(ast.unparse(d).split("(")[0] == "kernel" for d in fn.decorator_list)


def test_every_kernel_is_declared_with_immhil_jit():
    """No ``numba.njit``/``jit`` outside ``immhil/jit.py``: a kernel declared otherwise would
    miss the cache key over all its sources and run stale machine code after an edit of a
    module it inlines (issue 30). The tools' kernels too."""
    wrong = []
    for path in [*_modules(), *sorted((ROOT / "tools").glob("*.py"))]:
        if path == PKG / "jit.py":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module == "numba":
                names = {a.name for a in node.names} & {"njit", "jit", "generated_jit"}
                # a tool's uncached njit (a timing loop) compiles anew each run: no stale code
                uncached_tool = path.parent == ROOT / "tools" and "cache=" not in path.read_text()
                if names and not uncached_tool:
                    wrong.append(f"{path.relative_to(ROOT)}:{node.lineno} imports {sorted(names)}")
    assert not wrong, "\n".join(wrong)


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


def test_import_immhil_installs_no_import_hook():
    """``import immhil`` adds no finder to ``sys.meta_path`` (the flat layout's import hook of
    0.1.0 is gone) and imports no subpackage."""
    code = (
        "import sys; before = list(sys.meta_path); import immhil; "
        "print(sys.meta_path == before, sorted(m for m in sys.modules if m.startswith('immhil')))"
    )
    r = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True
    )
    assert r.stdout.split(maxsplit=1) == ["True", "['immhil']\n"], r.stdout + r.stderr


_LAZY_PACKAGES = ("immhil.bus", "immhil.commissioning", "immhil.experiments", "immhil.gateway")


@pytest.mark.parametrize("package", _LAZY_PACKAGES)
def test_a_subpackage_imports_its_modules_on_first_use(package):
    """Importing a subpackage imports none of its modules; each name of its ``__all__``
    resolves on first use (:func:`immhil.lazy.lazy_getattr`); an unknown name raises."""
    code = (
        f"import sys, {package} as pkg; print(sorted(m for m in sys.modules "
        f"if m.startswith('{package}.'))); print([n for n in pkg.__all__ "
        "if not callable(getattr(pkg, n))])"
    )
    r = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True
    )
    assert r.stdout.splitlines() == ["[]", "[]"], r.stdout + r.stderr
    pkg = importlib.import_module(package)
    with pytest.raises(AttributeError, match="no_such_name"):
        pkg.no_such_name  # noqa: B018


def test_the_drive_is_stepped_by_sdo_in_two_modules_only():
    """The CiA 402 state machine of the drive is stepped by SDO (controlword 0x6040) only by
    the bring-up (gateway/bringup.py: up to 'operation enabled', fault reset) and the session
    (gateway/session.py: the one shut-down); every command and tool goes through them."""
    import re

    root = Path(__file__).resolve().parents[1] / "immhil"
    writes = re.compile(r"sdo_write\w*\([^)]*0x6040")
    places = {
        p.relative_to(root.parent).as_posix()
        for base in (root, root.parent / "tools")
        for p in base.rglob("*.py")
        if "emulator" not in p.parts and writes.search(p.read_text())
    }
    # tools/bench_emulator.py times the emulator's own handling of a controlword (no drive)
    allowed = {"immhil/gateway/bringup.py", "immhil/gateway/session.py", "tools/bench_emulator.py"}
    assert places <= allowed, places
    assert "immhil/gateway/session.py" in places


def test_the_socket_transport_removes_files_in_one_module():
    """``immhil_unix`` removes files only in ``bus/unixcan/utils.py``: ``unlink_if_same`` (a
    file that the bus made, still that file), ``unlink_files`` (a dead peer's files, when they
    are files of this user's buses) and the filter file's own temporary name; a planted link
    must never make a bus unlink anything else (issue 26)."""
    removes = re.compile(r"\bos\.(unlink|remove|rmdir|removedirs)\(|\brmtree\(")
    places = {
        p.relative_to(PKG).as_posix()
        for p in (PKG / "bus" / "unixcan").glob("*.py")
        if removes.search(p.read_text())
    }
    assert places == {"bus/unixcan/utils.py"}, places


def test_run_directories_are_claimed_in_one_place():
    """A command's run directory comes from ``immhil.cli.common.claim_out``
    (:func:`immhil.record.rundir.claim_run_dir`: a new one per run, an earlier run never
    overwritten, the free space checked first; issue 28): no other command module reads
    ``args.out`` itself, except ``params upload`` and ``devices dbc`` (a file each) and
    ``report`` (it writes beside the run it reads)."""
    allowed = {"common.py", "params.py", "report.py", "devices.py"}  # devices dbc -o: a file
    readers = sorted(
        p.name
        for p in (PKG / "cli").glob("*.py")
        if p.name not in allowed and re.search(r"\bargs\.out\b", p.read_text())
    )
    assert not readers, f"read --out through claim_out: {readers}"
    claims = [p.name for p in _modules() if "def claim_run_dir" in p.read_text()]
    assert claims == ["rundir.py"], claims


def test_yaml_files_are_read_in_one_place():
    """Every configuration file is read by ``immhil.config.read_yaml`` (bounded: size, aliases
    expanded, duplicate keys; issue 28): no other module of the package calls PyYAML's
    loaders (the bus files had a ``yaml.safe_load`` of their own)."""
    loaders = {"load", "safe_load", "load_all", "safe_load_all", "full_load", "unsafe_load"}
    wrong = []
    for path in _modules():
        if path.relative_to(PKG).as_posix() == "config/schema.py":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if (
                isinstance(node, ast.Attribute) and node.attr in loaders
                and isinstance(node.value, ast.Name) and node.value.id == "yaml"
            ):  # fmt: skip
                wrong.append(f"{path.relative_to(ROOT)}:{node.lineno} yaml.{node.attr}")
    assert not wrong, "use immhil.config.read_yaml:\n" + "\n".join(wrong)
