"""Rollout workers: real processes scoring a share of the candidates, the same returns as the
planner alone, and a worker that dies or fails costs speed, never a plan."""

import os
import signal
import time

import numpy as np
import torch
from gp_dynamics.posterior import FusedMean, GPHyper, GPPosterior, snapshot
from gp_dynamics.value import ValueFunction

from planner.cem import CEMConfig
from planner.control import Controller, Snapshot
from planner.workers import RolloutWorkers


def two_link(seed: int = 0) -> FusedMean:
    """A 2-D latent with 2 actions: s' = s + 0.1 tanh(a), reward -|s - (1, -1)|^2."""
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(80, 4, generator=g, dtype=torch.float64) * 4 - 2
    th = GPHyper(
        torch.full((2, 4), 1.5), torch.full((2,), 0.5), torch.full((2,), 1e-4), "identity"
    )
    rh = GPHyper(
        torch.full((1, 4), 1.5),
        torch.tensor([4.0]),
        torch.tensor([1e-4]),
        "constant",
        torch.tensor([-2.0]),
    )
    nxt = x[:, :2] + 0.1 * torch.tanh(x[:, 2:])
    reward = -((x[:, 0] - 1) ** 2 + (x[:, 1] + 1) ** 2)
    return FusedMean(
        snapshot(GPPosterior(th, x, nxt.T)), snapshot(GPPosterior(rh, x, reward[None]))
    )


def candidates(n: int = 200, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(n, 8, 2, generator=g) * 4 - 2


def test_workers_score_their_share_with_the_planners_returns_and_a_dead_one_is_replaced_here():
    snap = two_link()
    snap.value = ValueFunction(
        np.random.default_rng(0).uniform(-2, 2, (30, 2)), np.ones(2), -np.arange(30.0), -40.0
    )
    start = torch.tensor([0.3, -0.2])
    actions = candidates()
    with torch.no_grad():
        alone = snap.rollout_returns(start, actions, 0.5, 2, 0.3)
    workers = RolloutWorkers(2, share=0.5)
    try:
        assert workers.alive == 2
        objective = workers.objective(snap, start, 0.5, 2, 0.3)
        with torch.no_grad():
            shared = objective(actions)
            again = objective(candidates(seed=1))
        torch.testing.assert_close(shared, alone, rtol=1e-5, atol=1e-4)
        assert workers.counters["worker_batches"] == 4  # two workers, two batches
        assert again.shape == (200,) and not torch.equal(again, shared)
        small = objective(actions[:20])  # too few to share: scored here alone
        torch.testing.assert_close(small, alone[:20], rtol=1e-5, atol=1e-4)
        assert workers.counters["worker_batches"] == 4

        os.kill(workers.pids()[0], signal.SIGKILL)  # a worker dies between two plans
        time.sleep(0.3)
        with torch.no_grad():
            after = objective(actions)
        torch.testing.assert_close(after, alone, rtol=1e-5, atol=1e-4)
        assert workers.alive == 1 and workers.counters["workers_lost"] == 1
        assert workers.problems and workers.problems[0]

        # the survivor answers an error (it is asked for a snapshot it was never sent):
        # dropped, and its share scored here
        other = two_link(seed=1)
        objective = workers.objective(other, start)
        workers._holds[0] = workers._token(other)
        with torch.no_grad():
            scored = objective(actions)
            expected = other.rollout_returns(start, actions)
        torch.testing.assert_close(scored, expected, rtol=1e-5, atol=1e-4)
        assert workers.alive == 0 and workers.counters["workers_lost"] == 2
        assert "KeyError" in workers.problems[1]
        with torch.no_grad():  # no worker left: the planner scores everything itself
            torch.testing.assert_close(
                workers.objective(snap, start, 0.5, 2, 0.3)(actions), alone, rtol=0, atol=0
            )
    finally:
        workers.close()
    assert workers.alive == 0


def test_a_controller_with_a_rollout_worker_plans_as_one_without():
    """The same seed, the same snapshot: the same plans with a worker as without."""
    cem = CEMConfig(horizon=6, candidates=64, elites=8, iterations=3, warm_start=True)
    plans = []
    for workers in (0, 1):
        c = Controller(cem, 2, dynamics_timeout=5.0, method="cem", rollout_workers=workers)
        try:
            c.on_snapshot(Snapshot("ev1", two_link()), 0.0)
            c.on_heartbeat("ev1", 0.0)
            plans.append([c.act(np.array([0.5, 0.0]), 0, k, 0.1).planned for k in range(3)])
            if workers:
                assert c.planner.workers.counters["worker_batches"] == 9
                pid = c.planner.workers.pids()[0]
        finally:
            c.close()
    for a, b in zip(*plans, strict=True):
        np.testing.assert_allclose(a, b, atol=1e-5)
    time.sleep(0.2)
    try:  # closed: the process is gone
        os.kill(pid, 0)
        gone = False
    except ProcessLookupError:
        gone = True
    assert gone
