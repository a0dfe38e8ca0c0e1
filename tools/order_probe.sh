#!/bin/bash
# Order and loss probe: two python-can loggers (python -m can.logger) as third listeners during
# `immhil run --lockstep` against the fake inverter, started after it (as an engineer would).
# Prints TPDOs received before the SYNC they echo, SDO responses before their request, whether
# the two loggers agree, and what the gateway's own frame log holds.
# usage: tools/order_probe.sh <immhil source directory>   (e.g. . for this checkout)
PP=${1:?usage: tools/order_probe.sh <immhil source directory>}; export PYTHONPATH=$PP  # python: the venv on PATH
# background jobs of a script ignore SIGINT: restore it, then run python -m can.logger
LOGGER="import runpy, signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); sys.argv[0] = 'can.logger'; runpy.run_module('can.logger', run_name='__main__')"
D=$(mktemp -d /tmp/op.XXXX); CH=$D/ch; mkdir $CH
python -m immhil fake-inverter --bus local --channel $CH --machine default --mold plate --sync-timeout-ms 10000 > /dev/null 2>&1 & FI=$!
sleep 2
python -c "$LOGGER" -i immhil_unix -c $CH -f $D/a.log > /dev/null 2>&1 & L1=$!
python -c "$LOGGER" -i immhil_unix -c $CH -f $D/b.log > /dev/null 2>&1 & L2=$!
sleep 3
python -m immhil run --bus local --channel $CH --lockstep --machine default --scenario melt-cushion-stiff --controller mpc --out $D/run > /dev/null 2>&1
sleep 1; kill -INT $L1 $L2; kill -TERM $FI; wait $L1 $L2 $FI 2>/dev/null
python - $D <<'PY'
import sys, can
d = sys.argv[1]
def load(n): return list(can.LogReader(f"{d}/{n}"))
a, b = load("a.log"), load("b.log")
tap = load("run/frames.log") if __import__("os").path.exists(f"{d}/run/frames.log") else []
TP = (0x181, 0x281, 0x182)
def before_sync(fr):
    last = {}; n = 0; bad = tot = 0
    for f in fr:
        if f.arbitration_id == 0x080: n += 1; last[f.data[0]] = n
        elif f.arbitration_id in TP:
            tot += 1; e = f.data[-1]
            if e not in last or n - last[e] > 100: bad += 1
    return bad, tot
def sdo(fr):
    out = {1: 0, 2: 0}; bad = tot = 0
    for f in fr:
        i = f.arbitration_id
        if i in (0x601, 0x602): out[i - 0x600] = 1
        elif i in (0x581, 0x582):
            tot += 1
            if out[i - 0x580] == 0: bad += 1
            out[i - 0x580] = 0
    return bad, tot
key = lambda fr: [(f.arbitration_id, bytes(f.data)) for f in fr]
t0 = max(a[0].timestamp, b[0].timestamp); t1 = min(a[-1].timestamp, b[-1].timestamp)
win = lambda fr: [(f.arbitration_id, bytes(f.data), round(f.timestamp, 6)) for f in fr if t0 <= f.timestamp <= t1]
print("a and b in their common time window: identical:", win(a) == win(b), len(win(a)), len(win(b)))
print("TPDOs before their SYNC (a):", before_sync(a), " SDO responses before request (a):", sdo(a))
print("frames a/b/tap:", len(a), len(b), len(tap), " a==b same order:", key(a) == key(b),
      " SYNCs a/b/tap:", *[sum(f.arbitration_id == 0x80 for f in x) for x in (a, b, tap)])
print("tap: rx-marked SYNC:", sum(f.is_rx for f in tap if f.arbitration_id == 0x80),
      " SDO requests in tap:", sum(f.arbitration_id in (0x601, 0x602) for f in tap),
      " NMT in tap:", sum(f.arbitration_id == 0 for f in tap), " channels:", {f.channel for f in tap})
PY
