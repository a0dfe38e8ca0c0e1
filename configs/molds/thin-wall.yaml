# Thin wall: a thin-walled part, high flow resistance throughout that grows slowly as the flow
# path gets longer; at 110 mm/s it fills close to a 55 bar limit from the start.
name: thin-wall
p_ref_bar: 450.0
q_ref_cm3_s: 76.0
conductance:              # screw position (mm) -> k, linear in between
  - [150.0, 1.55]
  - [100.0, 1.45]
  - [40.0, 1.2]
  - [25.0, 0.05]          # full
  - [0.0, 0.05]
