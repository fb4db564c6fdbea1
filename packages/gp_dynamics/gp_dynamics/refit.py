"""Re-fitting the GPs' hyperparameters on an evidence version (issue 14's candidate remedy).

Training fits the transition and reward GPs' lengthscales, outputscales and noises on the
training bags' dynamics. Swapped evidence of a changed system (a lighter pole) may want other
ones. ``refit`` takes a few Adam steps on the exact marginal likelihood of the evidence itself,
starting from the trained values, and returns a copy of the model with the new hyperparameters;
the encoder, the latent normalisation and the reward GP's constant mean are not touched, so the
evidence's encoding stays valid.
"""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass

import gpytorch
import torch

from gp_dynamics.evidence import Evidence
from gp_dynamics.gps import marginal_log_likelihood
from gp_dynamics.model import DLGPDModel


@dataclass(frozen=True)
class RefitInfo:
    """What a refit did: steps, seconds, and the negative marginal log likelihoods per point
    (summed over the transition GPs; the reward GP's) before the first and after the last."""

    steps: int
    seconds: float
    transition_nll: tuple[float, float]
    reward_nll: tuple[float, float]


def refit(
    model: DLGPDModel, evidence: Evidence, steps: int, lr: float = 0.02
) -> tuple[DLGPDModel, RefitInfo]:
    """A copy of ``model`` whose GP hyperparameters took ``steps`` Adam steps (learning rate
    ``lr``) on the exact marginal likelihood of ``evidence`` (every transition; O(N^3) per
    step). ``model`` itself is unchanged."""
    if steps < 1:
        raise ValueError(f"refit steps must be >= 1, got {steps}")
    if not lr > 0:
        raise ValueError(f"refit learning rate must be > 0, got {lr}")
    started = time.monotonic()
    fitted = copy.deepcopy(model)
    transition, reward = fitted.transition, fitted.reward
    x = torch.cat([evidence.states, evidence.actions], 1).float()
    y = evidence.next_states.float().T  # D x N
    xr = torch.cat([evidence.reward_states, evidence.reward_actions], 1).float()
    r = evidence.rewards.float()
    xb = transition.batched_inputs(x)
    params = [
        p
        for name, p in [*transition.named_parameters(), *reward.named_parameters()]
        if "mean_module" not in name  # the reward's constant is the recorded minimum
    ]
    optimiser = torch.optim.Adam(params, lr=lr)
    transition.train()
    reward.train()
    first = last = (float("nan"), float("nan"))
    try:
        with gpytorch.settings.max_cholesky_size(100_000):
            for step in range(steps):
                optimiser.zero_grad()
                t = -marginal_log_likelihood(transition, xb, y)
                w = -marginal_log_likelihood(reward, xr, r)
                if step == 0:
                    first = (t.item(), w.item())
                (t + w).backward()
                optimiser.step()
            with torch.no_grad():
                last = (
                    -marginal_log_likelihood(transition, xb, y).item(),
                    -marginal_log_likelihood(reward, xr, r).item(),
                )
    finally:
        transition.eval()
        reward.eval()
    info = RefitInfo(
        steps=steps,
        seconds=time.monotonic() - started,
        transition_nll=(first[0], last[0]),
        reward_nll=(first[1], last[1]),
    )
    return fitted, info
