# Plate: a flat part of even wall thickness. The flow resistance rises once mid-fill (the flow
# front reaches a rib, 85-80 mm) and steeply when the cavity is full (below 32 mm), like the
# paper's Fig. 7. Tuned to the default machine: at the form-injection profile it fills at
# ~48 bar at 110 mm/s, ~54 bar after the rib, ~44 bar at 60 mm/s, and hits the 55 bar limit
# just before the 25 mm switch-over.
# q_no = q_ref * k(x_s) * ((p_ac - p0) / p_ref) ** (1/n), eq. (3)
name: plate
p_ref_bar: 450.0          # melt pressure at which q_ref flows through the open mold (k = 1)
q_ref_cm3_s: 76.0
conductance:              # screw position (mm) -> relative conductance k, linear in between
  - [150.0, 2.0]
  - [85.0, 2.0]
  - [80.0, 1.4]           # the flow front reaches a rib: steeper pressure rise mid-fill
  - [32.0, 1.4]
  - [24.0, 0.05]          # cavity full: steep rise of the flow resistance
  - [0.0, 0.05]
