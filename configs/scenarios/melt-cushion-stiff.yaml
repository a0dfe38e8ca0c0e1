# Melt cushion as in the paper's Tab. II: nozzle closed, injection stroke D_s/2 (small melt volume: stiff).
# Slow approach until the pressure switch-over, then a step-like packing pressure profile.
name: melt-cushion-stiff
description: melt cushion, closed nozzle, x_start 22.5 mm
mold: melt-cushion        # closed nozzle
x_start_mm: 22.5
velocity_profile:         # constant -20 mm/s
  - [22.5, -20.0]
  - [0.0, -20.0]
pressure_limit_bar: 80.0
switchover: {pressure_bar: 25.0}
packing_profile:          # steps of 10 ms ramps: 30 -> 60 -> 40 bar
  - [0.0, 30.0]
  - [0.8, 30.0]
  - [0.81, 60.0]
  - [1.6, 60.0]
  - [1.61, 40.0]
  - [2.4, 40.0]
