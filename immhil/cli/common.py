"""What the subcommands of ``immhil`` share (docs/design.md section 5).

* :class:`Out`: human text on stdout, or with ``--json`` one JSON object on stdout and the
  human text on stderr;
* the exit statuses (:data:`EXIT_OK` ... :data:`EXIT_TERMINATED`, defined in
  :mod:`immhil.errors` with :func:`immhil.errors.exit_status`, so that the fake inverter's
  own entry ends with the same ones);
* :class:`Formatter` and :func:`add_command`, which every command module uses to register its
  parser, and :func:`unrecognized_arguments` (the command's own usage and a suggestion for a
  mistyped option); the argument groups used by more than one command (``--json``, ``--bus`` /
  ``--channel``, ``--machine``, ``--mold``, ``--scenario``, ``--controller``, ``--seed`` /
  ``--no-noise``, the node ids, ``--out``), each written once;
* :func:`print_metrics` (the metrics of one cycle, paper Tab. I/II), :func:`stop_on_signals`
  (SIGINT/SIGTERM record a stop request);
* :func:`add_run_dir_arguments` and :func:`claim_out`: ``--out`` and ``--overwrite`` of the
  commands that write a run directory (:func:`immhil.record.rundir.claim_run_dir`: a new one
  per run, an earlier run never overwritten, the free space checked first).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any, TextIO

from immhil.bus.target import add_target_arguments, target_of
from immhil.errors import (
    EXIT_FAILED,
    EXIT_INTERRUPTED,
    EXIT_OK,
    EXIT_OUTPUT,
    EXIT_SAFE_STOP,
    EXIT_STATUS_HELP,
    EXIT_TERMINATED,
    EXIT_UNREACHABLE,
    EXIT_USAGE,
)
from immhil.signals import StopRequest
from immhil.signals import stop_on_signals as _stop_on_signals

MACHINE_HELP = "machine name or YAML path"
MOLD_HELP = "mold name or YAML path (default: the scenario's mold)"
SCENARIO_HELP = "scenario name or path"
JSON_HELP = "print one JSON object on stdout (human text goes to stderr)"


class Out:
    """Where a subcommand writes: human text, and the JSON object if ``--json``."""

    def __init__(
        self, as_json: bool, stdout: TextIO | None = None, stderr: TextIO | None = None
    ) -> None:
        self.as_json = as_json
        self.stdout = stdout or sys.stdout
        self.stderr = stderr or sys.stderr

    def text(self, line: str = "") -> None:
        """A line for the human reader (stderr when ``--json``)."""
        print(line, file=self.stderr if self.as_json else self.stdout)

    def result(self, obj: dict) -> None:
        """The JSON result (printed only with ``--json``)."""
        if self.as_json:
            json.dump(obj, self.stdout, indent=2, default=_json_default)
            self.stdout.write("\n")


def _json_default(o: object) -> object:
    if isinstance(o, complex):
        return [o.real, o.imag]
    if hasattr(o, "tolist"):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


# --- parsers ---------------------------------------------------------------------------------


class Formatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """Help as written (examples on their own lines) with the defaults appended, except where
    the help already says its default (``"(default: the scenario's mold)"``, which got a
    second ``"(default: None)"``) or there is none to say (``None``)."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        if action.default is None or "default" in text.lower():
            return text
        return super()._get_help_string(action)


def unrecognized_arguments(parser: argparse.ArgumentParser, extras: list[str]) -> str:
    """The message for arguments that ``parser`` (the command that was given) does not know:
    ``"unrecognized arguments: --seeed 3; did you mean --seed?"`` for the closest option of
    that command."""
    import difflib

    text = f"unrecognized arguments: {' '.join(extras)}"
    options = [s for a in parser._actions for s in a.option_strings if s.startswith("--")]
    for extra in extras:
        if extra.startswith("--"):
            close = difflib.get_close_matches(extra.split("=", 1)[0], options, n=1, cutoff=0.6)
            if close:
                return f"{text}; did you mean {close[0]}?"
    return text


def add_command(
    subparsers: Any, name: str, *, help: str, description: str, epilog: str
) -> argparse.ArgumentParser:
    """Add the parser of one (sub)command with the shared :class:`Formatter`; its epilog ends
    with the table of exit statuses (:data:`EXIT_STATUS_HELP`) unless it states them."""
    if "Exit status:" not in epilog:
        epilog = f"{epilog}\n{EXIT_STATUS_HELP}"
    parser = subparsers.add_parser(
        name, help=help, description=description, epilog=epilog, formatter_class=Formatter
    )
    parser.set_defaults(command_parser=parser)  # the innermost command's wins (main)
    return parser


def add_actions(parser: argparse.ArgumentParser, dest: str) -> Any:
    """The required ``ACTION`` subparsers of a command group (``params check``, ...)."""
    sub = parser.add_subparsers(dest=dest, metavar="ACTION")
    sub.required = True
    return sub


def add_json_argument(p: argparse.ArgumentParser) -> None:
    """``--json``: the result as one JSON object on stdout (:class:`Out`)."""
    p.add_argument("--json", action="store_true", help=JSON_HELP)


def add_machine_argument(
    p: argparse.ArgumentParser, *, default: str | None = "default", help: str = MACHINE_HELP
) -> None:
    """``--machine``: a config under configs/machines/ or a YAML path."""
    p.add_argument("--machine", default=default, help=help)


def add_mold_argument(
    p: argparse.ArgumentParser, *, default: str | None = None, help: str = MOLD_HELP
) -> None:
    """``--mold``: a config under configs/molds/ or a YAML path."""
    p.add_argument("--mold", default=default, help=help)


def add_scenario_argument(p: argparse.ArgumentParser) -> None:
    """``--scenario``: a config under configs/scenarios/ or a YAML path."""
    p.add_argument("--scenario", default="form-injection", help=SCENARIO_HELP)


def add_controller_argument(p: argparse.ArgumentParser) -> None:
    """``--controller``: ``mpc``, ``mpc-paper``, ``soa`` or a controller file."""
    from immhil.config import CONTROLLER_HELP

    p.add_argument("--controller", default="mpc", help=CONTROLLER_HELP)


def add_seed_argument(
    p: argparse.ArgumentParser, *, help: str = "seed of the sensor noise"
) -> None:
    """``--seed`` (an int, default 0)."""
    p.add_argument("--seed", type=int, default=0, help=help)


def add_noise_arguments(p: argparse.ArgumentParser) -> None:
    """``--seed`` of the sensor noise and ``--no-noise``; see :func:`noise_seed`."""
    add_seed_argument(p)
    p.add_argument("--no-noise", action="store_true", help="noise-free sensors")


def noise_seed(args: argparse.Namespace) -> int | None:
    """The sensor-noise seed of :func:`add_noise_arguments` (``None``: noise-free)."""
    return None if args.no_noise else args.seed


def add_out_argument(p: argparse.ArgumentParser, help: str, *, default: str | None = None) -> None:
    """``--out``: where the command writes its files."""
    p.add_argument("--out", default=default, help=help)


RUN_DIR_HELP = (
    "{what}; default: {default}. A run never replaces an earlier one: an --out that exists "
    "and is not empty is refused (exit status 2) unless --overwrite"
)


def add_run_dir_arguments(
    p: argparse.ArgumentParser, what: str, *, default: str = "a new runs/{command}-<UTC time>"
) -> None:
    """``--out`` and ``--overwrite`` of a command that writes a run directory
    (:func:`claim_out`); ``default`` says where it writes without ``--out``."""
    p.add_argument(
        "--out", default=None, metavar="DIR",
        help=RUN_DIR_HELP.format(what=what, default=default.format(command=p.prog.split()[-1])),
    )  # fmt: skip
    p.add_argument(
        "--overwrite", action="store_true",
        help="replace the run in a non-empty --out: it is emptied first, so no file of the "
        "earlier run survives; refused for a directory that holds no immhil run (no "
        ".immhil-run, metrics.json or cycles.csv at its top)",
    )  # fmt: skip


def claim_out(
    args: argparse.Namespace, out: Out, command: str, *, needed: int = 0,
    reserve: int | None = None, optional: bool = False,
) -> Path | None:  # fmt: skip
    """The run directory of this run (:func:`immhil.record.rundir.claim_run_dir`): ``--out``,
    or a new ``runs/<command>-<UTC time>`` (said in one line), or None when ``optional`` and
    no ``--out`` was given (the command then writes nothing). ``needed``: the command's
    estimate of what it writes [bytes], checked against the free space."""
    from immhil.record.rundir import RESERVE_BYTES, claim_run_dir

    if optional and not args.out:
        return None
    rd = claim_run_dir(
        args.out or None, command, overwrite=args.overwrite, needed=needed,
        reserve=RESERVE_BYTES if reserve is None else reserve,
    )  # fmt: skip
    if rd.new:
        out.text(f"run directory: {rd.path}")
    return rd.path


def release_reserve(out_dir: Path | None) -> None:
    """Before the files of a run's end: the space the run directory's marker held
    (:meth:`immhil.record.rundir.RunDir.release`)."""
    from immhil.record.rundir import RunDir

    if out_dir is not None:
        RunDir(out_dir, False).release()


def progress_enabled(args: argparse.Namespace) -> bool:
    """Progress bars on stderr unless ``immhil -q``."""
    return args.quiet == 0


# --- running ---------------------------------------------------------------------------------


@contextlib.contextmanager
def stop_on_signals() -> Iterator[StopRequest]:
    """SIGINT and SIGTERM set the yielded :class:`~immhil.signals.StopRequest` (no lock, any
    number of signals); the previous handlers come back on exit, unless a signal stopped the
    command: then later ones are ignored until the process exits with the first one's
    status (128 + its number)."""
    with _stop_on_signals(ignore_after_stop=True) as stop:
        yield stop


def _print_quality(out: Out, m: dict) -> None:
    """A run on the bus: mode, deadline misses (in real time split into TPDO time-outs, late
    TPDOs, late RPDOs, and the late SYNCs) and held cycles (count and per 10^4 cycles),
    receive latency p99; a warning when more than 1 % of the cycles missed their deadline."""
    if "mode" not in m:
        return  # a simulation: no bus, no deadlines
    n = max(int(m.get("cycles") or 0), 1)
    misses = int(m.get("deadline_misses") or 0)
    held = int((m.get("safety") or {}).get("held_cycles") or 0)
    lat = (m.get("timing") or {}).get("rx_latency_p99_us")
    split = ""
    if m["mode"] == "real-time" and "rpdo_late" in m:  # the loop's counts, each cycle once
        split = (
            f": {m['tpdo_timeouts']} TPDO time-outs, {m['tpdo_late']} late TPDOs, "
            f"{m['rpdo_late']} late RPDOs; {m['sync_late']} late SYNCs"
        )
    text = (
        f"  {m['mode']}: deadline misses {misses} ({misses / n * 1e4:.0f} per 10^4{split}), "
        f"held cycles {held} ({held / n * 1e4:.0f} per 10^4)"
    )
    if lat is not None:
        text += f", receive latency p99 {lat:.0f} us"
    out.text(text)
    if m["mode"] == "real-time" and misses / n > 0.01:
        out.text(
            f"  warning: {misses / n:.1%} of the cycles missed their deadline: this machine "
            "does not keep the 1 ms loop (run --lockstep, or see tools/bench_loop.py)"
        )


def print_metrics(out: Out, m: dict) -> None:
    """The metrics of one cycle (paper Tab. I/II) as a few lines of text; a phase that never
    ran says so (:func:`~immhil.record.metrics.phase_lines`, the wording of the reports)."""
    from immhil.record.metrics import limit_line, phase_lines

    lines = phase_lines(m)
    if not lines:
        out.text("  no cycles ran")
        return
    for line in lines:
        out.text(f"  {line}")
    s = m.get("solver") or {}
    if s.get("median_us") is not None:
        out.text(
            f"  controller step: median {s['median_us']:.1f} us, p99 {s['p99_us']:.1f} us, "
            f"max {s['max_us']:.1f} us, max iterations {s['max_iterations']}"
        )
    ex = m.get("extra", {})
    if "switchover_time_s" in ex:
        settle = ex.get("pack_settling_time_s")
        out.text(
            f"  switch-over at {ex['switchover_time_s']:.3f} s, x_s "
            f"{ex['switchover_position_mm']:.1f} mm; pressure rise after it "
            f"{ex['pack_p_rise_after_switchover_bar']:.2f} bar, overshoot beyond p_h^d "
            f"{ex['pack_p_overshoot_bar']:.2f} bar, settling "
            + ("not settled" if settle is None else f"{settle:.3f} s")
        )
    limits = limit_line(m.get("extra", {}))
    if limits is not None:
        out.text(f"  {limits}")
    _print_quality(out, m)
    if not m.get("completed", True):
        why = m.get("stop_reason")
        out.text("  note: the cycle did not complete" + (f" ({why})" if why else ""))


__all__ = [
    "EXIT_FAILED",
    "EXIT_INTERRUPTED",
    "EXIT_OK",
    "EXIT_OUTPUT",
    "EXIT_SAFE_STOP",
    "EXIT_STATUS_HELP",
    "EXIT_TERMINATED",
    "EXIT_UNREACHABLE",
    "EXIT_USAGE",
    "Formatter",
    "Out",
    "add_actions",
    "add_command",
    "add_controller_argument",
    "add_json_argument",
    "add_machine_argument",
    "add_mold_argument",
    "add_target_arguments",
    "add_noise_arguments",
    "add_out_argument",
    "add_run_dir_arguments",
    "add_scenario_argument",
    "add_seed_argument",
    "claim_out",
    "noise_seed",
    "print_metrics",
    "progress_enabled",
    "release_reserve",
    "stop_on_signals",
    "target_of",
    "unrecognized_arguments",
]
