"""The planner's fast GP means against the cached exact posterior."""

import pytest
import torch
from gp_dynamics.model import DLGPDModel, mean_snapshots
from gp_dynamics.objective import make_mean_objective
from gp_dynamics.posterior import FusedMean, GPHyper, GPPosterior, snapshot, sparse_snapshot
from latent_encoder.networks import FAST


def _problem(n=300, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n, 4, generator=g, dtype=torch.float64) * 4 - 2
    nxt = x[:, :3] + 0.1 * torch.sin(x[:, [1, 2, 0]] + x[:, 3:4])
    reward = -(x[:, :3] ** 2).sum(1) + 0.05 * torch.randn(n, generator=g, dtype=torch.float64)
    th = GPHyper(
        torch.tensor([[0.8, 0.7, 0.9, 5.0], [0.6, 1.0, 0.9, 4.0], [0.7, 0.6, 1.1, 6.0]]),
        torch.tensor([0.02, 0.015, 0.012]),
        torch.tensor([1e-4, 1e-4, 1e-4]),
        "identity",
    )
    rh = GPHyper(
        torch.tensor([[0.5, 0.5, 0.6, 8.0]]),
        torch.tensor([5.0]),
        torch.tensor([0.1]),
        "constant",
        torch.tensor([-12.0]),
    )
    return x, nxt, reward, th, rh


def _exact_fused() -> FusedMean:
    """The fused exact posterior means of ``_problem``, in float64."""
    x, nxt, reward, th, rh = _problem()
    return FusedMean(
        snapshot(GPPosterior(th, x, nxt.T)),
        snapshot(GPPosterior(rh, x, reward[None])),
        dtype=torch.float64,
    )


def test_fused_mean_matches_exact_posteriors():
    x, nxt, reward, th, rh = _problem()
    tp, rp = GPPosterior(th, x, nxt.T), GPPosterior(rh, x, reward[None])
    fused = FusedMean(snapshot(tp), snapshot(rp), dtype=torch.float64)
    q = torch.rand(50, 4, dtype=torch.float64) * 5 - 2.5
    states, rewards = fused(q)
    torch.testing.assert_close(states, tp.mean(q).T, atol=1e-9, rtol=0)
    torch.testing.assert_close(rewards, rp.mean(q)[0], atol=1e-9, rtol=0)


def test_rollout_returns_equal_the_step_by_step_loop():
    x, nxt, reward, th, rh = _problem()
    fused = FusedMean(
        snapshot(GPPosterior(th, x, nxt.T)),
        sparse_snapshot(rh, x, reward[None], 64, tolerance=1e-6),  # unequal point counts
        dtype=torch.float64,
    )
    start = torch.tensor([0.3, -0.2, 0.1], dtype=torch.float64)
    actions = torch.rand(20, 15, 1, dtype=torch.float64) * 4 - 2
    state, total = start.expand(20, -1), torch.zeros(20, dtype=torch.float64)
    for t in range(15):
        state, r = fused(torch.cat([state, actions[:, t]], 1))
        total += r
    torch.testing.assert_close(fused.rollout_returns(start, actions), total, atol=1e-8, rtol=0)
    objective = make_mean_objective(fused, start)
    torch.testing.assert_close(objective(actions), total, atol=1e-8, rtol=0)
    # terminal value: the final state's reward at zero action, weighted
    _, final = fused(torch.cat([state, torch.zeros(20, 1, dtype=torch.float64)], 1))
    with_terminal = make_mean_objective(fused, start, terminal_weight=7.5)(actions)
    torch.testing.assert_close(with_terminal, total + 7.5 * final, atol=1e-8, rtol=0)


def test_coast_steps_add_the_rewards_of_zero_actions_after_the_horizon():
    fused = _exact_fused()
    start = torch.tensor([0.3, -0.2, 0.1], dtype=torch.float64)
    actions = torch.rand(6, 8, 1, dtype=torch.float64) * 4 - 2
    extended = torch.cat([actions, torch.zeros(6, 5, 1, dtype=torch.float64)], 1)
    torch.testing.assert_close(
        fused.rollout_returns(start, actions, coast_steps=5),
        fused.rollout_returns(start, extended),
        atol=1e-8, rtol=0,
    )  # fmt: skip
    both = fused.rollout_returns(start, actions, terminal_weight=2.0, coast_steps=5)
    torch.testing.assert_close(
        both, fused.rollout_returns(start, extended, terminal_weight=2.0), atol=1e-8, rtol=0
    )


def test_value_along_adds_the_mean_value_of_the_intermediate_states():
    """value_along w: w / H x V at each of the H - 1 intermediate states, besides V at the end;
    without a value it changes nothing, and a negative weight is refused."""
    from gp_dynamics.value import ValueFunction

    from planner.methods import MethodPlanner
    from planner.policies import PlannerConfig

    fused = _exact_fused()
    start = torch.tensor([0.3, -0.2, 0.1], dtype=torch.float64)
    actions = torch.rand(7, 6, 1, dtype=torch.float64) * 4 - 2
    plain = fused.rollout_returns(start, actions)
    torch.testing.assert_close(fused.rollout_returns(start, actions, value_along=3.0), plain)
    g = torch.Generator().manual_seed(1)
    fused.value = ValueFunction(
        torch.randn(40, 3, generator=g).numpy(), [0.7, 0.8, 0.9],
        (-10 * torch.rand(40, generator=g)).numpy(), -10.0,
    )  # fmt: skip
    state, along = start.expand(7, -1), torch.zeros(7, dtype=torch.float64)
    for t in range(6):
        state, _ = fused(torch.cat([state, actions[:, t]], 1))
        if t < 5:
            along += fused.value(state)
    valued = fused.rollout_returns(start, actions)
    torch.testing.assert_close(valued, plain + fused.value(state), atol=1e-8, rtol=0)
    got = make_mean_objective(fused, start, value_along=3.0)(actions)
    torch.testing.assert_close(got, valued + 3.0 / 6 * along, atol=1e-8, rtol=0)
    with pytest.raises(ValueError, match="value_along must be >= 0"):
        PlannerConfig(value_along=-1.0)
    with pytest.raises(ValueError, match="value_along must be >= 0"):
        MethodPlanner(PlannerConfig().cem(), PlannerConfig().ilqr(), 1, value_along=-0.5)


def test_a_plan_drops_the_terminal_value_where_the_evidence_does_not_support_it():
    """Below value_support (kernel mass of the value's support states at the start) a plan is
    ranked by its rewards alone, by every planning method, and says so; above it, with V."""
    from gp_dynamics.value import ValueFunction, planning_snapshot

    from planner.methods import MethodPlanner
    from planner.policies import PlannerConfig

    fused = _exact_fused()
    g = torch.Generator().manual_seed(2)
    points = 0.3 * torch.randn(30, 3, generator=g, dtype=torch.float64)
    fused.value = ValueFunction(
        points.numpy() / 0.5, [0.5, 0.5, 0.5], (-10 * torch.rand(30, generator=g)).numpy(), -10.0
    )
    near = torch.tensor([0.1, -0.1, 0.0], dtype=torch.float64)
    far = torch.tensor([2.5, -2.5, 2.5], dtype=torch.float64)  # > 8 lengthscales from support
    assert (
        float(fused.value.support(far[None])[0]) < 1e-3 < float(fused.value.support(near[None])[0])
    )
    actions = torch.rand(9, 6, 1, dtype=torch.float64) * 4 - 2
    twin = planning_snapshot(fused, far, 1e-3)
    assert twin is not fused and twin.value is None and fused.value is not None
    assert planning_snapshot(fused, far, 1e-3) is twin  # made once per snapshot
    assert (
        planning_snapshot(fused, far, 0.0) is fused
        and planning_snapshot(fused, near, 1e-3) is fused
    )
    without = fused.rollout_returns(far, actions) - fused.value(_final_state(twin, far, actions))
    torch.testing.assert_close(
        make_mean_objective(fused, far, value_support=1e-3)(actions), without, atol=1e-8, rtol=0
    )
    torch.testing.assert_close(
        make_mean_objective(fused, near, value_support=1e-3)(actions),
        fused.rollout_returns(near, actions), atol=1e-8, rtol=0,
    )  # fmt: skip
    c = PlannerConfig(iterations=2, candidates=20, elites=4, keep_elites=2)
    planner = MethodPlanner(c.cem(), c.ilqr(), 1, seed=0, value_support=1e-3)
    for method in ("cem", "ilqr", "cem_ilqr"):
        planner.reset()
        assert planner.plan(method, fused, far.numpy()).value_dropped, method
        planner.reset()
        assert not planner.plan(method, fused, near.numpy()).value_dropped, method
    with pytest.raises(ValueError, match="value_support must be >= 0"):
        PlannerConfig(value_support=-1e-3)


def _final_state(fused, start, actions):
    """The mean state after ``actions`` ``M x H x K`` from ``start`` on ``fused``."""
    state = start.expand(actions.shape[0], -1)
    for t in range(actions.shape[1]):
        state, _ = fused(torch.cat([state, actions[:, t]], 1))
    return state


@pytest.mark.parametrize("coast", [0, 6])
def test_terminal_cost_expansion_matches_finite_differences(coast):
    from planner.gp_model import MeanModel

    fused = _exact_fused()
    model = MeanModel(fused, terminal_weight=4.0, coast_steps=coast)
    z = torch.tensor([0.4, -0.3, 0.2], dtype=torch.float64).numpy()
    grad, hessian = model.terminal_expansion(z)
    eps = 1e-5
    numeric = [
        (model.terminal(z + eps * e) - model.terminal(z - eps * e)) / (2 * eps)
        for e in torch.eye(3, dtype=torch.float64).numpy()
    ]
    torch.testing.assert_close(
        torch.tensor(grad), torch.tensor(numeric, dtype=torch.float64), atol=1e-5, rtol=1e-4
    )
    assert (torch.linalg.eigvalsh(torch.tensor(hessian)) > 0).all()
    if not coast:
        _, step_cost = model.step(z, torch.zeros(1, dtype=torch.float64).numpy())
        assert model.terminal(z) == pytest.approx(4.0 * step_cost)
    assert MeanModel(fused).terminal(z) == 0.0


def test_sparse_mean_converges_to_exact():
    x, nxt, reward, th, rh = _problem(n=400)
    exact = GPPosterior(rh, x, reward[None])
    transition = snapshot(GPPosterior(th, x, nxt.T))
    q = x[:200] + 0.05
    errors = []
    for points in (50, 200, 400):
        sparse = FusedMean(
            transition, sparse_snapshot(rh, x, reward[None], points, 0.0), dtype=torch.float64
        )
        assert sparse.points_per_gp[-1] == points
        errors.append(float((sparse(q)[1] - exact.mean(q)[0]).pow(2).mean().sqrt()))
    assert errors[0] > errors[1] > errors[2]
    assert errors[2] < 1e-5 * float(reward.std())  # all points: the exact posterior mean


def test_sparse_tolerance_stops_early_and_all_weights_are_finite():
    x, nxt, _, th, _ = _problem(n=600)
    s = sparse_snapshot(th, x, nxt.T, 500, tolerance=1e-2)
    assert s.points.shape[1] < 500
    assert torch.isfinite(s.weights).all()


def test_mean_snapshots_of_a_model_have_one_reward_gp():
    model = DLGPDModel(FAST)
    x, nxt, reward, _, _ = _problem(n=100)

    class Ev:
        states, actions, next_states = x[:, :3].float(), x[:, 3:].float(), nxt.float()
        reward_states, reward_actions, rewards = x[:, :3].float(), x[:, 3:].float(), reward.float()

    t, r = mean_snapshots(model, Ev, "exact")
    assert t.num_gps == 3 and r.num_gps == 1
    with pytest.raises(ValueError, match="posterior must be one of"):
        mean_snapshots(model, Ev, "approximate")
