"""``immhil demo``: the whole HIL loop in one command (docs/design.md sections 1 and 5)."""

from __future__ import annotations

import argparse
from typing import Any

from immhil.cli.common import (
    EXIT_FAILED,
    EXIT_OK,
    EXIT_OUTPUT,
    Out,
    add_command,
    add_json_argument,
    add_run_dir_arguments,
    add_seed_argument,
    claim_out,
    print_metrics,
    progress_enabled,
    stop_on_signals,
)
from immhil.cli.run import add_frame_log_argument, frame_log_of


def cmd_demo(args: argparse.Namespace, out: Out) -> int:
    """The demo: fake inverter process, MPC over the bus, logs, metrics, plots, report."""
    from immhil.experiments.demo import demo_bytes, run_demo
    from immhil.progress import bar_factory

    frame_log = frame_log_of(args) or "frames.log"
    out_dir = claim_out(args, out, "demo", needed=demo_bytes(frame_log))
    assert out_dir is not None
    placement = None
    if args.realtime:  # decided once, said in one line (docs/realtime.md)
        from immhil.rt import decide, probe

        placement = decide(probe())
        out.text(placement.line())
    with stop_on_signals() as stop:
        res = run_demo(
            out_dir,
            realtime=args.realtime,
            placement=placement,
            seed=args.seed,
            frame_log=frame_log,
            say=out.text,
            stop=stop,
            bars=bar_factory(progress_enabled(args), out.stderr),
        )
        for name, m in res["tests"].items():
            out.text(f"{name}:")
            print_metrics(out, m)
        failed = [m["write_error"] for m in res["tests"].values() if m.get("write_error")]
        if failed:
            out.text(
                f"outcome: {failed[0]['error']}: the demo stopped after {len(res['tests'])} "
                f"test(s), ramped down; partial results in {out_dir}/"
            )
            out.result(res)
            return EXIT_OUTPUT
        if stop.is_set():
            out.text(
                f"partial results in {out_dir}/: interrupted by {stop.name} after "
                f"{len(res['tests'])} test(s); report.md covers only those"
            )
            out.result(res)
            return stop.exit_status
        out.text(
            f"results in {out_dir}/ (report.md, and per test {frame_log}, cycles.csv, "
            "metrics.json, run.png, plant.csv)"
        )
        out.result(res)
        return EXIT_OK if all(m.get("completed") for m in res["tests"].values()) else EXIT_FAILED


def add_subparser(subparsers: Any) -> None:
    """Register ``immhil demo``."""
    p = add_command(
        subparsers,
        "demo",
        help="the whole HIL loop: fake inverter process, MPC over the bus, logs and plots",
        description="Start the fake inverter as a separate process on the socket transport "
        "(no kernel modules needed), bring the drive up over CANopen, run a form-injection "
        "cycle and a melt-cushion test with the MPC over the bus, stop everything and leave "
        "the frame logs (every frame on the bus, bring-up included), cycle CSVs, metrics, "
        "plots and a short report in --out. Runs in lockstep (virtual time, deterministic) "
        "unless --realtime.",
        epilog="Example:\n  immhil demo --out runs/first\n"
        "  immhil demo --out runs/asc --frame-log frames.asc",
    )
    add_run_dir_arguments(p, "output directory")
    p.add_argument(
        "--realtime",
        action="store_true",
        help="pace SYNC by the wall clock at 1 kHz instead of lockstep",
    )
    add_seed_argument(p)
    add_frame_log_argument(p)
    add_json_argument(p)
    p.set_defaults(func=cmd_demo)
