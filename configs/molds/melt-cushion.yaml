# Closed nozzle (melt-cushion experiments of the paper, Tab. II): no flow into the mold, k = 0
# everywhere, so p_ref and q_ref do not matter (they only need to be positive).
name: melt-cushion
p_ref_bar: 450.0
q_ref_cm3_s: 76.0
conductance:
  - [200.0, 0.0]
  - [0.0, 0.0]
