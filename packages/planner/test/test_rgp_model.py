"""The recurrent GP's means as an iLQR model: steps equal ``RGPMean.step``, the closed-form
Jacobians and reward Hessian equal autograd's, for lags 1 to 3; iLQR lowers the cost on it."""

import numpy as np
import pytest
import torch
from gp_dynamics.rgp import RGPConfig, RGPDynamics, RGPMean, input_dim

from planner.actor import Actor, ActorConfig, Critic, PolicyRuntime, TrainedPolicy
from planner.cem import CEMConfig
from planner.gp_model import RGPMeanModel
from planner.ilqr import ILQR, ILQRConfig
from planner.methods import RGPPlanner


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


def small_cem(horizon: int = 4, candidates: int = 20, iterations: int = 2) -> CEMConfig:
    """A small CEM in the box [-1, 1] (4 elites, 2 kept)."""
    return CEMConfig(
        candidates=candidates,
        iterations=iterations,
        elites=4,
        keep_elites=2,
        horizon=horizon,
        action_low=-1.0,
        action_high=1.0,
    )


def critic_of(state_dim: int, k: int, seed: int = 6) -> PolicyRuntime:
    """A policy on the lag-stacked state with a random critic (its terminal value)."""
    torch.manual_seed(seed)
    config = ActorConfig(hidden=16)
    critic = Critic(state_dim, config, scale=3.0)
    actor = Actor(state_dim, -np.ones(k), np.ones(k), config)
    return PolicyRuntime.of(TrainedPolicy(actor, critic))


def test_the_critic_is_the_terminal_cost_of_ilqr_and_cem():
    """With a policy's critic as terminal value: the terminal cost is -gamma^H V of the final
    state, its gradient and (clipped) Hessian reach iLQR's expansion, iLQR's replayed cost and
    CEM's objective both include it, and the plans stay in the box."""
    mean = random_rgp(3, 2, 2, seed=5)
    s = RGPMeanModel(mean).state_dim
    policy = critic_of(s, 2)
    horizon = 6
    cem = small_cem(horizon, candidates=40, iterations=3)
    planner = RGPPlanner(mean, cem, 2, 2, seed=0, value=policy)
    model, weight = planner.model, policy.gamma**horizon
    assert model.value_weight == pytest.approx(weight)
    rng = np.random.default_rng(3)
    x0, actions = rng.normal(size=s), rng.uniform(-1, 1, size=(horizon, 2))
    states, cost = ILQR.rollout(model, x0, actions)
    bare_states, bare = ILQR.rollout(RGPMeanModel(mean), x0, actions)
    np.testing.assert_allclose(states, bare_states)
    assert cost == pytest.approx(bare - weight * policy.value(states[-1]))
    e = model.linearize(states, actions)
    _, grad, hessian = policy.value_expansion(states[-1])
    np.testing.assert_allclose(e.vx, -weight * grad, atol=1e-12)
    values, vectors = np.linalg.eigh(-weight * hessian)
    np.testing.assert_allclose(e.vxx, (vectors * np.maximum(values, 1e-4)) @ vectors.T, atol=1e-12)
    from gp_dynamics.d2e_control import rollout_objective

    with_value = rollout_objective(
        mean, x0, lambda z: torch.from_numpy(-model.terminal_batch(z.numpy()))
    )
    got = float(with_value(torch.from_numpy(actions)[None])[0])
    assert got == pytest.approx(-cost, rel=1e-9)
    for method in RGPPlanner.METHODS:
        plan = planner.plan(method, x0)
        assert plan.shape == (horizon, 2) and np.abs(plan).max() <= 1.0
    result = planner.ilqr.plan(model, x0)
    assert result.cost == pytest.approx(ILQR.rollout(model, x0, result.actions)[1])


def test_a_terminal_value_of_another_state_size_is_refused():
    mean = random_rgp(3, 1, 2)
    with pytest.raises(ValueError, match="terminal value takes states of size 4"):
        RGPMeanModel(mean, value=critic_of(4, 1))


def test_the_controller_plans_on_a_recurrent_world_model():
    """``world_model``: cem, ilqr and cem_ilqr plan on the RGP's means from the lag-stacked
    state the controller keeps (no snapshot, no heartbeat), the first planned action is the
    decision and joins the history; a latent of another model, a policy of another state size
    and a method switch to policy without a policy are refused."""
    from gp_dynamics.d2e_control import LaggedState

    from planner.control import Controller, RecurrentWorld

    d, k, lag = 3, 2, 2
    mean = random_rgp(d, k, lag, seed=5)
    world = RecurrentWorld(mean, "d2e1")
    cem = small_cem()
    c = Controller(cem, k, dynamics_timeout=1.0, method="cem", world=world)
    with pytest.raises(ValueError, match="needs a policy"):
        c.set_method("policy")
    mirror, g = LaggedState(d, k, lag), np.random.default_rng(2)
    for t, method in enumerate(("cem", "ilqr", "cem_ilqr", "ilqr")):
        c.set_method(method)
        z = g.normal(size=d)
        state = mirror.observe(z)
        decision = c.act(z, 0, t, 0.0, "d2e1")
        assert decision.method == method and decision.planned.shape == (4, k)
        assert np.abs(decision.planned).max() <= 1.0
        np.testing.assert_allclose(decision.action, decision.planned[0])
        assert decision.predicted_return == c.recurrent.predicted_return
        assert np.isfinite(decision.predicted_return)
        mirror.acted(decision.action)
        assert c.history.state_dim == state.shape[0] == RGPMeanModel(mean).state_dim
    assert c.counters["plans"] == 4 and c.counters["plans_ilqr"] == 2
    z = g.normal(size=d)  # the controller's history holds the applied actions and latents
    np.testing.assert_allclose(c.history.observe(z), mirror.observe(z))
    refused = c.act(g.normal(size=d), 0, 4, 0.0, "other")
    assert refused.method == "zero" and "world model of model d2e1" in refused.reason
    assert c.counters["latents_other_model"] == 1
    with pytest.raises(ValueError, match="acts on states of 5"):
        Controller(cem, k, 1.0, method="cem", world=world, policy=critic_of(5, k))
    lagged = critic_of(RGPMeanModel(mean).state_dim, k)
    lagged.record["lag"] = lag  # a D2E policy of this model: its critic is the terminal value
    lagged.checkpoint_id = "d2e1"
    valued = Controller(cem, k, 1.0, method="policy", world=world, policy=lagged)
    assert valued.recurrent.model.value is lagged
    valued.set_method("cem_ilqr")
    assert valued.act(g.normal(size=d), 0, 0, 0.0, "d2e1").method == "cem_ilqr"


def test_plans_made_ahead_on_the_rgp():
    """``RGPPlanner.prepare`` plans from the predicted next state; ``from_prepared`` gives that
    plan for the predicted state itself, corrects its first action within the box for a nearby
    one, and refuses another method or a state beyond the radius. In the controller the next
    step's decision comes from it and is counted."""
    from planner.control import Controller, RecurrentWorld

    d, k, lag = 3, 2, 2
    mean = random_rgp(d, k, lag, seed=5)
    cem = small_cem()
    s = RGPMeanModel(mean).state_dim
    policy = critic_of(s, k)
    planner = RGPPlanner(mean, cem, 2, k, seed=0, value=policy)
    rng = np.random.default_rng(4)
    state, action = rng.normal(size=s), np.array([0.3, -0.2])
    assert planner.prepare("cem_ilqr", state, action)
    method, predicted, actions, gain, _ = planner.prepared
    np.testing.assert_allclose(predicted, planner.model.step(state, action)[0])
    assert gain.shape == (k, s)
    np.testing.assert_allclose(planner.from_prepared("cem_ilqr", predicted, 1.0), actions)
    assert planner.from_prepared("cem_ilqr", predicted, 1.0) is None  # used at most once
    planner.prepare("cem_ilqr", state, action)
    assert planner.from_prepared("ilqr", predicted, 1.0) is None  # made for another method
    planner.prepare("cem_ilqr", state, action)
    actions = planner.prepared[2]  # each prepare plans again (warm-started)
    near = predicted.copy()
    near[:d] += 0.05  # only the newest latent can differ from the prediction
    corrected = planner.from_prepared("cem_ilqr", near, 1.0)
    np.testing.assert_allclose(corrected[1:], actions[1:])
    assert np.abs(corrected).max() <= 1.0
    planner.prepare("cem_ilqr", state, action)
    far = predicted.copy()
    far[:d] += 2.0
    assert planner.from_prepared("cem_ilqr", far, 1.0) is None
    lagged = critic_of(s, k)
    lagged.record["lag"] = lag
    c = Controller(
        cem, k, 1.0, method="cem_ilqr", policy=lagged, world=RecurrentWorld(mean),
        plan_ahead=True,
    )  # fmt: skip
    z = rng.normal(size=d)
    c.act(z, 0, 0, 0.0)
    assert c.prepare()
    c.act(z + 0.01, 0, 1, 0.0)
    assert c.counters["plans_ahead"] == 1
    assert c.prepare()
    c.act(z + 5.0, 0, 2, 0.0)  # far from its prediction: planned from itself
    assert c.counters["plans_ahead_refused"] == 1 and c.counters["plans"] == 3
    assert len(c.planner.deviations) == 2  # the node's diagnostics read this series
