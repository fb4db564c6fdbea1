"""`dlgpd evaluate`: closed-loop trials of any task in the ROS-free env, planning from pixels.

One function wires the parts: the env renders a frame, the encoder maps the two newest frames
to a latent, CEM plans on the GP posterior of the evidence, the first action is applied.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from gp_dynamics.model import Dynamics, LoadedModel
from gp_dynamics.neural import NeuralMean
from gp_dynamics.objective import make_mean_objective, make_objective
from gp_dynamics.posterior import FusedMean
from latent_encoder.preprocess import FrameStacker

from planner.actor import PolicyRuntime
from planner.cem import CEM, CEMConfig
from planner.methods import MethodPlanner, RGPPlanner, ilqr_beside
from planner.policies import PlannerConfig
from planner.workers import RolloutWorkers
from sim_bridge.tasks import TaskEnv, get_task, sanitize_action

TRIAL_STEPS = 150


class TaskScore:
    """Return and success of a trial from its ``rewards`` and the ``solved`` flags of the
    states its frames showed, by its task's rule (``sim_bridge.tasks``; offline and live)."""

    rewards: list[float]
    solved: list[bool]
    task: str

    @property
    def total(self) -> float:
        return float(np.sum(self.rewards))

    @property
    def success(self) -> bool:
        return get_task(self.task).trial_success(self.rewards, self.solved)

    @property
    def held_from(self) -> int | None:
        """The step from which the trial stayed in its task's success band (None: it ended out
        of the band)."""
        return get_task(self.task).held_from(self.rewards, self.solved)


class SwingupScore(TaskScore):
    """The pendulum's score (success: the last 25 rewards > -1), for callers that only keep
    rewards (the live trial client)."""

    solved: list[bool] = []
    task: str = "pendulum"


@dataclass
class Trial(TaskScore):
    seed: int
    rewards: list[float] = field(default_factory=list)
    # the planner's time per step (encoding, the decision and the plan made ahead) and the
    # time from the frame to the action alone (encoding and the decision)
    plan_ms: list[float] = field(default_factory=list)
    decide_ms: list[float] = field(default_factory=list)
    solved: list[bool] = field(default_factory=list)
    task: str = "pendulum"
    plans_without_value: int = 0  # planned without the terminal value (value_support)
    plans_ahead: int = 0  # actions from a plan made ahead (plan_ahead)
    # |latent - its prediction| of each plan made ahead (latent units)
    ahead_deviations: list[float] = field(default_factory=list)


def percentiles(values: list[float]) -> dict:
    """p50 and p95 of ``values`` (NaN for none)."""
    if not values:
        return {"p50": float("nan"), "p95": float("nan")}
    return {"p50": float(np.percentile(values, 50)), "p95": float(np.percentile(values, 95))}


def plans_ahead(requested: bool | None, dynamics) -> bool:
    """Whether trials on ``dynamics`` plan ahead: as ``requested``, or (None) the planner's
    default where it applies, on a GP mean snapshot (not the neural baseline's or the sampled
    posteriors' dynamics, which have none); ValueError when requested where it cannot."""
    mean = isinstance(dynamics, FusedMean)
    if requested and not mean:
        raise ValueError("planning ahead plans on a GP mean snapshot (no --neural or samples)")
    return PlannerConfig.plan_ahead and mean if requested is None else bool(requested)


def objective_factory(
    dynamics: Dynamics | FusedMean | NeuralMean,
    reward_samples: int = 0,
    seed: int = 0,
    terminal_weight: float = 0.0,
    coast_steps: int = 0,
    value_along: float = 0.0,
    value_support: float = 0.0,
) -> Callable[[torch.Tensor], Callable]:
    """start latent -> CEM objective; a FusedMean snapshot (what the live planner runs), the
    neural baseline's mean rollouts, or the cached exact posteriors with optional reward
    sampling."""
    if isinstance(dynamics, FusedMean | NeuralMean):
        return lambda latent: make_mean_objective(
            dynamics, latent, terminal_weight, coast_steps, value_along, value_support
        )
    if terminal_weight or coast_steps:
        raise ValueError("a terminal value needs a mean snapshot (no --reward-samples)")
    generator = torch.Generator().manual_seed(seed)
    return lambda latent: make_objective(dynamics, latent, reward_samples, generator)


def trial_env(
    task: str, variant: str, seed: int, action_dim: int, resolution: int
) -> tuple[TaskEnv, FrameStacker]:
    """The env of one trial at its evaluation start (seeded) and a frame stacker for the model."""
    env = TaskEnv(task, variant, image_size=64, seed=seed)
    if env.task.action_dim != action_dim:
        env.close()
        raise ValueError(
            f"task {task} takes {env.task.action_dim} actions, the model {action_dim}"
        )
    env.reset("swingup")
    return env, FrameStacker(resolution)


def run_trial(
    loaded: LoadedModel,
    dynamics: Dynamics | FusedMean,
    cem_config: CEMConfig,
    variant: str,
    seed: int,
    steps: int = TRIAL_STEPS,
    reward_samples: int = 0,
    method: str = "cem",
    ilqr_iterations: int = PlannerConfig.ilqr_iterations,
    plan_budget: float | None = None,
    on_frame: Callable[[np.ndarray, np.ndarray, tuple[float, ...], np.ndarray], None]
    | None = None,
    task: str = "pendulum",
    on_plan: Callable[[np.ndarray, np.ndarray], None] | None = None,
    terminal_weight: float = PlannerConfig.terminal_weight,
    coast_steps: int = PlannerConfig.coast_steps,
    budget_quantile: float = PlannerConfig.budget_quantile,
    policy: PolicyRuntime | None = None,
    value_along: float = PlannerConfig.value_along,
    value_support: float = PlannerConfig.value_support,
    plan_ahead: bool = False,
    ahead_radius: float = PlannerConfig.ahead_radius,
    workers: RolloutWorkers | None = None,
) -> Trial:
    """One trial of ``task`` from its evaluation start (``swingup``; the pendulum's: theta = pi
    +- 0.05, theta_dot = +-0.05, seeded), ``steps`` planned steps.

    ``method`` cem | ilqr | cem_ilqr | policy (``planner.methods``; ilqr needs a FusedMean
    snapshot, policy the ``policy``);
    ``plan_budget`` (seconds) cuts each plan as the live planner's anytime budget does (with
    ``budget_quantile`` as the live planner's ``budget_quantile``; methods other than cem).
    ``on_frame(latent, action, state, image)`` is called for every planned frame: the latent
    planned from, the action applied after it, the true state the frame shows (the joints'
    positions, then velocities: the pendulum's (theta, theta_dot)) and the rendered frame.
    ``on_plan(latent, plan)`` gets the whole planned action sequence ``H x K`` of each step.
    ``plan_ahead`` plans each next step ahead, after its action, with the full ``plan_budget``
    (``MethodPlanner.prepare``), as the live planner with ``plan_ahead``; ``plan_ms`` counts
    both plans of a step, ``decide_ms`` the frame-to-action part. None: the planner's default
    on a GP mean snapshot, off on other dynamics (neural, sampled rewards). ``workers``
    (``planner.workers.RolloutWorkers``) score a share of CEM's candidates, as the live
    planner's ``rollout_workers``."""
    model = loaded.model
    env, stacker = trial_env(task, variant, seed, model.action_dim, model.network.resolution)
    cem = CEM(cem_config, model.action_dim, seed=seed)
    make = objective_factory(
        dynamics, reward_samples, seed, terminal_weight, coast_steps, value_along, value_support
    )
    plan_ahead = plans_ahead(plan_ahead, dynamics)
    planner = None
    if method != "cem" or plan_ahead or workers is not None:
        if not isinstance(dynamics, FusedMean):
            what = f"method {method}" if method != "cem" else "planning ahead"
            raise ValueError(f"{what} plans on a GP mean snapshot (no --reward-samples)")
        planner = MethodPlanner(
            cem_config,
            ilqr_beside(cem_config, ilqr_iterations),
            model.action_dim,
            seed=seed,
            terminal_weight=terminal_weight,
            coast_steps=coast_steps,
            budget_quantile=budget_quantile,
            value_along=value_along,
            value_support=value_support,
        )
        planner.policy = policy
        planner.workers = workers
    trial = Trial(seed, task=task)
    try:
        for _ in range(steps):
            image = env.render()
            obs = stacker.push(image)
            shown = tuple(float(x) for x in np.concatenate(env.state()))
            trial.solved.append(env.solved())
            started = time.perf_counter()
            with torch.no_grad():
                latent = model.encode_mean(obs[None])[0]
                if planner is None:
                    objective = make(latent)
                    actions = cem.plan(objective, plan_budget).actions
                    # the exact posteriors' objective (make_objective) has no terminal value
                    dropped = getattr(objective, "value_dropped", False)
                else:
                    z = latent.double().numpy()
                    plan = planner.from_prepared(method, dynamics, z, ahead_radius)
                    trial.plans_ahead += int(plan is not None)
                    if plan is None:
                        plan = planner.plan(method, dynamics, z, plan_budget)
                    actions, dropped = plan.actions, plan.value_dropped
                trial.plans_without_value += int(dropped)
            decide_ms = (time.perf_counter() - started) * 1e3
            trial.decide_ms.append(decide_ms)
            if on_plan is not None:
                on_plan(latent.double().numpy(), np.asarray(actions, dtype=float))
            action, _ = sanitize_action(np.asarray(actions[0], dtype=float), env.task)
            ahead_ms = 0.0
            if plan_ahead:
                started = time.perf_counter()
                with torch.no_grad():
                    planner.prepare(method, dynamics, latent.double().numpy(), action, plan_budget)
                ahead_ms = (time.perf_counter() - started) * 1e3
            trial.plan_ms.append(decide_ms + ahead_ms)
            if on_frame is not None:
                on_frame(latent.double().numpy(), action, shown, image)
            trial.rewards.append(env.step(action).reward)
    finally:
        env.close()
    if planner is not None:
        trial.ahead_deviations = list(planner.deviations)
    return trial


def trial_series(episodes: int, seed: int, run: Callable[[int], Trial]) -> list[Trial]:
    """``episodes`` trials ``run(seed + k)``, each reported as it ends (return, success, time)."""
    trials = []
    for k in range(episodes):
        started = time.monotonic()
        trial = run(seed + k)
        trials.append(trial)
        print(
            f"  episode {k} (seed {seed + k}): return {trial.total:9.1f}  "
            f"success {str(trial.success):5}  ({time.monotonic() - started:.0f} s, "
            f"plan {sum(trial.plan_ms) / max(1, len(trial.plan_ms)):.1f} ms/step"
            + (
                f", {trial.plans_without_value} without the value"
                if trial.plans_without_value
                else ""
            )
            + (f", {trial.plans_ahead} planned ahead" if trial.plans_ahead else "")
            + f", {held_text(trial.held_from)})",
            flush=True,
        )
    return trials


def held_text(step: int | None) -> str:
    return "ended out of the success band" if step is None else f"held from step {step}"


def report(record: dict, json_path) -> None:
    """Print an evaluation record's headline and write it to ``json_path`` (when given)."""
    print(
        f"mean return {record['mean_return']:.1f}, successes {record['successes']}/"
        f"{len(record['episodes'])}"
    )
    if json_path:
        Path(json_path).parent.mkdir(parents=True, exist_ok=True)
        Path(json_path).write_text(json.dumps(record, indent=2))


def summary(trials: list[Trial]) -> dict:
    return {
        "episodes": [
            {
                "return": t.total,
                "success": t.success,
                "held_from": t.held_from,
                "rewards": t.rewards,
                "seed": t.seed,
                "plan_ms_p50": float(np.median(t.plan_ms)) if t.plan_ms else 0.0,
                "plan_ms_p95": float(np.percentile(t.plan_ms, 95)) if t.plan_ms else 0.0,
                "decide_ms": percentiles(t.decide_ms or t.plan_ms),
                "plans_without_value": t.plans_without_value,
                "plans_ahead": t.plans_ahead,
                "ahead_deviation": percentiles(t.ahead_deviations),
            }
            for t in trials
        ],
        "mean_return": float(np.mean([t.total for t in trials])) if trials else float("nan"),
        "successes": int(sum(t.success for t in trials)),
    }


D2E_METHODS = ("cem", "ilqr", "cem_ilqr", "policy")


def run_d2e_trial(
    model,
    mean,
    method: str,
    cem_config: CEMConfig,
    variant: str,
    seed: int,
    steps: int = TRIAL_STEPS,
    task: str = "pendulum",
    policy: PolicyRuntime | None = None,
    plan_budget: float | None = None,
    on_step: Callable[[np.ndarray, np.ndarray, np.ndarray, float], None] | None = None,
    ilqr_iterations: int = PlannerConfig.ilqr_iterations,
    plan_ahead: bool = False,
    ahead_radius: float = PlannerConfig.ahead_radius,
    workers: RolloutWorkers | None = None,
) -> Trial:
    """One trial on a D2E world model (``gp_dynamics.d2e``): each frame's encoder mean joins the
    lag-stacked state (``LaggedState``), the actor (``method`` policy) or a planner on the
    RGP's closed-form means (``mean``, an ``RGPMean``; ``method`` cem, ilqr or cem_ilqr:
    ``planner.methods.RGPPlanner``, ``plan_budget`` seconds per plan; with a ``policy`` its
    critic is the plans' terminal value) picks the action. With ``plan_ahead`` the planners
    plan each next step ahead after its action (``RGPPlanner.prepare``), as the live planner
    does with it (a d2e model's default is off: ``control.ahead_default``); ``plan_ms`` counts
    both plans of a step,
    ``decide_ms`` the frame-to-action part. ``on_step(image, state, action, reward)`` sees every
    step (the D2E loop records episodes with it)."""
    from gp_dynamics.d2e_control import LaggedState

    if method not in D2E_METHODS:
        raise ValueError(f"a d2e model plans with {D2E_METHODS}, got {method!r}")
    if method == "policy" and policy is None:
        raise ValueError("method policy needs a policy (planner.actor.load_policy)")
    env, stacker = trial_env(task, variant, seed, model.action_dim, model.network.resolution)
    history = LaggedState(model.latent_dim, model.action_dim, model.config.rgp.lag)
    planner = None
    if method != "policy":
        planner = RGPPlanner(
            mean, cem_config, ilqr_iterations, model.action_dim, seed=seed, value=policy
        )
    ahead = planner is not None and plan_ahead
    trial = Trial(seed, task=task)
    try:
        for _ in range(steps):
            image = env.render()
            obs = stacker.push(image)
            trial.solved.append(env.solved())
            started = time.perf_counter()
            with torch.no_grad():
                latent, _ = model.encoder(obs[None])
            state = history.observe(latent[0].double().numpy())
            if planner is None:
                action = policy.act(state)
            else:
                with torch.no_grad():
                    actions = planner.from_prepared(method, state, ahead_radius)
                    trial.plans_ahead += int(actions is not None)
                    if actions is None:
                        actions = planner.plan(method, state, plan_budget)
                action = actions[0]
            decide_ms = (time.perf_counter() - started) * 1e3
            trial.decide_ms.append(decide_ms)
            action, _ = sanitize_action(np.asarray(action, dtype=float).reshape(-1), env.task)
            ahead_ms = 0.0
            if ahead:
                started = time.perf_counter()
                with torch.no_grad():
                    planner.prepare(method, state, action, plan_budget)
                ahead_ms = (time.perf_counter() - started) * 1e3
            trial.plan_ms.append(decide_ms + ahead_ms)
            history.acted(action)
            reward = env.step(action).reward
            trial.rewards.append(reward)
            if on_step is not None:
                on_step(image, state, action, reward)
    finally:
        env.close()
    return trial
