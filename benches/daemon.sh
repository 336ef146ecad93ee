#!/usr/bin/env bash
# Daemon benchmark: 2 sensors × 10 Hz at real time through iceoryx2.
# Reports daemon CPU (% of one core), RSS over time, publish → track-update
# latency (p50/p99, the daemon logs it at exit) and alerts (the deployed
# extrinsic is the truth: any alert is a false alarm).
#   bash benches/daemon.sh [minutes]        (default 10)
set -euo pipefail
cd "$(dirname "$0")/.."
MIN=${1:-10}
W=$(mktemp -d /tmp/selfcal-bench-XXXX)
cargo build --release -q
B=target/release/selfcal
$B simulate --out "$W/drive" --duration $((MIN * 60)) --seed 7 >/dev/null
# Deployed = truth (from ground_truth.toml), shadow mode, private iceoryx2 prefix.
python3 benches/truth-config.py "$W/drive" "$W/bench.toml" "$W/store" selfcal_bench_
SELFCAL_LOG=info $B run --config "$W/bench.toml" > "$W/ready" 2> "$W/daemon.log" &
D=$!
until grep -q ready "$W/ready"; do sleep 0.1; done
T0=$(awk '{print $14+$15}' /proc/$D/stat)
S0=$(date +%s.%N)
$B replay "$W/drive" --config "$W/bench.toml" --restamp --speed 1 &
P=$!
echo "minute rss_kB"
for m in $(seq 1 "$MIN"); do sleep 60; echo "$m $(awk '/VmRSS/{print $2}' /proc/$D/status)"; done
wait $P
T1=$(awk '{print $14+$15}' /proc/$D/stat)
S1=$(date +%s.%N)
$B status --config "$W/bench.toml" | head -4
kill -TERM $D; wait $D
HZ=$(getconf CLK_TCK)
python3 -c "print(f'daemon CPU: {100*($T1-$T0)/$HZ/($S1-$S0):.1f} % of one core over {$S1-$S0:.0f} s')"
grep -a "latency" "$W/daemon.log" | sed 's/\x1b\[[0-9;]*m//g' | sed 's/^.*Z *//'
echo "alerts: $(grep -ac 'DRIFT ALERT' "$W/daemon.log")"
rm -rf "$W"
# iceoryx2 leaves one node-counter segment per prefix; this prefix was private.
rm -f /dev/shm/selfcal_bench_*.global_mgmt
