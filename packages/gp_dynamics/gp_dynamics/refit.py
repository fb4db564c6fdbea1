"""Re-fitting the GPs' hyperparameters on an evidence version (issue 14's candidate remedy).

Training fits the transition and reward GPs' lengthscales, outputscales and noises on the
training bags' dynamics. Swapped evidence of a changed system (a lighter pole) may want other
ones. ``refit`` takes a few Adam steps on the exact marginal likelihood of the evidence itself,
starting from the trained values, and returns a copy of the model with the new hyperparameters;
the encoder, the latent normalisation and the reward GP's constant mean are not touched, so the
evidence's encoding stays valid.

The exact likelihood costs O(N^3) per step. ``points`` fits on a random subset of that many
transitions (and as many reward points) instead, drawn once with a fixed seed, so the same
evidence always gives the same hyperparameters; the refitted GPs are then conditioned on all of
the evidence as before. ``REFIT_POINTS`` is the default of every caller (evaluate, the node).
"""

from __future__ import annotations

import copy
import hashlib
import os
import time
from dataclasses import dataclass

import gpytorch
import torch

from gp_dynamics.evidence import Evidence
from gp_dynamics.gps import marginal_log_likelihood
from gp_dynamics.model import DLGPDModel

REFIT_POINTS = 500  # 0 = every transition; see the module docstring


@dataclass(frozen=True)
class RefitInfo:
    """What a refit did: steps, the points it fitted on (transitions, reward points), seconds,
    and the negative marginal log likelihoods per point (summed over the transition GPs; the
    reward GP's, NaN when it was not refitted) before the first step and after the last."""

    steps: int
    points: tuple[int, int]
    seconds: float
    transition_nll: tuple[float, float]
    reward_nll: tuple[float, float]


def _subset(n: int, points: int, generator: torch.Generator) -> torch.Tensor | slice:
    if not points or points >= n:
        return slice(None)
    return torch.randperm(n, generator=generator)[:points].sort().values


def refit(
    model: DLGPDModel,
    evidence: Evidence,
    steps: int,
    lr: float = 0.02,
    points: int = REFIT_POINTS,
    reward: bool = True,
) -> tuple[DLGPDModel, RefitInfo]:
    """A copy of ``model`` whose GP hyperparameters took ``steps`` Adam steps (learning rate
    ``lr``) on the exact marginal likelihood of ``evidence``: of every transition, or of
    ``points`` of them drawn at random (seed 0). ``reward=False`` leaves the reward GP as it is
    (evidence without rewards: reward labels). ``model`` itself is unchanged."""
    if steps < 1:
        raise ValueError(f"refit steps must be >= 1, got {steps}")
    if not lr > 0:
        raise ValueError(f"refit learning rate must be > 0, got {lr}")
    if points < 0:
        raise ValueError(f"refit points must be >= 0 (0 = all), got {points}")
    started = time.monotonic()
    fitted = copy.deepcopy(model)
    transition, reward_gp = fitted.transition, fitted.reward
    generator = torch.Generator().manual_seed(0)
    pick = _subset(evidence.transitions, points, generator)
    x = torch.cat([evidence.states, evidence.actions], 1)[pick].float()
    y = evidence.next_states[pick].float().T  # D x N
    xb = transition.batched_inputs(x)
    gps = [transition]
    if reward:
        pick_r = _subset(len(evidence.rewards), points, generator)
        xr = torch.cat([evidence.reward_states, evidence.reward_actions], 1)[pick_r].float()
        r = evidence.rewards[pick_r].float()
        gps.append(reward_gp)
    params = [
        p
        for gp in gps
        for name, p in gp.named_parameters()
        if "mean_module" not in name  # the reward's constant is the recorded minimum
    ]
    optimiser = torch.optim.Adam(params, lr=lr)

    def nlls() -> tuple[torch.Tensor, torch.Tensor]:
        t = -marginal_log_likelihood(transition, xb, y)
        w = -marginal_log_likelihood(reward_gp, xr, r) if reward else torch.zeros(())
        return t, w

    for gp in gps:
        gp.train()
    first = last = (float("nan"), float("nan"))
    try:
        with gpytorch.settings.max_cholesky_size(100_000):
            for step in range(steps):
                optimiser.zero_grad()
                t, w = nlls()
                if step == 0:
                    first = (t.item(), w.item())
                (t + w).backward()
                optimiser.step()
            with torch.no_grad():
                last = tuple(v.item() for v in nlls())
    finally:
        transition.eval()
        reward_gp.eval()
    nan = float("nan")
    info = RefitInfo(
        steps=steps,
        points=(len(x), len(r) if reward else 0),
        seconds=time.monotonic() - started,
        transition_nll=(first[0], last[0]),
        reward_nll=(first[1], last[1]) if reward else (nan, nan),
    )
    return fitted, info


def _gp_state(model: DLGPDModel) -> dict[str, torch.Tensor]:
    """The GPs' hyperparameters (what a refit changes), by state-dict key."""
    return {
        k: v.detach().contiguous()
        for k, v in model.state_dict().items()
        if k.startswith(("transition.", "reward."))
    }


def hyperparameters_id(model: DLGPDModel) -> str:
    """A short digest of the GPs' hyperparameters: equal for equal values (a restored refit)."""
    digest = hashlib.sha256()
    for key, value in sorted(_gp_state(model).items()):
        digest.update(key.encode())
        digest.update(value.double().numpy().tobytes())
    return digest.hexdigest()[:12]


def save_hyperparameters(model: DLGPDModel, path: str, checkpoint_id: str) -> str:
    """Write the GPs' hyperparameters of a refitted ``model`` to a safetensors file atomically."""
    from safetensors.torch import save_file

    tmp = path + ".tmp"
    save_file(_gp_state(model), tmp, metadata={"checkpoint_id": checkpoint_id})
    os.replace(tmp, path)
    return path


def load_hyperparameters(base: DLGPDModel, path: str, checkpoint_id: str) -> DLGPDModel:
    """A copy of ``base`` with the GP hyperparameters ``save_hyperparameters`` wrote; ValueError
    when the file belongs to another checkpoint or does not hold this model's GPs."""
    from safetensors import safe_open

    try:
        with safe_open(path, framework="pt") as f:
            meta = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 (no iteration)
    except OSError:
        raise
    except Exception as exc:  # noqa: BLE001 (safetensors' own error type for damaged files)
        raise ValueError(f"{path} is not a hyperparameter file: {exc}") from None
    if meta.get("checkpoint_id") != checkpoint_id:
        raise ValueError(
            f"hyperparameters of model {meta.get('checkpoint_id')!r}, not {checkpoint_id!r}"
        )
    expected = _gp_state(base)
    if set(tensors) != set(expected) or any(
        tensors[k].shape != v.shape for k, v in expected.items()
    ):
        raise ValueError(f"{path} does not hold this model's GP hyperparameters")
    learned = {k for k, _ in base.named_parameters()}  # (constraint bounds may be infinite)
    if not all(torch.isfinite(t).all() for k, t in tensors.items() if k in learned):
        raise ValueError(f"{path} holds non-finite hyperparameters")
    model = copy.deepcopy(base)
    model.load_state_dict(tensors, strict=False)
    model.eval()
    return model
