# Single lost drive TPDO2 frames at a 2 % rate during filling, plus one burst of 20 lost sensor frames at
# 0.3 s (longer than the gateway's max_missing = 10: it must stop the machine).
name: tpdo-loss
seed: 1
faults:
  - {kind: tpdo_loss, frames: drive2, rate: 0.02, start_s: 0.05, end_s: 0.25}
  - {kind: tpdo_loss, frames: sensor, rate: 1.0, burst: 20, start_s: 0.3, end_s: 0.301}
