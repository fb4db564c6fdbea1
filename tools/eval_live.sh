#!/usr/bin/env bash
# Issue 4's quality check through the live graph: `dlgpd control --realtime` (20 Hz) on the
# matrix of tools/eval_matrix.sh (3 evidence draws x 3 start seeds, 50 evidence rollouts).
# usage: tools/eval_live.sh OUTDIR [MODEL] [extra control args...]
# env: POLICY_DIR (method policy: the planner runs POLICY_DIR/policy_drawN, the policy learned on
# draw N by tools/policy_matrix.sh)
set -euo pipefail
cd "$(dirname "$0")/.."
out="$1"; model="${2:-models/pendulum}"
shift $(( $# < 2 ? $# : 2 ))
mkdir -p "$out"
for draw in 0 1 2; do
  rm -rf "$out/bag$draw"
  policy=()
  [ -z "${POLICY_DIR:-}" ] || policy=(--method policy --policy "$POLICY_DIR/policy_draw$draw")
  ./dlgpd control --model "$model" --evidence bags/pendulum_evidence --max-rollouts 50 \
    --evidence-seed "$draw" --episodes 3 --seed 0 --realtime --bag "$out/bag$draw" \
    --json "$out/draw$draw.json" "${policy[@]}" "$@" > "$out/draw$draw.log" 2>&1
done
python3 - "$out" <<'PY'
import json, sys, glob
runs = [json.load(open(f)) for f in sorted(glob.glob(sys.argv[1] + "/draw*.json"))]
eps = [e for r in runs for e in r["episodes"]]
p95 = max(e["latency_ms"]["p95"] for e in eps)
compute = max(e.get("compute_ms", {}).get("p95", float("nan")) for e in eps)
decide = max(e.get("planner_times_us", {}).get("decide_us_p95", float("nan")) for e in eps) / 1e3
print(f"{len(eps)} trials: mean return {sum(e['return'] for e in eps)/len(eps):.1f}, "
      f"successes {sum(e['success'] for e in eps)}/{len(eps)}, deadline misses "
      f"{sum(e['deadline_misses'] for e in eps)}, worst episode latency p95 {p95:.1f} ms, "
      f"planner compute p95 {compute:.2f} ms (deciding alone {decide:.2f} ms); "
      f"returns {[round(e['return']) for e in eps]}; held from step {[e.get('held_from') for e in eps]}")
PY
