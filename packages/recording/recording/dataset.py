"""Bag -> rollout dataset, rebuilt from the bag alone (DESIGN.md, data contract).

Frames are matched to ``sim/step`` by header stamp, episodes split on the episode id. An
episode of F frames i_0 .. i_{F-1} gives F-1 two-frame observations o_k = [i_{k-1}, i_k]
(k = 1 .. F-1) and T = F-2 transitions (o_k, a_k, r_k, o_{k+1}), k = 1 .. T. The action a_0
applied between i_0 and i_1 has no observation before it; it is kept as ``first_action``.
"""

from __future__ import annotations

from collections import Counter, defaultdict
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from recording.bag import BagError, FileReport, read_messages, topic_specs
from recording.types import typestore

IMAGE_TOPIC = "camera/image_raw"
STEP_TOPIC = "sim/step"
JOINT_TOPIC = "joint_states"
LABEL_TOPIC = "labeler/sparse_reward"
UNLABELLED = -1
REQUIRED = (IMAGE_TOPIC, STEP_TOPIC)


@dataclass(frozen=True)
class Episode:
    """One complete episode.

    Attributes:
        frames: uint8 ``(T+2) x H x W x 3`` RGB frames i_0 .. i_{T+1}.
        actions: float64 ``T x K``, a_1 .. a_T (the efforts the controller sent).
        rewards: float64 ``T``, r(s_k, a_k) for k = 1 .. T.
        states: float64 ``(T+2) x 2J`` ground truth from ``joint_states``: the J joints'
            positions, then their velocities (the pendulum: [theta, theta_dot]; evaluation and
            plots only), or None when the bag has no joint_states.
        stamps: int64 ``T+2`` sim time of each frame in ns.
        first_action: float64 ``K``, a_0.
        labels: int8 ``T+2``, the sparse success label of each frame from
            ``labeler/sparse_reward`` (1 solved, 0 failed, -1 unlabelled; the newest label of a
            frame counts), or None when the bag has no label topic.
    """

    bag: str
    episode: int
    task: str
    variant: str
    frames: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    states: np.ndarray | None
    stamps: np.ndarray
    first_action: np.ndarray
    labels: np.ndarray | None = None

    @property
    def transitions(self) -> int:
        return int(self.actions.shape[0])


@dataclass
class Dataset:
    episodes: list[Episode] = field(default_factory=list)
    skipped: Counter[str] = field(default_factory=Counter)
    # .mcap files read without their footer: a bag still being recorded, or a killed recorder's
    # (their complete chunks are read; ``dlgpd bag recover`` repairs them)
    unfinished: list[str] = field(default_factory=list)

    @property
    def transitions(self) -> int:
        return sum(e.transitions for e in self.episodes)


def _stamp_ns(header) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def _resolve(names: set[str], suffix: str, namespace: str | None) -> str | None:
    if namespace is not None:
        full = "/" + "/".join(p for p in (namespace.strip("/"), suffix) if p)
        return full if full in names else None
    matches = sorted(n for n in names if n == "/" + suffix or n.endswith("/" + suffix))
    if len(matches) > 1:
        raise BagError(f"bag holds several {suffix} topics {matches}; pass the graph namespace")
    return matches[0] if matches else None


def _image(msg) -> np.ndarray:
    if msg.encoding != "rgb8":
        raise ValueError(f"expected rgb8 frames, found encoding {msg.encoding!r}")
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.asarray(msg.data, dtype=np.uint8)
    if step < 3 * w or data.size != h * step:
        raise ValueError(f"image of {data.size} bytes does not fit {h}x{w} with step {step}")
    return data.reshape(h, step)[:, : 3 * w].reshape(h, w, 3)


def load_episodes(path: str | Path, namespace: str | None = None) -> Dataset:
    """Extract every complete episode of a bag.

    Raises:
        BagError: the bag is missing or unreadable, or lacks a required topic (named).
    """
    names = {s.name for s in topic_specs(path)}
    topics = {}
    for suffix in REQUIRED:
        full = _resolve(names, suffix, namespace)
        if full is None:
            raise BagError(
                f"bag {path} has no {suffix} topic (found: {sorted(names)}); "
                f"record {suffix} to build a dataset"
            )
        topics[suffix] = full
    joints = _resolve(names, JOINT_TOPIC, namespace)
    label_topic = _resolve(names, LABEL_TOPIC, namespace)
    labels: dict[int, int] = {}
    store = typestore()
    frames: dict[int, np.ndarray] = {}
    states: dict[int, tuple[float, float]] = {}
    steps: dict[int, list] = defaultdict(list)
    dataset = Dataset()
    ambiguous: set[int] = set()
    wanted = set(topics.values()) | {t for t in (joints, label_topic) if t}
    reports: list[FileReport] = []
    for m in read_messages(path, topics=wanted, reports=reports):
        try:
            msg = store.deserialize_cdr(m.data, m.msgtype)
        except Exception:  # noqa: BLE001 (a damaged message is skipped and counted)
            dataset.skipped["undecodable_messages"] += 1
            continue
        if m.topic == topics[IMAGE_TOPIC]:
            try:
                image = _image(msg)
            except ValueError:
                dataset.skipped["malformed_frames"] += 1
                continue
            t = _stamp_ns(msg.header)
            if t in frames:
                # a lockstep sim publishes a frame again when no command answered it: the
                # same pixels, harmless; different pixels under one stamp are ambiguous
                if np.array_equal(frames[t], image):
                    dataset.skipped["repeated_frames"] += 1
                    continue
                ambiguous.add(t)
            frames[t] = image
        elif m.topic == topics[STEP_TOPIC]:
            steps[int(msg.episode)].append(msg)
        elif m.topic == joints and len(msg.position) and len(msg.position) == len(msg.velocity):
            # every joint: positions, then velocities (the pendulum: theta, theta_dot)
            states[_stamp_ns(msg.header)] = (*map(float, msg.position), *map(float, msg.velocity))
        elif m.topic == label_topic:
            if int(msg.label) not in (0, 1):
                dataset.skipped["malformed_labels"] += 1
                continue
            labels[_stamp_ns(msg.header)] = int(msg.label)
    for episode_id in sorted(steps):
        stamps = {_stamp_ns(s.header) for s in steps[episode_id]}
        if stamps & ambiguous:
            dataset.skipped["duplicate_frame_stamps"] += 1
            continue
        episode = _assemble(str(path), episode_id, steps[episode_id], frames, states, joints)
        if isinstance(episode, str):
            dataset.skipped[episode] += 1
        else:
            if label_topic:
                marks = [labels.pop(int(t), UNLABELLED) for t in episode.stamps]
                episode = replace(episode, labels=np.asarray(marks, dtype=np.int8))
            dataset.episodes.append(episode)
    if labels:  # labels of frames outside every complete episode
        dataset.skipped["labels_without_frame"] += len(labels)
    dataset.unfinished = [r.path for r in reports if not r.complete]
    return dataset


def _assemble(bag, episode_id, infos, frames, states, joints) -> Episode | str:
    """Build one episode, or return why it is incomplete."""
    infos = sorted(infos, key=lambda s: int(s.step))
    if not infos[-1].episode_end:
        return "episode_without_end"
    if infos[-1].truncated:
        return "truncated_episode"
    if [int(s.step) for s in infos] != list(range(len(infos))):
        return "missing_steps"
    if len(infos) < 3:
        return "too_short"
    stamps = [_stamp_ns(s.header) for s in infos]
    if any(t not in frames for t in stamps):
        return "missing_frames"
    if joints and any(t not in states for t in stamps):
        return "missing_joint_states"
    efforts = [np.asarray(s.effort, dtype=np.float64) for s in infos[:-1]]
    if len({e.shape for e in efforts}) != 1 or efforts[0].size == 0:
        return "inconsistent_efforts"
    return Episode(
        bag=bag,
        episode=episode_id,
        task=infos[0].task,
        variant=infos[0].variant,
        frames=np.stack([frames[t] for t in stamps]),
        actions=np.stack(efforts[1:]),
        rewards=np.asarray([s.reward for s in infos[1:-1]], dtype=np.float64),
        states=np.asarray([states[t] for t in stamps]) if joints else None,
        stamps=np.asarray(stamps, dtype=np.int64),
        first_action=efforts[0],
    )
