# Random faults at a low rate that the gateway rides through (immhil's soak test,
# tools/soak.py): single lost, late, duplicated, stale, corrupted and cut frames.
name: soak
seed: 7
faults:
  - {kind: tpdo_loss, rate: 0.002}
  - {kind: tpdo_late, rate: 0.001, late_cycles: 1}
  - {kind: duplicate, rate: 0.002}
  - {kind: stale, rate: 0.001}
  - {kind: corrupt, rate: 0.001}
  - {kind: wrong_dlc, rate: 0.001, dlc: 5}
