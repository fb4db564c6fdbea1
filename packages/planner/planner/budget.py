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


class Deadline:
    """What is left of a realtime frame's deadline when its latent reaches the planner.

    A realtime sim_bridge publishes each frame's /clock tick, renders and publishes the frame,
    and applies the newest command at the next tick; the encoder's time and the transport are
    spent before a plan starts. ``tick`` records when a frame's tick was published (its DDS
    source timestamp, system clock, ns); ``budget`` gives a plan at most ``deadline`` seconds
    from that tick minus the frame's age, never less than ``floor`` (the optimisers then run
    their one iteration: a late frame is answered as fast as the planner can). A frame whose
    tick was not heard (or came without a source timestamp) keeps the plan budget; a tick
    stamped later than now (the sender's clock ahead of the planner's) counts as age 0. Ticks of
    the newest ``keep`` frames are kept."""

    def __init__(self, deadline: float, floor: float = 1e-3, keep: int = 64) -> None:
        if not deadline > 0 or not floor > 0 or keep < 1:
            raise ValueError("deadline > 0, floor > 0 and keep >= 1 required")
        self.deadline, self.floor, self.keep = deadline, floor, keep
        self._ticks: dict[int, int] = {}
        self.unknown = 0  # latents whose tick was not heard

    def tick(self, stamp_ns: int, published_ns: int) -> None:
        if published_ns <= 0:  # a middleware that gives no source timestamp: nothing known
            return
        self._ticks[stamp_ns] = published_ns
        if len(self._ticks) > self.keep:
            for key in sorted(self._ticks)[: len(self._ticks) - self.keep]:
                del self._ticks[key]

    def budget(
        self, stamp_ns: int, now_ns: int, budget: float | None
    ) -> tuple[float | None, float | None]:
        """(this plan's budget, the frame's age in seconds, None when its tick is unknown);
        ``budget`` is the plan budget (None: unlimited). Whether the plan was cut is the
        controller's to count: a latent answered with zero was not planned."""
        published = self._ticks.get(stamp_ns)
        if published is None:
            self.unknown += 1
            return budget, None
        age = max(0.0, (now_ns - published) / 1e9)  # a sender's clock ahead of ours: 0
        left = self.deadline - age
        if budget is not None and left >= budget:
            return budget, age
        return max(self.floor, left), age
