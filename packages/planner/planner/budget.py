"""The anytime rule shared by the optimisers: no iteration starts that would overrun the budget."""

from __future__ import annotations

import time
from collections import deque


def overruns(started: float, iterations_done: int, budget: float | None) -> bool:
    """True when one more iteration, at the mean cost of the ``iterations_done`` so far since
    ``started`` (``time.perf_counter()``), would end beyond ``budget`` seconds (None: never)."""
    if budget is None:
        return False
    elapsed = time.perf_counter() - started
    return elapsed * (iterations_done + 1) / iterations_done > budget


class BudgetTracker:
    """Keeps whole plans inside their budget when the machine is loaded.

    The optimisers stop before an iteration that would overrun, but each plan also spends time
    they do not budget: the first iteration always runs, iLQR refines after CEM's share, the
    two plans are compared, and a process preempted by its neighbours on a busy machine loses
    wall-clock time mid-iteration. On a loaded 2-core machine that made live plans with a 35 ms
    budget take 42 ms (p50) and 57 ms (p95). The tracker measures each plan's excess over the
    budget it was given and hands the optimisers ``budget`` minus the ``quantile`` of the last
    ``window`` excesses, never less than ``floor`` x ``budget``: so about ``quantile`` of whole
    plans end within ``budget`` (on that machine the margin was about 4 ms offline and 10-20 ms
    live), and an unloaded period after a loaded one gives the time back within one window.
    Planner parameter ``budget_quantile`` (0 = no tracker; README, "Whole plans within the
    budget")."""

    def __init__(
        self, window: int = 40, quantile: float = 0.9, floor: float = 0.3, warmup: int = 5
    ) -> None:
        if window < 1 or not 0 < quantile <= 1 or not 0 < floor <= 1 or warmup < 1:
            raise ValueError("window >= 1, quantile and floor in (0, 1], warmup >= 1 required")
        self.window, self.quantile, self.floor, self.warmup = window, quantile, floor, warmup
        self._excess: deque[float] = deque(maxlen=window)
        self.margin = 0.0  # seconds taken off the next plan's budget

    def budget(self, budget: float | None) -> float | None:
        """The optimisers' share of a plan of ``budget`` seconds (None: unlimited)."""
        if budget is None:
            return None
        return max(self.floor * budget, budget - self.margin)

    def record(self, given: float | None, elapsed: float) -> None:
        """A plan given ``given`` seconds (``budget``'s answer) took ``elapsed``."""
        if given is None:
            return
        self._excess.append(elapsed - given)
        if len(self._excess) >= self.warmup:
            ordered = sorted(self._excess)
            index = min(len(ordered) - 1, int(self.quantile * len(ordered)))
            self.margin = max(0.0, ordered[index])
