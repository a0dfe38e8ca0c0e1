"""Experiments: the offline simulation, the paper's families, Monte-Carlo, reports, the demo.

Submodules
----------
sim
    :func:`~.sim.simulate`: a scenario with a controller against the complete plant and the
    drive on the HIL cycle schedule (the controller from
    :func:`immhil.control.factory.build_controller`).
families
    The paper's validation families (Figs. 7-13) with both controllers
    (:func:`~.families.validation_suite`, :func:`~.families.compare`).
montecarlo
    :func:`~.montecarlo.run_montecarlo`: the sensitivity study of Sec. IV-C (Tab. I/II).
report
    Plots and ``report.md`` again from a run's logs.
demo
    ``immhil demo``: the whole HIL loop against a fake-inverter process.

The names of the former module ``immhil.experiments`` (now :mod:`.families`) and the main
names above are importable from here; they are imported on first use (PEP 562).
"""

from __future__ import annotations

from immhil.lazy import lazy_getattr

_LAZY = {
    **dict.fromkeys(
        (
            "Run",
            "compare",
            "format_table",
            "metrics_rows",
            "results_markdown",
            "run_one",
            "validation_suite",
        ),
        "immhil.experiments.families",
    ),
    "simulate": "immhil.experiments.sim",
    "run_montecarlo": "immhil.experiments.montecarlo",
}

__all__ = sorted(_LAZY)

__getattr__ = lazy_getattr(__name__, _LAZY)
