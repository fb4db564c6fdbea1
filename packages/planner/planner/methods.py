"""The planning methods on one GP snapshot: ``cem``, ``ilqr`` and ``cem_ilqr`` (no ROS).

* ``cem``: the cross-entropy method on the mean rollout objective (``planner.cem``).
* ``ilqr``: box-constrained iLQR on the GP means with closed-form Jacobians and the reward
  GP's gradient and Hessian (``planner.ilqr``, ``planner.gp_model.MeanModel``).
* ``cem_ilqr``: CEM proposes (``cem_share`` of the budget), iLQR refines its mean plan; the
  better of the two by the same objective is executed.
* ``policy``: no planning; the actor learned in imagination (``planner.actor``, set as
  ``policy``) maps the latent to the action, its critic gives the predicted return.

Every method returns the plan ``H x K`` and its predicted return (sum of mean rewards).

Planning ahead (``prepare`` / ``from_prepared``; the planner's ``plan_ahead``): right after an
action is sent, the next plan is made from the predicted next latent (the GP mean of this latent
and action) with the plan budget, while the next frame is on its way, and the first action's
feedback gain of that plan is computed (one iLQR backward pass along it). When the next latent
arrives the action is the prepared first action plus the gain times the latent's deviation
from the prediction (a real-time iteration, as in Diehl, Bock and Schloeder 2005): a fraction
of a millisecond instead of a plan between frame and command. A deviation larger than
``ahead_radius`` (or another snapshot or method) plans from the latent as before.
"""

from __future__ import annotations

import copy
import time
from collections import deque
from dataclasses import dataclass

import numpy as np
import torch
from gp_dynamics.objective import make_mean_objective
from gp_dynamics.posterior import FusedMean
from gp_dynamics.value import planning_snapshot, without_value

from planner.actor import PolicyRuntime
from planner.budget import BudgetTracker
from planner.cem import CEM, CEMConfig
from planner.gp_model import MeanModel, RGPMeanModel
from planner.ilqr import ILQR, ILQRConfig
from planner.policies import METHODS  # noqa: F401 (re-exported: one list of methods)
from planner.workers import RolloutWorkers

CEM_SHARE = 0.6  # cem_ilqr: CEM's share of the plan budget; iLQR refines in the rest
# the steps along a plan made ahead's feedback correction that its first action is chosen from
AHEAD_STEPS = (1.0, 0.5, 0.25, 0.0)


@dataclass
class Prepared:
    """A plan made ahead from the predicted next latent ``state`` ``D``, with its first
    action's feedback gain ``gain`` ``K x D``, for the snapshot ``fused`` and ``method``."""

    fused: FusedMean
    method: str
    state: np.ndarray
    plan: Plan
    gain: np.ndarray
    model: MeanModel  # the GP means the gain was computed on (checks the correction)


@dataclass
class Plan:
    actions: np.ndarray  # H x K
    predicted_return: float
    method: str
    value_dropped: bool = False  # the snapshot's terminal value was left out (value_support)


class MethodPlanner:
    """Stateful (warm starts) planner that runs the method asked for on each call."""

    def __init__(
        self,
        cem: CEMConfig,
        ilqr: ILQRConfig,
        action_dim: int,
        seed: int = 0,
        cem_share: float = CEM_SHARE,
        terminal_weight: float = 0.0,
        coast_steps: int = 0,
        budget_quantile: float = 0.0,
        value_along: float = 0.0,
        value_support: float = 0.0,
    ) -> None:
        if not 0 < cem_share < 1:
            raise ValueError(f"cem_share must be in (0, 1), got {cem_share}")
        if terminal_weight < 0:
            raise ValueError(f"terminal_weight must be >= 0, got {terminal_weight}")
        if coast_steps < 0:
            raise ValueError(f"coast_steps must be >= 0, got {coast_steps}")
        if value_along < 0:
            raise ValueError(f"value_along must be >= 0, got {value_along}")
        if value_support < 0:
            raise ValueError(f"value_support must be >= 0, got {value_support}")
        self.terminal_weight, self.coast_steps = terminal_weight, coast_steps
        self.value_along = value_along  # CEM's objective and cem_ilqr's choice (not iLQR's cost)
        # below this support at the start, a plan runs without the terminal value (every method
        # but policy; gp_dynamics.value.planning_snapshot)
        self.value_support = value_support
        self.cem = CEM(cem, action_dim, seed)
        self.ilqr = ILQR(ilqr, action_dim)
        self.cem_share = cem_share
        # budget_quantile > 0: whole plans within their budget (planner.budget), else the
        # optimisers' iterations alone
        self.budget = BudgetTracker(quantile=budget_quantile) if budget_quantile else None
        # of the snapshots planned on last: one with its terminal value, one without
        self._mean_models: dict[int, MeanModel] = {}
        self.policy: PolicyRuntime | None = None  # method policy's actor
        # worker processes scoring part of CEM's candidates (planner.workers; None: all here)
        self.workers: RolloutWorkers | None = None
        self.prepared: Prepared | None = None
        # |latent - prediction| of the newest prepared plans offered (latent units)
        self.deviations: deque[float] = deque(maxlen=10_000)

    def reset(self) -> None:
        self.cem.reset()
        self.ilqr.reset()
        self.prepared = None

    def prepare(
        self,
        method: str,
        fused: FusedMean,
        latent: np.ndarray,
        action: np.ndarray,
        budget: float | None = None,
    ) -> Prepared | None:
        """Plan ahead for the next step: from the predicted next latent (the GP mean from
        ``latent`` and the ``action`` sent), then the first action's feedback gain. Kept for
        ``from_prepared``; None (nothing kept) for method policy or without a gain."""
        self.prepared = None
        if method == "policy":
            return None
        x = np.asarray(latent, dtype=np.float64)
        predicted = self._model(fused).step(x, np.asarray(action, dtype=np.float64))[0]
        plan = self.plan(method, fused, predicted, budget)
        model = self._model(without_value(fused) if plan.value_dropped else fused)
        gain = self.ilqr.feedback(model, predicted, plan.actions)
        if gain is None:  # the plan's Q_uu is not positive definite: no linear policy
            return None
        self.prepared = Prepared(fused, method, predicted, plan, gain, model)
        return self.prepared

    def from_prepared(
        self, method: str, fused: FusedMean, latent: np.ndarray, radius: float
    ) -> Plan | None:
        """The prepared plan's first action corrected by its gain for ``latent``, or None when
        none was prepared for this snapshot and method, or the latent lies more than
        ``radius`` (Euclidean, in latent units) from the prediction. Used at most once."""
        ready, self.prepared = self.prepared, None
        if ready is None or ready.fused is not fused or ready.method != method:
            return None
        actions = corrected_plan(
            self.ilqr,
            ready.model,
            ready.state,
            ready.plan.actions,
            ready.gain,
            latent,
            radius,
            self.deviations,
        )
        if actions is None:
            return None
        return Plan(actions, ready.plan.predicted_return, method, ready.plan.value_dropped)

    def _model(self, fused: FusedMean) -> MeanModel:
        model = self._mean_models.get(id(fused))
        if model is None or model.fused is not fused:
            if len(self._mean_models) >= 2:
                self._mean_models.clear()
            model = MeanModel(
                fused, terminal_weight=self.terminal_weight, coast_steps=self.coast_steps
            )
            self._mean_models[id(fused)] = model
        return model

    def plan(
        self, method: str, fused: FusedMean, latent: np.ndarray, budget: float | None = None
    ) -> Plan:
        """Plan from ``latent``; ``budget`` (seconds) bounds the optimisers' iterations, and
        with a ``budget_quantile`` whole plans (``BudgetTracker``: that share of them)."""
        if method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {method!r}")
        started = time.perf_counter()
        if self.budget is None:
            return self._plan(method, fused, latent, budget, started)
        given = self.budget.budget(budget)
        plan = self._plan(method, fused, latent, given, started)
        self.budget.record(given, time.perf_counter() - started)
        return plan

    def _plan(
        self,
        method: str,
        fused: FusedMean,
        latent: np.ndarray,
        budget: float | None,
        started: float,
    ) -> Plan:
        if method == "policy":
            if self.policy is None:
                raise ValueError("method policy needs a policy (planner.actor.load_policy)")
            z = np.asarray(latent, dtype=np.float64)
            return Plan(self.policy.act(z)[None], self.policy.value(z), method)
        start = torch.as_tensor(latent, dtype=torch.float64)
        planned = planning_snapshot(fused, start, self.value_support)
        dropped, fused = planned is not fused, planned
        if method == "ilqr":
            result = self.ilqr.plan(self._model(fused), start.numpy(), budget)
            self.cem.remember(torch.from_numpy(result.actions))  # keep CEM warm too
            return Plan(result.actions, -result.cost, method, dropped)
        if self.workers is not None and self.workers.alive:
            objective = self.workers.objective(
                fused, start, self.terminal_weight, self.coast_steps, self.value_along
            )
        else:
            objective = make_mean_objective(
                fused, start, self.terminal_weight, self.coast_steps, self.value_along
            )
        cem_budget = (
            None if budget is None else budget * (self.cem_share if method != "cem" else 1)
        )
        proposal = self.cem.plan(objective, cem_budget)
        if method == "cem":
            return Plan(
                proposal.actions.double().numpy(), proposal.predicted_return, method, dropped
            )
        actions, predicted = refine(
            self.cem,
            self.ilqr,
            self._model(fused),
            start.numpy(),
            objective,
            proposal,
            budget,
            started,
        )
        return Plan(actions, predicted, method, dropped)


def corrected_plan(
    ilqr: ILQR, model, predicted, actions, gain, state, radius: float, deviations: deque
) -> np.ndarray | None:
    """A plan made ahead from the ``predicted`` state, for the observed ``state``: ``actions``
    with the first one moved along its feedback correction ``gain @ (state - predicted)``, or
    None when ``state`` lies more than ``radius`` (Euclidean) from the prediction. The distance
    joins ``deviations`` either way.

    Near the top the gains reach tens to hundreds (a latent 0.03 off then asks for more than the
    whole torque range), so the step of AHEAD_STEPS is chosen by the cost of the plan from
    ``state`` under ``model`` (one batched pass, like iLQR's line search)."""
    state = np.asarray(state, dtype=np.float64)
    deviation = state - predicted
    distance = float(np.linalg.norm(deviation))
    deviations.append(distance)
    if not np.isfinite(distance) or distance > radius:
        return None
    actions = actions.copy()
    actions[0] = ilqr.best_first_step(model, state, actions, gain @ deviation, AHEAD_STEPS)
    return actions


def ilqr_beside(cem: CEMConfig, iterations: int = ILQRConfig.iterations) -> ILQRConfig:
    """iLQR's settings for planning beside ``cem``: its horizon and action box, ``iterations``
    per plan."""
    return ILQRConfig(
        horizon=cem.horizon,
        iterations=iterations,
        action_low=cem.action_low,
        action_high=cem.action_high,
    )


def refine(cem: CEM, ilqr: ILQR, model, x0: np.ndarray, objective, proposal, budget, started):
    """``cem_ilqr``'s second half: iLQR on ``model`` refines CEM's ``proposal`` from ``x0`` in
    what is left of ``budget`` (s, since ``started``); the better plan by ``objective`` (the
    one CEM optimised) is returned as ``(actions H x K, predicted return)``, and both
    optimisers warm-start from it."""
    remaining = None if budget is None else max(1e-3, budget - (time.perf_counter() - started))
    refined = ilqr.plan(model, x0, remaining, proposal.actions.double().numpy())
    candidates = torch.stack([proposal.actions.float(), torch.from_numpy(refined.actions).float()])
    returns = objective(candidates)
    best = int(torch.argmax(returns))
    actions = candidates[best].double().numpy()
    cem.remember(candidates[best])
    ilqr.remember(actions)
    return actions, float(returns[best])


class RGPPlanner:
    """``cem``, ``ilqr`` and ``cem_ilqr`` on a D2E world model's recurrent-GP means
    (``gp_dynamics.rgp.RGPMean``), from its lag-stacked state (``d2e_control.LaggedState``):
    CEM on the means' rollout objective (``d2e_control.rollout_objective``), iLQR on
    ``planner.gp_model.RGPMeanModel``; stateful (warm starts) like ``MethodPlanner``.

    ``value``: a policy (``PolicyRuntime``) of this model whose critic values the plans' final
    states (weight gamma^H, its discount over the horizon), for CEM and iLQR alike: without one
    a plan looks only H steps ahead."""

    METHODS = ("cem", "ilqr", "cem_ilqr")

    def __init__(
        self,
        mean,
        cem: CEMConfig,
        ilqr_iterations: int,
        action_dim: int,
        seed: int = 0,
        cem_share: float = CEM_SHARE,
        value: PolicyRuntime | None = None,
    ) -> None:
        weight = 1.0 if value is None else value.gamma**cem.horizon
        self.model = RGPMeanModel(mean, value=value, value_weight=weight)
        # CEM scores its candidates on a float32 copy of the means: 100 candidates x 10 steps
        # cost 8.8 ms there and 13.9 ms in float64 (one thread), returns equal to ~1e-6
        self.cem_mean = copy.deepcopy(mean).float()
        self.cem = CEM(cem, action_dim, seed)
        self.ilqr = ILQR(ilqr_beside(cem, ilqr_iterations), action_dim)
        self.cem_share = cem_share
        self.predicted_return = float("nan")  # of the last plan
        # plan_ahead: (method, predicted state, plan, first action's gain, predicted return)
        self.prepared: tuple | None = None
        self.deviations: deque[float] = deque(maxlen=10_000)  # |state - prediction| offered

    def reset(self) -> None:
        """Forget the warm starts and any plan made ahead (an episode's start)."""
        self.cem.reset()
        self.ilqr.reset()
        self.prepared = None

    def prepare(
        self, method: str, state: np.ndarray, action: np.ndarray, budget: float | None = None
    ) -> bool:
        """Plan ahead, as ``MethodPlanner.prepare``: from the predicted next lag-stacked state
        (the RGP means' step from ``state`` with the ``action`` sent), then the first action's
        feedback gain on the means (the critic's terminal cost included). True if kept."""
        self.prepared = None
        predicted = self.model.step(
            np.asarray(state, dtype=np.float64), np.asarray(action, dtype=np.float64)
        )[0]
        actions = self.plan(method, predicted, budget)
        gain = self.ilqr.feedback(self.model, predicted, actions)
        if gain is None:  # the plan's Q_uu is not positive definite: no linear policy
            return False
        self.prepared = (method, predicted, actions, gain, self.predicted_return)
        return True

    def from_prepared(self, method: str, state: np.ndarray, radius: float) -> np.ndarray | None:
        """The plan made ahead for this step, its first action corrected by its gain for the
        observed ``state`` (the step along the correction chosen as ``MethodPlanner``'s), or
        None: none prepared for ``method``, or the state more than ``radius`` from the
        prediction (only the newest latent can differ: the older ones and the actions are the
        observed ones). Used at most once."""
        ready, self.prepared = self.prepared, None
        if ready is None or ready[0] != method:
            return None
        _, predicted, actions, gain, predicted_return = ready
        actions = corrected_plan(
            self.ilqr, self.model, predicted, actions, gain, state, radius, self.deviations
        )
        if actions is not None:
            self.predicted_return = predicted_return
        return actions

    def plan(self, method: str, state: np.ndarray, budget: float | None = None) -> np.ndarray:
        """The plan ``H x K`` from ``state``; ``budget`` (s) bounds the optimisers. Its
        predicted return (the terminal value included) is kept as ``predicted_return``."""
        from gp_dynamics.d2e_control import rollout_objective

        if method not in self.METHODS:
            raise ValueError(f"method must be one of {self.METHODS}, got {method!r}")
        started = time.perf_counter()
        x0 = np.asarray(state, dtype=np.float64)
        if method == "ilqr":
            result = self.ilqr.plan(self.model, x0, budget)
            self.cem.remember(torch.from_numpy(result.actions))
            self.predicted_return = -result.cost
            return result.actions
        terminal = None
        if self.model.value is not None:

            def terminal(states: torch.Tensor) -> torch.Tensor:
                return torch.from_numpy(-self.model.terminal_batch(states.double().numpy()))

        objective = rollout_objective(self.cem_mean, x0, terminal)
        share = self.cem_share if method == "cem_ilqr" else 1.0
        proposal = self.cem.plan(objective, None if budget is None else budget * share)
        if method == "cem":
            self.predicted_return = float(proposal.predicted_return)
            return proposal.actions.double().numpy()
        actions, self.predicted_return = refine(
            self.cem, self.ilqr, self.model, x0, objective, proposal, budget, started
        )
        return actions
