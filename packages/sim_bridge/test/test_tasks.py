"""The task layer: every task's physics against its reference equations (the pendulum's: gym's
closed form), action sanitising, variants, starts, rendering and the perfect model."""

import math

import mujoco
import numpy as np
import pytest

from sim_bridge import cartpole, pendulum, reacher
from sim_bridge.env import PendulumEnv
from sim_bridge.tasks import TASKS, TaskEnv, get_task, sanitize_action


def test_registry_names_every_task_and_refuses_unknown_ones():
    assert set(TASKS) == {"pendulum", "cartpole", "reacher"}
    assert [TASKS[t].action_dim for t in ("pendulum", "cartpole", "reacher")] == [1, 1, 2]
    with pytest.raises(ValueError, match="unknown task 'acrobot'; expected one of"):
        get_task("acrobot")
    with pytest.raises(ValueError, match="unknown reacher variant 'mass_1.5'"):
        TaskEnv("reacher", "mass_1.5")


@pytest.mark.parametrize("variant", ["standard", "mass_1.5", "inverted_action"])
def test_the_pendulum_task_follows_gyms_equations_and_the_scalar_env_is_the_same(variant):
    """TaskEnv("pendulum") steps as gym's closed form (velocity clip included), and
    PendulumEnv (the scalar API over it) gives the same states, rewards and frames."""
    rng = np.random.default_rng(7)
    new, old = TaskEnv("pendulum", variant, 32, seed=3), PendulumEnv(variant, 32, seed=3)
    for episode in range(3):
        start = "random" if episode else "swingup"
        qpos, qvel = new.reset(start)
        assert (qpos[0], qvel[0]) == old.reset(start)
        theta, theta_dot = float(qpos[0]), float(qvel[0])
        for _ in range(40):
            effort = float(rng.uniform(-3, 3))  # beyond the limit too
            action, _ = sanitize_action([effort], new.task)
            expected = pendulum.reward(
                theta, theta_dot, new.task.actuation(new.variant, action)[0]
            )
            step = new.step(action)
            assert step.reward == pytest.approx(expected, abs=1e-12)
            assert old.step(float(action[0])).reward == step.reward
            theta, theta_dot = pendulum.reference_step(theta, theta_dot, action[0], new.variant)
            qpos, qvel = new.state()
            assert abs(qpos[0] - theta) < 1e-6 and abs(qvel[0] - theta_dot) < 1e-6
            assert old.state() == (qpos[0], qvel[0])
        assert np.array_equal(new.render(), old.render())


def test_sanitize_action_counts_what_was_wrong():
    reach = get_task("reacher")
    assert sanitize_action([0.5, -0.5], reach)[1] == ""
    action, why = sanitize_action([0.5], reach)
    assert why == "length" and action.tolist() == [0.0, 0.0]
    action, why = sanitize_action([0.5, float("nan")], reach)
    assert why == "nonfinite" and action.tolist() == [0.0, 0.0]
    action, why = sanitize_action([3.0, -0.2], reach)
    assert why == "clipped" and action.tolist() == [1.0, -0.2]


def _random_states(n, joints, speed, seed):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        yield rng.uniform(-math.pi, math.pi, joints), rng.uniform(-speed, speed, joints), rng


@pytest.mark.parametrize("variant", sorted(cartpole.VARIANTS))
def test_cartpole_accelerations_match_its_equations_of_motion(variant):
    env = TaskEnv("cartpole", variant)
    for qpos, qvel, rng in _random_states(50, 2, 4.0, 1):
        qpos[0] = rng.uniform(-1.2, 1.2)  # inside the rail: no limit force
        action = rng.uniform(-1, 1, 1)
        env.set_state(qpos, qvel)
        ctrl = env.task.actuation(env.variant, action)
        env.data.ctrl[:] = ctrl
        mujoco.mj_forward(env.model, env.data)
        expected = cartpole.reference_accelerations(qpos, qvel, ctrl, env.variant)
        np.testing.assert_allclose(env.data.qacc, expected, rtol=1e-9, atol=1e-9)
    assert cartpole.VARIANTS["inverted_action"].action_sign == -1.0


def test_cartpole_swings_the_way_physics_says():
    """Pole hanging at rest stays hanging; pushed right, the cart moves right and the hanging
    pole swings back (left of the cart); DMC's reward is 0 hanging-and-still-ish and 1 at the
    solved state, and the rail holds the cart."""
    env = TaskEnv("cartpole")
    env.reset(([0.0, math.pi], [0.0, 0.0]))
    for _ in range(20):
        env.step(np.zeros(1))
    qpos, qvel = env.state()
    assert abs(qpos[0]) < 1e-9 and abs(float(cartpole.angle_normalize(qpos[1] - math.pi))) < 1e-6
    for _ in range(4):
        env.step(np.ones(1))
    qpos, qvel = env.state()
    assert qpos[0] > 0.05 and qvel[0] > 0
    assert float(cartpole.angle_normalize(qpos[1])) > 0 - math.pi  # defined
    assert cartpole.reward([0, 0], [0, 0], [0]) == pytest.approx(1.0)
    assert cartpole.reward([0, math.pi], [0, 0], [0]) == pytest.approx(0.0, abs=1e-12)
    assert 0.1 < cartpole.reward([0, 0], [0, 5.0], [1.0]) < 0.5
    env.reset(([1.9, 0.0], [0.0, 0.0]))
    for _ in range(100):
        env.step(np.ones(1))
    assert env.state()[0][0] < cartpole.RAIL + 0.1


@pytest.mark.parametrize("variant", sorted(reacher.VARIANTS))
def test_reacher_mass_matrix_and_forces_match_the_two_link_equations(variant):
    env = TaskEnv("reacher", variant)
    for qpos, qvel, _ in _random_states(50, 2, 5.0, 2):
        env.set_state(qpos, qvel)
        full = np.zeros((2, 2))
        mujoco.mj_fullM(env.model, env.data, full)
        mass, bias = reacher.reference_dynamics(qpos, qvel, env.variant)
        np.testing.assert_allclose(full, mass, rtol=1e-9, atol=1e-12)
        passive_and_bias = env.data.qfrc_bias - env.data.qfrc_passive
        np.testing.assert_allclose(passive_and_bias, bias, rtol=1e-9, atol=1e-12)


def test_reacher_fingertip_targets_motors_and_starts():
    env = TaskEnv("reacher", seed=4)
    tip = env.data.site("fingertip").xpos
    for qpos, qvel, _ in _random_states(20, 2, 1.0, 3):
        env.set_state(qpos, qvel)
        np.testing.assert_allclose(tip[[0, 2]], reacher.fingertip(qpos), atol=1e-12)
    for name, v in reacher.VARIANTS.items():
        pose = reacher.inverse_kinematics(v.target)
        np.testing.assert_allclose(reacher.fingertip(pose), v.target, atol=1e-12)
        env.set_variant(name)
        env.reset("goal")
        assert env.solved(), name
        env.reset("swingup")
        assert not env.solved()
        assert reacher.reward_of(env.state()[0], [0, 0], v.target) < -0.5
    swapped = TaskEnv("reacher", "swapped_motors")
    assert swapped.task.actuation(swapped.variant, np.array([0.3, -0.7])).tolist() == [-0.7, 0.3]
    with pytest.raises(ValueError, match="out of reach"):
        reacher.inverse_kinematics((2.0, 0.0))


@pytest.mark.parametrize("task", sorted(TASKS))
def test_every_task_renders_its_state_and_resets_from_its_distributions(task):
    env = TaskEnv(task, image_size=64, seed=5)
    frames = []
    for start in ("random", "swingup", "goal"):
        env.reset(start)
        frame = env.render()
        assert frame.shape == (64, 64, 3) and frame.dtype == np.uint8
        frames.append(frame)
        assert (frame < 200).any(axis=2).mean() > 0.01  # the body is in the picture
    assert not np.array_equal(frames[1], frames[2])  # hanging / stretched vs solved differ
    if task == "reacher":
        green = (frames[0][..., 1] > 120) & (frames[0][..., 0] < 80)
        assert green.sum() > 4, "the target is drawn"
    env.close()


@pytest.mark.parametrize(("task", "joint"), [("cartpole", 1), ("reacher", 1)])
def test_supersampled_frames_are_area_means_and_change_smoothly_with_a_slow_edge(task, joint):
    """The cart-pole and the reacher render at Task.supersample times the frame size and
    average it down: a frame is the block mean of the big render, and a pole or link moving
    0.02 rad a step (0.4 rad/s at 20 Hz) changes each 32 px frame by nearly the same amount,
    where a direct render flips whole pixels (the change's spread was 24-25 % of its size)."""
    env = TaskEnv(task, image_size=64)
    k = env.task.supersample
    assert k > 1 and get_task("pendulum").supersample == 1
    big = mujoco.Renderer(env.model, 64 * k, 64 * k)
    changes, last = [], None
    for step in range(30):
        env.data.qpos[:] = 0.0
        env.data.qpos[joint] = 0.1 + 0.02 * step
        mujoco.mj_forward(env.model, env.data)
        frame = env.render()
        assert frame.shape == (64, 64, 3) and frame.dtype == np.uint8
        if step == 0:
            big.update_scene(env.data, camera="front")
            blocks = big.render().reshape(64, k, 64, k, 3).mean(axis=(1, 3))
            assert np.abs(frame - blocks).max() <= 0.5 + 1e-4
        gray = frame.astype(np.float64).mean(-1).reshape(32, 2, 32, 2).mean(axis=(1, 3))
        if last is not None:
            changes.append(np.abs(gray - last).sum())
        last = gray
    big.close()
    env.close()
    changes = np.array(changes)
    assert changes.min() > 0 and changes.std() / changes.mean() < 0.1


@pytest.mark.parametrize(
    ("task", "variant"),
    [("pendulum", "mass_1.5"), ("cartpole", "inverted_action"), ("reacher", "swapped_motors")],
)
def test_the_perfect_model_returns_what_stepping_the_env_earns(task, variant):
    """TaskEnv.returns (the yardstick's objective) on N sequences equals the rewards that
    stepping the env through each sequence earns, from a mid-episode state (rail limits too)."""
    env = TaskEnv(task, variant, image_size=16, seed=6)
    env.reset("random")
    for _ in range(3):
        env.step(np.full(env.task.action_dim, 0.3))
    start = env.state()
    rng = np.random.default_rng(1)
    limit = np.asarray(env.task.action_limit)
    actions = rng.uniform(-limit, limit, (5, 12, env.task.action_dim))
    actions[0] = limit  # full push: the cart reaches its rail end
    predicted = env.returns(actions)
    for k in range(5):
        env.set_state(*start)
        earned = sum(env.step(a).reward for a in actions[k])
        assert predicted[k] == pytest.approx(earned, rel=1e-9, abs=1e-9)
        env.set_state(*start)


def test_success_needs_the_last_window_in_the_band_and_held_from_says_where_it_began():
    """The pendulum's band is reward > -1, the other tasks' the solved flags; a trial succeeds
    when its last SUCCESS_WINDOW steps are in it, and held_from is the step its final run in the
    band began (a late step: caught on a second arrival), None when it ended out of the band."""
    from sim_bridge.tasks import SUCCESS_WINDOW, held_from

    pendulum, cartpole = get_task("pendulum"), get_task("cartpole")
    w = SUCCESS_WINDOW
    caught_early = [-9.0] * 70 + [-0.1] * 80  # up at step 70 and held
    caught_late = [-9.0] * 70 + [-0.1] * 20 + [-12.0] * 35 + [-0.1] * 25  # fell, back at 125
    too_late = caught_late[:-1] + [-0.1]
    too_late[125] = -1.5  # the second catch one step short of the window
    assert pendulum.trial_success(caught_early, [])
    assert pendulum.held_from(caught_early, []) == 70
    assert pendulum.trial_success(caught_late, [])
    assert pendulum.held_from(caught_late, []) == 150 - w
    assert not pendulum.trial_success(too_late, [])
    assert pendulum.held_from(too_late, []) == 150 - w + 1
    fell = caught_early[:-1] + [-1.0]  # -1 itself is outside the band
    assert not pendulum.trial_success(fell, []) and pendulum.held_from(fell, []) is None
    assert not pendulum.trial_success([-0.1] * (w - 1), [])  # shorter than the window
    # solved-flag tasks ignore the rewards
    flags = [False] * 100 + [True] * w
    assert cartpole.trial_success([0.0] * len(flags), flags)
    assert cartpole.held_from([0.0] * len(flags), flags) == 100
    assert not cartpole.trial_success([1.0] * len(flags), flags[:-1] + [False])
    assert held_from([]) is None and held_from([True]) == 0 and held_from([True, False]) is None
