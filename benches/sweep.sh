#!/usr/bin/env bash
# Mixed-configuration sweep behind the README's "Forty mixed drives": 40
# simulated drives, each mixing path, speed, scene density, range noise,
# dropouts, movers, beam layout, field of view, scan rate, rig and swept
# scans (the combinations were drawn once at random, then written down).
# For each: `calibrate` (full), `eval`, then one line with the status, the
# DoF determined (x y z roll pitch yaw), the planar and yaw errors, and the
# worst |error|/σ over the determined DoF; "CONFIDENT WRONG" marks a
# determined DoF beyond 3σ. Each drive is deleted after use (up to 1.8 GB).
#   cargo build --release && bash benches/sweep.sh [WORKDIR]
# SEED_OFFSET=1000 draws the same combinations on other seeds (other scenes,
# noise and dropouts); use a fresh WORKDIR, results are cached by index.
set -euo pipefail
B="$(cd "$(dirname "$0")/.." && pwd)/target/release/selfcal"
W="${1:-/tmp/selfcal-sweep}"
mkdir -p "$W"
one() {
  local i=$1; shift
  local d="$W/d$i"
  if [ ! -f "$W/r$i.json" ]; then
    rm -rf "$d"
    "$B" simulate --out "$d" "$@" >/dev/null
    "$B" calibrate "$d" --out "$W/r$i.json" >/dev/null || true
    "$B" eval "$d" "$W/r$i.json" >"$W/e$i.txt" 2>&1 || true
    rm -rf "$d"
  fi
  python3 - "$W/r$i.json" "$W/e$i.txt" "$i" <<'PY'
import json, re, sys
try:
    o = json.load(open(sys.argv[1]))
except (OSError, ValueError):
    sys.exit(print(f"{sys.argv[3]} no result: {open(sys.argv[2]).read().strip()}"))
ev = open(sys.argv[2]).read()
rows = o if isinstance(o, list) else [o]
errs = re.findall(r"error x ([-+0-9.]+) m  y ([-+0-9.]+) m  z ([-+0-9.]+) m  roll ([-+0-9.]+)°  pitch ([-+0-9.]+)°  yaw ([-+0-9.]+)°", ev)
keys = ["x", "y", "z", "roll_deg", "pitch_deg", "yaw_deg"]; dofs = ["x", "y", "z", "roll", "pitch", "yaw"]
for r, e in zip(rows, errs):
    e = [float(v) for v in e]; ob = [r["details"]["observable"][k] for k in dofs]
    ratio = [abs(e[j]) / r["std"][keys[j]] if r["std"][keys[j]] > 0 else float("inf") for j in range(6)]
    worst = max([(ratio[j], dofs[j]) for j in range(6) if ob[j]] or [(0.0, "-")])
    flag = "  CONFIDENT WRONG" if worst[0] > 3 else ""
    print(f"{sys.argv[3]} {r['target']:5s} {r['status']:23s} determined {''.join('1' if b else '0' for b in ob)} "
          f"planar {100 * (e[0]**2 + e[1]**2) ** .5:7.2f} cm yaw {e[5]:+.3f}° worst {worst[0]:.1f}σ ({worst[1]}){flag}")
PY
}
while read -r i args; do
  # shellcheck disable=SC2086
  one "$i" --seed "$((i + ${SEED_OFFSET:-0}))" $args
done <<'LIST'
101 --path figure-eight --speed 6 --density 0.7 --noise 0.05 --dropout 0 --movers 4 --beams 16 --elevation 15,-15 --fov 180 --rate 10 --rig left-right
102 --path loop --speed 14 --density 0.7 --noise 0 --dropout 0 --movers 12 --beams 64 --elevation 22.5,-22.5 --az-step 0.35 --fov 360 --rate 10 --rig left-right
103 --path figure-eight --speed 10 --density 0.5 --noise 0 --dropout 0 --movers 12 --beams 40 --elevation 15,-25 --fov 180 --rate 20 --rig front-rear
104 --path loop --speed 6 --density 0.5 --noise 0.05 --dropout 0.05 --movers 0 --beams 16 --elevation 15,-15 --fov 90 --rate 10 --rig front-rear
105 --path figure-eight --speed 8 --density 0.3 --noise 0 --dropout 0.05 --movers 8 --beams 64 --elevation 22.5,-22.5 --az-step 0.35 --fov 120 --rate 10 --rig front-rear
106 --path figure-eight --speed 10 --density 0.3 --noise 0.08 --dropout 0.1 --movers 0 --beams 64 --elevation 22.5,-22.5 --az-step 0.35 --fov 90 --rate 10 --rig front-rear
107 --path loop --speed 12 --density 1.0 --noise 0.05 --dropout 0.05 --movers 4 --beams 40 --elevation 15,-25 --fov 360 --rate 10 --rig front-rear --per-point-time
108 --path loop --speed 14 --density 0.3 --noise 0.05 --dropout 0.05 --movers 12 --beams 16 --elevation 15,-15 --fov 90 --rate 10 --rig front-rear --per-point-time
109 --path loop --speed 6 --density 1.0 --noise 0.05 --dropout 0 --movers 0 --beams 16 --elevation 15,-15 --fov 360 --rate 10 --rig front-rear
110 --path loop --speed 12 --density 0.5 --noise 0.05 --dropout 0.1 --movers 8 --fov 360 --rate 10 --rig left-right
111 --path loop --speed 8 --density 1.0 --noise 0 --dropout 0.1 --movers 12 --beams 16 --elevation 15,-15 --fov 120 --rate 20 --rig front-rear
112 --path loop --speed 14 --density 0.7 --noise 0.05 --dropout 0.1 --movers 4 --beams 64 --elevation 22.5,-22.5 --az-step 0.35 --fov 120 --rate 20 --rig front-rear --per-point-time
113 --path loop --speed 14 --density 0.7 --noise 0 --dropout 0.1 --movers 8 --beams 16 --elevation 15,-15 --fov 270 --rate 10 --rig front-rear
114 --path loop --speed 12 --density 0.3 --noise 0.02 --dropout 0 --movers 0 --beams 16 --elevation 15,-15 --fov 360 --rate 20 --rig left-right
115 --path loop --speed 6 --density 0.3 --noise 0.08 --dropout 0 --movers 8 --beams 64 --elevation 22.5,-22.5 --az-step 0.35 --fov 180 --rate 20 --rig front-rear
116 --path figure-eight --speed 12 --density 0.7 --noise 0 --dropout 0 --movers 4 --beams 40 --elevation 15,-25 --fov 270 --rate 10 --rig front-rear
117 --path loop --speed 6 --density 0.5 --noise 0 --dropout 0.1 --movers 4 --beams 40 --elevation 15,-25 --fov 90 --rate 20 --rig left-right
118 --path figure-eight --speed 14 --density 0.5 --noise 0.02 --dropout 0 --movers 8 --beams 64 --elevation 22.5,-22.5 --az-step 0.35 --fov 90 --rate 10 --rig front-rear
119 --path loop --speed 6 --density 1.0 --noise 0 --dropout 0 --movers 12 --beams 16 --elevation 15,-15 --fov 120 --rate 10 --rig front-rear --per-point-time
120 --path figure-eight --speed 6 --density 0.5 --noise 0.08 --dropout 0.1 --movers 0 --beams 64 --elevation 22.5,-22.5 --az-step 0.35 --fov 120 --rate 10 --rig front-rear
121 --path loop --speed 6 --density 1.0 --noise 0 --dropout 0 --movers 8 --beams 64 --elevation 22.5,-22.5 --az-step 0.35 --fov 120 --rate 20 --rig front-rear --per-point-time
122 --path figure-eight --speed 6 --density 0.7 --noise 0 --dropout 0.05 --movers 4 --beams 40 --elevation 15,-25 --fov 360 --rate 10 --rig front-rear
123 --path loop --speed 8 --density 0.3 --noise 0.05 --dropout 0.05 --movers 0 --fov 270 --rate 20 --rig left-right
124 --path loop --speed 12 --density 0.3 --noise 0 --dropout 0 --movers 12 --beams 64 --elevation 22.5,-22.5 --az-step 0.35 --fov 180 --rate 10 --rig front-rear --per-point-time
125 --path loop --speed 6 --density 0.7 --noise 0.08 --dropout 0 --movers 8 --beams 16 --elevation 15,-15 --fov 360 --rate 10 --rig left-right
126 --path figure-eight --speed 5 --density 1.0 --noise 0 --dropout 0 --movers 12 --beams 40 --elevation 15,-25 --fov 120 --rate 10 --rig left-right --per-point-time
127 --path loop --speed 12 --density 0.3 --noise 0 --dropout 0 --movers 8 --beams 16 --elevation 15,-15 --fov 270 --rate 10 --rig front-rear
128 --path loop --speed 10 --density 0.7 --noise 0 --dropout 0.1 --movers 0 --beams 16 --elevation 15,-15 --fov 180 --rate 20 --rig left-right --per-point-time
129 --path figure-eight --speed 12 --density 0.7 --noise 0 --dropout 0.1 --movers 4 --beams 64 --elevation 22.5,-22.5 --az-step 0.35 --fov 120 --rate 10 --rig left-right
130 --path figure-eight --speed 10 --density 0.7 --noise 0.05 --dropout 0.1 --movers 0 --beams 64 --elevation 22.5,-22.5 --az-step 0.35 --fov 120 --rate 20 --rig front-rear --per-point-time
131 --path loop --speed 8 --density 0.3 --noise 0.05 --dropout 0.05 --movers 0 --beams 40 --elevation 15,-25 --fov 90 --rate 10 --rig left-right
132 --path loop --speed 6 --density 1.0 --noise 0 --dropout 0 --movers 0 --beams 64 --elevation 22.5,-22.5 --az-step 0.35 --fov 90 --rate 20 --rig front-rear --per-point-time
133 --path loop --speed 8 --density 1.0 --noise 0.02 --dropout 0.05 --movers 0 --fov 180 --rate 20 --rig front-rear
134 --path loop --speed 12 --density 0.5 --noise 0.08 --dropout 0 --movers 0 --beams 40 --elevation 15,-25 --fov 90 --rate 10 --rig front-rear
135 --path figure-eight --speed 8 --density 0.7 --noise 0.05 --dropout 0.05 --movers 0 --beams 40 --elevation 15,-25 --fov 180 --rate 10 --rig left-right
136 --path figure-eight --speed 10 --density 0.3 --noise 0.05 --dropout 0.1 --movers 4 --beams 40 --elevation 15,-25 --fov 120 --rate 10 --rig left-right
137 --path loop --speed 6 --density 1.0 --noise 0.02 --dropout 0 --movers 4 --beams 40 --elevation 15,-25 --fov 180 --rate 10 --rig front-rear
138 --path loop --speed 10 --density 1.0 --noise 0.02 --dropout 0 --movers 8 --beams 16 --elevation 15,-15 --fov 120 --rate 10 --rig front-rear --per-point-time
139 --path loop --speed 14 --density 0.7 --noise 0.08 --dropout 0 --movers 8 --beams 64 --elevation 22.5,-22.5 --az-step 0.35 --fov 180 --rate 20 --rig front-rear
140 --path loop --speed 5 --density 0.7 --noise 0 --dropout 0 --movers 4 --fov 360 --rate 10 --rig left-right
LIST
# A sparse suburb (density 0.3) with 3 cm range noise, seeds 201–206 at
# 8 and 6 m/s: each track's drift against the truth, then the calibration.
for speed in 8 6; do
  for seed in 201 202 203 204 205 206; do
    n="sparse${speed}_$seed"
    if [ ! -f "$W/r$n.json" ]; then
      rm -rf "$W/$n"
      "$B" simulate --out "$W/$n" --seed "$seed" --speed "$speed" --density 0.3 --noise 0.03 >/dev/null
      for s in front rear; do
        echo "$n $s odometry: $("$B" odometry "$W/$n" --sensor "$s" --out "$W/$n.$s.tum" --eval | tail -1 | cut -d, -f1)" >>"$W/o$n.txt"
      done
      "$B" calibrate "$W/$n" --out "$W/r$n.json" >/dev/null || true
      "$B" eval "$W/$n" "$W/r$n.json" >"$W/e$n.txt" 2>&1 || true
      rm -rf "$W/$n"
    fi
    cat "$W/o$n.txt"
    one "$n"
  done
done
