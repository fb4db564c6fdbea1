"""The pendulum swing-up task in MuJoCo, with the equations of gym's Pendulum.

Dynamics (angle 0 = upright, semi-implicit Euler, dt = 0.05)::

    thdot' = clip(thdot + (3 g / (2 l) sin(th) + 3 / (m l^2) u) dt, -8, 8)
    th'    = th + thdot' dt

A uniform rod of length l and mass m hinged at one end has inertia m l^2 / 3 about the pivot and
its centre of mass at l / 2, which gives exactly these equations with MuJoCo's Euler integrator.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim_bridge import scene

GRAVITY = 10.0
LENGTH = 1.0
DT = 0.05
MAX_TORQUE = 2.0
MAX_SPEED = 8.0
TASK_NAME = "pendulum"
JOINT_NAME = "hinge"  # the MJCF joint, named in joint_states


@dataclass(frozen=True)
class Variant:
    """A change of the pendulum's intrinsic properties (DLGPD section 3.3)."""

    name: str
    mass: float = 1.0
    action_sign: float = 1.0


VARIANTS: dict[str, Variant] = {
    v.name: v
    for v in (
        Variant("standard"),
        Variant("mass_0.2", mass=0.2),
        Variant("mass_1.5", mass=1.5),
        Variant("inverted_action", action_sign=-1.0),
    )
}


def get_variant(name: str) -> Variant:
    """Return the named variant or raise with the list of valid names."""
    try:
        return VARIANTS[name]
    except KeyError:
        raise ValueError(
            f"unknown pendulum variant {name!r}; expected one of {sorted(VARIANTS)}"
        ) from None


def angle_normalize(theta: np.ndarray | float) -> np.ndarray | float:
    """Wrap an angle to [-pi, pi)."""
    return ((theta + np.pi) % (2 * np.pi)) - np.pi


def reward(theta: float, theta_dot: float, effort: float) -> float:
    """gym Pendulum reward on the pre-step state and the applied (clipped) effort."""
    th = float(angle_normalize(theta))
    return -(th * th + 0.1 * theta_dot * theta_dot + 0.001 * effort * effort)


def reference_step(
    theta: float, theta_dot: float, effort: float, variant: Variant
) -> tuple[float, float]:
    """Closed-form gym step, used to test the MuJoCo model. ``effort`` is the raw command."""
    u = float(np.clip(variant.action_sign * effort, -MAX_TORQUE, MAX_TORQUE))
    m = variant.mass
    new_dot = (
        theta_dot + (3 * GRAVITY / (2 * LENGTH) * math.sin(theta) + 3.0 / (m * LENGTH**2) * u) * DT
    )
    new_dot = float(np.clip(new_dot, -MAX_SPEED, MAX_SPEED))
    return theta + new_dot * DT, new_dot


def _step_arrays(
    th: np.ndarray, dot: np.ndarray, efforts: np.ndarray, variant: Variant
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``reference_step`` and ``reward`` on arrays: next angles, velocities, and rewards."""
    u = np.clip(variant.action_sign * efforts, -MAX_TORQUE, MAX_TORQUE)
    wrapped = angle_normalize(th)
    reward = -(wrapped * wrapped + 0.1 * dot * dot + 0.001 * u * u)
    acc = 3 * GRAVITY / (2 * LENGTH) * np.sin(th) + 3.0 / (variant.mass * LENGTH**2) * u
    dot = np.clip(dot + acc * DT, -MAX_SPEED, MAX_SPEED)
    return th + dot * DT, dot, reward


def rollout_returns(
    theta: float,
    theta_dot: float,
    efforts: np.ndarray,
    variant: Variant,
    terminal_weight: float = 0.0,
    terminal_value: ExactValue | None = None,
) -> np.ndarray:
    """Returns of ``N`` effort sequences ``N x H`` (raw commands) from one state under the true
    dynamics: ``reference_step`` and ``reward`` vectorised over candidates (a perfect model);
    plus ``terminal_weight`` x the reward of the final state at zero effort, plus
    ``terminal_value`` (``exact_value``) of the final state."""
    efforts = np.asarray(efforts, dtype=np.float64)
    th = np.full(efforts.shape[0], float(theta))
    dot = np.full(efforts.shape[0], float(theta_dot))
    total = np.zeros(efforts.shape[0])
    for t in range(efforts.shape[1]):
        th, dot, reward = _step_arrays(th, dot, efforts[:, t], variant)
        total += reward
    if terminal_weight:
        wrapped = angle_normalize(th)
        total -= terminal_weight * (wrapped * wrapped + 0.1 * dot * dot)
    if terminal_value is not None:
        total += terminal_value(th, dot)
    return total


@dataclass(frozen=True)
class ExactValue:
    """The pendulum's optimal discounted value V(theta, theta_dot) on a grid (periodic in the
    angle, clamped in the velocity), read by bilinear interpolation: the terminal value a
    perfect model would give a planner (``exact_value``)."""

    values: np.ndarray  # angles x velocities
    gamma: float
    actions: int
    iterations: int

    def __call__(self, theta: np.ndarray, theta_dot: np.ndarray) -> np.ndarray:
        na, nv = self.values.shape
        a = (np.asarray(angle_normalize(theta), dtype=np.float64) + math.pi) / (2 * math.pi) * na
        i0 = np.floor(a).astype(int)
        fa = a - i0
        i0 %= na
        i1 = (i0 + 1) % na
        v = (np.asarray(theta_dot, dtype=np.float64) + MAX_SPEED) / (2 * MAX_SPEED) * (nv - 1)
        v = np.clip(v, 0.0, nv - 1 - 1e-9)
        j0 = np.floor(v).astype(int)
        fv = v - j0
        g = self.values
        return (1 - fv) * ((1 - fa) * g[i0, j0] + fa * g[i1, j0]) + fv * (
            (1 - fa) * g[i0, j0 + 1] + fa * g[i1, j0 + 1]
        )

    def describe(self) -> str:
        na, nv = self.values.shape
        return f"exact (gamma {self.gamma}, grid {na} x {nv}, {self.actions} actions)"


def exact_value(
    variant: Variant,
    gamma: float,
    angles: int = 201,
    velocities: int = 161,
    actions: int = 21,
    tol: float = 1e-6,
    max_iterations: int = 3000,
) -> ExactValue:
    """Value iteration on the closed-form dynamics over an ``angles`` x ``velocities`` grid with
    ``actions`` evenly spaced torques: V(s) = max_u r(s, u) + gamma V(f(s, u)) until no value
    moves by more than ``tol``. The true counterpart of the value gp_dynamics fits on a learned
    model (``gp_dynamics.value``); about 6 s for the default grid."""
    if not 0 < gamma < 1:
        raise ValueError(f"gamma must be in (0, 1), got {gamma}")
    th = np.linspace(-math.pi, math.pi, angles, endpoint=False)
    dot = np.linspace(-MAX_SPEED, MAX_SPEED, velocities)
    th, dot = (g.ravel() for g in np.meshgrid(th, dot, indexing="ij"))
    torques = np.linspace(-MAX_TORQUE, MAX_TORQUE, actions)
    successors = [_step_arrays(th, dot, np.full(th.shape, u), variant) for u in torques]
    value = ExactValue(np.zeros((angles, velocities)), gamma, actions, 0)
    for k in range(1, max_iterations + 1):
        backup = np.max([r + gamma * value(a, v) for a, v, r in successors], axis=0)
        change = float(np.abs(backup - value.values.ravel()).max())
        value = ExactValue(backup.reshape(angles, velocities), gamma, actions, k)
        if change < tol:
            break
    return value


def mjcf(variant: Variant, image_size: int = 64) -> str:
    """MJCF of the pendulum: hinge about y at the origin, rod pointing up (+z) at angle 0."""
    m = variant.mass
    inertia_com = m * LENGTH**2 / 12.0  # uniform rod about its centre; + m (l/2)^2 = m l^2 / 3
    head = scene.header(f"pendulum_{variant.name}", DT, GRAVITY, image_size)
    return (
        head
        + scene.world(2.9)
        + f"""
    <body name="pole" pos="0 0 0">
      <joint name="hinge" type="hinge" axis="0 1 0" damping="0" armature="0" limited="false"/>
      <inertial pos="0 0 {LENGTH / 2}" mass="{m}" diaginertia="{inertia_com} {inertia_com} 1e-6"/>
      <geom name="rod" type="capsule" fromto="0 0 0 0 0 {LENGTH}" size="0.1"
            rgba="0.8 0.1 0.1 1" mass="0"/>
    </body>
    <geom name="pivot" type="sphere" pos="0 -0.1 0" size="0.06" rgba="0.1 0.1 0.1 1"
          contype="0" conaffinity="0"/>
  </worldbody>
  <actuator>
    <motor name="torque" joint="hinge" gear="1" ctrllimited="true"
           ctrlrange="-{MAX_TORQUE} {MAX_TORQUE}"/>
  </actuator>
</mujoco>
"""
    )
