"""The planning objective: predicted return of action sequences under the GP models.

Mean propagation through the transition GPs; each step is scored by the reward GP, optionally
averaged over samples of the predicted state drawn from the transition GPs' predictive variance
(paper: 5 samples).
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from gp_dynamics.model import Dynamics
from gp_dynamics.posterior import FusedMean
from gp_dynamics.value import planning_snapshot


def make_objective(
    dynamics: Dynamics,
    start: torch.Tensor,
    reward_samples: int = 0,
    generator: torch.Generator | None = None,
) -> Callable[[torch.Tensor], torch.Tensor]:
    """Objective over actions ``N x H x K`` -> returns ``N`` from normalised latent ``start`` ``D``."""
    start = start.reshape(1, -1)

    def objective(actions: torch.Tensor) -> torch.Tensor:
        n, horizon, _ = actions.shape
        dtype = dynamics.transition.dtype
        actions = actions.to(dtype)
        state = start.to(dtype).expand(n, -1)
        variance = None
        total = torch.zeros(n, dtype=dtype)
        for t in range(horizon):
            a = actions[:, t]
            if reward_samples and variance is not None:
                noise = torch.randn(reward_samples, *state.shape, generator=generator, dtype=dtype)
                samples = (state + variance.sqrt() * noise).reshape(-1, state.shape[1])
                r = dynamics.reward_of(samples, a.repeat(reward_samples, 1))
                total = total + r.reshape(reward_samples, n).mean(0)
            else:
                total = total + dynamics.reward_of(state, a)
            if t + 1 < horizon or reward_samples:
                if reward_samples:
                    state, variance = dynamics.step_with_variance(state, a)
                else:
                    state = dynamics.step(state, a)
        return total

    return objective


def make_mean_objective(
    fused: FusedMean,
    start: torch.Tensor,
    terminal_weight: float = 0.0,
    coast_steps: int = 0,
    value_along: float = 0.0,
    value_support: float = 0.0,
) -> Callable[[torch.Tensor], torch.Tensor]:
    """Objective over actions ``N x H x K`` from one fused snapshot: mean propagation, reward at
    the mean state, plus the terminal value of ``rollout_returns`` (``coast_steps`` steps at
    zero action, then ``terminal_weight`` x the final state's reward), without the snapshot's
    value where its support at ``start`` is below ``value_support`` (``planning_snapshot``;
    the objective's ``value_dropped`` says whether it was).
    All of a plan's evaluations use this one ``fused`` (one evidence version)."""
    start = start.reshape(1, -1).to(fused.dtype)
    planned = planning_snapshot(fused, start[0], value_support)

    def objective(actions: torch.Tensor) -> torch.Tensor:
        return planned.rollout_returns(
            start[0], actions, terminal_weight, coast_steps, value_along
        )

    objective.value_dropped = planned is not fused
    return objective
