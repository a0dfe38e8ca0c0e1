# Safety supervision of the gateway (immhil run --safety default). Every key is optional; the
# values below are the built-in defaults (immhil/config.py SafetyParams explains each one).
name: default
max_missing: 10            # consecutive cycles without a valid measurement -> safe stop
missing_window: 100        # cycles of the rate check
max_missing_rate: 0.3      # fraction of missing cycles in the window -> safe stop
# p_trip_bar: 210.0        # hard pressure trip; default: the machine's p_h_max_bar
stroke_margin_mm: 1.0      # position further outside 0..x_max -> trip
p_sensor_min_bar: 0.0      # pressure transducer range; outside: defective reading (rejected)
p_sensor_max_bar: 400.0
x_sensor_margin_mm: 5.0    # the encoder reads -5 mm .. x_max + 5 mm
max_dx_mm: 1.0             # implausible jump of the position between two cycles
max_dp_bar: 50.0           # implausible jump of the pressure between two cycles
stuck_cycles: 50           # same raw value this long while the pump turns -> stuck sensor
stuck_speed_rpm: 300.0
max_overruns: 20           # consecutive controller deadline overruns -> safe stop
max_invalid_setpoints: 3   # consecutive non-finite / out-of-range setpoints -> safe stop
heartbeat_timeout_ms: 350  # 3.5 heartbeat periods of 100 ms
stop_cycles: 200           # SYNCs kept running while the drive performs its quick stop
max_foreign_frames: 3      # SYNC/RPDO/NMT/SDO of another master, or a 2nd TPDO producer -> stop
stamp_slack_ms: 0.0        # a TPDO counts if stamped after its SYNC was sent, before the deadline
