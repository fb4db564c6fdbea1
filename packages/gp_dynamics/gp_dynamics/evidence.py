"""Evidence: encoded rollouts (S, A, S', R) the GPs are conditioned on at run time."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

import torch

from gp_dynamics.data import Rollouts
from gp_dynamics.model import DLGPDModel


@dataclass(frozen=True)
class Evidence:
    """Normalised encoder means. Transition set: states/actions -> next_states (``N x D``,
    ``N x K``, ``N x D``). Reward set: reward_states/reward_actions -> rewards (``N' x ...``).
    """

    states: torch.Tensor
    actions: torch.Tensor
    next_states: torch.Tensor
    reward_states: torch.Tensor
    reward_actions: torch.Tensor
    rewards: torch.Tensor
    evidence_id: str
    sources: tuple[str, ...] = ()
    rollouts: int = 0
    checkpoint_id: str = ""
    variants: tuple[str, ...] = field(default_factory=tuple)

    @property
    def transitions(self) -> int:
        return int(self.states.shape[0])


def encode_rollouts(model: DLGPDModel, rollouts: Rollouts) -> tuple[torch.Tensor, ...]:
    """(S, A, S', R) from every transition of ``rollouts`` with encoder means."""
    obs = rollouts.observations(slice(None))  # E x (T+1) x 6 x R x R
    e, t1 = obs.shape[:2]
    latent = model.encode_mean(obs.reshape(e * t1, *obs.shape[2:])).reshape(e, t1, -1)
    states = latent[:, :-1].reshape(-1, latent.shape[-1])
    next_states = latent[:, 1:].reshape(-1, latent.shape[-1])
    actions = rollouts.actions.reshape(-1, rollouts.actions.shape[-1])
    rewards = rollouts.rewards.reshape(-1)
    return states, actions, next_states, rewards


def _digest(*tensors: torch.Tensor, extra: str = "") -> str:
    h = hashlib.sha256(extra.encode())
    for t in tensors:
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:12]


def build_evidence(
    model: DLGPDModel,
    transition: Rollouts,
    reward: Rollouts | None = None,
    checkpoint_id: str = "",
) -> Evidence:
    """Evidence for both GPs; the reward GP uses ``reward`` rollouts when given (else the same)."""
    s, a, s2, r = encode_rollouts(model, transition)
    rs, ra, rr = (
        (s, a, r)
        if reward is None
        else (lambda x: (x[0], x[1], x[3]))(encode_rollouts(model, reward))
    )
    sources = tuple(transition.sources) + (() if reward is None else tuple(reward.sources))
    return Evidence(
        states=s,
        actions=a,
        next_states=s2,
        reward_states=rs,
        reward_actions=ra,
        rewards=rr,
        evidence_id=_digest(s, a, s2, rs, ra, rr, extra=checkpoint_id),
        sources=sources,
        rollouts=transition.episodes,
        checkpoint_id=checkpoint_id,
        variants=tuple(sorted(set(transition.variants))),
    )
