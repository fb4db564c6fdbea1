"""Episodes the running graph has just lived through, as evidence (no ROS): online growth.

The encoder publishes the normalised latent of every frame (stamped with the frame) and the sim
publishes a StepInfo per frame (effort applied after it, reward, episode end). Matched by stamp,
an episode of F frames gives the same T = F - 2 transitions as its recording would
(``recording.dataset``): (s_k, a_k, r_k, s_k+1) for k = 1 .. T, where s_k is the latent of the
frame pair [i_k-1, i_k]. Latents of another model, wrong sizes or non-finite values are dropped
and counted; truncated episodes are discarded; memory is bounded.
"""

from __future__ import annotations

from collections import Counter, OrderedDict
from dataclasses import dataclass, field

import numpy as np
import torch

MAX_LATENTS = 20_000  # latents kept for matching (~17 min at 20 Hz)
MAX_OPEN_EPISODES = 8
MAX_STEPS_PER_EPISODE = 100_000


@dataclass(frozen=True)
class LiveEpisode:
    """One complete episode: ``states``/``next_states`` T x D, ``actions`` T x K, ``rewards`` T."""

    episode: int
    task: str
    variant: str
    states: torch.Tensor
    actions: torch.Tensor
    next_states: torch.Tensor
    rewards: torch.Tensor

    @property
    def transitions(self) -> int:
        return int(self.states.shape[0])


@dataclass
class _Step:
    step: int
    stamp: int
    effort: np.ndarray
    reward: float
    end: bool


@dataclass
class _Open:
    task: str
    variant: str
    steps: dict[int, _Step] = field(default_factory=dict)
    end_step: int | None = None


class EpisodeCollector:
    """Collects complete episodes from sim steps and latents; ``take()`` returns the new ones.

    Args:
        latent_dim, action_dim: sizes the model expects.
        model_id: checkpoint id; latents of another encoder are dropped.
        task: episodes of another task are dropped.
        max_pending: complete episodes kept until taken (the oldest go first).
        rewards: read the sim's rewards; False (reward labels): they are not read, and the
            episodes carry zero rewards (a sim told not to publish them sends NaN).
    """

    def __init__(
        self,
        latent_dim: int,
        action_dim: int,
        model_id: str,
        task: str,
        max_pending: int = 50,
        rewards: bool = True,
    ) -> None:
        self.rewards = rewards
        self.latent_dim, self.action_dim = latent_dim, action_dim
        self.model_id, self.task, self.max_pending = model_id, task, max_pending
        self.counters: Counter[str] = Counter()
        self._latents: OrderedDict[int, np.ndarray] = OrderedDict()
        self._open: OrderedDict[int, _Open] = OrderedDict()
        self._done: set[int] = set()
        self._pending: list[LiveEpisode] = []

    # -- inputs -----------------------------------------------------------------------------
    def on_latent(self, stamp: int, mean, model_id: str) -> None:
        if model_id != self.model_id:
            self.counters["latents_other_model"] += 1
            return
        value = np.asarray(mean, dtype=np.float64).reshape(-1)
        if value.size != self.latent_dim or not np.isfinite(value).all():
            self.counters["latents_malformed"] += 1
            return
        self._latents[int(stamp)] = value
        while len(self._latents) > MAX_LATENTS:
            self._latents.popitem(last=False)
        self._complete_ready()

    def on_step(
        self,
        stamp: int,
        episode: int,
        step: int,
        effort,
        reward: float,
        end: bool,
        truncated: bool,
        task: str,
        variant: str,
    ) -> None:
        if episode in self._done:
            return
        if task != self.task:
            self.counters["steps_other_task"] += 1
            return
        if truncated:
            self._open.pop(episode, None)
            self._done.add(episode)
            self.counters["episodes_truncated"] += 1
            return
        effort = np.asarray(effort, dtype=np.float64).reshape(-1)
        if not self.rewards:
            reward = 0.0
        if not (0 <= step < MAX_STEPS_PER_EPISODE) or not np.isfinite(reward):
            self.counters["steps_malformed"] += 1
            return
        if not end and (effort.size != self.action_dim or not np.isfinite(effort).all()):
            self.counters["steps_malformed"] += 1
            return
        current = self._open.setdefault(episode, _Open(task, variant))
        current.steps[int(step)] = _Step(int(step), int(stamp), effort, float(reward), bool(end))
        if end:
            current.end_step = int(step)
        while len(self._open) > MAX_OPEN_EPISODES:
            self._open.popitem(last=False)
            self.counters["episodes_incomplete"] += 1
        self._complete_ready()

    # -- output -----------------------------------------------------------------------------
    def take(self) -> list[LiveEpisode]:
        """The complete episodes collected since the last call (oldest first)."""
        out, self._pending = self._pending, []
        return out

    def put_back(self, episodes: list[LiveEpisode]) -> None:
        """Return taken episodes that could not be used (a failed growth loses nothing)."""
        self._pending = list(episodes) + self._pending

    @property
    def pending(self) -> int:
        return len(self._pending)

    def _complete_ready(self) -> None:
        for episode, current in list(self._open.items()):
            built = self._build(episode, current)
            if built is None:
                continue
            del self._open[episode]
            self._done.add(episode)
            if isinstance(built, str):
                self.counters[built] += 1
                continue
            self._pending.append(built)
            self.counters["episodes_collected"] += 1
            if len(self._pending) > self.max_pending:
                self._pending.pop(0)
                self.counters["episodes_dropped_untaken"] += 1

    def _build(self, episode: int, current: _Open) -> LiveEpisode | str | None:
        """The episode, a reason it can never be built, or None while it may still complete."""
        end = current.end_step
        if end is None:
            return None
        if any(k not in current.steps for k in range(end + 1)):
            return None  # reliable topics: a missing step may still arrive
        if end < 3:
            return "episodes_too_short"
        steps = [current.steps[k] for k in range(end + 1)]
        if any(s.stamp not in self._latents for s in steps[1:]):
            return None  # the encoder's latent of the last frame comes after its StepInfo
        latents = np.stack([self._latents[s.stamp] for s in steps[1:]])  # s_1 .. s_F-1
        actions = np.stack([s.effort for s in steps[1:-1]])  # a_1 .. a_T
        rewards = np.asarray([s.reward for s in steps[1:-1]])
        return LiveEpisode(
            episode,
            current.task,
            current.variant,
            torch.from_numpy(latents[:-1]).float(),
            torch.from_numpy(actions).float(),
            torch.from_numpy(latents[1:]).float(),
            torch.from_numpy(rewards).float(),
        )
