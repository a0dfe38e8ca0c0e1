"""Reproduce the results document: our figures against the paper's Tab. I and Tab. II.

Usage::

    python tools/results.py [--out docs/results] [--runs 40] [--seed 0]

Runs the paper's validation families with both controllers (``immhil experiments``: Figs. 7-13
in simulation) and the Monte-Carlo sensitivity study of Sec. IV-C (``immhil montecarlo``) for
form injection (Tab. I) and both melt cushions (Tab. II), and writes ``README.md`` with the
tables, the validation suite's ``results.md`` and the plots beside it into ``--out``. Then
``python tools/readme_results.py`` writes the README's results table from them
(``tests/tools/test_readme_results.py`` fails until it does).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from immhil.experiments.families import form_injection_cases, run_by_run, validation_suite
from immhil.experiments.montecarlo import TABLES, run_montecarlo, write_result

PAPER = {
    "I": {"nominal": (6.2, 8.4, 3.4), "worst-case": (26.5, 28.4, 4.4)},
    "II": {"nominal": (0.4, 6.5), "worst-case": (1.5, 7.1)},
}


TRADE_OFF_NOTES = {
    ("form-injection-p50", "plate"): (
        "the SOA fills faster here because its override limiter rides 1.6-2.3 bar above the "
        "50 bar limit for 150 ms (0.37-0.53 s; its PI settles with T_n = 50 ms). In that "
        "pressure-limited part the velocity is set by the pressure a controller allows, and "
        "the MPC stays closer to the limit: a lower overshoot bought with a higher velocity "
        "error, not a loss, and no tuning found wins both here without overshooting the SOA "
        "at 45 bar (issue 4)"
    ),
}


def _pair(fill: dict) -> str:
    return f"{fill['mean_abs_v_error_mm_s']:.2f} / {fill['max_p_overshoot_bar']:.2f}"


def run_by_run_lines(seed: int) -> list[str]:
    """The MPC against the SOA in every form-injection scenario x mold, with immhil's tuning
    (``mpc``) and the paper's Tab. IV as printed (``mpc-paper``): the per-run verdict (not
    dominated, issue 16), the strict per-metric test (issue 4) and both metrics summed."""
    v = run_by_run(form_injection_cases(), seed=seed)
    ctrls = v.controllers
    lines = [
        "## MPC against the SOA baseline, run by run",
        "",
        "Mean abs(v_s - v_s^d) [mm/s] / max p_h > p_h^max [bar] of the filling of each "
        "form-injection run. *verdict*: **won** when the MPC is better on one of the two "
        "metrics and no worse on the other (it dominates the baseline), **lost** when the "
        "baseline dominates it, **trade-off** when each is better on one metric (neither "
        "dominates). *strict*: the stricter per-metric test, a lower velocity error *and* no "
        "more overshoot. `mpc` is immhil's tuning (configs/controllers/mpc.yaml, its departures "
        "from Tab. IV written in the file), `mpc-paper` the paper's Tab. IV as printed.",
        "",
        "| scenario | mold | soa | " + " | ".join(f"{c} | verdict | strict" for c in ctrls) + " |",
        "|---|---|---|" + "---|---|---|" * len(ctrls),
    ]
    for case, fill in v.fill.items():
        cells = [_pair(fill[v.baseline])]
        for c in ctrls:
            w = v.verdict(case, c)
            cells += [
                _pair(fill[c]),
                w if w == "won" else f"**{w}**",
                "yes" if v.strict_win(case, c) else "no",
            ]
        lines.append(f"| {case[0]} | {case[1]} | " + " | ".join(cells) + " |")
    n = len(v.fill)
    lines += [
        "",
        f"Summed over the {n} runs (sum of the mean velocity errors [mm/s], sum of the "
        "maximum pressure overshoots [bar]):",
        "",
        "| controller | won | trade-off | lost | strict wins | sum mean abs(v_s - v_s^d) "
        "| sum max p_h > p_h^max |",
        "|---|---|---|---|---|---|---|",
    ]
    for c in (v.baseline, *ctrls):
        s = v.summed(c)
        k = v.counts(c) if c != v.baseline else None
        counts = (
            " | ".join(str(k[x]) for x in ("won", "trade-off", "lost", "strict"))
            if k
            else "- | - | - | -"
        )
        lines.append(
            f"| {c} | {counts} | {s['mean_abs_v_error_mm_s']:.2f} "
            f"| {s['max_p_overshoot_bar']:.2f} |"
        )
    lines.append("")
    for c in ctrls:
        k = v.counts(c)
        lines.append(
            f"`{c}`: won {k['won']}, trade-off {k['trade-off']}, lost {k['lost']} of {n} "
            f"runs ({k['strict']} of {n} by the strict test)."
        )
    lines.append("")
    for case in v.fill:
        if v.verdict(case, "mpc") == "trade-off":
            fill = v.fill[case]
            note = TRADE_OFF_NOTES.get(case, "each controller is better on one metric")
            lines.append(
                f"{case[0]} / {case[1]} is a **trade-off**, judged as such: the MPC has "
                f"{fill['mpc']['mean_abs_v_error_mm_s']:.2f} against "
                f"{fill['soa']['mean_abs_v_error_mm_s']:.2f} mm/s velocity error and "
                f"{fill['mpc']['max_p_overshoot_bar']:.2f} against "
                f"{fill['soa']['max_p_overshoot_bar']:.2f} bar overshoot; {note}."
            )
            lines.append("")
    return lines


READING = """## How to read the plots

Every plot is computed from the simulation on the HIL cycle schedule (`immhil experiments`;
the same figures come out of a lockstep HIL run over the bus). Their second title line says
the mode (*simulation*) and, for single runs, the number of cycles.

Single runs (`form-injection-mpc.png`, `form-injection-soa.png`: the paper's Fig. 7; the same
plot as `immhil sim`, `immhil demo`'s `run.png` and `immhil report`'s `report.png`):

- the strip at the top names the phases, *filling* (blue background in every panel) and
  *packing* (green), and labels the switch-over (the dash-dot line through every panel) with
  its time and screw position; a safe stop (red line) and the end of a cut record (grey
  dotted line) are labelled there too;
- black dashed lines are references and setpoints, drawn only where they apply: v_s^d(x_s)
  during filling, p_h^d(t) during packing, and the pump speed setpoint n_p^d the gateway sent
  (drawn in steps, over the measured pump speed n_p in blue);
- red dotted lines and red bands are limits: p_h^max during filling; v_s^d(x_s) during packing,
  where it is the speed the screw must not exceed (Tab. II's "max v_s < v_s^d in packing");
  the drive's speed and torque limits; orange bands: the pump accelerating at the drive's
  ramp rate or beyond (the ramp dn_min..dn_max bounds the drive's speed reference, and its
  speed loop catches up faster: [mpc.md](../mpc.md#the-drives-ramp-and-the-measured-acceleration));
- *plant* (solid) is the plant's true state, where the run has it (the simulation; the demo's
  fake inverter records it in `plant.csv`); *received* (thin) is what the gateway got, the
  velocity differentiated from the received position as the metrics do;
- purple ticks at the bottom of a panel are held cycles (no valid measurement arrived, the last
  one was held while the controller predicted); the velocity from the received position
  interpolates over them, as the metrics do; there are none in a simulation.

Comparisons (`compare-form-injection.png`: Fig. 8; `pressure-limits-*.png`: Figs. 9/10;
`molds-*.png`: Fig. 11; `melt-cushion-*.png`: Figs. 12/13): one colour per run, its
switch-over as a dash-dot line in that colour; the references are drawn over the traces with
a white edge, dashed where they are references (v_s^d in filling, p_h^d in packing), dotted
where they are limits (p_h^max in filling, v_s^d in packing): in black when all runs share them
(one scenario), else in the colour of their run. *SOA* is the paper's industrial baseline,
"state of the art": PID velocity control with trajectory planning, an override PI pressure
limiter and PI packing control (`configs/controllers/soa.yaml`); *MPC* the paper's
model-predictive controller with immhil's tuning (`configs/controllers/mpc.yaml`).

The Monte-Carlo plots (`montecarlo-*/montecarlo.png`) show each table metric per run, the
nominal run (green dashed), the worst run (red) and the paper's nominal and worst-case
figures (grey dotted).
"""


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--out", default="docs/results")
    ap.add_argument("--runs", type=int, default=40)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    suite = validation_suite(out, seed=args.seed)
    lines = [
        "# Results against the paper",
        "",
        f"Produced by `python tools/results.py --out {args.out} --runs {args.runs} "
        f"--seed {args.seed}` (default machine, sensor noise seeded; all figures computed "
        "from the signals as the gateway receives them).",
        "",
        "## Monte-Carlo sensitivity (paper Sec. IV-C, Tab. I and Tab. II)",
        "",
        f"The controller's model has beta_0, n, beta_p and beta_ci each off by up to "
        f"+-50 % against the plant, {args.runs} seeded runs; worst case = the maximum "
        "of each column over the runs.",
        "",
    ]
    for scenario, kind in (
        ("form-injection", "I"),
        ("melt-cushion-stiff", "II"),
        ("melt-cushion-soft", "II"),
    ):
        res = run_montecarlo("default", scenario, runs=args.runs, seed=args.seed, progress=False)
        write_result(res, out / f"montecarlo-{scenario}")
        cols = TABLES[kind]
        lines.append(f"### Tab. {kind}: {scenario}")
        lines.append("")
        heads = [
            f"{c.label} [{c.unit}]".replace("|v_s", "abs(v_s")
            .replace("|p_h", "abs(p_h")
            .replace("^d|", "^d)")
            for c in cols
        ]
        lines.append("| case | " + " | ".join(heads) + " |")
        lines.append("|---|" + "---|" * len(cols))
        for row in res.table():
            case = row["case"]
            cells = [
                f"{row[c.key]:.2f} (paper {p:g})"
                for c, p in zip(cols, PAPER[kind][case], strict=True)
            ]
            lines.append(f"| {case} | " + " | ".join(cells) + " |")
        lines.append("")
        lines.append(f"![spread](montecarlo-{scenario}/montecarlo.png)")
        lines.append("")
    lines.extend(run_by_run_lines(args.seed))
    lines.append(READING)
    lines.append("## Validation runs, MPC and SOA baseline (paper Figs. 7-13)")
    lines.append("")
    lines.append((out / "results.md").read_text())
    for f in suite["files"]:
        p = Path(f)
        if p.suffix == ".png":
            lines.append(f"![{p.stem}]({p.name})")
            lines.append("")
    (out / "README.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {out / 'README.md'}")


if __name__ == "__main__":
    main()
