# Melt cushion as in the paper's Tab. II: nozzle closed, injection stroke 2 D_s (large melt volume: soft).
# Slow approach until the pressure switch-over, then a step-like packing pressure profile.
name: melt-cushion-soft
description: melt cushion, closed nozzle, x_start 90.0 mm
mold: melt-cushion        # closed nozzle
x_start_mm: 90.0
velocity_profile:         # constant -50 mm/s: the soft cushion (2 D_s) needs 4x the
                          # screw travel per bar of the stiff one (D_s/2)
  - [90.0, -50.0]
  - [0.0, -50.0]
pressure_limit_bar: 80.0
switchover: {pressure_bar: 25.0}
packing_profile:          # steps of 10 ms ramps: 30 -> 60 -> 40 bar
  - [0.0, 30.0]
  - [0.8, 30.0]
  - [0.81, 60.0]
  - [1.6, 60.0]
  - [1.61, 40.0]
  - [2.4, 40.0]
