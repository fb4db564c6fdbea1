"""The pendulum's ROS-free environment with scalar accessors: ``TaskEnv("pendulum")``.

Everything (model, reset distributions, the gym velocity clip, reward, rendering) lives in the
task layer (``sim_bridge.tasks``); this keeps the pendulum's (theta, theta_dot) / one-effort
API for the code and tests written against it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim_bridge import pendulum
from sim_bridge.tasks import TaskEnv, get_task, sanitize_action


@dataclass(frozen=True)
class StepResult:
    """What one step did: the sanitised effort applied and the reward of the pre-step state."""

    effort: float
    reward: float


def sanitize_effort(command: np.ndarray | list[float]) -> tuple[float, str]:
    """The pendulum's ``tasks.sanitize_action``: one finite effort within +-2 N m and what
    was wrong with the command ("", "length", "nonfinite" or "clipped")."""
    action, problem = sanitize_action(command, get_task(pendulum.TASK_NAME))
    return float(action[0]), problem


class PendulumEnv(TaskEnv):
    """The pendulum of ``pendulum.mjcf`` with gym's velocity clip and reward.

    Args:
        variant: name of a ``pendulum.VARIANTS`` entry.
        image_size: square camera resolution in pixels.
        seed: seed of the initial-state sampler.
    """

    def __init__(self, variant: str = "standard", image_size: int = 64, seed: int = 0) -> None:
        super().__init__(pendulum.TASK_NAME, variant, image_size, seed)

    def pole_angle(self) -> float:
        return float(self.data.qpos[0])

    def angular_velocity(self) -> float:
        return float(self.data.qvel[0])

    def state(self) -> tuple[float, float]:
        return self.pole_angle(), self.angular_velocity()

    def set_state(self, theta: float, theta_dot: float) -> None:
        if abs(theta_dot) > pendulum.MAX_SPEED:  # NaN passes here and is refused below
            raise ValueError(f"theta_dot must be within +-{pendulum.MAX_SPEED}, got {theta_dot}")
        self._set_state([theta], [theta_dot])

    def reset(self, initial: str | tuple[float, float] = "random") -> tuple[float, float]:
        """Start an episode: "random" (theta ~ U(-pi, pi), theta_dot ~ U(-8, 8): exploration),
        "swingup" (theta = pi +- 0.05, theta_dot = +-0.05: control trials), "goal" (theta =
        0 +- 0.1, theta_dot = +-0.5: near the solved state, for goal images) or a state."""
        if not isinstance(initial, str):
            self.set_state(*(float(x) for x in initial))
            return self.state()
        super().reset(initial)
        return self.state()

    def step(self, effort: float) -> StepResult:
        """Apply ``effort`` (already sanitised, within the torque limit) for one dt."""
        result = super().step(np.array([float(effort)]))
        return StepResult(effort=float(result.ctrl[0]), reward=result.reward)
