"""iLQR core: equals Riccati LQR on a linear-quadratic problem, respects the box, swings up the
true pendulum from its analytic Jacobians; the box QP against brute force."""

import math
import sys

import numpy as np
import pytest
import torch

from planner.ilqr import ILQR, Expansion, ILQRConfig, box_qp


class LinearQuadratic:
    """x' = A x + B u, cost 0.5 x'Qx + 0.5 u'Ru per step, plus 0.5 x_H' Qf x_H at the end
    (``qf`` None: no terminal cost)."""

    def __init__(self, a, b, q, r, qf=None):
        self.a, self.b, self.q, self.r = (t.numpy() for t in (a, b, q, r))
        self.qf = None if qf is None else qf.numpy()

    def step(self, x, u):
        return self.a @ x + self.b @ u, float(0.5 * x @ self.q @ x + 0.5 * u @ self.r @ u)

    def terminal(self, x):
        return 0.0 if self.qf is None else float(0.5 * x @ self.qf @ x)

    def linearize(self, states, actions):
        h, d, k = actions.shape[0], self.a.shape[0], self.b.shape[1]
        return Expansion(
            np.broadcast_to(self.a, (h, d, d)),
            np.broadcast_to(self.b, (h, d, k)),
            states[:-1] @ self.q,
            actions @ self.r,
            np.broadcast_to(self.q, (h, d, d)),
            np.broadcast_to(self.r, (h, k, k)),
            np.zeros((h, k, d)),
            None if self.qf is None else self.qf @ states[-1],
            self.qf,
        )


def riccati(a, b, q, r, x0, horizon, qf=None):
    """Finite-horizon discrete LQR by the Riccati recursion (P_H = Qf, or 0), rolled out from
    x0."""
    p = torch.zeros_like(q) if qf is None else qf.clone()
    gains = []
    for _ in range(horizon):
        k = torch.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)
        p = q + a.T @ p @ (a - b @ k)
        gains.append(k)
    gains.reverse()
    x, actions = x0, []
    for k in gains:
        u = -k @ x
        actions.append(u)
        x = a @ x + b @ u
    return torch.stack(actions)


@pytest.mark.parametrize("terminal", [False, True])
def test_ilqr_equals_riccati_lqr_on_a_linear_quadratic_problem(terminal):
    g = torch.Generator().manual_seed(0)
    d, k, h = 4, 2, 25
    a = torch.eye(d, dtype=torch.float64) + 0.1 * torch.randn(
        d, d, generator=g, dtype=torch.float64
    )
    b = torch.randn(d, k, generator=g, dtype=torch.float64)
    m = torch.randn(d, d, generator=g, dtype=torch.float64)
    q, r = m @ m.T + 0.1 * torch.eye(d, dtype=torch.float64), torch.diag(torch.tensor([0.5, 2.0]))
    r = r.double()
    x0 = torch.randn(d, generator=g, dtype=torch.float64)
    config = ILQRConfig(horizon=h, iterations=5, action_low=-1e6, action_high=1e6, mu_init=1e-8)
    qf = 10.0 * (m.T @ m + torch.eye(d, dtype=torch.float64)) if terminal else None
    result = ILQR(config, k).plan(LinearQuadratic(a, b, q, r, qf), x0.numpy())
    expected = riccati(a, b, q, r, x0, h, qf).numpy()
    assert np.abs(result.actions - expected).max() <= 1e-6
    if terminal:  # the terminal cost changes the plan (so the test can fail)
        assert np.abs(expected - riccati(a, b, q, r, x0, h).numpy()).max() > 1e-3


def test_the_feedback_gain_gives_the_plan_of_a_deviated_start():
    """On a linear-quadratic problem the optimal first action is affine in the start: the
    plan from x plus the gain times (x' - x) is the plan from x' (planning ahead relies on it);
    with the box active the clamped control gets no feedback."""
    g = torch.Generator().manual_seed(3)
    d, k, h = 3, 2, 12
    a = torch.eye(d, dtype=torch.float64) + 0.1 * torch.randn(d, d, generator=g).double()
    b = torch.randn(d, k, generator=g).double()
    q, r = torch.eye(d, dtype=torch.float64), torch.diag(torch.tensor([0.5, 2.0])).double()
    model = LinearQuadratic(a, b, q, r, 5.0 * q)
    config = ILQRConfig(horizon=h, iterations=5, action_low=-1e6, action_high=1e6, mu_init=1e-8)
    x = torch.randn(d, generator=g).double().numpy()
    shifted = x + 0.3 * torch.randn(d, generator=g).double().numpy()
    planner = ILQR(config, k)
    plan = planner.plan(model, x).actions
    gain = planner.feedback(model, x, plan)
    assert gain.shape == (k, d)
    direct = ILQR(config, k).plan(model, shifted).actions[0]
    np.testing.assert_allclose(plan[0] + gain @ (shifted - x), direct, atol=1e-6)
    assert np.abs(plan[0] - direct).max() > 1e-2  # the correction matters (the test can fail)
    # a box that clamps the first control: its row of the gain is zero
    low = float(plan[0].min()) + 1e-3
    boxed = ILQRConfig(horizon=h, iterations=8, action_low=low, action_high=1e6, mu_init=1e-8)
    clamped = ILQR(boxed, k)
    actions = clamped.plan(model, x).actions
    held = actions[0] <= low + 1e-9
    assert held.any()
    np.testing.assert_array_equal(clamped.feedback(model, x, actions)[held], 0.0)


def test_box_qp_matches_brute_force_and_reports_the_free_set():
    rng = np.random.default_rng(1)
    for _ in range(20):
        m = rng.normal(size=(2, 2))
        hessian = m @ m.T + 0.2 * np.eye(2)
        gradient = rng.normal(size=2) * 3
        lower, upper = np.array([-1.0, -0.5]), np.array([1.0, 0.5])
        x, free = box_qp(hessian, gradient, lower, upper)
        grid = np.stack(np.meshgrid(np.linspace(-1, 1, 401), np.linspace(-0.5, 0.5, 201)), -1)
        grid = grid.reshape(-1, 2)
        values = 0.5 * np.einsum("ni,ij,nj->n", grid, hessian, grid) + grid @ gradient
        best = values.min()
        found = float(0.5 * x @ hessian @ x + gradient @ x)
        assert found <= best + 1e-9
        assert np.all(x >= lower) and np.all(x <= upper)
        at_bound = (x <= lower + 1e-12) | (x >= upper - 1e-12)
        assert np.all(free | at_bound)
    assert (
        box_qp(
            -np.eye(2),
            np.ones(2),
            -np.ones(2),
            np.ones(2),
        )
        is None
    )


G, L, M, DT = 10.0, 1.0, 1.0, 0.05


def wrap(th):
    return (th + math.pi) % (2 * math.pi) - math.pi


class TruePendulum:
    """gym's Pendulum with analytic Jacobians (velocity clip ignored in the derivatives) and
    the exact gradient/Hessian of its cost on the wrapped angle."""

    def step(self, x, u):
        th, thdot, a = float(x[0]), float(x[1]), float(u[0])
        cost = wrap(th) ** 2 + 0.1 * thdot**2 + 0.001 * a**2
        acc = 3 * G / (2 * L) * math.sin(th) + 3.0 / (M * L**2) * a
        thdot2 = min(8.0, max(-8.0, thdot + acc * DT))
        return np.array([th + thdot2 * DT, thdot2]), cost

    def linearize(self, states, actions):
        h = actions.shape[0]
        c = 3 * G / (2 * L) * np.cos(states[:-1, 0]) * DT
        b = 3.0 / (M * L**2) * DT
        fx = np.zeros((h, 2, 2))
        fx[:, 1, 0], fx[:, 1, 1] = c, 1.0
        fx[:, 0, 0], fx[:, 0, 1] = 1.0 + c * DT, DT
        fu = np.zeros((h, 2, 1))
        fu[:, 1, 0], fu[:, 0, 0] = b, b * DT
        wrapped = (states[:-1, 0] + np.pi) % (2 * np.pi) - np.pi
        return Expansion(
            fx,
            fu,
            np.stack([2 * wrapped, 0.2 * states[:-1, 1]], 1),
            0.002 * actions,
            np.broadcast_to(np.diag([2.0, 0.2]), (h, 2, 2)),
            np.full((h, 1, 1), 0.002),
            np.zeros((h, 1, 2)),
        )


@pytest.mark.parametrize("start", [(math.pi, 0.0), (-math.pi + 0.05, -0.05)])
def test_ilqr_swings_up_the_true_pendulum_within_its_torque_limit(start):
    model = TruePendulum()
    planner = ILQR(ILQRConfig(horizon=30, iterations=3), 1)
    x = np.array(start)
    rewards, actions = [], []
    for _ in range(150):
        # the first plan starts from a push along the motion (from exactly upside-down at rest
        # the gradient is zero; against the motion iLQR settles in a local optimum)
        push = np.full((30, 1), 0.5 if start[1] >= 0 else -0.5)
        plan = planner.plan(model, x, actions=None if actions else push)
        u = plan.actions[0]
        actions.append(float(u[0]))
        x, cost = model.step(x, u)
        rewards.append(-cost)
    assert max(abs(a) for a in actions) <= 2.0
    assert all(r > -1 for r in rewards[-25:]), f"return {sum(rewards):.1f}"
    assert sum(rewards) > -450  # perfect-model yardstick (DESIGN.md): -306 to -398


def test_core_imports_no_ros():
    import subprocess

    code = "import sys, planner.ilqr; assert 'rclpy' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


def test_a_deep_line_search_stops_at_the_budget(monkeypatch):
    """Every model step costs 1 ms of a fake clock; the linearisation points uphill, so every
    line-search step fails. The plan must end within its budget, not after all five steps."""
    import planner.ilqr as ilqr_module

    clock = {"now": 0.0}

    class FakeTime:
        @staticmethod
        def perf_counter():
            return clock["now"]

    monkeypatch.setattr(ilqr_module, "time", FakeTime)
    g = torch.Generator().manual_seed(0)
    base = LinearQuadratic(
        torch.eye(2, dtype=torch.float64)
        + 0.1 * torch.randn(2, 2, generator=g, dtype=torch.float64),
        torch.randn(2, 1, generator=g, dtype=torch.float64),
        torch.eye(2, dtype=torch.float64),
        torch.eye(1, dtype=torch.float64),
    )

    class Uphill:
        def step(self, x, u):
            clock["now"] += 1e-3
            return base.step(x, u)

        def linearize(self, states, actions):
            e = base.linearize(states, actions)
            return Expansion(e.fx, e.fu, -e.lx, -e.lu, e.lxx, e.luu, e.lux)

    config = ILQRConfig(horizon=30, iterations=3, warm_start=False)
    x0 = np.array([1.0, -1.0])
    unbounded = ILQR(config, 1)
    unbounded.plan(Uphill(), x0)
    assert clock["now"] >= 0.030 * 6 - 1e-9  # the rollout, then five failed steps
    clock["now"] = 0.0
    bounded = ILQR(config, 1)
    bounded.plan(Uphill(), x0, budget=0.1)
    assert clock["now"] <= 0.1 + 1e-9 and bounded.budget_stops == 1


def test_a_plan_at_the_box_optimum_converges_without_raising_mu():
    """Every control clamped at the box: no step can lower the cost. The plan must end as
    converged; counting it as a failed step raised mu after every such plan, until the
    regularisation froze all later plans (iLQR alone then never swung the pendulum up)."""
    one = torch.ones(1, 1, dtype=torch.float64)
    model = LinearQuadratic(one, 0.1 * one, one, 1e-3 * one, one)  # x' = x + 0.1 u, cost x^2
    config = ILQRConfig(horizon=10, iterations=3, action_low=-0.1, action_high=0.1)
    planner = ILQR(config, 1)
    x = np.array([5.0])  # far from the origin: the best plan pushes at the bound throughout
    for _ in range(6):
        plan = planner.plan(model, x)
        assert np.allclose(plan.actions, -0.1)
        x = model.step(x, plan.actions[0])[0]
    assert planner.mu <= config.mu_init
    # and where an unclamped plan is best, the next plan still moves (and is the LQR's)
    near = np.array([0.05])
    before = ILQR.rollout(model, near, planner.initial_actions())[1]
    after = planner.plan(model, near)
    assert after.accepted >= 1 and after.cost < before
