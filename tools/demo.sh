#!/usr/bin/env bash
# make demo: the transfer story on the shipped model, through the live ROS 2 graph in real time.
#  1. record standard evidence; start the control graph (sim, encoder, gp_dynamics, CEM+iLQR planner,
#     recorder) at 20 Hz and swing up the standard pendulum;
#  2. switch the sim to a changed system (DEMO_VARIANT, default inverted_action: an inverted
#     motor; mass_1.5 for a heavier pole): the controller struggles;
#  3. record an exploration bag on the changed system and swap the GP evidence with one service
#     call while the graph keeps running (the GPs' hyperparameters refitted on it in 30 steps,
#     a few seconds; the old evidence stays in force meanwhile); 4. swing up the changed
#     pendulum again.
# DEMO_TASK (default pendulum; cartpole) runs the same story on another task's shipped model
# (models/TASK; its variants: README, "Tasks").
set -euo pipefail
cd "$(dirname "$0")/.."
task="${DEMO_TASK:-pendulum}"
model="models/$task"
[ -f "$model/model.json" ] || { echo "demo: no shipped model for task $task ($model); shipped: $(ls models | tr '\n' ' ')" >&2; exit 2; }
variant="${DEMO_VARIANT:-inverted_action}"
run="demo-$(date +%Y%m%d-%H%M%S)"
dir="bags/$run"
export ROS_DOMAIN_ID="${ROS_DOMAIN_ID:-$((60 + $$ % 40))}"
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
mkdir -p "$dir"
started=$(date +%s)

echo "== 1/5 record 200 random-exploration episodes of the standard $task -> $dir/evidence_standard"
./dlgpd explore --task "$task" --episodes 200 --bag "$dir/evidence_standard" --seed 2

echo "== 2/5 start the control graph (real time, 20 Hz) on 50 of them; domain $ROS_DOMAIN_ID"
./dlgpd control --model "$model" --evidence "$dir/evidence_standard" --max-rollouts 50 \
  --evidence-seed 0 --realtime --episodes 0 --serve --bag "$dir/control" > "$dir/control.log" 2>&1 &
control=$!
# SIGTERM: a background job of a script ignores SIGINT
trap 'kill -TERM $control 2>/dev/null || true; wait $control 2>/dev/null || true' EXIT
for _ in $(seq 600); do
  grep -q "graph keeps running" "$dir/control.log" && break
  kill -0 $control 2>/dev/null || { cat "$dir/control.log"; exit 1; }
  sleep 0.2
done
grep "evidence .* in force" "$dir/control.log"
./dlgpd trials --variant standard --episodes 2 --seed 0 --json "$dir/1_standard.json"

echo "== 3/5 the sim switches to $variant; same evidence"
./dlgpd trials --variant "$variant" --episodes 2 --seed 0 --json "$dir/2_${variant}_before.json"

echo "== 4/5 record 100 exploration episodes on $variant, swap the evidence (graph keeps running)"
./dlgpd explore --task "$task" --episodes 100 --bag "$dir/evidence_$variant" --variant "$variant" --seed 7
./dlgpd swap-evidence --bags "$run/evidence_$variant" --max-rollouts 100 --refit-steps 30

echo "== 5/5 $variant again, on the swapped evidence"
./dlgpd trials --variant "$variant" --episodes 2 --seed 0 --json "$dir/3_${variant}_after.json"

python3 - "$dir" "$variant" "$task" <<'PY'
import json, sys
d, v, task = sys.argv[1], sys.argv[2], sys.argv[3]
rows = [(f"standard {task}, standard evidence", "1_standard"),
        (f"{v}, standard evidence", f"2_{v}_before"),
        (f"{v}, {v} evidence (swapped)", f"3_{v}_after")]
print(f"\nsummary (2 trials each, 150 steps at 20 Hz; success: the {task}'s rule, README \"Tasks\")")
for label, name in rows:
    r = json.load(open(f"{d}/{name}.json"))
    rets = ", ".join(f"{e['return']:.0f}" for e in r["episodes"])
    print(f"  {label:42s} mean return {r['mean_return']:8.1f}  ({rets})  successes "
          f"{r['successes']}/{len(r['episodes'])}  latency p95 {r['latency_ms']['p95']:.0f} ms")
PY
echo
echo "bags: $dir/evidence_standard, $dir/evidence_$variant (exploration), $dir/control (the"
echo "whole controlled run: camera, latents, commands, plans, evidence); node logs: $dir/logs/control"
echo "demo took $(( $(date +%s) - started )) s"
