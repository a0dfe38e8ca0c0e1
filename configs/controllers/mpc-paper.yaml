# The paper's MPC exactly as printed: estimator (Tab. III) and MPC (Tab. IV) tuning, normalised
# with the machine's reference values (p_ref, n_ref, x_ref, v_ref, dn_ref) and limits (tau_max),
# and the velocity penalty (26) with v_s^d evaluated at x_s,j as printed. Kept to reproduce the
# paper; immhil's default is mpc.yaml (the same structure, retuned for the default machine).
# T_s comes from the machine (drive.T_s_ms).
name: mpc-paper
type: mpc
estimator:                # Tab. III
  lambda_p: 1000.0        # 1/s
  lambda_q_norm: 1400.0   # lambda_q / (q_ref/p_ref)^2
  v_sq1_norm: 0.2         # v_s,q1 / v_ref
  f_min: 0.1
mpc:                      # Tab. IV
  N_p: 10                 # T_p = N_p T_s = 10 ms
  N: 6                    # prediction steps, horizon N T_p = 60 ms
  N_td: 3                 # total delay T_td = N_td T_s (drive 2 ms + solver 1 ms)
  Q_xs_norm: 0.1          # Q_xs x_ref^2
  Q_ph_norm: 20.0         # Q_ph,j p_ref^2, j < N
  Q_ph_N_norm: 20.0       # Q_ph,N p_ref^2 / N
  R_tau_norm: 0.15        # R_tau tau_max^2
  Gamma_ph_norm: 20.0     # Gamma_ph p_ref^2 (Tab. IV prints p_ref; squared for a dimensionless cost)
  Gamma_np_norm: 100.0    # Gamma_np n_ref^2
  Gamma_tau_norm: 1.0e+5  # Gamma_tau tau_max^2
  Gamma_dnp_norm: 20.0    # Gamma_dnp dn_ref^2
  Gamma_vs_norm: 100.0    # Gamma_vs,j v_ref^2 for j <= Gamma_vs_stages, 0 after
  Gamma_vs_stages: 3
  r: 0.95
  e_s_max_norm: 0.3       # e_s^max / D_s
  N_it: 10
  dtau_max_norm: 0.004    # delta tau_max / tau_max (0.4 %)
  jacobians: frozen       # frozen (paper) | exact
  iteration: paper        # App. B as printed (the default)
  vs_bound_at: stage_end  # (26) as printed: v_s^d(x_s,j)
