"""GPyTorch models of DLGPD (paper section 2.1 and 3.1): transition GPs and the reward GP.

Transition: one exact GP per latent dimension d on inputs x = (s, a) (``N x (D + K)``), mean
function m_d(x) = s_d (the GP learns the residual), RBF-ARD kernel. Batched as ``batch_shape =
[D]``. Reward: exact GP on (s, a) with a constant mean fixed to the minimum training reward.

Initialisation and priors as in the paper: lengthscales softplus(0) ~ 0.693, transition
outputscale 1 with a Gamma(1, 5) prior and a lower bound of 1e-2, noise variance 0.2; reward
outputscale = variance of the first batch's rewards, noise 0.2 x that. Noise variances are kept
>= 1e-3 x outputscale by ``enforce_noise_floor`` after every optimiser step.
"""

from __future__ import annotations

import math

import gpytorch
import torch
from gpytorch.constraints import GreaterThan
from gpytorch.priors import GammaPrior

NOISE_FLOOR_RATIO = 1e-3
SNR_TAU = 10.0
SNR_POWER = 8


class IdentityMean(gpytorch.means.Mean):
    """Batch d of the GP gets mean x[..., d] (the current value of latent dimension d)."""

    def __init__(self, latent_dim: int) -> None:
        super().__init__()
        self.latent_dim = latent_dim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # x: D x N x (D + K)  ->  D x N
        idx = torch.arange(self.latent_dim, device=x.device)
        return x[idx, :, idx]


class TransitionGP(gpytorch.models.ExactGP):
    def __init__(self, latent_dim: int, action_dim: int) -> None:
        batch = torch.Size([latent_dim])
        likelihood = gpytorch.likelihoods.GaussianLikelihood(
            batch_shape=batch, noise_constraint=GreaterThan(1e-6)
        )
        super().__init__(None, None, likelihood)
        self.latent_dim, self.action_dim = latent_dim, action_dim
        self.mean_module = IdentityMean(latent_dim)
        self.covar_module = gpytorch.kernels.ScaleKernel(
            gpytorch.kernels.RBFKernel(ard_num_dims=latent_dim + action_dim, batch_shape=batch),
            batch_shape=batch,
            outputscale_prior=GammaPrior(1.0, 5.0),
            outputscale_constraint=GreaterThan(1e-2),
        )
        self.covar_module.outputscale = 1.0
        self.likelihood.noise = 0.2

    def forward(self, x: torch.Tensor) -> gpytorch.distributions.MultivariateNormal:
        return gpytorch.distributions.MultivariateNormal(self.mean_module(x), self.covar_module(x))

    def batched_inputs(self, x: torch.Tensor) -> torch.Tensor:
        """``N x (D + K)`` -> ``D x N x (D + K)`` (the same inputs for every output GP)."""
        return x.unsqueeze(0).expand(self.latent_dim, *x.shape)


class RewardGP(gpytorch.models.ExactGP):
    def __init__(self, latent_dim: int, action_dim: int) -> None:
        likelihood = gpytorch.likelihoods.GaussianLikelihood(noise_constraint=GreaterThan(1e-6))
        super().__init__(None, None, likelihood)
        self.mean_module = gpytorch.means.ConstantMean()
        self.mean_module.constant.requires_grad_(False)
        self.covar_module = gpytorch.kernels.ScaleKernel(
            gpytorch.kernels.RBFKernel(ard_num_dims=latent_dim + action_dim)
        )

    def initialise(self, rewards: torch.Tensor, minimum_reward: float) -> None:
        """Paper initialisation from the first batch: outputscale = Var(r), noise = 0.2 Var(r)."""
        variance = float(rewards.var().clamp_min(1e-4))
        with torch.no_grad():
            self.mean_module.constant.fill_(minimum_reward)
        self.covar_module.outputscale = variance
        self.likelihood.noise = 0.2 * variance

    def forward(self, x: torch.Tensor) -> gpytorch.distributions.MultivariateNormal:
        return gpytorch.distributions.MultivariateNormal(self.mean_module(x), self.covar_module(x))


def hyperparameters(gp: gpytorch.models.ExactGP, detach: bool = True) -> dict[str, torch.Tensor]:
    """Lengthscales ``G x Din``, outputscale ``G``, noise ``G`` of a (batched) GP, detached
    (``detach=False``: still in the autograd graph, for losses through a posterior)."""
    kernel = gp.covar_module
    values = {
        "lengthscale": kernel.base_kernel.lengthscale,
        "outputscale": kernel.outputscale,
        "noise": gp.likelihood.noise,
    }
    if detach:
        values = {k: v.detach() for k, v in values.items()}
    lengthscale = values["lengthscale"]
    return {
        "lengthscale": lengthscale.reshape(-1, lengthscale.shape[-1]),
        "outputscale": values["outputscale"].reshape(-1),
        "noise": values["noise"].reshape(-1),
    }


def marginal_log_likelihood(
    gp: gpytorch.models.ExactGP, inputs: torch.Tensor, targets: torch.Tensor
) -> torch.Tensor:
    """The GP conditioned on (``inputs``, ``targets``) and its exact marginal log likelihood of
    them, per point (summed over a batch of GPs): training's GP terms and the evidence refit's."""
    gp.set_train_data(inputs=inputs, targets=targets, strict=False)
    return gpytorch.mlls.ExactMarginalLogLikelihood(gp.likelihood, gp)(gp(inputs), targets).sum()


def enforce_noise_floor(gp: gpytorch.models.ExactGP) -> None:
    """Project the noise variance onto >= NOISE_FLOOR_RATIO x outputscale (paper section 3.1)."""
    with torch.no_grad():
        floor = gp.covar_module.outputscale.detach().reshape(-1) * NOISE_FLOOR_RATIO
        noise = gp.likelihood.noise.detach().reshape(-1)
        if bool((noise < floor).any()):
            gp.likelihood.noise = torch.maximum(noise, floor).reshape(gp.likelihood.noise.shape)


def snr_penalty(gp: gpytorch.models.ExactGP) -> torch.Tensor:
    """sum_k (log(SNR_k) / log(tau))^p with SNR = sqrt(outputscale / noise) (paper eq. B.2)."""
    outputscale = gp.covar_module.outputscale.reshape(-1)
    noise = gp.likelihood.noise.reshape(-1)
    log_snr = 0.5 * (outputscale.log() - noise.log())
    return ((log_snr / math.log(SNR_TAU)) ** SNR_POWER).sum()
