# immhil's MPC for the default machine: the paper's estimator (Tab. III) and OCP (Tab. IV
# structure, (20)-(29)), normalised with the machine's reference values (p_ref, n_ref, x_ref,
# v_ref, dn_ref) and limits (tau_max), retuned where the paper's numbers left the velocity
# tracking behind the industrial baseline on this machine (issue 4). The paper's numbers as
# printed are in mpc-paper.yaml; docs/results compares both. T_s comes from the machine.
#
# Departures from Tab. IV, each measured over the 12 form-injection runs (4 pressure limits x
# 3 molds, seed 0) and both melt cushions against the SOA baseline:
# - vs_bound_at: stage_start. (26) compares the Euler velocity of stage j, which is the
#   velocity at x_s,j-1, with v_s^d one stage further on (x_s,j): on the 110 -> 60 mm/s ramp
#   the screw ran 4.3-4.8 mm/s slow (tests/control/test_mpc.py, ramp_lag). Plate mold with the
#   weights of Tab. IV: 5.35 -> 4.99 mm/s.
# - Gamma_vs_stages 3 -> 4: with P_vs only on j <= 3, every plan deferred the catch-up of the
#   start-up position lag to j > 3, which the receding horizon never reaches; the screw ran
#   0.9 mm/s slow at constant v_s^d for the whole fill.
# - R_tau 0.15 -> 0.03 and Q_xs 0.1 -> 0.3: the tracking term had too little authority
#   against the torque smoothing to hold v_s^d when the mold's resistance rises (the velocity
#   sagged 3-4 mm/s at the end of the plate mold's fill, where the SOA's PID holds it).
# - Gamma_ph 20 -> 30 and e_s^max/D_s 0.3 -> 0.2: the stronger tracking pulls harder against
#   the soft pressure limit while it is active; these two keep the overshoot below the
#   SOA's in every run (a bounded lag of 9 mm bounds the pull).
# - iteration: line_search, jacobians: exact, dtau_max_norm 1e-4 (issue 16): App. B as
#   printed does not reach the OCP's optimum (with frozen Jacobians or r < 1 its fixed point
#   is another point: 517 of 2760 steps of the cycle ended > 1 % above the optimum, tau_0 up
#   to 4.8 Nm off); the line search ends within 1e-3 of it (tools/bench_mpc.py, docs/mpc.md).
#   The weights were tuned with App. B; the converged controller overshoots 0.05-0.08 bar
#   less and is 0.05-0.15 mm/s slower in the pressure-limited runs.
# - vs_gain_T_ms: 5 (issue 32): the velocity gain kappa_v of (26) (docs/mpc.md, "The velocity
#   gain"), off in Tab. IV. In the Monte-Carlo run with the model's oil 46 % softer than the
#   plant's, the model's screw velocity (9) was 18 % low through the pressure steps and the
#   screw ran 9.5 / 11.0 mm/s beyond v_s^d (Tab. II worst case, stiff / soft; the paper 7.1);
#   with kappa_v 4.75 / 5.5 mm/s, and Tab. I's worst case 16.25 -> 9.5 mm/s; every other cell
#   of Tab. I/II and the run-by-run table as before (at most 0.001 bar apart). Time constants
#   3-40 ms: 5 ms among the lowest everywhere (docs/mpc.md, "The velocity gain").
# Result (tools/results.py, docs/results): plate 4.90 mm/s (mpc-paper 5.35, SOA 4.95), less
# pressure overshoot than the SOA in every run (at most 2.43 bar), the lower mean velocity
# error in 11 of 12 runs (mpc-paper: 5 of 12).
name: mpc
type: mpc
estimator:                # Tab. III, unchanged
  lambda_p: 1000.0        # 1/s
  lambda_q_norm: 1400.0   # lambda_q / (q_ref/p_ref)^2
  v_sq1_norm: 0.2         # v_s,q1 / v_ref
  f_min: 0.1
mpc:                      # Tab. IV structure
  N_p: 10                 # T_p = N_p T_s = 10 ms
  N: 6                    # prediction steps, horizon N T_p = 60 ms
  N_td: 3                 # total delay T_td = N_td T_s (drive 2 ms + solver 1 ms)
  Q_xs_norm: 0.3          # Q_xs x_ref^2 (Tab. IV: 0.1)
  Q_ph_norm: 20.0         # Q_ph,j p_ref^2, j < N
  Q_ph_N_norm: 20.0       # Q_ph,N p_ref^2 / N
  R_tau_norm: 0.03        # R_tau tau_max^2 (Tab. IV: 0.15)
  Gamma_ph_norm: 30.0     # Gamma_ph p_ref^2 (Tab. IV: 20, printed as Gamma_ph p_ref; squared
                          # for a dimensionless cost)
  Gamma_np_norm: 100.0    # Gamma_np n_ref^2
  Gamma_tau_norm: 1.0e+5  # Gamma_tau tau_max^2
  Gamma_dnp_norm: 20.0    # Gamma_dnp dn_ref^2
  Gamma_vs_norm: 100.0    # Gamma_vs,j v_ref^2 for j <= Gamma_vs_stages, 0 after
  Gamma_vs_stages: 4      # (Tab. IV: 3)
  r: 0.95                 # App. B eigenvalue scaling: used by iteration: paper only
  e_s_max_norm: 0.2       # e_s^max / D_s (Tab. IV: 0.3)
  N_it: 10
  dtau_max_norm: 1.0e-4   # delta tau_max / tau_max (Tab. IV: 0.4 %; see iteration)
  jacobians: exact        # frozen (paper) | exact (see iteration)
  iteration: line_search  # paper (App. B as printed) | line_search (immhil, docs/mpc.md)
  vs_bound_at: stage_start  # (26) at x_s,j-1, where the Euler step evaluates v_s (paper: stage_end)
  vs_gain_T_ms: 5.0       # the velocity gain kappa_v of (26), its time constant (paper: none)
  vs_gain_max: 1.5        # kappa_v <= this (>= 1: the bound only gets stricter)
