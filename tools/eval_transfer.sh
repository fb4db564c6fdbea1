#!/usr/bin/env bash
# Transfer check: the same model with 20 evidence rollouts of the changed system (matching)
# versus 20 standard rollouts (mismatching), 3 trials each, for mass_1.5 and inverted_action.
# usage: tools/eval_transfer.sh MODEL OUTDIR [extra evaluate args...]
set -euo pipefail
cd "$(dirname "$0")/.."
model="$1"; out="$2"; shift 2
mkdir -p "$out"
export OMP_NUM_THREADS=1
run() {  # variant evidence-bag label
  ./dlgpd evaluate --model "$model" --evidence "$2" --max-rollouts 20 --variant "$1" \
    --episodes 3 --seed 0 --cem fast --json "$out/$1_$3.json" "${@:4}" > "$out/$1_$3.log" 2>&1
}
run mass_1.5 bags/pendulum_mass_1.5 matching "${@:1}" & run mass_1.5 bags/pendulum_evidence mismatching "${@:1}" & wait
run inverted_action bags/pendulum_inverted matching "${@:1}" & run inverted_action bags/pendulum_evidence mismatching "${@:1}" & wait
python3 - "$out" <<'PY'
import json, sys, glob, os
for f in sorted(glob.glob(sys.argv[1] + "/*.json")):
    r = json.load(open(f))
    print(f"{os.path.basename(f)[:-5]:32} mean return {r['mean_return']:8.1f}  successes "
          f"{r['successes']}/{len(r['episodes'])}  returns {[round(e['return']) for e in r['episodes']]}")
PY
