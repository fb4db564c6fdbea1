#!/usr/bin/env bash
# Issue 14's transfer matrix through the live graph (`dlgpd control --realtime`, 20 Hz): for each
# changed variant, 3 evidence draws of ROLLOUTS rollouts from the freshly recorded pool of that
# variant (matching) and of the standard pendulum (standard evidence) x 3 start seeds, beside the
# perfect-model yardsticks (`dlgpd yardstick`, live and paper CEM) on the same start seeds.
# Pools: bags/transfer_* (tools/make_bags.sh; seeds used nowhere else).
# usage: tools/eval_transfer_live.sh OUTDIR [MODEL] [extra control args, e.g. --method cem_ilqr]
# env: VARIANTS (default "mass_0.2 mass_1.5 inverted_action"), ROLLOUTS (default 50),
#   POOL (default transfer: the pools bags/POOL_<variant>; "fresh": pools recorded after the
#   planner's settings were chosen)
set -euo pipefail
cd "$(dirname "$0")/.."
out="$1"; model="${2:-models/pendulum}"
shift $(( $# < 2 ? $# : 2 ))
variants="${VARIANTS:-mass_0.2 mass_1.5 inverted_action}"
rollouts="${ROLLOUTS:-50}"
prefix="${POOL:-transfer}"
mkdir -p "$out"
for pool in standard $variants; do
  [ -f "bags/${prefix}_$pool/metadata.yaml" ] || { echo "missing bags/${prefix}_$pool: run tools/make_bags.sh" >&2; exit 2; }
done
for cem in fast paper; do  # perfect-model yardsticks on the same start seeds (kept if present)
  # shellcheck disable=SC2086
  [ -f "$out/perfect_$cem.json" ] || ./dlgpd yardstick --variant $variants --episodes 3 --seed 0 \
    --cem "$cem" --json "$out/perfect_$cem.json"
done
for variant in $variants; do
  for evidence in matching standard; do
    pool="$variant"; [ "$evidence" = standard ] && pool=standard
    for draw in 0 1 2; do
      run="$out/${variant}_${evidence}_draw$draw"
      rm -rf "$run.bag"
      ./dlgpd control --model "$model" --evidence "bags/${prefix}_$pool" --max-rollouts "$rollouts" \
        --evidence-seed "$draw" --variant "$variant" --episodes 3 --seed 0 --realtime \
        --bag "$run.bag" --json "$run.json" "$@" > "$run.log" 2>&1 \
        || { echo "control failed, see $run.log" >&2; exit 1; }
      echo "$variant $evidence draw $draw: $(tail -n 1 "$run.log")"
    done
  done
done
python3 - "$out" "$variants" "$rollouts" <<'PY'
import glob, json, sys
out, variants, rollouts = sys.argv[1], sys.argv[2].split(), sys.argv[3]
fast = json.load(open(f"{out}/perfect_fast.json"))
paper = json.load(open(f"{out}/perfect_paper.json"))
rows, summary = [], {}
print(f"\ntransfer matrix, live graph at 20 Hz, {rollouts} evidence rollouts, 3 draws x 3 start seeds")
print(f"{'variant':16} {'evidence':9} {'solved':>6} {'mean':>8} {'vs perfect live':>16} "
      f"{'vs paper':>9} {'p95 ms':>7} {'misses':>6}")
for variant in variants:
    for evidence in ("matching", "standard"):
        runs = [json.load(open(f)) for f in sorted(glob.glob(f"{out}/{variant}_{evidence}_draw*.json"))]
        eps = [e for r in runs for e in r["episodes"]]
        mean = sum(e["return"] for e in eps) / len(eps)
        solved = sum(e["success"] for e in eps)
        p95 = max(e["latency_ms"]["p95"] for e in eps)
        misses = sum(e["deadline_misses"] for e in eps)
        pf, pp = fast[variant]["mean_return"], paper[variant]["mean_return"]
        gap_f, gap_p = (mean - pf) / abs(pf), (mean - pp) / abs(pp)
        summary[f"{variant}/{evidence}"] = {
            "solved": solved, "trials": len(eps), "mean_return": mean,
            "returns": [e["return"] for e in eps], "held_from": [e.get("held_from") for e in eps],
            "perfect_live": pf, "perfect_paper": pp,
            "gap_to_perfect_live": gap_f, "gap_to_perfect_paper": gap_p,
            "latency_p95_ms": p95, "deadline_misses": misses,
        }
        print(f"{variant:16} {evidence:9} {solved:>3}/{len(eps):<2} {mean:8.1f} {gap_f:+15.1%} "
              f"{gap_p:+9.1%} {p95:7.1f} {misses:6d}")
json.dump(summary, open(f"{out}/summary.json", "w"), indent=2)
PY
