"""Dream to Explore's recurrent GP (paper 001, section 3.2.1): sparse variational GPs on lagged
latent states and actions.

The transition GP predicts the latent step z_{t+1} - z_t from the lagged input
x_t = (z_t, .., z_{t-L+1}, a_{t-1}, .., a_{t-L+1}, a_t) (lag L on states and actions,
D2E: L = 2), one independent GP per latent dimension with its own inducing points (Titsias's
sparse variational bound, gpytorch's ``VariationalStrategy``); the reward GP predicts r_t from
the same input. Before an episode's first step the history is the first latent repeated and zero
actions, so an input never mixes two episodes (``pad_history``).

The model-predictive planner and the actor see the lag-stacked state
s_t = (z_t, .., z_{t-L+1}, a_{t-1}, .., a_{t-L+1}) (``state_dim`` = L D + (L - 1) K), so the
GP input is (s_t, a_t) as in DLGPD; the step is the GP's mean for the new latent and a shift
for the history (``RGPDynamics.step``).

No ROS imports.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import gpytorch
import torch
from gpytorch.constraints import GreaterThan


@dataclass(frozen=True)
class RGPConfig:
    lag: int = 2
    inducing: int = 64
    noise_init: float = 0.2  # the transition GPs' noise variance at the start (DLGPD's)

    def __post_init__(self) -> None:
        if self.lag < 1:
            raise ValueError(f"lag must be >= 1, got {self.lag}")
        if self.inducing < 2:
            raise ValueError(f"inducing must be >= 2, got {self.inducing}")

    def to_dict(self) -> dict:
        return asdict(self)


def input_dim(latent_dim: int, action_dim: int, lag: int) -> int:
    return lag * (latent_dim + action_dim)


def state_dim(latent_dim: int, action_dim: int, lag: int) -> int:
    """Size of the lag-stacked planner state (z_t .. z_{t-L+1}, a_{t-1} .. a_{t-L+1})."""
    return lag * latent_dim + (lag - 1) * action_dim


def pad_history(
    latents: torch.Tensor, actions: torch.Tensor, lag: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Prepend the history before an episode's first step: ``lag - 1`` copies of the first latent
    and zero actions. ``latents ... x N x D``, ``actions ... x (N-1) x K`` (whole episodes,
    from their first step) -> ``... x (N + lag - 1) x D``, ``... x (N + lag - 2) x K``."""
    if lag == 1:
        return latents, actions
    first = latents[..., :1, :].expand(*latents.shape[:-2], lag - 1, latents.shape[-1])
    zeros = actions.new_zeros(*actions.shape[:-2], lag - 1, actions.shape[-1])
    return torch.cat([first, latents], dim=-2), torch.cat([zeros, actions], dim=-2)


def lagged_inputs(latents: torch.Tensor, actions: torch.Tensor, lag: int) -> torch.Tensor:
    """Inputs for the steps that have a full history: ``latents ... x N x D`` and ``actions
    ... x (N-1) x K`` (a_t between z_t and z_{t+1}) -> ``... x (N - lag) x lag (D + K)``, row j
    the input of step t = j + lag - 1: (z_t, z_{t-1}, .., a_{t-1}, a_{t-2}, .., a_t), i.e. the
    lag-stacked state followed by the current action (newest first within each part).
    Use ``pad_history`` first to get a row for every step of an episode."""
    n = latents.shape[-2]
    if actions.shape[-2] != n - 1:
        raise ValueError(f"{n} latents need {n - 1} actions between them, got {actions.shape[-2]}")
    if n <= lag:
        raise ValueError(f"{n} latents give no step with a history of {lag}")
    steps = n - lag  # t = lag-1 .. n-2
    zs = [latents[..., lag - 1 - i : lag - 1 - i + steps, :] for i in range(lag)]
    acts = [actions[..., lag - 1 - i : lag - 1 - i + steps, :] for i in range(lag)]
    return torch.cat(zs + acts[1:] + acts[:1], dim=-1)  # the current action last


def step_targets(latents: torch.Tensor, lag: int) -> torch.Tensor:
    """The transition targets z_{t+1} - z_t of the rows of ``lagged_inputs``."""
    return latents[..., lag:, :] - latents[..., lag - 1 : -1, :]


def shift(
    state: torch.Tensor, action: torch.Tensor, z_step: torch.Tensor, lag: int, latent_dim: int
) -> torch.Tensor:
    """The next lag-stacked state: the newest latent moved by ``z_step``, the history shifted by
    one (the current latent and ``action`` become the newest history). ``... x state_dim``."""
    d, k = latent_dim, action.shape[-1]
    z_next = state[..., :d] + z_step
    history_z = state[..., : (lag - 1) * d]
    history_a = torch.cat([action, state[..., lag * d :]], dim=-1)[..., : (lag - 1) * k]
    return torch.cat([z_next, history_z, history_a], dim=-1)


class SparseGP(gpytorch.models.ApproximateGP):
    """``outputs`` independent sparse variational GPs (zero mean, RBF-ARD, own inducing points)
    on ``in_dim`` inputs, predicting ``N x outputs``; ``outputs`` = None: one GP predicting
    ``N`` with a fixed constant mean."""

    def __init__(self, in_dim: int, outputs: int | None, inducing: torch.Tensor) -> None:
        batch = torch.Size([outputs]) if outputs else torch.Size([])
        if inducing.ndim != 2 or inducing.shape[1] != in_dim:
            raise ValueError(f"inducing points must be M x {in_dim}, got {tuple(inducing.shape)}")
        z = inducing.expand(*batch, *inducing.shape).clone()
        dist = gpytorch.variational.CholeskyVariationalDistribution(
            inducing.shape[0], batch_shape=batch
        )
        strategy = gpytorch.variational.VariationalStrategy(
            self, z, dist, learn_inducing_locations=True
        )
        if outputs:
            strategy = gpytorch.variational.IndependentMultitaskVariationalStrategy(
                strategy, num_tasks=outputs
            )
        super().__init__(strategy)
        self.outputs = outputs
        if outputs:  # latent steps: zero mean (the next latent defaults to the current one)
            self.mean_module = gpytorch.means.ZeroMean(batch_shape=batch)
        else:  # reward: a constant, fixed (set from the data, see d2e.initialise_inducing)
            self.mean_module = gpytorch.means.ConstantMean()
            self.mean_module.constant.requires_grad_(False)
        self.covar_module = gpytorch.kernels.ScaleKernel(
            gpytorch.kernels.RBFKernel(ard_num_dims=in_dim, batch_shape=batch),
            batch_shape=batch,
        )

    def forward(self, x: torch.Tensor) -> gpytorch.distributions.MultivariateNormal:
        return gpytorch.distributions.MultivariateNormal(self.mean_module(x), self.covar_module(x))


class RGPDynamics(torch.nn.Module):
    """Transition and reward GPs of the RGP, their likelihoods, and the lagged planner step."""

    def __init__(
        self, latent_dim: int, action_dim: int, config: RGPConfig, inducing: torch.Tensor
    ) -> None:
        super().__init__()
        self.latent_dim, self.action_dim, self.config = latent_dim, action_dim, config
        d_in = input_dim(latent_dim, action_dim, config.lag)
        self.transition = SparseGP(d_in, latent_dim, inducing)
        self.reward = SparseGP(d_in, None, inducing)
        noise = GreaterThan(1e-5)
        self.transition_likelihood = gpytorch.likelihoods.MultitaskGaussianLikelihood(
            num_tasks=latent_dim, has_global_noise=False, noise_constraint=noise
        )
        self.reward_likelihood = gpytorch.likelihoods.GaussianLikelihood(noise_constraint=noise)
        self.transition_likelihood.task_noises = torch.full((latent_dim,), config.noise_init)
        self.reward_likelihood.noise = config.noise_init

    @property
    def state_dim(self) -> int:
        return state_dim(self.latent_dim, self.action_dim, self.config.lag)

    def elbo(
        self, inputs: torch.Tensor, steps: torch.Tensor, rewards: torch.Tensor, num_data: int
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-datum variational ELBOs (transition, reward) of a batch ``N x in_dim`` with
        targets ``N x D`` and ``N`` (the KL to the inducing prior scaled by N / ``num_data``)."""
        t_mll = gpytorch.mlls.VariationalELBO(
            self.transition_likelihood, self.transition, num_data=num_data
        )
        r_mll = gpytorch.mlls.VariationalELBO(
            self.reward_likelihood, self.reward, num_data=num_data
        )
        return t_mll(self.transition(inputs), steps), r_mll(self.reward(inputs), rewards)

    def predict(self, inputs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Predictive means: latent steps ``N x D`` and rewards ``N``."""
        return self.transition(inputs).mean, self.reward(inputs).mean

    def to_input(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Lag-stacked state ``N x state_dim`` and action ``N x K`` -> GP input ``N x in_dim``."""
        return torch.cat([state, action], dim=-1)

    def step(self, state: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """One imagined step of the lag-stacked state: (next state, reward), predictive means."""
        step, reward = self.predict(self.to_input(state, action))
        return shift(state, action, step, self.config.lag, self.latent_dim), reward

    @staticmethod
    def initial_state(latents: torch.Tensor, actions: torch.Tensor, lag: int) -> torch.Tensor:
        """The lag-stacked state of the newest step of histories ``B x n x D`` (n >= 1) with the
        ``B x (n-1) x K`` actions between them; a short history is padded as at an episode start."""
        n = latents.shape[1]
        if n < lag:
            latents, actions = pad_history(latents, actions, lag - n + 1)
        zs = [latents[:, -1 - i] for i in range(lag)]
        acts = [actions[:, -1 - i] for i in range(lag - 1)]
        return torch.cat(zs + acts, dim=-1)


class RGPMean(torch.nn.Module):
    """The RGP's predictive means in closed form, for planning and imagination.

    A whitened sparse variational GP's predictive mean is m(x) = c + k(x, Z) L^{-T} m_u (Z the
    inducing inputs, L the Cholesky factor of K_ZZ + jitter, m_u the variational mean; gpytorch's
    ``VariationalStrategy``): a weighted sum of RBF bumps at the inducing points, so it is
    evaluated here from fixed weights without gpytorch's per-call factorisation (equal to
    ``RGPDynamics.predict`` to float precision; differentiable in the inputs). The hyperparameters
    are copied when it is built: rebuild it after the GPs change.
    """

    def __init__(self, dynamics: RGPDynamics, dtype: torch.dtype = torch.float64) -> None:
        super().__init__()
        self.latent_dim, self.action_dim = dynamics.latent_dim, dynamics.action_dim
        self.lag = dynamics.config.lag
        with torch.no_grad():
            for name, value in _mean_parts(dynamics, dtype).items():
                self.register_buffer(name, value)
        self.input_dim = self.points.shape[-1]

    @property
    def state_dim(self) -> int:
        return state_dim(self.latent_dim, self.action_dim, self.lag)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """GP inputs ``N x input_dim`` -> (latent steps ``N x D``, rewards ``N``)."""
        out = rbf_sum(x, self.scaled, self.scaled_sq, self.scales, self.weights, self.constants)
        return out[: self.latent_dim].T, out[self.latent_dim]

    def step(self, state: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``RGPDynamics.step`` from the closed-form means: (next state, reward)."""
        z_step, reward = self(torch.cat([state, action], dim=-1))
        return shift(
            state.to(z_step.dtype), action.to(z_step.dtype), z_step, self.lag, self.latent_dim
        ), reward

    def imagine(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``planner.actor``'s step: ``N x (state_dim + K)`` -> (next state, reward)."""
        s = self.state_dim
        return self.step(x[:, :s], x[:, s:])


def rbf_sum(
    x: torch.Tensor,
    scaled: torch.Tensor,
    scaled_sq: torch.Tensor,
    scales: torch.Tensor,
    weights: torch.Tensor,
    constants: torch.Tensor,
) -> torch.Tensor:
    """``G x N`` closed-form means at inputs ``x`` (``N x Din``) of ``G`` GPs: inducing inputs
    in lengthscale units ``scaled`` (``G x M x Din``) with their squared norms ``scaled_sq``
    (``G x 1 x M``), lengthscales ``G x Din``, weights ``G x M``, constants ``G``."""
    u = x.to(scaled.dtype)[None] / scales[:, None]  # G x N x Din
    sq = (u * u).sum(-1)[..., None] + scaled_sq - 2 * u @ scaled.transpose(1, 2)
    out = (torch.exp(-0.5 * sq.clamp_min(0)) @ weights[..., None])[..., 0]
    return out + constants[:, None]


def mean_function(dynamics: RGPDynamics, dtype: torch.dtype = torch.float32):
    """The RGP's predictive means as a function ``N x in_dim -> (N x D steps, N rewards)``,
    differentiable in its inputs and in the GPs' parameters (one factorisation now, none per
    call: for rolling the means forward inside a training step; ``RGPMean`` is the fixed,
    planning copy)."""
    p = _mean_parts(dynamics, dtype)
    d = dynamics.latent_dim

    def mean(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = rbf_sum(x, p["scaled"], p["scaled_sq"], p["scales"], p["weights"], p["constants"])
        return out[:d].T, out[d]

    return mean


def _mean_parts(dynamics: RGPDynamics, dtype: torch.dtype) -> dict[str, torch.Tensor]:
    """``closed_form`` of the transition GPs then the reward GP, stacked (``points``, ``scales``,
    ``weights``, ``constants``), with the inducing points in lengthscale units (``scaled``,
    G x M x Din) and their squared norms (``scaled_sq``): what ``rbf_sum`` evaluates."""
    parts = [closed_form(dynamics.transition, dtype), closed_form(dynamics.reward, dtype)]
    names = ("points", "scales", "weights", "constants")
    out = {name: torch.cat(v) for name, v in zip(names, zip(*parts, strict=True), strict=True)}
    out["scaled"] = out["points"] / out["scales"][:, None]
    out["scaled_sq"] = (out["scaled"] * out["scaled"]).sum(-1)[:, None]
    return out


def closed_form(gp: SparseGP, dtype: torch.dtype):
    """(inducing inputs ``G x M x Din``, lengthscales ``G x Din``, weights ``G x M`` with the
    outputscale folded in, constant means ``G``) of a ``SparseGP`` (G = its outputs, or 1);
    differentiable in the GP's parameters (wrap in ``torch.no_grad`` for a fixed copy)."""
    strategy = gp.variational_strategy
    base = getattr(strategy, "base_variational_strategy", strategy)
    if not bool(base.variational_params_initialized):
        # gpytorch would reset the variational mean to the prior's on its first call
        raise ValueError("the RGP was never evaluated or trained: its variational means are unset")
    # K_ZZ is factorised in float64 whatever ``dtype``: with near-duplicate inducing points and
    # a large outputscale, float32 rounding (~1e-7 x M x outputscale) outgrows the jitter and
    # the factorisation fails (it stopped a d2e training at its 4th update, 2026-12-24)
    work = torch.float64
    points = base.inducing_points.to(work)
    mean_u = base._variational_distribution.variational_mean.to(work)
    if points.ndim == 2:  # the reward GP: one output
        points, mean_u = points[None], mean_u[None]
    g = points.shape[0]
    kernel = gp.covar_module
    scales = kernel.base_kernel.lengthscale.to(work).reshape(g, -1)
    outputscale = kernel.outputscale.to(work).reshape(g)
    z = points / scales[:, None]
    sq = (z * z).sum(-1)[..., None] + (z * z).sum(-1)[:, None] - 2 * z @ z.transpose(1, 2)
    k_zz = outputscale[:, None, None] * torch.exp(-0.5 * sq.clamp_min(0))
    jitter = base.jitter_val if base.jitter_val is not None else 1e-4
    chol = jittered_cholesky(k_zz, jitter)
    alpha = torch.linalg.solve_triangular(chol.transpose(1, 2), mean_u[..., None], upper=True)
    if isinstance(gp.mean_module, gpytorch.means.ConstantMean):
        constants = gp.mean_module.constant.to(dtype).reshape(1).expand(g)
    else:
        constants = torch.zeros(g, dtype=dtype)
    weights = (outputscale[:, None] * alpha[..., 0]).to(dtype)
    return points.to(dtype), scales.to(dtype), weights, constants


def jittered_cholesky(matrix: torch.Tensor, jitter: float, tries: int = 4) -> torch.Tensor:
    """Cholesky factors of ``matrix + jitter I`` (batched), the jitter ten times larger on each
    of up to ``tries - 1`` retries when the factorisation fails (as gpytorch's
    ``psd_safe_cholesky``); a ValueError naming the last jitter when none succeeds."""
    eye = torch.eye(matrix.shape[-1], dtype=matrix.dtype)
    for attempt in range(tries):
        chol, info = torch.linalg.cholesky_ex(matrix + jitter * 10**attempt * eye)
        if not bool(info.any()):
            return chol
    raise ValueError(
        f"the inducing points' kernel matrix is not positive definite even with jitter "
        f"{jitter * 10 ** (tries - 1):g}"
    )
