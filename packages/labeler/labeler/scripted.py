"""A scripted labeller that stands in for a person (experiments, CI), ROS-free.

It watches the ground truth (``joint_states``: angle and angular velocity) and presses "solved"
when the pendulum is up and nearly still: ``|wrap(theta)| <= angle`` and ``|theta_dot| <=
velocity`` (defaults 0.3 rad = 17 degrees and 1.5 rad/s; a trial that ends in the evaluation's
success band, reward > -1 over its last 25 steps, is inside it). Like a person it reacts late
(``delay`` seconds after seeing it) and sometimes gets it wrong: each label it sends is flipped
with probability ``flip_rate`` (seeded). In ``episode`` mode it presses "solved" when the
pendulum first gets up, and - as a person watching does - "failed" when it falls again (more
than ``fall`` = 1 rad from upright), "solved" when it is back up, and so on: the episode's label
is what it saw last, so the last frames of an episode that fell are not labelled solved. In
``frame`` mode it presses on every solved frame. Its clock is the sim's (frame
stamps), so its delay means the same in a lockstep recording as in a live 20 Hz run; a press
due after its episode ended is dropped, as a person's would be.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from labeler.core import FAILED, SOLVED, Label, Labeler
from sim_bridge.pendulum import angle_normalize


@dataclass(frozen=True)
class ScriptedConfig:
    angle: float = 0.3
    velocity: float = 1.5
    delay: float = 0.2
    flip_rate: float = 0.0
    seed: int = 0
    fall: float = 1.0

    def __post_init__(self) -> None:
        if not (self.angle > 0 and self.velocity > 0):
            raise ValueError("angle and velocity thresholds must be > 0")
        if not self.fall > self.angle:
            raise ValueError(f"fall must be > angle ({self.angle} rad), got {self.fall}")
        if self.delay < 0:
            raise ValueError(f"delay must be >= 0 s, got {self.delay}")
        if not 0.0 <= self.flip_rate <= 1.0:
            raise ValueError(f"flip_rate must be in [0, 1], got {self.flip_rate}")


# The stand-in person of the SOLAR experiments (issue 9: 0.2 s to react, one label in ten
# flipped) and SOLAR's rule (episode mode: the last frames of each episode labelled by whether
# it was solved): `dlgpd improve` and `dlgpd control --labeller scripted` default to them. In
# frame mode the loop's own labels (about 80 per controlled episode, the frames nobody pressed
# for counted failed) outweighed the starting ones and its success models got worse (README).
EXPERIMENT = ScriptedConfig(delay=0.2, flip_rate=0.1)
EXPERIMENT_MODE = "episode"


def _from_upright(theta: float) -> float:
    return abs(float(angle_normalize(theta)))


def is_solved(theta: float, theta_dot: float, config: ScriptedConfig) -> bool:
    return _from_upright(theta) <= config.angle and abs(theta_dot) <= config.velocity


class ScriptedJudge:
    """Turns ground-truth states into delayed presses and flips labels at the configured rate."""

    def __init__(self, config: ScriptedConfig, mode: str) -> None:
        self.config, self.mode = config, mode
        self._rng = np.random.default_rng(config.seed)
        # (press time in s, its episode, SOLVED or FAILED)
        self._scheduled: list[tuple[float, int, str]] = []
        self.late = 0  # presses that came after their episode had ended (dropped)
        self._episode: int | None = None  # episode mode: the one watched, and whether the
        self._up = False  # last press for it said solved
        self.flipped = 0

    def on_state(self, episode: int | None, theta: float, theta_dot: float, now: float) -> None:
        if episode is None:
            return
        solved = is_solved(theta, theta_dot, self.config)
        if self.mode == "episode":
            if self._episode != episode:
                self._episode, self._up = episode, False
            if solved and not self._up:
                self._up = True
                self._scheduled.append((now + self.config.delay, episode, SOLVED))
            elif self._up and _from_upright(theta) > self.config.fall:  # it fell again
                self._up = False
                self._scheduled.append((now + self.config.delay, episode, FAILED))
        elif solved:
            self._scheduled.append((now + self.config.delay, episode, SOLVED))

    def due(self, now: float, episode: int | None) -> list[tuple[str, float]]:
        """The presses (kind, press time) whose reaction time has come, for ``episode`` (the
        one in progress); a press meant for an episode that has ended is dropped and counted
        in ``late``."""
        ready = [p for p in self._scheduled if p[0] <= now]
        self._scheduled = [p for p in self._scheduled if p[0] > now]
        self.late += sum(1 for _, e, _ in ready if e != episode)
        return [(kind, t) for t, e, kind in ready if e == episode]

    def flip(self, labels: list[Label]) -> list[Label]:
        out = []
        for label in labels:
            if self._rng.random() < self.config.flip_rate:
                label = Label(label.stamp_ns, 1 - label.label, label.episode)
                self.flipped += 1
            out.append(label)
        return out


def replay_episode(
    states, dt: float, episode: int, judge: ScriptedJudge, labeler: Labeler
) -> list[Label]:
    """The labels the scripted labeller node sends for one episode whose frame k showed
    ``states[k]`` = (theta, theta_dot) at sim time k * dt (offline runs such as `dlgpd
    improve`): the same judge and ``Labeler`` in the node's order - presses that are due when a
    frame's ``sim/step`` arrives first, then the frame, then its ground truth - and the same
    flips. Frame k's label carries stamp k * dt in nanoseconds."""
    labels: list[Label] = []
    last = len(states) - 1
    for k, (theta, theta_dot) in enumerate(states):
        now = k * dt
        for kind, at in judge.due(now, labeler.episode):
            labeler.press(kind, at)
        labeler.on_step(episode, k, round(now * 1e9), k == last, now)
        judge.on_state(labeler.episode, float(theta), float(theta_dot), now)
        labels += judge.flip(labeler.take())
    judge.due(math.inf, None)  # presses still pending belong to an ended episode: late
    labeler.flush(last * dt + labeler.config.window + 1.0)
    labels += judge.flip(labeler.take())
    return labels
