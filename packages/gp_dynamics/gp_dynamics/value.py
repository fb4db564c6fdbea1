"""A terminal value for the planners: value iteration on one dynamics snapshot (no ROS).

A plan of H steps sees H steps of reward. From a pendulum at rest near hanging, a swing-up pays
off after more than 30 steps, so without a value the plan that pushes against gravity for the
whole horizon ranks as high as one that swings (README, "Terminal value"), and a model with small
errors ranks it higher and is trapped there. The value V(z) of a latent state is the discounted
return of acting greedily on the snapshot's mean dynamics from z; a planner adds V at its plan's
final state, so what happens after the horizon counts, and the horizon can stay short
(``PlannerConfig.horizon``).

Value iteration with a kernel averager over support states S (fitted value iteration; an
averager keeps every backup a gamma-contraction, so it converges, Gordon 1995):

    V_k(z) = (sum_n k(z, s_n) y_k(s_n) + eps c) / (sum_n k(z, s_n) + eps)
    y_{k+1}(s) = max_{a in A} R(s, a) + gamma^m V_k(f^m(s, a))       for s in S

with R and f^m the discounted reward and the state of m steps holding action a (m = ``hold``),
k a Gaussian kernel (per-dimension lengthscales), f and r the snapshot's mean transition
and reward, A a fixed action set (the action box's corners, its centre and seeded uniform
draws), S the states the snapshot was conditioned on, thinned by farthest-point sampling, and
c = min y: far from every support state a state is worth as little as the worst one known, so
no plan is drawn off the data. f^m(S, A) and its kernel rows are computed once, so a backup is
one matrix product and refitting after an evidence swap costs seconds. The lengthscales are a
factor times the support's spread per dimension, the factor chosen by leave-one-out error on
the first pass's values; a second pass runs with it.

V has a closed-form gradient and Hessian (iLQR's terminal cost) and fits a message as a list
of numbers (``to_dict``).
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import asdict, dataclass, field

import numpy as np
import torch


@dataclass(frozen=True)
class ValueConfig:
    """``gamma``: discount (0.97: half the weight of a reward lies within 23 steps, a little
    under a swing-up); ``support_points``: support states kept; ``actions``: size of the action
    set per backup; ``iterations``: at most this many backups per pass, stopping when no value
    changes by more than ``tol`` x the values' spread; ``eps``: the prior's weight in the
    averager (against kernel weights <= 1 per support state); ``hold``: steps each action of
    the set is held for in one backup (its rewards summed with their discounts, the next state
    ``hold`` steps on). The averager blurs V a little at every backup and the fixed point
    amplifies that by 1 / (1 - gamma^hold), so holding 3 steps (0.15 s at 20 Hz) lifts the
    upright pendulum's value from -107 to -9 (README, "Terminal value")."""

    gamma: float = 0.97
    support_points: int = 600
    actions: int = 11
    iterations: int = 400
    tol: float = 1e-4
    eps: float = 1e-3
    hold: int = 3
    seed: int = 0

    def __post_init__(self) -> None:
        if not 0 < self.gamma < 1:
            raise ValueError(f"gamma must be in (0, 1), got {self.gamma}")
        if self.support_points < 2 or self.actions < 1 or self.iterations < 1 or self.hold < 1:
            raise ValueError(
                "support_points >= 2, actions >= 1, iterations >= 1 and hold >= 1 required"
            )


@dataclass
class ValueFunction:
    """V(z) = (sum_n k_n(z) values_n + eps constant) / (sum_n k_n(z) + eps), with
    k_n(z) = exp(-|z / lengthscale - points_n|^2 / 2) for normalised latents ``z`` (``points``
    are the support states divided by the lengthscales)."""

    points: np.ndarray  # N x D
    lengthscale: np.ndarray  # D
    values: np.ndarray  # N
    constant: float
    eps: float = 1e-3
    info: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.points = np.asarray(self.points, dtype=np.float64)
        self.lengthscale = np.asarray(self.lengthscale, dtype=np.float64).reshape(-1)
        self.values = np.asarray(self.values, dtype=np.float64).reshape(-1)
        if self.points.ndim != 2:
            raise ValueError(f"value: points must be N x D, got shape {self.points.shape}")
        n, d = self.points.shape
        if self.lengthscale.shape != (d,) or self.values.shape != (n,):
            raise ValueError(
                f"value: {n} x {d} points need {d} lengthscales and {n} values, got "
                f"{self.lengthscale.shape[0]} and {self.values.shape[0]}"
            )
        numbers = np.concatenate([self.points.ravel(), self.lengthscale, self.values])
        if not np.isfinite(numbers).all() or not math.isfinite(self.constant):
            raise ValueError("value: non-finite points, lengthscales, values or constant")
        if not (self.lengthscale > 0).all() or not self.eps > 0:
            raise ValueError("value: lengthscales and eps must be > 0")
        self._points_t = torch.from_numpy(self.points)
        self._inv_t = torch.from_numpy(1.0 / self.lengthscale)
        self._values_t = torch.from_numpy(self.values)

    @property
    def latent_dim(self) -> int:
        return self.points.shape[1]

    def _kernel(self, z: torch.Tensor) -> torch.Tensor:
        """Kernel weights ``M x N`` of the support states at states ``M x D``, in float64."""
        return (-0.5 * torch.cdist(z.double() * self._inv_t, self._points_t).pow_(2)).exp_()

    def __call__(self, z: torch.Tensor) -> torch.Tensor:
        """Values ``M`` of states ``M x D`` (any float dtype; computed in float64)."""
        k = self._kernel(z)
        return (k @ self._values_t + self.eps * self.constant) / (k.sum(1) + self.eps)

    def support(self, z: torch.Tensor) -> torch.Tensor:
        """Kernel mass ``M`` of the support states at states ``M x D``: against the prior's
        weight ``eps``, how much of ``__call__`` the data decide (below ``eps``, the prior
        outweighs them and V is close to the flat ``constant``)."""
        return self._kernel(z).sum(1)

    def values_np(self, z: np.ndarray) -> np.ndarray:
        """``__call__`` in numpy for a few states ``M x D`` (iLQR's line search: at these sizes
        numpy's per-call cost is a fraction of torch's)."""
        diff = np.asarray(z, dtype=np.float64)[:, None, :] / self.lengthscale - self.points
        k = np.exp(-0.5 * np.einsum("mnd,mnd->mn", diff, diff))
        return (k @ self.values + self.eps * self.constant) / (k.sum(1) + self.eps)

    def expansion(self, z: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        """Value, gradient ``D`` and Hessian ``D x D`` at one state ``z`` ``D`` (quotient rule
        on the two kernel sums)."""
        inv = 1.0 / self.lengthscale
        g = -(np.asarray(z, dtype=np.float64) * inv - self.points) * inv  # N x D: grad log k_n
        k = np.exp(-0.5 * np.einsum("nd,nd->n", g / inv, g / inv))
        s0 = k.sum() + self.eps
        value = float((k @ self.values + self.eps * self.constant) / s0)
        wk = k * (self.values - value)
        grad = wk @ g / s0
        grad_s0 = k @ g
        hessian = (g.T * wk) @ g - np.diag(wk.sum() * inv**2)
        hessian = (hessian - np.outer(grad, grad_s0) - np.outer(grad_s0, grad)) / s0
        return value, grad, 0.5 * (hessian + hessian.T)

    def to_dict(self) -> dict:
        return {
            "points": self.points.tolist(),
            "lengthscale": self.lengthscale.tolist(),
            "values": self.values.tolist(),
            "constant": self.constant,
            "eps": self.eps,
            "info": self.info,
        }

    @classmethod
    def from_dict(cls, data: dict) -> ValueFunction:
        return cls(
            data["points"],
            data["lengthscale"],
            data["values"],
            float(data["constant"]),
            float(data.get("eps", 1e-3)),
            dict(data.get("info", {})),
        )


def farthest_points(states: torch.Tensor, count: int, seed: int = 0) -> torch.Tensor:
    """Indices of ``count`` states spread over ``states`` ``N x D`` (greedy farthest-point
    sampling from a seeded first point, on standardised coordinates)."""
    n = states.shape[0]
    if count >= n:
        return torch.arange(n)
    x = (states - states.mean(0)) / states.std(0).clamp_min(1e-8)
    first = int(torch.randint(n, (1,), generator=torch.Generator().manual_seed(seed)))
    chosen = [first]
    dist = (x - x[first]).pow(2).sum(1)
    for _ in range(count - 1):
        nxt = int(torch.argmax(dist))
        chosen.append(nxt)
        dist = torch.minimum(dist, (x - x[nxt]).pow(2).sum(1))
    return torch.tensor(chosen)


def action_set(low: np.ndarray, high: np.ndarray, count: int, seed: int = 0) -> torch.Tensor:
    """``A x K`` actions in the box: its centre, its corners (up to ``count - 1``), then seeded
    uniform draws; for K = 1, ``count`` evenly spaced actions from ``low`` to ``high``."""
    low, high = np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)
    k = low.shape[0]
    if k == 1:
        return torch.linspace(float(low[0]), float(high[0]), max(count, 2)).reshape(-1, 1)
    rows = [(low + high) / 2]
    for corner in range(min(2**k, count - 1)):
        bits = np.array([(corner >> i) & 1 for i in range(k)], dtype=bool)
        rows.append(np.where(bits, high, low))
    rng = np.random.default_rng(seed)
    while len(rows) < count:
        rows.append(rng.uniform(low, high))
    return torch.from_numpy(np.stack(rows))


def _kernel(a: torch.Tensor, b: torch.Tensor, inv: torch.Tensor) -> torch.Tensor:
    return (-0.5 * torch.cdist(a * inv, b * inv).pow(2)).exp()


def _averager(
    queries: torch.Tensor, support: torch.Tensor, inv: torch.Tensor, eps: float
) -> torch.Tensor:
    """Row-stochastic weights ``M x (N + 1)``: the support states' kernel weights, then the
    prior's ``eps``."""
    k = _kernel(queries, support, inv)
    k = torch.cat([k, torch.full((k.shape[0], 1), eps, dtype=k.dtype)], dim=1)
    return k / k.sum(1, keepdim=True)


LENGTHSCALE_FACTORS = (0.05, 0.1, 0.2, 0.4)


def _leave_one_out(support: torch.Tensor, y: torch.Tensor, spread: torch.Tensor) -> float:
    """The lengthscale factor whose leave-one-out averager predicts ``y`` best."""
    errors = []
    for factor in LENGTHSCALE_FACTORS:
        k = _kernel(support, support, 1.0 / (factor * spread))
        k.fill_diagonal_(0.0)
        weight = k.sum(1)
        known = weight > 1e-6  # a point with no neighbour at this scale predicts nothing
        if int(known.sum()) < 0.9 * len(y):
            errors.append(float("inf"))
            continue
        pred = (k @ y)[known] / weight[known]
        errors.append(float((pred - y[known]).pow(2).mean()))
    return LENGTHSCALE_FACTORS[int(np.argmin(errors))]


def fit_value(
    step,
    states: torch.Tensor,
    action_dim: int,
    action_low,
    action_high,
    config: ValueConfig = ValueConfig(),
) -> ValueFunction:
    """Value iteration on ``step`` (queries ``M x (D + K)`` -> next states ``M x D``, rewards
    ``M``: a ``FusedMean`` or anything with its call signature) over ``states`` ``N x D`` (the
    snapshot's evidence states; thinned to ``config.support_points``), actions in the box
    ``action_low``..``action_high`` (scalars or ``K`` values)."""
    started = time.perf_counter()
    states = states.double()
    support = states[farthest_points(states, config.support_points, config.seed)]
    low = np.broadcast_to(np.asarray(action_low, dtype=np.float64), (action_dim,))
    high = np.broadcast_to(np.asarray(action_high, dtype=np.float64), (action_dim,))
    actions = action_set(low, high, config.actions, config.seed)
    n, a = support.shape[0], actions.shape[0]
    nxt, held = support.repeat_interleave(a, 0), actions.repeat(n, 1)  # state-major
    reward = torch.zeros(n * a, dtype=torch.float64)
    with torch.no_grad():
        for j in range(config.hold):  # each action held for `hold` steps
            nxt, r = step(torch.cat([nxt, held], dim=1))
            nxt = nxt.double()
            reward = reward + config.gamma**j * r.double()
    reward = reward.reshape(n, a)
    discount = config.gamma**config.hold
    if not (torch.isfinite(nxt).all() and torch.isfinite(reward).all()):
        raise ValueError("value: the dynamics predict non-finite states or rewards")
    spread = support.std(0).clamp_min(1e-3)
    y = reward.max(1).values / (1 - discount)  # the best first reward forever
    passes, factor = [], 0.2
    for p in range(2):
        weights = _averager(nxt, support, 1.0 / (factor * spread), config.eps)
        iterations, change = 0, float("inf")
        while iterations < config.iterations:
            iterations += 1
            c = float(y.min())
            future = (weights @ torch.cat([y, y.new_tensor([c])])).reshape(n, a)
            new = (reward + discount * future).max(1).values
            change = float((new - y).abs().max())
            y = new
            if change <= config.tol * float(y.std().clamp_min(1e-6)):
                break
        passes.append(
            {"lengthscale_factor": factor, "iterations": iterations, "last_change": change}
        )
        if p == 0:
            factor = _leave_one_out(support, y, spread)
    lengthscale = factor * spread
    info = {
        "config": asdict(config),
        "support_points": n,
        "actions": a,
        "passes": passes,
        "value_min": float(y.min()),
        "value_max": float(y.max()),
        "seconds": time.perf_counter() - started,
    }
    return ValueFunction(
        (support / lengthscale).numpy(),
        lengthscale.numpy(),
        y.numpy(),
        float(y.min()),
        config.eps,
        info,
    )


def evidence_value(fused, evidence, gamma: float, seed: int = 0) -> ValueFunction:
    """The terminal value of the snapshot ``fused`` conditioned on ``evidence``
    (``gp_dynamics.evidence.Evidence``): support states from its transition states, the action
    box spanned by its actions (what the GPs know the dynamics of), discount ``gamma``."""
    actions = evidence.actions.double()
    return fit_value(
        fused,
        evidence.states,
        actions.shape[1],
        actions.min(0).values.numpy(),
        actions.max(0).values.numpy(),
        ValueConfig(gamma=gamma, seed=seed),
    )


def attach_value(fused, evidence, gamma: float):
    """``fused`` with the terminal value of ``evidence`` set (``gamma`` 0: none), as gp_dynamics
    publishes it; for offline tools that build their own snapshot."""
    fused.value = evidence_value(fused, evidence, gamma) if gamma else None
    return fused


def planning_snapshot(fused, start: torch.Tensor, min_support: float):
    """The snapshot a plan from latent ``start`` ``D`` runs on: ``fused`` itself, or, when its
    terminal value's support there (``ValueFunction.support``) is below ``min_support``, a
    shallow twin without the value (made once per snapshot and kept on it).

    Where the evidence holds no state near the start, the value there is its flat prior, and a
    plan's terminal value only says which end states happen to reach the data: on an evidence
    draw with no slow state near hanging, plans from hanging that postpone their push ranked as
    high as pushing, and the pendulum was held off hanging for a whole trial (README, "Where the
    value knows nothing"). Such a plan is ranked by its rewards alone, as with ``value_gamma``
    0. ``min_support`` 0: always ``fused``."""
    value = fused.value
    if value is None or min_support <= 0:
        return fused
    if float(value.support(start.reshape(1, -1))[0]) >= min_support:
        return fused
    return without_value(fused)


def without_value(fused):
    """``fused``'s shallow twin without its terminal value (made once and kept on it): the
    snapshot of the plans ``planning_snapshot`` runs without the value."""
    twin = fused.__dict__.get("_without_value")
    if twin is None:
        twin = copy.copy(fused)
        twin.value = None
        fused._without_value = twin
    return twin
