# Default machine: a plausible mid-size servo-pump driven injection unit (clamping force class
# 1000-2000 kN). Started from docs/plant-parameters.md (the paper publishes no
# machine parameters); where a value differs from that document or is not in it, the comment
# says why. Keys carry their unit when it is not SI; immhil.config converts to SI.
name: default
screw:
  D_s_mm: 45.0                 # screw diameter; A_ac = D_s^2 pi/4 = 15.90 cm^2
  intensification_ratio: 10.0  # 2 A_ci / A_ac; A_ci = 79.52 cm^2 per cylinder (two cylinders)
  m_s_kg: 194.0                # screw, pistons, rods; sets the fast pair (~696 rad/s)
  d_s_Ns_m: 1.19e+4            # viscous part of F_fr [N s/m]; sets the fast pair's real part
  F_c_N: 800.0                 # Coulomb part of F_fr (seals, screw in barrel). Not in the
                               # reference doc: ~0.5 bar over the 2 A_ci = 159 cm^2 pistons,
                               # small against the hydraulic forces as the paper says
  v_eps_mm_s: 2.0              # smoothing velocity of sign(v_s) in F_fr (keeps the ODE smooth)
  x_0_mm: 30.0                 # dead volume x_0 A_ac at x_s = 0 (cushion, nozzle, check ring)
  x_max_mm: 150.0              # stroke end (fully retracted). The reference doc gives shot
                               # strokes of 50-120 mm; 150 mm leaves room above x_start = 120
  r_s_mm_per_bar: 5.0e-4       # screw stiffness term of eq. (2), = 5e-12 m/Pa
hydraulics:
  V_p_cm3: 2000.0              # piping and hoses
  V_ci0_cm3: 1393.0            # one cylinder at x_s = 0 (screw at the front). The reference
                               # doc's 0.2e-3 m^3 cannot be the volume at x_s = 0: eq. (4) uses
                               # V_ci0 - A_ci x_s, and A_ci x_max = 1193 cm^3, so 200 cm^3 would
                               # go negative. We keep 200 cm^3 as the residual volume at the
                               # stroke end: V_ci0 = 1193 + 200 = 1393 cm^3
  beta_p_bar: 8000.0           # effective bulk modulus of the supply line (hoses, air), 0.8e9 Pa
  beta_ci_bar: 13000.0         # oil in the steel cylinders, 1.3e9 Pa
  rho_0_kg_m3: 870.0           # mineral oil ISO VG 46
  rho_K_bar: 15000.0           # rho_h = rho_0 (1 + p_h / rho_K), rho_K = 1.5e9 Pa
  p_0_bar: 1.0                 # ambient
  p_h_max_bar: 210.0           # machine's maximum hydraulic pressure (not in the reference
                               # doc; a usual rating of such units)
pump:
  V_th_cm3: 50.0               # displacement per revolution (internal gear pump)
  J_p_kg_m2: 0.026             # motor + pump
  c_vol_per_bar: 1.5e-4        # eta_vol = 1 - c_vol p_h = 1 - 0.15 p_h / 1000 bar
  eta_hm: 0.90                 # hydro-mechanical efficiency, constant
  tau_c_Nm: 2.0                # Coulomb friction torque (reference doc: 1-3 Nm)
  b_p_Nms_rad: 0.01            # viscous friction
  n_eps_rpm: 30.0              # smoothing speed of sign(n_p) in the friction torque
polymer:                       # polypropylene at 220 C, quadratic fit of a Tait model, 0-1000 bar
  beta_0_bar: 6590.0           # 6.59e8 Pa
  beta_1: 10.07                # dimensionless
  beta_2_per_bar: -4.75e-4     # -4.75e-9 1/Pa (beta_ac in bar = ... + beta_2 p_bar^2)
  n: 0.35                      # power-law flow index of PP melt, must be in (0, 1]
drive:
  tau_max_Nm: 220.0            # motor torque limit (reference doc: 150-250 Nm)
  n_max_rpm: 3000.0            # speed limit
  dn_min_rpm_s: -50000.0       # slew-rate limits (not in the reference doc). Asymmetric as in
  dn_max_rpm_s: 30000.0        # the paper: n_p < 0 pumps into the cylinder, so injecting
                               # accelerates with dn_min (0 -> 3000 rpm in 0.06 s, as measured
                               # in the paper); dn_max protects the pump when sucking oil
  kp_Nm_s_rad: 5.2             # inverter speed PI gain, Nm per rad/s (kp / J_p = 200 rad/s)
  tn_ms: 20.0                  # PI integral action time
  T_s_ms: 1.0                  # cycle / interpolation period (paper: T_s = 1 ms)
  delay_cycles: 2              # actuator delay (paper: ~2 ms bus + processing)
  substeps: 4                  # RK4 substeps per T_s in the plant simulation
sensors:                       # not in the reference doc: typical encoder / transducer noise
  x_noise_um: 2.0              # std dev of the screw position
  p_noise_bar: 0.05            # std dev of the hydraulic pressure
reference:                     # typical values used to normalise the paper's Tab. III/IV
  p_ref_bar: 100.0             # a typical filling/packing pressure (not published; 200 bar
                               # made the load estimator slow, lambda_q ~ 1/p_ref^2)
  n_ref_rpm: 3000.0            # n_max
  x_ref_mm: 12.0              # not published; with Q_xs x_ref^2 = 0.1 (Tab. IV) 12 mm lets
                               # the MPC use the drive's acceleration to track v_s^d (100 mm
                               # made tracking sluggish: 18 vs 5.8 mm/s mean error)
  v_ref_mm_s: 125.0            # the reference doc's "about 125 mm/s" at n_max (the ideal
                               # V_th n_max / (2 A_ci) is 157 mm/s)
  dn_ref_rpm_s: 50000.0        # |dn_min|
