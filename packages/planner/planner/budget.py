"""The anytime rule shared by the optimisers: no iteration starts that would overrun the budget."""

from __future__ import annotations

import time


def overruns(started: float, iterations_done: int, budget: float | None) -> bool:
    """True when one more iteration, at the mean cost of the ``iterations_done`` so far since
    ``started`` (``time.perf_counter()``), would end beyond ``budget`` seconds (None: never)."""
    if budget is None:
        return False
    elapsed = time.perf_counter() - started
    return elapsed * (iterations_done + 1) / iterations_done > budget
