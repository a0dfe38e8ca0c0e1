"""The paper's validation (Sec. IV) in simulation: comparisons, families, tables.

* :func:`compare`: one scenario with several controllers, one table and one figure (Fig. 8).
* :func:`validation_suite`: the families of Figs. 9-13 (pressure limits, molds, melt cushions)
  with both controllers, their plots and a Markdown table against the paper's Tab. I / II.
* :func:`run_by_run`: every form-injection run judged against the SOA baseline
  (:func:`verdict`: won / trade-off / lost on velocity error and pressure overshoot).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass
from pathlib import Path

from immhil.config import available_configs, load_machine, load_mold, load_scenario
from immhil.control.factory import build_controller
from immhil.experiments.sim import SimResult, simulate
from immhil.record.plots import plot_compare, plot_run, run_title

FILL_KEYS = (
    ("mean_abs_v_error_mm_s", "mean abs(v_s - v_s^d) [mm/s]"),
    ("max_v_violation_mm_s", "max v_s < v_s^d [mm/s]"),
    ("max_p_overshoot_bar", "max p_h > p_h^max [bar]"),
)
PACK_KEYS = (
    ("mean_abs_p_error_bar", "mean abs(p_h - p_h^d) [bar]"),
    ("max_v_violation_mm_s", "max v_s < v_s^d [mm/s]"),
)

PAPER_TAB1_NOMINAL = {
    "mean_abs_v_error_mm_s": 6.2,
    "max_v_violation_mm_s": 8.4,
    "max_p_overshoot_bar": 3.4,
}
PAPER_TAB2_NOMINAL = {"mean_abs_p_error_bar": 0.4, "max_v_violation_mm_s": 6.5}


@dataclass(frozen=True)
class Run:
    """One simulated cycle of an experiment."""

    label: str
    controller: str
    scenario: str
    mold: str
    result: SimResult


def run_one(
    machine_name: str,
    scenario_name: str,
    controller: str,
    *,
    mold: str | None = None,
    seed: int | None = 0,
    progress: Callable[[int, int], None] | None = None,
) -> Run:
    """Simulate one scenario with one controller (configs by name)."""
    machine = load_machine(machine_name)
    sc = load_scenario(scenario_name)
    mold_name = mold or sc.mold
    res = simulate(
        machine,
        load_mold(mold_name),
        sc,
        build_controller(controller, machine, sc),
        seed=seed,
        progress=progress,
    )
    return Run(f"{controller}: {sc.name} / {mold_name}", controller, sc.name, mold_name, res)


def compare(
    machine_name: str,
    scenario_name: str,
    *,
    mold: str | None = None,
    controllers: Sequence[str] = ("mpc", "soa"),
    seed: int | None = 0,
    bars: Callable[[str], AbstractContextManager[Callable[[int, int], None]]] | None = None,
) -> list[Run]:
    """The same scenario with each controller; ``bars(desc)`` as in
    :func:`immhil.progress.bar_factory` shows one progress bar per run."""
    runs = []
    for c in controllers:
        with bars(c) if bars else nullcontext(None) as progress:
            runs.append(
                run_one(machine_name, scenario_name, c, mold=mold, seed=seed, progress=progress)
            )
    return runs


def metrics_rows(runs: Sequence[Run]) -> list[dict]:
    """One flat row per run: filling and packing metrics plus the engineer's extras."""
    rows = []
    for r in runs:
        m = r.result.metrics
        row = {"controller": r.controller, "scenario": r.scenario, "mold": r.mold}
        row.update({f"fill.{k}": m["fill"][k] for k, _ in FILL_KEYS})
        row["fill.duration_s"] = m["fill"]["duration_s"]
        pack = m.get("pack", {})  # absent if packing was never reached
        row.update({f"pack.{k}": pack.get(k) for k, _ in PACK_KEYS})
        ex = m.get("extra", {})
        for k in ("switchover_time_s", "pack_p_overshoot_bar", "pack_settling_time_s"):
            row[f"extra.{k}"] = ex.get(k)
        rows.append(row)
    return rows


def _num(v: float | None, width: int, digits: int) -> str:
    """A table cell: the value, or "-" for a metric of a phase that never ran."""
    return f"{'-' if v is None else f'{v:.{digits}f}':>{width}}"


def format_table(runs: Sequence[Run]) -> str:
    """A plain-text table of the runs' metrics."""
    head = (
        f"{'controller':<10} {'scenario':<22} {'mold':<12} {'mean|dv|':>9} {'max dv':>7} "
        f"{'p over':>7} {'fill s':>7} {'mean|dp|':>9} {'pack dv':>8}"
    )
    lines = [head, "-" * len(head)]
    for row in metrics_rows(runs):
        lines.append(
            f"{row['controller']:<10} {row['scenario']:<22} {row['mold']:<12} "
            f"{row['fill.mean_abs_v_error_mm_s']:>9.2f} {row['fill.max_v_violation_mm_s']:>7.2f} "
            f"{row['fill.max_p_overshoot_bar']:>7.2f} {row['fill.duration_s']:>7.3f} "
            f"{_num(row['pack.mean_abs_p_error_bar'], 9, 3)} "
            f"{_num(row['pack.max_v_violation_mm_s'], 8, 2)}"
        )
    lines.append("units: mm/s, mm/s, bar, s, bar, mm/s (Tab. I / II of the paper)")
    return "\n".join(lines)


FAMILIES: dict[str, tuple[str, list[tuple[str, str | None]], str]] = {
    # name: (figure of the paper, [(scenario, mold)], title)
    "pressure-limits": (
        "Figs. 9/10",
        [
            ("form-injection", None),
            ("form-injection-p50", None),
            ("form-injection-p45", None),
            ("form-injection-p40", None),
        ],
        "form injection at pressure limits 55 ... 40 bar",
    ),
    "molds": (
        "Fig. 11",
        [
            ("form-injection", "plate"),
            ("form-injection", "late-rise"),
            ("form-injection", "thin-wall"),
        ],
        "form injection into different molds",
    ),
    "melt-cushion": (
        "Figs. 12/13",
        [("melt-cushion-stiff", None), ("melt-cushion-soft", None)],
        "melt cushion, stroke D_s/2 and 2 D_s",
    ),
}


def validation_suite(
    out_dir: Path,
    *,
    machine_name: str = "default",
    seed: int | None = 0,
    progress: Callable[[str], None] | None = None,
) -> dict:
    """Run the families of Figs. 8-13 with both controllers; write plots and ``results.md``.

    Returns ``{"runs": [...rows...], "files": [...]}``.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    machine = load_machine(machine_name)
    all_runs: list[Run] = []
    done: dict[tuple[str, str, str], Run] = {}
    files: list[Path] = []
    for fam, (fig, cases, title) in FAMILIES.items():
        fam_runs: dict[str, list[Run]] = {c: [] for c in ("mpc", "soa")}
        for sc, mold in cases:
            for c in ("mpc", "soa"):
                if progress:
                    progress(f"{fam}: {c} {sc} {mold or ''}")
                key = (sc, mold or load_scenario(sc).mold, c)
                if key not in done:  # a case that two families share runs once
                    done[key] = run_one(machine_name, sc, c, mold=mold, seed=seed)
                    all_runs.append(done[key])
                fam_runs[c].append(done[key])
        for c, runs in fam_runs.items():
            p = out_dir / f"{fam}-{c}.png"
            plot_compare(
                [(f"{r.scenario} / {r.mold}", r.result.columns) for r in runs],
                machine,
                f"{c.upper()}: {title} ({fig} of the paper)",
                p,
            )
            files.append(p)
    # Fig. 7 and Fig. 8: the form-injection run of each controller, and the two compared
    fi = [r for r in all_runs if r.scenario == "form-injection" and r.mold == "plate"]
    for r in fi:
        files.append(
            plot_run(
                r.result.columns,
                machine,
                run_title(r.scenario, r.mold, r.controller, "simulation") + " (Fig. 7)",
                out_dir / f"form-injection-{r.controller}.png",
            )
        )
    files.append(
        plot_compare(
            [(r.controller.upper(), r.result.columns) for r in fi],
            machine,
            "MPC vs SOA, form injection, p_h^max = 55 bar (Fig. 8)",
            out_dir / "compare-form-injection.png",
        )
    )
    md = out_dir / "results.md"
    md.write_text(results_markdown(all_runs))
    files.append(md)
    return {"runs": metrics_rows(all_runs), "files": [str(f) for f in files]}


def results_markdown(runs: Sequence[Run]) -> str:
    """Markdown tables of the runs, with the paper's nominal figures for reference."""
    lines = [
        "| controller | scenario | mold | mean abs(v_s - v_s^d) mm/s | max v_s < v_s^d mm/s "
        "| max p_h > p_h^max bar | mean abs(p_h - p_h^d) bar | max v_s < v_s^d in packing mm/s "
        "| fill s |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for row in metrics_rows(runs):
        lines.append(
            f"| {row['controller']} | {row['scenario']} | {row['mold']} | "
            f"{row['fill.mean_abs_v_error_mm_s']:.2f} | {row['fill.max_v_violation_mm_s']:.2f} | "
            f"{row['fill.max_p_overshoot_bar']:.2f} | "
            f"{_num(row['pack.mean_abs_p_error_bar'], 0, 3)} | "
            f"{_num(row['pack.max_v_violation_mm_s'], 0, 2)} | {row['fill.duration_s']:.3f} |"
        )
    lines.append("")
    lines.append(
        "Paper, nominal (Tab. I, form injection): 6.2 mm/s, 8.4 mm/s, 3.4 bar; "
        "(Tab. II, melt cushion): 0.4 bar, 6.5 mm/s."
    )
    return "\n".join(lines) + "\n"


# -- the run-by-run verdict against the baseline (issue 16, item 4) ---------------------------

VERDICT_KEYS = ("mean_abs_v_error_mm_s", "max_p_overshoot_bar")
"""The two filling metrics a run is judged on: mean velocity error, pressure overshoot."""


def strict_win(fill: dict, base: dict) -> bool:
    """The strict per-metric test: a strictly lower mean velocity error and no more pressure
    overshoot than the baseline, in the same run (``fill`` and ``base``: filling metrics)."""
    e, p = (fill[k] for k in VERDICT_KEYS)
    e_b, p_b = (base[k] for k in VERDICT_KEYS)
    return e < e_b and p <= p_b


def verdict(fill: dict, base: dict) -> str:
    """The controller against the baseline in one run, on mean velocity error and pressure
    overshoot of the filling (``fill``, ``base``: filling metrics of the same run).

    Returns
    -------
    str
        ``"won"`` when it is better on one metric and no worse on the other (it dominates
        the baseline), ``"lost"`` when the baseline dominates it, ``"trade-off"`` when each
        is better on one metric (neither dominates), ``"tie"`` when both are equal.
    """
    e, p = (fill[k] for k in VERDICT_KEYS)
    e_b, p_b = (base[k] for k in VERDICT_KEYS)
    if (e, p) == (e_b, p_b):
        return "tie"
    if e <= e_b and p <= p_b:
        return "won"
    if e >= e_b and p >= p_b:
        return "lost"
    return "trade-off"


@dataclass(frozen=True)
class Verdicts:
    """Every form-injection run of several controllers against a baseline.

    ``fill[(scenario, mold)][controller]`` are the filling metrics of each run.
    """

    baseline: str
    controllers: tuple[str, ...]
    fill: dict[tuple[str, str], dict[str, dict]]

    def verdict(self, case: tuple[str, str], controller: str) -> str:
        """:func:`verdict` of ``controller`` against the baseline in run ``case``."""
        runs = self.fill[case]
        return verdict(runs[controller], runs[self.baseline])

    def strict_win(self, case: tuple[str, str], controller: str) -> bool:
        """:func:`strict_win` of ``controller`` against the baseline in run ``case``."""
        runs = self.fill[case]
        return strict_win(runs[controller], runs[self.baseline])

    def counts(self, controller: str) -> dict[str, int]:
        """How many runs ``controller`` won, traded off, lost, tied, and won strictly."""
        out = {"won": 0, "trade-off": 0, "lost": 0, "tie": 0, "strict": 0}
        for case in self.fill:
            out[self.verdict(case, controller)] += 1
            out["strict"] += self.strict_win(case, controller)
        return out

    def summed(self, controller: str) -> dict[str, float]:
        """Both verdict metrics of ``controller`` summed over all runs."""
        return {k: sum(runs[controller][k] for runs in self.fill.values()) for k in VERDICT_KEYS}


def form_injection_cases() -> list[tuple[str, str]]:
    """Every form-injection scenario with every mold but the melt cushion's, sorted."""
    scenarios = sorted(s for s in available_configs("scenarios") if s.startswith("form-inj"))
    molds = sorted(m for m in available_configs("molds") if m != "melt-cushion")
    return [(s, m) for s in scenarios for m in molds]


def run_by_run(
    cases: Sequence[tuple[str, str]],
    *,
    controllers: Sequence[str] = ("mpc", "mpc-paper"),
    baseline: str = "soa",
    machine_name: str = "default",
    seed: int | None = 0,
    run: Callable[[str, str, str], Run] | None = None,
) -> Verdicts:
    """Simulate every case with the baseline and each controller and judge them.

    ``run(scenario, controller, mold)`` replaces :func:`run_one` (e.g. a cached one).
    """
    sim = run or (lambda s, c, m: run_one(machine_name, s, c, mold=m, seed=seed))
    fill = {
        (s, m): {c: sim(s, c, m).result.metrics["fill"] for c in (baseline, *controllers)}
        for s, m in cases
    }
    return Verdicts(baseline, tuple(controllers), fill)
