"""The latent actor-critic learned in imagination (planner.actor) and method policy."""

import json

import numpy as np
import pytest
import torch
from gp_dynamics.posterior import FusedMean, GPHyper, GPPosterior, snapshot

from planner.actor import (
    Actor,
    ActorConfig,
    Critic,
    PolicyError,
    PolicyRuntime,
    TrainedPolicy,
    lambda_returns,
    load_policy,
    load_trained,
    save_policy,
    train_policy,
)
from planner.cem import CEMConfig
from planner.control import Controller, Snapshot

SMALL = ActorConfig(hidden=32, horizon=8, batch=64, updates=300, eval_every=100, seed=3)


def point_mass(q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Two decoupled integrators z' = z + 0.2 a (D = K = 2), reward -|z|^2 - 0.01 |a|^2."""
    z, a = q[:, :2], q[:, 2:]
    return z + 0.2 * a, -(z**2).sum(1) - 0.01 * (a**2).sum(1)


def closed_loop(act, z0: np.ndarray, steps: int = 20) -> float:
    z, total = z0.copy(), 0.0
    for _ in range(steps):
        a = np.clip(act(z), -1, 1)
        total += -(z**2).sum() - 0.01 * (a**2).sum()
        z = z + 0.2 * a
    return total


def test_lambda_returns_match_their_recursion():
    rewards = torch.tensor([[1.0, 2.0, 3.0]])
    values = torch.tensor([[0.0, 10.0, 20.0, 30.0]])
    g, lam = 0.9, 0.5
    r2 = 3 + g * 30
    r1 = 2 + g * ((1 - lam) * 20 + lam * r2)
    r0 = 1 + g * ((1 - lam) * 10 + lam * r1)
    assert torch.allclose(lambda_returns(rewards, values, g, lam), torch.tensor([[r0, r1, r2]]))


@pytest.fixture(scope="module")
def trained():
    starts = torch.rand(400, 2, generator=torch.Generator().manual_seed(0)) * 4 - 2
    return train_policy(point_mass, starts, [-1.0, -1.0], [1.0, 1.0], SMALL)


def test_the_actor_learns_to_drive_each_joint_home(trained, tmp_path):
    """Learned only from imagined rollouts of the model: in closed loop on the same system it
    beats zero effort by far from every corner, and pushes each coordinate towards 0."""
    history = trained.history
    assert history[-1]["imagined_return"] > history[0]["imagined_return"] + 1.0
    save_policy(tmp_path / "p", trained, {"checkpoint_id": "m1"})
    policy = load_policy(tmp_path / "p.safetensors", "m1")
    for corner in ([1.5, 1.5], [-1.5, 1.5], [1.5, -1.5], [-1.5, -1.5]):
        z0 = np.array(corner)
        learned = closed_loop(policy.act, z0)
        idle = closed_loop(lambda z: np.zeros(2), z0)
        assert learned > 0.5 * idle  # returns are negative: at most half the idle cost
        assert np.all(np.sign(policy.act(z0)) == -np.sign(z0))
    assert policy.value(np.zeros(2)) > policy.value(np.array([1.5, 1.5]))


def test_the_runtime_equals_the_networks_and_bad_files_are_refused(trained, tmp_path):
    record = save_policy(tmp_path / "p", trained, {"checkpoint_id": "m1"})
    assert record["latent_dim"] == 2 and record["action_dim"] == 2
    policy = load_policy(tmp_path / "p")
    z = np.array([0.3, -0.7])
    with torch.no_grad():
        expected = trained.actor.act(torch.tensor(z, dtype=torch.float32)[None])[0].numpy()
        value = float(trained.critic(torch.tensor(z, dtype=torch.float32)[None])[0])
    assert np.allclose(policy.act(z), expected, atol=1e-5)
    assert policy.value(z) == pytest.approx(value, rel=1e-4)
    with pytest.raises(PolicyError, match="latent space of model m1"):
        load_policy(tmp_path / "p", "other")
    data = bytearray((tmp_path / "p.safetensors").read_bytes())
    data[-3] ^= 0xFF
    (tmp_path / "p.safetensors").write_bytes(bytes(data))
    with pytest.raises(PolicyError, match="corrupted"):
        load_policy(tmp_path / "p")
    (tmp_path / "q.json").write_text(json.dumps({"format": "x"}))
    with pytest.raises(PolicyError, match="missing"):
        load_policy(tmp_path / "q")


def test_the_critics_closed_form_expansion_equals_autograd():
    """``value_expansion`` (the critic as a terminal value) against autograd, at states where
    the ELUs run on both sides of zero; ``values`` of a batch equals ``value`` of each."""
    torch.manual_seed(4)
    low, high = np.array([-1.0]), np.array([1.0])
    critic = Critic(5, SMALL, scale=7.0)
    with torch.no_grad():
        for layer in critic.net:
            if isinstance(layer, torch.nn.Linear):
                layer.bias.normal_()  # pre-activations of both signs
    runtime = PolicyRuntime.of(TrainedPolicy(Actor(5, low, high, SMALL), critic))
    assert runtime.gamma == ActorConfig.gamma
    states = np.random.default_rng(2).normal(size=(4, 5)) * 2
    np.testing.assert_allclose(
        runtime.values(states), [runtime.value(z) for z in states], rtol=1e-12
    )
    double = critic.double()
    for z in states:
        x = torch.from_numpy(z)
        value, grad, hessian = runtime.value_expansion(z)
        assert value == pytest.approx(float(double(x[None])[0]), rel=1e-10)

        def v(q):
            return double(q[None])[0]

        np.testing.assert_allclose(grad, torch.autograd.functional.jacobian(v, x), atol=1e-9)
        want = torch.autograd.functional.hessian(v, x).numpy()
        assert np.abs(want).max() > 1e-3  # the ELUs' curvature is exercised
        np.testing.assert_allclose(hessian, want, atol=1e-9)


def test_a_saved_policy_loads_as_the_same_networks_and_trains_on(trained, tmp_path):
    """``load_trained`` gives back the actor and critic that were saved (their outputs and
    the learning curve), refuses another model's policy, and ``train_policy`` continues it."""
    save_policy(tmp_path / "p", trained, {"checkpoint_id": "m1", "config": {"hidden": 32}})
    loaded = load_trained(tmp_path / "p", "m1")
    z = torch.tensor([[0.3, -0.7], [1.2, 0.4]])
    with torch.no_grad():
        assert torch.equal(loaded.actor(z)[0], trained.actor(z)[0])
        assert torch.equal(loaded.actor(z)[1], trained.actor(z)[1])
        assert torch.equal(loaded.critic(z), trained.critic(z))
    assert loaded.history == trained.history
    with pytest.raises(PolicyError, match="latent space of model m1"):
        load_trained(tmp_path / "p", "other")
    starts = torch.rand(100, 2, generator=torch.Generator().manual_seed(1)) * 4 - 2
    more = ActorConfig(hidden=32, horizon=8, batch=64, updates=20, eval_every=10, seed=4)
    on = train_policy(point_mass, starts, [-1.0, -1.0], [1.0, 1.0], more, init=loaded)
    assert [h["update"] for h in on.history[-2:]] == [SMALL.updates + 10, SMALL.updates + 20]
    assert float(on.critic.scale) == float(trained.critic.scale)  # the critic keeps its unit
    save_policy(tmp_path / "q", trained, {"checkpoint_id": "m1"})  # no config: not loadable
    with pytest.raises(PolicyError, match="cannot be read as a policy"):
        load_trained(tmp_path / "q")


def _fused() -> FusedMean:
    g = torch.Generator().manual_seed(0)
    x = torch.rand(60, 3, generator=g, dtype=torch.float64) * 4 - 2
    th = GPHyper(torch.ones(2, 3), torch.ones(2), torch.full((2,), 1e-4), "identity")
    rh = GPHyper(
        torch.ones(1, 3), torch.ones(1), torch.full((1,), 1e-4), "constant", torch.zeros(1)
    )
    return FusedMean(
        snapshot(GPPosterior(th, x, (x[:, :2] + 0.1 * x[:, 2:]).T)),
        snapshot(GPPosterior(rh, x, -(x[:, :2] ** 2).sum(1)[None])),
    )


def test_method_policy_in_the_controller(trained, tmp_path):
    cem = CEMConfig(horizon=5, candidates=20, elites=4, iterations=2, action_low=-1.0)
    with pytest.raises(ValueError, match="needs a policy"):
        Controller(cem, 2, dynamics_timeout=1.0, method="policy")
    save_policy(tmp_path / "p", trained, {"checkpoint_id": "m1"})
    policy = load_policy(tmp_path / "p")
    c = Controller(cem, 2, dynamics_timeout=1.0, method="policy", policy=policy)
    c.on_snapshot(Snapshot("ev1", _fused(), checkpoint_id="m1"), 0.0)
    c.on_heartbeat("ev1", 0.0)
    z = np.array([1.0, -1.0])
    d = c.act(z, 0, 0, 0.1)
    assert d.method == "policy" and d.planned.shape == (1, 2)
    assert np.allclose(d.action, policy.act(z)) and d.predicted_return == policy.value(z)
    c.on_snapshot(Snapshot("ev2", _fused(), checkpoint_id="m2"), 0.2)  # another model's GPs
    d = c.act(z, 0, 1, 0.3)
    assert d.method == "zero" and "policy of model m1" in d.reason
    assert c.counters["latents_other_policy"] == 1


def test_a_lag_stacked_policy_runs_in_the_controller_without_gp_snapshots(tmp_path):
    """A D2E policy acts on (z_t, z_t-1, a_t-1): the controller keeps that history itself,
    resets it at an episode's start and after a dropped latent, and runs no other method."""
    from gp_dynamics.d2e_control import LaggedState

    from planner.actor import Actor, Critic, TrainedPolicy

    torch.manual_seed(0)
    d, k, lag = 3, 2, 2
    state = lag * d + (lag - 1) * k
    config = ActorConfig(hidden=8)
    actor = Actor(state, np.array([-1.0] * k), np.array([1.0] * k), config)
    with torch.no_grad():
        actor.net[-1].weight.normal_()  # an actor whose actions depend on the whole state
    trained = TrainedPolicy(actor, Critic(state, config, 1.0))
    save_policy(tmp_path / "p", trained, {"checkpoint_id": "d2e1", "family": "d2e", "lag": lag})
    policy = load_policy(tmp_path / "p")
    cem = CEMConfig(horizon=5, candidates=20, elites=4, iterations=2, action_low=-1.0)
    with pytest.raises(ValueError, match="only method policy"):
        Controller(cem, k, dynamics_timeout=1.0, method="cem", policy=policy)
    c = Controller(cem, k, dynamics_timeout=1.0, method="policy", policy=policy)
    with pytest.raises(ValueError, match="only method policy"):
        c.set_method("ilqr")
    mirror = LaggedState(d, k, lag)
    g = np.random.default_rng(1)
    for episode, steps in ((0, 4), (1, 3)):  # no snapshot, no heartbeat: still decides
        mirror.reset()
        for t in range(steps):
            z = g.normal(size=d)
            decision = c.act(z, episode, t, 0.0, "d2e1")
            expected = np.clip(policy.act(mirror.observe(z)), -1, 1)
            mirror.acted(expected)
            assert decision.method == "policy" and np.allclose(decision.action, expected)
    assert c.counters["plans_policy"] == 7
    # a dropped latent restarts the history: the next state repeats the new latent
    assert c.act(np.array([np.nan, 0, 0]), 1, 3, 0.0).method == "zero"
    z = g.normal(size=d)
    fresh = LaggedState(d, k, lag)
    assert np.allclose(c.act(z, 1, 4, 0.0).action, np.clip(policy.act(fresh.observe(z)), -1, 1))
    assert "policy expects 3" in c.act(np.zeros(4), 1, 5, 0.0).reason
    assert "policy of model d2e1" in c.act(z, 1, 6, 0.0, "other").reason
    with pytest.raises(ValueError, match="does not split"):
        save_policy(tmp_path / "q", trained, {"family": "d2e", "lag": 3})
        Controller(cem, k, 1.0, method="policy", policy=load_policy(tmp_path / "q"))


def test_policy_learns_on_gp_means_and_gradients_flow_through_them():
    """The fused GP mean step is differentiable: the actor's gradient is not zero."""
    fused = _fused()
    starts = torch.rand(50, 2, generator=torch.Generator().manual_seed(1)) * 2 - 1
    config = ActorConfig(hidden=16, horizon=4, batch=16, updates=2, eval_every=1)
    out = train_policy(fused, starts, [-1.0], [1.0], config)
    assert len(out.history) == 2 and all(np.isfinite(h["imagined_return"]) for h in out.history)
    q = torch.zeros(1, 3, requires_grad=True)
    nxt, r = fused(q)
    (nxt.sum() + r.sum()).backward()
    assert q.grad is not None and torch.isfinite(q.grad).all() and q.grad.abs().sum() > 0
