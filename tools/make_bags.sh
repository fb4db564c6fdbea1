#!/usr/bin/env bash
# The exploration bags behind the shipped model and its evaluation (seeds recorded here).
set -euo pipefail
cd "$(dirname "$0")/.."
# usage: tools/make_bags.sh [BAG ...]   (no names: every bag below; names: only those)
wanted=" $* "
wants() { [ "$wanted" = "  " ] || [[ "$wanted" == *" $1 "* ]]; }
# explore BAG EPISODES SEED VARIANT [TASK]
explore() {
  wants "$1" || return 0
  [ -f "bags/$1/metadata.yaml" ] || ./dlgpd explore --bag "bags/$1" --episodes "$2" --seed "$3" --variant "$4" --task "${5:-pendulum}" ${GOAL:+--goal-episodes "$GOAL"}
}
explore pendulum_train     500 1 standard         # training data (paper: 500 random rollouts)
explore pendulum_evidence  200 2 standard         # separate evidence pool for evaluation
explore pendulum_mass_1.5   50 3 mass_1.5         # transfer: heavier pole
explore pendulum_inverted   50 4 inverted_action  # transfer: inverted motor
# transfer matrix (tools/eval_transfer_live.sh): fresh pools per variant, seeds used nowhere else
explore transfer_standard         100 11 standard
explore transfer_mass_0.2         100 12 mass_0.2
explore transfer_mass_1.5         100 13 mass_1.5
explore transfer_inverted_action  100 14 inverted_action
# the same matrix on pools recorded after its settings were chosen (POOL=fresh, 2026-12-22)
explore fresh_standard         100 101 standard
explore fresh_mass_0.2         100 102 mass_0.2
explore fresh_mass_1.5         100 103 mass_1.5
explore fresh_inverted_action  100 104 inverted_action
# training-recipe study (tools/recipe_study.sh): fresh training draws, seeds used nowhere else
explore train_s21 500 21 standard
explore train_s31 500 31 standard
explore train_s32 500 32 standard
explore train_s41 500 41 standard
explore train_s42 500 42 standard
explore train_s81 500 81 standard  # the 10-run study with the 3-step value planner
explore train_s82 500 82 standard
explore train_s83 500 83 standard  # D2E's fresh training draws (issue 11, 2026-12-24)
explore train_s84 500 84 standard
# the position-and-difference latent (--frame-code; README "Training"): fresh bags for its study
explore train_s91 500 91 standard
explore train_s92 500 92 standard
explore study_evidence 200 93 standard  # the frame-code study's evaluation pool (docs/NOTEBOOK.md "Planning horizon")
# the confirmation study (README "Training"): the default recipe and verdict, frozen, on new draws
explore train_s94 500 94 standard
explore train_s95 500 95 standard
explore confirm_evidence 200 96 standard  # its evaluation pool
explore train_s97 500 97 standard  # the reward-aliasing rule's test runs (2026-12-22)
explore train_s98 500 98 standard
# SOLAR labels (README "Sparse labels"): exploration + goal images labelled by the scripted judge
! wants labels_s51 || [ -f bags/labels_s51/metadata.yaml ] || ./dlgpd explore --bag bags/labels_s51 --episodes 200 --seed 51 --goal-images 200
# more tasks (issue 10; README "Tasks"): training data and a separate evidence pool each
explore cartpole_train    500 61 standard cartpole
explore cartpole_evidence 200 62 standard cartpole
# episodes started near the balanced pole (docs/NOTEBOOK.md "Tasks", 2026-12-25): 1 random + GOAL
GOAL=150 explore cartpole_goal_train    1 63 standard cartpole
GOAL=100 explore cartpole_goal_evidence 1 64 standard cartpole
GOAL=50 explore pendulum_goal_evidence 1 105 standard  # the same for the pendulum (not used)
explore new_mass_0.2 100 106 mass_0.2  # the refit's check on a pool it was not tuned on (2026-12-25)
# the live transfer matrix with the refit on pools recorded after its settings were chosen
# (POOL=refitcheck tools/eval_transfer_live.sh OUT models/pendulum --refit-steps 30, 2026-12-25)
explore refitcheck_standard         100 111 standard
explore refitcheck_mass_0.2         100 112 mass_0.2
explore refitcheck_mass_1.5         100 113 mass_1.5
explore refitcheck_inverted_action  100 114 inverted_action
# the heavy catch's optimiser check on a pool recorded after it was measured (2026-12-25)
explore check25_mass_1.5 100 125 mass_1.5
explore reacher_train     500 71 standard reacher
explore reacher_evidence  200 72 standard reacher
