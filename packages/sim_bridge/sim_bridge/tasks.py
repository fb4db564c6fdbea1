"""The task layer: a task = MJCF model + camera + reset distribution + reward + success rule +
named variants + action bounds, registered by name; ``TaskEnv`` runs any of them.

A task's state is MuJoCo's (qpos, qvel) over its named joints (``joint_names``, the order of
``joint_states``); an action is ``action_dim`` efforts within +-``action_limit``, sanitised by
``sanitize_action`` (wrong length or non-finite -> zeros, out of range -> clipped; what was
wrong is returned so that callers count it). ``env.PendulumEnv`` is ``TaskEnv("pendulum")``
with scalar accessors; ``cartpole`` and ``reacher`` are documented in their modules.
Downstream code asks the task for sizes instead of assuming the pendulum's.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from sim_bridge import cartpole, pendulum, reacher

os.environ.setdefault("MUJOCO_GL", "egl")
# Mesa's software rasteriser (llvmpipe, what EGL renders with on a machine without a GPU) splits
# each frame over one worker thread per core by default; a 64 px frame is too small for that to
# pay, and on a busy machine the frame waits for its slowest worker. 0 renders in the calling
# thread: live, the sim's render took 3.4-5.0 ms (p50) and 6.7-9.5 ms (p95) with the default and
# 1.4 / 5.6 ms with 0 (README, "Deadlines"). Read when the first GL context is made; a value the
# user set wins. GPU drivers ignore it.
os.environ.setdefault("LP_NUM_THREADS", "0")
import mujoco  # noqa: E402  (MUJOCO_GL must be set before the import)
from mujoco import rollout  # noqa: E402

INITIAL_STATES = ("random", "swingup", "goal")
# The pendulum is solved when up and nearly still: |wrap(theta)| <= 0.3 rad and |theta_dot| <=
# 1.5 rad/s, the scripted labeller's default judge (a trial in the evaluation's success band,
# reward > -1 over its last 25 steps, is inside it).
PENDULUM_SOLVED = (0.3, 1.5)
# A trial succeeds when its last SUCCESS_WINDOW steps are in the task's success band: for the
# pendulum every reward > -1 (the rule of every pendulum number so far), for the other tasks
# every state solved (``Task.solved``).
SUCCESS_WINDOW = 25
# the cart-pole's and the reacher's render factor (Task.supersample): at 4 (256 px renders for
# 64 px frames, about 3.3 ms a frame here, `bench/run.py render`) a slowly moving edge changes
# the frame as a 512 px render would, within 15-22 % of that change, against 123-161 % for a
# direct render (tools/render_probe.py; docs/NOTEBOOK.md, "Supersampled frames")
SUPERSAMPLE = 4
PENDULUM_SUCCESS_REWARD = -1.0


def _solved_band(rewards, solved) -> list[bool]:
    return [bool(s) for s in solved]


def _pendulum_band(rewards, solved) -> list[bool]:
    return [r > PENDULUM_SUCCESS_REWARD for r in rewards]


def held_from(band: list[bool]) -> int | None:
    """The first step of the run of in-band steps that ends a trial (``band``: one flag per
    step); None when its last step is out of the band."""
    k = len(band)
    while k > 0 and band[k - 1]:
        k -= 1
    return k if k < len(band) else None


@dataclass(frozen=True)
class Task:
    """What the simulator needs to know about one task (all of it plain functions)."""

    name: str
    dt: float  # control period, seconds
    substeps: int  # physics steps per control step
    joint_names: tuple[str, ...]
    action_limit: tuple[float, ...]  # per action dimension, symmetric
    variants: dict[str, Any]
    mjcf: Callable[[Any, int], str]  # (variant, image size) -> MJCF
    initial_state: Callable[[np.random.Generator, str, Any], tuple[np.ndarray, np.ndarray]]
    actuation: Callable[[Any, np.ndarray], np.ndarray]  # sanitised action -> actuator ctrl
    reward: Callable[[np.ndarray, np.ndarray, np.ndarray, Any], float]  # pre-step state, ctrl
    # the same for N states and controls (N x J, N x J, N x K) -> N; None: the pendulum, whose
    # perfect model is its closed-form ``pendulum.rollout_returns``
    rewards: Callable[[np.ndarray, np.ndarray, np.ndarray, Any], np.ndarray] | None
    solved: Callable[[np.ndarray, np.ndarray, Any], bool]
    max_speed: float | None = None  # velocity clip after each step (gym's pendulum)
    # (rewards, solved flags of the states the frames showed) of a trial -> one flag per step:
    # in the success band (trial_success: the last SUCCESS_WINDOW steps all in it)
    success_band: Callable[[list[float], list[bool]], list[bool]] = _solved_band
    # the planners' horizon (steps) for this task when no --horizon is given (dlgpd evaluate,
    # control, yardstick); None: the planner's default (PlannerConfig.horizon)
    plan_horizon: int | None = None
    # frames are rendered at this many times the image size and area-averaged down to it: an
    # edge moving a fraction of a pixel then changes the frame in proportion, where a direct
    # render flips whole pixels (the velocity the encoders read is a frame difference);
    # 1: a direct render (the pendulum, whose shipped model was trained on those frames)
    supersample: int = 1

    @property
    def action_dim(self) -> int:
        return len(self.action_limit)

    @property
    def action_bound(self) -> float:
        """The one bound of every action dimension (the planners take a single +-bound)."""
        if len(set(self.action_limit)) != 1:
            raise ValueError(f"task {self.name}: the planner needs one bound for every action")
        return self.action_limit[0]

    @property
    def state_dim(self) -> int:
        return 2 * len(self.joint_names)

    def trial_success(self, rewards, solved) -> bool:
        """A trial's success: its last SUCCESS_WINDOW steps in the task's success band."""
        tail = self.success_band(list(rewards), list(solved))[-SUCCESS_WINDOW:]
        return len(tail) == SUCCESS_WINDOW and all(tail)

    def held_from(self, rewards, solved) -> int | None:
        """The step from which a trial stayed in the success band to its end (None: it ended
        out of it). A swing-up caught on its second arrival shows here as a late step."""
        return held_from(self.success_band(list(rewards), list(solved)))

    def variant(self, name: str):
        try:
            return self.variants[name]
        except KeyError:
            raise ValueError(
                f"unknown {self.name} variant {name!r}; expected one of {sorted(self.variants)}"
            ) from None


def _pendulum_initial(rng, initial, variant):
    if initial == "random":
        theta = rng.uniform(-math.pi, math.pi)
        theta_dot = rng.uniform(-pendulum.MAX_SPEED, pendulum.MAX_SPEED)
    elif initial == "swingup":
        theta = math.pi + rng.uniform(-0.05, 0.05)
        theta_dot = rng.uniform(-0.05, 0.05)
    elif initial == "goal":
        theta = rng.uniform(-0.1, 0.1)
        theta_dot = rng.uniform(-0.5, 0.5)
    else:
        raise ValueError(f"initial must be one of {INITIAL_STATES}, got {initial!r}")
    return np.array([theta]), np.array([theta_dot])


TASKS: dict[str, Task] = {
    pendulum.TASK_NAME: Task(
        name=pendulum.TASK_NAME,
        dt=pendulum.DT,
        substeps=1,
        joint_names=(pendulum.JOINT_NAME,),
        action_limit=(pendulum.MAX_TORQUE,),
        variants=pendulum.VARIANTS,
        mjcf=pendulum.mjcf,
        initial_state=_pendulum_initial,
        actuation=lambda v, a: np.clip(
            v.action_sign * np.asarray(a, dtype=np.float64),
            -pendulum.MAX_TORQUE,
            pendulum.MAX_TORQUE,
        ),
        reward=lambda qpos, qvel, ctrl, v: pendulum.reward(qpos[0], qvel[0], ctrl[0]),
        rewards=None,
        solved=lambda qpos, qvel, v: bool(
            abs(float(pendulum.angle_normalize(qpos[0]))) <= PENDULUM_SOLVED[0]
            and abs(float(qvel[0])) <= PENDULUM_SOLVED[1]
        ),
        max_speed=pendulum.MAX_SPEED,
        success_band=_pendulum_band,
    ),
    cartpole.TASK_NAME: Task(
        name=cartpole.TASK_NAME,
        dt=cartpole.DT,
        substeps=cartpole.SUBSTEPS,
        joint_names=cartpole.JOINT_NAMES,
        action_limit=(cartpole.ACTION_LIMIT,),
        variants=cartpole.VARIANTS,
        mjcf=cartpole.mjcf,
        initial_state=lambda rng, initial, v: cartpole.initial_state(rng, initial),
        actuation=cartpole.actuation,
        reward=lambda qpos, qvel, ctrl, v: cartpole.reward(qpos, qvel, ctrl),
        rewards=lambda qpos, qvel, ctrl, v: cartpole.rewards(qpos, qvel, ctrl),
        solved=lambda qpos, qvel, v: cartpole.solved(qpos, qvel),
        supersample=SUPERSAMPLE,
        # the swing-up takes longer to pay off, and a balanced pole's cart drifts: the
        # perfect-model CEM at the live budget fails at 10 steps; at 15 it balances but lets the
        # cart drift off the centre on start seeds 1 and 2 (1/3); at 20 it solves seeds 0-8
        # (9/9; test_yardstick.py; docs/NOTEBOOK.md, "Tasks")
        plan_horizon=20,
    ),
    reacher.TASK_NAME: Task(
        name=reacher.TASK_NAME,
        dt=reacher.DT,
        substeps=reacher.SUBSTEPS,
        joint_names=reacher.JOINT_NAMES,
        action_limit=(reacher.ACTION_LIMIT, reacher.ACTION_LIMIT),
        variants=reacher.VARIANTS,
        mjcf=reacher.mjcf,
        initial_state=reacher.initial_state,
        actuation=reacher.actuation,
        reward=lambda qpos, qvel, ctrl, v: reacher.reward_of(qpos, ctrl, v.target),
        rewards=lambda qpos, qvel, ctrl, v: reacher.rewards(qpos, ctrl, v.target),
        solved=lambda qpos, qvel, v: bool(
            np.linalg.norm(reacher.fingertip(qpos) - np.asarray(v.target))
            < reacher.SOLVED_DISTANCE
        ),
        supersample=SUPERSAMPLE,
    ),
}


def task_of_record(record: dict) -> Task:
    """The task of a model's ``model.json`` record (models from before the task layer: the
    pendulum)."""
    return get_task(record.get("task", pendulum.TASK_NAME))


def get_task(name: str) -> Task:
    try:
        return TASKS[name]
    except KeyError:
        raise ValueError(f"unknown task {name!r}; expected one of {sorted(TASKS)}") from None


def sanitize_action(command, task: Task) -> tuple[np.ndarray, str]:
    """A finite, in-range action for ``task`` and what was wrong with ``command``: "" (fine),
    "length" (wrong length -> zeros), "nonfinite" (NaN/inf anywhere -> zeros) or "clipped"."""
    values = np.asarray(command, dtype=np.float64).reshape(-1)
    if values.shape[0] != task.action_dim:
        return np.zeros(task.action_dim), "length"
    if not np.all(np.isfinite(values)):
        return np.zeros(task.action_dim), "nonfinite"
    limit = np.asarray(task.action_limit)
    clipped = np.clip(values, -limit, limit)
    return clipped, ("clipped" if np.any(clipped != values) else "")


@dataclass(frozen=True)
class TaskStep:
    """What one control step did: the actuator controls applied (after the variant's sign or
    motor swap) and the reward of the pre-step state."""

    ctrl: np.ndarray
    reward: float


class TaskEnv:
    """Reset / step / render any registered task on MuJoCo (ROS-free).

    Args:
        task: a ``TASKS`` name. variant: one of the task's variants.
        image_size: square camera resolution in pixels. seed: seed of the start sampler.
    """

    def __init__(
        self,
        task: str = "pendulum",
        variant: str = "standard",
        image_size: int = 64,
        seed: int = 0,
    ) -> None:
        if image_size < 16 or image_size > 1024:
            raise ValueError(f"image_size must be in [16, 1024], got {image_size}")
        self.task = get_task(task)
        self.image_size = image_size
        self._rng = np.random.default_rng(seed)
        self._renderer: mujoco.Renderer | None = None
        self.set_variant(variant)

    def set_variant(self, name: str) -> None:
        """Rebuild the model for another variant; keeps the current state."""
        variant = self.task.variant(name)
        state = self._state() if hasattr(self, "data") else None
        self.variant = variant
        self.model = mujoco.MjModel.from_xml_string(
            self.task.mjcf(variant, self.image_size * self.task.supersample)
        )
        self.data = mujoco.MjData(self.model)
        self._qpos = [self.model.jnt_qposadr[self._joint(j)] for j in self.task.joint_names]
        self._qvel = [self.model.jnt_dofadr[self._joint(j)] for j in self.task.joint_names]
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        if state is not None:
            self._set_state(*state)
        else:
            mujoco.mj_forward(self.model, self.data)

    def _joint(self, name: str) -> int:
        index = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, name)
        if index < 0:
            raise ValueError(f"task {self.task.name}: its MJCF has no joint {name!r}")
        return index

    def seed(self, seed: int) -> None:
        self._rng = np.random.default_rng(seed)

    @property
    def time(self) -> float:
        return float(self.data.time)

    def state(self) -> tuple[np.ndarray, np.ndarray]:
        """(qpos, qvel) of the task's joints, in ``joint_names`` order (copies)."""
        return self._state()

    def _state(self) -> tuple[np.ndarray, np.ndarray]:
        return self.data.qpos[self._qpos].copy(), self.data.qvel[self._qvel].copy()

    def set_state(self, qpos, qvel) -> None:
        self._set_state(qpos, qvel)

    def _set_state(self, qpos, qvel) -> None:
        qpos = np.asarray(qpos, dtype=np.float64).reshape(-1)
        qvel = np.asarray(qvel, dtype=np.float64).reshape(-1)
        n = len(self.task.joint_names)
        if qpos.shape != (n,) or qvel.shape != (n,):
            raise ValueError(f"task {self.task.name} has {n} joints; got {qpos} / {qvel}")
        if not (np.all(np.isfinite(qpos)) and np.all(np.isfinite(qvel))):
            raise ValueError(f"state must be finite, got ({qpos}, {qvel})")
        if self.task.max_speed is not None and np.any(np.abs(qvel) > self.task.max_speed):
            raise ValueError(f"velocities must be within +-{self.task.max_speed}, got {qvel}")
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[self._qpos] = qpos
        self.data.qvel[self._qvel] = qvel
        mujoco.mj_forward(self.model, self.data)

    def reset(self, initial: str | tuple = "random") -> tuple[np.ndarray, np.ndarray]:
        """Start an episode from the task's ``random`` (exploration), ``swingup`` (evaluation)
        or ``goal`` (near solved) distribution, or from a given (qpos, qvel)."""
        if isinstance(initial, str):
            if initial not in INITIAL_STATES:
                raise ValueError(f"initial must be one of {INITIAL_STATES} or a state")
            qpos, qvel = self.task.initial_state(self._rng, initial, self.variant)
        else:
            qpos, qvel = initial
        self._set_state(qpos, qvel)
        return self.state()

    def step(self, action) -> TaskStep:
        """Apply a sanitised ``action`` (``sanitize_action``) for one control period."""
        ctrl = self.task.actuation(self.variant, np.asarray(action, dtype=np.float64))
        qpos, qvel = self._state()
        r = self.task.reward(qpos, qvel, ctrl, self.variant)
        self.data.ctrl[:] = ctrl
        for _ in range(self.task.substeps):
            before = self.data.qpos[self._qpos].copy()
            mujoco.mj_step(self.model, self.data)
            if self.task.max_speed is not None:
                self._clip_speed(before)
        mujoco.mj_forward(self.model, self.data)
        return TaskStep(ctrl=ctrl, reward=float(r))

    def _clip_speed(self, before: np.ndarray) -> None:
        """gym's pendulum clips the velocity before integrating the angle: redo that update."""
        speed = self.task.max_speed
        qvel = self.data.qvel[self._qvel]
        if np.any(np.abs(qvel) > speed):
            clipped = np.clip(qvel, -speed, speed)
            self.data.qvel[self._qvel] = clipped
            self.data.qpos[self._qpos] = before + clipped * self.model.opt.timestep

    def solved(self) -> bool:
        return bool(self.task.solved(*self._state(), self.variant))

    def returns(
        self,
        actions: np.ndarray,
        terminal_weight: float = 0.0,
        terminal_value: pendulum.ExactValue | None = None,
    ) -> np.ndarray:
        """Returns of ``N`` action sequences ``N x H x K`` (sanitised actions) from the current
        state under the true dynamics: a perfect model, for the planner's yardstick. The
        pendulum uses its closed form (gym's velocity clip is not MuJoCo's); the other tasks
        roll MuJoCo itself out (``mujoco.rollout``, the same model, substeps and reward).
        ``terminal_weight``: add that many times the final state's reward at zero action (the
        planner's terminal value); ``terminal_value``: the pendulum's ``exact_value`` of the
        final state (no other task has one)."""
        actions = np.asarray(actions, dtype=np.float64)
        n, h, _ = actions.shape
        if self.task.rewards is None:
            qpos, qvel = self._state()
            return pendulum.rollout_returns(
                qpos[0], qvel[0], actions[..., 0], self.variant, terminal_weight, terminal_value
            )
        if terminal_value is not None:
            raise ValueError(
                f"an exact terminal value exists for the pendulum only, not {self.task.name}"
            )
        ctrl = self.task.actuation(self.variant, actions)  # N x H x K
        physics = np.repeat(ctrl, self.task.substeps, axis=1)
        spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        start = np.empty(mujoco.mj_stateSize(self.model, spec))
        mujoco.mj_getState(self.model, self.data, start, spec)
        states, _ = rollout.rollout(self.model, self._rollout_data(), start, physics)
        nq = self.model.nq
        # the pre-step state of control step t: the start, then the end of step t - 1
        before = np.concatenate(
            [
                np.tile(start, (n, 1, 1)),
                states[:, self.task.substeps - 1 :: self.task.substeps][:, : h - 1],
            ],
            1,
        )
        qpos = before[..., 1 : 1 + nq][..., self._qpos].reshape(n * h, -1)
        qvel = before[..., 1 + nq : 1 + nq + self.model.nv][..., self._qvel].reshape(n * h, -1)
        r = self.task.rewards(qpos, qvel, ctrl.reshape(n * h, -1), self.variant)
        total = r.reshape(n, h).sum(1)
        if terminal_weight:
            final = states[:, -1]
            last_qpos = final[:, 1 : 1 + nq][:, self._qpos]
            last_qvel = final[:, 1 + nq : 1 + nq + self.model.nv][:, self._qvel]
            rest = np.zeros((n, ctrl.shape[-1]))
            total += terminal_weight * self.task.rewards(last_qpos, last_qvel, rest, self.variant)
        return total

    def _rollout_data(self):
        if getattr(self, "_scratch", None) is None or self._scratch[0] is not self.model:
            self._scratch = (self.model, mujoco.MjData(self.model))
        return self._scratch[1]

    def render(self) -> np.ndarray:
        """RGB frame of the current state from the task's ``front`` camera, uint8 [H, W, 3]."""
        if self._renderer is None:
            size = self.image_size * self.task.supersample
            self._renderer = mujoco.Renderer(self.model, size, size)
        self._renderer.update_scene(self.data, camera="front")
        frame = self._renderer.render()
        k = self.task.supersample
        if k == 1:
            return frame.copy()
        n = self.image_size
        mean = frame.reshape(n, k, n, k, 3).mean(axis=(1, 3), dtype=np.float32)
        return np.rint(mean).astype(np.uint8)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
