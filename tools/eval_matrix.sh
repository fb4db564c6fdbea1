#!/usr/bin/env bash
# The issue's quality check: 3 evidence draws x 3 start seeds, 50 evidence rollouts each.
# usage: tools/eval_matrix.sh MODEL OUTDIR [VARIANT] [EVIDENCE_BAG] [extra evaluate args...]
# env: DRAWS (evidence draws, default "0 1 2"; e.g. "5 6 7" to check on draws not tuned on)
set -euo pipefail
cd "$(dirname "$0")/.."
model="$1"; out="$2"; variant="${3:-standard}"; evidence="${4:-bags/pendulum_evidence}"
shift $(( $# < 4 ? $# : 4 ))
mkdir -p "$out"
export OMP_NUM_THREADS=1
pids=()
for draw in ${DRAWS:-0 1 2}; do
  ./dlgpd evaluate --model "$model" --evidence "$evidence" --max-rollouts 50 --evidence-seed "$draw" \
    --variant "$variant" --episodes 3 --seed 0 --cem fast --json "$out/draw$draw.json" "$@" \
    > "$out/draw$draw.log" 2>&1 &
  pids+=($!)
  if [ ${#pids[@]} -ge 2 ]; then wait "${pids[0]}"; pids=("${pids[@]:1}"); fi
done
wait
python3 - "$out" <<'PY'
import json, sys, glob
eps = [e for f in sorted(glob.glob(sys.argv[1] + "/draw*.json")) for e in json.load(open(f))["episodes"]]
print(f"{len(eps)} trials: mean return {sum(e['return'] for e in eps)/len(eps):.1f}, "
      f"successes {sum(e['success'] for e in eps)}/{len(eps)}; returns {[round(e['return']) for e in eps]}; "
      f"held from step {[e.get('held_from') for e in eps]}")
PY
