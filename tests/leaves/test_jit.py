"""immhil.jit: the kernels' cache key covers every source they are built from (issue 30).

numba's own cache checks only the file that defines a kernel. Here a copy of the package is
imported in fresh processes that share one numba cache: a kernel of ``control/references.py``
that inlines ``plant/model.py``'s ``interp_table`` is run, loaded again from the cache, then
``interp_table`` is edited in the copy and the kernel must run the new code.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from immhil import jit

PKG = Path(jit.__file__).resolve().parent

# x_d(t) of (20) for a constant v^d: _integrate_xd calls interp_table (inlined) four times a step
PROBE = """
import json, numpy as np
from immhil.control.references import _integrate_xd
out = _integrate_xd(0.1, np.array([0.0, 1.0]), np.array([-0.02, -0.02]), 1e-3, 11)
print(json.dumps({"x_end": float(out[-1]), "hits": sum(_integrate_xd.stats.cache_hits.values()),
                  "misses": sum(_integrate_xd.stats.cache_misses.values()),
                  "file": _integrate_xd.py_func.__code__.co_filename}))
"""


def _probe(root: Path, cache: Path) -> dict:
    env = {"PYTHONPATH": str(root), "NUMBA_CACHE_DIR": str(cache), "PATH": "/usr/bin:/bin"}
    # cwd: python -c puts it first on sys.path, before PYTHONPATH (the copy)
    done = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True,
                          text=True, timeout=600, cwd=root)  # fmt: skip
    assert done.returncode == 0, done.stderr
    out = json.loads(done.stdout.strip().splitlines()[-1])
    assert out.pop("file") == str(root / "immhil" / "control" / "references.py")  # the copy
    return out


@pytest.fixture
def package_copy(tmp_path: Path) -> Path:
    root = tmp_path / "src"
    shutil.copytree(PKG, root / "immhil", ignore=shutil.ignore_patterns("__pycache__"))
    return root


def _edit(path: Path, old: str, new: str) -> None:
    text = path.read_text()
    assert text.count(old) == 1, f"{old!r} not once in {path}"
    path.write_text(text.replace(old, new))


def test_an_edit_of_an_inlined_helper_in_another_module_runs_the_new_code(package_copy, tmp_path):
    cache = tmp_path / "numba-cache"
    first = _probe(package_copy, cache)
    assert first["misses"] == 1 and first["hits"] == 0  # compiled
    assert first["x_end"] == pytest.approx(0.1 - 0.02 * 10e-3)
    again = _probe(package_copy, cache)
    assert again == {**first, "hits": 1, "misses": 0}  # the cache is used when nothing changed
    # interp_table (plant/model.py) now doubles its value: references.py is untouched
    _edit(
        package_copy / "immhil" / "plant" / "model.py",
        "    return yk[i - 1] + w * (yk[i] - yk[i - 1])\n",
        "    return 2.0 * (yk[i - 1] + w * (yk[i] - yk[i - 1]))\n",
    )
    _edit(
        package_copy / "immhil" / "plant" / "model.py",
        "    if x >= xk[m - 1]:\n        return yk[m - 1]\n",
        "    if x >= xk[m - 1]:\n        return 2.0 * yk[m - 1]\n",
    )
    edited = _probe(package_copy, cache)
    assert edited["misses"] == 1  # recompiled, not loaded
    assert edited["x_end"] == pytest.approx(0.1 - 0.04 * 10e-3)  # the new code ran


def test_an_edit_of_a_module_no_kernel_imports_keeps_the_cache(package_copy, tmp_path):
    cache = tmp_path / "numba-cache"
    first = _probe(package_copy, cache)
    cli = package_copy / "immhil" / "cli" / "sim.py"
    cli.write_text(cli.read_text() + "\n# an edit far from any kernel\n")
    again = _probe(package_copy, cache)
    assert again["hits"] == 1 and again["misses"] == 0
    assert again["x_end"] == first["x_end"]


def test_the_sources_of_a_kernel_module_are_its_immhil_imports_transitively():
    files = {p.relative_to(PKG).as_posix() for p in jit.sources_of(PKG / "control" / "mpc.py")}
    # what mpc.py's kernels inline or call from other modules, and what those import
    assert {"control/mpc.py", "control/riccati.py", "control/estimator.py",
            "control/references.py", "control/layout.py", "plant/model.py", "unowned.py",
            "jit.py", "units.py"} <= files  # fmt: skip
    assert not any(f.startswith(("cli/", "gateway/", "emulator/")) for f in files)


REPORTED = """
import json, numpy as np
from immhil.jit import compile_report
from immhil.control.references import _integrate_xd
said = []
with compile_report("the probe", said.append) as done:
    _integrate_xd(0.1, np.array([0.0, 1.0]), np.array([-0.02, -0.02]), 1e-3, 11)
print(json.dumps({"said": said, "done": [name for name, _ in done]}))
"""


def test_compile_report_says_each_kernel_as_it_is_compiled_and_nothing_when_cached(tmp_path):
    env = {"NUMBA_CACHE_DIR": str(tmp_path / "cache"), "PATH": "/usr/bin:/bin"}
    runs = []
    for _ in range(2):
        done = subprocess.run([sys.executable, "-c", REPORTED], env=env, capture_output=True,
                              text=True, timeout=600, cwd=tmp_path)  # fmt: skip
        assert done.returncode == 0, done.stderr
        runs.append(json.loads(done.stdout.strip().splitlines()[-1]))
    first, cached = runs
    assert first["done"] == ["references._integrate_xd"]  # numba's own helpers not counted
    assert first["said"][0].startswith("compiling the probe")
    assert first["said"][1].startswith("  references._integrate_xd ")
    assert first["said"][-1].startswith("compiled the probe: 1 kernels in ")
    assert cached == {"said": [], "done": []}
