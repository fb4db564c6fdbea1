"""Model error or optimiser error? The learned objective's verdict along its own swing-up.

Runs one pendulum trial planned on the learned objective as the live planner plans it (the
model's GPs conditioned on one evidence draw, sparse posterior, the terminal value fitted on
it, the live CEM's size with no time budget, horizon 10), and at every step also plans on the
true objective (the closed-form dynamics plus the exact value, ``dlgpd yardstick --value
exact``; a warm-started CEM of 300 x 20). Both plans are scored in both objectives:

- the learned objective rates the true plan higher (by more than ``--margin``): the optimiser
  missed a plan its own model prefers (an optimiser error);
- the true objective rates the true plan higher and the learned one does not: the model ranks
  plans wrongly there (a model error).

usage: python tools/objective_probe.py MODEL [--bag B] [--draw D] [--variant V] [--seed S]
                                       [--refit-steps N] [--rows A-B] [--margin M]
  --rows: the steps printed in full (default 0-69, every third); the totals cover all steps
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np
import torch
from gp_dynamics.data import load_rollouts, select_rollouts
from gp_dynamics.evidence import build_evidence
from gp_dynamics.model import load_model, mean_snapshots
from gp_dynamics.objective import make_mean_objective
from gp_dynamics.posterior import FusedMean
from gp_dynamics.store import GPDynamicsConfig
from gp_dynamics.value import attach_value

from dlgpd_bringup.evaluate_cmd import CEM_PRESETS
from dlgpd_bringup.evaluation import TRIAL_STEPS, trial_env
from dlgpd_bringup.yardstick import _true_objective
from planner.cem import CEM
from sim_bridge import pendulum


def learned_objective(model_dir: str, bag: str, draw: int, refit_steps: int):
    loaded = load_model(model_dir)
    model = loaded.model
    pool = load_rollouts([bag], model.network.resolution, task="pendulum")
    chosen = select_rollouts(pool, 50, draw)
    evidence = build_evidence(model, chosen, checkpoint_id=loaded.checkpoint_id)
    if refit_steps:
        from gp_dynamics.refit import refit

        model, _ = refit(model, evidence, refit_steps, points=GPDynamicsConfig.refit_points)
    snapshots = mean_snapshots(model, evidence, "sparse", GPDynamicsConfig.inducing_points)
    fused = attach_value(FusedMean(*snapshots), evidence, GPDynamicsConfig.value_gamma)
    return loaded, fused


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("model")
    parser.add_argument("--bag", default="bags/pendulum_evidence")
    parser.add_argument("--draw", type=int, default=0, help="evidence draw (50 rollouts)")
    parser.add_argument("--variant", default="standard")
    parser.add_argument("--seed", type=int, default=0, help="start seed of the trial")
    parser.add_argument("--refit-steps", type=int, default=0, help="as dlgpd evaluate's")
    parser.add_argument("--rows", default=None, help="steps printed in full, e.g. 60-89")
    parser.add_argument("--margin", type=float, default=1.0, help="return difference counted")
    args = parser.parse_args()
    torch.set_num_threads(1)
    variant = pendulum.get_variant(args.variant)
    value = pendulum.exact_value(variant, GPDynamicsConfig.value_gamma)
    loaded, fused = learned_objective(args.model, args.bag, args.draw, args.refit_steps)
    model = loaded.model
    fast = CEM_PRESETS["fast"]
    bound = pendulum.MAX_TORQUE
    fast = dataclasses.replace(fast, action_low=-bound, action_high=bound)
    learned_cem = CEM(fast, 1, seed=args.seed)
    true_cem = CEM(dataclasses.replace(fast, candidates=300, elites=30, iterations=20), 1)
    if args.rows:
        first, _, last = args.rows.partition("-")
        rows = set(range(int(first), int(last or first) + 1))
    else:
        rows = set(range(0, 70, 3))
    env, stacker = trial_env("pendulum", args.variant, args.seed, 1, model.network.resolution)
    rewards, optimiser_misses, model_misses, model_loss = [], 0, 0, 0.0
    print("step  angle  speed | learned: own plan  true plan | true: own plan  true plan | first")
    try:
        for t in range(TRIAL_STEPS):
            obs = stacker.push(env.render())
            (theta,), (speed,) = env.state()
            with torch.no_grad():
                z = model.encode_mean(obs[None])[0]

                learned = make_mean_objective(fused, z)
                true = _true_objective(env, value=value)  # the current state's, until env.step
                own = learned_cem.plan(learned).actions[None]
                best = true_cem.plan(true).actions[None]
                scores = [float(f(a)[0]) for f in (learned, true) for a in (own, best)]
            own_l, best_l, own_t, best_t = scores
            optimiser_misses += best_l > own_l + args.margin
            if best_t > own_t + args.margin and best_l <= own_l + args.margin:
                model_misses += 1
                model_loss += best_t - own_t
            if t in rows:
                print(
                    f"{t:4d} {pendulum.angle_normalize(theta):6.2f} {speed:6.2f} | "
                    f"{own_l:15.2f} {best_l:10.2f} | {own_t:12.2f} {best_t:10.2f} | "
                    f"{float(own[0, 0, 0]):5.2f} / {float(best[0, 0, 0]):5.2f}",
                    flush=True,
                )
            rewards.append(env.step(np.asarray(own[0, 0], dtype=float)).reward)
    finally:
        env.close()
    r = np.asarray(rewards)
    held = next((i for i in range(len(r)) if (r[i:] > -1).all()), None)
    print(
        f"return {r.sum():.1f}, held from step {held}; of {len(r)} steps: optimiser misses "
        f"{optimiser_misses} (the learned objective prefers the true plan by > {args.margin}), "
        f"model misses {model_misses} (only the true objective does; {model_loss:.1f} true "
        "return between the plans, summed)"
    )


if __name__ == "__main__":
    main()
