"""The planning objective: predicted return of action sequences under the GP models.

Mean propagation through the transition GPs; each step is scored by the reward GP, optionally
averaged over samples of the predicted state drawn from the transition GPs' predictive variance
(paper: 5 samples).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from gp_dynamics.model import Dynamics
from gp_dynamics.posterior import FusedMean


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
    fused: FusedMean, start: torch.Tensor
) -> Callable[[torch.Tensor], torch.Tensor]:
    """Objective over actions ``N x H x K`` from one fused snapshot: mean propagation, reward at
    the mean state. All of a plan's evaluations use this one ``fused`` (one evidence version)."""
    start = start.reshape(1, -1).to(fused.dtype)

    def objective(actions: torch.Tensor) -> torch.Tensor:
        return fused.rollout_returns(start[0], actions)

    return objective


@dataclass
class Quadratisation:
    """Along H steps (numpy float64): dynamics Jacobians ``fx`` H x D x D, ``fu`` H x D x K;
    cost gradients ``lx`` H x D, ``lu`` H x K; cost Hessians ``lxx``, ``luu`` H x K x K,
    ``lux`` H x K x D (what ``planner.ilqr`` reads)."""

    fx: np.ndarray
    fu: np.ndarray
    lx: np.ndarray
    lu: np.ndarray
    lxx: np.ndarray
    luu: np.ndarray
    lux: np.ndarray


class MeanModel:
    """The GP means of one snapshot as an iLQR model (``planner.ilqr``): cost = -reward.

    ``step`` evaluates the fused means of one query in numpy (a few microseconds, where a torch
    call costs tens); ``linearize`` gives the closed-form transition Jacobians and the reward's
    gradient and Hessian (``FusedMean.expansion``); the cost Hessian of each step (state and
    action jointly) is made positive definite by clipping its eigenvalues at ``min_curvature``.
    """

    def __init__(self, fused: FusedMean, min_curvature: float = 1e-4) -> None:
        self.fused, self.min_curvature = fused, min_curvature
        self.latent_dim = fused.latent_dim
        self._proj, self._weights = fused.projection()
        self._constant = fused.reward_constant

    def step(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, float]:
        q = np.concatenate([x, u])
        out = self._weights @ np.exp(self._proj @ np.concatenate([q, q * q, [1.0]]))
        d = self.latent_dim
        return x + out[:d], -(float(out[d]) + self._constant)

    def linearize(self, states: np.ndarray, actions: np.ndarray) -> Quadratisation:
        d = self.latent_dim
        query = torch.from_numpy(np.concatenate([states[:-1], actions], axis=1))
        _, _, jac, grad, hessian = (t.numpy() for t in self.fused.expansion(query))
        values, vectors = np.linalg.eigh(-hessian)  # the cost's Hessian
        cost_h = (vectors * np.maximum(values, self.min_curvature)[:, None, :]) @ np.swapaxes(
            vectors, 1, 2
        )
        return Quadratisation(
            fx=jac[:, :, :d],
            fu=jac[:, :, d:],
            lx=-grad[:, :d],
            lu=-grad[:, d:],
            lxx=cost_h[:, :d, :d],
            luu=cost_h[:, d:, d:],
            lux=cost_h[:, d:, :d],
        )
