"""Model-predictive control on GP snapshots, without ROS: one decision per latent.

The controller holds the newest dynamics snapshot (one evidence version, immutable) and the time
of the last heartbeat of the server that owns it. Each plan takes one reference to the snapshot
at its start, so a swap arriving mid-plan only affects the next plan. Without a live server, or
for a latent that cannot be used, it decides zero effort and says why.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

import numpy as np
import torch
from gp_dynamics.posterior import FusedMean

from planner.actor import PolicyRuntime
from planner.cem import CEMConfig
from planner.ilqr import ILQRConfig
from planner.methods import METHODS, MethodPlanner, ilqr_beside
from planner.workers import RolloutWorkers


@dataclass(frozen=True)
class Snapshot:
    evidence_id: str
    fused: FusedMean
    checkpoint_id: str = ""  # the model whose latent space the GPs live in


@dataclass(frozen=True)
class RecurrentWorld:
    """A D2E world model's recurrent-GP means (``gp_dynamics.rgp.RGPMean``) to plan on from the
    lag-stacked state, and the model whose latent space they live in."""

    mean: object
    checkpoint_id: str = ""


@dataclass
class Decision:
    action: np.ndarray
    method: str  # "cem", "ilqr", "cem_ilqr", "policy" or "zero"
    evidence_id: str = ""
    predicted_return: float = float("nan")
    planned: np.ndarray | None = None  # H x K
    reason: str = ""  # why zero


class Controller:
    def __init__(
        self,
        cem: CEMConfig,
        action_dim: int,
        dynamics_timeout: float,
        seed: int = 0,
        plan_budget: float = 0.0,
        method: str = "cem",
        ilqr: ILQRConfig | None = None,
        terminal_weight: float = 0.0,
        coast_steps: int = 0,
        budget_quantile: float = 0.0,
        policy: PolicyRuntime | None = None,
        value_along: float = 0.0,
        value_support: float = 0.0,
        plan_ahead: bool = False,
        ahead_radius: float = 1.0,
        world: RecurrentWorld | None = None,
        rollout_workers: int = 0,
    ) -> None:
        ilqr = ilqr or ilqr_beside(cem)
        self.planner = MethodPlanner(
            cem,
            ilqr,
            action_dim,
            seed,
            terminal_weight=terminal_weight,
            coast_steps=coast_steps,
            budget_quantile=budget_quantile,
            value_along=value_along,
            value_support=value_support,
        )
        self.cem = self.planner.cem
        self.planner.policy = policy
        if rollout_workers:
            self.planner.workers = RolloutWorkers(rollout_workers)
        # a policy of a recurrent model (D2E) acts on the lag-stacked state the controller keeps
        self.history = lagged_history(policy) if policy is not None else None
        # a recurrent world model: cem, ilqr and cem_ilqr on its means, from that state too
        self.world, self.recurrent = world, None
        if world is not None:
            self.recurrent, self.history = recurrent_planner(
                world, cem, ilqr.iterations, action_dim, seed, policy, self.history
            )
            self.recurrent.deviations = self.planner.deviations  # one diagnostics series
        self._lag_decided: tuple | None = None  # (method, state, action, episode, step)
        self.method = ""
        self.set_method(method)
        self.plan_budget = plan_budget or None
        self.action_dim = action_dim
        self.dynamics_timeout = dynamics_timeout
        self.snapshot: Snapshot | None = None
        self._heartbeat: tuple[str, float] | None = None
        self._episode: int | None = None
        self.counters: Counter[str] = Counter()
        # plan_ahead: after each decision, ``prepare`` plans the next step from the predicted
        # next latent; the next latent's decision then corrects that plan's first action
        self.plan_ahead, self.ahead_radius = plan_ahead, ahead_radius
        self._decided: tuple | None = None  # (snapshot, method, latent, action, episode, step)
        self._ahead_for: tuple[int, int] | None = None  # (episode, step) of the prepared plan

    def close(self) -> None:
        """Stop the rollout workers, if any."""
        if self.planner.workers is not None:
            self.planner.workers.close()

    def set_method(self, method: str) -> None:
        """Switch the planning method; takes effect on the next plan (ValueError if unknown, or
        policy without a policy set)."""
        if method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {method!r}")
        if method == "policy" and self.planner.policy is None:
            raise ValueError("method policy needs a policy: set the planner's policy_file")
        if self.history is not None and method != "policy" and self.recurrent is None:
            raise ValueError(
                "this planner runs a lag-stacked (D2E) policy: no GP snapshot serves its model, "
                f"so only method policy plans ({method} needs the planner's world_model)"
            )
        self.method = method

    def on_snapshot(self, snapshot: Snapshot, now: float) -> None:
        if self.snapshot is None or snapshot.evidence_id != self.snapshot.evidence_id:
            self.counters["snapshots"] += 1
        self.snapshot = snapshot  # one assignment: a running plan keeps its own reference

    def on_heartbeat(self, evidence_id: str, now: float) -> None:
        self._heartbeat = (evidence_id, now)

    def dynamics_problem(self, now: float) -> str:
        if self.snapshot is None:
            return "no dynamics snapshot received yet"
        if self._heartbeat is None:
            return "no heartbeat from gp_dynamics yet"
        if now - self._heartbeat[1] > self.dynamics_timeout:
            return f"gp_dynamics silent for {now - self._heartbeat[1]:.1f} s"
        return ""

    def zero(self, reason: str) -> Decision:
        self.counters["zero_" + reason.split(" ")[0]] += 1
        return Decision(np.zeros(self.action_dim), "zero", reason=reason)

    def act(
        self,
        latent: np.ndarray,
        episode: int,
        step: int,
        now: float,
        model_id: str = "",
        budget: float | None = None,
    ) -> Decision:
        """One decision; ``model_id`` is the encoder's checkpoint (checked when both are known);
        ``budget`` (seconds) replaces ``plan_budget`` for this plan (a deadline's remainder)."""
        self._decided = self._lag_decided = None  # only a planned decision is prepared for
        if not np.all(np.isfinite(latent)):
            self.counters["latents_nonfinite"] += 1
            if self.history is not None:
                self.history.reset()  # a step is missing: the history starts again
                self._ahead_for = None
            return self.zero("non-finite latent")
        if self.history is not None:
            return self._act_lagged(latent, episode, step, model_id, budget)
        problem = self.dynamics_problem(now)
        if problem:
            return self.zero(problem)
        snapshot = self.snapshot  # the single evidence version of this plan
        if model_id and snapshot.checkpoint_id and model_id != snapshot.checkpoint_id:
            self.counters["latents_other_model"] += 1
            return self.zero(
                f"latent from model {model_id}, dynamics of model {snapshot.checkpoint_id}"
            )
        if latent.shape[0] != snapshot.fused.latent_dim:
            self.counters["latents_wrong_size"] += 1
            return self.zero(
                f"latent of size {latent.shape[0]}, dynamics expect {snapshot.fused.latent_dim}"
            )
        method = self.method  # one method per plan, even if a switch arrives meanwhile
        policy = self.planner.policy
        known = snapshot.checkpoint_id and policy is not None and policy.checkpoint_id
        if method == "policy" and known and snapshot.checkpoint_id != policy.checkpoint_id:
            self.counters["latents_other_policy"] += 1
            return self.zero(
                f"policy of model {policy.checkpoint_id}, dynamics of model "
                f"{snapshot.checkpoint_id}"
            )
        if step == 0 or episode != self._episode:
            self.planner.reset()
        self._episode = episode
        plan = None
        if self._ahead_for == (episode, step):  # prepared for this very step
            plan = self.planner.from_prepared(method, snapshot.fused, latent, self.ahead_radius)
            self.counters["plans_ahead" if plan is not None else "plans_ahead_refused"] += 1
        self._ahead_for, self.planner.prepared = None, None  # a stale one is never used
        ahead = plan is not None
        if plan is None:
            with torch.no_grad():
                plan = self.planner.plan(
                    method, snapshot.fused, latent, self.plan_budget if budget is None else budget
                )
        self._decided = (snapshot, method, latent, plan.actions[0], episode, step)
        self.counters["plans_cut_by_budget"] = (
            self.planner.cem.budget_stops + self.planner.ilqr.budget_stops
        )
        if self.planner.budget is not None:  # kept back for work outside the optimisers
            self.counters["plan_budget_margin_us"] = round(self.planner.budget.margin * 1e6)
        self.counters["plans"] += 1
        self.counters[f"plans_{method}"] += 1
        if plan.value_dropped:  # no evidence near the start: planned on rewards alone
            self.counters["plans_without_value"] += 1
        cut = budget is not None and (self.plan_budget is None or budget < self.plan_budget)
        if cut and not ahead:
            self.counters["plans_cut_by_deadline"] += 1  # given less than the plan budget
        return Decision(
            plan.actions[0].copy(),
            method,
            snapshot.evidence_id,
            plan.predicted_return,
            plan.actions,
        )

    def prepare(self) -> bool:
        """With ``plan_ahead``: plan the step after the last decision from its predicted latent
        (``plan_budget``), for the next ``act``. Call it after the decision's command is out;
        True if a plan was prepared."""
        decided, self._decided = self._decided, None
        lagged, self._lag_decided = self._lag_decided, None
        if self.plan_ahead and lagged is not None:  # on a recurrent world model
            method, state, action, episode, step = lagged
            with torch.no_grad():
                if not self.recurrent.prepare(method, state, action, self.plan_budget):
                    return False
            self._ahead_for = (episode, step + 1)
            return True
        if not self.plan_ahead or decided is None:
            return False
        snapshot, method, latent, action, episode, step = decided
        if method == "policy" or snapshot is not self.snapshot:
            return False  # nothing to plan, or a swap arrived since: plan on the new one
        with torch.no_grad():
            prepared = self.planner.prepare(
                method, snapshot.fused, latent, action, self.plan_budget
            )
        if prepared is None:
            return False
        self._ahead_for = (episode, step + 1)
        return True

    def _act_lagged(
        self, latent: np.ndarray, episode: int, step: int, model_id: str, budget: float | None
    ) -> Decision:
        """A decision on the lag-stacked state: the latent joins the history (reset at an
        episode's start), the actor acts on the state (method policy) or a planner plans on the
        world model's means (``recurrent``), and the applied action joins the history."""
        policy, history, world = self.planner.policy, self.history, self.world
        owner = ("world model", world.checkpoint_id) if world else ("policy", "")
        if policy is not None and not owner[1]:
            owner = ("policy", policy.checkpoint_id)
        if model_id and owner[1] and model_id != owner[1]:
            counter = "latents_other_policy" if owner[0] == "policy" else "latents_other_model"
            self.counters[counter] += 1
            history.reset()
            self._ahead_for = None
            return self.zero(f"latent from model {model_id}, {owner[0]} of model {owner[1]}")
        if latent.shape[0] != history.latent_dim:
            self.counters["latents_wrong_size"] += 1
            history.reset()
            self._ahead_for = None
            return self.zero(
                f"latent of size {latent.shape[0]}, {owner[0]} expects {history.latent_dim}"
            )
        method = self.method  # one method per plan, even if a switch arrives meanwhile
        if step == 0 or episode != self._episode:
            history.reset()
            if self.recurrent is not None:
                self.recurrent.reset()
        self._episode = episode
        state = history.observe(latent)
        c = self.cem.config
        if method == "policy":
            action = np.clip(policy.act(state), c.action_low, c.action_high)
            planned, predicted = action[None], policy.value(state)
        else:
            planned = None
            try:
                if self._ahead_for == (episode, step):  # prepared for this very step
                    planned = self.recurrent.from_prepared(method, state, self.ahead_radius)
                    self.counters[
                        "plans_ahead" if planned is not None else "plans_ahead_refused"
                    ] += 1
                self._ahead_for, self.recurrent.prepared = None, None  # never a stale one
                if planned is None:
                    with torch.no_grad():
                        planned = self.recurrent.plan(
                            method, state, self.plan_budget if budget is None else budget
                        )
            except Exception:
                history.reset()  # the step is lost: the next latent starts the history again
                raise
            action = np.clip(planned[0], c.action_low, c.action_high)
            predicted = self.recurrent.predicted_return
            self.counters["plans_cut_by_budget"] = (
                self.recurrent.cem.budget_stops + self.recurrent.ilqr.budget_stops
            )
            self._lag_decided = (method, state, action, episode, step)
        history.acted(action)
        self.counters["plans"] += 1
        self.counters[f"plans_{method}"] += 1
        return Decision(action.copy(), method, "", predicted, planned)


def recurrent_planner(world, cem, ilqr_iterations, action_dim, seed, policy, history):
    """The ``RGPPlanner`` on ``world``'s means (``policy``'s critic as its terminal value) and
    the lag-stacked history it plans from (``history``: the policy's, which must agree)."""
    from gp_dynamics.d2e_control import LaggedState

    from planner.methods import RGPPlanner

    mean = world.mean
    if mean.action_dim != action_dim:
        raise ValueError(f"world model commands {mean.action_dim} actions, planner {action_dim}")
    if policy is not None and policy.checkpoint_id and world.checkpoint_id:
        if policy.checkpoint_id != world.checkpoint_id:
            raise ValueError(
                f"policy of model {policy.checkpoint_id}, world model {world.checkpoint_id}"
            )
    ours = LaggedState(mean.latent_dim, action_dim, mean.lag)
    if policy is not None and (history is None or history.state_dim != ours.state_dim):
        raise ValueError(
            f"policy {policy.policy_id} acts on states of {policy.latent_dim}, the world "
            f"model's lag-stacked state has {ours.state_dim}"
        )
    # the policy's critic values the plans' final states
    return RGPPlanner(mean, cem, ilqr_iterations, action_dim, seed=seed, value=policy), ours


def lagged_history(policy: PolicyRuntime):
    """The ``LaggedState`` a policy's record asks for (a D2E policy: ``lag`` and a state of
    ``lag`` latents and ``lag - 1`` actions), or None for a policy on the latent itself."""
    lag = int(policy.record.get("lag", 0) or 0)
    if lag < 1:
        return None
    from gp_dynamics.d2e_control import LaggedState

    k = policy.action_dim
    latent_dim, rest = divmod(policy.latent_dim - (lag - 1) * k, lag)
    if rest or latent_dim < 1:
        raise ValueError(
            f"policy {policy.policy_id}: a state of {policy.latent_dim} does not split into "
            f"{lag} latents and {lag - 1} actions of {k}"
        )
    return LaggedState(latent_dim, k, lag)
