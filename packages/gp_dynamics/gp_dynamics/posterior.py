"""Exact GP posteriors as plain tensors, factorised once per evidence set.

gpytorch is used to learn the hyperparameters; in the control loop a cached Cholesky factor and
weight vector make each prediction two small matrix products (see gpytorch issues 1459, 1556 on
per-call overhead and stale caches).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

MEAN_IDENTITY = "identity"
MEAN_CONSTANT = "constant"


@dataclass(frozen=True)
class GPHyper:
    """Hyperparameters of G independent GPs sharing the input space.

    lengthscale ``G x Din``, outputscale ``G``, noise ``G``; mean "identity" (GP g has mean
    x[:, g]) or "constant" (``constant`` ``G``).
    """

    lengthscale: torch.Tensor
    outputscale: torch.Tensor
    noise: torch.Tensor
    mean: str
    constant: torch.Tensor | None = None


def _sqdist(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Squared distances ``G x M x N`` between ``G x M x Din`` and ``G x N x Din``."""
    d = (
        a.pow(2).sum(-1, keepdim=True)
        + b.pow(2).sum(-1).unsqueeze(-2)
        - 2.0 * a @ b.transpose(-1, -2)
    )
    return d.clamp_min_(0.0)


class GPPosterior:
    """p(f(x*) | X, Y) for G GPs.

    Args:
        hyper: hyperparameters.
        inputs: evidence inputs ``N x Din``.
        targets: evidence targets ``G x N``.
        dtype: dtype of predictions (the factorisation is always float64).
    """

    def __init__(
        self,
        hyper: GPHyper,
        inputs: torch.Tensor,
        targets: torch.Tensor,
        dtype: torch.dtype = torch.float64,
    ) -> None:
        if inputs.ndim != 2 or targets.ndim != 2 or targets.shape[1] != inputs.shape[0]:
            raise ValueError(
                f"expected inputs N x Din and targets G x N, got {tuple(inputs.shape)} and "
                f"{tuple(targets.shape)}"
            )
        if inputs.shape[0] == 0:
            raise ValueError("a GP posterior needs at least one evidence point")
        h = GPHyper(
            *(
                t.double() if isinstance(t, torch.Tensor) else t
                for t in (hyper.lengthscale, hyper.outputscale, hyper.noise)
            ),
            hyper.mean,
            None if hyper.constant is None else hyper.constant.double(),
        )
        self.hyper, self.dtype = h, dtype
        self.num_gps, self.num_points = targets.shape
        x = inputs.double()
        self._scaled = x.unsqueeze(0) / h.lengthscale.unsqueeze(1)  # G x N x Din
        k = h.outputscale.view(-1, 1, 1) * torch.exp(-0.5 * _sqdist(self._scaled, self._scaled))
        k = k + torch.diag_embed(h.noise.view(-1, 1).expand(-1, self.num_points))
        self._chol = torch.linalg.cholesky(k)  # G x N x N
        residual = targets.double() - self._prior_mean(x)
        self._alpha = torch.cholesky_solve(residual.unsqueeze(-1), self._chol).squeeze(-1)
        # query-time copies in the prediction dtype
        self._scaled_q = self._scaled.to(dtype)
        self._sq_q = self._scaled_q.pow(2).sum(-1).unsqueeze(1)  # G x 1 x N
        self._weights_q = (self._alpha * h.outputscale.view(-1, 1)).to(dtype).unsqueeze(-1)
        self._lengthscale_q = h.lengthscale.to(dtype)

    def _prior_mean(self, x: torch.Tensor) -> torch.Tensor:
        """``M x Din`` -> ``G x M``."""
        if self.hyper.mean == MEAN_IDENTITY:
            return x[:, : self.num_gps].transpose(0, 1)
        constant = self.hyper.constant.to(x.dtype)
        return constant.view(-1, 1).expand(self.num_gps, x.shape[0])

    def _cross64(self, x: torch.Tensor) -> torch.Tensor:
        """Prior cross-covariance ``G x M x N`` in float64 (variance and Jacobian paths)."""
        xq = x.unsqueeze(0) / self.hyper.lengthscale.unsqueeze(1)
        return self.hyper.outputscale.view(-1, 1, 1) * torch.exp(-0.5 * _sqdist(xq, self._scaled))

    def mean(self, x: torch.Tensor) -> torch.Tensor:
        """Posterior mean ``G x M`` at queries ``M x Din`` (the hot path of planning).

        exp(-d^2 / 2) is built in place from one batched matrix product, which is about twice
        as fast as a plain cdist + exp here.
        """
        x = x.to(self.dtype)
        xq = x.unsqueeze(0) / self._lengthscale_q.unsqueeze(1)  # G x M x Din
        k = torch.baddbmm(self._sq_q, xq, self._scaled_q.transpose(1, 2), alpha=-2.0)
        k.add_(xq.pow(2).sum(-1, keepdim=True)).clamp_(min=0.0).mul_(-0.5).exp_()
        return torch.bmm(k, self._weights_q).squeeze(-1) + self._prior_mean(x)

    def mean_and_variance(
        self, x: torch.Tensor, include_noise: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Posterior mean and variance ``G x M`` of f (or of y with ``include_noise``)."""
        xd = x.double()
        cross = self._cross64(xd)
        mean = (cross @ self._alpha.unsqueeze(-1)).squeeze(-1) + self._prior_mean(xd)
        v = torch.linalg.solve_triangular(self._chol, cross.transpose(-1, -2), upper=False)
        var = self.hyper.outputscale.view(-1, 1) - v.pow(2).sum(-2)
        if include_noise:
            var = var + self.hyper.noise.view(-1, 1)
        return mean.to(self.dtype), var.clamp_min(0.0).to(self.dtype)

    def jacobian_mean(self, x: torch.Tensor) -> torch.Tensor:
        """d mean / d x ``G x M x Din`` in closed form for the RBF kernel (for iLQR)."""
        xd = x.double()
        xq = xd.unsqueeze(0) / self.hyper.lengthscale.unsqueeze(1)
        weighted = self._cross64(xd) * self._alpha.unsqueeze(1)  # G x M x N
        diff = self._scaled.unsqueeze(1) - xq.unsqueeze(2)  # G x M x N x Din (scaled units)
        grad = (weighted.unsqueeze(-1) * diff).sum(2) / self.hyper.lengthscale.unsqueeze(1)
        if self.hyper.mean == MEAN_IDENTITY:
            eye = torch.zeros_like(grad)
            for g in range(self.num_gps):
                eye[g, :, g] = 1.0
            grad = grad + eye
        return grad.to(self.dtype)


@dataclass(frozen=True)
class MeanSnapshot:
    """Everything needed to evaluate posterior means, as plain float64 tensors (no Cholesky).

    ``mean_g(x) = prior_g(x) + sum_n weights[g, n] * exp(-|x / l_g - points[g, n]|^2 / 2)`` with
    ``points`` the evidence inputs already divided by the lengthscales (``G x N x Din``) and
    ``weights = outputscale * alpha`` (``G x N``). Small enough to send over a topic (50 rollouts:
    ~28k numbers per GP group) and immutable, so one snapshot is one evidence version.
    """

    lengthscale: torch.Tensor  # G x Din
    points: torch.Tensor  # G x N x Din
    weights: torch.Tensor  # G x N
    mean: str
    constant: torch.Tensor | None = None  # G, for mean "constant"

    @property
    def num_gps(self) -> int:
        return int(self.weights.shape[0])


def zero_reward_snapshot(input_dim: int) -> MeanSnapshot:
    """A reward "GP" that is 0 everywhere and holds no evidence (one zero-weight point): what
    gp_dynamics publishes under ``reward: labels``, where no dense reward may reach a planner."""
    return MeanSnapshot(
        lengthscale=torch.ones(1, input_dim, dtype=torch.float64),
        points=torch.zeros(1, 1, input_dim, dtype=torch.float64),
        weights=torch.zeros(1, 1, dtype=torch.float64),
        mean=MEAN_CONSTANT,
        constant=torch.zeros(1, dtype=torch.float64),
    )


def snapshot(posterior: GPPosterior) -> MeanSnapshot:
    h = posterior.hyper
    return MeanSnapshot(
        lengthscale=h.lengthscale.clone(),
        points=posterior._scaled.clone(),
        weights=(posterior._alpha * h.outputscale.view(-1, 1)).clone(),
        mean=h.mean,
        constant=None if h.constant is None else h.constant.clone(),
    )


class FusedMean:
    """Transition and reward posterior means from one matrix product per query batch.

    Both groups take the same query x = (s, a). With x_aug = [x, x*x, 1], ``proj @ x_aug`` gives
    every GP's exponent -|x / l_g - v_gn|^2 / 2 exactly (one row per evidence or inducing point
    of every GP), and the block-diagonal ``weights @ exp(...)`` gives the G = D + 1 means. Zero-
    weight (padding) points of a snapshot are left out, so GPs with fewer points cost less.
    Results agree with `GPPosterior.mean` to float32 rounding.
    """

    def __init__(
        self, transition: MeanSnapshot, reward: MeanSnapshot, dtype: torch.dtype = torch.float32
    ) -> None:
        if transition.mean != MEAN_IDENTITY or reward.mean != MEAN_CONSTANT:
            raise ValueError("expected identity-mean transition GPs and a constant-mean reward GP")
        if reward.num_gps != 1:
            raise ValueError(f"expected one reward GP, got {reward.num_gps}")
        din = transition.lengthscale.shape[1]
        if reward.lengthscale.shape[1] != din:
            raise ValueError("transition and reward GPs must share the input dimension")
        self.latent_dim = transition.num_gps
        self.input_dim = din
        self.dtype = dtype
        self._reward_constant = float(reward.constant.reshape(-1)[0])
        rows, blocks = [], []
        for snap in (transition, reward):
            inv = 1.0 / snap.lengthscale.double()  # G' x Din
            for i in range(snap.num_gps):
                keep = snap.weights[i] != 0
                v = snap.points[i][keep].double()  # N_i x Din (scaled inputs)
                rows.append(
                    torch.cat(
                        [
                            v * inv[i],  # x . v / l
                            (-0.5 * inv[i].pow(2)).expand(v.shape[0], din),  # x * x
                            -0.5 * v.pow(2).sum(-1, keepdim=True),  # 1
                        ],
                        dim=1,
                    )
                )
                blocks.append(snap.weights[i][keep].double())
        self._proj_t = torch.cat(rows).to(dtype).contiguous()  # sum N_i x (2 Din + 1)
        weights_t = torch.zeros(len(blocks), self._proj_t.shape[0], dtype=torch.float64)
        offset = 0
        for i, w in enumerate(blocks):
            weights_t[i, offset : offset + w.shape[0]] = w
            offset += w.shape[0]
        self._weights_t = weights_t.to(dtype)  # G x sum N_i, block-diagonal
        self.points_per_gp = [int(w.shape[0]) for w in blocks]
        # terminal value of the final state (gp_dynamics.value.ValueFunction), set by whoever
        # fitted one for this snapshot; None: plans see only their horizon's rewards
        self.value = None

    def rollout_returns(
        self,
        start: torch.Tensor,
        actions: torch.Tensor,
        terminal_weight: float = 0.0,
        coast_steps: int = 0,
        value_along: float = 0.0,
    ) -> torch.Tensor:
        """Sum of mean rewards along mean trajectories: ``start`` ``D``, actions ``M x H x K``;
        then a terminal value: ``coast_steps`` more steps at zero action (their rewards added:
        a look-ahead that knows the final velocity, at no extra planning dimensions),
        ``terminal_weight`` x the mean reward of the state after them, at zero action, and the
        snapshot's terminal value ``self.value`` of that state when one is set. With a value,
        ``value_along`` w > 0 adds w / H x V of each of the H - 1 intermediate plan states, so
        a plan that reaches better states sooner scores higher (a tie-breaker against
        postponing the effort to the horizon's end; README, "The value along the plan").

        The planning hot path: preallocated buffers in a points-major layout (the kernel is
        ``sum N_i x M``, so the weighted sum is a short-and-wide matrix product) and five tensor
        operations per step, because at planning sizes per-operation overhead and memory passes
        cost more than the arithmetic.
        """
        m, horizon, k = actions.shape
        d, din = self.latent_dim, self.input_dim
        actions_t = actions.to(self.dtype).permute(1, 2, 0)  # H x K x M
        buf = torch.empty(2 * din + 1, m, dtype=self.dtype)  # rows: x, x*x, 1
        buf[:d] = start.to(self.dtype).reshape(d, 1)
        buf[2 * din] = 1.0
        kernel = torch.empty(self._proj_t.shape[0], m, dtype=self.dtype)
        out = torch.empty(d + 1, m, dtype=self.dtype)
        total = torch.zeros(m, dtype=self.dtype)
        for t in range(horizon):
            buf[d:din] = actions_t[t]
            torch.mul(buf[:din], buf[:din], out=buf[din : 2 * din])
            torch.mm(self._proj_t, buf, out=kernel)
            torch.mm(self._weights_t, kernel.exp_(), out=out)  # G x M
            total += self._step_reward(buf[:din], out)
            buf[:d] += out[:d]
            if value_along and self.value is not None and t < horizon - 1:
                total += (value_along / horizon) * self.value(buf[:d].T).to(self.dtype)
        buf[d:din] = 0.0
        for _ in range(coast_steps):
            torch.mul(buf[:din], buf[:din], out=buf[din : 2 * din])
            torch.mm(self._proj_t, buf, out=kernel)
            torch.mm(self._weights_t, kernel.exp_(), out=out)
            total += self._step_reward(buf[:din], out) + self.reward_constant
            buf[:d] += out[:d]
        if terminal_weight:
            torch.mul(buf[:din], buf[:din], out=buf[din : 2 * din])
            torch.mm(self._proj_t, buf, out=kernel)
            torch.mm(self._weights_t, kernel.exp_(), out=out)
            total += terminal_weight * (self._step_reward(buf[:din], out) + self.reward_constant)
        if self.value is not None:
            total += self.value(buf[:d].T).to(self.dtype)
        return total + horizon * self.reward_constant

    def _step_reward(self, query: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
        """The reward row of one rollout step: ``query`` Din x M (state, action) and the fused
        means ``out`` G x M at it (the reward GP's, without its constant)."""
        return out[self.latent_dim]

    @property
    def reward_constant(self) -> float:
        return self._reward_constant

    def projection(self) -> tuple:
        """The projection ``N x (2 Din + 1)`` and block weights ``G x N`` as float64 numpy
        arrays: mean(x) = weights @ exp(projection @ [x, x * x, 1]) (+ prior)."""
        return self._proj_t.double().numpy().copy(), self._weights_t.double().numpy().copy()

    def expansion(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Closed-form derivatives of the means at queries ``M x Din`` (state then action), in
        float64: next states ``M x D``, rewards ``M``, transition Jacobians ``M x D x Din``
        (identity prior included), reward gradients ``M x Din`` and Hessians ``M x Din x Din``.

        Each exponent is e_n(x) = a_n . x + b_n . (x * x) + c_n (the rows of the projection), so
        d exp(e_n) / dx = exp(e_n) (a_n + 2 b_n * x) and the second derivative adds
        exp(e_n) 2 diag(b_n). Computed in numpy, each GP on its own block of points (the
        weights are block-diagonal): iLQR calls this once per iteration, where torch's
        per-operation cost and the zero blocks were most of the time.
        """
        if not hasattr(self, "_blocks"):
            self._prepare_expansion()
        xn = x.detach().double().numpy()
        m, din, d = xn.shape[0], self.input_dim, self.latent_dim
        aug = np.empty((2 * din + 1, m))
        aug[:din], aug[2 * din] = xn.T, 1.0
        np.multiply(aug[:din], aug[:din], out=aug[din : 2 * din])
        kernel = np.exp(self._proj_np @ aug)  # N x M
        out = np.empty((len(self._blocks), m))
        jac = np.empty((m, len(self._blocks), din))
        weighted = None
        for g, (lo, hi, w) in enumerate(self._blocks):
            weighted = w[:, None] * kernel[lo:hi]  # N_g x M
            out[g] = weighted.sum(0)
            # sum_n w_n k_n (a_n + 2 b_n * x) with a, b the linear and quadratic rows
            jac[:, g] = weighted.T @ self._lin[lo:hi] + 2.0 * (weighted.T @ self._quad[lo:hi]) * xn
        transition = jac[:, :d].copy()
        transition[:, :, :d] += np.eye(d)
        r = weighted.T  # M x N_r: the reward GP's block, the last one
        lo, hi = self._blocks[-1][:2]
        # sum_n r_n (a + 2 b x)(a + 2 b x)^T + 2 diag(sum_n r_n b_n), expanded in products
        aa, ab, bb = ((r @ t).reshape(m, din, din) for t in self._pairs)
        xi, xj = xn[:, :, None], xn[:, None, :]
        hessian = aa + 2.0 * ab * xj + 2.0 * np.swapaxes(ab, 1, 2) * xi + 4.0 * bb * xi * xj
        diag = 2.0 * (r @ self._quad[lo:hi])  # M x Din
        hessian[:, np.arange(din), np.arange(din)] += diag
        nxt, reward = out[:d].T + xn[:, :d], out[d] + self._reward_constant
        return tuple(torch.from_numpy(t) for t in (nxt, reward, transition, jac[:, d], hessian))

    def _prepare_expansion(self) -> None:
        din = self.input_dim
        self._proj_np, weights = self.projection()
        self._blocks, lo = [], 0
        for g, n in enumerate(self.points_per_gp):  # each GP's points: one contiguous block
            self._blocks.append((lo, lo + n, weights[g, lo : lo + n].copy()))
            lo += n
        self._lin = self._proj_np[:, :din].copy()  # N x Din
        self._quad = self._proj_np[:, din : 2 * din].copy()
        reward = slice(self._blocks[-1][0], self._blocks[-1][1])
        a, b = self._lin[reward], self._quad[reward]
        self._pairs = tuple(
            (u[:, :, None] * v[:, None, :]).reshape(-1, din * din)
            for u, v in ((a, a), (a, b), (b, b))
        )

    def __call__(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Queries ``M x Din`` (state then action) -> next states ``M x D``, rewards ``M``."""
        x = x.to(self.dtype)
        x_aug = torch.cat([x, x * x, torch.ones_like(x[:, :1])], dim=1).T  # (2 Din + 1) x M
        out = self._weights_t @ (self._proj_t @ x_aug).exp_()  # G x M
        d = self.latent_dim
        return out[:d].T + x[:, :d], out[d] + self._reward_constant


def _pivoted_cholesky(scaled: torch.Tensor, outputscale: float, max_points: int, tol: float):
    """Greedy pivoted Cholesky of the RBF kernel matrix of ``scaled`` points ``N x Din``.

    Picks the point of largest residual prior variance until ``max_points`` are chosen or every
    residual is below ``tol * outputscale``. Returns the chosen indices.
    """
    n = scaled.shape[0]
    diag = torch.full((n,), float(outputscale), dtype=torch.float64)
    rows = torch.zeros(min(max_points, n), n, dtype=torch.float64)
    chosen: list[int] = []
    for j in range(rows.shape[0]):
        i = int(torch.argmax(diag))
        if float(diag[i]) <= tol * outputscale:
            break
        chosen.append(i)
        row = outputscale * torch.exp(-0.5 * (scaled - scaled[i]).pow(2).sum(-1))
        row = row - rows[:j, i] @ rows[:j]
        rows[j] = row / diag[i].sqrt()
        diag = (diag - rows[j].pow(2)).clamp_min_(0.0)
    return chosen


def sparse_snapshot(
    hyper: GPHyper,
    inputs: torch.Tensor,
    targets: torch.Tensor,
    max_points: int = 256,
    tolerance: float = 1e-6,
) -> MeanSnapshot:
    """Projected-process (DTC) posterior mean on at most ``max_points`` inducing points per GP.

    The inducing points are evidence inputs picked by a pivoted Cholesky of each GP's kernel
    matrix; the weights are ``(noise K_ZZ + K_ZX K_XZ)^-1 K_ZX (y - prior)``, solved stably as
    ``L^-T (noise I + V V^T)^-1 V y`` with ``V = L^-1 K_ZX``. Prediction costs O(max_points) per
    query whatever the evidence size. With the shipped pendulum model, 128 points already track
    the exact mean to ~1/15 of the observation noise (see the gp_dynamics tests and the README).
    """
    x = inputs.double()
    y = targets.double()
    lengthscale = hyper.lengthscale.double()
    outputscale, noise = hyper.outputscale.double(), hyper.noise.double()
    g_count = y.shape[0]
    if hyper.mean == MEAN_IDENTITY:
        residual = y - x[:, :g_count].T
    else:
        residual = y - hyper.constant.double().view(-1, 1)
    all_points, all_weights = [], []
    for g in range(g_count):
        scaled = x / lengthscale[g]
        os = float(outputscale[g])
        chosen = _pivoted_cholesky(scaled, os, max_points, tolerance)
        z = scaled[chosen]
        kzz = os * torch.exp(-0.5 * _sqdist(z[None], z[None])[0])
        kzz = kzz + 1e-9 * os * torch.eye(len(chosen), dtype=torch.float64)
        kzx = os * torch.exp(-0.5 * _sqdist(z[None], scaled[None])[0])
        chol = torch.linalg.cholesky(kzz)
        v = torch.linalg.solve_triangular(chol, kzx, upper=False)  # M x N
        b = float(noise[g]) * torch.eye(len(chosen), dtype=torch.float64) + v @ v.T
        inner = torch.linalg.solve(b, v @ residual[g].unsqueeze(-1))
        weights = torch.linalg.solve_triangular(chol.T, inner, upper=True).squeeze(-1) * os
        all_points.append(z)
        all_weights.append(weights)
    m = max(p.shape[0] for p in all_points)
    points = torch.stack(
        [torch.nn.functional.pad(p, (0, 0, 0, m - p.shape[0])) for p in all_points]
    )
    weights = torch.stack([torch.nn.functional.pad(w, (0, m - w.shape[0])) for w in all_weights])
    return MeanSnapshot(
        lengthscale=lengthscale.clone(),
        points=points,
        weights=weights,
        mean=hyper.mean,
        constant=None if hyper.constant is None else hyper.constant.double().clone(),
    )
