"""Neural baseline: an ensemble of latent MLPs (PlaNet-style deterministic latent dynamics).

The obvious alternative to swapping GP evidence: a neural transition and reward model on the
same frozen encoder, trained on the standard data and *fine-tuned* on the new rollouts that the
GPs get as evidence. Each member maps a normalised latent and an action to the change of the
latent and the reward; planning propagates the ensemble mean (as the GP planner propagates the
posterior mean), so both are planned by the same CEM at the same budget.

Sizes come from the data (latent D, action K); nothing here is pendulum-specific.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from torch import nn
from torch.nn import functional as F

NEURAL_FILE = "neural.pt"


@dataclass(frozen=True)
class NeuralConfig:
    """Architecture and training of the baseline.

    ``members`` MLPs of ``layers`` hidden layers of ``hidden`` SiLU units; base training:
    ``epochs`` passes over the transitions in minibatches of ``batch``, Adam ``learning_rate``,
    the epoch with the lowest one-step error on ``validation_fraction`` of the transitions kept.
    Fine-tuning: ``finetune_steps`` Adam steps at ``finetune_learning_rate`` on minibatches of
    the new transitions only (the baseline the issue asks for: no replay of the old data).
    """

    members: int = 5
    hidden: int = 200
    layers: int = 2
    epochs: int = 60
    batch: int = 256
    learning_rate: float = 1e-3
    weight_decay: float = 1e-5
    validation_fraction: float = 0.1
    finetune_steps: int = 200
    finetune_learning_rate: float = 1e-3
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("members", "hidden", "layers", "epochs", "batch"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.finetune_steps < 0:
            raise ValueError(f"finetune_steps must be >= 0, got {self.finetune_steps}")
        if not 0.0 < self.validation_fraction < 1.0:
            raise ValueError(
                f"validation_fraction must be in (0, 1), got {self.validation_fraction}"
            )


class LatentEnsemble(nn.Module):
    """``members`` MLPs evaluated in one batched product per layer.

    Inputs (latent D, action K) and outputs (latent change D, reward 1) are standardised with
    statistics of the base training data, stored as buffers.
    """

    def __init__(self, latent_dim: int, action_dim: int, config: NeuralConfig) -> None:
        super().__init__()
        self.latent_dim, self.action_dim = latent_dim, action_dim
        sizes = [latent_dim + action_dim] + [config.hidden] * config.layers + [latent_dim + 1]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(sizes[:-1], sizes[1:], strict=True):
            w = torch.empty(config.members, fan_in, fan_out)
            for m in range(config.members):
                nn.init.kaiming_uniform_(w[m].T, a=5**0.5)  # nn.Linear's initialisation
            bound = 1.0 / fan_in**0.5
            self.weights.append(nn.Parameter(w))
            self.biases.append(
                nn.Parameter(torch.empty(config.members, 1, fan_out).uniform_(-bound, bound))
            )
        din, dout = latent_dim + action_dim, latent_dim + 1
        self.register_buffer("in_mean", torch.zeros(din))
        self.register_buffer("in_std", torch.ones(din))
        self.register_buffer("out_mean", torch.zeros(dout))
        self.register_buffer("out_std", torch.ones(dout))

    @property
    def members(self) -> int:
        return int(self.weights[0].shape[0])

    def standardised(self, x: torch.Tensor) -> torch.Tensor:
        """Members' standardised outputs ``E x M x (D + 1)`` for inputs ``M x (D + K)``, or for
        per-member inputs ``E x M x (D + K)``."""
        h = (x - self.in_mean) / self.in_std
        if h.ndim == 2:
            h = h.expand(self.members, *h.shape)
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            h = torch.baddbmm(b, h, w)
            if i < last:
                h = F.silu(h)
        return h

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Ensemble-mean prediction ``M x (D + 1)``: latent change, then reward."""
        return self.standardised(x).mean(0) * self.out_std + self.out_mean

    def set_statistics(self, x: torch.Tensor, y: torch.Tensor) -> None:
        with torch.no_grad():
            self.in_mean.copy_(x.mean(0))
            self.in_std.copy_(x.std(0).clamp_min(1e-6))
            self.out_mean.copy_(y.mean(0))
            self.out_std.copy_(y.std(0).clamp_min(1e-6))


def transition_data(
    states: torch.Tensor, actions: torch.Tensor, next_states: torch.Tensor, rewards: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Inputs (latent, action) ``N x (D + K)`` and targets (latent change, reward) ``N x (D +
    1)`` from encoded transitions (normalised encoder means, as the GPs see them:
    ``evidence.encode_rollouts``, or an ``Evidence``'s transition set)."""
    return (
        torch.cat([states, actions.float()], 1),
        torch.cat([next_states - states, rewards.float().reshape(-1, 1)], 1),
    )


def _loss(net: LatentEnsemble, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Mean squared error of every member in standardised output units; ``x`` and ``y`` are
    ``E x B x ...`` (one minibatch per member) or ``B x ...`` (the same for all)."""
    target = (y - net.out_mean) / net.out_std
    out = net.standardised(x)
    return (out - target.expand_as(out)).pow(2).mean()


def _batches(n: int, size: int, members: int, generator: torch.Generator):
    """Index tensors ``E x B``: each member its own shuffle of the ``n`` points, per pass."""
    order = torch.stack([torch.randperm(n, generator=generator) for _ in range(members)])
    for start in range(0, n, size):
        yield order[:, start : start + size]


def train_ensemble(
    x: torch.Tensor, y: torch.Tensor, config: NeuralConfig, log=print
) -> tuple[LatentEnsemble, dict]:
    """Base training on all transitions but a held-out fraction; the best epoch by held-out
    one-step error (standardised units) is kept. Returns the ensemble and a record."""
    torch.manual_seed(config.seed)
    generator = torch.Generator().manual_seed(config.seed)
    n = x.shape[0]
    if n < 10:
        raise ValueError(f"need at least 10 transitions to train the baseline, got {n}")
    order = torch.randperm(n, generator=generator)
    n_val = max(1, int(round(config.validation_fraction * n)))
    val, fit = order[:n_val], order[n_val:]
    latent_dim = y.shape[1] - 1
    net = LatentEnsemble(latent_dim, x.shape[1] - latent_dim, config)
    net.set_statistics(x[fit], y[fit])
    optimiser = torch.optim.Adam(
        net.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay
    )
    best, best_state, history = float("inf"), None, []
    started = time.monotonic()
    for epoch in range(config.epochs):
        for idx in _batches(fit.numel(), config.batch, net.members, generator):
            rows = fit[idx]
            loss = _loss(net, x[rows], y[rows])
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
        with torch.no_grad():
            held_out = float(_loss(net, x[val], y[val]))
        history.append(held_out)
        if held_out < best:
            best = held_out
            best_state = {k: v.detach().clone() for k, v in net.state_dict().items()}
        if log is not None and (epoch + 1) % 10 == 0:
            log(f"train-neural: epoch {epoch + 1}/{config.epochs} held-out MSE {held_out:.4f}")
    net.load_state_dict(best_state)
    net.eval()
    record = {
        "config": asdict(config),
        "transitions": int(n),
        "held_out_transitions": int(n_val),
        "held_out_mse": best,
        "best_epoch": int(history.index(best) + 1),
        "held_out_mse_per_epoch": history,
        "seconds": time.monotonic() - started,
    }
    return net, record


def finetune(
    net: LatentEnsemble, x: torch.Tensor, y: torch.Tensor, config: NeuralConfig
) -> tuple[LatentEnsemble, float]:
    """A copy of ``net`` after ``config.finetune_steps`` Adam steps on (``x``, ``y``) only;
    returns it and the seconds it took (the baseline's adaptation time). Standardisation stays
    that of the base data."""
    tuned = LatentEnsemble(net.latent_dim, net.action_dim, _config_of(net, config))
    tuned.load_state_dict(net.state_dict())
    tuned.train()
    started = time.monotonic()
    if config.finetune_steps and x.shape[0]:
        generator = torch.Generator().manual_seed(config.seed)
        optimiser = torch.optim.Adam(
            tuned.parameters(), lr=config.finetune_learning_rate, weight_decay=config.weight_decay
        )
        steps = 0
        while steps < config.finetune_steps:
            for idx in _batches(x.shape[0], config.batch, tuned.members, generator):
                loss = _loss(tuned, x[idx], y[idx])
                optimiser.zero_grad(set_to_none=True)
                loss.backward()
                optimiser.step()
                steps += 1
                if steps == config.finetune_steps:
                    break
    tuned.eval()
    return tuned, time.monotonic() - started


def _config_of(net: LatentEnsemble, config: NeuralConfig) -> NeuralConfig:
    """``config`` with the architecture ``net`` actually has (a loaded file's)."""
    from dataclasses import replace

    return replace(
        config,
        members=net.members,
        hidden=int(net.weights[0].shape[2]),
        layers=len(net.weights) - 1,
    )


class NeuralMean:
    """Planning view of an ensemble: the ``rollout_returns`` interface of ``FusedMean`` (sum of
    predicted rewards along the mean trajectory), so ``make_mean_objective`` plans on it."""

    def __init__(self, net: LatentEnsemble) -> None:
        self.net = net
        self.dtype = torch.float32
        self.latent_dim = net.latent_dim
        # terminal value of the final state (gp_dynamics.value.ValueFunction, fitted on this
        # model's own predictions as the GP snapshot's is on its means), or None
        self.value = None

    @torch.no_grad()
    def __call__(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Queries ``M x (D + K)`` -> (next states ``M x D``, rewards ``M``), the ensemble mean:
        the step ``gp_dynamics.value.fit_value`` iterates on."""
        out = self.net(x.to(self.dtype))
        return x[:, : self.latent_dim].to(self.dtype) + out[:, :-1], out[:, -1]

    @torch.no_grad()
    def rollout_returns(
        self,
        start: torch.Tensor,
        actions: torch.Tensor,
        terminal_weight: float = 0.0,
        coast_steps: int = 0,
        value_along: float = 0.0,  # FusedMean.rollout_returns
    ) -> torch.Tensor:
        m, horizon, _ = actions.shape
        state = start.to(self.dtype).reshape(1, -1).expand(m, -1)
        actions = actions.to(self.dtype)
        total = torch.zeros(m, dtype=self.dtype)
        for t in range(horizon):
            out = self.net(torch.cat([state, actions[:, t]], 1))
            total += out[:, -1]
            state = state + out[:, :-1]
            if value_along and self.value is not None and t < horizon - 1:
                total += (value_along / horizon) * self.value(state.double()).to(self.dtype)
        rest = torch.zeros(m, actions.shape[2], dtype=self.dtype)
        for _ in range(coast_steps):
            out = self.net(torch.cat([state, rest], 1))
            total += out[:, -1]
            state = state + out[:, :-1]
        if terminal_weight:
            total += terminal_weight * self.net(torch.cat([state, rest], 1))[:, -1]
        if self.value is not None:
            total += self.value(state.double()).to(self.dtype)
        return total


def save_ensemble(path: str | Path, net: LatentEnsemble, record: dict) -> None:
    """``path``: the weights file (``.pt``); the record goes beside it as ``.json``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    config = NeuralConfig(**record["config"])
    torch.save(
        {
            "state": net.state_dict(),
            "latent_dim": net.latent_dim,
            "action_dim": net.action_dim,
            "config": asdict(_config_of(net, config)),
        },
        path,
    )
    path.with_suffix(".json").write_text(json.dumps(record, indent=1))


def load_ensemble(
    path: str | Path, checkpoint_id: str | None = None
) -> tuple[LatentEnsemble, dict]:
    """The ensemble of ``path`` and its record; with ``checkpoint_id``, refuses one trained on
    another encoder's latents (its inputs would mean nothing)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no neural baseline at {path} (train one with train-neural)")
    blob = torch.load(path, weights_only=True)
    record = json.loads(path.with_suffix(".json").read_text())
    if checkpoint_id is not None and record.get("checkpoint_id") != checkpoint_id:
        raise ValueError(
            f"{path} was trained on the latents of checkpoint {record.get('checkpoint_id')}, "
            f"not {checkpoint_id}"
        )
    net = LatentEnsemble(blob["latent_dim"], blob["action_dim"], NeuralConfig(**blob["config"]))
    net.load_state_dict(blob["state"])
    net.eval()
    return net, record
