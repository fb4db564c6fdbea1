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
from gp_dynamics.objective import make_mean_objective
from gp_dynamics.posterior import FusedMean

from planner.cem import CEM, CEMConfig


@dataclass(frozen=True)
class Snapshot:
    evidence_id: str
    fused: FusedMean
    checkpoint_id: str = ""  # the model whose latent space the GPs live in


@dataclass
class Decision:
    action: np.ndarray
    method: str  # "cem" or "zero"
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
    ) -> None:
        self.cem = CEM(cem, action_dim, seed)
        self.plan_budget = plan_budget or None
        self.action_dim = action_dim
        self.dynamics_timeout = dynamics_timeout
        self.snapshot: Snapshot | None = None
        self._heartbeat: tuple[str, float] | None = None
        self._episode: int | None = None
        self.counters: Counter[str] = Counter()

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
        self, latent: np.ndarray, episode: int, step: int, now: float, model_id: str = ""
    ) -> Decision:
        """One decision; ``model_id`` is the encoder's checkpoint (checked when both are known)."""
        if not np.all(np.isfinite(latent)):
            self.counters["latents_nonfinite"] += 1
            return self.zero("non-finite latent")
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
        if step == 0 or episode != self._episode:
            self.cem.reset()
        self._episode = episode
        with torch.no_grad():
            objective = make_mean_objective(snapshot.fused, torch.from_numpy(latent))
            plan = self.cem.plan(objective, self.plan_budget)
        self.counters["plans_cut_by_budget"] = self.cem.budget_stops
        actions = plan.actions.double().numpy()
        self.counters["plans"] += 1
        return Decision(
            actions[0].copy(), "cem", snapshot.evidence_id, plan.predicted_return, actions
        )
