#!/usr/bin/env bash
# Accuracy matrix behind the README's odometry and calibration tables:
# simulates the drives (seeded, deterministic), runs odometry and the three
# calibration methods on each, prints the errors. Run from the checkout:
#   cargo build --release && bash benches/accuracy.sh [WORKDIR]
set -euo pipefail
B="$(dirname "$0")/../target/release/selfcal"
W="${1:-/tmp/selfcal-accuracy}"
mkdir -p "$W"
sim() { [ -d "$W/$1" ] || "$B" simulate --out "$W/$1" "${@:2}" >/dev/null; }
sim clean
sim noisy --noise 0.05 --dropout 0.05 --seed 2
sim noisy10 --noise 0.1 --seed 6
sim f8 --path figure-eight --seed 3
sim sparse --density 0.3 --seed 4
sim straight --path straight --duration 30
sim far --nominal-error 0.8,-0.6,0.05,0.5,-0.5,10
sim flat --slope 0 --undulation 0
sim three --rig three
sim leftright --rig left-right
echo "== odometry (relative errors vs <sensor>.tum)"
for r in clean noisy f8 sparse; do
  for s in front rear; do
    echo "$r $s: $("$B" odometry "$W/$r" --sensor "$s" --out "$W/$r.$s.tum" --eval | tail -1)"
  done
done
echo "== calibration (rear against front)"
for r in clean noisy noisy10 far flat straight sparse f8; do
  for m in full handeye bev-icp; do
    st=$("$B" calibrate "$W/$r" --out "$W/$r.$m.json" --method "$m" | head -1 | sed 's/.*status: //') || true
    echo "$r $m | $st | $("$B" eval "$W/$r" "$W/$r.$m.json" | sed -n 2,3p | tr -s ' ' | tr '\n' ' ')"
  done
done
sim fov360 --fov 360
sim slow --speed 3
sim fast --speed 15
sim b64 --beams 64
sim ppt --per-point-time
sim ppt9 --per-point-time --seed 9
sim pptnoisy --per-point-time --noise 0.05 --dropout 0.05 --seed 2
sim pptnoisy10 --per-point-time --noise 0.1 --seed 6
sim pptsparse --per-point-time --density 0.3 --seed 4
sim pptf8 --per-point-time --path figure-eight --seed 3
sim seed9 --seed 9
sim seed11 --seed 11 --noise 0.03
sim stopgo --stops 3 --duration 90
# Other sensors and mounts: beam layouts, scan rates, tilted and far-apart mounts.
sim vlp16 --beams 16 --elevation 15,-15 --fov 360
sim vlp16fov --beams 16 --elevation 15,-15 --fov 120
sim os1 --beams 64 --elevation 22.5,-22.5 --fov 360 --az-step 0.35
sim wide40 --beams 40 --elevation 15,-25 --fov 180 --noise 0.03 --seed 3
sim rate20 --rate 20
sim rate5 --rate 5
sim van --mount=front=3.5,0,2.6,0,0,0 --mount=rear=-4.5,0.1,2.4,0,0,180
sim frontpitch5 --mount=front=1.6,0,1.9,0,5,0
sim rearpitch8 --mount=rear=-1.2,0.05,1.88,0.3,8,179.2
sim rearroll10 --mount=rear=-1.2,0.05,1.88,10,0,179.2
sim rearpitch15 --mount=rear=-1.2,0.05,1.88,0.3,15,179.2
sim rearpitch15wide --beams 40 --elevation 15,-25 --fov 180 --mount=rear=-1.2,0.05,1.88,0.3,15,179.2
sim rearup8 --mount=rear=-1.2,0.05,1.88,0.3,-8,179.2
sim lrpitch10 --rig left-right --mount=left=0.3,0.85,2.0,0,10.4,90 --mount=right=0.25,-0.9,1.95,-0.3,10.2,-89.4
sim lrpitch10wide --rig left-right --beams 40 --elevation 15,-25 --fov 180 --mount=left=0.3,0.85,2.0,0,10.4,90 --mount=right=0.25,-0.9,1.95,-0.3,10.2,-89.4
echo "== other rigs and drives (every target against the reference; status, observability, errors)"
for r in three leftright fov360 slow fast b64 ppt ppt9 pptnoisy pptnoisy10 pptsparse pptf8 seed9 seed11 stopgo \
  vlp16 vlp16fov os1 wide40 rate20 rate5 van frontpitch5 rearpitch8 rearroll10 rearpitch15 rearpitch15wide rearup8 lrpitch10 lrpitch10wide; do
  echo "-- $r"
  "$B" calibrate "$W/$r" --out "$W/$r.json" | grep -E "→|observable" || true
  "$B" eval "$W/$r" "$W/$r.json" | grep -E "→|error" | tr -s ' '
done
