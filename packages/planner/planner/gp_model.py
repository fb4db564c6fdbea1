"""The GP means of one snapshot as an iLQR model (``planner.ilqr``), without ROS."""

from __future__ import annotations

import numpy as np
import torch
from gp_dynamics.labelled import success_reward_np
from gp_dynamics.posterior import FusedMean

from planner.ilqr import Expansion


def positive_definite(hessian: np.ndarray, min_curvature: float) -> np.ndarray:
    """``hessian`` (``... x N x N``, symmetric) with its eigenvalues clipped at ``min_curvature``."""
    values, vectors = np.linalg.eigh(hessian)
    return (vectors * np.maximum(values, min_curvature)[..., None, :]) @ np.swapaxes(
        vectors, -1, -2
    )


class MeanModel:
    """The GP means of one snapshot as an iLQR model (``planner.ilqr``): cost = -reward.

    ``step`` evaluates the fused means of one query in numpy (a few microseconds, where a torch
    call costs tens); ``linearize`` gives the closed-form transition Jacobians and the reward's
    gradient and Hessian (``FusedMean.expansion``); the cost Hessian of each step (state and
    action jointly) is made positive definite by clipping its eigenvalues at ``min_curvature``.
    """

    def __init__(
        self,
        fused: FusedMean,
        min_curvature: float = 1e-4,
        terminal_weight: float = 0.0,
        coast_steps: int = 0,
    ) -> None:
        self.fused, self.min_curvature = fused, min_curvature
        self.terminal_weight, self.coast_steps = terminal_weight, coast_steps
        self.latent_dim = fused.latent_dim
        self._proj, self._weights = fused.projection()
        self._constant = fused.reward_constant
        self._query = np.ones(2 * fused.input_dim + 1)  # [x, u, (x, u)^2, 1], reused by step
        self._success = getattr(fused, "success_np", None)  # reward: labels (LabelledMean)

    def step(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, float]:
        d, din, q = self.latent_dim, self.fused.input_dim, self._query
        q[:d], q[d:din] = x, u
        np.multiply(q[:din], q[:din], out=q[din : 2 * din])
        out = self._weights @ np.exp(self._proj @ q)
        if self._success is not None:
            return x + out[:d], -success_reward_np(self._success, q[:din])
        return x + out[:d], -(float(out[d]) + self._constant)

    def step_batch(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``step`` of ``M`` states ``M x D`` and actions ``M x K`` in one product (iLQR's
        line search tries all its step sizes at once): next states ``M x D``, costs ``M``."""
        d, din = self.latent_dim, self.fused.input_dim
        q = np.empty((2 * din + 1, x.shape[0]))
        q[:d], q[d:din], q[2 * din] = x.T, u.T, 1.0
        np.multiply(q[:din], q[:din], out=q[din : 2 * din])
        out = self._weights @ np.exp(self._proj @ q)  # G x M
        if self._success is not None:
            return x + out[:d].T, -success_reward_np(self._success, q[:din].T)
        return x + out[:d].T, -(out[d] + self._constant)

    def _coast(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """States ``(C+1) x M x D`` of ``coast_steps`` steps at zero action from ``M`` states
        ``M x D``, and their costs ``M``."""
        rest = np.zeros((x.shape[0], self.fused.input_dim - self.latent_dim))
        states, total = [np.asarray(x, dtype=np.float64)], np.zeros(x.shape[0])
        for _ in range(self.coast_steps):
            nxt, cost = self.step_batch(states[-1], rest)
            states.append(nxt)
            total += cost
        return np.stack(states), total

    def _has_terminal(self) -> bool:
        return bool(self.terminal_weight or self.coast_steps or self.fused.value is not None)

    def terminal(self, x: np.ndarray) -> float:
        """Terminal cost of the final state: the cost of ``coast_steps`` steps at zero action,
        then ``terminal_weight`` x the cost (minus reward) of the state they end in, minus the
        snapshot's terminal value (``fused.value``) of that state."""
        return float(self.terminal_batch(np.asarray(x, dtype=np.float64)[None])[0])

    def terminal_batch(self, x: np.ndarray) -> np.ndarray:
        """``terminal`` of ``M`` final states ``M x D``: costs ``M``."""
        if not self._has_terminal():
            return np.zeros(x.shape[0])
        states, total = self._coast(x)
        x = states[-1]
        if self.terminal_weight:
            rest = np.zeros((x.shape[0], self.fused.input_dim - self.latent_dim))
            total += self.terminal_weight * self.step_batch(x, rest)[1]
        if self.fused.value is not None:
            total -= self.fused.value.values_np(x)
        return total

    def _positive(self, hessian: np.ndarray) -> np.ndarray:
        return positive_definite(hessian, self.min_curvature)

    def terminal_expansion(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Gradient ``D`` and positive-definite (Gauss-Newton) Hessian ``D x D`` of ``terminal``
        at ``x``: the rest cost's expansion at the coast's end, carried back through its steps
        (V_x = l_x + f_x' V_x, V_xx = l_xx + f_x' V_xx f_x, no second derivatives of f); the
        terminal value's own gradient and Hessian (made positive definite) at the coast's end."""
        d = self.latent_dim
        if not self._has_terminal():
            return np.zeros(d), np.zeros((d, d))
        states = self._coast(np.asarray(x, dtype=np.float64)[None])[0][:, 0]
        w = self.terminal_weight
        vx, vxx = np.zeros(d), np.zeros((d, d))
        if w or self.coast_steps:  # a value alone needs no GP expansion
            rest = np.zeros((len(states), self.fused.input_dim - d))
            query = torch.from_numpy(np.concatenate([states, rest], axis=1))
            _, _, jac, grad, hessian = (t.numpy() for t in self.fused.expansion(query))
            vx = -w * grad[-1, :d]
            vxx = self._positive(-w * hessian[-1, :d, :d]) if w else vxx
        if self.fused.value is not None:
            _, value_grad, value_hessian = self.fused.value.expansion(states[-1])
            vx = vx - value_grad
            vxx = vxx + self._positive(-value_hessian)
        for t in range(self.coast_steps - 1, -1, -1):
            fx = jac[t, :, :d]
            vx = -grad[t, :d] + fx.T @ vx
            vxx = self._positive(-hessian[t, :d, :d]) + fx.T @ vxx @ fx
        return vx, 0.5 * (vxx + vxx.T)

    def linearize(self, states: np.ndarray, actions: np.ndarray) -> Expansion:
        d = self.latent_dim
        query = torch.from_numpy(np.concatenate([states[:-1], actions], axis=1))
        _, _, jac, grad, hessian = (t.numpy() for t in self.fused.expansion(query))
        cost_h = self._positive(-hessian)  # the cost's Hessian
        vx, vxx = self.terminal_expansion(states[-1])
        return Expansion(
            fx=jac[:, :, :d],
            fu=jac[:, :, d:],
            lx=-grad[:, :d],
            lu=-grad[:, d:],
            lxx=cost_h[:, :d, :d],
            luu=cost_h[:, d:, d:],
            lux=cost_h[:, d:, :d],
            vx=vx,
            vxx=vxx,
        )


class RGPMeanModel:
    """A D2E world model's recurrent-GP means (``gp_dynamics.rgp.RGPMean``) as an iLQR model
    (``planner.ilqr``) on its lag-stacked state s = (z_t .. z_t-L+1, a_t-1 .. a_t-L+1): the next
    state moves the newest latent by the transition GPs' mean step and shifts the history
    (``rgp.shift``); cost = -the reward GP's mean of (s, a).

    Each GP's mean is c + sum_i w_i exp(-|x / l - p_i|^2 / 2) (inducing inputs ``p`` in
    lengthscale units), so its gradient and Hessian are closed form: with d_i = x / l - p_i and
    k_i the bump, grad = -sum_i w_i k_i d_i / l and Hess = sum_i w_i k_i (d_i d_i' - I) / (l l').
    The cost Hessian is made positive definite by clipping its eigenvalues at ``min_curvature``
    (as ``MeanModel``). Any latent, action and lag size.

    ``value``: a terminal value of the final state (a policy's critic, ``PolicyRuntime``, on the
    same lag-stacked state), weighted by ``value_weight`` (gamma^H: the critic's H-step backup);
    terminal cost = -value_weight x V, its Hessian clipped positive definite as the steps'.
    Without it a plan sees only its H steps.
    """

    def __init__(
        self, mean, min_curvature: float = 1e-4, value=None, value_weight: float = 1.0
    ) -> None:
        self.min_curvature = min_curvature
        self.value, self.value_weight = value, float(value_weight)
        self.latent_dim, self.action_dim, self.lag = mean.latent_dim, mean.action_dim, mean.lag
        self.state_dim = mean.state_dim
        self._scaled = mean.scaled.double().numpy()  # G x M x Din
        self._scaled_sq = mean.scaled_sq.double().numpy()[:, 0]  # G x M
        self._scales = mean.scales.double().numpy()  # G x Din
        self._weights = mean.weights.double().numpy()  # G x M
        self._constants = mean.constants.double().numpy()  # G
        self.input_dim = self._scaled.shape[-1]
        if self.input_dim != self.state_dim + self.action_dim:
            raise ValueError(
                f"RGP inputs {self.input_dim} != state {self.state_dim} + actions "
                f"{self.action_dim}"
            )
        if value is not None and value.latent_dim != self.state_dim:
            raise ValueError(
                f"the terminal value takes states of size {value.latent_dim}, this model's "
                f"lag-stacked state has {self.state_dim}"
            )

    def terminal(self, x: np.ndarray) -> float:
        """The terminal cost of the final state ``S`` (0 without a value)."""
        return float(self.terminal_batch(np.asarray(x, dtype=np.float64)[None])[0])

    def terminal_batch(self, x: np.ndarray) -> np.ndarray:
        """``terminal`` of ``M`` final states ``M x S``: costs ``M``."""
        if self.value is None:
            return np.zeros(x.shape[0])
        return -self.value_weight * self.value.values(x)

    def _means(self, x: np.ndarray) -> np.ndarray:
        """``G x N`` means at GP inputs ``N x Din``."""
        u = x[None] / self._scales[:, None]  # G x N x Din
        sq = (
            (u * u).sum(-1)[..., None]
            + self._scaled_sq[:, None]
            - 2 * u @ self._scaled.transpose(0, 2, 1)
        )
        return (np.exp(-0.5 * np.maximum(sq, 0.0)) * self._weights[:, None]).sum(
            -1
        ) + self._constants[:, None]

    def _shift(self, state: np.ndarray, action: np.ndarray, z_step: np.ndarray) -> np.ndarray:
        d, k, lag = self.latent_dim, self.action_dim, self.lag
        history_a = np.concatenate([action, state[..., lag * d :]], axis=-1)[..., : (lag - 1) * k]
        return np.concatenate(
            [state[..., :d] + z_step, state[..., : (lag - 1) * d], history_a], axis=-1
        )

    def step(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, float]:
        nxt, cost = self.step_batch(np.asarray(x)[None], np.asarray(u)[None])
        return nxt[0], float(cost[0])

    def step_batch(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``M`` states ``M x S`` and actions ``M x K`` -> next states ``M x S``, costs ``M``."""
        out = self._means(np.concatenate([x, u], axis=1))
        d = self.latent_dim
        return self._shift(x, u, out[:d].T), -out[d]

    def derivatives(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """At GP inputs ``N x Din``: the means' gradients ``G x N x Din`` and the reward GP's
        Hessian ``N x Din x Din``."""
        diff = (
            x[None, :, None, :] / self._scales[:, None, None] - self._scaled[:, None]
        )  # GxNxMxDin
        wk = np.exp(-0.5 * (diff * diff).sum(-1)) * self._weights[:, None]  # G x N x M
        grads = -np.einsum("gnm,gnmi->gni", wk, diff) / self._scales[:, None]
        r = self.latent_dim  # the reward GP
        outer = np.einsum("nm,nmi,nmj->nij", wk[r], diff[r], diff[r])
        scale = self._scales[r]
        hessian = (outer - wk[r].sum(-1)[:, None, None] * np.eye(x.shape[1])) / np.outer(
            scale, scale
        )
        return grads, hessian

    def linearize(self, states: np.ndarray, actions: np.ndarray) -> Expansion:
        d, k, lag, s = self.latent_dim, self.action_dim, self.lag, self.state_dim
        x = np.concatenate([states[:-1], actions], axis=1)  # H x Din
        h = x.shape[0]
        grads, hessian = self.derivatives(x)
        jac = np.zeros((h, s, s + k))  # d next state / d (state, action)
        jac[:, :d, :d] = np.eye(d)
        jac[:, :d] += np.transpose(grads[:d], (1, 0, 2))  # the newest latent's mean step
        jac[:, d : lag * d, : (lag - 1) * d] = np.eye((lag - 1) * d)  # latents move back one
        if lag > 1:  # the action becomes the newest history action, the older ones move back
            rows = lag * d
            jac[:, rows : rows + k, s : s + k] = np.eye(k)
            older = (lag - 2) * k
            jac[:, rows + k : rows + k + older, lag * d : lag * d + older] = np.eye(older)
        cost_h = positive_definite(-hessian, self.min_curvature)
        vx = vxx = None
        if self.value is not None:
            _, grad, value_h = self.value.value_expansion(states[-1])
            vx = -self.value_weight * grad
            vxx = positive_definite(-self.value_weight * value_h, self.min_curvature)
        return Expansion(
            fx=jac[:, :, :s],
            fu=jac[:, :, s:],
            lx=-grads[d, :, :s],
            lu=-grads[d, :, s:],
            lxx=cost_h[:, :s, :s],
            luu=cost_h[:, s:, s:],
            lux=cost_h[:, s:, :s],
            vx=vx,
            vxx=vxx,
        )
