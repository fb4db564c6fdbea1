"""The terminal value: value iteration with a kernel averager on mean dynamics."""

import json

import numpy as np
import pytest
import torch
from gp_dynamics.value import ValueConfig, ValueFunction, action_set, farthest_points, fit_value


def corridor(goal: float = 1.8):
    """z' = clip(z + 0.1 a, 0, 2), a in [-1, 1]; reward 0 at z >= goal, else -1."""

    def step(query: torch.Tensor):
        z, a = query[:, :1], query[:, 1:]
        return (z + 0.1 * a).clamp(0.0, 2.0), torch.where(z[:, 0] >= goal, 0.0, -1.0)

    return step


def test_value_iteration_finds_the_discounted_steps_to_the_goal():
    gamma = 0.9
    states = torch.linspace(0, 2, 401).reshape(-1, 1)
    value = fit_value(
        corridor(), states, 1, -1.0, 1.0, ValueConfig(gamma=gamma, support_points=201)
    )
    z = torch.linspace(0.0, 1.7, 18).reshape(-1, 1)
    steps = np.ceil((1.8 - z.numpy()[:, 0]) / 0.1 - 1e-9)
    exact = -(1 - gamma**steps) / (1 - gamma)
    got = value(z).numpy()
    assert np.all(np.diff(got) > 0)  # closer to the goal is worth more
    np.testing.assert_allclose(got, exact, atol=0.6)  # the averager blurs by about a step
    assert value(torch.tensor([[1.95]]))[0] > -0.3  # at the goal
    assert value.info["passes"][-1]["iterations"] < ValueConfig().iterations  # converged


def test_holding_actions_sums_the_discounted_rewards_and_blurs_less():
    """Moves smaller than the kernel: each backup blurs the peak at z = 1 (worth 0: stay there)
    and the fixed point amplifies it; a backup over 3 held steps (their rewards added with
    their discounts) blurs less."""
    gamma = 0.97

    def valley(query: torch.Tensor):
        z, a = query[:, :1], query[:, 1:]
        return (z + 0.02 * a).clamp(0.0, 2.0), -(z[:, 0] - 1.0).abs()

    def exact(z: float) -> float:
        total = 0.0
        for t in range(2000):  # the optimal policy: move towards 1 at full speed
            total += gamma**t * -abs(z - 1.0)
            z += float(np.clip(1.0 - z, -0.02, 0.02))
        return total

    states = torch.linspace(0, 2, 41).reshape(-1, 1)
    z = [0.0, 0.5, 0.8, 1.0, 1.3]
    want = np.array([exact(x) for x in z])
    errors = {}
    for hold in (1, 3):
        config = ValueConfig(gamma=gamma, support_points=41, hold=hold)
        got = fit_value(valley, states, 1, -1.0, 1.0, config)(torch.tensor(z)[:, None])
        errors[hold] = np.abs(got.numpy() - want)
    assert errors[1].max() > 1.0  # one-step backups: upright's value more than 1 too low
    assert errors[3].max() < 0.6 * errors[1].max()
    assert errors[3][3] < 0.6  # the peak


def test_far_from_every_support_state_a_state_is_worth_the_worst_known_value():
    states = torch.linspace(0, 2, 101).reshape(-1, 1)
    value = fit_value(corridor(), states, 1, -1.0, 1.0, ValueConfig(gamma=0.9))
    far = float(value(torch.tensor([[40.0]]))[0])
    assert far == pytest.approx(float(value.values.min()), abs=1e-6)
    assert far == pytest.approx(value.constant)


def test_gradient_and_hessian_match_finite_differences():
    g = np.random.default_rng(0)
    value = ValueFunction(
        g.normal(size=(40, 3)), np.array([0.7, 1.1, 0.9]), g.normal(size=40) * 5, -3.0
    )
    z = np.array([0.2, -0.3, 0.4]) * value.lengthscale  # inside the support's cloud
    v, grad, hessian = value.expansion(z)
    assert v == pytest.approx(float(value(torch.from_numpy(z)[None])[0]))
    several = np.stack([z, -z, 3 * z])  # the numpy twin of __call__ (iLQR's line search)
    np.testing.assert_allclose(
        value.values_np(several), value(torch.from_numpy(several)).numpy(), rtol=1e-12
    )

    def f(x):
        return float(value(torch.from_numpy(x)[None])[0])

    h = 1e-5
    eye = np.eye(3) * h
    fd_grad = np.array([(f(z + e) - f(z - e)) / (2 * h) for e in eye])
    np.testing.assert_allclose(grad, fd_grad, rtol=1e-5, atol=1e-7)
    fd_hess = np.array(
        [
            [
                (f(z + a + b) - f(z + a - b) - f(z - a + b) + f(z - a - b)) / (4 * h * h)
                for b in eye
            ]
            for a in eye
        ]
    )
    np.testing.assert_allclose(hessian, fd_hess, rtol=1e-3, atol=1e-3)


def test_round_trip_and_refusals():
    g = np.random.default_rng(1)
    value = ValueFunction(
        g.normal(size=(5, 2)), [1.0, 2.0], g.normal(size=5), -1.0, 1e-3, {"note": 1}
    )
    back = ValueFunction.from_dict(json.loads(json.dumps(value.to_dict())))
    q = torch.from_numpy(g.normal(size=(7, 2)))
    torch.testing.assert_close(back(q), value(q))
    assert back.info == {"note": 1}
    with pytest.raises(ValueError, match="lengthscales"):
        ValueFunction(np.zeros((5, 2)), [1.0], np.zeros(5), 0.0)
    with pytest.raises(ValueError, match="non-finite"):
        ValueFunction(np.zeros((5, 2)), [1.0, 1.0], [0, 0, 0, 0, np.nan], 0.0)
    with pytest.raises(ValueError, match="> 0"):
        ValueFunction(np.zeros((5, 2)), [1.0, -1.0], np.zeros(5), 0.0)
    with pytest.raises(ValueError, match="gamma"):
        ValueConfig(gamma=1.0)

    def broken(query):
        return query[:, :1] * np.nan, query[:, 0]

    with pytest.raises(ValueError, match="non-finite"):
        fit_value(broken, torch.zeros(10, 1), 1, -1.0, 1.0)


def test_support_and_action_set_cover_their_spaces():
    states = torch.cat([torch.zeros(500, 2), torch.tensor([[5.0, 5.0], [-5.0, 5.0]])])
    chosen = farthest_points(states, 3, seed=0)
    assert len(set(chosen.tolist())) == 3
    assert {500, 501} <= set(chosen.tolist())  # the outliers are covered, not the crowd
    box = action_set(np.array([-1.0, -2.0, 0.0]), np.array([1.0, 2.0, 3.0]), 12, seed=0)
    assert box.shape == (12, 3)
    assert (box >= torch.tensor([-1.0, -2.0, 0.0])).all()
    assert (box <= torch.tensor([1.0, 2.0, 3.0])).all()
    torch.testing.assert_close(box[0], torch.tensor([0.0, 0.0, 1.5], dtype=box.dtype))
    corners = {tuple(r) for r in box[1:9].tolist()}
    assert len(corners) == 8
    one = action_set(np.array([-2.0]), np.array([2.0]), 5)
    torch.testing.assert_close(one[:, 0], torch.linspace(-2, 2, 5))
