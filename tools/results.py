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

from immhil.experiments import validation_suite
from immhil.montecarlo import TABLES, run_montecarlo, write_result

PAPER = {
    "I": {"nominal": (6.2, 8.4, 3.4), "worst-case": (26.5, 28.4, 4.4)},
    "II": {"nominal": (0.4, 6.5), "worst-case": (1.5, 7.1)},
}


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
