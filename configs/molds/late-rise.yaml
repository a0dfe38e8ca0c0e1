# Late rise: easy flow through a thick section first, then the flow resistance rises steeply
# late in the fill (a long thin end section, 50-35 mm) before the cavity is full (26 mm).
name: late-rise
p_ref_bar: 450.0
q_ref_cm3_s: 76.0
conductance:              # screw position (mm) -> k, linear in between
  - [150.0, 2.2]
  - [50.0, 2.2]
  - [35.0, 0.9]           # thin end section: resistance rises steeply late in the fill
  - [26.0, 0.05]          # full
  - [0.0, 0.05]
