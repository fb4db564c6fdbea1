"""Control on a D2E world model, ROS-free: the lag-stacked state of a live stream, the start
states the actor imagines from, and the CEM objective on the recurrent GP's means.

The RGP's state is s_t = (z_t, .., z_{t-L+1}, a_{t-1}, .., a_{t-L+1}) (``rgp.state_dim``): a
controller that sees one latent per frame keeps the last L - 1 latents and actions itself
(``LaggedState``); at an episode's start the history is the first latent repeated and zero
actions, as the model was trained (``rgp.pad_history``).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from gp_dynamics.data import Rollouts
from gp_dynamics.rgp import RGPMean, lagged_inputs, pad_history, state_dim


class LaggedState:
    """The lag-stacked RGP state of a stream: ``observe(z_t)`` after each frame returns s_t,
    ``acted(a_t)`` records the action applied after it; ``reset`` at an episode's start."""

    def __init__(self, latent_dim: int, action_dim: int, lag: int) -> None:
        if lag < 1:
            raise ValueError(f"lag must be >= 1, got {lag}")
        self.latent_dim, self.action_dim, self.lag = latent_dim, action_dim, lag
        self.reset()

    @property
    def state_dim(self) -> int:
        return state_dim(self.latent_dim, self.action_dim, self.lag)

    def reset(self) -> None:
        self._latents: list[np.ndarray] = []  # newest first
        self._actions: list[np.ndarray] = [np.zeros(self.action_dim)] * (self.lag - 1)
        self._waiting = False  # an observed latent whose action is not yet recorded

    def observe(self, latent) -> np.ndarray:
        z = np.asarray(latent, dtype=np.float64).reshape(-1)
        if z.shape != (self.latent_dim,) or not np.isfinite(z).all():
            raise ValueError(f"a latent must be {self.latent_dim} finite values, got {z}")
        if self._waiting:
            raise RuntimeError("observe() twice without acted(): the history would skip a step")
        if not self._latents:
            self._latents = [z] * self.lag
        else:
            self._latents = [z, *self._latents[: self.lag - 1]]
        self._waiting = True
        return np.concatenate([*self._latents, *self._actions])

    def acted(self, action) -> None:
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (self.action_dim,):
            raise ValueError(f"an action must be {self.action_dim} values, got {a}")
        if not self._waiting:
            raise RuntimeError("acted() before observe()")
        if self.lag > 1:
            self._actions = [a, *self._actions[: self.lag - 2]]
        self._waiting = False


@torch.no_grad()
def encoded_states(model, rollouts: Rollouts) -> torch.Tensor:
    """The lag-stacked states of every transition of ``rollouts`` (encoder means, history padded
    at each window's first step as in training): ``(E T) x state_dim``."""
    obs = rollouts.observations(slice(None))
    e, t1 = obs.shape[:2]
    mean, _ = model.encoder(obs.reshape(e * t1, *obs.shape[2:]))
    z = mean.reshape(e, t1, -1)
    lag = model.config.rgp.lag
    rows = lagged_inputs(*pad_history(z, rollouts.actions.float(), lag), lag)
    s = state_dim(model.latent_dim, model.action_dim, lag)
    return rows[..., :s].reshape(-1, s)


def rollout_objective(
    mean: RGPMean,
    state: np.ndarray | torch.Tensor,
    terminal: Callable[[torch.Tensor], torch.Tensor] | None = None,
) -> Callable[[torch.Tensor], torch.Tensor]:
    """CEM's objective from the lag-stacked ``state``: action sequences ``N x H x K`` -> the sum
    of the reward GP's means along the RGP's mean rollout (reward of each (s_t, a_t)), plus
    ``terminal(final states N x S)`` (values ``N``) when given."""
    start = torch.as_tensor(np.asarray(state), dtype=mean.points.dtype).reshape(1, -1)

    def objective(actions: torch.Tensor) -> torch.Tensor:
        n, horizon, _ = actions.shape
        s = start.expand(n, -1)
        total = torch.zeros(n, dtype=start.dtype)
        with torch.no_grad():
            for t in range(horizon):
                s, r = mean.step(s, actions[:, t].to(start.dtype))
                total = total + r
            if terminal is not None:
                total = total + terminal(s).to(start.dtype)
        return total

    return objective
