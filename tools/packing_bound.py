"""A lower bound on Tab. II's packing error: the least mean |p_h - p_h^d| any controller could
reach on a melt-cushion scenario, on an idealised plant (issue 32).

Usage::

    python tools/packing_bound.py [--scenario melt-cushion-soft] [--controller mpc]
                                  [--v-margin 0] [--json]

The packing phase's pressure is moved by the screw: ``dp_h/dt = -k v_s`` with ``k`` [bar/mm]
the melt cushion's stiffness, the screw velocity ``v_s`` bounded by the scenario's ``v_s^d``
(``v_s >= v_s^d - margin``, Tab. II's "max v_s < v_s^d") and its acceleration by the drive's
ramp ``dn_min .. dn_max`` through ``g`` [mm/s per rpm], the screw velocity per pump speed. The
least L1 error of such a pressure against the scenario's ``p_h^d(t)`` from the state at the
switch-over is a linear programme (1 ms steps over the packing profile; scipy's HiGHS).

``k``, ``g`` and the state at the switch-over are measured from the offline simulation of the
scenario with ``--controller`` on the nominal machine (the plant's true states): ``k`` the
median of ``(dp_h/dt) / (-v_s)`` and ``g`` the median of ``v_s / n_p`` over the packing samples
with ``|v_s| >= 20 mm/s``. The idealisation makes the bound optimistic, so it is a lower bound
for the real loop: no delay (the loop's is 3 ms), no speed-loop lag, no oil compliance between
pump and cylinder, no sensor noise (the metric's received pressure adds about 0.02 bar). One
approximation goes the other way: ``k`` is constant, where the melt stiffens with pressure
(``beta_ac`` of (2)), so the bound is an estimate; tests/tools/test_packing_bound.py checks it
stays below every controller's error in every window.

Prints the bound, the controller's own error on the true pressure and on the received one,
and both per transient (switch-over, the steps of the profile).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence

import numpy as np
import scipy.sparse as sp
from scipy.optimize import linprog

from immhil.config import load_machine, load_mold, load_scenario
from immhil.control.factory import build_controller
from immhil.errors import ConfigError
from immhil.experiments.sim import simulate
from immhil.units import RPM


def measured_plant(machine: object, sc: object, controller: str, seed: int = 0) -> dict:
    """``k`` [bar/mm], ``g`` [mm/s per rpm], the switch-over state and the controller's errors
    from the nominal simulation of the scenario ``sc`` on ``machine``."""
    res = simulate(machine, load_mold(sc.mold), sc, build_controller(controller, machine, sc),
                   seed=seed)  # fmt: skip
    c = res.columns
    pk = np.flatnonzero(c["phase"] == 1)
    p = c["p_h_true"][pk] / 1e5
    v = c["v_s_true"][pk] * 1e3
    n = c["n_p_true"][pk] / RPM
    dp = np.gradient(p, c["t"][pk])
    fast = np.abs(v) >= 20.0
    if fast.sum() < 10:
        raise ConfigError(f"{sc.name}: the screw never moves at 20 mm/s in packing")
    return {
        "k_bar_per_mm": float(np.median(dp[fast] / -v[fast])),
        "g_mm_s_per_rpm": float(np.median(v[fast] / n[fast])),
        "p0_bar": float(p[0]),
        "v0_mm_s": float(v[0]),
        "t_pack": c["t_pack"][pk],
        "p_true": p,
        "p_received": c["p_h"][pk] / 1e5,
        "p_d": c["p_d"][pk] / 1e5,
    }


def lp_bound(t: np.ndarray, p_d: np.ndarray, p0: float, v0: float, k: float, v_min: float,
             a_min: float, a_max: float) -> np.ndarray:  # fmt: skip
    """The pressure of least mean |p - p_d| on the grid ``t`` (uniform) with ``p' = -k v``,
    ``v >= v_min``, ``a_min <= v' <= a_max`` from ``(p0, v0)`` (bar, mm/s, mm/s^2)."""
    n = t.size - 1
    h = float(t[1] - t[0])
    NP = n + 1
    iv, ia, ie = NP, 2 * NP, 2 * NP + n
    NV = ie + NP
    r_, c_, v_ = [0, 1], [0, iv], [1.0, 1.0]
    beq = [p0, v0]
    for j in range(n):
        row = 2 + 2 * j
        r_ += [row, row, row]
        c_ += [j + 1, j, iv + j]
        v_ += [1.0, -1.0, k * h]  # p_{j+1} = p_j - k h v_j
        r_ += [row + 1, row + 1, row + 1]
        c_ += [iv + j + 1, iv + j, ia + j]
        v_ += [1.0, -1.0, -h]  # v_{j+1} = v_j + h a_j
        beq += [0.0, 0.0]
    Aeq = sp.csr_matrix((v_, (r_, c_)), shape=(len(beq), NV))
    j = np.arange(NP)
    Aub = sp.csr_matrix(
        (np.r_[np.ones(NP), -np.ones(NP), -np.ones(NP), -np.ones(NP)],
         (np.r_[2 * j, 2 * j, 2 * j + 1, 2 * j + 1], np.r_[j, ie + j, j, ie + j])),
        shape=(2 * NP, NV),
    )  # fmt: skip
    bub = np.empty(2 * NP)
    bub[0::2] = p_d  # p - e <= p_d
    bub[1::2] = -p_d  # -p - e <= -p_d
    cost = np.zeros(NV)
    cost[ie:] = 1.0 / NP
    bounds = [(None, None)] * NP + [(v_min, None)] * NP + [(a_min, a_max)] * n + [(0, None)] * NP
    res = linprog(cost, A_ub=Aub, b_ub=bub, A_eq=Aeq, b_eq=beq, bounds=bounds, method="highs")
    if res.status != 0:
        raise RuntimeError(f"the linear programme failed: {res.message}")
    return np.asarray(res.x[:NP])


def windows(
    t_profile: Sequence[float], p_profile: Sequence[float]
) -> list[tuple[str, float, float]]:
    """The switch-over (the first 0.2 s) and each change of the profile's pressure (0.1 s
    before it starts to 0.2 s after it ends)."""
    out = [("switch-over", 0.0, 0.2)]
    pts = list(zip(t_profile, p_profile, strict=True))
    for (a, pa), (b, pb) in zip(pts, pts[1:], strict=False):
        if pa != pb:
            out.append((f"step at {a:g} s", a - 0.1, b + 0.2))
    return out


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--scenario", default="melt-cushion-soft")
    ap.add_argument("--controller", default="mpc")
    ap.add_argument(
        "--v-margin", type=float, default=0.0,
        help="mm/s the screw may exceed v_s^d (Tab. II nominal: the paper 6.5)",
    )  # fmt: skip
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    try:
        sc = load_scenario(args.scenario)
        if any(load_mold(sc.mold).k_tab):
            ap.error(
                f"{sc.name}: its mold {sc.mold!r} takes melt (conductance > 0); the bound holds "
                "for a closed nozzle only (a melt-cushion scenario)"
            )
        machine = load_machine("default")
        m = measured_plant(machine, sc, args.controller)
    except ConfigError as e:
        ap.error(str(e).splitlines()[0])
    g = m["g_mm_s_per_rpm"]
    # the screw's acceleration from the pump's ramp (g > 0: v_s and n_p share their sign)
    drive = machine.drive
    a_lo, a_hi = sorted((drive.dn_min / RPM * g, drive.dn_max / RPM * g))
    v_min = min(sc.v_v) * 1e3 - args.v_margin
    t = m["t_pack"]
    p_d = m["p_d"]
    p_lp = lp_bound(t - t[0], p_d, m["p0_bar"], m["v0_mm_s"], m["k_bar_per_mm"], v_min, a_lo, a_hi)
    rows = {}
    for name, a, b in windows(sc.pack_t, sc.pack_p):
        w = (t >= a) & (t < b)
        rows[name] = {
            key: float(np.abs(p[w] - p_d[w]).sum() / t.size)
            for key, p in (("bound", p_lp), ("true", m["p_true"]), ("received", m["p_received"]))
        }
    total = {
        key: float(np.abs(p - p_d).mean())
        for key, p in (("bound", p_lp), ("true", m["p_true"]), ("received", m["p_received"]))
    }
    out = {
        "scenario": sc.name,
        "controller": args.controller,
        "k_bar_per_mm": m["k_bar_per_mm"],
        "g_mm_s_per_rpm": g,
        "v_min_mm_s": v_min,
        "a_mm_s2": [a_lo, a_hi],
        "mean_abs_p_error_bar": total,
        "windows": rows,
    }
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"{sc.name}: k = {m['k_bar_per_mm']:.2f} bar/mm, g = {g:.4f} mm/s per rpm, "
          f"v_s >= {v_min:.2f} mm/s, dv_s/dt in [{a_lo:.0f}, {a_hi:.0f}] mm/s^2")  # fmt: skip
    print(f"mean |p_h - p_h^d| [bar]      bound   {args.controller} (true)   (received)")
    for name, r in list(rows.items()) + [("whole packing", total)]:
        print(f"  {name:24s} {r['bound']:7.3f}   {r['true']:10.3f}   {r['received']:10.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
