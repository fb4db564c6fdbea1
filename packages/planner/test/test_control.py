"""The MPC controller: plans with one snapshot, zero effort without a live gp_dynamics."""

import numpy as np
import torch
from gp_dynamics.posterior import FusedMean, GPHyper, GPPosterior, snapshot

from planner.cem import CEM, CEMConfig
from planner.control import Controller, Snapshot

CEM_SMALL = CEMConfig(horizon=5, candidates=30, elites=5, iterations=2, warm_start=True)


def fused(shift: float) -> FusedMean:
    """Dynamics s' = s + shift; reward = -(s0 - 1)^2: the best action cannot change s."""
    g = torch.Generator().manual_seed(0)
    x = torch.rand(60, 4, generator=g, dtype=torch.float64) * 4 - 2
    th = GPHyper(torch.ones(3, 4), torch.full((3,), 1.0), torch.full((3,), 1e-4), "identity")
    rh = GPHyper(
        torch.ones(1, 4),
        torch.tensor([1.0]),
        torch.tensor([1e-4]),
        "constant",
        torch.tensor([0.0]),
    )
    nxt = x[:, :3] + shift
    reward = -((x[:, 0] - 1) ** 2)
    return FusedMean(
        snapshot(GPPosterior(th, x, nxt.T)), snapshot(GPPosterior(rh, x, reward[None]))
    )


def test_zero_effort_until_snapshot_and_heartbeat():
    c = Controller(CEM_SMALL, 1, dynamics_timeout=1.0)
    latent = np.zeros(3)
    d = c.act(latent, 0, 0, now=0.0)
    assert d.method == "zero" and "no dynamics snapshot" in d.reason
    c.on_snapshot(Snapshot("ev1", fused(0.0)), now=0.0)
    assert c.act(latent, 0, 1, now=0.0).reason.startswith("no heartbeat")
    c.on_heartbeat("ev1", now=0.0)
    d = c.act(latent, 0, 2, now=0.5)
    assert d.method == "cem" and d.evidence_id == "ev1" and d.planned.shape == (5, 1)
    assert np.all(np.abs(d.planned) <= 2.0)
    d = c.act(latent, 0, 3, now=1.6)  # the server went silent
    assert d.method == "zero" and "silent" in d.reason and d.action.tolist() == [0.0]


def test_nonfinite_and_wrong_size_latents_give_zero():
    c = Controller(CEM_SMALL, 1, dynamics_timeout=1.0)
    c.on_snapshot(Snapshot("ev1", fused(0.0)), 0.0)
    c.on_heartbeat("ev1", 0.0)
    assert c.act(np.array([np.nan, 0, 0]), 0, 0, 0.1).method == "zero"
    assert c.act(np.zeros(4), 0, 0, 0.1).reason.startswith("latent of size 4")
    assert c.counters["latents_nonfinite"] == 1 and c.counters["latents_wrong_size"] == 1


def test_latents_of_another_model_give_zero():
    c = Controller(CEM_SMALL, 1, dynamics_timeout=1.0)
    c.on_snapshot(Snapshot("ev1", fused(0.0), checkpoint_id="modelA"), 0.0)
    c.on_heartbeat("ev1", 0.0)
    d = c.act(np.zeros(3), 0, 0, 0.1, model_id="modelB")
    assert d.method == "zero" and "modelB" in d.reason and "modelA" in d.reason
    assert c.act(np.zeros(3), 0, 0, 0.1, model_id="modelA").method == "cem"


def test_each_plan_uses_the_snapshot_in_force_when_it_started():
    c = Controller(CEM_SMALL, 1, dynamics_timeout=10.0)
    c.on_snapshot(Snapshot("old", fused(0.0)), 0.0)
    c.on_heartbeat("old", 0.0)
    assert c.act(np.zeros(3), 0, 0, 0.1).evidence_id == "old"
    c.on_snapshot(Snapshot("new", fused(0.1)), 0.2)
    ids = [c.act(np.zeros(3), 0, k, 0.3).evidence_id for k in range(1, 4)]
    assert ids == ["new"] * 3


def test_cem_colored_noise_and_kept_elites():
    config = CEMConfig(
        horizon=10,
        candidates=50,
        elites=5,
        iterations=3,
        warm_start=True,
        noise_beta=2.0,
        keep_elites=2,
    )
    cem = CEM(config, 1, seed=0)
    noise = cem._noise(2000, 10, 1)
    assert abs(float(noise.std()) - 1.0) < 0.05
    lag1 = float((noise[:, 1:] * noise[:, :-1]).mean())
    assert lag1 > 0.5  # temporally correlated
    target = torch.linspace(-1, 1, 10).view(1, 10, 1)
    objective = lambda a: -((a - target) ** 2).sum((1, 2))  # noqa: E731
    first = cem.plan(objective)
    second = cem.plan(objective)
    assert second.predicted_return >= first.predicted_return - 0.5


def test_cores_import_no_ros():
    import subprocess
    import sys

    code = (
        "import sys, planner.control, gp_dynamics.store, gp_dynamics.posterior, "
        "latent_encoder.stream, latent_encoder.checkpoint; "
        "assert not {'rclpy', 'dlgpd_interfaces'} & set(sys.modules), 'a core imported ROS'"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_every_method_plans_within_bounds_and_a_switch_takes_effect_next_plan():
    import pytest

    c = Controller(CEM_SMALL, 1, dynamics_timeout=1.0, method="ilqr")
    c.on_snapshot(Snapshot("ev1", fused(0.0)), 0.0)
    c.on_heartbeat("ev1", 0.0)
    for step, method in enumerate(("ilqr", "cem_ilqr", "cem")):
        c.set_method(method)
        d = c.act(np.zeros(3), 0, step, 0.1)
        assert d.method == method and d.planned.shape == (5, 1)
        assert np.all(np.abs(d.planned) <= 2.0) and np.isfinite(d.predicted_return)
    with pytest.raises(ValueError, match="method must be one of"):
        c.set_method("mppi")
    assert c.method == "cem"
    assert c.counters["plans_ilqr"] == c.counters["plans_cem_ilqr"] == c.counters["plans_cem"] == 1


def test_ilqr_on_gp_means_uses_exact_jacobians():
    """The closed-form derivatives of the fused means agree with finite differences."""
    from planner.gp_model import MeanModel

    f = fused(0.3)
    x = torch.tensor([[0.2, -0.4, 0.1, 0.5], [1.0, 0.3, -0.2, -1.5]], dtype=torch.float64)
    nxt, reward, jac, grad, hessian = f.expansion(x)
    eps = 1e-6
    for i in range(4):
        dx = torch.zeros_like(x)
        dx[:, i] = eps
        up, down = f.expansion(x + dx), f.expansion(x - dx)
        assert torch.allclose((up[0] - down[0]) / (2 * eps), jac[:, :, i], atol=1e-6)
        assert torch.allclose((up[1] - down[1]) / (2 * eps), grad[:, i], atol=1e-6)
        assert torch.allclose((up[3] - down[3]) / (2 * eps), hessian[:, :, i], atol=1e-5)
    model = MeanModel(f)
    step_next, cost = model.step(x[0, :3].numpy(), x[0, 3:].numpy())
    assert np.allclose(step_next, nxt[0].numpy(), atol=1e-5)
    assert abs(cost + float(reward[0])) < 1e-5
    q = model.linearize(np.stack([x[0, :3].numpy()] * 2), x[:1, 3:].numpy())
    h = np.block([[q.lxx[0], q.lux[0].T], [q.lux[0], q.luu[0]]])
    assert np.all(np.linalg.eigvalsh(h) >= 1e-4 - 1e-9)  # positive definite cost model


def test_only_plans_given_less_than_the_plan_budget_count_as_cut_by_the_deadline():
    c = Controller(CEM_SMALL, 1, dynamics_timeout=1.0, plan_budget=0.035)
    c.act(np.zeros(3), 0, 0, 0.0, budget=0.001)  # no snapshot yet: answered with zero
    assert c.counters["plans_cut_by_deadline"] == 0
    c.on_snapshot(Snapshot("ev1", fused(0.0)), 0.0)
    c.on_heartbeat("ev1", 0.0)
    assert c.act(np.zeros(3), 0, 1, 0.1, budget=0.035).method == "cem"  # the whole budget
    assert c.counters["plans_cut_by_deadline"] == 0
    assert c.act(np.zeros(3), 0, 2, 0.1, budget=0.010).method == "cem"
    assert c.act(np.array([np.nan, 0, 0]), 0, 3, 0.1, budget=0.010).method == "zero"
    assert c.counters["plans_cut_by_deadline"] == 1 and c.counters["plans"] == 2
