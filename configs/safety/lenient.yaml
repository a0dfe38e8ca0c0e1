# Supervision for HIL runs on a shared or virtual machine, where the fake inverter's answer
# to SYNC is often later than the 0.8 ms receive deadline (a firecracker VM here: sleep
# overshoot p99 ~1 ms, process wake-up ~0.3 ms median): 15-30 % of the cycles hold their
# measurement in bursts, and the default supervision stops every shot. NEVER on a real machine:
# 50 cycles without feedback at 0.2 m/s are 10 mm of screw travel.
name: lenient
max_missing: 50
missing_window: 100
max_missing_rate: 0.8
