"""The DLGPD model: encoder, decoder, transition GPs, reward GP and the latent normalisation.

Saved as a folder: ``model.safetensors`` (all tensors, loaded without pickle) and
``model.json`` (architecture, normalisation, training record). The normalisation statistics are
part of the checkpoint, so a loaded model needs no training data to encode consistently.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
from latent_encoder.checkpoint import (  # noqa: F401 (CheckpointError is re-exported)
    FORMAT,
    RECORD,
    WEIGHTS,
    CheckpointError,
    load_state,
    read_checkpoint,
    write_checkpoint,
)
from latent_encoder.networks import Decoder, Encoder, NetworkConfig
from torch import nn

from gp_dynamics.gps import RewardGP, TransitionGP, hyperparameters
from gp_dynamics.posterior import (
    MEAN_CONSTANT,
    MEAN_IDENTITY,
    GPHyper,
    GPPosterior,
    MeanSnapshot,
    snapshot,
    sparse_snapshot,
    zero_reward_snapshot,
)


class DLGPDModel(nn.Module):
    """All learned parts. ``latent_mean`` / ``latent_std`` standardise encoder means for the GPs."""

    def __init__(self, network: NetworkConfig, action_dim: int = 1) -> None:
        super().__init__()
        self.network, self.action_dim = network, action_dim
        d = network.latent_dim
        self.encoder = Encoder(network)
        self.decoder = Decoder(network)
        self.transition = TransitionGP(d, action_dim)
        self.reward = RewardGP(d, action_dim)
        self.register_buffer("latent_mean", torch.zeros(d))
        self.register_buffer("latent_std", torch.ones(d))
        self.register_buffer("minimum_reward", torch.tensor(0.0))

    @property
    def latent_dim(self) -> int:
        return self.network.latent_dim

    def normalise(self, latent: torch.Tensor) -> torch.Tensor:
        return (latent - self.latent_mean) / self.latent_std

    def denormalise(self, latent: torch.Tensor) -> torch.Tensor:
        return latent * self.latent_std + self.latent_mean

    @torch.no_grad()
    def encode_mean(self, obs: torch.Tensor, batch: int = 2048) -> torch.Tensor:
        """Normalised encoder means ``N x D`` of observations ``N x 6 x R x R``."""
        out = [self.encoder(obs[i : i + batch])[0] for i in range(0, obs.shape[0], batch)]
        return self.normalise(torch.cat(out)) if out else torch.zeros(0, self.latent_dim)

    def transition_hyper(self) -> GPHyper:
        return GPHyper(**hyperparameters(self.transition), mean=MEAN_IDENTITY)

    def reward_hyper(self) -> GPHyper:
        h = hyperparameters(self.reward)
        return GPHyper(
            **h, mean=MEAN_CONSTANT, constant=self.reward.mean_module.constant.detach().reshape(1)
        )

    # -- checkpoint -------------------------------------------------------------------------
    def save(self, folder: str | Path, record: dict) -> str:
        """Write weights and JSON record; returns the checkpoint id (hash of the weights)."""
        header = {
            "network": self.network.to_dict(),
            "action_dim": self.action_dim,
            "normalisation": {"mean": self.latent_mean.tolist(), "std": self.latent_std.tolist()},
            "minimum_reward": float(self.minimum_reward),
        }
        return write_checkpoint(folder, self, header | record)


@dataclass
class LoadedModel:
    model: DLGPDModel
    record: dict

    @property
    def checkpoint_id(self) -> str:
        return self.record["checkpoint_id"]


def load_model(folder: str | Path) -> LoadedModel:
    """Load a model folder safely (safetensors, no pickle); clear errors when it is not usable."""
    record, tensors = read_checkpoint(folder)
    family = record.get("family", "dlgpd")
    if family != "dlgpd":
        raise CheckpointError(
            f"{folder} is a {family} model; this command runs DLGPD models only so far "
            "(a d2e model runs in train-policy, evaluate, d2e and control --method policy)"
        )
    network = NetworkConfig.from_dict(record["network"])
    model = DLGPDModel(network, int(record["action_dim"]))
    load_state(model, tensors, f"{folder} does not fit the {network.name} architecture")
    model.eval()
    return LoadedModel(model, record)


class Dynamics:
    """Transition and reward posteriors of one evidence version (used by planners)."""

    def __init__(self, model: DLGPDModel, evidence, dtype: torch.dtype = torch.float32) -> None:
        x = torch.cat([evidence.states, evidence.actions], dim=1)
        self.evidence_id = evidence.evidence_id
        self.latent_dim, self.action_dim = model.latent_dim, model.action_dim
        self.transition = GPPosterior(model.transition_hyper(), x, evidence.next_states.T, dtype)
        reward_x = torch.cat([evidence.reward_states, evidence.reward_actions], dim=1)
        self.reward = GPPosterior(model.reward_hyper(), reward_x, evidence.rewards[None], dtype)

    def step(self, states: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Mean next states ``M x D`` for ``M x D`` states and ``M x K`` actions."""
        return self.transition.mean(torch.cat([states, actions], dim=1)).T

    def step_with_variance(self, states, actions) -> tuple[torch.Tensor, torch.Tensor]:
        mean, var = self.transition.mean_and_variance(torch.cat([states, actions], dim=1))
        return mean.T, var.T

    def reward_of(self, states: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Mean reward ``M`` of r(s, a)."""
        return self.reward.mean(torch.cat([states, actions], dim=1))[0]


POSTERIORS = ("sparse", "exact")


SPARSE_TOLERANCE = 1e-4


def mean_snapshots(
    model: DLGPDModel,
    evidence,
    posterior: str = "sparse",
    inducing_points: int = 384,
    tolerance: float = SPARSE_TOLERANCE,
    reward: bool = True,
) -> tuple[MeanSnapshot, MeanSnapshot]:
    """Transition and reward mean snapshots of one evidence version (what planners evaluate).
    ``reward`` False: the reward GP is not conditioned at all and its snapshot is zero
    (``reward: labels``, planning on a success model).

    "exact" factorises the full kernel matrices (O(N^3) once, O(N) per query); "sparse" keeps at
    most ``inducing_points`` per GP (projected-process mean), fewer where the residual prior
    variance of every evidence point is already below ``tolerance`` x outputscale;
    O(N * points^2) once and O(points) per query. 128 points per GP were NOT enough for the
    shipped model: its reward GP (lengthscale ~0.5) then misled CEM into the hold-at-160-degree
    trap in 2 of 3 trials; the tolerance 1e-4 picks ~260 reward and ~140-180 transition points.
    """
    if posterior not in POSTERIORS:
        raise ValueError(f"posterior must be one of {POSTERIORS}, got {posterior!r}")

    def conditioned(hyper, inputs, targets):
        if posterior == "exact":
            return snapshot(GPPosterior(hyper, inputs, targets))
        return sparse_snapshot(hyper, inputs, targets, inducing_points, tolerance)

    x = torch.cat([evidence.states, evidence.actions], dim=1)
    transition = conditioned(model.transition_hyper(), x, evidence.next_states.T)
    if not reward:
        return transition, zero_reward_snapshot(x.shape[1])
    reward_x = torch.cat([evidence.reward_states, evidence.reward_actions], dim=1)
    return transition, conditioned(model.reward_hyper(), reward_x, evidence.rewards[None])
