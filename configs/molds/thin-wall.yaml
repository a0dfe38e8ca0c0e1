# Thin-walled part: higher flow resistance throughout, falling gradually as the flow path grows,
# then full near 25 mm. q_no = q_ref * k(x_s) * ((p_ac - p0) / p_ref) ** (1/n), eq. (3).
name: thin-wall
p_ref_bar: 450.0
q_ref_cm3_s: 76.0
conductance:              # screw position (mm) -> k, linear in between
  - [150.0, 0.70]
  - [100.0, 0.65]
  - [60.0, 0.60]
  - [35.0, 0.55]
  - [25.0, 0.01]
  - [0.0, 0.01]
