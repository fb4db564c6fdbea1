#!/usr/bin/env bash
# Issue 4's quality check through the live graph: `dlgpd control --realtime` (20 Hz) on the
# matrix of tools/eval_matrix.sh (3 evidence draws x 3 start seeds, 50 evidence rollouts).
# usage: tools/eval_live.sh OUTDIR [MODEL] [extra control args...]
set -euo pipefail
cd "$(dirname "$0")/.."
out="$1"; model="${2:-models/pendulum}"
shift $(( $# < 2 ? $# : 2 ))
mkdir -p "$out"
for draw in 0 1 2; do
  rm -rf "$out/bag$draw"
  ./dlgpd control --model "$model" --evidence bags/pendulum_evidence --max-rollouts 50 \
    --evidence-seed "$draw" --episodes 3 --seed 0 --realtime --bag "$out/bag$draw" \
    --json "$out/draw$draw.json" "$@" > "$out/draw$draw.log" 2>&1
done
python3 - "$out" <<'PY'
import json, sys, glob
runs = [json.load(open(f)) for f in sorted(glob.glob(sys.argv[1] + "/draw*.json"))]
eps = [e for r in runs for e in r["episodes"]]
p95 = max(e["latency_ms"]["p95"] for e in eps)
print(f"{len(eps)} trials: mean return {sum(e['return'] for e in eps)/len(eps):.1f}, "
      f"successes {sum(e['success'] for e in eps)}/{len(eps)}, deadline misses "
      f"{sum(e['deadline_misses'] for e in eps)}, worst episode latency p95 {p95:.1f} ms; "
      f"returns {[round(e['return']) for e in eps]}")
PY
