# Form injection as in the paper's Fig. 7 / Tab. I: start near maximum speed to reach the
# pressure limit quickly, then slower, close to the limit; position switch-over, then 30 bar.
name: form-injection-p40
description: form injection, plate mold, pressure limit 40 bar
mold: plate               # default mold of this scenario
x_start_mm: 120.0
velocity_profile:         # desired screw velocity v_s^d(x_s), mm -> mm/s, negative = injecting
  - [120.0, -110.0]       # fast start, near the maximum speed
  - [75.0, -110.0]
  - [65.0, -60.0]         # then slower (a 10 mm ramp, as a profile editor makes it)
  - [0.0, -60.0]
pressure_limit_bar: 40.0  # p_h^max during filling
switchover: {position_mm: 25.0}
packing_profile:          # p_h^d(t) after switch-over, s -> bar, linear in between
  - [0.0, 30.0]
  - [1.5, 30.0]
