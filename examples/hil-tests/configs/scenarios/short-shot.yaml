# A user's own scenario: a short shot into the thick plate, 60 mm/s, 0.3 s of packing at 25 bar.
name: short-shot
description: short shot into the thick plate
mold: thick-plate
x_start_mm: 60.0
velocity_profile:         # v_s^d(x_s), mm -> mm/s, negative = injecting
  - [60.0, -60.0]
  - [0.0, -60.0]
pressure_limit_bar: 55.0
switchover: {position_mm: 25.0}
packing_profile:          # p_h^d(t) after switch-over, s -> bar
  - [0.0, 25.0]
  - [0.3, 25.0]
