"""`dlgpd yardstick`: swing-up trials planned on the true dynamics (a perfect model).

The same CEM, the same start states (``PendulumEnv`` seeds) and the same score as
``dlgpd evaluate`` and the live trials, but the objective is the simulator's own equations
(``sim_bridge.pendulum.rollout_returns``), so the returns measure what the optimiser can do at a
budget, without model error: the yardstick for every learned-model result.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import torch

from dlgpd_bringup.evaluate_cmd import CEM_PRESETS
from dlgpd_bringup.evaluation import TRIAL_STEPS, Trial, summary
from planner.cem import CEM, CEMConfig
from sim_bridge import pendulum
from sim_bridge.env import PendulumEnv, sanitize_effort


def _true_objective(state: tuple[float, float], truth: pendulum.Variant):
    def objective(actions: torch.Tensor) -> torch.Tensor:
        efforts = actions[..., 0].double().numpy()
        return torch.from_numpy(pendulum.rollout_returns(*state, efforts, truth))

    return objective


def perfect_trial(config: CEMConfig, variant: str, seed: int, steps: int = TRIAL_STEPS) -> Trial:
    """One swing-up (start as in ``evaluation.run_trial``) planned on the true dynamics."""
    env = PendulumEnv(variant, image_size=16, seed=seed)
    env.reset("swingup")
    truth = pendulum.get_variant(variant)
    cem = CEM(config, action_dim=1, seed=seed)
    trial = Trial(seed)
    try:
        for _ in range(steps):
            started = time.perf_counter()
            actions = cem.plan(_true_objective(env.state(), truth)).actions
            trial.plan_ms.append((time.perf_counter() - started) * 1e3)
            effort, _ = sanitize_effort(actions[0].double().numpy())  # as the sim node does
            trial.rewards.append(env.step(effort).reward)
    finally:
        env.close()
    return trial


def run_yardstick(args) -> int:
    config = CEM_PRESETS[args.cem]
    if args.horizon is not None:
        config = dataclasses.replace(config, horizon=args.horizon)
    records = {}
    for variant in args.variant:
        trials = [
            perfect_trial(config, variant, args.seed + k, args.steps) for k in range(args.episodes)
        ]
        record = summary(trials)
        for episode in record["episodes"]:
            del episode["rewards"]
        records[variant] = record | {"cem": dataclasses.asdict(config)}
        print(
            f"perfect model, {args.cem} CEM ({config.candidates} x {config.iterations} "
            f"h{config.horizon}), {variant:16} mean return {record['mean_return']:8.1f}  "
            f"successes {record['successes']}/{len(trials)}  "
            f"returns {[round(e['return']) for e in record['episodes']]}",
            flush=True,
        )
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(records, indent=2))
    return 0
