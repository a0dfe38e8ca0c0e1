# A flat part. q_no = q_ref * k(x_s) * ((p_ac - p0) / p_ref) ** (1/n), eq. (3); n from the
# machine. With A_ac = 15.90 cm^2, q_ref = 76 cm^3/s is 48 mm/s at p_ac - p0 = 450 bar (k = 1);
# 100 mm/s needs ~580 bar melt, i.e. ~58 bar hydraulic: right at the 40-55 bar limits.
name: plate
p_ref_bar: 450.0          # melt pressure at which q_ref flows through the open mold
q_ref_cm3_s: 76.0
conductance:              # screw position (mm) -> relative conductance k, linear in between
  - [150.0, 1.0]
  - [45.0, 1.0]
  - [35.0, 0.15]          # steep rise of the flow resistance at the end of the fill
  - [20.0, 0.01]
  - [0.0, 0.01]
