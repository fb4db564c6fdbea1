"""The D2E loop's settings: the seeds its trials start from never collide."""

import pytest

from dlgpd_bringup.d2e_loop import LoopConfig


def test_selection_starts_are_their_own():
    config = LoopConfig(iterations=10, select_trials=5, seed=0)
    collected = {config.collect_seed(it) for it in range(1, 11)}
    assert collected == set(range(1, 11))
    assert not collected & set(range(config.select_seed, config.select_seed + 5))
    with pytest.raises(ValueError, match="overlap the collected episodes' 5001..5010"):
        LoopConfig(iterations=10, select_trials=5, seed=5)
    LoopConfig(iterations=10, select_trials=5, seed=5, select_seed=7000)  # moved away: fine
    with pytest.raises(ValueError, match="select_trials must be >= 0"):
        LoopConfig(iterations=1, select_trials=-1)


def test_the_best_selection_is_kept_iteration_0_included():
    """``_selected``: the best mean of the selection trials wins, a tie goes to the later
    iteration, and the kept model state is a copy (later updates do not change it)."""
    import torch

    from dlgpd_bringup.d2e_loop import _selected

    class Trial:
        def __init__(self, total, success):
            self.total, self.success = total, success

    model, best = torch.nn.Linear(2, 1), None
    runs = {0: [-350.0, -360.0], 1: [-800.0, -700.0], 2: [-355.0, -355.0], 3: [-400.0, -300.0]}
    points = {}
    for it, totals in runs.items():
        points[it] = {}
        with torch.no_grad():
            model.weight.fill_(it)
        trials = [Trial(t, t > -500) for t in totals]
        best = _selected(points[it], trials, best, it, model, f"policy{it}")
    assert [p["selection_return"] for p in points.values()] == [-355.0, -750.0, -355.0, -350.0]
    assert points[1]["selection_solved"] == 0 and points[0]["selection_solved"] == 2
    score, kept, state, policy = best
    assert (score, kept, policy) == (-350.0, 3, "policy3")
    assert torch.all(state["weight"] == 3)
    # the given actor (iteration 0) stays when no iteration does better; a tie goes later
    best = None
    for it, totals in ((0, [-350.0]), (1, [-900.0]), (2, [-350.0]), (3, [-351.0])):
        with torch.no_grad():
            model.weight.fill_(it)
        best = _selected({}, [Trial(t, True) for t in totals], best, it, model, it)
    assert best[1] == 2 and torch.all(best[2]["weight"] == 2)
    best = None
    for it, totals in ((0, [-350.0]), (1, [-900.0])):
        best = _selected({}, [Trial(t, True) for t in totals], best, it, model, it)
    assert best[1] == 0
