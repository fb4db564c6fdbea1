"""reward: labels - planning on the success model's log-probability over the GP transitions."""

import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))
from gp_dynamics.labelled import LabelledMean  # noqa: E402
from gp_dynamics.posterior import GPPosterior, snapshot  # noqa: E402
from gp_dynamics.success import fit_success, quadratic_form  # noqa: E402
from test_snapshot import _problem  # noqa: E402 (the snapshot tests' GP problem)


def success_model(seed=0):
    rng = np.random.default_rng(seed)
    s = rng.normal(size=(2000, 3))
    a = rng.uniform(-2, 2, size=(2000, 1))
    y = ((s**2).sum(1) + 0.1 * a[:, 0] ** 2 < 1.5).astype(float)
    return fit_success(s, a, y)


def labelled():
    x, nxt, reward, th, rh = _problem()
    success = success_model()
    mean = LabelledMean(
        snapshot(GPPosterior(th, x, nxt.T)),
        snapshot(GPPosterior(rh, x, reward[None])),
        success,
        dtype=torch.float64,
    )
    return mean, success


def test_quadratic_form_equals_the_logits():
    success = success_model()
    Q, q, c = quadratic_form(success)
    z = np.random.default_rng(1).normal(size=(20, 4))
    direct = np.einsum("ni,ij,nj->n", z, Q, z) + z @ q + c
    np.testing.assert_allclose(direct, success.logits(z[:, :3], z[:, 3:]), atol=1e-9)


def test_rollout_scores_log_success_along_the_gp_trajectory():
    mean, success = labelled()
    start = torch.tensor([0.3, -0.2, 0.1], dtype=torch.float64)
    actions = torch.rand(10, 8, 1, dtype=torch.float64) * 4 - 2
    state, total = start.expand(10, -1), torch.zeros(10, dtype=torch.float64)
    for t in range(8):
        r = success.log_probability(state.numpy(), actions[:, t].numpy())
        total += torch.from_numpy(r)
        state, _ = mean(torch.cat([state, actions[:, t]], 1))
    torch.testing.assert_close(mean.rollout_returns(start, actions), total, atol=1e-8, rtol=0)
    assert mean.reward_constant == 0.0


def test_closed_form_derivatives_match_autograd():
    mean, _ = labelled()
    x = torch.tensor([[0.4, -0.3, 0.2, 0.5], [1.5, 0.2, -0.7, -1.0]], dtype=torch.float64)
    _, reward, _, grad, hessian = mean.expansion(x)
    for i in range(len(x)):
        xi = x[i : i + 1].clone().requires_grad_(True)

        def f(v):
            return mean.success_reward(v)[0].sum()

        g = torch.autograd.functional.jacobian(f, xi)[0]
        h = torch.autograd.functional.hessian(f, xi)[0, :, 0, :]
        torch.testing.assert_close(grad[i], g, atol=1e-9, rtol=1e-7)
        torch.testing.assert_close(hessian[i], h, atol=1e-9, rtol=1e-7)


def test_float32_snapshot_as_the_planner_node_builds_it():
    from planner.methods import MethodPlanner

    x, nxt, reward, th, rh = _problem()
    mean = LabelledMean(
        snapshot(GPPosterior(th, x, nxt.T)),
        snapshot(GPPosterior(rh, x, reward[None])),
        success_model(),
    )  # float32, as the planner node's
    x32 = torch.tensor([[0.4, -0.3, 0.2, 0.5]])
    nxt32, r32, _, grad, hessian = mean.expansion(x32)
    assert grad.dtype == torch.float64 and torch.isfinite(hessian).all()
    assert mean.rollout_returns(torch.zeros(3), torch.zeros(4, 5, 1)).dtype == torch.float32
    del nxt32, r32
    from planner.cem import CEMConfig
    from planner.ilqr import ILQRConfig

    planner = MethodPlanner(
        CEMConfig(horizon=6, candidates=20, elites=5, iterations=2, keep_elites=2),
        ILQRConfig(6),
        1,
    )
    for method in ("cem", "ilqr", "cem_ilqr"):  # every live method on a float32 snapshot
        plan = planner.plan(method, mean, np.array([0.4, -0.3, 0.2]))
        assert plan.actions.shape == (6, 1) and np.isfinite(plan.predicted_return)
        assert plan.predicted_return <= 0.0


def test_ilqr_model_uses_the_success_reward():
    from planner.gp_model import MeanModel

    mean, success = labelled()
    model = MeanModel(mean)
    x, u = np.array([0.4, -0.3, 0.2]), np.array([0.5])
    nxt, cost = model.step(x, u)
    assert np.isclose(cost, -success.log_probability(x[None], u[None])[0], atol=1e-12)
    expected, _ = mean(torch.from_numpy(np.concatenate([x, u])[None]))
    np.testing.assert_allclose(nxt, expected[0].numpy(), atol=1e-9)
    xs, us = np.stack([x, -x, 0.5 * x]), np.array([[0.5], [-1.0], [0.0]])
    nexts, costs = model.step_batch(xs, us)  # the line search's batch: the same, row by row
    for i in range(3):
        one_next, one_cost = model.step(xs[i], us[i])
        np.testing.assert_allclose(nexts[i], one_next, atol=1e-12)
        assert np.isclose(costs[i], one_cost, atol=1e-12)


def test_the_planner_reads_the_success_model_from_the_snapshot_and_refuses_bad_ones():
    """What the planner node does with a DynamicsSnapshot's reward_source / success_model."""
    import json

    import pytest
    from dlgpd_interfaces.msg import DynamicsSnapshot
    from gp_dynamics.snapshot_msg import msg_to_success

    success = success_model()
    assert msg_to_success(DynamicsSnapshot(reward_source="dense")) is None
    assert msg_to_success(DynamicsSnapshot()) is None  # an older gp_dynamics: dense
    good = DynamicsSnapshot(reward_source="labels", success_model=json.dumps(success.to_dict()))
    np.testing.assert_allclose(msg_to_success(good).weights, success.weights)
    broken = success.to_dict() | {"bias": float("nan")}
    bad = [
        (DynamicsSnapshot(reward_source="sparse"), "reward_source"),
        (DynamicsSnapshot(reward_source="labels", success_model="{"), "not a usable"),
        (DynamicsSnapshot(reward_source="labels", success_model=json.dumps(broken)), "finite"),
    ]
    for msg, reason in bad:
        with pytest.raises(ValueError, match=reason):
            msg_to_success(msg)
