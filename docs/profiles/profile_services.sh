#!/bin/bash
# Flame graphs of driver / gait / monitor while the whole system walks (py-spy, sampling).
cd "$(dirname "$0")/../.." && source .venv/bin/activate
OUT=${1:-/tmp/prof/services}; mkdir -p "$OUT"
EP=tcp/127.0.0.1:7631
hexapod up --robot phantomx --no-telemetry --listen $EP --quiet > $OUT/up.log 2>&1 &
UP=$!
for i in $(seq 1 120); do grep -q "system up" $OUT/up.log && break; sleep 1; done
hexapod walk --robot phantomx --connect $EP --to 6 0 --timeout 90 > $OUT/walk.log 2>&1 &
sleep 8
for s in driver gait monitor; do
  pid=$(pgrep -f "tools.cli $s --robot phantomx --connect $EP" | head -1)
  py-spy record --nonblocking -r 250 -d 30 -o $OUT/${s}_walking.svg -p $pid > $OUT/$s.log 2>&1 &
  py-spy record --nonblocking -r 250 -d 30 -f raw -o $OUT/${s}_walking.txt -p $pid > $OUT/$s.raw.log 2>&1 &
done
wait %2 2>/dev/null; sleep 32
uptime >> $OUT/up.log
kill -INT $UP; wait $UP
