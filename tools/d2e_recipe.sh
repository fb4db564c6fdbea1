#!/usr/bin/env bash
# The D2E recipe (issue 11; README "The D2E world model"), end to end: the world model (iGMM-VAE +
# recurrent GP, horizon-5 open-loop term), ten iterations of the D2E loop from a new actor with
# half of its batches from its own episodes and 5 selection trials per iteration, then 9 trials
# of the kept policy. Prints and writes (OUT/recipe.json) each stage's minutes.
# usage: tools/d2e_recipe.sh BAG OUT [more train args, e.g. --seed 1 or --prior gaussian]
# env: POLICY_FIRST=1: train-policy on the world model first (50 rollouts of
#   bags/pendulum_evidence), and the loop continues that actor (--init-policy; with the
#   selection it is iteration 0, a candidate like the others). POLICY_SEEDS=C (with
#   POLICY_FIRST): train-policy learns C policies and keeps the best by 5 real trials
#   (--seeds C --select-trials 5). WORLD=DIR: use the world model in DIR instead of training
#   one (its minutes are then not counted).
set -euo pipefail
cd "$(dirname "$0")/.."
[ $# -ge 2 ] || { echo "usage: tools/d2e_recipe.sh BAG OUT [train args...]" >&2; exit 2; }
bag="$1"; out="$2"; shift 2
[ -f "$bag/metadata.yaml" ] || { echo "d2e_recipe: no bag at $bag (tools/make_bags.sh records them)" >&2; exit 2; }
mkdir -p "$out"
dlgpd="${DLGPD:-./dlgpd}"
world="${WORLD:-$out/world}"
t0=$(date +%s)
[ -n "${WORLD:-}" ] || "$dlgpd" train --config d2e --network fast --bags "$bag" --updates 1500 \
  --lr 3e-3 --transition-weight 20 --initial-std 0.0101 --motion-weight 30 --inducing 256 \
  --lag 1 --multistep-weight 300 --multistep-horizon 5 --out "$world" "$@" 2> "$out/train.log"
t1=$(date +%s)
init=()
if [ -n "${POLICY_FIRST:-}" ]; then
  "$dlgpd" train-policy --model "$world" --evidence bags/pendulum_evidence --max-rollouts 50 \
    --out "$out/policy0" ${POLICY_SEEDS:+--seeds "$POLICY_SEEDS" --select-trials 5} \
    > "$out/policy0.log" 2>&1
  init=(--init-policy "$out/policy0")
fi
tp=$(date +%s)
"$dlgpd" d2e --init "$world" --bags "$bag" --out "$out/loop" --iterations 10 \
  --collected-share 0.5 --select-trials 5 "${init[@]}"
t2=$(date +%s)
"$dlgpd" evaluate --model "$out/loop/model" --evidence bags/pendulum_evidence --method policy \
  --policy "$out/loop/policy" --episodes 9 --seed 0 --json "$out/eval9.json"
python3 - "$out" "$t0" "$t1" "$tp" "$t2" <<'PY'
import json, sys
out, t0, t1, tp, t2 = sys.argv[1], *map(int, sys.argv[2:])
trials = json.load(open(f"{out}/eval9.json"))
record = {"train_min": round((t1 - t0) / 60, 1), "policy_min": round((tp - t1) / 60, 1),
          "loop_min": round((t2 - tp) / 60, 1), "total_min": round((t2 - t0) / 60, 1),
          "mean_return": trials["mean_return"], "successes": trials["successes"],
          "episodes": len(trials["episodes"])}
json.dump(record, open(f"{out}/recipe.json", "w"), indent=2)
print(f"d2e_recipe: world model {record['train_min']} min + policy {record['policy_min']} min + "
      f"loop {record['loop_min']} min = {record['total_min']} min; policy {record['successes']}/{record['episodes']}, "
      f"mean return {record['mean_return']:.1f} ({out}/recipe.json)")
PY
