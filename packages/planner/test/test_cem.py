"""planner core: CEM finds optima, ranks non-finite returns last, warm-starts; policies seeded."""

import dataclasses
import subprocess
import sys

import numpy as np
import pytest
import torch

from planner.cem import CEM, CEMConfig
from planner.policies import PlannerConfig, labels_corners, make_policy


def test_cem_finds_the_optimum_of_a_quadratic():
    target = torch.linspace(-1.5, 1.5, 8).reshape(8, 1)
    config = CEMConfig(horizon=8, candidates=400, elites=40, iterations=30)
    result = CEM(config, seed=0).plan(lambda a: -((a - target) ** 2).sum((1, 2)))
    torch.testing.assert_close(result.actions, target, atol=0.05, rtol=0)
    assert result.iterations < 30  # early stop on the first action's elite std


def test_cem_respects_limits_and_ranks_nan_last():
    config = CEMConfig(horizon=3, candidates=200, elites=20, iterations=10)

    def objective(a):  # best at +5 (outside the limits); NaN for negative first actions
        r = -((a - 5.0) ** 2).sum((1, 2))
        return torch.where(a[:, 0, 0] < 0, torch.full_like(r, float("nan")), r)

    result = CEM(config, seed=1).plan(objective)
    assert torch.all(result.actions <= 2.0) and float(result.actions[0, 0]) > 1.5
    assert np.isfinite(result.predicted_return)


def test_warm_start_shifts_the_previous_plan():
    config = CEMConfig(
        horizon=4, candidates=50, elites=5, iterations=1, warm_start=True, initial_std=1e-6
    )
    cem = CEM(config, seed=0)
    first = cem.plan(lambda a: a.sum((1, 2)))
    second = cem.plan(lambda a: a.sum((1, 2)))
    torch.testing.assert_close(second.actions[:-1], first.actions[1:], atol=1e-4, rtol=0)


def test_bad_cem_settings_are_rejected():
    with pytest.raises(ValueError, match="elites"):
        CEMConfig(candidates=10, elites=20)


def test_random_policy_is_a_function_of_seed_and_frame_stamp():
    stamps = [50_000_000 * k for k in range(200)]
    p1, p2 = make_policy(PlannerConfig(seed=4)), make_policy(PlannerConfig(seed=4))
    seq1 = np.array([p1.act(t) for t in stamps])
    seq2 = np.array([p2.act(t) for t in reversed(stamps)])[::-1]  # any order, same actions
    np.testing.assert_array_equal(seq1, seq2)
    np.testing.assert_array_equal(p1.act(stamps[7]), seq1[7])  # a repeated frame: same action
    assert np.all(np.abs(seq1) <= 2.0) and seq1.std() > 0.9
    other = np.array([make_policy(PlannerConfig(seed=5)).act(t) for t in stamps])
    assert not np.allclose(other, seq1)
    wide = make_policy(PlannerConfig(seed=4, action_dim=3)).act(stamps[3])
    assert wide.shape == (3,) and len(set(wide)) == 3
    assert np.all(make_policy(PlannerConfig(policy="zero")).act(stamps[1]) == 0)


def test_core_imports_no_ros():
    code = "import sys, planner.cem, planner.policies; assert 'rclpy' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


def test_corners_find_a_full_push_that_samples_around_the_mean_miss():
    """A shallow two-peak objective (as a success model's log p next to hanging): a broad small
    bump near zero and a higher, narrower peak at full torque held for the whole horizon. The
    live planner's CEM sampling around zero settles on the bump for every seed; with
    ``corners`` the held corner is scored every iteration, kept among the elites, and the plan
    goes there. Corners stay in the box and are all 2^K for small K, sampled for large K."""

    def objective(a):
        bump = -0.5 * ((a - 0.3) ** 2).mean((1, 2))
        peak = 1.0 - 2.0 * ((a + 2.0) ** 2).mean((1, 2))
        return torch.maximum(bump, peak)

    live = dataclasses.replace(PlannerConfig(corners=True).cem(), warm_start=False)
    assert not PlannerConfig().corners and not CEMConfig().corners  # off unless on labels
    assert labels_corners(None, labels=True) and labels_corners(None, labels=False) is None
    assert labels_corners(False, labels=True) is False  # the user's choice wins
    for seed in range(5):
        plain = CEM(dataclasses.replace(live, corners=False), seed=seed).plan(objective)
        assert float(plain.actions.mean()) > -0.5
        cornered = CEM(live, seed=seed).plan(objective)
        assert float(cornered.actions.mean()) < -1.5 and cornered.predicted_return > 0.5
    corners = CEM(live, action_dim=2, seed=0)._corners(2)
    assert corners.shape == (4, 2) and set(corners.flatten().tolist()) == {-2.0, 2.0}
    many = CEM(live, action_dim=6, seed=0)._corners(6)  # 64 corners > a quarter of 100
    assert many.shape == (25, 6) and torch.all(many.abs() == 2.0)
