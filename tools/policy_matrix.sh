#!/usr/bin/env bash
# method policy's quality check (issue 11): per evidence draw, learn a policy in imagination on
# the GPs conditioned on that draw (dlgpd train-policy), then 3 trials with it (dlgpd evaluate
# --method policy); 3 draws x 3 start seeds, as tools/eval_matrix.sh.
# usage: tools/policy_matrix.sh MODEL OUTDIR [VARIANT] [EVIDENCE_BAG] [extra train-policy args...]
# env: DRAWS (default "0 1 2"), SEED (first start seed, default 0), DLGPD (the dlgpd command,
# default ./dlgpd). Policies already in OUTDIR are reused.
set -euo pipefail
cd "$(dirname "$0")/.."
model="$1"; out="$2"; variant="${3:-standard}"; evidence="${4:-bags/pendulum_evidence}"
shift $(( $# < 4 ? $# : 4 ))
mkdir -p "$out"
export OMP_NUM_THREADS=1
dlgpd="${DLGPD:-./dlgpd}"
run_draw() {
  local draw="$1"; shift
  if [ ! -f "$out/policy_draw$draw.json" ]; then
    "$dlgpd" train-policy --model "$model" --evidence "$evidence" --max-rollouts 50 \
      --evidence-seed "$draw" --out "$out/policy_draw$draw" "$@" > "$out/train_draw$draw.log" 2>&1
  fi
  "$dlgpd" evaluate --model "$model" --evidence "$evidence" --max-rollouts 50 --evidence-seed "$draw" \
    --variant "$variant" --episodes 3 --seed "${SEED:-0}" --cem fast --posterior sparse \
    --method policy --policy "$out/policy_draw$draw" --json "$out/draw$draw.json" \
    > "$out/draw$draw.log" 2>&1
}
pids=()
for draw in ${DRAWS:-0 1 2}; do
  run_draw "$draw" "$@" &
  pids+=($!)
  if [ ${#pids[@]} -ge 2 ]; then wait "${pids[0]}"; pids=("${pids[@]:1}"); fi
done
wait
python3 - "$out" <<'PY'
import json, sys, glob
files = sorted(glob.glob(sys.argv[1] + "/draw*.json"))
eps = [e for f in files for e in json.load(open(f))["episodes"]]
p95 = max(e["plan_ms_p95"] for e in eps)
print(f"{len(eps)} trials: mean return {sum(e['return'] for e in eps)/len(eps):.1f}, "
      f"successes {sum(e['success'] for e in eps)}/{len(eps)}; returns {[round(e['return']) for e in eps]}; "
      f"encode+act p95 <= {p95:.2f} ms")
PY
