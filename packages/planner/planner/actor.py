"""A latent policy learned in imagination on a GP snapshot (Dream to Explore, paper 001,
section 4), ROS-free: ``method: policy`` of the planner runs it in microseconds per step.

Actor: a tanh-Gaussian MLP from the latent ``D`` to ``K`` actions in the action box. Critic: an
MLP from the latent to its value. Both learn on imagined rollouts of ``horizon`` steps from
start latents (the encoded states of the GP evidence), stepped by the snapshot's mean
(``FusedMean.__call__``, or a ``LabelledMean`` for learned success): each step's soft reward is
r(z, a) - temperature * log pi(a | z) (D2E's entropy term), returns are lambda-returns
bootstrapped by a slow target critic, the critic regresses them (D2E's soft value loss) and the
actor maximises them. Where D2E updates the actor against a learned Q (SAC), this actor's
gradient runs through the GP means themselves: they are closed-form and smooth, so the
reparameterised pathwise gradient is exact for the model and needs no Q network.

Everything here is dimension-generic: ``D`` and ``K`` come from the start latents and the action
box. Saved as ``NAME.safetensors`` (weights, no pickle) + ``NAME.json`` (settings, provenance,
learning curve); ``PolicyRuntime`` evaluates a saved policy in numpy.
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from latent_encoder.checkpoint import read_hashed
from safetensors.torch import save_file
from torch import nn

FORMAT = "dlgpd-policy/1"
Step = Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]]  # B x (D+K) -> (B x D, B)


class PolicyError(RuntimeError):
    """A policy file that is missing, corrupted or does not fit the model it is used with."""


@dataclass(frozen=True)
class ActorConfig:
    hidden: int = 64  # units of each of the two hidden layers (actor and critic)
    horizon: int = 15  # imagined steps per rollout
    gamma: float = 0.99  # discount (D2E: 0.999 over its long episodes; see README)
    lam: float = 0.95  # lambda of the lambda-returns
    temperature: float = 0.01  # entropy weight, in reward units (D2E: 1)
    batch: int = 256  # imagined rollouts per update
    updates: int = 3000
    actor_lr: float = 3e-4
    critic_lr: float = 1e-3
    target_every: int = 50  # updates between copies of the critic into the target critic
    grad_clip: float = 100.0
    init_std: float = 0.5  # the actor's initial std in tanh space
    eval_every: int = 100  # updates between learning-curve points
    eval_steps: int = 100  # model steps of the learning curve's deterministic rollouts
    seed: int = 0

    def __post_init__(self) -> None:
        for name in (
            "hidden",
            "horizon",
            "batch",
            "updates",
            "target_every",
            "eval_every",
            "eval_steps",
        ):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not 0 < self.gamma < 1 or not 0 <= self.lam <= 1:
            raise ValueError(f"need 0 < gamma < 1 and 0 <= lam <= 1, got {self.gamma}, {self.lam}")
        if self.temperature < 0 or self.init_std <= 0:
            raise ValueError("temperature must be >= 0 and init_std > 0")


def _mlp(inputs: int, hidden: int, outputs: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(inputs, hidden),
        nn.ELU(),
        nn.Linear(hidden, hidden),
        nn.ELU(),
        nn.Linear(hidden, outputs),
    )


class Actor(nn.Module):
    """z ``B x D`` -> actions ``B x K`` in [low, high]: a = mid + radius * tanh(u), u ~ N(m, s)."""

    def __init__(self, latent_dim: int, low: np.ndarray, high: np.ndarray, config: ActorConfig):
        super().__init__()
        self.action_dim = len(low)
        self.net = _mlp(latent_dim, config.hidden, 2 * self.action_dim)
        with torch.no_grad():  # start near zero effort with a wide, even spread
            self.net[-1].weight.mul_(0.01)
            self.net[-1].bias.zero_()
            self.net[-1].bias[self.action_dim :] = math.log(config.init_std)
        mid, radius = (high + low) / 2, (high - low) / 2
        self.register_buffer("mid", torch.as_tensor(mid, dtype=torch.float32))
        self.register_buffer("radius", torch.as_tensor(radius, dtype=torch.float32))

    def forward(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = self.net(z).split(self.action_dim, dim=-1)
        return mean, log_std.clamp(-5.0, 1.0)

    def sample(
        self, z: torch.Tensor, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Reparameterised action ``B x K`` and its log-density ``B`` (tanh and scale included)."""
        mean, log_std = self(z)
        noise = torch.randn(mean.shape, generator=generator, dtype=mean.dtype)
        u = mean + log_std.exp() * noise
        squashed = torch.tanh(u)
        log_prob = (
            -0.5 * noise.pow(2)
            - log_std
            - 0.5 * math.log(2 * math.pi)
            - torch.log(self.radius * (1 - squashed.pow(2)) + 1e-6)
        ).sum(-1)
        return self.mid + self.radius * squashed, log_prob

    def act(self, z: torch.Tensor) -> torch.Tensor:
        """The deterministic action: the squashed mean."""
        return self.mid + self.radius * torch.tanh(self(z)[0])


class Critic(nn.Module):
    """z ``B x D`` -> value ``B``, in units of ``scale`` (a reward scale / (1 - gamma))."""

    def __init__(self, latent_dim: int, config: ActorConfig, scale: float) -> None:
        super().__init__()
        self.net = _mlp(latent_dim, config.hidden, 1)
        self.register_buffer("scale", torch.tensor(float(scale)))

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return self.net(z).squeeze(-1) * self.scale


def lambda_returns(
    rewards: torch.Tensor, values: torch.Tensor, gamma: float, lam: float
) -> torch.Tensor:
    """lambda-returns ``B x H`` of rewards ``B x H`` with bootstrap values ``B x (H + 1)``
    (``values[:, t]`` of the state before step t; the last one's after the horizon)."""
    horizon = rewards.shape[1]
    out = torch.empty_like(rewards)
    following = values[:, -1]
    for t in range(horizon - 1, -1, -1):
        following = rewards[:, t] + gamma * ((1 - lam) * values[:, t + 1] + lam * following)
        out[:, t] = following
    return out


@dataclass
class TrainedPolicy:
    actor: Actor
    critic: Critic
    history: list[dict] = field(default_factory=list)
    seconds: float = 0.0


def imagine(
    actor: Actor, step: Step, starts: torch.Tensor, horizon: int, generator=None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """States ``B x (H + 1) x D``, rewards ``B x H`` and log-densities ``B x H`` of ``horizon``
    actor steps from ``starts`` ``B x D`` through ``step`` (differentiable)."""
    states, rewards, log_probs = [starts], [], []
    z = starts
    for _ in range(horizon):
        a, log_prob = actor.sample(z, generator)
        nxt, r = step(torch.cat([z, a.to(z.dtype)], dim=1))
        states.append(nxt.to(starts.dtype))
        rewards.append(r.to(starts.dtype))
        log_probs.append(log_prob)
        z = states[-1]
    return torch.stack(states, 1), torch.stack(rewards, 1), torch.stack(log_probs, 1)


def greedy_return(actor: Actor, step: Step, starts: torch.Tensor, steps: int) -> float:
    """Mean return (undiscounted) of the deterministic actor over ``steps`` model steps."""
    with torch.no_grad():
        z, total = starts, torch.zeros(starts.shape[0], dtype=starts.dtype)
        for _ in range(steps):
            z, r = step(torch.cat([z, actor.act(z).to(z.dtype)], dim=1))
            z = z.to(starts.dtype)
            total += r.to(starts.dtype)
    return float(total.mean())


def train_policy(
    step: Step,
    starts: torch.Tensor,
    action_low: np.ndarray,
    action_high: np.ndarray,
    config: ActorConfig = ActorConfig(),
    reward_scale: float | None = None,
    progress: Callable[[int, dict], None] | None = None,
    init: TrainedPolicy | None = None,
) -> TrainedPolicy:
    """Actor-critic in imagination on ``step`` from start latents ``starts`` ``N x D``, actions
    in the box ``action_low``..``action_high`` (``K`` each). ``reward_scale`` (default: the mean
    |reward| of one zero-action step from the starts) sets the critic's output unit. ``init``:
    continue from this policy's actor and critic (the D2E loop's later iterations; its critic's
    unit is kept), with fresh optimisers; its history is continued."""
    started = time.perf_counter()
    torch.manual_seed(config.seed)
    generator = torch.Generator().manual_seed(config.seed)
    starts = starts.float()
    if starts.ndim != 2 or starts.shape[0] < 1 or not torch.isfinite(starts).all():
        raise ValueError(f"starts must be a finite N x D tensor, got {tuple(starts.shape)}")
    low = np.asarray(action_low, dtype=np.float64).reshape(-1)
    high = np.asarray(action_high, dtype=np.float64).reshape(-1)
    if low.shape != high.shape or not (low < high).all():
        raise ValueError(f"need action_low < action_high elementwise, got {low}, {high}")
    d = starts.shape[1]
    if reward_scale is None and init is None:  # a continued critic keeps its unit
        with torch.no_grad():
            zero = torch.zeros(starts.shape[0], len(low))
            _, r = step(torch.cat([starts, zero], dim=1))
        reward_scale = float(r.abs().mean().clamp_min(1e-3))
    if init is not None:
        if init.actor.net[0].in_features != d or init.actor.action_dim != len(low):
            raise ValueError("init's actor does not fit these starts and actions")
        actor, critic = init.actor, init.critic
    else:
        actor = Actor(d, low, high, config)
        critic = Critic(d, config, reward_scale / (1 - config.gamma))
    target = Critic(d, config, float(critic.scale))
    target.load_state_dict(critic.state_dict())
    target.requires_grad_(False)  # bootstraps only; its copies come from the critic
    actor_opt = torch.optim.Adam(actor.parameters(), lr=config.actor_lr)
    critic_opt = torch.optim.Adam(critic.parameters(), lr=config.critic_lr)
    discounts = config.gamma ** torch.arange(config.horizon, dtype=torch.float32)
    history: list[dict] = list(init.history) if init is not None else []
    done = history[-1]["update"] if history else 0  # updates of the policy continued
    probe = starts[torch.randperm(starts.shape[0], generator=generator)[:512]]
    for update in range(1, config.updates + 1):
        idx = torch.randint(starts.shape[0], (config.batch,), generator=generator)
        states, rewards, log_probs = imagine(actor, step, starts[idx], config.horizon, generator)
        soft = rewards - config.temperature * log_probs
        returns = lambda_returns(soft, target(states), config.gamma, config.lam)
        actor_loss = -(discounts * returns).mean() / critic.scale
        actor_opt.zero_grad()
        actor_loss.backward()
        nn.utils.clip_grad_norm_(actor.parameters(), config.grad_clip)
        actor_opt.step()
        values = critic(states[:, :-1].detach())
        critic_loss = 0.5 * (discounts * ((values - returns.detach()) / critic.scale) ** 2).mean()
        critic_opt.zero_grad()
        critic_loss.backward()
        nn.utils.clip_grad_norm_(critic.parameters(), config.grad_clip)
        critic_opt.step()
        if update % config.target_every == 0:
            target.load_state_dict(critic.state_dict())
        if not (torch.isfinite(actor_loss) and torch.isfinite(critic_loss)):
            raise ValueError(f"policy training diverged at update {update} (non-finite loss)")
        if update % config.eval_every == 0 or update == config.updates:
            point = {
                "update": done + update,
                "imagined_return": greedy_return(actor, step, probe, config.eval_steps),
                "soft_return": float(returns[:, 0].detach().mean()),
                "critic_loss": float(critic_loss.detach()),
                "entropy": float(-log_probs.detach().mean()),
                "seconds": time.perf_counter() - started,
            }
            history.append(point)
            if progress is not None:
                progress(update, point)
    seconds = time.perf_counter() - started + (init.seconds if init is not None else 0.0)
    return TrainedPolicy(actor, critic, history, seconds)


# -- files and the runtime --------------------------------------------------------------------
def policy_tensors(trained: TrainedPolicy) -> dict[str, torch.Tensor]:
    """The actor's and critic's weights under the names a policy file stores them."""
    tensors = {f"actor.{k}": v.contiguous() for k, v in trained.actor.state_dict().items()}
    return tensors | {
        f"critic.{k}": v.contiguous() for k, v in trained.critic.state_dict().items()
    }


def save_policy(path: str | Path, trained: TrainedPolicy, record: dict) -> dict:
    """Write ``path`` (.safetensors) and its record beside it (.json); returns the record."""
    path = Path(path).with_suffix(".safetensors")
    path.parent.mkdir(parents=True, exist_ok=True)
    save_file(policy_tensors(trained), str(path))
    record = {
        "format": FORMAT,
        "policy_id": hashlib.sha256(path.read_bytes()).hexdigest()[:16],
        "latent_dim": int(trained.actor.net[0].in_features),
        "action_dim": int(trained.actor.action_dim),
        "action_low": (trained.actor.mid - trained.actor.radius).tolist(),
        "action_high": (trained.actor.mid + trained.actor.radius).tolist(),
        "train_seconds": trained.seconds,
        "history": trained.history,
    } | record
    path.with_suffix(".json").write_text(json.dumps(record, indent=2))
    return record


class PolicyRuntime:
    """A saved policy in numpy: ``act(z)`` (the squashed mean) and ``value(z)``, microseconds
    each. ``checkpoint_id``: the model whose latent space it acts in."""

    def __init__(self, tensors: dict[str, np.ndarray], record: dict) -> None:
        self.record = record
        self.latent_dim, self.action_dim = int(record["latent_dim"]), int(record["action_dim"])
        self.checkpoint_id = str(record.get("checkpoint_id", ""))
        self.policy_id = str(record["policy_id"])
        self._actor = [
            (tensors[f"actor.net.{i}.weight"], tensors[f"actor.net.{i}.bias"]) for i in (0, 2, 4)
        ]
        self._critic = [
            (tensors[f"critic.net.{i}.weight"], tensors[f"critic.net.{i}.bias"]) for i in (0, 2, 4)
        ]
        self._mid, self._radius = tensors["actor.mid"], tensors["actor.radius"]
        self._scale = float(tensors["critic.scale"])
        # the critic's discount (a terminal value's H-step weight is gamma^H)
        self.gamma = float(record.get("config", {}).get("gamma", ActorConfig.gamma))
        if self._actor[0][0].shape[1] != self.latent_dim or len(self._mid) != self.action_dim:
            raise PolicyError("the policy's weights do not match its record's dimensions")

    @classmethod
    def of(cls, trained: TrainedPolicy, policy_id: str = "unsaved") -> PolicyRuntime:
        """The runtime of a policy in memory (as it would load once saved)."""
        tensors = {k: v.detach().double().numpy() for k, v in policy_tensors(trained).items()}
        record = {
            "latent_dim": int(trained.actor.net[0].in_features),
            "action_dim": int(trained.actor.action_dim),
            "policy_id": policy_id,
        }
        return cls(tensors, record)

    @staticmethod
    def _run(layers, z: np.ndarray) -> np.ndarray:
        """The MLP of ``layers`` at one state ``D`` or a batch ``N x D``."""
        h = z
        for i, (w, b) in enumerate(layers):
            h = h @ w.T + b
            if i < len(layers) - 1:
                h = _elu(h)
        return h

    def act(self, z: np.ndarray) -> np.ndarray:
        out = self._run(self._actor, np.asarray(z, dtype=np.float64))
        return self._mid + self._radius * np.tanh(out[: self.action_dim])

    def value(self, z: np.ndarray) -> float:
        return float(self._run(self._critic, np.asarray(z, dtype=np.float64))[0] * self._scale)

    def values(self, z: np.ndarray) -> np.ndarray:
        """The critic's values ``N`` of states ``N x D``."""
        return self._run(self._critic, np.asarray(z, dtype=np.float64))[:, 0] * self._scale

    def value_expansion(self, z: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        """The critic's value, gradient ``D`` and Hessian ``D x D`` at ``z``, in closed form.

        With pre-activations a1 = W1 z + b1, a2 = W2 e(a1) + b2 and V = s (w3 . e(a2) + b3)
        (e the ELU: e' = 1, e'' = 0 above zero, e' = e'' = exp(a) below): the gradient is
        J1' g1 with J1 = diag(e'(a1)) W1 and g1 = W2' (e'(a2) w3) s; the Hessian is
        W1' diag(e''(a1) g1) W1 + J1' W2' diag(e''(a2) w3 s) W2 J1."""
        (w1, b1), (w2, b2), (w3, b3) = self._critic
        x = np.asarray(z, dtype=np.float64)
        a1 = w1 @ x + b1
        e1, d1 = _elu(a1), np.exp(np.minimum(a1, 0))
        a2 = w2 @ e1 + b2
        e2, d2 = _elu(a2), np.exp(np.minimum(a2, 0))
        c1, c2 = np.where(a1 > 0, 0.0, d1), np.where(a2 > 0, 0.0, d2)  # e'' of each layer
        out = w3[0] * self._scale  # d V / d e(a2)
        g1 = w2.T @ (d2 * out)  # d V / d e(a1)
        j1 = d1[:, None] * w1  # d e(a1) / d z
        m = w2 @ j1  # d a2 / d z
        hessian = (w1.T * (c1 * g1)) @ w1 + (m.T * (c2 * out)) @ m
        value = float((w3 @ e2 + b3)[0] * self._scale)
        return value, j1.T @ g1, 0.5 * (hessian + hessian.T)


def _elu(a: np.ndarray) -> np.ndarray:
    return np.where(a > 0, a, np.expm1(np.minimum(a, 0.0)))


def _read_policy(path: str | Path, checkpoint_id: str | None) -> tuple[Path, dict, dict]:
    """The checked record and raw tensors of the policy at ``path`` (see ``load_policy``)."""
    path = Path(path).with_suffix(".safetensors")
    record, raw = read_hashed(
        path,
        path.with_suffix(".json"),
        FORMAT,
        "policy_id",
        f"learn a policy with `dlgpd train-policy --out {path}`",
        PolicyError,
    )
    if checkpoint_id and record.get("checkpoint_id") not in ("", None, checkpoint_id):
        raise PolicyError(
            f"{path} acts in the latent space of model {record.get('checkpoint_id')}, not "
            f"{checkpoint_id}; learn one for this model with `dlgpd train-policy`"
        )
    return path, record, raw


def load_policy(path: str | Path, checkpoint_id: str | None = None) -> PolicyRuntime:
    """The policy at ``path`` (.safetensors, record beside it), checked against its record and,
    when given, the model ``checkpoint_id`` it must act for."""
    path, record, raw = _read_policy(path, checkpoint_id)
    try:
        tensors = {k: v.double().numpy() for k, v in raw.items()}
        return PolicyRuntime(tensors, record)
    except (KeyError, ValueError, RuntimeError) as exc:
        raise PolicyError(f"{path} cannot be read as a policy: {exc}") from None


def load_trained(path: str | Path, checkpoint_id: str | None = None) -> TrainedPolicy:
    """The policy at ``path`` as a trainable actor and critic (torch) with its learning curve,
    to continue training it (``train_policy(init=...)``); checked as ``load_policy``."""
    path, record, raw = _read_policy(path, checkpoint_id)
    try:
        config = ActorConfig(hidden=int(record["config"]["hidden"]))
        low = np.asarray(record["action_low"], dtype=np.float64)
        high = np.asarray(record["action_high"], dtype=np.float64)
        actor = Actor(int(record["latent_dim"]), low, high, config)
        critic = Critic(int(record["latent_dim"]), config, float(raw["critic.scale"]))
        for prefix, net in (("actor.", actor), ("critic.", critic)):
            net.load_state_dict(
                {k[len(prefix) :]: v.float() for k, v in raw.items() if k.startswith(prefix)}
            )
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise PolicyError(f"{path} cannot be read as a policy: {exc}") from None
    return TrainedPolicy(actor, critic, list(record.get("history", [])))
