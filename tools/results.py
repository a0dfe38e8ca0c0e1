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
