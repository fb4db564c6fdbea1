"""Rollouts from bags as tensors: downsampled frames, actions, rewards, ground-truth states."""

from __future__ import annotations

import hashlib
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from latent_encoder.preprocess import frames_to_tensor

from recording.bag import BagError
from recording.dataset import Episode, load_episodes


@dataclass
class Rollouts:
    """E rollouts of T transitions (whole exploration episodes, or windows of longer ones).

    frames ``E x (T+2) x 3 x R x R`` float32 in [0, 1]; actions ``E x T x K``; rewards ``E x T``;
    states ``E x (T+2) x 2J`` ground truth, joint positions then velocities (NaN when the bag
    had no joint_states).
    """

    frames: torch.Tensor
    actions: torch.Tensor
    rewards: torch.Tensor
    states: torch.Tensor
    variants: list[str]
    sources: list[str]
    dropped: dict = field(default_factory=dict)  # what windowing and the bags left out
    source_episodes: int = 0  # recorded episodes the rollouts were cut from
    unfinished: list[str] = field(default_factory=list)  # .mcap files read without footer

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
            self.dropped,
            self.source_episodes,
            self.unfinished,
        )


def unfinished_note(rollouts: Rollouts) -> str:
    """What to tell a user whose rollouts came partly from files without an MCAP footer ("" if
    none did): one note for every command and node that reads bags."""
    if not rollouts.unfinished:
        return ""
    return (
        f"{len(rollouts.unfinished)} file(s) have no MCAP footer "
        f"({', '.join(rollouts.unfinished)}): a bag still being recorded, or one whose recorder "
        "was killed; only the complete episodes they hold so far are used (`dlgpd bag recover "
        "BAG` repairs a killed recorder's bag; wait for a recording to finish)"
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


WINDOW = 28  # transitions per training/evidence rollout: the paper's random rollouts (30 frames)


def episode_windows(episode: Episode, window: int) -> list[slice]:
    """Frame slices of the non-overlapping ``window``-transition pieces of an episode.

    An episode of T transitions has frames i_0 .. i_{T+1}; piece k holds frames
    [k w, k w + w + 2), i.e. transitions k w + 1 .. k w + w. Consecutive pieces share two
    frames, so every transition of the first ``w * (T // w)`` is used exactly once; the last
    ``T mod w`` transitions are dropped (counted by ``from_episodes``).
    """
    return [
        slice(k * window, k * window + window + 2) for k in range(episode.transitions // window)
    ]


def from_episodes(
    episodes: list[Episode], resolution: int, sources: list[str], window: int = WINDOW
) -> Rollouts:
    """Rollouts of ``window`` transitions cut from episodes of any length (see episode_windows).

    Exploration episodes of exactly ``window`` transitions are used whole; a 149-transition
    control episode gives 5 rollouts (9 transitions dropped); episodes shorter than ``window``
    are skipped. What was dropped is in ``Rollouts.dropped``.
    """
    if window < 1:
        raise ValueError(f"window must be >= 1 transition, got {window}")
    if not episodes:
        raise BagError(f"no complete episodes in {sources}")
    frames, actions, rewards, states, variants = [], [], [], [], []
    dropped: dict[str, int] = {"short_episodes": 0, "remainder_transitions": 0}
    width = next((e.states.shape[1] for e in episodes if e.states is not None), 2)
    for e in episodes:
        pieces = episode_windows(e, window)
        if not pieces:
            dropped["short_episodes"] += 1
            continue
        dropped["remainder_transitions"] += e.transitions - window * len(pieces)
        tensor = frames_to_tensor(e.frames, resolution)
        truth = e.states if e.states is not None else np.full((e.frames.shape[0], width), np.nan)
        for piece in pieces:
            acts = slice(piece.start, piece.start + window)
            frames.append(tensor[piece])
            actions.append(torch.from_numpy(e.actions[acts]).float())
            rewards.append(torch.from_numpy(e.rewards[acts]).float())
            states.append(torch.from_numpy(truth[piece]).double())
            variants.append(e.variant)
    if not frames:
        raise BagError(
            f"no episode in {sources} has {window} transitions ({dropped['short_episodes']} "
            "shorter ones); record longer episodes or lower the window"
        )
    if len({a.shape[-1] for a in actions}) != 1:
        raise BagError(f"episodes with different action sizes in {sources}")
    if len({s.shape[-1] for s in states}) != 1:
        raise BagError(f"episodes with different joint counts in {sources}")
    return Rollouts(
        torch.stack(frames),
        torch.stack(actions),
        torch.stack(rewards),
        torch.stack(states),
        variants,
        sources,
        dropped,
        len(episodes),
    )


def load_rollouts(
    bags: list[str | Path],
    resolution: int,
    max_rollouts: int = 0,
    task: str = "pendulum",
    window: int = WINDOW,
) -> Rollouts:
    """Rollouts of ``window`` transitions from the complete episodes of ``bags`` (in order), at
    most ``max_rollouts`` of them (0 = all). Exploration, control and labelled bags all work.

    ``dropped`` adds to the windowing's counts what the bags left out (incomplete episodes and
    damaged messages, by reason; not repeated frames, which are copies of kept ones), and
    ``unfinished`` names the files read without their footer (a bag still being recorded holds
    only its complete episodes so far)."""
    episodes: list[Episode] = []
    pieces = 0
    skipped: Counter[str] = Counter()
    unfinished: list[str] = []
    for bag in bags:
        data = load_episodes(bag)
        for e in data.episodes:
            if e.task != task:
                raise BagError(f"bag {bag} holds task {e.task!r}, expected {task!r}")
        episodes.extend(data.episodes)
        skipped.update(data.skipped)
        unfinished.extend(data.unfinished)
        pieces += sum(e.transitions // window for e in data.episodes)
        if max_rollouts and pieces >= max_rollouts:
            break
    rollouts = from_episodes(episodes, resolution, [str(b) for b in bags], window)
    del skipped["repeated_frames"]  # a lockstep sim's re-sent frame: a copy of one kept
    rollouts.dropped.update(sorted((k, v) for k, v in skipped.items() if v))
    if unfinished:
        rollouts.dropped["files_without_footer"] = len(unfinished)
    rollouts.unfinished = unfinished
    if max_rollouts and rollouts.episodes > max_rollouts:
        return rollouts.subset(list(range(max_rollouts)))
    return rollouts


def select_rollouts(rollouts: Rollouts, count: int, seed: int = -1) -> Rollouts:
    """``count`` episodes (0 = all): the first ones for ``seed`` < 0, else a seeded random draw."""
    if not count or count >= rollouts.episodes:
        return rollouts
    if seed < 0:
        return rollouts.subset(list(range(count)))
    order = torch.randperm(rollouts.episodes, generator=torch.Generator().manual_seed(seed))
    return rollouts.subset(order[:count].tolist())
