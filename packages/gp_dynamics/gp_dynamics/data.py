"""Rollouts from bags as tensors: downsampled frames, actions, rewards, ground-truth states."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from latent_encoder.preprocess import frames_to_tensor

from recording.bag import BagError
from recording.dataset import Episode, load_episodes


@dataclass
class Rollouts:
    """E episodes of T transitions.

    frames ``E x (T+2) x 3 x R x R`` float32 in [0, 1]; actions ``E x T x K``; rewards ``E x T``;
    states ``E x (T+2) x 2`` ground truth (NaN when the bag had no joint_states).
    """

    frames: torch.Tensor
    actions: torch.Tensor
    rewards: torch.Tensor
    states: torch.Tensor
    variants: list[str]
    sources: list[str]

    @property
    def episodes(self) -> int:
        return int(self.frames.shape[0])

    @property
    def transitions(self) -> int:
        return int(self.actions.shape[0] * self.actions.shape[1])

    def observations(self, index: int | slice | torch.Tensor) -> torch.Tensor:
        """Two-frame observations ``E' x (T+1) x 6 x R x R`` of the selected episodes."""
        f = self.frames[index]
        if f.ndim == 4:
            f = f[None]
        return torch.cat([f[:, :-1], f[:, 1:]], dim=2)

    def subset(self, index) -> Rollouts:
        idx = torch.as_tensor(index, dtype=torch.long)
        return Rollouts(
            self.frames[idx],
            self.actions[idx],
            self.rewards[idx],
            self.states[idx],
            [self.variants[i] for i in idx.tolist()],
            self.sources,
        )


def bag_digest(path: str | Path) -> str:
    """sha256 over the bag's .mcap files (name + content), for training records."""
    h = hashlib.sha256()
    for f in sorted(Path(path).glob("*.mcap")):
        h.update(f.name.encode())
        with open(f, "rb") as stream:
            for block in iter(lambda: stream.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()


def from_episodes(episodes: list[Episode], resolution: int, sources: list[str]) -> Rollouts:
    if not episodes:
        raise BagError(f"no complete episodes in {sources}")
    lengths = {e.transitions for e in episodes}
    if len(lengths) != 1:
        raise BagError(f"episodes of different lengths {sorted(lengths)} in {sources}")
    frames = torch.stack([frames_to_tensor(e.frames, resolution) for e in episodes])
    actions = torch.from_numpy(np.stack([e.actions for e in episodes])).float()
    rewards = torch.from_numpy(np.stack([e.rewards for e in episodes])).float()
    nan = np.full((episodes[0].frames.shape[0], 2), np.nan)
    states = torch.from_numpy(
        np.stack([e.states if e.states is not None else nan for e in episodes])
    ).double()
    return Rollouts(frames, actions, rewards, states, [e.variant for e in episodes], sources)


def load_rollouts(
    bags: list[str | Path],
    resolution: int,
    max_rollouts: int = 0,
    task: str = "pendulum",
) -> Rollouts:
    """Complete episodes of ``bags`` (in order), at most ``max_rollouts`` (0 = all)."""
    episodes: list[Episode] = []
    for bag in bags:
        data = load_episodes(bag)
        for e in data.episodes:
            if e.task != task:
                raise BagError(f"bag {bag} holds task {e.task!r}, expected {task!r}")
        episodes.extend(data.episodes)
        if max_rollouts and len(episodes) >= max_rollouts:
            break
    if max_rollouts:
        episodes = episodes[:max_rollouts]
    return from_episodes(episodes, resolution, [str(b) for b in bags])


def select_rollouts(rollouts: Rollouts, count: int, seed: int = -1) -> Rollouts:
    """``count`` episodes (0 = all): the first ones for ``seed`` < 0, else a seeded random draw."""
    if not count or count >= rollouts.episodes:
        return rollouts
    if seed < 0:
        return rollouts.subset(list(range(count)))
    order = torch.randperm(rollouts.episodes, generator=torch.Generator().manual_seed(seed))
    return rollouts.subset(order[:count].tolist())
