#!/usr/bin/env bash
# The training-recipe study (issue 15): train each (bag, seed) with the current recipe, judge it
# (fitness verdict) and evaluate it with the live planner settings on fresh evidence (3 evidence
# draws x 3 start seeds, tools/eval_matrix.sh); a table of every run and summary.json in OUT.
# Finished runs are kept: a second call only does what is missing.
# usage: tools/recipe_study.sh OUT "BAG ..." "SEED ..." [extra dlgpd train args...]
#   BUDGET=0 (default): plans run their full iterations (load-independent, so the study can run
#   beside other work); BUDGET=0.035 cuts them like the live planner (needs an idle machine).
#   EVAL_ARGS: extra dlgpd evaluate args (e.g. "--posterior sparse", the live graph's posterior).
#   EVIDENCE: the evaluation's evidence pool (default bags/pendulum_evidence).
set -euo pipefail
cd "$(dirname "$0")/.."
out="$1"; bags="$2"; seeds="$3"; shift 3
budget="${BUDGET:-0}"
mkdir -p "$out/models" "$out/eval"
for seed in $seeds; do  # every bag's seed 0 first: a stopped study still covers every bag
  for bag in $bags; do
    run="$(basename "$bag")_seed$seed"
    model="$out/models/$run"
    if [ ! -f "$model/model.json" ]; then
      ./dlgpd train --bags "$bag" --out "$model" --seed "$seed" --force "$@" > "$out/$run.train.log" 2>&1
    fi
    if ! grep -q '"reward_aliasing"' "$model/model.json"; then  # trained before the rule had it
      ./dlgpd judge --model "$model" --verdict-set --write > "$out/$run.judge.log" 2>&1 \
        || [ $? -eq 1 ]  # 1: judged unfit; anything else is an error
    fi
    if [ ! -f "$out/eval/$run/draw2.json" ]; then
      tools/eval_matrix.sh "$model" "$out/eval/$run" standard "${EVIDENCE:-bags/pendulum_evidence}" \
        --plan-budget "$budget" ${EVAL_ARGS:-} > "$out/eval/$run.log" 2>&1
    fi
    tail -1 "$out/eval/$run.log"
  done
done
. tools/env.sh  # the verdicts below are today's rule's (gp_dynamics.fitness), not the stored ones
python3 - "$out" <<'PY'
import glob, json, os, sys
from gp_dynamics.fitness import recorded_verdict
out = sys.argv[1]
rows = []
for model in sorted(glob.glob(f"{out}/models/*/model.json")):
    run = os.path.basename(os.path.dirname(model))
    record = json.load(open(model))
    files = sorted(glob.glob(f"{out}/eval/{run}/draw*.json"))
    eps = [e for f in files for e in json.load(open(f))["episodes"]]
    if not eps:
        continue
    fit = recorded_verdict(record).as_dict()  # the limits may have moved since training
    attempts = record.get("attempts") or [{"minutes": record["duration_s"] / 60}]
    rows.append({
        "run": run,
        "checkpoint_id": record["checkpoint_id"],
        "train_minutes": round(sum(a["minutes"] for a in attempts), 1),  # every attempt's
        "attempts": len(attempts),
        "kept_seed": record["seed"],
        "fit": fit["fit"],
        "latent_rmse_h10": round(fit["latent_rmse"], 3),
        "image_mae_h10": round(fit["image_mae"], 4),
        "reward_rmse_spreads": None if fit.get("reward_rmse") is None else round(fit["reward_rmse"], 3),
        "decision_error": None if fit.get("decision_error") is None else round(fit["decision_error"], 3),
        "reward_aliasing": None if fit.get("reward_aliasing") is None else round(fit["reward_aliasing"], 5),
        "chosen_epoch": (record["validation"].get("selection") or {}).get("chosen_epoch"),
        "successes": sum(e["success"] for e in eps),
        "trials": len(eps),
        "mean_return": round(sum(e["return"] for e in eps) / len(eps), 1),
    })
good = [r for r in rows if r["successes"] >= 8 * r["trials"] / 9]
summary = {
    "runs": rows,
    "controlling_runs": len(good),
    "verdict_agrees": sum(r["fit"] == (r in good) for r in rows),
}
json.dump(summary, open(f"{out}/summary.json", "w"), indent=1)
print("| run | minutes (attempts) | latent RMSE h10 | image MAE h10 | reward RMSE (spreads) | decision error | reward aliasing | verdict | epoch kept | swing-ups | mean return |")
print("|---|---|---|---|---|---|---|---|---|---|---|")
for r in rows:
    print(f"| {r['run']} | {r['train_minutes']} ({r['attempts']}) | {r['latent_rmse_h10']} | {r['image_mae_h10']} | "
          f"{r['reward_rmse_spreads']} | {r['decision_error']} | {r['reward_aliasing']} | {'fit' if r['fit'] else 'NOT FIT'} | {r['chosen_epoch']} | {r['successes']}/{r['trials']} | "
          f"{r['mean_return']} |")
print(f"{len(good)}/{len(rows)} runs swing up >= 8/9; the verdict agrees on {summary['verdict_agrees']}/{len(rows)}")
PY
