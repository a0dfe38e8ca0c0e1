"""tools/ab_mpc.py: the two versions alternate over the same closed cycle."""

from __future__ import annotations

from pathlib import Path

import pytest

from immhil.config import load_controller
from immhil.control import mpc
from tools import ab_mpc as ab


def test_both_versions_run_the_same_cycle_in_turn_and_the_tree_is_restored() -> None:
    seen = []

    class Spy:
        """The tree's mpc module, recording which version built a controller."""

        def __init__(self, name: str) -> None:
            self.name = name

        def __getattr__(self, attr: str):
            if attr == "MPCController":
                seen.append(self.name)
            return getattr(mpc, attr)

    res = ab.rounds({"A": Spy("A"), "B": Spy("B")}, 2, load_controller("mpc"))
    assert seen == ["A", "B", "B", "A"]
    assert ab.bench_mpc.mpc is mpc, "the benchmark's module is the tree's again"
    # the same controller on the same deterministic cycle: the same iterations every round
    its = {r["iterations"] for rows in res.values() for r in rows}
    assert len(its) == 1 and its.pop() > 2000
    for rows in res.values():
        assert all(0.0 < r["median"] <= r["p99"] <= r["max"] for r in rows)


def test_a_missing_file_is_a_usage_error(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    with pytest.raises(SystemExit) as e:
        ab.main(["--a", str(tmp_path / "nope.py")])
    assert e.value.code == 2
    assert "no such file" in capsys.readouterr().err


def test_a_version_is_loaded_as_a_module_of_its_own() -> None:
    """The tree's own mpc.py loaded as version A: another module with the same interface
    (loading compiles nothing; numba compiles on the first call)."""
    a = ab.load_version(Path(mpc.__file__))
    assert a is not mpc and a.MPCController is not mpc.MPCController
    assert a.MPCStepInfo.__dataclass_params__.frozen
    assert a.N_INFO == mpc.N_INFO
