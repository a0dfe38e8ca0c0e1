"""Reproduce the results document: our figures against the paper's Tab. I and Tab. II.

Usage::

    python tools/results.py [--out docs/results] [--runs 40] [--seed 0]

Runs the paper's validation families with both controllers (``immhil experiments``: Figs. 7-13
in simulation) and the Monte-Carlo sensitivity study of Sec. IV-C (``immhil montecarlo``) for
form injection (Tab. I) and both melt cushions (Tab. II), and writes ``results.md`` with the
tables and the plots beside it into ``--out``. About two minutes on two cores.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from immhil.config import available_configs
from immhil.experiments.families import run_one, validation_suite
from immhil.experiments.montecarlo import TABLES, run_montecarlo, write_result

PAPER = {
    "I": {"nominal": (6.2, 8.4, 3.4), "worst-case": (26.5, 28.4, 4.4)},
    "II": {"nominal": (0.4, 6.5), "worst-case": (1.5, 7.1)},
}


def run_by_run(seed: int) -> list[str]:
    """Issue 4's question, every form-injection scenario x mold: does the MPC beat the SOA
    on mean velocity error AND pressure overshoot in the same run? With immhil's tuning
    (``mpc``) and with the paper's Tab. IV as printed (``mpc-paper``)."""
    scenarios = sorted(s for s in available_configs("scenarios") if s.startswith("form-inj"))
    molds = sorted(m for m in available_configs("molds") if m != "melt-cushion")
    lines = [
        "## MPC against the SOA baseline, run by run",
        "",
        "Mean abs(v_s - v_s^d) [mm/s] / max p_h > p_h^max [bar] of each form-injection run; "
        "*wins*: the MPC is strictly better on velocity and no worse on pressure in the same "
        "run. `mpc` is immhil's tuning (configs/controllers/mpc.yaml, its departures from "
        "Tab. IV written in the file), `mpc-paper` the paper's Tab. IV as printed.",
        "",
        "| scenario | mold | soa | mpc | wins | mpc-paper | wins |",
        "|---|---|---|---|---|---|---|",
    ]
    wins = {"mpc": 0, "mpc-paper": 0}
    for sc in scenarios:
        for mold in molds:
            fill = {
                c: run_one("default", sc, c, mold=mold, seed=seed).result.metrics["fill"]
                for c in ("soa", "mpc", "mpc-paper")
            }
            cells = []
            for c in ("soa", "mpc", "mpc-paper"):
                m = fill[c]
                e, p = m["mean_abs_v_error_mm_s"], m["max_p_overshoot_bar"]
                cells.append(f"{e:.2f} / {p:.2f}")
                if c != "soa":
                    b = fill["soa"]
                    won = e < b["mean_abs_v_error_mm_s"] and p <= b["max_p_overshoot_bar"]
                    wins[c] += won
                    cells.append("yes" if won else "**no**")
            lines.append(f"| {sc} | {mold} | " + " | ".join(cells) + " |")
    n = len(scenarios) * len(molds)
    lines += [
        "",
        f"The MPC wins {wins['mpc']} of {n} runs with immhil's tuning and "
        f"{wins['mpc-paper']} of {n} with Tab. IV as printed.",
        "",
    ]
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
  the drive's speed and torque limits; orange bands: the pump at its acceleration limit;
- *plant* (solid) is the plant's true state, where the run has it (the simulation; the demo's
  fake inverter records it in `plant.csv`); *received* (thin) is what the gateway got, the
  velocity differentiated from the received position as the metrics do;
- purple ticks at the bottom of a panel are held cycles (no valid measurement arrived, the last
  one was held while the controller predicted); there are none in a simulation.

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
    lines.extend(run_by_run(args.seed))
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
