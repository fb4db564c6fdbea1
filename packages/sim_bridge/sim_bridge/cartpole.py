"""Cart-pole swing-up in MuJoCo: the DeepMind Control Suite task's physics and reward.

A cart of mass ``cart_mass`` slides on a rail (x, metres, limits at +-``RAIL``); a uniform
pole of length ``POLE_LENGTH`` and mass ``pole_mass`` hangs from a hinge on it (theta, radians,
0 = upright, positive tilts the top towards +x). One action in [-1, 1] pushes the cart with
``GEAR`` x action newtons. Equations of motion (Lagrange; I = m l^2 / 3 about the hinge,
centre of mass at l / 2, viscous damping b_x, b_theta)::

    (M + m) x''      + m l/2 cos(th) th'' = F + m l/2 sin(th) th'^2 - b_x x'
    m l/2 cos(th) x'' + I th''              = m g l/2 sin(th)          - b_th th'

``test_tasks.py`` checks MuJoCo's mass matrix and forces against them. Physics runs at
``TIMESTEP`` (semi-implicit Euler), ``SUBSTEPS`` per control step of ``DT`` = 0.05 s (20 Hz, the
pendulum's rate). Reward: DMC's smooth swing-up reward (``dm_control.suite.cartpole``, in
[0, 1]): upright (cos th + 1) / 2, times a centred-cart term (1 + tol(x, 2)) / 2, a small-control
term (4 + 1 - u^2) / 5 and a small-velocity term (1 + tol(th', 5)) / 2, where tol(d, margin) =
0.1 ** ((d / margin)^2) (DMC's Gaussian tolerance with value 0.1 at the margin). Success: the
pole within ``SOLVED_ANGLE`` of upright with the cart within ``SOLVED_CART`` of the centre.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim_bridge import scene

TASK_NAME = "cartpole"
JOINT_NAMES = ("slider", "hinge")  # qpos / qvel order; named in joint_states
ACTUATOR_NAMES = ("push",)
ACTION_LIMIT = 1.0
GEAR = 10.0  # newtons per unit action
GRAVITY = 9.81
POLE_LENGTH = 1.0
POLE_RADIUS = 0.2  # drawn only (the inertia is given): 2.7 px wide in the 32 px frames
RAIL = 1.5  # the cart's soft limits, metres either side of the centre
TIMESTEP = 0.01
SUBSTEPS = 5
DT = TIMESTEP * SUBSTEPS
SLIDER_DAMPING = 5e-4
HINGE_DAMPING = 2e-6
SOLVED_ANGLE = 0.3  # radians from upright
SOLVED_CART = 0.5  # metres from the centre


@dataclass(frozen=True)
class Variant:
    """A change of the cart-pole's intrinsic properties."""

    name: str
    cart_mass: float = 1.0
    pole_mass: float = 0.1
    action_sign: float = 1.0


VARIANTS: dict[str, Variant] = {
    v.name: v
    for v in (
        Variant("standard"),
        Variant("pole_mass_0.3", pole_mass=0.3),
        Variant("inverted_action", action_sign=-1.0),
    )
}


def angle_normalize(theta):
    return ((np.asarray(theta) + np.pi) % (2 * np.pi)) - np.pi


def tolerance(d, margin: float):
    """DMC's ``rewards.tolerance`` with bounds (0, 0) and the Gaussian sigmoid: 1 at d = 0,
    0.1 at |d| = margin."""
    return 0.1 ** ((np.asarray(d, dtype=np.float64) / margin) ** 2)


def rewards(qpos, qvel, action) -> np.ndarray:
    """DMC's smooth swing-up reward of N pre-step states (``N x 2`` each) and the applied
    actions (``N x 1``, in [-1, 1])."""
    qpos, qvel = np.atleast_2d(qpos), np.atleast_2d(qvel)
    u = np.clip(np.atleast_2d(np.asarray(action, dtype=np.float64))[:, 0], -1.0, 1.0)
    upright = (np.cos(qpos[:, 1]) + 1.0) / 2.0
    centered = (1.0 + tolerance(qpos[:, 0], 2.0)) / 2.0
    small_control = (4.0 + (1.0 - u * u)) / 5.0
    small_velocity = (1.0 + tolerance(qvel[:, 1], 5.0)) / 2.0
    return upright * centered * small_control * small_velocity


def reward(qpos, qvel, action) -> float:
    """``rewards`` of one state."""
    return float(rewards(qpos, qvel, np.asarray(action, dtype=np.float64).reshape(1, -1))[0])


def solved(qpos, qvel) -> bool:
    return (
        abs(float(angle_normalize(qpos[1]))) < SOLVED_ANGLE and abs(float(qpos[0])) < SOLVED_CART
    )


def initial_state(rng: np.random.Generator, initial: str) -> tuple[np.ndarray, np.ndarray]:
    """``random``: exploration, x ~ U(-1, 1), theta ~ U(-pi, pi), x' ~ U(-1, 1), theta' ~ U(-5,
    5); ``swingup``: the pole hanging (theta = pi +- 0.05, x = +-0.05, at rest +-0.05);
    ``goal``: near the solved state (theta = +-0.1, x = +-0.1, velocities +-0.3)."""
    if initial == "random":
        qpos = [rng.uniform(-1.0, 1.0), rng.uniform(-math.pi, math.pi)]
        qvel = [rng.uniform(-1.0, 1.0), rng.uniform(-5.0, 5.0)]
    elif initial == "swingup":
        qpos = [rng.uniform(-0.05, 0.05), math.pi + rng.uniform(-0.05, 0.05)]
        qvel = [rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05)]
    elif initial == "goal":
        qpos = [rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1)]
        qvel = [rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3)]
    else:
        raise ValueError(f"initial must be 'random', 'swingup' or 'goal', got {initial!r}")
    return np.array(qpos), np.array(qvel)


def actuation(variant: Variant, action: np.ndarray) -> np.ndarray:
    """The actuator controls for a sanitised action (the variant's sign applied, clipped)."""
    return np.clip(variant.action_sign * np.asarray(action, dtype=np.float64), -1.0, 1.0)


def reference_accelerations(qpos, qvel, ctrl, variant: Variant) -> np.ndarray:
    """(x'', theta'') from the equations of the module docstring (for the physics test)."""
    x_dot, th, th_dot = float(qvel[0]), float(qpos[1]), float(qvel[1])
    big, m, half = variant.cart_mass, variant.pole_mass, POLE_LENGTH / 2
    inertia = m * POLE_LENGTH**2 / 3
    force = GEAR * float(ctrl[0])
    mass = np.array([[big + m, m * half * math.cos(th)], [m * half * math.cos(th), inertia]])
    rhs = np.array(
        [
            force + m * half * math.sin(th) * th_dot**2 - SLIDER_DAMPING * x_dot,
            m * GRAVITY * half * math.sin(th) - HINGE_DAMPING * th_dot,
        ]
    )
    return np.linalg.solve(mass, rhs)


def mjcf(variant: Variant, image_size: int = 64) -> str:
    """MJCF of the cart-pole: rail along x, hinge about y on the cart, pole up (+z) at 0."""
    m, big, length = variant.pole_mass, variant.cart_mass, POLE_LENGTH
    pole_inertia = m * length**2 / 12.0  # about its centre; + m (l/2)^2 = m l^2 / 3
    head = scene.header(f"cartpole_{variant.name}", TIMESTEP, GRAVITY, image_size)
    return (
        head
        + scene.world(4.8)
        + f"""
    <geom name="rail" type="capsule" fromto="-{RAIL + 0.3} 0.1 0 {RAIL + 0.3} 0.1 0"
          size="0.05" rgba="0.4 0.4 0.4 1" contype="0" conaffinity="0"/>
    <body name="cart" pos="0 0 0">
      <joint name="slider" type="slide" axis="1 0 0" limited="true" range="-{RAIL} {RAIL}"
             damping="{SLIDER_DAMPING}" armature="0"/>
      <inertial pos="0 0 0" mass="{big}" diaginertia="1e-3 1e-3 1e-3"/>
      <geom name="cart" type="box" size="0.4 0.1 0.25" rgba="0.1 0.3 0.8 1" mass="0"/>
      <body name="pole" pos="0 -0.15 0">
        <joint name="hinge" type="hinge" axis="0 1 0" damping="{HINGE_DAMPING}" armature="0"
               limited="false"/>
        <inertial pos="0 0 {length / 2}" mass="{m}"
                  diaginertia="{pole_inertia} {pole_inertia} 1e-6"/>
        <geom name="pole" type="capsule" fromto="0 0 0 0 0 {length}" size="{POLE_RADIUS}"
              rgba="0.8 0.1 0.1 1" mass="0"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="push" joint="slider" gear="{GEAR}" ctrllimited="true" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
"""
    )
