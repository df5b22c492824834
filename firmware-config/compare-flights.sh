#!/usr/bin/env bash
# Flies the same starts on the emulation (the in-process SITL, paced) and on the real
# firmware in the loop (`fly --firmware`), case1 and case2, both reference modes, and
# prints one markdown table of goal error, tracking RMS, least true clearance and flight
# time per flight (the table of docs/firmware.md, "Flights on the real firmware beside the emulation").
#
#   firmware-config/compare-flights.sh [--firmware CF2_BINARY] [--out DIR] [--repeats N]
#
# Default firmware: what `firmware-config/build.sh sitl` builds (and caches). Summaries
# go to DIR (default logs/compare-flights/), one JSON per flight. Every flight runs in
# real time, one at a time: 32 flights take about 15 minutes.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"

firmware=""
out="logs/compare-flights"
repeats=1
while [ $# -gt 0 ]; do
  case "$1" in
    --firmware) firmware="$2"; shift 2 ;;
    --out) out="$2"; shift 2 ;;
    --repeats) repeats="$2"; shift 2 ;;
    *) sed -n '2,11p' "$0" | sed 's/^# \{0,1\}//' >&2; exit 2 ;;
  esac
done
[ -n "$firmware" ] || firmware="$(firmware-config/build.sh sitl)"
cargo build --locked --quiet
bin="${CARGO_TARGET_DIR:-$root/target}/debug/groundstation"
mkdir -p "$out"

starts_case1="-1.6,-1.1 -1.6,1.1 -1.7,0.0 0.0,-1.2"
starts_case2="-1.5,0.0 -1.5,-1.0 -1.7,1.2 0.3,0.0"
for scene in case1 case2; do
  starts_var="starts_$scene"
  for start in ${!starts_var}; do
    for mode in trajectory reactive; do
      for r in $(seq 1 "$repeats"); do
        for brain in emulation firmware; do
          json="$out/$scene-$mode-${start/,/_}-$brain-$r.json"
          extra=()
          [ "$brain" = firmware ] && extra=(--firmware "$firmware")
          echo "$scene $mode from $start on the $brain ($r/$repeats)" >&2
          "$bin" fly --scene "$scene" --mode "$mode" "--start=$start" "${extra[@]}" \
            --summary-json "$json" > /dev/null 2> "${json%.json}.log" || true
        done
      done
    done
  done
done

python3 - "$out" <<'EOF'
import json, pathlib, sys
rows = {}
for path in sorted(pathlib.Path(sys.argv[1]).glob("*.json")):
    parts = path.stem.split("-")
    scene, mode, brain, r = parts[0], parts[1], parts[-2], parts[-1]
    start = "-".join(parts[2:-2]).replace("_", ", ")
    d = json.loads(path.read_text())
    rows.setdefault((scene, mode, start, r), {})[brain] = d
def cell(d):
    if d is None:
        return "—"
    ok = "" if d.get("reached_goal") else " **not reached**"
    truth = "" if d.get("from_truth") else " (est.)"
    return (f"{d['goal_error_m']:.3f} / {d['tracking_rms_m']:.3f} / "
            f"{d['min_clearance_m']:.3f}{truth} / {d['duration_s']:.1f}{ok}")
print("| scene | mode | start | emulation: goal error / tracking RMS / least clearance (m) / time (s) | real firmware: the same | RMS ratio |")
print("|---|---|---|---|---|---|")
ratios = []
for (scene, mode, start, r), b in sorted(rows.items()):
    e, f = b.get("emulation"), b.get("firmware")
    ratio = "—"
    if e and f and e["tracking_rms_m"] > 0:
        ratios.append(f["tracking_rms_m"] / e["tracking_rms_m"])
        ratio = f"{ratios[-1]:.2f}"
    print(f"| {scene} | {mode} | ({start}) | {cell(e)} | {cell(f)} | {ratio} |")
if ratios:
    print(f"\nRMS ratio firmware / emulation: median {sorted(ratios)[len(ratios)//2]:.2f}, max {max(ratios):.2f} over {len(ratios)} pairs")
EOF
