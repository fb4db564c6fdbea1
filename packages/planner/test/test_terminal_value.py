"""On real GP snapshots: a terminal value lets a short-horizon planner leave a local optimum;
a plan made ahead answers the next latent with its feedback correction."""

import numpy as np
import pytest
import torch
from gp_dynamics.posterior import FusedMean, GPHyper, GPPosterior, snapshot
from gp_dynamics.value import ValueConfig, fit_value

from planner.cem import CEMConfig
from planner.control import Controller, Snapshot
from planner.ilqr import ILQRConfig
from planner.methods import MethodPlanner


def reward_of(z: torch.Tensor) -> torch.Tensor:
    """A local optimum at 0 and, beyond a dip, a far better one at 2.5."""
    return -(z**2) + 12.0 * torch.exp(-0.5 * ((z - 2.5) / 0.3) ** 2)


def trap() -> FusedMean:
    """GPs of z' = z + 0.1 a (a in [-1, 1]) and of ``reward_of``, conditioned on a grid."""
    z, a = torch.meshgrid(
        torch.linspace(-1.0, 3.5, 46, dtype=torch.float64),
        torch.linspace(-1.0, 1.0, 5, dtype=torch.float64),
        indexing="ij",
    )
    x = torch.stack([z.reshape(-1), a.reshape(-1)], dim=1)
    th = GPHyper(
        torch.tensor([[1.0, 2.0]]), torch.tensor([0.05]), torch.tensor([1e-5]), "identity"
    )
    rh = GPHyper(
        torch.tensor([[0.25, 5.0]]),
        torch.tensor([30.0]),
        torch.tensor([1e-4]),
        "constant",
        torch.tensor([-3.0]),
    )
    nxt = x[:, :1] + 0.1 * x[:, 1:]
    return FusedMean(
        snapshot(GPPosterior(th, x, nxt.T)),
        snapshot(GPPosterior(rh, x, reward_of(x[:, 0])[None])),
        dtype=torch.float64,
    )


def closed_loop(fused: FusedMean, method: str, steps: int = 40) -> float:
    cem = CEMConfig(
        horizon=5,
        candidates=60,
        elites=6,
        iterations=4,
        warm_start=True,
        action_low=-1.0,
        action_high=1.0,
    )
    ilqr = ILQRConfig(horizon=5, iterations=2, action_low=-1.0, action_high=1.0)
    planner = MethodPlanner(cem, ilqr, 1, seed=0)
    z = np.zeros(1)
    for _ in range(steps):
        plan = planner.plan(method, fused, z)
        assert np.all(np.abs(plan.actions) <= 1.0 + 1e-9)
        z = z + 0.1 * plan.actions[0]
    return float(z[0])


@pytest.mark.parametrize("method", ["cem", "ilqr", "cem_ilqr"])
def test_terminal_value_leads_out_of_a_local_optimum(method):
    fused = trap()
    assert abs(closed_loop(fused, method)) < 0.3  # 5 steps cannot see past the dip: it stays
    states = torch.linspace(-1.0, 3.5, 300, dtype=torch.float64).reshape(-1, 1)
    fused.value = fit_value(fused, states, 1, -1.0, 1.0, ValueConfig(gamma=0.95))
    assert closed_loop(fused, method) > 2.2  # with the value it crosses the dip


class OneAtATime:
    """The same GP model without ``step_batch``/``terminal_batch``: iLQR's line search then
    runs one pass per step size (the protocol's general path)."""

    def __init__(self, model) -> None:
        self.model = model

    def step(self, x, u):
        return self.model.step(x, u)

    def terminal(self, x):
        return self.model.terminal(x)

    def linearize(self, states, actions):
        return self.model.linearize(states, actions)


@pytest.mark.parametrize("coast_steps", [0, 2])
def test_the_batched_line_search_makes_the_plans_of_the_sequential_one(coast_steps):
    """All step sizes in one pass (``MeanModel.step_batch``) pick the same step as trying them
    one by one, with the terminal value, over a closed loop that crosses the dip."""
    from planner.gp_model import MeanModel
    from planner.ilqr import ILQR

    fused = trap()
    states = torch.linspace(-1.0, 3.5, 300, dtype=torch.float64).reshape(-1, 1)
    fused.value = fit_value(fused, states, 1, -1.0, 1.0, ValueConfig(gamma=0.95))
    model = MeanModel(fused, terminal_weight=0.5, coast_steps=coast_steps)
    rows = np.array([[0.3], [1.7], [-0.8]])
    nxt, cost = model.step_batch(rows, np.array([[0.5], [-1.0], [0.0]]))
    for i, (x, u) in enumerate(zip(rows, ([0.5], [-1.0], [0.0]), strict=True)):
        one_next, one_cost = model.step(x, np.array(u))
        assert np.allclose(nxt[i], one_next, atol=1e-12) and abs(cost[i] - one_cost) < 1e-9
    assert np.allclose(model.terminal_batch(rows), [model.terminal(x) for x in rows], atol=1e-9)
    config = ILQRConfig(horizon=5, iterations=3, action_low=-1.0, action_high=1.0)
    batched = ILQR(config, 1)
    z, accepted = np.zeros(1), 0
    for _ in range(40):
        # the one-at-a-time planner starts each plan from the batched one's state (warm start,
        # regularisation): where a step changes the cost only by rounding the two may accept
        # differently, and their later plans would part for that reason alone
        sequential = ILQR(config, 1)
        sequential._previous, sequential.mu = batched._previous, batched.mu
        b = sequential.plan(OneAtATime(model), z)
        a = batched.plan(model, z)
        assert np.allclose(a.actions, b.actions, atol=1e-9) and abs(a.cost - b.cost) < 1e-7
        accepted += a.accepted
        z = z + 0.1 * a.actions[0]
    assert accepted > 0 and z[0] > 2.2


def test_a_plan_made_ahead_answers_the_next_latent_with_its_feedback_correction():
    """plan_ahead: after a decision, ``prepare`` plans from the predicted next latent; the next
    latent gets that plan's first action plus the gain times its deviation (closer to the plan
    made from the latent itself than the uncorrected action); a latent too far from the
    prediction, another step or a swapped snapshot plans from the latent as before."""
    cem = CEMConfig(
        horizon=5, candidates=30, elites=5, iterations=2, action_low=-1.0, action_high=1.0
    )
    ilqr = ILQRConfig(horizon=5, iterations=20, action_low=-1.0, action_high=1.0)

    def controller(ahead: bool) -> Controller:
        c = Controller(cem, 1, 1.0, method="ilqr", ilqr=ilqr, plan_ahead=ahead, ahead_radius=0.2)
        c.on_snapshot(Snapshot("ev1", snap), 0.0)
        c.on_heartbeat("ev1", 0.0)
        return c

    snap = trap()
    c = controller(True)
    assert not c.prepare()  # nothing decided yet
    c.act(np.array([0.06]), 0, 0, 0.1)  # near the optimum at 0: actions inside the box
    assert c.prepare()
    ready = c.planner.prepared
    d = c.act(ready.state.copy(), 0, 1, 0.1)  # exactly the predicted latent
    assert c.counters["plans_ahead"] == 1
    np.testing.assert_array_equal(d.action, ready.plan.actions[0])
    assert c.prepare()
    ready = c.planner.prepared
    z = ready.state + 0.03
    d = c.act(z, 0, 2, 0.1)
    assert c.counters["plans_ahead"] == 2
    direct = controller(False).act(z, 0, 2, 0.1).action
    assert abs(ready.plan.actions[0, 0] - direct[0]) > 0.1  # the correction matters
    assert abs(d.action[0] - direct[0]) < 0.2 * abs(ready.plan.actions[0, 0] - direct[0])
    c.prepare()
    c.act(c.planner.prepared.state + 0.5, 0, 3, 0.1)  # beyond ahead_radius
    assert c.counters["plans_ahead_refused"] == 1
    c.prepare()
    c.act(np.array([0.3]), 0, 7, 0.1)  # not the step it was prepared for: planned, not counted
    assert c.counters["plans_ahead"] == 2 and c.counters["plans_ahead_refused"] == 1
    c.prepare()
    c.on_snapshot(Snapshot("ev2", trap()), 0.1)  # a swap: the prepared plan is not used
    c.on_heartbeat("ev2", 0.1)
    c.act(np.array([0.3]), 0, 8, 0.1)
    assert c.counters["plans_ahead"] == 2 and c.counters["plans"] == 6


def test_a_harmful_feedback_correction_is_shortened_by_the_model():
    """The correction's step is chosen by the model's cost of the prepared plan from the latent:
    a gain that points the wrong way (ten times the true one, negated) is not followed, so the
    action stays at least as good as the uncorrected one by that cost; the true gain's full
    step is kept."""
    import dataclasses

    cem = CEMConfig(horizon=5, candidates=30, elites=5, iterations=2, action_low=-1.0,
                    action_high=1.0)  # fmt: skip
    ilqr = ILQRConfig(horizon=5, iterations=20, action_low=-1.0, action_high=1.0)
    planner = MethodPlanner(cem, ilqr, 1, seed=0)
    snap = trap()
    ready = planner.prepare("ilqr", snap, np.array([0.06]), np.array([-0.6]))
    z = ready.state + 0.03
    good = planner.from_prepared("ilqr", snap, z, 1.0).actions[0]
    np.testing.assert_allclose(good, ready.plan.actions[0] + ready.gain @ (z - ready.state))
    planner.prepared = dataclasses.replace(ready, gain=-10.0 * ready.gain)
    bad = planner.from_prepared("ilqr", snap, z, 1.0).actions[0]
    np.testing.assert_allclose(bad, ready.plan.actions[0])  # no step along it helps
