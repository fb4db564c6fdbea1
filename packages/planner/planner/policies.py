"""Open-loop policies without a model: uniform random exploration and zero effort."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

POLICIES = ("random", "zero")


@dataclass(frozen=True)
class PlannerConfig:
    """planner node parameters; offline tools read the same YAML into this dataclass."""

    policy: str = "random"
    seed: int = 0
    action_dim: int = 1
    action_low: float = -2.0
    action_high: float = 2.0

    def __post_init__(self) -> None:
        if self.policy not in POLICIES:
            raise ValueError(f"policy must be one of {POLICIES}, got {self.policy!r}")
        if self.action_dim < 1:
            raise ValueError(f"action_dim must be >= 1, got {self.action_dim}")
        if not self.action_low < self.action_high:
            raise ValueError(
                f"action_low must be < action_high, got {self.action_low} >= {self.action_high}"
            )


DESCRIPTIONS = {
    "policy": f"one of {POLICIES}",
    "seed": "seed of the random policy (same seed, same action sequence)",
    "action_dim": "number of actuated joints",
    "action_low": "lower torque limit (N m)",
    "action_high": "upper torque limit (N m)",
}


class RandomPolicy:
    """Actions ~ U(low, high), i.i.d. per step, from a seeded generator."""

    name = "random"

    def __init__(self, config: PlannerConfig) -> None:
        self._config = config
        self._rng = np.random.default_rng(config.seed)

    def act(self) -> np.ndarray:
        c = self._config
        return self._rng.uniform(c.action_low, c.action_high, size=c.action_dim)


class ZeroPolicy:
    """Always zero effort."""

    name = "zero"

    def __init__(self, config: PlannerConfig) -> None:
        self._dim = config.action_dim

    def act(self) -> np.ndarray:
        return np.zeros(self._dim)


def make_policy(config: PlannerConfig) -> RandomPolicy | ZeroPolicy:
    return RandomPolicy(config) if config.policy == "random" else ZeroPolicy(config)
