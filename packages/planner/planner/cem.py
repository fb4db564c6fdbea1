"""Cross-entropy method over action sequences (DLGPD section 2.4). Knows nothing of GPs or ROS.

The optimiser sees only ``objective(actions) -> returns`` with actions ``N x H x K`` and returns
``N``. Non-finite returns rank last (never near the top).
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable
from dataclasses import dataclass

import torch

from planner.budget import overruns


@dataclass(frozen=True)
class CEMConfig:
    """Paper settings: horizon 20, 1000 candidates, 100 elites, <= 30 iterations, stop when the
    first action's elite std <= 0.01. ``warm_start`` shifts the previous mean by one step.
    ``corners``: every iteration, the last candidates are the action box's corners held for the
    whole horizon (all 2^K of them, or a seeded quarter of the candidates' worth when there are
    more). Sampled around the mean with a unit spread, candidates almost never push at full
    torque for a whole horizon, and where the objective is shallow (a success model's log p
    next to hanging) CEM settled on a small push-and-return while holding the full torque
    scored higher (README, "Planning on labels"). Not a default: on a dense reward the held
    corners won nothing on the pendulum and cost the cart-pole's perfect model its swing-ups
    (they join the elites and pull the mean towards a push into the rail's end)."""

    horizon: int = 20
    candidates: int = 1000
    elites: int = 100
    iterations: int = 30
    min_std: float = 0.01
    initial_std: float = 1.0
    warm_start: bool = False
    keep_elites: int = 0
    noise_beta: float = 0.0
    corners: bool = False
    action_low: float = -2.0
    action_high: float = 2.0

    def __post_init__(self) -> None:
        if self.horizon < 1 or self.candidates < 2 or self.iterations < 1:
            raise ValueError("horizon, candidates and iterations must be >= 1 (candidates >= 2)")
        if not 1 <= self.elites <= self.candidates:
            raise ValueError(f"elites must be in [1, candidates], got {self.elites}")
        if not self.action_low < self.action_high:
            raise ValueError("action_low must be < action_high")
        if not 0 <= self.keep_elites <= self.elites:
            raise ValueError(f"keep_elites must be in [0, elites], got {self.keep_elites}")


PAPER = CEMConfig()


@dataclass
class CEMResult:
    actions: torch.Tensor  # H x K, the final mean
    predicted_return: float
    iterations: int


class CEM:
    """Stateful CEM (keeps the previous plan for warm starts)."""

    def __init__(self, config: CEMConfig, action_dim: int = 1, seed: int = 0) -> None:
        self.config, self.action_dim = config, action_dim
        self.generator = torch.Generator().manual_seed(seed)
        self._previous: torch.Tensor | None = None
        self._kept: torch.Tensor | None = None
        self.budget_stops = 0

    def reset(self) -> None:
        self._previous = None
        self._kept = None

    def remember(self, actions: torch.Tensor) -> None:
        """Warm-start the next plan from ``actions`` ``H x K`` (a plan another method made)."""
        self._previous = actions.detach().float().clone()
        self._kept = None

    def _corners(self, k: int) -> torch.Tensor:
        """The action box's corners ``C x K`` that ``corners`` adds to every iteration."""
        c = self.config
        room = max(1, c.candidates // 4)
        if k <= 30 and 2**k <= room:
            signs = torch.tensor(list(itertools.product((0.0, 1.0), repeat=k)))
        else:
            signs = torch.randint(0, 2, (room, k), generator=self.generator).float()
        return c.action_low + signs * (c.action_high - c.action_low)

    def _noise(self, n: int, h: int, k: int) -> torch.Tensor:
        """Unit-variance sampling noise ``n x h x k``; temporally correlated ("colored", power
        ~ 1/f^beta, as in iCEM) when ``noise_beta`` > 0, white otherwise."""
        beta = self.config.noise_beta
        if beta <= 0 or h < 2:
            return torch.randn(n, h, k, generator=self.generator)
        freqs = torch.fft.rfftfreq(h)
        freqs[0] = freqs[1]
        scale = freqs.pow(-beta / 2.0).view(1, -1, 1)
        re = torch.randn(n, freqs.shape[0], k, generator=self.generator)
        im = torch.randn(n, freqs.shape[0], k, generator=self.generator)
        signal = torch.fft.irfft(torch.complex(re, im) * scale, n=h, dim=1)
        return signal / signal.pow(2).mean(dim=1, keepdim=True).sqrt().clamp_min(1e-8)

    def plan(
        self, objective: Callable[[torch.Tensor], torch.Tensor], budget: float | None = None
    ) -> CEMResult:
        """Optimise; with ``budget`` (seconds), stop before an iteration that would overrun it
        (at least one iteration always runs), so a loaded machine costs quality, not deadlines."""
        c = self.config
        started = time.perf_counter()
        h, k = c.horizon, self.action_dim
        mean = torch.zeros(h, k)
        kept = None
        if c.warm_start and self._previous is not None:
            mean[:-1] = self._previous[1:]
            if self._kept is not None:  # last step's best sequences, shifted by one step
                kept = torch.cat([self._kept[:, 1:], self._kept[:, -1:]], dim=1)
        std = torch.full((h, k), c.initial_std)
        corners = self._corners(k) if c.corners else None
        best_return, iterations = float("-inf"), 0
        for iteration in range(1, c.iterations + 1):
            iterations = iteration
            # sample (keeping the best few of the previous iteration, as in iCEM)
            noise = self._noise(c.candidates, h, k)
            candidates = (mean + std * noise).clamp(c.action_low, c.action_high)
            if kept is not None:
                candidates[: kept.shape[0]] = kept
            if corners is not None:
                candidates[-corners.shape[0] :] = corners[:, None, :]
            # score
            returns = objective(candidates)
            returns = torch.where(
                torch.isfinite(returns), returns, torch.full_like(returns, -torch.inf)
            )
            # select elites
            top = torch.topk(returns, c.elites).indices
            elites = candidates[top]
            kept = elites[: c.keep_elites] if c.keep_elites else None
            # update
            mean, std = elites.mean(0), elites.std(0, unbiased=False)
            best_return = float(returns[top].mean())
            if float(std[0].max()) <= c.min_std:
                break
            if overruns(started, iteration, budget):
                self.budget_stops += 1
                break
        self._previous = mean
        self._kept = kept
        return CEMResult(mean, best_return, iterations)
