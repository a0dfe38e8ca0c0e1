# The industrial state-of-the-art (SOA) baseline of the paper's Sec. IV-B: PID velocity control
# with a trajectory planner during filling, an override PI pressure limiter, PI pressure control
# with feedforward during packing (immhil.control.baseline.SOAController). Tuned for the default machine
# with the 3 ms loop delay (2 cycles drive + 1 cycle computation); the reasoning and the margins
# are in the docstring of immhil.control.baseline. Fixed gains: no gain scheduling, as on the machine.
name: soa
type: soa
measurement:                  # first-order low-pass filters (0 = off)
  velocity_filter_ms: 2.0     # on the backward difference of x_s: v_s estimate (2 um position
                              # noise -> ~1 mm/s velocity noise)
  acceleration_filter_ms: 2.0 # on the backward difference of the v_s estimate (D-term)
  pressure_filter_ms: 2.0     # on p_h: +8 dB gain margin at the screw's mechanical resonance
                              # (~650 rad/s) for the pressure loops
planner:                      # velocity reference = v_s^d(x_s), rate limited
  accel_fraction: 0.8         # of the screw acceleration the drive's dn_min/dn_max allow
  speed_fraction: 0.95        # of the screw speed n_max allows (headroom for the PID)
  feedback_delay_ms: 3.0      # setpoint symmetrisation: the PID compares v_s with the planned
  feedback_lag_ms: 7.0        # reference delayed and lagged like the feedforward path (3 ms
                              # delay; drive speed loop ~5 ms + velocity filter 2 ms), so it
                              # corrects real errors, not the feedforward's own lag
velocity:                     # filling: PID on v_ref - v_s, output n_p^d, plus feedforward
  kp_rpm_per_mm_s: 11.0       # 0.6 of the inverse plant gain 2 A_ci / V_th = 19.1 rpm per mm/s
  ki_rpm_per_mm: 1900.0       # rpm/s per mm/s; integral action time T_n = 5.8 ms
  kd_rpm_per_mm_s2: 0.01      # on the measured acceleration, not on the error
pressure_limit:               # filling: override PI on p_h^max - p_h, takes over by min-selection
  kp_rpm_per_bar: 100.0
  ki_rpm_per_bar_s: 2000.0    # T_n = 50 ms, near the pressure pole of the filling mold (~35 rad/s)
packing:                      # PI on p_h^d(t) - p_h with pressure-rate feedforward
  kp_rpm_per_bar: 90.0
  ki_rpm_per_bar_s: 1200.0    # T_n = 75 ms
  ff_gain_bar_per_rev: 26.0   # commissioned |dp_h/dt| per |n_p| (bar/s per rev/s) at a mid-stroke
                              # point; the true value ranges from ~12 to ~42 over stroke/pressure
