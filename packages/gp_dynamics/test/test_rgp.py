"""The recurrent GP's lagged inputs, the lag-stacked planner state, and a sparse fit."""

import pytest
import torch
from gp_dynamics.rgp import (
    RGPConfig,
    RGPDynamics,
    RGPMean,
    closed_form,
    input_dim,
    jittered_cholesky,
    lagged_inputs,
    mean_function,
    pad_history,
    state_dim,
    step_targets,
)


def episodes(e=2, n=6, d=3, k=2):
    """Latents and actions whose values name their episode and step: z[e, t] = 100 e + t."""
    base = torch.arange(e, dtype=torch.float64)[:, None, None] * 100
    z = base + torch.arange(n, dtype=torch.float64)[None, :, None] + torch.zeros(e, n, d)
    z = z + torch.arange(d, dtype=torch.float64) * 0.1
    a = (
        base
        + 0.5
        + torch.arange(n - 1, dtype=torch.float64)[None, :, None]
        + torch.zeros(e, n - 1, k)
    )
    return z, a


def test_lagged_inputs_at_episode_starts_repeat_the_first_latent_and_zero_actions():
    z, a = episodes()
    zp, ap = pad_history(z, a, lag=2)
    x = lagged_inputs(zp, ap, lag=2)
    assert x.shape == (2, 5, input_dim(3, 2, 2))  # one row per transition of each episode
    for e in range(2):
        # first step: (z_0, z_0, 0, a_0): the state (z_t, z_{t-1}, a_{t-1}), then a_t
        torch.testing.assert_close(
            x[e, 0], torch.cat([z[e, 0], z[e, 0], torch.zeros(2, dtype=torch.float64), a[e, 0]])
        )
        for t in range(1, 5):
            torch.testing.assert_close(
                x[e, t], torch.cat([z[e, t], z[e, t - 1], a[e, t - 1], a[e, t]])
            )
        # nothing of the other episode leaks in (its values are 100 apart; the pad is zero)
        assert torch.all((x[e, 1:] - 100 * e).abs() < 50)
    torch.testing.assert_close(step_targets(zp, 2), z[:, 1:] - z[:, :-1])
    with pytest.raises(ValueError, match="actions"):
        lagged_inputs(z, a[:, :-1], lag=2)


def test_lag_three_and_lag_one():
    z, a = episodes(e=1, n=5)
    x3 = lagged_inputs(*pad_history(z, a, 3), lag=3)
    zero = torch.zeros(2, dtype=torch.float64)
    torch.testing.assert_close(
        x3[0, 0], torch.cat([z[0, 0], z[0, 0], z[0, 0], zero, zero, a[0, 0]])
    )
    torch.testing.assert_close(
        x3[0, 2], torch.cat([z[0, 2], z[0, 1], z[0, 0], a[0, 1], a[0, 0], a[0, 2]])
    )
    x1 = lagged_inputs(*pad_history(z, a, 1), lag=1)
    torch.testing.assert_close(x1[0], torch.cat([z[0, :-1], a[0]], dim=-1))


def test_the_planner_state_steps_like_the_lagged_inputs():
    torch.manual_seed(0)
    d, k, lag = 3, 2, 2
    z, a = episodes(e=1, n=6, d=d, k=k)
    model = RGPDynamics(
        d, k, RGPConfig(lag=lag, inducing=4), torch.randn(4, input_dim(d, k, lag))
    ).double()
    x = lagged_inputs(*pad_history(z, a, lag), lag=lag)[0]
    state = RGPDynamics.initial_state(z[:, :1], a[:, :0], lag)
    assert state.shape == (1, state_dim(d, k, lag))
    for t in range(5):
        torch.testing.assert_close(model.to_input(state, a[:, t])[0], x[t])
        with torch.no_grad():
            predicted, _ = model.step(state, a[:, t])
        # the history of the next state is the real one; only the new latent is predicted
        state = torch.cat([z[:, t + 1], predicted[:, d:]], dim=-1)
        torch.testing.assert_close(
            state, RGPDynamics.initial_state(z[:, : t + 2], a[:, : t + 1], lag)
        )


def test_a_sparse_fit_learns_a_lagged_system():
    """x_{t+1} = x_t + 0.5 (x_t - x_{t-1}) + 0.3 a_t is not a function of (x_t, a_t) alone."""
    g = torch.Generator().manual_seed(1)
    e, n = 40, 12
    a = torch.rand(e, n - 1, 1, generator=g) * 2 - 1
    x = torch.zeros(e, n, 1)
    x[:, 0] = torch.rand(e, 1, generator=g) - 0.5
    for t in range(n - 1):
        prev = x[:, t - 1] if t > 0 else x[:, 0]
        x[:, t + 1] = x[:, t] + 0.5 * (x[:, t] - prev) + 0.3 * a[:, t]
    rewards = -(x[:, :-1, 0] ** 2)
    torch.manual_seed(2)
    zp, ap = pad_history(x, a, 2)
    inputs = lagged_inputs(zp, ap, 2).reshape(-1, 4)
    steps = step_targets(zp, 2).reshape(-1, 1)
    model = RGPDynamics(
        1, 1, RGPConfig(lag=2, inducing=32), inputs[torch.randperm(len(inputs))[:32]]
    )
    opt = torch.optim.Adam(model.parameters(), lr=0.05)
    losses = []
    for _ in range(150):
        opt.zero_grad()
        t_elbo, r_elbo = model.elbo(inputs, steps, rewards.reshape(-1), len(inputs))
        loss = -(t_elbo + r_elbo)
        loss.backward()
        opt.step()
        losses.append(float(loss))
    assert losses[-1] < losses[0] - 1.0
    with torch.no_grad():
        step, _ = model.predict(inputs)
    rmse = float((step - steps).pow(2).mean().sqrt())
    assert rmse < 0.3 * float(steps.std()), rmse
    # the closed form predicts what gpytorch does, for the trained weights
    model.eval()
    with torch.no_grad():
        step, reward = model.predict(inputs)
    closed_step, closed_reward = RGPMean(model)(inputs)
    torch.testing.assert_close(closed_step.float(), step, atol=2e-4, rtol=1e-3)
    torch.testing.assert_close(closed_reward.float(), reward, atol=2e-4, rtol=1e-3)


def test_the_closed_form_means_equal_gpytorch_for_several_outputs_and_step_alike():
    torch.manual_seed(3)
    d, k, lag = 3, 2, 2
    din = input_dim(d, k, lag)
    model = RGPDynamics(d, k, RGPConfig(lag=lag, inducing=16), torch.randn(16, din))
    with pytest.raises(ValueError, match="never evaluated"):
        RGPMean(model)  # gpytorch's first call would reset the variational means
    with torch.no_grad():  # non-trivial hyperparameters and variational means for every GP
        model.predict(torch.zeros(1, din))  # gpytorch initialises them on its first call
        for gp in (model.transition, model.reward):
            strategy = gp.variational_strategy
            base = getattr(strategy, "base_variational_strategy", strategy)
            base._variational_distribution.variational_mean.normal_()
            base.inducing_points.add_(0.3 * torch.randn_like(base.inducing_points))
            kernel = gp.covar_module
            kernel.base_kernel.lengthscale = 0.5 + torch.rand_like(kernel.base_kernel.lengthscale)
            kernel.outputscale = 0.5 + torch.rand_like(kernel.outputscale)
        model.reward.mean_module.constant.fill_(-2.5)
    model.eval()
    closed = RGPMean(model)
    assert closed.input_dim == din and closed.state_dim == state_dim(d, k, lag)
    state, action = torch.randn(50, closed.state_dim), torch.rand(50, k) * 2 - 1
    with torch.no_grad():
        want_state, want_reward = model.step(state, action)
    got_state, got_reward = closed.step(state, action)
    torch.testing.assert_close(got_state.float(), want_state, atol=2e-4, rtol=1e-3)
    torch.testing.assert_close(got_reward.float(), want_reward, atol=2e-4, rtol=1e-3)
    assert (got_state[:, :d] - state[:, :d]).abs().max() > 0.1  # the steps are not all zero
    # the actor's step: one N x (state_dim + K) input, differentiable in it
    x = torch.cat([state, action], dim=1).double().requires_grad_(True)
    nxt, reward = closed.imagine(x)
    torch.testing.assert_close(nxt, got_state)
    (nxt.sum() + reward.sum()).backward()
    assert torch.isfinite(x.grad).all() and x.grad[:, d:].abs().sum() > 0
    # the history part of the next state is a pure shift: z_t and a_t move down
    torch.testing.assert_close(nxt[:, d : 2 * d], x[:, :d])
    torch.testing.assert_close(nxt[:, 2 * d :], x[:, -k:])


def test_near_duplicate_inducing_points_with_a_large_outputscale_still_factorise():
    """float32 rounding of K_ZZ outgrows the jitter here (it stopped a d2e training); the
    closed-form means factorise in float64 and stay equal to the float64 planning copy."""
    torch.manual_seed(0)
    d, k, lag = 3, 1, 1
    din = input_dim(d, k, lag)
    points = torch.randn(1, din) + 1e-4 * torch.randn(256, din)  # 256 near-duplicates
    model = RGPDynamics(d, k, RGPConfig(lag=lag, inducing=256), points)
    with torch.no_grad():
        model.predict(torch.zeros(1, din))
        for gp in (model.transition, model.reward):
            gp.covar_module.outputscale = torch.full_like(gp.covar_module.outputscale, 1e5)
            strategy = gp.variational_strategy
            base = getattr(strategy, "base_variational_strategy", strategy)
            base._variational_distribution.variational_mean.normal_()
    model.eval()
    # what float32 would have to factorise (at 1e3 its failure depends on the thread count)
    k_zz = 1e5 * torch.ones(256, 256)
    _, info = torch.linalg.cholesky_ex(k_zz + 1e-4 * torch.eye(256))
    assert info.item() > 0  # the float32 failure this guards against
    x = points[:1] + 0.3 * torch.randn(7, din)
    got, got_r = mean_function(model, torch.float32)(x)
    assert torch.isfinite(got).all() and torch.isfinite(got_r).all()
    # the float32 copy's weights are the float64 factorisation's, rounded
    for gp in (model.transition, model.reward):
        single, double = closed_form(gp, torch.float32)[2], closed_form(gp, torch.float64)[2]
        torch.testing.assert_close(single, double.float())
        assert torch.isfinite(double).all()
    assert closed_form(model.reward, torch.float32)[2].dtype == torch.float32
    with pytest.raises(ValueError, match="not positive definite even with jitter"):
        jittered_cholesky(-torch.eye(3, dtype=torch.float64)[None], 1e-4)
