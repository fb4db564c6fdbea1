"""The infinite Gaussian-mixture prior of Dream to Explore's iGMM-VAE (paper 001, section 3.1).

Generative model (eq. 2): stick proportions v_k ~ Beta(1, alpha), mixing weights theta(v) by
stick breaking (eq. 1), a "style" w ~ N(0, I), a component c ~ Cat(theta), and the latent
z | c = k, w ~ N(mu_k(w), diag sigma_k(w)^2), the component means and deviations given by a
small network of w. Inference: q(z | x) and q(w | x) Gaussian, q(v | x) Kumaraswamy (it has a
reparameterised sample and a closed-form KL to the Beta prior, Nalisnick and Smyth 2017), and
q(c | z, w) the components' responsibilities for z (eq. 4).

The infinite mixture is truncated at ``components`` = K sticks: v_1 .. v_{K-1} are drawn and the
K-th component takes the rest of the stick, so the weights always sum to one. With the
truncation large against the number of components the data use, the model is the
Dirichlet-process mixture to within the weight left on the last stick (reported by
``used_components``).

Deviation from the paper (documented in the README): the expectation over c in the z and c KL
terms is taken exactly (a sum over the K components, weighted by the responsibilities) instead
of through a Gumbel-softmax sample; it is the same objective without the sampling noise.

No ROS imports: plain torch, unit-tested against Monte-Carlo estimates.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
from torch import nn
from torch.nn import functional as F

EULER_GAMMA = 0.5772156649015329
KUMARASWAMY_FLOOR = 1e-2  # a, b >= this: the sample and the KL stay finite
V_EPS = 1e-6


@dataclass(frozen=True)
class IGMMConfig:
    """``components``: truncation level K; ``style_dim``: size of w; ``concentration``: the
    Dirichlet process's alpha (Beta(1, alpha) sticks: larger alpha, more components a priori);
    ``hidden``: width of the network w -> (mu_k, sigma_k); ``series_terms``: terms of the
    Taylor series in the Kumaraswamy-Beta KL (the rest is estimated; alpha = 1 needs none)."""

    components: int = 12
    style_dim: int = 4
    concentration: float = 1.0
    hidden: int = 64
    series_terms: int = 50
    min_std: float = 1e-2

    def __post_init__(self) -> None:
        if self.components < 2:
            raise ValueError(f"components must be >= 2 (a truncated stick), got {self.components}")
        if self.style_dim < 1:
            raise ValueError(f"style_dim must be >= 1, got {self.style_dim}")
        if not self.concentration > 0:
            raise ValueError(f"concentration must be > 0, got {self.concentration}")
        if self.series_terms < 1:
            raise ValueError(f"series_terms must be >= 1, got {self.series_terms}")

    def to_dict(self) -> dict:
        return asdict(self)

    @property
    def posterior_size(self) -> int:
        """Encoder outputs besides z: w mean and std, Kumaraswamy a and b per stick."""
        return 2 * self.style_dim + 2 * (self.components - 1)


def stick_breaking(v: torch.Tensor) -> torch.Tensor:
    """Stick proportions ``... x (K-1)`` in (0, 1) -> mixing weights ``... x K`` summing to one:
    theta_k = v_k prod_{j<k} (1 - v_j), and theta_K = prod_{j<K} (1 - v_j) (the rest)."""
    log_rest = torch.cumsum(torch.log1p(-v), dim=-1)  # log prod_{j<=k} (1 - v_j)
    before = F.pad(log_rest[..., :-1], (1, 0))  # log prod_{j<k} (1 - v_j)
    return torch.cat([v * before.exp(), log_rest[..., -1:].exp()], dim=-1)


def kumaraswamy_sample(a: torch.Tensor, b: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """Reparameterised Kumaraswamy(a, b) sample from uniforms ``u``: (1 - (1 - u)^(1/b))^(1/a)."""
    u = u.clamp(V_EPS, 1 - V_EPS)
    v = (1 - (1 - u).pow(1 / b)).pow(1 / a)
    return v.clamp(V_EPS, 1 - V_EPS)


def kumaraswamy_log_prob(v: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return a.log() + b.log() + (a - 1) * v.log() + (b - 1) * torch.log1p(-v.pow(a))


def kl_kumaraswamy_beta(
    a: torch.Tensor, b: torch.Tensor, alpha: float, beta: float, terms: int = 50
) -> torch.Tensor:
    """KL(Kumaraswamy(a, b) || Beta(alpha, beta)), elementwise (Nalisnick and Smyth 2017,
    appendix: exact but for the series sum_m B(m/a, b) / (m + ab): ``terms`` terms and an
    asymptotic estimate of the rest)."""
    log_beta_prior = math.lgamma(alpha) + math.lgamma(beta) - math.lgamma(alpha + beta)
    kl = (a - alpha) / a * (-EULER_GAMMA - torch.digamma(b) - 1 / b)
    kl = kl + torch.log(a * b) + log_beta_prior - (b - 1) / b
    if beta != 1.0:
        series = torch.zeros_like(a)
        for m in range(1, terms + 1):
            log_b = torch.lgamma(m / a) + torch.lgamma(b) - torch.lgamma(m / a + b)
            series = series + log_b.exp() / (m + a * b)
        # the rest of the series, asymptotically: B(m/a, b) ~ Gamma(b) (m/a)^-b for m >> a, so
        # sum_{m > M} ~ Gamma(b) a^b (M + 1/2)^-b / b (the 1/m^2 tail of b = 1 needs it)
        tail = torch.exp(torch.lgamma(b) + b * torch.log(a) - b * math.log(terms + 0.5)) / b
        kl = kl + (beta - 1) * b * (series + tail)
    return kl


def kl_gaussians(
    mean_q: torch.Tensor, std_q: torch.Tensor, mean_p: torch.Tensor, std_p: torch.Tensor
) -> torch.Tensor:
    """KL(N(mean_q, std_q^2) || N(mean_p, std_p^2)) summed over the last dimension."""
    ratio = (std_q / std_p).pow(2)
    return 0.5 * (ratio + ((mean_q - mean_p) / std_p).pow(2) - 1 - ratio.log()).sum(-1)


def log_normal(x: torch.Tensor, mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """log N(x; mean, std^2) summed over the last dimension."""
    return (-0.5 * ((x - mean) / std).pow(2) - std.log() - 0.5 * math.log(2 * math.pi)).sum(-1)


@dataclass
class Posterior:
    """The encoder's q(w | x) and q(v | x) for a batch (q(z | x) comes from the image encoder)."""

    w_mean: torch.Tensor  # B x W
    w_std: torch.Tensor  # B x W
    a: torch.Tensor  # B x (K-1)
    b: torch.Tensor  # B x (K-1)


class IGMMPrior(nn.Module):
    """The mixture prior p(z | c, w) (network w -> mu_k, sigma_k) and the ELBO's KL terms.

    ``posterior_head(features)`` turns image features into q(w | x) and q(v | x);
    ``kl_terms`` returns the per-item KL terms of eq. 3 for a latent sample.
    """

    def __init__(self, latent_dim: int, feature_dim: int, config: IGMMConfig) -> None:
        super().__init__()
        self.config, self.latent_dim = config, latent_dim
        k, w = config.components, config.style_dim
        self.head = nn.Linear(feature_dim, config.posterior_size)
        self.components = nn.Sequential(
            nn.Linear(w, config.hidden), nn.Tanh(), nn.Linear(config.hidden, 2 * k * latent_dim)
        )
        with torch.no_grad():  # distinct component means at the start: no two begin equal
            self.components[-1].bias[: k * latent_dim].normal_(0.0, 1.0)

    def posterior(self, features: torch.Tensor) -> Posterior:
        c, w = self.config, self.config.style_dim
        out = self.head(features)
        w_mean, w_raw, ab = out[:, :w], out[:, w : 2 * w], out[:, 2 * w :]
        a_raw, b_raw = ab[:, : c.components - 1], ab[:, c.components - 1 :]
        # a, b start near 1 (Kumaraswamy(1, 1) = uniform, the prior for alpha = 1)
        a = F.softplus(a_raw + 0.5413) + KUMARASWAMY_FLOOR
        b = F.softplus(b_raw + 0.5413) + KUMARASWAMY_FLOOR
        return Posterior(w_mean, F.softplus(w_raw) + c.min_std, a, b)

    def mixture(self, w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Component means and deviations ``B x K x D`` for styles ``B x W``."""
        k, d = self.config.components, self.latent_dim
        out = self.components(w).view(-1, 2, k, d)
        return out[:, 0], F.softplus(out[:, 1]) + self.config.min_std

    def kl_terms(
        self,
        z: torch.Tensor,
        z_mean: torch.Tensor,
        z_std: torch.Tensor,
        q: Posterior,
        generator: torch.Generator | None = None,
    ) -> dict[str, torch.Tensor]:
        """The KL terms of the iGMM-VAE ELBO, each ``B`` (one sample of w and v per item):

        ``w``: KL(q(w|x) || N(0, I)) and ``v``: the sticks' KL(Kumaraswamy || Beta(1, alpha)),
        both closed form; ``z``: E_{q(c|z,w)}[log q(z|x) - log p(z|c,w)] and ``c``:
        KL(q(c|z,w) || Cat(theta)) at the sample ``z``. With q(c|z,w) the exact responsibilities,
        z + c = log q(z|x) - log sum_k theta_k N(z; mu_k, sigma_k): an unbiased one-sample
        estimate of KL(q(z|x) || p(z|w, theta)) (the split says how much the assignment costs).
        Also ``responsibilities`` ``B x K`` and ``weights`` theta ``B x K`` (not KL terms).
        """
        c = self.config
        eps = torch.randn(q.w_mean.shape, generator=generator, dtype=z.dtype)
        w = q.w_mean + q.w_std * eps
        u = torch.rand(q.a.shape, generator=generator, dtype=z.dtype)
        v = kumaraswamy_sample(q.a, q.b, u)
        theta = stick_breaking(v).clamp_min(1e-12)
        mean_k, std_k = self.mixture(w)
        log_joint = theta.log() + log_normal(z[:, None], mean_k, std_k)  # B x K
        resp = torch.softmax(log_joint, dim=-1)
        log_q = log_normal(z, z_mean, z_std)
        log_n = log_joint - theta.log()
        return {
            "w": kl_gaussians(q.w_mean, q.w_std, torch.zeros_like(w), torch.ones_like(w)),
            "v": kl_kumaraswamy_beta(q.a, q.b, 1.0, c.concentration, c.series_terms).sum(-1),
            "z": (resp * (log_q[:, None] - log_n)).sum(-1),
            "c": (resp * (resp.clamp_min(1e-12).log() - theta.log())).sum(-1),
            "responsibilities": resp,
            "weights": theta,
        }

    @torch.no_grad()
    def expected_weights(self, q: Posterior) -> torch.Tensor:
        """E_q[theta] ``B x K`` from the Kumaraswamy means of the sticks (a point estimate:
        E[v] = b B(1 + 1/a, b), and theta at E[v])."""
        log_mean_v = (
            torch.log(q.b)
            + torch.lgamma(1 + 1 / q.a)
            + torch.lgamma(q.b)
            - torch.lgamma(1 + 1 / q.a + q.b)
        )
        return stick_breaking(log_mean_v.exp().clamp(V_EPS, 1 - V_EPS))


def used_components(responsibilities: torch.Tensor, threshold: float = 0.01) -> int:
    """Components holding at least ``threshold`` of the data's mean responsibility."""
    share = responsibilities.mean(0)
    return int((share >= threshold).sum())
