"""The recurrent GP's means as an iLQR model: steps equal ``RGPMean.step``, the closed-form
Jacobians and reward Hessian equal autograd's, for lags 1 to 3; iLQR lowers the cost on it."""

import numpy as np
import pytest
import torch
from gp_dynamics.rgp import RGPConfig, RGPDynamics, RGPMean, input_dim

from planner.gp_model import RGPMeanModel
from planner.ilqr import ILQR, ILQRConfig


def random_rgp(d: int, k: int, lag: int, seed: int = 3) -> RGPMean:
    """An RGP with non-trivial hyperparameters and variational means (as test_rgp's)."""
    torch.manual_seed(seed)
    din = input_dim(d, k, lag)
    model = RGPDynamics(d, k, RGPConfig(lag=lag, inducing=16), torch.randn(16, din))
    with torch.no_grad():
        model.predict(torch.zeros(1, din))  # gpytorch initialises the variational means here
        for gp in (model.transition, model.reward):
            strategy = gp.variational_strategy
            base = getattr(strategy, "base_variational_strategy", strategy)
            base._variational_distribution.variational_mean.normal_()
            kernel = gp.covar_module
            kernel.base_kernel.lengthscale = 0.5 + torch.rand_like(kernel.base_kernel.lengthscale)
    model.eval()
    return RGPMean(model)


@pytest.mark.parametrize("d, k, lag", [(3, 1, 1), (3, 2, 2), (2, 2, 3)])
def test_steps_jacobians_and_reward_hessian_equal_autograd(d, k, lag):
    mean = random_rgp(d, k, lag)
    model = RGPMeanModel(mean)
    s = model.state_dim
    rng = np.random.default_rng(0)
    states, actions = rng.normal(size=(6, s)), rng.uniform(-1, 1, size=(5, k))
    got_next, got_cost = model.step_batch(states[:-1], actions)
    want_next, want_reward = mean.step(torch.from_numpy(states[:-1]), torch.from_numpy(actions))
    np.testing.assert_allclose(got_next, want_next.numpy(), atol=1e-10)
    np.testing.assert_allclose(got_cost, -want_reward.numpy(), atol=1e-10)
    one = model.step(states[0], actions[0])
    np.testing.assert_allclose(one[0], got_next[0], atol=1e-12)
    assert one[1] == pytest.approx(got_cost[0])
    e = model.linearize(states, actions)
    for t in range(5):
        x = torch.from_numpy(np.concatenate([states[t], actions[t]]))

        def nxt(v):
            return mean.step(v[None, :s], v[None, s:])[0][0]

        def reward(v):
            return mean.step(v[None, :s], v[None, s:])[1][0]

        jac = torch.autograd.functional.jacobian(nxt, x).numpy()
        np.testing.assert_allclose(e.fx[t], jac[:, :s], atol=1e-9)
        np.testing.assert_allclose(e.fu[t], jac[:, s:], atol=1e-9)
        grad = torch.autograd.functional.jacobian(reward, x).numpy()
        np.testing.assert_allclose(e.lx[t], -grad[:s], atol=1e-9)
        np.testing.assert_allclose(e.lu[t], -grad[s:], atol=1e-9)
        hess = torch.autograd.functional.hessian(reward, x).numpy()
        np.testing.assert_allclose(model.derivatives(x.numpy()[None])[1][0], hess, atol=1e-9)
        # the cost Hessian given to iLQR is -hess with its eigenvalues clipped at 1e-4
        cost_h = np.block([[e.lxx[t], e.lux[t].T], [e.lux[t], e.luu[t]]])
        values, vectors = np.linalg.eigh(-hess)
        clipped = (vectors * np.maximum(values, 1e-4)) @ vectors.T
        np.testing.assert_allclose(cost_h, clipped, atol=1e-9)
        assert np.linalg.eigvalsh(cost_h).min() >= 1e-4 - 1e-12


def test_ilqr_lowers_the_cost_on_the_rgp_within_the_box():
    mean = random_rgp(3, 2, 2, seed=5)
    model = RGPMeanModel(mean)
    ilqr = ILQR(ILQRConfig(horizon=8, iterations=20, action_low=-1.0, action_high=1.0), 2)
    x0 = np.random.default_rng(1).normal(size=model.state_dim)
    _, before = ILQR.rollout(model, x0, np.zeros((8, 2)))
    result = ilqr.plan(model, x0)
    assert result.accepted > 0 and result.cost < before - 1e-3
    assert np.abs(result.actions).max() <= 1.0
    _, replayed = ILQR.rollout(model, x0, result.actions)
    assert replayed == pytest.approx(result.cost)


def test_a_model_of_another_size_is_refused():
    mean = random_rgp(3, 1, 1)
    mean.action_dim = 2  # as if the inputs were built for another action size
    with pytest.raises(ValueError, match="RGP inputs"):
        RGPMeanModel(mean)
