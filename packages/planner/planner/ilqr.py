"""Box-constrained iLQR (control-limited DDP, Tassa, Mansard and Todorov, ICRA 2014).

Knows nothing of GPs or ROS: the optimiser sees a ``model`` with two methods,

* ``step(x, u) -> (x_next, cost)``: one state ``D`` and action ``K`` -> the next state ``D``
  and the cost of (x, u) (a float),
* ``linearize(states, actions)``: the dynamics Jacobians and a quadratic model of the cost
  along that trajectory (positive semi-definite cost Hessians), as an object with the fields of
  ``Expansion`` (``planner.gp_model.MeanModel`` gives them for the GP means),

and minimises the summed cost over ``H`` steps under the box ``action_low <= u <= action_high``.
A model may also have ``step_batch(X, U) -> (X_next, costs)`` (``M`` states and actions at
once) and ``terminal_batch(X)``: when the full step fails, the line search then tries all the
smaller step sizes in one pass.
All arrays are numpy float64 (at these sizes - a few states, one to a few actions, 30 steps -
per-operation overhead dominates, and numpy's is a tenth of torch's). Each iteration: backward pass (Levenberg-Marquardt regularisation ``mu`` on the value Hessian,
the box-constrained QP per step solved by projected Newton, zero feedback on clamped
controls), then a forward pass with a backtracking line search on the step size; ``mu``
shrinks after an accepted step and grows after a failed one. The plan is anytime like CEM's:
with a budget, no iteration starts that would overrun it, and no line-search step either.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from planner.budget import overruns


@dataclass(frozen=True)
class ILQRConfig:
    """``iterations``: at most this many backward/forward passes per plan (the DESIGN.md
    yardstick: H = 30, 3 iterations). ``warm_start`` shifts the previous plan by one step."""

    horizon: int = 30
    iterations: int = 3
    action_low: float = -2.0
    action_high: float = 2.0
    warm_start: bool = True
    mu_init: float = 1e-3
    mu_min: float = 1e-8
    mu_max: float = 1e8
    mu_factor: float = 4.0
    line_search: tuple[float, ...] = (1.0, 0.5, 0.25, 0.1, 0.03)
    # converged when the predicted or the achieved decrease is below this x |cost| (a smaller
    # achieved one is rounding, not a step)
    tolerance: float = 1e-7

    def __post_init__(self) -> None:
        if self.horizon < 1 or self.iterations < 1:
            raise ValueError("horizon and iterations must be >= 1")
        if not self.action_low < self.action_high:
            raise ValueError("action_low must be < action_high")
        if not 0 < self.mu_min <= self.mu_init <= self.mu_max:
            raise ValueError("expected 0 < mu_min <= mu_init <= mu_max")
        if not self.line_search or any(not 0 < a <= 1 for a in self.line_search):
            raise ValueError("line_search steps must be in (0, 1]")


@dataclass
class Expansion:
    """Along a trajectory of H steps: ``fx`` H x D x D, ``fu`` H x D x K, ``lx`` H x D,
    ``lu`` H x K, ``lxx`` H x D x D, ``luu`` H x K x K, ``lux`` H x K x D; the terminal cost's
    gradient ``vx`` D and Hessian ``vxx`` D x D at the final state (None: no terminal cost)."""

    fx: np.ndarray
    fu: np.ndarray
    lx: np.ndarray
    lu: np.ndarray
    lxx: np.ndarray
    luu: np.ndarray
    lux: np.ndarray
    vx: np.ndarray | None = None
    vxx: np.ndarray | None = None


@dataclass
class ILQRResult:
    actions: np.ndarray  # H x K
    cost: float
    iterations: int
    accepted: int  # iterations whose step was accepted


def _terminal(model, x: np.ndarray) -> float:
    """The model's terminal cost of ``x`` (models without one: 0)."""
    terminal = getattr(model, "terminal", None)
    return float(terminal(x)) if terminal is not None else 0.0


def box_qp(
    hessian: np.ndarray,
    gradient: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    start: np.ndarray | None = None,
    iterations: int = 30,
) -> tuple[np.ndarray, np.ndarray] | None:
    """min 0.5 x'Hx + g'x subject to lower <= x <= upper, by projected Newton.

    Returns the minimiser and the mask of free (not clamped) coordinates, or None when the
    Hessian of the free coordinates is not positive definite.
    """
    if gradient.shape[0] == 1:  # one control: the clipped Newton step is exact
        h = float(hessian[0, 0])
        if h <= 0:
            return None
        x = min(max(-float(gradient[0]) / h, float(lower[0])), float(upper[0]))
        grad = float(gradient[0]) + h * x
        clamped = (x <= lower[0] and grad > 0) or (x >= upper[0] and grad < 0)
        return np.array([x]), np.array([not clamped])
    x = np.clip(np.zeros_like(gradient) if start is None else start, lower, upper)

    def value(v: np.ndarray) -> float:
        return float(0.5 * v @ hessian @ v + gradient @ v)

    for _ in range(iterations):
        grad = gradient + hessian @ x
        free = ~(((x <= lower) & (grad > 0)) | ((x >= upper) & (grad < 0)))
        if not free.any():
            break
        try:
            chol = np.linalg.cholesky(hessian[np.ix_(free, free)])
        except np.linalg.LinAlgError:
            return None
        g_f = grad[free]
        if float(np.abs(g_f).max()) < 1e-12:
            break
        direction = np.zeros_like(x)
        direction[free] = -np.linalg.solve(chol.T, np.linalg.solve(chol, g_f))
        step, old = 1.0, value(x)
        candidate = x
        while step > 1e-8:
            candidate = np.clip(x + step * direction, lower, upper)
            if value(candidate) <= old + 1e-12:
                break
            step *= 0.5
        moved = float(np.abs(candidate - x).max())
        x = candidate
        if moved < 1e-13:
            break
    grad = gradient + hessian @ x
    free = ~(((x <= lower) & (grad > 0)) | ((x >= upper) & (grad < 0)))
    return x, free


class ILQR:
    """Stateful iLQR (keeps the previous plan for warm starts); any action dimension."""

    def __init__(self, config: ILQRConfig, action_dim: int = 1) -> None:
        self.config, self.action_dim = config, action_dim
        self._previous: np.ndarray | None = None
        self.mu = config.mu_init
        self.budget_stops = 0

    def reset(self) -> None:
        self._previous = None
        self.mu = self.config.mu_init

    def remember(self, actions: np.ndarray) -> None:
        """Warm-start the next plan from ``actions`` ``H x K`` (a plan another method made)."""
        self._previous = np.array(actions, dtype=np.float64)

    def initial_actions(self) -> np.ndarray:
        """The warm start (previous plan shifted by one step, last action repeated) or zeros."""
        c, h = self.config, self.config.horizon
        actions = np.zeros((h, self.action_dim))
        if c.warm_start and self._previous is not None:
            actions[:-1] = self._previous[1:]
            actions[-1] = self._previous[-1]
        return actions

    def _backward(self, e: Expansion, actions: np.ndarray, mu: float):
        """Gains ``k`` H x K, ``K`` H x K x D and the expected reduction terms, or None.

        One step of the recursion works on z = (x, u) jointly: with J = [fx fu] and the cost's
        gradient and Hessian in z, Q = l_zz + J' Vxx J and q = l_z + J' Vx are two products;
        the Levenberg-Marquardt term mu fu' J (precomputed for all steps) regularises the u rows.
        """
        c = self.config
        h, d = e.fx.shape[0], e.fx.shape[1]
        jac = np.concatenate([e.fx, e.fu], axis=2)  # H x D x (D + K)
        grad = np.concatenate([e.lx, e.lu], axis=1)  # H x (D + K)
        hess = np.concatenate(
            [
                np.concatenate([e.lxx, np.swapaxes(e.lux, 1, 2)], axis=2),
                np.concatenate([e.lux, e.luu], axis=2),
            ],
            axis=1,
        )  # H x (D + K) x (D + K)
        reg = mu * (np.swapaxes(e.fu, 1, 2) @ jac)  # H x K x (D + K)
        jac_t = np.swapaxes(jac, 1, 2)
        k_ff = np.zeros_like(actions)
        k_fb = np.zeros((h, self.action_dim, d))
        vx = np.zeros(d) if e.vx is None else e.vx.copy()
        vxx = np.zeros((d, d)) if e.vxx is None else e.vxx.copy()
        dv1 = dv2 = 0.0
        lower = np.full(self.action_dim, c.action_low)
        upper = np.full(self.action_dim, c.action_high)
        for t in range(h - 1, -1, -1):
            q = grad[t] + jac_t[t] @ vx
            big_q = hess[t] + jac_t[t] @ (vxx @ jac[t])
            qx, qu = q[:d], q[d:]
            qxx = big_q[:d, :d]
            qux = big_q[d:, :d] + reg[t, :, :d]
            quu = big_q[d:, d:] + reg[t, :, d:]
            solved = box_qp(
                quu, qu, lower - actions[t], upper - actions[t], k_ff[min(t + 1, h - 1)]
            )
            if solved is None:
                return None
            kt, free = solved
            if self.action_dim == 1:  # the common case, without the general solve's overhead
                gain = -qux / quu[0, 0] if free[0] else np.zeros((1, d))
            else:
                gain = np.zeros((self.action_dim, d))
                if free.any():
                    gain[free] = -np.linalg.solve(quu[np.ix_(free, free)], qux[free])
            k_ff[t], k_fb[t] = kt, gain
            quu_k = quu @ kt
            dv1 += float(kt @ qu)
            dv2 += float(0.5 * kt @ quu_k)
            vx = qx + gain.T @ (quu_k + qu) + qux.T @ kt
            vxx = qxx + gain.T @ (quu @ gain + qux) + qux.T @ gain
            vxx = 0.5 * (vxx + vxx.T)
        return k_ff, k_fb, dv1, dv2

    def feedback(self, model, x0: np.ndarray, actions: np.ndarray) -> np.ndarray | None:
        """The first action's feedback gain ``K x D`` of the plan ``actions`` ``H x K`` from
        ``x0``: one backward pass along its rollout (no regularisation, or the current ``mu``
        if that has none; zero rows for controls clamped at the box). The time-varying LQR
        policy of the plan's linearisation: for a state x0 + dx, u0 + gain @ dx. None when not
        even the regularised pass exists."""
        x0 = np.asarray(x0, dtype=np.float64).reshape(-1)
        actions = np.asarray(actions, dtype=np.float64)
        states, _ = self.rollout(model, x0, actions)
        expansion = model.linearize(states, actions)
        for mu in (0.0, self.mu):
            backward = self._backward(expansion, actions, mu)
            if backward is not None:
                return backward[1][0]
        return None

    def best_first_step(
        self, model, x0: np.ndarray, actions: np.ndarray, change: np.ndarray, steps
    ) -> np.ndarray:
        """The first action ``actions[0] + a * change`` (clipped to the box), of the step sizes
        ``steps``, whose plan (the rest of ``actions`` unchanged) costs least from ``x0``: one
        ``_forward_all`` pass with ``change`` as the first step's feed-forward and no feedback
        (needs a model with ``step_batch``)."""
        h, d = actions.shape[0], np.asarray(x0).shape[-1]
        k_ff = np.zeros_like(actions)
        k_ff[0] = change
        k_fb = np.zeros((h, self.action_dim, d))
        _, tried, total = self._forward_all(
            model, x0, np.zeros((h + 1, d)), actions, k_ff, k_fb, steps
        )
        return tried[int(np.argmin(total)), 0]

    @staticmethod
    def rollout(model, x0: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, float]:
        """States ``(H+1) x D`` and total cost of open-loop ``actions`` ``H x K`` (with the
        model's terminal cost of the final state, when it has one)."""
        states = np.empty((actions.shape[0] + 1, x0.shape[0]))
        states[0], total = x0, 0.0
        for t in range(actions.shape[0]):
            nxt, cost = model.step(states[t], actions[t])
            states[t + 1], total = nxt, total + float(cost)
        return states, total + _terminal(model, states[-1])

    def _forward_all(self, model, x0, states, actions, k_ff, k_fb, alphas):
        """``_forward`` of several step sizes ``alphas`` at once, for a model with
        ``step_batch``: states ``S x (H+1) x D``, actions ``S x H x K`` and total costs ``S``."""
        c = self.config
        alphas = np.asarray(alphas, dtype=np.float64)[:, None]
        new_states = np.empty((len(alphas),) + states.shape)
        new_actions = np.empty((len(alphas),) + actions.shape)
        new_states[:, 0] = x0
        total = np.zeros(len(alphas))
        for t in range(actions.shape[0]):
            u = actions[t] + alphas * k_ff[t] + (new_states[:, t] - states[t]) @ k_fb[t].T
            new_actions[:, t] = np.minimum(np.maximum(u, c.action_low), c.action_high)
            new_states[:, t + 1], cost = model.step_batch(new_states[:, t], new_actions[:, t])
            total += cost
        terminal = getattr(model, "terminal_batch", None)
        if terminal is not None:
            total += terminal(new_states[:, -1])
        else:
            total += [_terminal(model, x) for x in new_states[:, -1]]
        return new_states, new_actions, total

    def _forward(self, model, x0, states, actions, k_ff, k_fb, alpha):
        c = self.config
        new_states = np.empty_like(states)
        new_actions = np.empty_like(actions)
        new_states[0], total = x0, 0.0
        for t in range(actions.shape[0]):
            u = actions[t] + alpha * k_ff[t] + k_fb[t] @ (new_states[t] - states[t])
            new_actions[t] = np.minimum(np.maximum(u, c.action_low), c.action_high)
            nxt, cost = model.step(new_states[t], new_actions[t])
            new_states[t + 1], total = nxt, total + float(cost)
        return new_states, new_actions, total + _terminal(model, new_states[-1])

    def plan(
        self,
        model,
        x0: np.ndarray,
        budget: float | None = None,
        actions: np.ndarray | None = None,
    ) -> ILQRResult:
        """Optimise from ``actions`` ``H x K`` (default: the warm start); ``budget`` in s."""
        c = self.config
        started = time.perf_counter()
        x0 = np.asarray(x0, dtype=np.float64).reshape(-1)
        start = self.initial_actions() if actions is None else np.asarray(actions, np.float64)
        actions = np.clip(start, c.action_low, c.action_high)
        states, cost = self.rollout(model, x0, actions)
        iterations = accepted = 0
        for iteration in range(1, c.iterations + 1):
            iterations = iteration
            expansion = model.linearize(states, actions)
            backward = None
            while backward is None and self.mu <= c.mu_max:
                backward = self._backward(expansion, actions, self.mu)
                if backward is None:
                    self.mu = max(self.mu * c.mu_factor, c.mu_min)
            if backward is None:
                break  # not even a heavily regularised step exists
            k_ff, k_fb, dv1, dv2 = backward
            if -(dv1 + dv2) <= c.tolerance * max(abs(cost), 1.0):
                # no step is predicted to lower the cost (e.g. every control clamped at the
                # box): converged. Trying anyway would fail (or win by rounding) and raise mu
                # for every later plan: growing after each such plan, it froze the plans.
                break
            step, cut = None, False
            searching = time.perf_counter()
            # the full step first; when it fails, a model with step_batch tries all the
            # smaller ones in one pass (one product per time step for all of them)
            batch = hasattr(model, "step_batch") and len(c.line_search) > 1
            tried = None
            for n, alpha in enumerate(c.line_search):
                if n and budget is not None and tried is None:
                    now = time.perf_counter()  # a deep line search must not overrun either
                    if now - started + (now - searching) / n > budget:
                        cut = True
                        break
                if n and batch:
                    if tried is None:
                        tried = self._forward_all(
                            model, x0, states, actions, k_ff, k_fb, c.line_search[1:]
                        )
                    new_states, new_actions, new_cost = (t[n - 1] for t in tried)
                    new_cost = float(new_cost)
                else:
                    new_states, new_actions, new_cost = self._forward(
                        model, x0, states, actions, k_ff, k_fb, alpha
                    )
                expected = -(alpha * dv1 + alpha * alpha * dv2)
                decrease = cost - new_cost  # a real one: more than rounding of the cost
                if decrease > c.tolerance * max(abs(cost), 1.0) and (
                    expected <= 0 or decrease / expected > 1e-4
                ):
                    step = (new_states, new_actions, new_cost)
                    break
            if cut and step is None:  # out of time, not a failed step: keep mu
                self.budget_stops += 1
                break
            if step is None:
                self.mu = min(self.mu * c.mu_factor, c.mu_max)
            else:
                change = (cost - step[2]) / max(abs(cost), 1e-12)
                states, actions, cost = step
                accepted += 1
                self.mu = max(self.mu / c.mu_factor, c.mu_min)
                if change < c.tolerance:
                    break
            if overruns(started, iteration, budget):
                self.budget_stops += 1
                break
        self._previous = actions.copy()
        return ILQRResult(actions, cost, iterations, accepted)
