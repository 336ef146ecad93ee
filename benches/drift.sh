#!/usr/bin/env bash
# Drift-alert latency behind docs/results.md's "Drift alerts" table: for
# each kind of change, 20 seeded 120 s drives (loops and figure-eights;
# urban, suburban and sparse; range noise 0-0.1 m; 10 and 20 Hz; stops),
# the true extrinsic deployed, the rear changed at 70-76 s (after the
# monitor's noise scale has settled). `selfcal monitor` runs the daemon's
# policy over each and prints the first alert's latency and how far its
# change is from the true one, in its σ.
#   cargo build --release && bash benches/drift.sh [WORKDIR] [KIND...]
# KIND: yaw25 yaw10 lever5 pitch20 z2, or none (no change: every alert is a
# false alarm; the summary counts them over the driving covered) (default:
# all but none). JOBS=2 runs two drives
# at a time; drives are deleted after use; a summary line per kind.
set -euo pipefail
B="${SELFCAL:-$(cd "$(dirname "$0")/.." && pwd)/target/release/selfcal}"
W="${1:-/tmp/selfcal-drift}"
shift || true
KINDS="${*:-yaw25 yaw10 lever5 pitch20 z2}"
mkdir -p "$W"
one() {
  local kind=$1 i=$2; shift 2
  local d="$W/$kind-$i" out="$W/$kind-$i.txt"
  local delta
  case $kind in
    yaw25) delta=0,0,0,0,0,0.25 ;;
    yaw10) delta=0,0,0,0,0,0.1 ;;
    lever5) delta=0.05,0,0,0,0,0 ;;
    pitch20) delta=0,0,0,0,0.2,0 ;;
    z2) delta=0,0,0.02,0,0,0 ;;
    none) delta= ;;
  esac
  if [ ! -f "$out" ]; then
    rm -rf "$d"
    local change=()
    [ -n "$delta" ] && change=(--change-at $((70 + i % 7)) --change "$delta")
    "$B" simulate --out "$d" --seed "$i" --duration 120 --nominal-error 0,0,0,0,0,0 "${change[@]}" "$@" >/dev/null
    "$B" monitor "$d" >"$out.tmp" 2>/dev/null || true
    mv "$out.tmp" "$out"
    rm -rf "$d"
  fi
  if [ "$kind" = none ]; then
    echo "$kind $i $(grep -c ALERT "$out") alerts in $(sed -n 's/^monitor: \([0-9.]*\) s of sensor time.*/\1/p' "$out") s"
  else
    echo "$kind $i $(grep 'change of' "$out" | sed 's/^ *//')"
  fi
}
export -f one
export B W
LIST=$(cat <<'LIST'
301 --path loop
302 --path figure-eight
303 --path loop --noise 0.05 --dropout 0.05
304 --path loop --noise 0.1
305 --path figure-eight --noise 0.03 --speed 6
306 --path loop --density 0.6 --movers 8
307 --path figure-eight --density 0.6 --noise 0.05
308 --path loop --density 0.3
309 --path figure-eight --density 0.3 --speed 10
310 --path loop --per-point-time
311 --path figure-eight --per-point-time --noise 0.05
312 --path loop --beams 16 --elevation 15,-15 --fov 360
313 --path loop --beams 64 --elevation 22.5,-22.5 --az-step 0.35 --fov 360
314 --path loop --stops 2
315 --path figure-eight --stops 2 --noise 0.05
316 --path loop --speed 12 --noise 0.03
317 --path loop --speed 5
318 --path loop --rate 20 --noise 0.03
319 --path figure-eight --rate 20 --density 0.6
320 --path loop --roll-gain 0.5 --pitch-gain 0.4 --vibration 0.05 --noise 0.05
LIST
)
for kind in $KINDS; do
  echo "$LIST" | xargs -P "${JOBS:-2}" -L 1 bash -c 'one "'"$kind"'" "$0" "$@"' | sort -k2 -n | tee "$W/summary-$kind.txt"
  python3 - "$W/summary-$kind.txt" "$kind" <<'PY'
import re, statistics, sys
rows = [l for l in open(sys.argv[1]) if l.strip()]
if sys.argv[2] == "none":
    alerts = sum(int(m.group(1)) for l in rows if (m := re.search(r" ([0-9]+) alerts in", l)))
    secs = sum(float(m.group(1)) for l in rows if (m := re.search(r"in ([0-9.]+) s", l)))
    sys.exit(print(f"summary none: {alerts} false alarms in {secs / 3600:.2f} h of driving without drift over {len(rows)} drives"))
lat = [float(m.group(1)) for l in rows if (m := re.search(r"latency ([0-9.]+) s", l))]
wrong = sum("WRONG" in l for l in rows)
early = sum(int(m.group(1)) > 0 for l in rows if (m := re.search(r"; ([0-9]+) alerts before", l)))
med = f"{statistics.median(lat):.2f}" if lat else "-"
worst = f"{max(lat):.2f}" if lat else "-"
print(f"summary {sys.argv[2]}: {len(lat)}/{len(rows)} alerted, latency median {med} s, worst {worst} s; "
      f"{wrong} alerts beyond 3σ of the true change; {early} drives with an alert before the change")
PY
done
