#!/usr/bin/env bash
# Drives with the body on its suspension (the simulator's default) behind
# docs/results.md's "Body on its suspension" table: 32 seeded drives over
# loops and figure-eights; urban, suburban and sparse scenes; range noise
# 0-0.1 m; 16, 32 and 64 beams; with and without per-point time; stops.
# For each: `calibrate` (full), `eval`, `odometry --eval` of the reference,
# then one line: status, the DoF determined (x y z roll pitch yaw), the
# errors, the worst |error|/σ over the determined DoF ("CONFIDENT WRONG"
# beyond 3σ), and the reference's odometry (3-D and planar relative
# error, scans recovered). A summary line checks the issue's bars.
#   cargo build --release && bash benches/suspension.sh [WORKDIR]
# JOBS=2 runs two drives at a time; drives are deleted after use.
set -euo pipefail
B="${SELFCAL:-$(cd "$(dirname "$0")/.." && pwd)/target/release/selfcal}"
W="${1:-/tmp/selfcal-suspension}"
mkdir -p "$W"
one() {
  local i=$1; shift
  local d="$W/d$i"
  if [ ! -f "$W/r$i.json" ]; then
    rm -rf "$d"
    "$B" simulate --out "$d" "$@" >/dev/null
    "$B" calibrate "$d" --out "$W/r$i.tmp.json" >/dev/null 2>&1 || true
    "$B" eval "$d" "$W/r$i.tmp.json" >"$W/e$i.txt" 2>&1 || true
    ref=$(sed -n 's/^reference *= *"\(.*\)"/\1/p' "$d/recording.toml" | head -1)
    "$B" odometry "$d" --sensor "$ref" --out "$W/o$i.tum" --eval >"$W/o$i.txt" 2>&1 || true
    mv "$W/r$i.tmp.json" "$W/r$i.json" 2>/dev/null || true
    rm -rf "$d"
  fi
  python3 - "$W/r$i.json" "$W/e$i.txt" "$W/o$i.txt" "$i" <<'PY'
import json, re, sys
try:
    o = json.load(open(sys.argv[1]))
except (OSError, ValueError):
    sys.exit(print(f"{sys.argv[4]} no result: {open(sys.argv[2]).read().strip()}"))
ev = open(sys.argv[2]).read()
od = open(sys.argv[3]).read()
rows = o if isinstance(o, list) else [o]
errs = re.findall(r"error x ([-+0-9.]+) m  y ([-+0-9.]+) m  z ([-+0-9.]+) m  roll ([-+0-9.]+)°  pitch ([-+0-9.]+)°  yaw ([-+0-9.]+)°", ev)
m3 = re.search(r"3-D ([0-9.]+) %", od); m2 = re.search(r"planar ([0-9.]+) %", od); mr = re.search(r"([0-9]+) scans \(.*?([0-9]+) recovered", od)
odo = f"odo 3-D {m3.group(1) if m3 else '?'} % planar {m2.group(1) if m2 else '?'} % rec {mr.group(2) + '/' + mr.group(1) if mr else '?'}"
keys = ["x", "y", "z", "roll_deg", "pitch_deg", "yaw_deg"]; dofs = ["x", "y", "z", "roll", "pitch", "yaw"]
for r, e in zip(rows, errs):
    e = [float(v) for v in e]; ob = [r["details"]["observable"][k] for k in dofs]
    ratio = [abs(e[j]) / r["std"][keys[j]] if r["std"][keys[j]] > 0 else float("inf") for j in range(6)]
    worst = max([(ratio[j], dofs[j]) for j in range(6) if ob[j]] or [(0.0, "-")])
    flag = "  CONFIDENT WRONG" if worst[0] > 3 else ""
    print(f"{sys.argv[4]} {r['target']:5s} {r['status']:23s} {''.join('1' if b else '0' for b in ob)} "
          f"planar {100 * (e[0]**2 + e[1]**2) ** .5:5.2f} cm yaw {e[5]:+.3f}° z {100 * e[2]:+5.2f} cm roll {e[3]:+.3f}° pitch {e[4]:+.3f}° "
          f"worst {worst[0]:.1f}σ ({worst[1]}) {odo}{flag}")
PY
}
export -f one
export B W
# index, then the drive's flags (the seed is the index).
LIST=$(cat <<'LIST'
201 --path loop
202 --path figure-eight
203 --path loop --noise 0.05 --dropout 0.05
204 --path loop --noise 0.1
205 --path figure-eight --noise 0.03 --speed 6
206 --path loop --density 0.6 --movers 8
207 --path figure-eight --density 0.6 --noise 0.05
208 --path loop --density 0.3
209 --path figure-eight --density 0.3 --speed 10
210 --path loop --per-point-time
211 --path figure-eight --per-point-time --noise 0.05
212 --path loop --per-point-time --density 0.6 --noise 0.03
213 --path loop --beams 16 --elevation 15,-15 --fov 360
214 --path figure-eight --beams 16 --elevation 15,-15 --fov 360 --noise 0.03
215 --path loop --beams 16 --elevation 15,-15 --fov 360 --density 0.6 --per-point-time
216 --path loop --beams 64 --elevation 22.5,-22.5 --az-step 0.35 --fov 360
217 --path figure-eight --beams 64 --elevation 22.5,-22.5 --az-step 0.35 --fov 360 --noise 0.05
218 --path loop --beams 64 --elevation 2,-24.8 --az-step 0.35 --fov 180 --noise 0.02
219 --path loop --beams 64 --elevation 2,-24.8 --az-step 0.35 --fov 180 --density 0.3 --per-point-time
220 --path loop --stops 2 --duration 90
221 --path figure-eight --stops 2 --duration 90 --noise 0.05
222 --path loop --speed 12 --noise 0.03
223 --path loop --speed 5 --duration 90
224 --path figure-eight --speed 12 --density 0.6
225 --path loop --rig left-right
226 --path figure-eight --rig left-right --noise 0.05
227 --path loop --rate 20 --noise 0.03
228 --path loop --beams 40 --elevation 15,-25 --fov 180 --noise 0.03
229 --path figure-eight --beams 40 --elevation 15,-25 --fov 180 --per-point-time
230 --path loop --roll-gain 0.5 --pitch-gain 0.4 --vibration 0.05 --noise 0.05
231 --path loop --undulation 0.5 --crossfall 0.03
232 --path figure-eight --density 0.3 --noise 0.1 --beams 64 --elevation 22.5,-22.5 --az-step 0.35 --fov 360
LIST
)
echo "$LIST" | xargs -P "${JOBS:-2}" -L 1 bash -c 'i=$0; one "$i" --seed "$i" "$@"' | sort -n | tee "$W/summary.txt"
python3 - "$W/summary.txt" <<'PY'
import re, sys
rows = [l for l in open(sys.argv[1]) if re.match(r"\d+ ", l)]
conv = [l for l in rows if " converged " in l]
def f(l, k):
    m = re.search(k + r"\s+([-+0-9.]+)", l); return abs(float(m.group(1))) if m else float("nan")
ok = [l for l in conv if f(l, "planar") <= 1.0 and f(l, "yaw") <= 0.02 and f(l, "z") <= 2.0 and f(l, "roll") <= 0.05 and f(l, "pitch") <= 0.05 and "CONFIDENT" not in l]
wrong = [l for l in rows if "CONFIDENT" in l]
print(f"summary: {len(rows)} pairs, {len(conv)} converged, {len(ok)} converged within 1 cm / 0.02° yaw / 2 cm z / 0.05° roll and pitch, {len(wrong)} confident wrong")
PY
