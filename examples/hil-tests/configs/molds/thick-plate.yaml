# A user's own mold: a thicker plate than immhil's 'plate' (more conductance, a later rise).
# q_no = q_ref * k(x_s) * ((p_ac - p0) / p_ref) ** (1/n), eq. (3) of the paper
name: thick-plate
p_ref_bar: 450.0
q_ref_cm3_s: 76.0
conductance:              # screw position (mm) -> relative conductance k, linear in between
  - [150.0, 2.4]
  - [32.0, 2.4]
  - [22.0, 0.05]          # cavity full
  - [0.0, 0.05]
