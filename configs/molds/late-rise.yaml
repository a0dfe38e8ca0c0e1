# Flow resistance rises steeply late in the fill (e.g. a thick hub with thin ribs at the end).
# q_no = q_ref * k(x_s) * ((p_ac - p0) / p_ref) ** (1/n), eq. (3).
name: late-rise
p_ref_bar: 450.0
q_ref_cm3_s: 76.0
conductance:              # screw position (mm) -> k, linear in between
  - [150.0, 1.4]          # easy flow at first (thick section)
  - [60.0, 1.4]
  - [40.0, 0.6]
  - [28.0, 0.02]          # nearly full: steep pressure rise
  - [0.0, 0.02]
