#!/usr/bin/env bash
# make demo: record a short random-exploration run through the real node graph, then show it.
set -euo pipefail
cd "$(dirname "$0")/.."
bag="bags/demo-$(date +%Y%m%d-%H%M%S)"
echo "== dlgpd explore: 20 episodes (sim_bridge + random planner + recorder, lockstep) -> $bag"
./dlgpd explore --episodes 20 --bag "$bag" --seed 0
echo
echo "== dlgpd bag info $bag"
./dlgpd bag info "$bag"
echo
echo "Node logs: bags/logs/$(basename "$bag")/"

if [ -f models/pendulum/model.json ]; then
  echo
  echo "== dlgpd evaluate: one swing-up trial from pixels with the shipped model (models/pendulum),"
  echo "   20 evidence rollouts from the bag just recorded, CEM 300 x 5"
  ./dlgpd evaluate --model models/pendulum --evidence "$bag" --max-rollouts 20 --episodes 1 --cem fast
fi
