"""``immhil params check | download | upload | verify`` (docs/design.md section 5).

``check`` validates a machine (and mold) file and prints what follows from it; the other three
move the drive parameters of the machine YAML by SDO (:mod:`immhil.bus.driveparams`).
"""

from __future__ import annotations

import argparse
from typing import Any

from immhil.cli.common import (
    EXIT_FAILED,
    EXIT_OK,
    MACHINE_HELP,
    Out,
    add_actions,
    add_command,
    add_json_argument,
    add_machine_argument,
    add_mold_argument,
    add_out_argument,
    add_target_arguments,
    target_of,
)

_DERIVED_LABELS = {
    "A_ac_cm2": ("antechamber area A_ac", "cm^2"),
    "A_ci_cm2": ("cylinder area A_ci (each of 2)", "cm^2"),
    "intensification_2Aci_over_Aac": ("intensification 2 A_ci / A_ac", "-"),
    "v_s_max_mm_s": ("max screw speed (n_max, no leakage)", "mm/s"),
    "q_pump_max_l_min": ("max pump flow", "l/min"),
    "p_ac_at_p_h_max_bar": ("melt pressure at p_h,max", "bar"),
    "tau_pump_at_p_h_max_Nm": ("pump torque at p_h,max", "Nm"),
    "tau_max_Nm": ("motor torque limit", "Nm"),
    "p_h_reachable_at_tau_max_bar": ("p_h the torque limit can hold", "bar"),
    "eta_vol_at_p_h_max": ("eta_vol at p_h,max", "-"),
    "time_to_n_max_ms": ("0 -> n_max at dn_min", "ms"),
}
"""Key of :func:`immhil.plant.analysis.derived_quantities` -> (label, unit)."""


def cmd_params_check(args: argparse.Namespace, out: Out) -> int:
    """Validate a machine (and mold) file, print derived quantities and eigenvalues."""
    from immhil.config import load_machine, load_mold
    from immhil.plant.analysis import derived_quantities, format_eigenvalues, operating_points

    machine = load_machine(args.machine)
    mold = load_mold(args.mold) if args.mold else None
    derived = derived_quantities(machine)
    out.text(f"machine '{machine.name}' ({machine.source}): valid")
    if mold is not None:
        out.text(f"mold '{mold.name}' ({mold.source}): valid")
    out.text("")
    out.text("derived quantities")
    for key, (label, unit) in _DERIVED_LABELS.items():
        out.text(f"  {label:<38} {derived[key]:>10.4g} {unit}")
    if derived["tau_pump_at_p_h_max_Nm"] > derived["tau_max_Nm"]:
        out.text("  note: the motor cannot hold p_h,max; the torque limit bounds the pressure")
    out.text("")
    pts = operating_points(machine, mold)
    out.text("eigenvalues of the linearised models [1/s] (paper Sec. II)")
    for pt in pts:
        out.text(f"  {pt.name}")
        out.text(f"    complete (1)-(6): {format_eigenvalues(pt.complete)}")
        out.text(f"    reduced (11):     {format_eigenvalues(pt.reduced)}")
    out.text("  the fast complex pair of the complete model (v_s and F_s, eq. (8)) is what the")
    out.text("  reduction removes; paper, filling: reduced {-25.7, -7.47, -0.04}, complete")
    out.text("  {-35.5 +- 696i, -25.0, -7.49, -0.04}")
    out.result(
        {
            "machine": machine.name,
            "mold": mold.name if mold else None,
            "valid": True,
            "derived": derived,
            "operating_points": [
                {
                    "name": pt.name,
                    "state": list(pt.X),
                    "tau_el_Nm": pt.tau_el,
                    "eigenvalues_complete": list(pt.complete),
                    "eigenvalues_reduced": list(pt.reduced),
                }
                for pt in pts
            ],
        }
    )
    return EXIT_OK


def _drive_params_table(out: Out, res: dict, compare: bool) -> None:
    out.text(f"  {'parameter':<20} {'objects':<20} {'drive':>12} {'machine YAML':>14}  verdict")
    for r in res["params"]:
        drive = "absent" if r.drive_value is None else f"{r.drive_value:.6g}"
        yaml_v = "" if r.yaml_value is None else f"{r.yaml_value:.6g}"
        verdict = r.verdict.value if (compare and r.verdict is not None) else ""
        note = " (HIL emulation)" if r.emulation else ""
        out.text(
            f"  {r.key:<20} {r.objects:<20} {drive:>12} {yaml_v:>14}  {verdict}{note}  [{r.unit}]"
        )


def cmd_params_drive(args: argparse.Namespace, out: Out) -> int:
    """upload / download / verify the drive parameters of the machine YAML by SDO."""
    import datetime as _dt
    from pathlib import Path

    from immhil.bus import driveparams
    from immhil.commissioning.checks import params_command
    from immhil.config import load_machine

    action = args.params_command
    target = target_of(args)
    machine = load_machine(args.machine) if (args.machine or action != "upload") else None
    res = params_command(target, action, machine, timeout=args.timeout)
    where = f"drive node {target.drive_node} on {target.where()} ({target.eds('drive')})"
    what = {
        "upload": "read from",
        "download": "written to and read back from",
        "verify": "compared on",
    }[action]
    against = f" against machine '{machine.name}' ({machine.source})" if machine else ""
    out.text(f"drive parameters {what} {where}{against}")
    out.text(f"  rated torque 0x6076: {res['rated_torque_Nm']:g} Nm")
    _drive_params_table(out, res, machine is not None)
    mismatches = [r for r in res["params"] if r.verdict is driveparams.Verdict.MISMATCH]
    if machine is not None:
        out.text("verdict: " + ("OK" if not mismatches else f"{len(mismatches)} MISMATCH"))
    files = []
    if action == "upload" and args.out:
        header = (
            f"drive parameters uploaded from {where}\n"
            f"at {_dt.datetime.now().isoformat(timespec='seconds')} by immhil params upload;\n"
            "merge over a machine file (the drive section) or compare with it"
        )
        path = Path(args.out)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(driveparams.yaml_fragment(res["params"], header))
        files.append(str(path))
        out.text(f"wrote {path}")
    out.result(
        {
            "action": action,
            "machine": machine.name if machine else None,
            "rated_torque_Nm": res["rated_torque_Nm"],
            "params": [r.as_dict() for r in res["params"]],
            "ok": res["ok"],
            "files": files,
        }
    )
    if action == "upload":
        return EXIT_OK
    return EXIT_OK if res["ok"] else EXIT_FAILED


_DRIVE_ACTIONS = (
    (
        "download",
        "write the machine YAML's drive limits to the drive by SDO and read them back",
        "Write the drive parameters the machine YAML defines (max motor speed 0x6080, max "
        "torque 0x6072 in per mille of the rated torque 0x6076, interpolation period "
        "0x60C2, slew limits 0x2201) by SDO, read each back, then compare all of them "
        "(0x2202, the emulated delay, is compared but never written). Exit status 1 on a "
        "mismatch.",
        "immhil params download --bus local --machine default",
    ),
    (
        "upload",
        "read the drive's limits by SDO and print them in machine YAML units",
        "Read the drive parameters the machine YAML defines from the drive and print them "
        "in the YAML's units (next to the machine YAML's values with --machine); --out "
        "writes them as a machine YAML fragment (the drive section).",
        "immhil params upload --bus local --machine default --out drive-upload.yaml",
    ),
    (
        "verify",
        "compare the drive's limits with the machine YAML (exit 1 on a mismatch)",
        "Read the drive parameters from the drive and compare each with the machine YAML "
        "(as the raw values a download would write): ok, or mismatch with both values. "
        "0x2202 (the emulated delay) is compared if the drive has it. Exit status 1 on a "
        "mismatch.",
        "immhil params verify --bus local --machine default --json",
    ),
)
"""(action, help, description, example) of the SDO actions of ``immhil params``."""


def add_subparser(subparsers: Any) -> None:
    """Register ``immhil params`` and its actions."""
    p_params = add_command(
        subparsers,
        "params",
        help="check machine parameters; upload, download, verify them on the drive",
        description="Validate machine and mold files and show what follows from them; "
        "write the drive limits they define to the drive, read them back, compare them.",
        epilog="Examples:\n  immhil params check --machine default\n"
        "  immhil params verify --bus local --machine default",
    )
    psub = add_actions(p_params, "params_command")
    p_check = add_command(
        psub,
        "check",
        help="validate, print derived quantities and model eigenvalues",
        description="Validate a machine file (and optionally a mold), print derived quantities "
        "(areas, max screw speed, max pump flow, pump torque at max pressure) and the "
        "eigenvalues of the complete and the reduced model at a filling and a packing point.",
        epilog="Example:\n  immhil params check --machine default --mold plate --json",
    )
    add_machine_argument(p_check)
    add_mold_argument(p_check, help="mold name or YAML path (optional)")
    add_json_argument(p_check)
    p_check.set_defaults(func=cmd_params_check)

    for action, hlp, desc, example in _DRIVE_ACTIONS:
        upload = action == "upload"
        p_a = add_command(
            psub, action, help=hlp, description=desc, epilog=f"Example:\n  {example}"
        )
        add_machine_argument(
            p_a,
            default=None if upload else "default",
            help=MACHINE_HELP + (" (optional)" if upload else ""),
        )
        add_target_arguments(p_a)
        p_a.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for it")
        if upload:
            add_out_argument(p_a, "write a machine YAML fragment here")
        add_json_argument(p_a)
        p_a.set_defaults(func=cmd_params_drive)
