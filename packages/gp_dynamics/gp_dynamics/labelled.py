"""Planning on learned success instead of a dense reward: the GP transition means of a snapshot
with SOLAR's success model as the reward (``reward: labels`` of the planner), ROS-free.

``LabelledMean`` is a ``FusedMean`` whose reward is r(s, a) = log p(solved | s, a) =
-softplus(-g(z)) with the success model's quadratic logit g(z) = z^T Q z + q . z + c, z = (s, a)
(gp_dynamics.success). The transition part, and so the predicted trajectories, are the
snapshot's; the snapshot's reward GP is never evaluated. Its derivatives are closed-form, for
iLQR: grad r = sigmoid(-g) grad g, Hess r = sigmoid(-g) Hess g - sigmoid(g) sigmoid(-g)
grad g grad g^T.
"""

from __future__ import annotations

import numpy as np
import torch

from gp_dynamics.posterior import FusedMean, MeanSnapshot
from gp_dynamics.success import SuccessModel, quadratic_form


class LabelledMean(FusedMean):
    def __init__(
        self,
        transition: MeanSnapshot,
        reward: MeanSnapshot,
        success: SuccessModel,
        dtype: torch.dtype = torch.float32,
    ) -> None:
        super().__init__(transition, reward, dtype)
        if success.latent_dim != self.latent_dim or (
            success.latent_dim + success.action_dim != self.input_dim
        ):
            raise ValueError(
                f"the success model takes latent {success.latent_dim} + action "
                f"{success.action_dim}, the dynamics {self.latent_dim} + "
                f"{self.input_dim - self.latent_dim}"
            )
        Q, q, c = quadratic_form(success)
        self._Q64, self._q64, self._c = (
            torch.from_numpy(Q),
            torch.from_numpy(q),
            float(c),
        )
        self._Q, self._q = self._Q64.to(dtype), self._q64.to(dtype)
        self.success_np = (Q, q, float(c))

    @property
    def reward_constant(self) -> float:
        return 0.0

    def _logit(self, z: torch.Tensor) -> torch.Tensor:
        """``z`` Din x M (points as columns) -> logits M, in ``z``'s dtype."""
        Q, q = (self._Q64, self._q64) if z.dtype == torch.float64 else (self._Q, self._q)
        return (z * (Q @ z)).sum(0) + q @ z + self._c

    def _step_reward(self, query: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
        """log p(solved) at the step's (state, action): the reward GP's row is not used."""
        return -torch.nn.functional.softplus(-self._logit(query))

    def success_reward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Reward, gradient ``M x Din`` and Hessian ``M x Din x Din`` at queries ``M x Din``."""
        x = x.double()
        g = self._logit(x.T)
        grad_g = x @ (2.0 * self._Q64) + self._q64  # M x Din (Q symmetric)
        s_neg, s_pos = torch.sigmoid(-g), torch.sigmoid(g)
        reward = -torch.nn.functional.softplus(-g)
        grad = s_neg[:, None] * grad_g
        hessian = s_neg[:, None, None] * (2.0 * self._Q64) - (s_neg * s_pos)[:, None, None] * (
            grad_g[:, :, None] * grad_g[:, None, :]
        )
        return reward, grad, hessian

    def expansion(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        nxt, _, transition, _, _ = super().expansion(x)
        reward, grad, hessian = self.success_reward(x)
        return nxt, reward, transition, grad, hessian

    def __call__(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        nxt, _ = super().__call__(x)
        reward, _, _ = self.success_reward(x)
        return nxt, reward.to(self.dtype)


def success_reward_np(success_np, z: np.ndarray):
    """log p(solved) at one query ``z`` ``Din`` (a float) or at ``M x Din`` queries (``M``
    values), in numpy (the iLQR forward pass)."""
    Q, q, c = success_np
    if z.ndim == 1:
        return -float(np.logaddexp(0.0, -float(z @ Q @ z + q @ z + c)))
    g = np.einsum("md,de,me->m", z, Q, z) + z @ q + c
    return -np.logaddexp(0.0, -g)
