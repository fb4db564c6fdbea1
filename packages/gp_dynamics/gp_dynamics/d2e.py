"""The Dream to Explore world model (paper 001, sections 3 and 9): an iGMM-VAE (image encoder and
decoder with the infinite Gaussian-mixture prior, ``latent_encoder.igmm``) and the recurrent GP
(``gp_dynamics.rgp``), learned jointly on chunks of episodes.

One update (the paper's): ``chunks`` chunks of ``chunk`` steps drawn from the replay episodes,
loss = the iGMM-VAE's negative ELBO per observation + the RGP's negative transition and reward
ELBOs per transition (weighted), Adam (1e-3, eps 1e-4), gradients clipped at norm 1000. The RGP
sees reparameterised latent samples, so its gradient shapes the encoder too. ``prior:
"gaussian"`` replaces the mixture by N(0, I) (the ablation of the paper's Figure 4).

A chunk starting at step s also encodes the ``lag - 1`` observations before it (the RGP's
history); before an episode's first step the history is the first latent and zero actions,
exactly as ``rgp.pad_history`` builds it for whole episodes.

No ROS imports. ``dlgpd train --config d2e`` trains it, ``dlgpd train-policy`` / ``evaluate`` /
``d2e`` control with it (``gp_dynamics.d2e_control``); the planner node does not run it yet.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import torch
from latent_encoder.igmm import IGMMConfig, IGMMPrior, kl_gaussians, used_components
from latent_encoder.networks import STD_FLOOR, Decoder, Encoder, NetworkConfig
from torch import nn
from torch.nn import functional as F

from gp_dynamics.data import Rollouts
from gp_dynamics.rgp import (
    RGPConfig,
    RGPDynamics,
    input_dim,
    lagged_inputs,
    mean_function,
    pad_history,
    shift,
    step_targets,
)
from gp_dynamics.training import motion_weights

PRIORS = ("igmm", "gaussian")
# D2E's network: 64x64 frames, 4 conv layers and the fully connected heads, latent size 10;
# "fast": DLGPD's 32x32 CNN with D2E's latent size (a CPU budget: see the README)
D2E_NETWORKS = {
    "paper": NetworkConfig("paper", 64, (32, 64, 128, 256), 10, (128, 64, 32, 6)),
    "fast": NetworkConfig("fast", 32, (16, 32, 64), 10, (64, 32, 16)),
}
D2E_NETWORK = D2E_NETWORKS["paper"]


@dataclass(frozen=True)
class D2EConfig:
    prior: str = "igmm"
    igmm: IGMMConfig = field(default_factory=IGMMConfig)
    rgp: RGPConfig = field(default_factory=RGPConfig)
    chunk: int = 10
    chunks: int = 50
    learning_rate: float = 1e-3
    adam_eps: float = 1e-4
    grad_clip: float = 1000.0
    transition_weight: float = 1.0
    reward_weight: float = 1.0
    # DLGPD's two levers against the reconstruction plateau (``training.TrainConfig``): the
    # encoder's sigma at initialisation (None: the network's own, about 1) and the weight of the
    # pixels that move between an observation's two frames (0: plain BCE)
    initial_std: float | None = None
    motion_weight: float = 0.0
    # the open-loop term (``open_loop_error``; DLGPD's ``multistep_weight``): the RGP means rolled
    # ``multistep_horizon`` steps from every chunk step that leaves them, latent and reward errors
    # (0: off, the paper's loss; D2E's RGP imagines 5 steps)
    multistep_weight: float = 0.0
    multistep_horizon: int = 5

    def __post_init__(self) -> None:
        if self.prior not in PRIORS:
            raise ValueError(f"prior must be one of {PRIORS}, got {self.prior!r}")
        if self.chunk < 1 or self.chunks < 1:
            raise ValueError(f"chunk and chunks must be >= 1, got {self.chunk}, {self.chunks}")
        for name in ("learning_rate", "transition_weight", "reward_weight"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.initial_std is not None and not self.initial_std > STD_FLOOR:
            raise ValueError(
                f"initial_std must be > {STD_FLOOR} (the encoder's floor), got {self.initial_std}"
            )
        if not self.motion_weight >= 0:
            raise ValueError(f"motion_weight must be >= 0, got {self.motion_weight}")
        if not self.multistep_weight >= 0:
            raise ValueError(f"multistep_weight must be >= 0, got {self.multistep_weight}")
        if not 1 <= self.multistep_horizon <= self.chunk:
            raise ValueError(
                f"multistep_horizon must be in 1..chunk ({self.chunk}), "
                f"got {self.multistep_horizon}"
            )

    def to_dict(self) -> dict:
        return asdict(self)


class D2EModel(nn.Module):
    def __init__(
        self,
        network: NetworkConfig,
        action_dim: int,
        config: D2EConfig,
        inducing: torch.Tensor | None = None,
    ) -> None:
        super().__init__()
        self.network, self.action_dim, self.config = network, action_dim, config
        d = network.latent_dim
        self.encoder = Encoder(network)
        self.decoder = Decoder(network)
        self.prior = (
            IGMMPrior(d, self.encoder.feature_dim, config.igmm) if config.prior == "igmm" else None
        )
        if inducing is None:  # a spread-out start; ``initialise_inducing`` places them on data
            g = torch.Generator().manual_seed(0)
            inducing = torch.randn(
                config.rgp.inducing, input_dim(d, action_dim, config.rgp.lag), generator=g
            )
        self.dynamics = RGPDynamics(d, action_dim, config.rgp, inducing)
        if config.initial_std is not None:
            self.encoder.start_std_at(config.initial_std)

    @property
    def latent_dim(self) -> int:
        return self.network.latent_dim

    def vae_terms(self, obs: torch.Tensor, generator: torch.Generator | None = None) -> dict:
        """Per-observation terms for ``N x 6 x R x R``: the latent sample ``z``, ``reconstruction``
        (Bernoulli negative log-likelihood, summed over pixels) and the KL terms (``kl``, their
        sum; with the mixture prior also ``kl_w``, ``kl_v``, ``kl_z``, ``kl_c``, ``responsibilities``)."""
        h = self.encoder.features(obs)
        mean, std = self.encoder.heads(h)
        eps = torch.randn(mean.shape, generator=generator, dtype=mean.dtype)
        z = mean + std * eps
        logits = self.decoder(z)
        mw = self.config.motion_weight
        weight = motion_weights(obs, mw) if mw else None
        out = {
            "z": z,
            "reconstruction": F.binary_cross_entropy_with_logits(
                logits, obs, weight=weight, reduction="none"
            )
            .flatten(1)
            .sum(-1),
        }
        if self.prior is None:
            out["kl"] = kl_gaussians(mean, std, torch.zeros_like(mean), torch.ones_like(std))
            return out
        terms = self.prior.kl_terms(z, mean, std, self.prior.posterior(h), generator)
        out |= {f"kl_{k}": terms[k] for k in ("w", "v", "z", "c")}
        out["kl"] = terms["w"] + terms["v"] + terms["z"] + terms["c"]
        out["responsibilities"] = terms["responsibilities"]
        return out


@dataclass
class Chunks:
    """A batch of chunks: observations ``B x (lag - 1 + L + 1)`` with the history first,
    ``real`` marks the observations that exist (False: before the episode's first step),
    actions ``B x (lag - 1 + L) x K`` (zero before the episode), rewards ``B x L``."""

    obs: torch.Tensor
    real: torch.Tensor
    actions: torch.Tensor
    rewards: torch.Tensor

    def fill_history(self, z: torch.Tensor) -> torch.Tensor:
        """Latents ``B x n x D`` of the chunks' observations with each position before its
        episode's first step set to that step's latent (``rgp.pad_history``'s rule)."""
        first = (~self.real).sum(1)  # index of the first real observation in each chunk
        z_first = z[torch.arange(z.shape[0]), first]
        return torch.where(self.real[..., None], z, z_first[:, None])


def sample_chunks(
    rollouts: Rollouts, chunk: int, count: int, lag: int, generator: torch.Generator
) -> Chunks:
    """``count`` chunks of ``chunk`` transitions, uniformly over episodes and start steps."""
    e, t = rollouts.actions.shape[:2]
    if chunk > t:
        raise ValueError(f"chunks of {chunk} steps do not fit episodes of {t} transitions")
    episodes = torch.randint(e, (count,), generator=generator)
    starts = torch.randint(t - chunk + 1, (count,), generator=generator)
    offsets = torch.arange(-(lag - 1), chunk + 1)  # observation steps relative to the start
    obs_idx = starts[:, None] + offsets[None]
    real = obs_idx >= 0
    frame_idx = obs_idx.clamp_min(0)  # observation k = frames k and k + 1
    frames = rollouts.frames
    obs = torch.cat(
        [frames[episodes[:, None], frame_idx], frames[episodes[:, None], frame_idx + 1]], dim=2
    )
    act_idx = obs_idx[:, :-1]
    actions = rollouts.actions[episodes[:, None], act_idx.clamp_min(0)] * real[:, :-1, None]
    rewards = rollouts.rewards[episodes[:, None], starts[:, None] + torch.arange(chunk)[None]]
    return Chunks(obs, real, actions.float(), rewards.float())


def open_loop_error(
    dynamics: RGPDynamics,
    z: torch.Tensor,
    actions: torch.Tensor,
    rewards: torch.Tensor,
    horizon: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The RGP means' open-loop errors on chunks, differentiable in the latents and the GPs.

    ``z`` B x (lag - 1 + L + 1) x D (history filled), ``actions`` B x (lag - 1 + L) x K,
    ``rewards`` B x L. From every chunk step that leaves ``horizon`` steps the RGP mean is rolled
    forward with the recorded actions from the true lag-stacked state; returns the mean squared
    errors of (the latents, the rewards predicted along the way) against the chunk's, over starts,
    horizons and dimensions, each latent dimension in units of its spread in the batch (so
    shrinking the latents does not lower it) and the rewards in units of theirs. The one-step
    ELBOs see each step from the true history only; this term sees how the predictions compound,
    which is what the planner and the actor use. The means are the closed form
    (``rgp.mean_function``): one factorisation per call.
    """
    lag, d = dynamics.config.lag, dynamics.latent_dim
    n = z.shape[1]
    steps = n - lag  # transitions with a full history: t = lag-1 .. n-2
    starts = steps - horizon + 1
    if starts < 1:
        raise ValueError(f"chunks of {steps} transitions leave no {horizon}-step rollout")
    spread = z[:, lag - 1 :].reshape(-1, d).std(0).clamp_min(1e-6)
    reward_spread = rewards.std().clamp_min(1e-6)
    # row j of each chunk: the lag-stacked state of step t = lag-1+j, then its action
    rows = lagged_inputs(z, actions, lag)
    s = dynamics.state_dim
    state = rows[:, :starts, :s].reshape(-1, s)
    mean = mean_function(dynamics, z.dtype)
    latent_error, reward_error = z.new_zeros(()), z.new_zeros(())
    for h in range(horizon):
        a = rows[:, h : h + starts, s:].reshape(-1, rows.shape[-1] - s)
        step, reward = mean(dynamics.to_input(state, a))
        state = shift(state, a, step, lag, d)
        target = z[:, lag + h : lag + h + starts].reshape(-1, d)
        latent_error = latent_error + (((state[:, :d] - target) / spread) ** 2).mean()
        r_target = rewards[:, h : h + starts].reshape(-1)
        reward_error = reward_error + (((reward - r_target) / reward_spread) ** 2).mean()
    return latent_error / horizon, reward_error / horizon


def chunk_loss(
    model: D2EModel, batch: Chunks, num_data: int, generator: torch.Generator | None = None
) -> tuple[torch.Tensor, dict[str, float]]:
    """The joint loss of a batch and its parts (per observation / per transition means)."""
    cfg = model.config
    lag = cfg.rgp.lag
    b, n = batch.obs.shape[:2]
    terms = model.vae_terms(batch.obs.reshape(b * n, *batch.obs.shape[2:]), generator)
    real = batch.real.reshape(-1)
    vae = (terms["reconstruction"] + terms["kl"])[real].mean()
    z = terms["z"].reshape(b, n, -1)
    z = batch.fill_history(z)
    inputs = lagged_inputs(z, batch.actions, lag)
    inputs = inputs.reshape(-1, inputs.shape[-1])
    steps = step_targets(z, lag).reshape(-1, model.latent_dim)
    t_elbo, r_elbo = model.dynamics.elbo(inputs, steps, batch.rewards.reshape(-1), num_data)
    loss = vae - cfg.transition_weight * t_elbo - cfg.reward_weight * r_elbo
    multistep = multistep_reward = z.new_zeros(())
    if cfg.multistep_weight:
        multistep, multistep_reward = open_loop_error(
            model.dynamics, z, batch.actions, batch.rewards, cfg.multistep_horizon
        )
        loss = loss + cfg.multistep_weight * (multistep + multistep_reward)
    parts = {
        "loss": loss.item(),
        "reconstruction": terms["reconstruction"][real].mean().item(),
        "kl": terms["kl"][real].mean().item(),
        "transition_elbo": t_elbo.item(),
        "reward_elbo": r_elbo.item(),
        "multistep": multistep.item(),
        "multistep_reward": multistep_reward.item(),
    }
    if "responsibilities" in terms:
        parts["used_components"] = used_components(terms["responsibilities"][real].detach())
    return loss, parts


def sample_mixed(
    rollouts: Rollouts,
    collected: Rollouts | None,
    share: float,
    chunk: int,
    count: int,
    lag: int,
    generator: torch.Generator,
) -> Chunks:
    """``count`` chunks, ``round(share x count)`` of them from ``collected`` (the D2E loop's own
    episodes) and the rest from ``rollouts``, each part uniform as ``sample_chunks``; all from
    ``rollouts`` without collected episodes or with share 0."""
    if not 0.0 <= share <= 1.0:
        raise ValueError(f"share must be in [0, 1], got {share}")
    own = round(share * count) if collected is not None and collected.episodes else 0
    parts = [
        sample_chunks(r, chunk, n, lag, generator)
        for r, n in ((rollouts, count - own), (collected, own))
        if n
    ]
    return Chunks(
        *(torch.cat([getattr(p, f) for p in parts]) for f in ("obs", "real", "actions", "rewards"))
    )


def optimiser(model: D2EModel) -> torch.optim.Optimizer:
    c = model.config
    return torch.optim.Adam(model.parameters(), lr=c.learning_rate, eps=c.adam_eps)


def update(
    model: D2EModel,
    opt: torch.optim.Optimizer,
    rollouts: Rollouts,
    generator: torch.Generator,
    collected: Rollouts | None = None,
    collected_share: float = 0.0,
) -> dict[str, float]:
    """One world-model update on ``config.chunks`` freshly drawn chunks (``collected_share``
    of them from ``collected``, see ``sample_mixed``; ``rollouts`` is then the rest)."""
    c = model.config
    batch = sample_mixed(
        rollouts, collected, collected_share, c.chunk, c.chunks, c.rgp.lag, generator
    )
    opt.zero_grad()
    loss, parts = chunk_loss(model, batch, rollouts.transitions, generator)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), c.grad_clip)
    opt.step()
    return parts


@torch.no_grad()
def initialise_inducing(model: D2EModel, rollouts: Rollouts, generator: torch.Generator) -> None:
    """Place the RGP's inducing inputs on encoded data (lagged inputs of random chunks) and
    scale the reward GP to the data as DLGPD does: its constant mean the smallest reward (far
    from the data the model expects the worst, not zero), outputscale the rewards' variance,
    noise 0.2 x that."""
    rewards = rollouts.rewards.float()
    variance = float(rewards.var().clamp_min(1e-4))
    reward_gp = model.dynamics.reward
    reward_gp.mean_module.constant.fill_(float(rewards.min()))
    reward_gp.covar_module.outputscale = variance
    model.dynamics.reward_likelihood.noise = 0.2 * variance
    c = model.config
    m = c.rgp.inducing
    batch = sample_chunks(
        rollouts, min(c.chunk, rollouts.actions.shape[1]), m, c.rgp.lag, generator
    )
    b, n = batch.obs.shape[:2]
    mean, _ = model.encoder(batch.obs.reshape(b * n, *batch.obs.shape[2:]))
    z = mean.reshape(b, n, -1)
    z = batch.fill_history(z)
    x = lagged_inputs(z, batch.actions, c.rgp.lag)
    rows = x[torch.arange(b), torch.randint(x.shape[1], (b,), generator=generator)]
    for gp in (model.dynamics.transition, model.dynamics.reward):
        points = gp.variational_strategy
        points = getattr(points, "base_variational_strategy", points)
        points.inducing_points.copy_(rows.expand_as(points.inducing_points))


# -- checkpoint, validation and the offline training loop ---------------------------------------
FAMILY = "d2e"


def _identity_normalisation(model: D2EModel) -> None:
    """D2E's GPs work on the raw latents: the checkpoint's normalisation is the identity, so the
    latent_encoder node (which reads any model folder's encoder) publishes them unchanged."""
    d = model.latent_dim
    model.register_buffer("latent_mean", torch.zeros(d))
    model.register_buffer("latent_std", torch.ones(d))


def save_model(model: D2EModel, folder, record: dict) -> str:
    """Write ``model.safetensors`` and ``model.json`` (format as DLGPD's, ``family: d2e``);
    returns the checkpoint id."""
    from latent_encoder.checkpoint import write_checkpoint

    header = {
        "family": FAMILY,
        "network": model.network.to_dict(),
        "action_dim": model.action_dim,
        "d2e": model.config.to_dict(),
    }
    return write_checkpoint(folder, model, header | record)


def config_from_dict(d: dict) -> D2EConfig:
    d = dict(d)
    d["igmm"] = IGMMConfig(**d["igmm"])
    d["rgp"] = RGPConfig(**d["rgp"])
    return D2EConfig(**d)


def load_model(folder) -> tuple[D2EModel, dict]:
    """A D2E model folder, checked like every checkpoint (hash, format, architecture)."""
    from latent_encoder.checkpoint import CheckpointError, load_state, read_checkpoint

    record, tensors = read_checkpoint(folder)
    if record.get("family") != FAMILY:
        raise CheckpointError(
            f"{folder} is a {record.get('family', 'dlgpd')} model, not a {FAMILY} model"
        )
    network = NetworkConfig.from_dict(record["network"])
    model = D2EModel(network, int(record["action_dim"]), config_from_dict(record["d2e"]))
    _identity_normalisation(model)
    load_state(model, tensors, f"{folder} does not fit the d2e {network.name} architecture")
    model.eval()
    return model, record


@torch.no_grad()
def validate(model: D2EModel, val_set: Rollouts, horizon: int = 10) -> dict:
    """Open-loop prediction on held-out episodes: from every step that leaves ``horizon`` steps
    (its true history, padded as at an episode start before the first step) the RGP mean is
    rolled ``horizon`` steps with the recorded actions; latent RMSE in units of the latents'
    per-dimension spread, image MAE of the decoded prediction, reward RMSE along the way (each
    over all starts), and the mixture components the data use. (From the first step alone the
    stacked pair shows no motion yet, so that error says little about the rest of an episode,
    which is what the planner and the actor use.)"""
    was_training = model.training
    model.eval()
    obs = val_set.observations(slice(None))
    e, t1 = obs.shape[:2]
    flat = obs.reshape(e * t1, *obs.shape[2:])
    features = model.encoder.features(flat)
    z_mean, z_std = model.encoder.heads(features)
    truth = z_mean.reshape(e, t1, -1)
    spread = truth.reshape(-1, model.latent_dim).std(0).clamp_min(1e-6)
    horizon = min(horizon, t1 - 1)
    lag = model.config.rgp.lag
    # row t of each episode: the lag-stacked state of step t (padded before the first), then a_t
    rows = lagged_inputs(*pad_history(truth, val_set.actions.float(), lag), lag)
    s = model.dynamics.state_dim
    starts = t1 - horizon  # step t leaves horizon steps when t + horizon <= T
    state = rows[:, :starts, :s].flatten(0, 1)
    rewards = val_set.rewards.float()
    latent_rmse, image_mae, reward_rmse = [], [], []
    for h in range(horizon):
        state, reward = model.dynamics.step(state, rows[:, h : h + starts, s:].flatten(0, 1))
        z = state[:, : model.latent_dim]
        target = truth[:, h + 1 : h + 1 + starts].flatten(0, 1)
        latent_rmse.append(float((((z - target) / spread) ** 2).mean().sqrt()))
        image = torch.sigmoid(model.decoder(z))
        image_mae.append(
            float((image - obs[:, h + 1 : h + 1 + starts].flatten(0, 1)).abs().mean())
        )
        reward_rmse.append(
            float((reward - rewards[:, h : h + starts].flatten()).pow(2).mean().sqrt())
        )
    out = {
        "episodes": e,
        "starts": starts,
        "horizon": horizon,
        "latent_rmse": latent_rmse,
        "image_mae": image_mae,
        "reward_rmse_open_loop": reward_rmse,
    }
    if model.prior is not None:
        terms = model.prior.kl_terms(z_mean, z_mean, z_std, model.prior.posterior(features))
        share = terms["responsibilities"].mean(0)
        out["component_share"] = [round(float(s), 4) for s in share]
        out["used_components"] = used_components(terms["responsibilities"])
    model.train(was_training)
    return out


def train(
    rollouts: Rollouts,
    network: NetworkConfig,
    config: D2EConfig,
    updates: int,
    seed: int = 0,
    validation_episodes: int = 10,
    validate_every: int = 100,
    progress=None,
) -> tuple[D2EModel, list[dict], list[dict]]:
    """Train the world model offline for ``updates`` paper updates on all but
    ``validation_episodes`` rollouts (drawn by the seed), validating on those every
    ``validate_every`` updates.
    Returns (model, per-update logs, validations)."""
    if rollouts.episodes <= validation_episodes:
        raise ValueError(
            f"{rollouts.episodes} rollouts leave nothing to train on beside "
            f"{validation_episodes} validation episodes"
        )
    torch.manual_seed(seed)
    g = torch.Generator().manual_seed(seed)
    order = torch.randperm(rollouts.episodes, generator=g)
    val_set = rollouts.subset(order[:validation_episodes].tolist())
    train_set = rollouts.subset(order[validation_episodes:].tolist())
    model = D2EModel(network, int(rollouts.actions.shape[-1]), config)
    _identity_normalisation(model)
    initialise_inducing(model, train_set, g)
    opt = optimiser(model)
    logs, validations = [], []
    for k in range(1, updates + 1):
        logs.append(update(model, opt, train_set, g))
        if k % validate_every == 0 or k == updates:
            validations.append({"update": k} | validate(model, val_set))
        if progress is not None:
            progress(k, logs[-1])
    model.eval()
    return model, logs, validations
