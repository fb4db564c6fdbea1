"""ROS-free pendulum environment: reset / step / render on a MuJoCo model."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np

from sim_bridge import pendulum
from sim_bridge.pendulum import Variant

os.environ.setdefault("MUJOCO_GL", "egl")
import mujoco  # noqa: E402  (MUJOCO_GL must be set before the import)


@dataclass(frozen=True)
class StepResult:
    """What one step did: the sanitised effort applied and the reward of the pre-step state."""

    effort: float
    reward: float


def sanitize_effort(command: np.ndarray | list[float], action_dim: int = 1) -> tuple[float, str]:
    """Turn a raw command into a finite, in-range effort.

    Returns the effort (before the variant's sign flip) and what was wrong with the command:
    "" (fine), "length" (wrong length -> 0), "nonfinite" (NaN/inf -> 0) or "clipped".
    """
    values = np.asarray(command, dtype=np.float64).reshape(-1)
    if values.shape[0] != action_dim:
        return 0.0, "length"
    value = float(values[0])
    if not math.isfinite(value):
        return 0.0, "nonfinite"
    if abs(value) > pendulum.MAX_TORQUE:
        return float(np.clip(value, -pendulum.MAX_TORQUE, pendulum.MAX_TORQUE)), "clipped"
    return value, ""


class PendulumEnv:
    """The pendulum of ``pendulum.mjcf`` with gym's velocity clip and reward.

    Args:
        variant: name of a ``pendulum.VARIANTS`` entry.
        image_size: square camera resolution in pixels.
        seed: seed of the initial-state sampler.
    """

    def __init__(self, variant: str = "standard", image_size: int = 64, seed: int = 0) -> None:
        if image_size < 16 or image_size > 1024:
            raise ValueError(f"image_size must be in [16, 1024], got {image_size}")
        self.image_size = image_size
        self._rng = np.random.default_rng(seed)
        self._renderer: mujoco.Renderer | None = None
        self.set_variant(variant)

    # -- model ------------------------------------------------------------------------------
    def set_variant(self, name: str) -> None:
        """Rebuild the model for another variant; keeps the current state."""
        variant = pendulum.get_variant(name)
        state = self.state() if hasattr(self, "data") else (math.pi, 0.0)
        self.variant: Variant = variant
        self.model = mujoco.MjModel.from_xml_string(pendulum.mjcf(variant, self.image_size))
        self.data = mujoco.MjData(self.model)
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self.set_state(*state)

    def seed(self, seed: int) -> None:
        self._rng = np.random.default_rng(seed)

    # -- physics accessors ------------------------------------------------------------------
    def pole_angle(self) -> float:
        return float(self.data.qpos[0])

    def angular_velocity(self) -> float:
        return float(self.data.qvel[0])

    def state(self) -> tuple[float, float]:
        return self.pole_angle(), self.angular_velocity()

    @property
    def time(self) -> float:
        return float(self.data.time)

    def set_state(self, theta: float, theta_dot: float) -> None:
        if not (math.isfinite(theta) and math.isfinite(theta_dot)):
            raise ValueError(f"initial state must be finite, got ({theta}, {theta_dot})")
        if abs(theta_dot) > pendulum.MAX_SPEED:
            raise ValueError(f"theta_dot must be within +-{pendulum.MAX_SPEED}, got {theta_dot}")
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[0] = theta
        self.data.qvel[0] = theta_dot
        mujoco.mj_forward(self.model, self.data)

    # -- task -------------------------------------------------------------------------------
    def reset(self, initial: str | tuple[float, float] = "random") -> tuple[float, float]:
        """Start an episode.

        ``initial``: "random" (theta ~ U(-pi, pi), theta_dot ~ U(-8, 8): exploration),
        "swingup" (theta = pi +- 0.05, theta_dot = +-0.05: control trials), "goal" (theta =
        0 +- 0.1, theta_dot = +-0.5: near the solved state, for goal images) or a state.
        """
        if isinstance(initial, str):
            if initial == "random":
                theta = self._rng.uniform(-math.pi, math.pi)
                theta_dot = self._rng.uniform(-pendulum.MAX_SPEED, pendulum.MAX_SPEED)
            elif initial == "swingup":
                theta = math.pi + self._rng.uniform(-0.05, 0.05)
                theta_dot = self._rng.uniform(-0.05, 0.05)
            elif initial == "goal":
                theta = self._rng.uniform(-0.1, 0.1)
                theta_dot = self._rng.uniform(-0.5, 0.5)
            else:
                raise ValueError(
                    f"initial must be 'random', 'swingup', 'goal' or a state, got {initial!r}"
                )
        else:
            theta, theta_dot = (float(x) for x in initial)
        self.set_state(theta, theta_dot)
        return self.state()

    def step(self, effort: float) -> StepResult:
        """Apply ``effort`` (already sanitised, within the torque limit) for one dt."""
        u = float(
            np.clip(self.variant.action_sign * effort, -pendulum.MAX_TORQUE, pendulum.MAX_TORQUE)
        )
        theta, theta_dot = self.state()
        r = pendulum.reward(theta, theta_dot, u)
        self.data.ctrl[0] = u
        mujoco.mj_step(self.model, self.data)
        new_dot = float(self.data.qvel[0])
        if abs(new_dot) > pendulum.MAX_SPEED:
            # gym clips the velocity before integrating the angle: redo the position update.
            clipped = float(np.clip(new_dot, -pendulum.MAX_SPEED, pendulum.MAX_SPEED))
            self.data.qvel[0] = clipped
            self.data.qpos[0] = theta + clipped * pendulum.DT
        mujoco.mj_forward(self.model, self.data)
        return StepResult(effort=u, reward=r)

    # -- pixels -----------------------------------------------------------------------------
    def render(self) -> np.ndarray:
        """RGB frame of the current state, uint8 [H, W, 3]."""
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, self.image_size, self.image_size)
        self._renderer.update_scene(self.data, camera="front")
        return self._renderer.render().copy()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
