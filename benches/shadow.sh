#!/usr/bin/env bash
# One simulated drive through the daemon in shadow mode, with the true
# extrinsic (before any `--change`) deployed: every alert on a drive
# without a change is a false alarm, and on one with a change the alert's
# time and delta say how fast and how well it was seen.
#   bash benches/shadow.sh [selfcal simulate flags...]
#   e.g. bash benches/shadow.sh --seed 5 --duration 120 --change-at 45 --change 0,0,0,0,0,0.3
# Prints the refits (all / during a suspicion), dismissals and each alert
# (drive time, d², delta x y z (m) roll pitch yaw (°), n/o where not
# determined). Replays at 3× sensor rate:
# run it alone on a 2-core machine.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release -q
B=$PWD/target/release/selfcal
W=$(mktemp -d /tmp/selfcal-shadow-XXXX)
# KEEP=1 keeps the working directory (the drive, the config, the daemon's log).
trap '[ -n "${KEEP:-}" ] && echo "kept $W" || rm -rf "$W"; rm -f /dev/shm/selfcal_shadow_$$_*' EXIT
$B simulate --out "$W/drive" "$@" >/dev/null
python3 benches/truth-config.py "$W/drive" "$W/c.toml" "$W/store" "selfcal_shadow_$$_"
SELFCAL_LOG=info $B run --config "$W/c.toml" > "$W/ready" 2> "$W/daemon.log" &
D=$!
until grep -q ready "$W/ready"; do
  kill -0 $D 2>/dev/null || { echo "selfcal run exited before it was ready:" >&2; cat "$W/daemon.log" >&2; exit 1; }
  sleep 0.1
done
$B replay "$W/drive" --config "$W/c.toml" --speed 3 >/dev/null 2>&1
sleep 1
kill -TERM $D; wait $D
L="$W/daemon.log"
echo "refits $(grep -ac 'window estimate' "$L"), during a suspicion $(grep -a 'window estimate' "$L" | grep -ac 'suspect=true'), dismissals $(grep -ac dismissed "$L"), alerts $(grep -ac 'DRIFT ALERT' "$L")"
# The simulator's stamps start at 1.7e9 s.
sed 's/\x1b\[[0-9;]*m//g' "$L" | python3 -c '
import re, sys
stamp = None
for line in sys.stdin:
    m = re.search(r"window estimate.* stamp_ns=(\d+)", line)
    if m:
        stamp = int(m.group(1))
    if "DRIFT ALERT" in line and stamp is not None:
        d2 = re.search(r"d2=([\d.]+)", line).group(1)
        delta = [float(v) for v in re.search(r"delta=\[([^\]]*)\]", line).group(1).split(",")]
        seen = [v.strip() == "true" for v in re.search(r"observable=\[([^\]]*)\]", line).group(1).split(",")]
        print(f"alert at t = {stamp * 1e-9 - 1.7e9:.1f} s  d2 {float(d2):.1f}  delta " + " ".join(f"{v:+.4f}" if o else "n/o" for v, o in zip(delta, seen)))
'
