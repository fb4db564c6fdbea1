"""`dlgpd yardstick`: trials of any task planned on the true dynamics (a perfect model).

The same CEM, the same start states (``TaskEnv`` seeds) and the same score as ``dlgpd
evaluate`` and the live trials, but the objective is the simulator itself
(``TaskEnv.returns``: the pendulum's closed-form equations, MuJoCo rollouts of the other
tasks), so the returns measure what the optimiser can do at a budget, without model error: the
yardstick for every learned-model result.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import torch
from gp_dynamics.store import GPDynamicsConfig

from dlgpd_bringup.evaluate_cmd import CEM_PRESETS
from dlgpd_bringup.evaluation import TRIAL_STEPS, Trial, summary
from planner.cem import CEM, CEMConfig
from planner.policies import PlannerConfig
from sim_bridge.pendulum import ExactValue, exact_value, get_variant
from sim_bridge.tasks import TaskEnv, get_task, sanitize_action


def _true_objective(
    env: TaskEnv,
    terminal_weight: float = 0.0,
    coast_steps: int = 0,
    value: ExactValue | None = None,
):
    def objective(actions: torch.Tensor) -> torch.Tensor:
        a = actions.double().numpy()
        if coast_steps:  # the coast: zero actions appended, their true rewards counted
            a = np.concatenate([a, np.zeros((a.shape[0], coast_steps, a.shape[2]))], 1)
        return torch.from_numpy(env.returns(a, terminal_weight, value))

    return objective


def perfect_trial(
    config: CEMConfig,
    variant: str,
    seed: int,
    steps: int = TRIAL_STEPS,
    task: str = "pendulum",
    terminal_weight: float = PlannerConfig.terminal_weight,
    coast_steps: int = PlannerConfig.coast_steps,
    value: ExactValue | None = None,
) -> Trial:
    """One trial (start as in ``evaluation.run_trial``) planned on the true dynamics, with the
    planner's terminal value (``terminal_weight``) on the true reward, and ``value``
    (``sim_bridge.pendulum.exact_value``, the pendulum's) at each plan's final state."""
    env = TaskEnv(task, variant, image_size=16, seed=seed)
    env.reset("swingup")
    limit = env.task.action_bound
    config = dataclasses.replace(config, action_low=-limit, action_high=limit)
    cem = CEM(config, action_dim=env.task.action_dim, seed=seed)
    trial = Trial(seed, task=task)
    try:
        for _ in range(steps):
            trial.solved.append(env.solved())
            started = time.perf_counter()
            objective = _true_objective(env, terminal_weight, coast_steps, value)
            actions = cem.plan(objective).actions
            trial.plan_ms.append((time.perf_counter() - started) * 1e3)
            action, _ = sanitize_action(actions[0].double().numpy(), env.task)  # as the sim does
            trial.rewards.append(env.step(action).reward)
    finally:
        env.close()
    return trial


def still_trial(
    variant: str, seed: int, steps: int = TRIAL_STEPS, task: str = "pendulum"
) -> Trial:
    """One trial (same start) with zero action throughout: hanging still, the floor a
    controller has to beat."""
    env = TaskEnv(task, variant, image_size=16, seed=seed)
    env.reset("swingup")
    zero = np.zeros(env.task.action_dim)
    trial = Trial(seed, task=task)
    try:
        for _ in range(steps):
            trial.solved.append(env.solved())
            trial.plan_ms.append(0.0)
            trial.rewards.append(env.step(zero).reward)
    finally:
        env.close()
    return trial


def _exact_values(args):
    """variant -> the exact terminal value the trials plan with (``--value exact``), or None."""
    if getattr(args, "value", "none") != "exact":
        return lambda variant: None
    if args.still:
        raise SystemExit("yardstick: --value exact plans; --still does not")
    if args.task != "pendulum":
        raise SystemExit(
            f"yardstick: --value exact needs the pendulum (value iteration on its 2-D state "
            f"grid); {args.task} has no exact value"
        )
    gamma = GPDynamicsConfig.value_gamma  # the discount of the value the live planner plans with
    return lambda variant: exact_value(get_variant(variant), gamma)


def run_yardstick(args) -> int:
    if args.terminal_weight is None:
        args.terminal_weight = PlannerConfig.terminal_weight
    if args.coast_steps is None:
        args.coast_steps = PlannerConfig.coast_steps
    config = CEM_PRESETS[args.cem]
    if args.horizon is not None:
        config = dataclasses.replace(config, horizon=args.horizon)
    elif args.cem == "fast" and get_task(args.task).plan_horizon is not None:
        config = dataclasses.replace(config, horizon=get_task(args.task).plan_horizon)
    value_of = _exact_values(args)
    records = {}
    for variant in args.variant:
        value = value_of(variant)
        trials = [
            still_trial(variant, args.seed + k, args.steps, args.task)
            if args.still
            else perfect_trial(
                config,
                variant,
                args.seed + k,
                args.steps,
                args.task,
                args.terminal_weight,
                args.coast_steps,
                value,
            )
            for k in range(args.episodes)
        ]
        record = summary(trials)
        for episode in record["episodes"]:
            del episode["rewards"]
        records[variant] = record | {
            "cem": None if args.still else dataclasses.asdict(config),
            "terminal_weight": None if args.still else args.terminal_weight,
            "coast_steps": None if args.still else args.coast_steps,
            "value": None if value is None else value.describe(),
            "policy": "zero action" if args.still else "perfect-model CEM",
            "task": args.task,
        }
        what = (
            "zero action (hanging still)"
            if args.still
            else f"perfect model, {args.cem} CEM ({config.candidates} x {config.iterations} "
            f"h{config.horizon}" + ("" if value is None else f", {value.describe()} value") + ")"
        )
        print(
            f"{what}, {args.task}, {variant:16} mean return {record['mean_return']:8.1f}  "
            f"successes {record['successes']}/{len(trials)}  "
            f"returns {[round(e['return']) for e in record['episodes']]}",
            flush=True,
        )
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(records, indent=2))
    return 0
