"""Evidence: encoded rollouts (S, A, S', R) the GPs are conditioned on at run time."""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field, replace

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
    # (variant, transitions) of each rollout of the transition set, oldest first (for growth)
    segments: tuple[tuple[str, int], ...] = ()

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
        segments=tuple((v, int(transition.actions.shape[1])) for v in transition.variants),
    )


def without_rewards(evidence: Evidence) -> Evidence:
    """The evidence with its reward targets zeroed (a new id): planning on learned success
    (``reward: labels``) uses no dense reward, and the reward GP is then never evaluated."""
    zero = torch.zeros_like(evidence.rewards)
    parts = (
        evidence.states,
        evidence.actions,
        evidence.next_states,
        evidence.reward_states,
        evidence.reward_actions,
        zero,
    )
    return replace(
        evidence, rewards=zero, evidence_id=_digest(*parts, extra=evidence.checkpoint_id)
    )


def grown(
    current: Evidence,
    parts: list[Evidence],
    max_transitions: int,
    checkpoint_id: str,
) -> tuple[Evidence, int]:
    """``current`` followed by ``parts``, then the oldest transitions dropped while there are
    more than ``max_transitions`` (0 = no limit); returns the evidence and how many transitions
    were dropped from the transition set. Each GP's set is bounded on its own."""
    cat = [
        torch.cat([getattr(e, name) for e in (current, *parts)])
        for name in (
            "states",
            "actions",
            "next_states",
            "reward_states",
            "reward_actions",
            "rewards",
        )
    ]
    evicted = max(0, cat[0].shape[0] - max_transitions) if max_transitions else 0
    reward_evicted = max(0, cat[3].shape[0] - max_transitions) if max_transitions else 0
    cat = [t[evicted:] for t in cat[:3]] + [t[reward_evicted:] for t in cat[3:]]
    segments = [seg for e in (current, *parts) for seg in e.segments]
    drop = evicted
    while segments and drop >= segments[0][1]:
        drop -= segments.pop(0)[1]
    if segments and drop:
        segments[0] = (segments[0][0], segments[0][1] - drop)
    return (
        Evidence(
            *cat,
            evidence_id=_digest(*cat, extra=checkpoint_id),
            sources=tuple(dict.fromkeys(s for e in (current, *parts) for s in e.sources)),
            rollouts=len(segments),
            checkpoint_id=checkpoint_id,
            variants=tuple(sorted({v for v, _ in segments})),
            segments=tuple(segments),
        ),
        evicted,
    )


def live_evidence(episode, checkpoint_id: str, latent_dim: int, action_dim: int) -> Evidence:
    """Evidence of one episode the graph lived through (``gp_dynamics.live.LiveEpisode``)."""
    s, a, s2, r = episode.states, episode.actions, episode.next_states, episode.rewards
    if s.shape[1:] != (latent_dim,) or a.shape[1:] != (action_dim,) or s2.shape != s.shape:
        raise ValueError(
            f"live episode {episode.episode}: states {tuple(s.shape)}, actions {tuple(a.shape)}; "
            f"the model needs T x {latent_dim} and T x {action_dim}"
        )
    return Evidence(
        states=s,
        actions=a,
        next_states=s2,
        reward_states=s,
        reward_actions=a,
        rewards=r,
        evidence_id=_digest(s, a, s2, r, extra=checkpoint_id),
        sources=("live",),
        rollouts=1,
        checkpoint_id=checkpoint_id,
        variants=(episode.variant,),
        segments=((episode.variant, episode.transitions),),
    )


_TENSORS = ("states", "actions", "next_states", "reward_states", "reward_actions", "rewards")


def save_evidence(evidence: Evidence, path: str) -> str:
    """Write the evidence (tensors and bookkeeping) to a safetensors file atomically."""
    from safetensors.torch import save_file

    meta = {
        "evidence_id": evidence.evidence_id,
        "checkpoint_id": evidence.checkpoint_id,
        "rollouts": str(evidence.rollouts),
        "sources": json.dumps(list(evidence.sources)),
        "variants": json.dumps(list(evidence.variants)),
        "segments": json.dumps([list(s) for s in evidence.segments]),
    }
    tmp = path + ".tmp"
    save_file({k: getattr(evidence, k).contiguous() for k in _TENSORS}, tmp, metadata=meta)
    os.replace(tmp, path)
    return path


def load_evidence(path: str) -> Evidence:
    """Read what ``save_evidence`` wrote; ValueError when the file is not such evidence."""
    from safetensors import safe_open

    with safe_open(path, framework="pt") as f:
        meta = f.metadata() or {}
        tensors = {k: f.get_tensor(k) for k in _TENSORS}
    try:
        return Evidence(
            **tensors,
            evidence_id=meta["evidence_id"],
            sources=tuple(json.loads(meta["sources"])),
            rollouts=int(meta["rollouts"]),
            checkpoint_id=meta["checkpoint_id"],
            variants=tuple(json.loads(meta["variants"])),
            segments=tuple((str(v), int(n)) for v, n in json.loads(meta["segments"])),
        )
    except (KeyError, ValueError, TypeError) as exc:
        raise ValueError(f"{path} is not saved evidence: {exc}") from None
