"""Exact GP posteriors as plain tensors, factorised once per evidence set.

gpytorch is used to learn the hyperparameters; in the control loop a cached Cholesky factor and
weight vector make each prediction two small matrix products (see gpytorch issues 1459, 1556 on
per-call overhead and stale caches).
"""

from __future__ import annotations

from dataclasses import dataclass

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
