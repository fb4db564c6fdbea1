"""Whole plans within their budget: the tracker keeps back what the optimisers do not budget."""

import numpy as np
import pytest

from planner import methods
from planner.budget import BudgetTracker, Deadline
from planner.cem import CEMConfig
from planner.ilqr import ILQRConfig


def test_the_margin_is_the_quantile_of_recent_excesses_and_gives_time_back():
    tracker = BudgetTracker(window=10, quantile=0.9, floor=0.3, warmup=3)
    assert tracker.budget(None) is None
    assert tracker.budget(0.035) == 0.035  # nothing measured yet
    tracker.record(0.035, 0.045)
    tracker.record(0.035, 0.045)
    assert tracker.budget(0.035) == 0.035  # still warming up
    for _ in range(8):
        given = tracker.budget(0.035)
        tracker.record(given, given + 0.010)  # 10 ms the optimisers do not see
    assert tracker.margin == pytest.approx(0.010)
    assert tracker.budget(0.035) == pytest.approx(0.025)
    for _ in range(10):  # the load goes away: the time comes back within one window
        given = tracker.budget(0.035)
        tracker.record(given, given + 0.001)
    assert tracker.budget(0.035) == pytest.approx(0.034)


def test_the_margin_never_takes_the_budget_below_its_floor_and_never_adds_time():
    tracker = BudgetTracker(window=5, floor=0.3, warmup=1)
    tracker.record(0.035, 0.5)
    assert tracker.budget(0.035) == pytest.approx(0.3 * 0.035)
    tracker = BudgetTracker(window=5, warmup=1)
    tracker.record(0.035, 0.020)  # early: no negative margin
    assert tracker.margin == 0.0 and tracker.budget(0.035) == 0.035
    tracker.record(None, 1.0)  # unlimited plans are not measured
    assert tracker.margin == 0.0
    with pytest.raises(ValueError):
        BudgetTracker(quantile=0.0)


class _Clock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def test_the_method_planner_hands_its_optimisers_the_budget_less_the_measured_excess(
    monkeypatch,
):
    """A fake clock: every plan spends 8 ms outside its optimisers, which use what they are
    given; after the warm-up the optimisers get 35 - 8 ms and whole plans end at 35 ms."""
    clock = _Clock()
    monkeypatch.setattr(methods.time, "perf_counter", clock)
    planner = methods.MethodPlanner(
        CEMConfig(horizon=5, action_low=-2.0, action_high=2.0),
        ILQRConfig(horizon=5, action_low=-2.0, action_high=2.0),
        1,
        budget_quantile=0.9,
    )
    given = []

    def fake_plan(method, fused, latent, budget, started):
        given.append(budget)
        clock.now += (budget or 0.0) + 0.008
        return methods.Plan(np.zeros((5, 1)), 0.0, method)

    monkeypatch.setattr(planner, "_plan", fake_plan)
    totals = []
    for _ in range(20):
        t0 = clock.now
        planner.plan("cem", None, np.zeros(3), 0.035)
        totals.append(clock.now - t0)
    assert given[0] == pytest.approx(0.035)
    assert given[-1] == pytest.approx(0.027)
    assert totals[-1] == pytest.approx(0.035)
    planner.plan("cem", None, np.zeros(3), None)
    assert given[-1] is None
    # budget_quantile 0 (the default): the optimisers get the budget, whatever plans take
    planner = methods.MethodPlanner(
        CEMConfig(horizon=5, action_low=-2.0, action_high=2.0),
        ILQRConfig(horizon=5, action_low=-2.0, action_high=2.0),
        1,
    )
    monkeypatch.setattr(planner, "_plan", fake_plan)
    for _ in range(10):
        planner.plan("cem", None, np.zeros(3), 0.035)
    assert planner.budget is None and given[-1] == pytest.approx(0.035)


def test_a_late_frame_gets_what_is_left_of_its_deadline():
    deadline = Deadline(0.045, floor=0.001)
    tick = 1_000_000_000_000  # system ns when the frame's /clock tick was published
    deadline.tick(5_000_000_000, tick)
    # 8 ms old: 37 ms are left, more than the plan budget
    assert deadline.budget(5_000_000_000, tick + 8_000_000, 0.035) == (0.035, 0.008)
    budget, age = deadline.budget(5_000_000_000, tick + 20_000_000, 0.035)  # 25 ms left
    assert budget == pytest.approx(0.025) and age == pytest.approx(0.020)
    # past the deadline: the floor (the optimisers then run their one iteration)
    assert deadline.budget(5_000_000_000, tick + 60_000_000, 0.035)[0] == 0.001
    # an unlimited plan budget is bounded by the deadline too
    assert deadline.budget(5_000_000_000, tick + 5_000_000, None)[0] == pytest.approx(0.040)
    assert deadline.unknown == 0


def test_a_frame_whose_tick_was_not_heard_keeps_the_plan_budget_and_is_counted():
    deadline = Deadline(0.045, keep=4)
    for k in range(10):
        deadline.tick(k, 1_000 + k)
    assert deadline.budget(3, 10**12, 0.035) == (0.035, None)  # pruned: only the newest 4
    assert deadline.budget(6, 1_006, 0.035) == (0.035, 0.0)
    assert deadline.budget(9, 1_000, 0.035) == (0.035, 0.0)  # tick "in the future": age 0
    deadline.tick(42, 0)  # no source timestamp: not a tick
    assert deadline.budget(42, 10**12, 0.035) == (0.035, None)
    assert deadline.unknown == 2
    with pytest.raises(ValueError):
        Deadline(0.0)
