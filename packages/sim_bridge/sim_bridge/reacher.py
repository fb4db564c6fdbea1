"""A two-link planar reacher in MuJoCo: two torques move a fingertip to a target in the image.

Two uniform links (lengths ``LINK_LENGTHS``, masses from the variant) hinge about the camera's
viewing axis (y) at the origin, no gravity (a table-top arm seen from above, as in DMC's
reacher). Joint angles q1 (shoulder, from +x) and q2 (elbow, relative to the first link); a
positive angle turns a link from +x towards -z. The fingertip is at::

    tip = l1 (cos q1, -sin q1) + l2 (cos(q1 + q2), -sin(q1 + q2))      in (x, z)

Equations of motion (uniform rods: I_i = m_i l_i^2 / 3 about their own joint, centres at
l_i / 2)::

    M(q) q'' + c(q, q') = tau - b q'
    M11 = m1 l1^2 / 3 + m2 (l1^2 + l2^2 / 3 + l1 l2 cos q2)
    M12 = m2 (l2^2 / 3 + l1 l2 cos q2 / 2)
    M22 = m2 l2^2 / 3,  c = m2 l1 l2 / 2 sin q2 (-(2 q1' q2' + q2'^2), q1'^2)

``test_tasks.py`` checks MuJoCo's mass matrix and bias forces against them. Actions: two
torques in [-1, 1] x ``GEAR`` newton-metres (the ``swapped_motors`` variant exchanges them).
The target is a green disc drawn in the image, fixed per variant (``target_moved`` puts it
elsewhere). Reward: minus the fingertip's distance to the target, minus 0.01 |u|^2. Success:
the fingertip within ``SOLVED_DISTANCE`` of the target.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim_bridge import scene

TASK_NAME = "reacher"
JOINT_NAMES = ("shoulder", "elbow")
ACTUATOR_NAMES = ("shoulder_motor", "elbow_motor")
ACTION_LIMIT = 1.0
GEAR = 1.0
LINK_LENGTHS = (0.5, 0.5)
JOINT_DAMPING = 0.05
TIMESTEP = 0.01
SUBSTEPS = 5
DT = TIMESTEP * SUBSTEPS
MAX_SPEED = 10.0  # rad/s: exploration starts and the physics test stay below it
SOLVED_DISTANCE = 0.1
TARGET_RADIUS = 0.1


@dataclass(frozen=True)
class Variant:
    """A change of the reacher's intrinsic properties or of its target."""

    name: str
    link_masses: tuple[float, float] = (0.5, 0.3)
    swap_motors: bool = False
    target: tuple[float, float] = (0.55, 0.35)  # (x, z) in metres


VARIANTS: dict[str, Variant] = {
    v.name: v
    for v in (
        Variant("standard"),
        Variant("link_mass_2", link_masses=(1.0, 0.6)),
        Variant("swapped_motors", swap_motors=True),
        Variant("target_moved", target=(-0.3, -0.6)),
    )
}


def fingertip(qpos) -> np.ndarray:
    """(x, z) of the fingertip for joint angles ``qpos``."""
    return fingertips(np.asarray(qpos, dtype=np.float64).reshape(1, -1))[0]


def fingertips(qpos) -> np.ndarray:
    """``N x 2`` (x, z) of the fingertip for ``N x 2`` joint angles."""
    q = np.atleast_2d(np.asarray(qpos, dtype=np.float64))
    l1, l2 = LINK_LENGTHS
    both = q[:, 0] + q[:, 1]
    return np.stack(
        [l1 * np.cos(q[:, 0]) + l2 * np.cos(both), -l1 * np.sin(q[:, 0]) - l2 * np.sin(both)], 1
    )


def rewards(qpos, action, target) -> np.ndarray:
    """Minus the fingertip's distance to ``target`` minus 0.01 |u|^2, for N states and actions."""
    u = np.clip(np.atleast_2d(np.asarray(action, dtype=np.float64)), -1.0, 1.0)
    distance = np.linalg.norm(fingertips(qpos) - np.asarray(target), axis=1)
    return -distance - 0.01 * (u * u).sum(1)


def reward_of(qpos, action, target) -> float:
    """``rewards`` of one state."""
    return float(rewards(qpos, np.asarray(action, dtype=np.float64).reshape(1, -1), target)[0])


def inverse_kinematics(target) -> np.ndarray:
    """Joint angles (elbow-up branch) that put the fingertip at ``target`` (x, z)."""
    l1, l2 = LINK_LENGTHS
    x, y = float(target[0]), -float(target[1])  # y: the angle-positive direction (-z)
    c2 = (x * x + y * y - l1 * l1 - l2 * l2) / (2 * l1 * l2)
    if abs(c2) > 1:
        raise ValueError(f"target {tuple(target)} is out of reach")
    q2 = math.acos(c2)
    q1 = math.atan2(y, x) - math.atan2(l2 * math.sin(q2), l1 + l2 * math.cos(q2))
    return np.array([q1, q2])


def initial_state(rng: np.random.Generator, initial: str, variant: Variant):
    """``random``: exploration, angles U(-pi, pi), velocities U(-2, 2); ``swingup`` (the
    evaluation start): the arm stretched away from the target, q1 = its bearing + pi +- 0.1,
    q2 = +-0.1, at rest; ``goal``: the inverse-kinematics pose +- 0.05, velocities +-0.1."""
    if initial == "random":
        return rng.uniform(-math.pi, math.pi, 2), rng.uniform(-2.0, 2.0, 2)
    if initial == "swingup":
        bearing = math.atan2(-variant.target[1], variant.target[0])
        qpos = np.array([bearing + math.pi + rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1)])
        return qpos, np.zeros(2)
    if initial == "goal":
        qpos = inverse_kinematics(variant.target) + rng.uniform(-0.05, 0.05, 2)
        return qpos, rng.uniform(-0.1, 0.1, 2)
    raise ValueError(f"initial must be 'random', 'swingup' or 'goal', got {initial!r}")


def actuation(variant: Variant, action: np.ndarray) -> np.ndarray:
    """Actuator controls for sanitised actions (``... x 2``; the motors swapped if so)."""
    u = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
    return u[..., ::-1].copy() if variant.swap_motors else u


def reference_dynamics(qpos, qvel, variant: Variant) -> tuple[np.ndarray, np.ndarray]:
    """(M(q), c(q, q') + b q') of the module docstring (for the physics test)."""
    q2 = float(qpos[1])
    d1, d2 = float(qvel[0]), float(qvel[1])
    (l1, l2), (m1, m2) = LINK_LENGTHS, variant.link_masses
    m11 = m1 * l1**2 / 3 + m2 * (l1**2 + l2**2 / 3 + l1 * l2 * math.cos(q2))
    m12 = m2 * (l2**2 / 3 + l1 * l2 * math.cos(q2) / 2)
    m22 = m2 * l2**2 / 3
    h = m2 * l1 * l2 / 2 * math.sin(q2)
    bias = np.array([-h * (2 * d1 * d2 + d2 * d2), h * d1 * d1])
    return np.array([[m11, m12], [m12, m22]]), bias + JOINT_DAMPING * np.array([d1, d2])


def mjcf(variant: Variant, image_size: int = 64) -> str:
    (l1, l2), (m1, m2) = LINK_LENGTHS, variant.link_masses
    i1, i2 = m1 * l1**2 / 12, m2 * l2**2 / 12  # about each centre
    tx, tz = variant.target
    head = scene.header(f"reacher_{variant.name}", TIMESTEP, 0, image_size)
    return (
        head
        + scene.world(2.9)
        + f"""
    <geom name="target" type="cylinder" pos="{tx} 0.2 {tz}" zaxis="0 1 0"
          size="{TARGET_RADIUS} 0.01" rgba="0.1 0.7 0.1 1" contype="0" conaffinity="0"/>
    <geom name="base" type="sphere" pos="0 -0.1 0" size="0.06" rgba="0.1 0.1 0.1 1"
          contype="0" conaffinity="0"/>
    <body name="upper" pos="0 0 0">
      <joint name="shoulder" type="hinge" axis="0 1 0" damping="{JOINT_DAMPING}" armature="0"
             limited="false"/>
      <inertial pos="{l1 / 2} 0 0" mass="{m1}" diaginertia="1e-6 {i1} {i1}"/>
      <geom name="upper" type="capsule" fromto="0 0 0 {l1} 0 0" size="0.08"
            rgba="0.8 0.1 0.1 1" mass="0"/>
      <body name="lower" pos="{l1} 0 0">
        <joint name="elbow" type="hinge" axis="0 1 0" damping="{JOINT_DAMPING}" armature="0"
               limited="false"/>
        <inertial pos="{l2 / 2} 0 0" mass="{m2}" diaginertia="1e-6 {i2} {i2}"/>
        <geom name="lower" type="capsule" fromto="0 0 0 {l2} 0 0" size="0.07"
              rgba="0.9 0.5 0.1 1" mass="0"/>
        <site name="fingertip" pos="{l2} 0 0" size="0.01"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="shoulder_motor" joint="shoulder" gear="{GEAR}" ctrllimited="true"
           ctrlrange="-1 1"/>
    <motor name="elbow_motor" joint="elbow" gear="{GEAR}" ctrllimited="true" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
"""
    )
