"""Monte-Carlo study of the sensitivity to unknown model parameters (paper Sec. IV-C).

The paper varies the parameters of the *prediction model* that are known only roughly -- the
polymer bulk modulus ``beta_0`` (eq. (2)), the flow behaviour index ``n`` (eq. (3)) and the oil
bulk moduli ``beta_p``, ``beta_ci`` (eq. (4)) -- simultaneously by up to +-50 %, runs a
Monte-Carlo simulation and compares the nominal case with the worst case (Tab. I: form
injection, Tab. II: melt cushion).

Here:

* the plant is always the nominal machine; in run ``i`` the *controller's* machine has each of
  the four parameters multiplied by a factor drawn from ``U[1 - spread, 1 + spread]``;
* the generator of run ``i`` is ``numpy.random.default_rng([seed, i])``: first the four factors
  (in the order of :data:`PARAMETERS`), then the sensor-noise seed of the run. The draws of run
  ``i`` therefore depend on nothing but ``(seed, i)`` -- not on the number of workers, the
  scheduler or the order in which runs finish -- and ``spread`` only scales them (the same
  uniform numbers for every spread, so studies with different spreads are paired);
* the nominal case is the unperturbed controller (all factors 1, the machine file as it is) with
  the sensor-noise seed of run 0, so nominal and run 0 differ in the model only;
* the worst case is taken **per column**, as the paper's table reads: each column holds the
  maximum of that metric over the nominal case and all runs (the nominal parameter set lies in
  the varied range, so worst case >= nominal by construction); different columns may come from
  different runs, and the result says which run and which factors produced each;
* the metrics are those of :func:`immhil.experiments.sim.simulate` (docs/design.md section 5),
  by default from the signals as the gateway receives them (``metrics_source="received"``, the
  figures every other harness reports); ``"truth"`` uses the true plant states instead;
* Tab. I (open mold, form injection): mean ``|v_s - v_s^d|``, max ``(v_s^d - v_s)+`` and max
  ``(p_h - p_h^max)+``, all over the filling phase. Tab. II (closed nozzle, melt cushion): mean
  ``|p_h - p_h^d|`` over packing and max ``(v_s^d - v_s)+`` over the **whole cycle** (filling
  and packing): the paper names no phase for it, the velocity constraint holds in both, and in
  the melt-cushion test it is the compression under the pressure steps of packing as well as
  the approach that can push the screw faster than ``v_s^d``. The per-phase values stay in the
  per-run metrics.

Runs go to local processes (:class:`concurrent.futures.ProcessPoolExecutor`, ``spawn``) or to
an existing ``dask.distributed`` cluster (``scheduler="tcp://host:port"``; a loopback address
unless ``allow_remote`` / ``--allow-remote``). Workers receive only config names (or absolute
paths), factors and seeds, and load the configs themselves. This module never starts a
cluster itself (tests start a ``LocalCluster`` bound to 127.0.0.1).
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import json
import logging
import math
import multiprocessing
import os
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from immhil.endpoints import address_host, is_loopback_host
from immhil.errors import ConfigError, ImmHilError
from immhil.progress import progress_bar
from immhil.units import BAR

if TYPE_CHECKING:
    from immhil.config import MachineParams
    from immhil.progress import ProgressBar

log = logging.getLogger(__name__)

# (name, machine section, attribute, YAML key, YAML unit in SI) of each varied parameter
PARAMETERS: tuple[tuple[str, str, str, str, float], ...] = (
    ("beta_0", "polymer", "beta_0", "beta_0_bar", BAR),  # eq. (2)
    ("n", "polymer", "n", "n", 1.0),  # eq. (3)
    ("beta_p", "hydraulics", "beta_p", "beta_p_bar", BAR),  # eq. (4)
    ("beta_ci", "hydraulics", "beta_ci", "beta_ci_bar", BAR),  # eq. (4)
)
PARAMETER_NAMES: tuple[str, ...] = tuple(p[0] for p in PARAMETERS)

METRICS_SOURCES = ("received", "truth")
NOMINAL = -1  # run index of the nominal case


@dataclasses.dataclass(frozen=True)
class Column:
    """One column of the paper's sensitivity tables.

    Attributes
    ----------
    key : str
        Edge-unit key of the column in :meth:`MonteCarloResult.table`.
    label, unit : str
        Header as printed.
    paper_nominal, paper_worst : float
        The paper's figures.
    extract : callable
        ``metrics block ({"fill": .., "pack": ..}) -> value``.
    """

    key: str
    label: str
    unit: str
    paper_nominal: float
    paper_worst: float
    extract: Callable[[Mapping[str, Any]], float]


def _phase_value(m: Mapping[str, Any], phase: str, key: str) -> float:
    """A metric of a phase; NaN if the run never reached the phase (its block is absent),
    so the statistics skip the run there instead of scoring it 0."""
    block = m.get(phase)
    return float(block[key]) if block else float("nan")


def _fill(key: str) -> Callable[[Mapping[str, Any]], float]:
    return lambda m: _phase_value(m, "fill", key)


def _pack(key: str) -> Callable[[Mapping[str, Any]], float]:
    return lambda m: _phase_value(m, "pack", key)


def _cycle_v_violation(m: Mapping[str, Any]) -> float:
    v = [_phase_value(m, ph, "max_v_violation_mm_s") for ph in ("fill", "pack")]
    v = [x for x in v if x == x]
    return max(v) if v else float("nan")


TABLES: dict[str, tuple[Column, ...]] = {
    "I": (
        Column("mean_abs_v_error_mm_s", "mean |v_s - v_s^d|", "mm/s", 6.2, 26.5,
               _fill("mean_abs_v_error_mm_s")),
        Column("max_v_violation_mm_s", "max v_s < v_s^d", "mm/s", 8.4, 28.4,
               _fill("max_v_violation_mm_s")),
        Column("max_p_overshoot_bar", "max p_h > p_h^max", "bar", 3.4, 4.4,
               _fill("max_p_overshoot_bar")),
    ),
    "II": (
        Column("mean_abs_p_error_bar", "mean |p_h - p_h^d|", "bar", 0.4, 1.5,
               _pack("mean_abs_p_error_bar")),
        Column("max_v_violation_mm_s", "max v_s < v_s^d", "mm/s", 6.5, 7.1, _cycle_v_violation),
    ),
}  # fmt: skip
TABLE_TITLES = {
    "I": "Tab. I, model parameter sensitivity: form injection (filling)",
    "II": "Tab. II, model parameter sensitivity: melt cushion test (packing; velocity over "
    "the whole cycle)",
}


# --------------------------------------------------------------------------------------------
# Draws and the work of one run
# --------------------------------------------------------------------------------------------


def draw_run(seed: int, index: int, spread: float) -> tuple[dict[str, float], int]:
    """The model factors and the sensor-noise seed of run ``index``.

    Parameters
    ----------
    seed
        Seed of the study (>= 0).
    index
        Run index (>= 0).
    spread
        Relative half-width of the factor range, ``0 <= spread < 1``.

    Returns
    -------
    factors : dict
        ``{name: factor}`` for :data:`PARAMETER_NAMES`, each in ``[1 - spread, 1 + spread]``.
    noise_seed : int
        Seed of the sensor noise of the run.
    """
    rng = np.random.default_rng([seed, index])
    u = rng.random(len(PARAMETERS))
    factors = {
        name: float(1.0 - spread + 2.0 * spread * ui)
        for name, ui in zip(PARAMETER_NAMES, u, strict=True)
    }
    noise_seed = int(rng.integers(0, 2**31 - 1))
    return factors, noise_seed


def perturbed_machine(machine: str | Path, factors: Mapping[str, float]) -> MachineParams:
    """The machine ``machine`` with the varied parameters multiplied by ``factors``.

    Factors of exactly 1 leave a parameter untouched; all factors 1 give the file as it is.
    The perturbed values go through :func:`immhil.config.load_machine` overrides, so they are
    validated like a machine file.
    """
    from immhil.config import load_machine

    base = load_machine(machine)
    overrides: dict[str, dict[str, float]] = {}
    for name, section, attr, key, unit in PARAMETERS:
        f = float(factors.get(name, 1.0))
        if f != 1.0:
            value = getattr(getattr(base, section), attr) / unit
            overrides.setdefault(section, {})[key] = value * f
    return load_machine(machine, overrides) if overrides else base


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """What a worker needs for one run (a small pickle)."""

    index: int
    machine: str
    scenario: str
    mold: str
    controller: str
    factors: tuple[tuple[str, float], ...]
    noise_seed: int


def run_one(spec: RunSpec) -> dict[str, Any]:
    """Simulate one run: nominal plant, controller with the perturbed model.

    Returns
    -------
    dict
        ``{"index", "metrics", "error", "wall_s"}``; ``metrics`` is the metrics object of
        :func:`immhil.experiments.sim.simulate` (``None`` and ``error`` set if the run raised).
    """
    from immhil.config import load_machine, load_mold, load_scenario
    from immhil.control.factory import build_controller
    from immhil.experiments.sim import simulate

    t0 = time.perf_counter()
    try:
        plant = load_machine(spec.machine)
        model = perturbed_machine(spec.machine, dict(spec.factors))
        scenario = load_scenario(spec.scenario)
        mold = load_mold(spec.mold)
        ctrl = build_controller(spec.controller, model, scenario)
        res = simulate(model, mold, scenario, ctrl, plant=plant, seed=spec.noise_seed)
        metrics, error = res.metrics, None
    except Exception as err:  # noqa: BLE001 - a failed run is a result of the study
        log.warning("Monte-Carlo run %d failed: %r", spec.index, err)
        metrics, error = None, f"{type(err).__name__}: {err}"
    return {
        "index": spec.index,
        "metrics": metrics,
        "error": error,
        "wall_s": time.perf_counter() - t0,
    }


def warm_worker(controller: str = "mpc") -> None:
    """Load the numba hot paths in this process (an optional pool ``initializer``)."""
    from immhil.config import load_machine, load_scenario
    from immhil.control.factory import build_controller

    machine = load_machine("default")
    ctrl = build_controller(controller, machine, load_scenario("melt-cushion-stiff"))
    warm = getattr(ctrl, "warm_up", None)
    if warm is not None:
        warm()


# --------------------------------------------------------------------------------------------
# Result
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class RunRecord:
    """One run of the study.

    Attributes
    ----------
    index : int
        Run index; :data:`NOMINAL` (-1) for the nominal case.
    factors : dict
        ``{name: factor}`` of the controller's model.
    noise_seed : int
        Sensor-noise seed.
    metrics : dict or None
        Metrics object of :func:`immhil.experiments.sim.simulate` (``None`` if the run failed).
    error : str or None
        Why the run failed.
    wall_s : float
        Wall time of the run in its worker [s] (not reproducible).
    """

    index: int
    factors: dict[str, float]
    noise_seed: int
    metrics: dict[str, Any] | None
    error: str | None = None
    wall_s: float = math.nan

    @property
    def label(self) -> str:
        """``"nominal"`` or ``"run <i>"``."""
        return "nominal" if self.index == NOMINAL else f"run {self.index}"

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True)
class MonteCarloResult:
    """Outcome of :func:`run_montecarlo`.

    Attributes
    ----------
    machine, scenario, mold, controller : str
        What was simulated (names as given).
    runs, seed : int
        Number of perturbed runs and the study's seed.
    spread : float
        Factor range ``[1 - spread, 1 + spread]``.
    table_kind : str
        ``"I"`` (form injection) or ``"II"`` (melt cushion).
    metrics_source : str
        ``"received"`` or ``"truth"`` (see the module docstring).
    nominal : RunRecord
        The unperturbed controller.
    records : tuple of RunRecord
        The perturbed runs, by index.
    worst : dict
        Per column key: ``{"value", "run", "factors"}`` of the worst case (``run`` is
        :data:`NOMINAL` if the nominal case is the worst).
    workers : int
        Local worker processes used (0 with dask or a given executor).
    backend : str
        ``"in-process"``, ``"processes"``, ``"executor"`` or ``"dask"``.
    elapsed_s : float
        Wall time of the study [s].
    """

    machine: str
    scenario: str
    mold: str
    controller: str
    runs: int
    seed: int
    spread: float
    table_kind: str
    metrics_source: str
    nominal: RunRecord
    records: tuple[RunRecord, ...]
    worst: dict[str, dict[str, Any]]
    workers: int = 0
    backend: str = "in-process"
    elapsed_s: float = math.nan

    @property
    def columns(self) -> tuple[Column, ...]:
        """The columns of this study's table."""
        return TABLES[self.table_kind]

    def values(self, record: RunRecord) -> dict[str, float]:
        """The table's values of one run (NaN if it failed)."""
        return _values(record, self.table_kind, self.metrics_source)

    def table(self) -> list[dict[str, Any]]:
        """The table rows: ``[{"case": "nominal", <key>: value, ...}, {"case": "worst-case",
        ...}]`` with the edge-unit keys of :data:`TABLES`."""
        nominal = {"case": "nominal", **self.values(self.nominal)}
        worst = {"case": "worst-case", **{k: w["value"] for k, w in self.worst.items()}}
        return [nominal, worst]

    @property
    def failed(self) -> list[int]:
        """Indices of runs that raised."""
        return [r.index for r in self.records if r.metrics is None]

    @property
    def incomplete(self) -> list[int]:
        """Indices of runs whose cycle did not complete (filling timed out)."""
        return [r.index for r in self.records if r.metrics and not r.metrics.get("completed")]

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form: settings, table, worst cases, paper figures and every run."""
        return {
            "machine": self.machine,
            "scenario": self.scenario,
            "mold": self.mold,
            "controller": self.controller,
            "runs": self.runs,
            "seed": self.seed,
            "spread": self.spread,
            "parameters": list(PARAMETER_NAMES),
            "table_kind": self.table_kind,
            "table_title": TABLE_TITLES[self.table_kind],
            "metrics_source": self.metrics_source,
            "table": self.table(),
            "worst_case": self.worst,
            "paper": [
                {"case": "nominal", **{c.key: c.paper_nominal for c in self.columns}},
                {"case": "worst-case", **{c.key: c.paper_worst for c in self.columns}},
            ],
            "failed_runs": self.failed,
            "incomplete_runs": self.incomplete,
            "workers": self.workers,
            "backend": self.backend,
            "elapsed_s": self.elapsed_s,
            "nominal": self.nominal.to_dict(),
            "records": [{**r.to_dict(), "values": self.values(r)} for r in self.records],
        }

    def to_json(self, indent: int | None = 2) -> str:
        """:meth:`to_dict` as a JSON string (NaN written as ``null``)."""
        return json.dumps(_nan_to_none(self.to_dict()), indent=indent)


def _values(record: RunRecord, kind: str, source: str) -> dict[str, float]:
    cols = TABLES[kind]
    m = record.metrics
    if m is None:
        return {c.key: math.nan for c in cols}
    block = m["truth"] if source == "truth" else m
    return {c.key: c.extract(block) for c in cols}


def _nan_to_none(o: Any) -> Any:
    if isinstance(o, float) and not math.isfinite(o):
        return None
    if isinstance(o, dict):
        return {k: _nan_to_none(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [_nan_to_none(v) for v in o]
    return o


def _worst(
    nominal: RunRecord, records: Sequence[RunRecord], kind: str, source: str
) -> dict[str, dict[str, Any]]:
    """Per column the maximum over the nominal case and all runs (failed runs skipped)."""
    out: dict[str, dict[str, Any]] = {}
    cands = [nominal, *records]
    vals = [_values(r, kind, source) for r in cands]
    for c in TABLES[kind]:
        best: int | None = None
        for j, v in enumerate(vals):
            x = v[c.key]
            if math.isfinite(x) and (best is None or x > vals[best][c.key]):
                best = j  # first maximum wins (ties: the lower index, nominal first)
        if best is None:
            out[c.key] = {"value": math.nan, "run": None, "factors": None}
        else:
            r = cands[best]
            out[c.key] = {"value": vals[best][c.key], "run": r.index, "factors": r.factors}
    return out


# --------------------------------------------------------------------------------------------
# Running the study
# --------------------------------------------------------------------------------------------


def _portable(name: str | Path) -> str:
    """An existing file as an absolute path (workers may have another cwd), else the name."""
    p = Path(name)
    return str(p.resolve()) if p.is_file() else str(name)


def _run_local(
    specs: Sequence[RunSpec],
    workers: int,
    executor: cf.Executor | None,
    bar: ProgressBar,
) -> list[dict[str, Any]]:
    if executor is None and workers == 1:
        out = []
        for s in specs:
            out.append(run_one(s))
            bar.update(1)
        return out
    own = executor is None
    ex = executor or cf.ProcessPoolExecutor(
        max_workers=workers, mp_context=multiprocessing.get_context("spawn")
    )
    try:
        futs = [ex.submit(run_one, s) for s in specs]
        for _ in cf.as_completed(futs):
            bar.update(1)
        return [f.result() for f in futs]
    except cf.process.BrokenProcessPool as err:
        raise ImmHilError(
            "a Monte-Carlo worker process died; the workers are started with 'spawn', so a "
            "script that calls run_montecarlo needs the 'if __name__ == \"__main__\":' guard"
        ) from err
    except KeyboardInterrupt:
        for f in futs:
            f.cancel()
        raise
    finally:
        if own:
            ex.shutdown(wait=True, cancel_futures=True)


def check_scheduler_address(address: str, allow_remote: bool = False) -> str:
    """Refuse a dask scheduler that is not on this host unless ``allow_remote``.

    Local: ``inproc://`` and a loopback host (``localhost``, ``127.0.0.0/8``, ``[::1]``); host
    names are not resolved. Returns the address.

    Raises
    ------
    ConfigError
        For an empty address, or a non-loopback one without ``allow_remote``.
    """
    if not isinstance(address, str) or not address.strip():
        raise ConfigError(
            "the dask scheduler address must be a non-empty string", key="scheduler", value=address
        )
    scheme, host = address_host(address)
    if scheme == "inproc" or allow_remote or is_loopback_host(host):
        return address
    raise ConfigError(
        f"the dask scheduler {address!r} is not on this host (only loopback addresses such as "
        "tcp://127.0.0.1:8786 are accepted by default); pass --allow-remote "
        "(allow_remote=True) to send the runs to a remote cluster",
        key="scheduler",
    )


def _run_dask(specs: Sequence[RunSpec], address: str, bar: ProgressBar) -> list[dict[str, Any]]:
    try:
        from dask.distributed import Client, as_completed
    except ImportError as err:
        raise ImmHilError(
            "the Monte-Carlo study on a cluster needs dask.distributed: pip install 'immhil[dask]'"
        ) from err
    try:
        client = Client(address, timeout=30, set_as_default=False)
    except OSError as err:
        raise ImmHilError(f"cannot reach the dask scheduler at {address}: {err}") from err
    try:
        futs = client.map(run_one, list(specs), pure=False)
        for _ in as_completed(futs, loop=client.loop):
            bar.update(1)
        return client.gather(futs)
    finally:
        client.close()


def _check_study_arguments(
    runs: object,
    seed: object,
    spread: object,
    workers: object,
    scheduler: str | None,
    metrics_source: str,
    allow_remote: bool,
) -> int:
    """The checks of :func:`run_montecarlo`'s plain arguments; returns the worker count."""
    if scheduler is not None:
        check_scheduler_address(scheduler, allow_remote)
    if isinstance(runs, bool) or not isinstance(runs, int) or runs < 1:
        raise ConfigError("the number of runs must be an integer >= 1", key="runs", value=runs)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ConfigError("the seed must be an integer >= 0", key="seed", value=seed)
    if not (isinstance(spread, int | float) and 0.0 <= spread < 1.0):
        raise ConfigError("the spread must be in [0, 1)", key="spread", value=spread)
    if workers is None:
        workers = os.cpu_count() or 1
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ConfigError("workers must be an integer >= 1", key="workers", value=workers)
    if metrics_source not in METRICS_SOURCES:
        raise ConfigError(
            f"metrics source must be one of {', '.join(METRICS_SOURCES)}",
            key="metrics_source",
            value=metrics_source,
        )
    return workers


def _records(plan: list[tuple], outs: list[dict]) -> list[RunRecord]:
    """The runs' records in plan order (the nominal case first).

    Raises
    ------
    ImmHilError
        If every run failed.
    """
    by_index = {o["index"]: o for o in outs}
    records = [
        RunRecord(
            i,
            dict(f),
            s,
            by_index[i]["metrics"],
            by_index[i]["error"],
            float(by_index[i]["wall_s"]),
        )
        for i, f, s in plan
    ]
    if all(r.metrics is None for r in records):
        raise ImmHilError(f"every Monte-Carlo run failed; first error: {records[0].error}")
    return records


def run_montecarlo(
    machine_name: str | Path,
    scenario_name: str | Path,
    mold_name: str | Path | None = None,
    controller: str = "mpc",
    runs: int = 50,
    seed: int = 0,
    spread: float = 0.5,
    workers: int | None = None,
    scheduler: str | None = None,
    progress: bool = True,
    *,
    table: str | None = None,
    metrics_source: str = "received",
    executor: cf.Executor | None = None,
    allow_remote: bool = False,
) -> MonteCarloResult:
    """Run the Monte-Carlo sensitivity study of paper Sec. IV-C.

    Parameters
    ----------
    machine_name, scenario_name, mold_name
        Config names or paths; the mold defaults to the scenario's.
    controller
        ``"mpc"`` or ``"soa"``.
    runs
        Number of perturbed runs (>= 1), besides the nominal case.
    seed
        Seed of the study (>= 0); run ``i`` draws from ``default_rng([seed, i])``.
    spread
        Factors are drawn from ``U[1 - spread, 1 + spread]``, ``0 <= spread < 1``.
    workers
        Local worker processes (default ``os.cpu_count()``); 1 runs in this process.
    scheduler
        Address of an existing ``dask.distributed`` scheduler; the runs go there instead. Only
        a loopback address unless ``allow_remote`` (see :func:`check_scheduler_address`).
    progress
        Show a tqdm progress bar on stderr.
    table
        ``"I"`` or ``"II"``; default: Tab. II if the mold is closed (melt cushion), else Tab. I.
    metrics_source
        ``"received"`` (the gateway's signals, default) or ``"truth"`` (true plant states).
    executor
        An existing :class:`concurrent.futures.Executor` to use instead of a new process pool
        (e.g. a warmed-up pool in a benchmark); ignored with ``scheduler``.
    allow_remote
        Accept a ``scheduler`` on another host.

    Returns
    -------
    MonteCarloResult

    Raises
    ------
    ConfigError
        On bad arguments or configs.
    ImmHilError
        If dask is missing or unreachable, or every run failed.
    """
    from immhil.config import load_machine, load_mold, load_scenario
    from immhil.control.factory import build_controller

    workers = _check_study_arguments(
        runs, seed, spread, workers, scheduler, metrics_source, allow_remote
    )
    # validate everything here, so a mistake is one error and not one per worker
    machine = load_machine(machine_name)
    scenario = load_scenario(scenario_name)
    mold_name = mold_name or scenario.mold
    if not mold_name:
        raise ConfigError("the scenario names no mold: give a mold", key="mold")
    mold = load_mold(mold_name)
    build_controller(controller, machine, scenario)
    kind = table or ("II" if mold.closed else "I")
    if kind not in TABLES:
        raise ConfigError("table must be 'I' or 'II'", key="table", value=table)
    m_arg = _portable(machine_name)
    s_arg = _portable(scenario_name)
    o_arg = _portable(mold_name)

    draws = [draw_run(seed, i, float(spread)) for i in range(runs)]
    nominal_factors = {name: 1.0 for name in PARAMETER_NAMES}
    plan = [(NOMINAL, nominal_factors, draws[0][1])]
    plan += [(i, f, s) for i, (f, s) in enumerate(draws)]
    specs = [RunSpec(i, m_arg, s_arg, o_arg, controller, tuple(f.items()), s) for i, f, s in plan]
    n_workers = 0 if scheduler or executor is not None else min(workers, len(specs))
    if scheduler:
        backend = "dask"
    elif executor is not None:
        backend = "executor"
    else:
        backend = "in-process" if n_workers == 1 else "processes"
    t0 = time.perf_counter()
    desc = f"montecarlo {Path(str(scenario_name)).stem}"
    with progress_bar(len(specs), desc, "run", enabled=progress) as bar:
        if scheduler:
            outs = _run_dask(specs, scheduler, bar)
        else:
            outs = _run_local(specs, n_workers, executor, bar)
    elapsed = time.perf_counter() - t0
    records = _records(plan, outs)
    nominal, rest = records[0], tuple(records[1:])
    return MonteCarloResult(
        machine=str(machine_name),
        scenario=str(scenario_name),
        mold=str(mold_name),
        controller=controller,
        runs=runs,
        seed=seed,
        spread=float(spread),
        table_kind=kind,
        metrics_source=metrics_source,
        nominal=nominal,
        records=rest,
        worst=_worst(nominal, rest, kind, metrics_source),
        workers=n_workers,
        backend=backend,
        elapsed_s=elapsed,
    )


# --------------------------------------------------------------------------------------------
# Output
# --------------------------------------------------------------------------------------------


def _fmt(x: float) -> str:
    return "-" if not math.isfinite(x) else f"{x:.2f}"


def _fmt_factors(f: Mapping[str, float] | None) -> str:
    if f is None:
        return "-"
    return ", ".join(f"{k} x{v:.3f}" for k, v in f.items())


def format_table(result: MonteCarloResult) -> str:
    """The table like the paper's (rows nominal / worst-case), next to the paper's figures."""
    cols = result.columns
    rows = result.table()
    lines = [
        TABLE_TITLES[result.table_kind],
        f"  scenario '{result.scenario}', mold '{result.mold}', controller {result.controller}, "
        f"machine '{result.machine}'",
        f"  {result.runs} runs, seed {result.seed}: {', '.join(PARAMETER_NAMES)} of the "
        f"controller's model x U[{1 - result.spread:g}, {1 + result.spread:g}],",
        f"  plant nominal; metrics from the {result.metrics_source} signals",
        "",
    ]
    w = 28  # width of a column: "immhil" and "paper" values side by side

    def cell(a: str, b: str) -> str:
        return f"{a:>9} {b:>7}".ljust(w)

    lines.append(f"  {'':<12}" + "".join(f"{c.label + ' [' + c.unit + ']':<{w}}" for c in cols))
    lines.append(f"  {'':<12}" + "".join(cell("immhil", "paper") for _ in cols))
    for row, attr in zip(rows, ("paper_nominal", "paper_worst"), strict=True):
        cells = "".join(cell(_fmt(row[c.key]), f"{getattr(c, attr):.1f}") for c in cols)
        lines.append(f"  {row['case']:<12}{cells}")
    lines.append(
        f"  {'(from)':<12}"
        + "".join(cell(_run_label(result.worst[c.key]["run"]), "") for c in cols)
    )
    lines.append("")
    lines.append("  worst case per column (each column may come from another run):")
    for c in cols:
        wc = result.worst[c.key]
        lines.append(
            f"    {c.label} [{c.unit}]: {_fmt(wc['value'])} in {_run_label(wc['run'])} "
            f"({_fmt_factors(wc['factors'])})"
        )
    vals = np.array([[result.values(r)[c.key] for c in cols] for r in result.records])
    if vals.size and np.isfinite(vals).any():
        med = np.nanmedian(vals, axis=0)
        lines.append("  median over the runs:")
        lines += [f"    {c.label} [{c.unit}]: {_fmt(m)}" for c, m in zip(cols, med, strict=True)]
    if result.failed:
        lines.append(f"  failed runs (skipped): {result.failed}")
    if result.incomplete:
        lines.append(f"  runs that did not complete the cycle: {result.incomplete}")
    if math.isfinite(result.elapsed_s):
        lines.append(
            f"  {result.runs + 1} simulations in {result.elapsed_s:.1f} s ({_where(result)})"
        )
    return "\n".join(line.rstrip() for line in lines)


def _where(result: MonteCarloResult) -> str:
    if result.backend == "processes":
        return f"{result.workers} worker processes"
    return {"dask": "dask cluster", "executor": "given executor"}.get(
        result.backend, "in this process"
    )


def _run_label(index: int | None) -> str:
    if index is None:
        return "-"
    return "nominal" if index == NOMINAL else f"run {index}"


def plot_spread(result: MonteCarloResult, path: Path) -> Path:
    """Scatter of each table metric over the runs, with nominal, worst case and the paper."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = result.columns
    fig, axes = plt.subplots(1, len(cols), figsize=(3.6 * len(cols), 3.2), squeeze=False)
    idx = np.array([r.index for r in result.records])
    for ax, c in zip(axes[0], cols, strict=True):
        y = np.array([result.values(r)[c.key] for r in result.records])
        ax.scatter(idx, y, s=12, color="tab:blue", label="runs")
        nom = result.values(result.nominal)[c.key]
        ax.axhline(nom, color="tab:green", ls="--", lw=1, label=f"nominal {_fmt(nom)}")
        wc = result.worst[c.key]
        if wc["run"] is not None and wc["run"] != NOMINAL:
            ax.scatter([wc["run"]], [wc["value"]], s=40, color="tab:red", zorder=3,
                       label=f"worst {_fmt(wc['value'])}")  # fmt: skip
        ax.axhline(c.paper_nominal, color="0.5", ls=":", lw=1, label="paper nominal / worst")
        ax.axhline(c.paper_worst, color="0.5", ls=":", lw=1)
        ax.set_title(f"{c.label} [{c.unit}]", fontsize=9)
        ax.set_xlabel("run")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(
        f"Monte-Carlo ({result.controller}, {result.scenario}, {result.runs} runs, "
        f"+-{result.spread * 100:g} %)",
        fontsize=10,
    )
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def write_result(result: MonteCarloResult, out_dir: Path) -> list[Path]:
    """Write ``montecarlo.json`` and ``montecarlo.png`` into ``out_dir``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    jpath = out_dir / "montecarlo.json"
    jpath.write_text(result.to_json() + "\n")
    return [jpath, plot_spread(result, out_dir / "montecarlo.png")]


__all__ = [
    "PARAMETERS",
    "PARAMETER_NAMES",
    "TABLES",
    "Column",
    "MonteCarloResult",
    "RunRecord",
    "RunSpec",
    "check_scheduler_address",
    "draw_run",
    "format_table",
    "perturbed_machine",
    "plot_spread",
    "run_montecarlo",
    "run_one",
    "warm_worker",
    "write_result",
]
