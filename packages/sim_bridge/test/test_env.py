"""sim_bridge core: physics against gym's closed form, rendering, command sanitising."""

import math
import subprocess
import sys

import numpy as np
import pytest

from sim_bridge import pendulum
from sim_bridge.config import SimConfig
from sim_bridge.env import PendulumEnv, sanitize_effort


@pytest.mark.parametrize("variant", sorted(pendulum.VARIANTS))
def test_mujoco_follows_gym_equations(variant):
    env = PendulumEnv(variant, seed=3)
    rng = np.random.default_rng(11)
    theta, theta_dot = env.reset("random")
    clipped = 0
    for _ in range(200):
        u = float(rng.uniform(-2.5, 2.5))  # beyond the limit too: the env clips like gym
        effort, _ = sanitize_effort([u])
        expected_reward = pendulum.reward(
            theta, theta_dot, float(np.clip(env.variant.action_sign * effort, -2, 2))
        )
        result = env.step(effort)
        theta, theta_dot = pendulum.reference_step(theta, theta_dot, effort, env.variant)
        clipped += abs(theta_dot) == pendulum.MAX_SPEED
        assert abs(env.pole_angle() - theta) < 1e-6
        assert abs(env.angular_velocity() - theta_dot) < 1e-6
        assert result.reward == pytest.approx(expected_reward, abs=1e-9)
    assert env.time == pytest.approx(200 * pendulum.DT)


@pytest.mark.parametrize("variant", sorted(pendulum.VARIANTS))
def test_vectorised_rollout_returns_equal_mujoco_episodes(variant):
    """The perfect model of the yardstick planner is the simulator, candidate by candidate."""
    rng = np.random.default_rng(5)
    efforts = rng.uniform(-3.0, 3.0, size=(4, 40))  # beyond the torque limit too
    start = (2.5, -6.0)
    returns = pendulum.rollout_returns(*start, efforts, pendulum.get_variant(variant))
    for row, expected in zip(efforts, returns, strict=True):
        env = PendulumEnv(variant)
        env.reset(start)
        total = sum(env.step(sanitize_effort([u])[0]).reward for u in row)
        assert total == pytest.approx(expected, abs=1e-6)
    assert len(set(np.round(returns, 6))) == 4


@pytest.mark.parametrize("variant", ["standard", "mass_1.5"])
def test_exact_value_satisfies_bellman_off_its_grid(variant):
    """The yardstick's exact terminal value is a fixed point of the true Bellman backup, also
    between grid points (what a plan's final state hits), and ranks upright above hanging."""
    v = pendulum.get_variant(variant)
    value = pendulum.exact_value(v, 0.97, angles=61, velocities=49, actions=11)
    assert value.iterations < 3000  # converged
    rng = np.random.default_rng(2)
    th, dot = rng.uniform(-math.pi, math.pi, 500), rng.uniform(-8.0, 8.0, 500)
    backups = []
    for u in np.linspace(-2.0, 2.0, 11):
        efforts = np.full((500, 1), u)
        nxt = [pendulum.reference_step(a, b, u, v) for a, b in zip(th, dot, strict=True)]
        reward = [
            pendulum.reward(a, b, float(np.clip(u, -2, 2))) for a, b in zip(th, dot, strict=True)
        ]
        end = np.array(nxt).T
        backups.append(np.array(reward) + 0.97 * value(*end))
        # rollout_returns adds the value of the final state it reaches
        with_value = pendulum.rollout_returns(th[0], dot[0], efforts[:1], v, terminal_value=value)
        assert with_value[0] == pytest.approx(reward[0] + value(*end[:, :1])[0], abs=1e-9)
    residual = np.abs(np.max(backups, axis=0) - value(th, dot))
    spread = value.values.max() - value.values.min()
    assert np.median(residual) < 1e-3 * spread, np.median(residual)
    assert float(value(0.0, 0.0)) > -0.5  # upright at rest: nothing left to gain
    assert float(value(math.pi, 0.0)) < -100  # hanging: a swing-up still to pay for
    with pytest.raises(ValueError, match="gamma"):
        pendulum.exact_value(v, 1.0)


def test_velocity_clip_matches_gym():
    env = PendulumEnv("mass_0.2")
    env.reset((0.0, 7.9))
    theta, theta_dot = 0.0, 7.9
    for _ in range(20):
        env.step(2.0)
        theta, theta_dot = pendulum.reference_step(theta, theta_dot, 2.0, env.variant)
        assert abs(env.angular_velocity()) <= pendulum.MAX_SPEED
        assert env.pole_angle() == pytest.approx(theta, abs=1e-9)
    assert theta_dot == pendulum.MAX_SPEED  # the clip was exercised


def test_inverted_action_pushes_the_other_way():
    std, inv = PendulumEnv("standard"), PendulumEnv("inverted_action")
    for env in (std, inv):
        env.reset((math.pi, 0.0))
        env.step(2.0)
    assert std.angular_velocity() == pytest.approx(-inv.angular_velocity())
    assert std.angular_velocity() > 0


def test_heavier_pole_accelerates_less():
    light, heavy = PendulumEnv("standard"), PendulumEnv("mass_1.5")
    for env in (light, heavy):
        env.reset((math.pi, 0.0))
        env.step(2.0)
    assert heavy.angular_velocity() == pytest.approx(light.angular_velocity() / 1.5, rel=1e-6)


def test_same_state_same_picture_and_pole_visible():
    a, b = PendulumEnv(seed=1), PendulumEnv(seed=2)
    a.reset((0.7, 1.0))
    b.reset((0.7, -3.0))  # velocity is not visible in one frame
    frame = a.render()
    assert frame.shape == (64, 64, 3) and frame.dtype == np.uint8
    np.testing.assert_array_equal(frame, b.render())
    background = frame[0, 0].astype(int)
    assert background.min() > 200  # light background
    dark = (np.abs(frame.astype(int) - background).sum(axis=-1) > 150).sum()
    assert dark > 60  # the pole covers a clear area
    a.reset((-0.7, 0.0))
    assert (a.render() != frame).any()


def test_upright_pole_is_above_the_pivot():
    env = PendulumEnv()
    env.reset((0.0, 0.0))
    up = env.render()
    env.reset((math.pi, 0.0))
    down = env.render()
    red = lambda img: img[..., 0].astype(int) - img[..., 1] > 80  # noqa: E731
    rows_up = np.nonzero(red(up).any(axis=1))[0]
    rows_down = np.nonzero(red(down).any(axis=1))[0]
    assert rows_up.mean() < 32 < rows_down.mean()  # image row 0 is the top


@pytest.mark.parametrize(
    ("command", "effort", "problem"),
    [
        ([0.5], 0.5, ""),
        ([2.0], 2.0, ""),
        ([5.0], 2.0, "clipped"),
        ([-9.0], -2.0, "clipped"),
        ([float("nan")], 0.0, "nonfinite"),
        ([float("inf")], 0.0, "nonfinite"),
        ([], 0.0, "length"),
        ([1.0, 2.0], 0.0, "length"),
    ],
)
def test_sanitize_effort(command, effort, problem):
    assert sanitize_effort(command) == (effort, problem)


def test_reset_distributions_and_seeding():
    env = PendulumEnv(seed=5)
    starts = np.array([env.reset("random") for _ in range(300)])
    assert starts[:, 0].min() >= -math.pi and starts[:, 0].max() <= math.pi
    assert starts[:, 1].min() >= -8 and starts[:, 1].max() <= 8
    assert starts[:, 1].std() > 3  # U(-8, 8) has std 4.6
    swing = np.array([env.reset("swingup") for _ in range(50)])
    assert np.all(np.abs(swing[:, 0] - math.pi) <= 0.05)
    assert np.all(np.abs(swing[:, 1]) <= 0.05)
    again = PendulumEnv(seed=5)
    np.testing.assert_array_equal(starts[0], again.reset("random"))


def test_bad_settings_are_rejected_with_reasons():
    with pytest.raises(ValueError, match="unknown pendulum variant 'heavy'"):
        PendulumEnv("heavy")
    with pytest.raises(ValueError, match="mode must be one of"):
        SimConfig(mode="fast")
    with pytest.raises(ValueError, match="theta_dot must be within"):
        PendulumEnv().reset((0.0, 9.0))
    with pytest.raises(ValueError, match="finite"):
        PendulumEnv().reset((float("nan"), 0.0))


def test_core_imports_no_ros():
    code = (
        "import sys; import sim_bridge.env, sim_bridge.config, sim_bridge.pendulum, sim_bridge.tasks; "
        "assert 'rclpy' not in sys.modules, 'core imported rclpy'"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
