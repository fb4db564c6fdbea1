"""The iGMM prior: stick-breaking weights, and each KL term against an independent estimate."""

import math

import pytest
import torch
from latent_encoder.igmm import (
    IGMMConfig,
    IGMMPrior,
    Posterior,
    kl_gaussians,
    kl_kumaraswamy_beta,
    kumaraswamy_log_prob,
    kumaraswamy_sample,
    stick_breaking,
    used_components,
)


def test_stick_breaking_weights_sum_to_one_and_follow_the_sticks():
    g = torch.Generator().manual_seed(0)
    v = torch.rand(200, 11, generator=g, dtype=torch.float64).clamp(1e-4, 1 - 1e-4)
    theta = stick_breaking(v)
    assert theta.shape == (200, 12)
    assert torch.all(theta > 0)
    torch.testing.assert_close(theta.sum(-1), torch.ones(200, dtype=torch.float64))
    # theta_1 = v_1, theta_2 = v_2 (1 - v_1), and the last takes what is left
    torch.testing.assert_close(theta[:, 0], v[:, 0])
    torch.testing.assert_close(theta[:, 1], v[:, 1] * (1 - v[:, 0]))
    torch.testing.assert_close(theta[:, -1], torch.prod(1 - v, dim=-1))


def test_kumaraswamy_sample_follows_its_density():
    a, b = torch.tensor(2.0, dtype=torch.float64), torch.tensor(3.0, dtype=torch.float64)
    u = torch.rand(200_000, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    v = kumaraswamy_sample(a, b, u)
    # mean b B(1 + 1/a, b), computed independently by quadrature of the density
    grid = torch.linspace(1e-6, 1 - 1e-6, 200_001, dtype=torch.float64)
    density = kumaraswamy_log_prob(grid, a, b).exp()
    step = grid[1] - grid[0]
    assert float(density.sum() * step) == pytest.approx(1.0, abs=1e-4)
    assert float(v.mean()) == pytest.approx(float((grid * density).sum() * step), abs=3e-3)


@pytest.mark.parametrize("concentration", [1.0, 3.0])
@pytest.mark.parametrize("a, b", [(1.0, 1.0), (0.7, 2.0), (2.5, 1.5), (4.0, 6.0), (1.5, 0.5)])
def test_kumaraswamy_beta_kl_matches_monte_carlo(a, b, concentration):
    a_t = torch.tensor(a, dtype=torch.float64)
    b_t = torch.tensor(b, dtype=torch.float64)
    u = torch.rand(400_000, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    v = kumaraswamy_sample(a_t, b_t, u)
    log_beta = math.lgamma(1.0) + math.lgamma(concentration) - math.lgamma(1.0 + concentration)
    log_p = (concentration - 1) * torch.log1p(-v) - log_beta
    samples = kumaraswamy_log_prob(v, a_t, b_t) - log_p
    mc, se = float(samples.mean()), float(samples.std() / math.sqrt(len(samples)))
    closed = float(kl_kumaraswamy_beta(a_t, b_t, 1.0, concentration))
    assert closed == pytest.approx(mc, abs=5 * se + 2e-3)


def test_gaussian_kl_matches_monte_carlo():
    g = torch.Generator().manual_seed(3)
    mq, sq = torch.tensor([0.3, -1.0]), torch.tensor([0.5, 1.2])
    mp, sp = torch.tensor([0.0, 0.5]), torch.tensor([1.0, 0.8])
    z = mq + sq * torch.randn(400_000, 2, generator=g)
    log_q = torch.distributions.Normal(mq, sq).log_prob(z).sum(-1)
    log_p = torch.distributions.Normal(mp, sp).log_prob(z).sum(-1)
    assert float(kl_gaussians(mq, sq, mp, sp)) == pytest.approx(
        float((log_q - log_p).mean()), abs=0.01
    )


def test_z_and_c_terms_estimate_the_kl_to_the_mixture_without_bias():
    """In one dimension, KL(q(z|x) || sum_k theta_k N(mu_k, sigma_k)) by quadrature equals the
    mean over latent samples of the z + c terms (w and v held fixed by a tiny posterior)."""
    torch.manual_seed(4)
    config = IGMMConfig(components=4, style_dim=1)
    prior = IGMMPrior(latent_dim=1, feature_dim=3, config=config).double()
    n = 200_000
    # a near-deterministic w and v: w std at its floor, Kumaraswamy sticks peaked
    q = Posterior(
        w_mean=torch.full((n, 1), 0.3, dtype=torch.float64),
        w_std=torch.full((n, 1), 1e-9, dtype=torch.float64),
        a=torch.full((n, 3), 2000.0, dtype=torch.float64),
        b=torch.full((n, 3), 2000.0, dtype=torch.float64),
    )
    z_mean, z_std = (
        torch.full((n, 1), 0.4, dtype=torch.float64),
        torch.full((n, 1), 0.6, dtype=torch.float64),
    )
    z = z_mean + z_std * torch.randn(n, 1, dtype=torch.float64)
    with torch.no_grad():
        terms = prior.kl_terms(z, z_mean, z_std, q, torch.Generator().manual_seed(5))
        mean_k, std_k = prior.mixture(q.w_mean[:1])
    estimate = float((terms["z"] + terms["c"]).mean())
    theta = terms["weights"][0]
    grid = torch.linspace(-8, 8, 160_001, dtype=torch.float64)[:, None]
    log_q = torch.distributions.Normal(0.4, 0.6).log_prob(grid[:, 0])
    log_p = torch.logsumexp(
        theta.log() + torch.distributions.Normal(mean_k[0, :, 0], std_k[0, :, 0]).log_prob(grid),
        dim=-1,
    )
    step = float(grid[1, 0] - grid[0, 0])
    exact = float((log_q.exp() * (log_q - log_p)).sum() * step)
    assert estimate == pytest.approx(exact, abs=0.01)
    assert torch.all(terms["c"] >= -1e-9) and torch.all(terms["w"] >= 0)
    torch.testing.assert_close(
        terms["responsibilities"].sum(-1), torch.ones(n, dtype=torch.float64)
    )


def test_posterior_head_starts_near_the_uniform_sticks_and_counts_used_components():
    config = IGMMConfig(components=6, style_dim=2)
    prior = IGMMPrior(latent_dim=3, feature_dim=8, config=config)
    with torch.no_grad():
        prior.head.weight.zero_()
        prior.head.bias.zero_()
    q = prior.posterior(torch.randn(5, 8))
    assert q.a.shape == (5, 5) and q.w_mean.shape == (5, 2)
    torch.testing.assert_close(q.a, torch.full_like(q.a, 1.0 + 1e-2), atol=1e-3, rtol=0)
    # with Kumaraswamy(1, 1) = Beta(1, 1) the sticks cost nothing when alpha = 1
    torch.testing.assert_close(
        kl_kumaraswamy_beta(torch.ones(1), torch.ones(1), 1.0, 1.0),
        torch.zeros(1),
        atol=1e-6,
        rtol=0,
    )
    weights = prior.expected_weights(q)
    torch.testing.assert_close(weights.sum(-1), torch.ones(5))
    resp = torch.tensor([[0.98, 0.02, 0.0], [0.96, 0.0, 0.04]])
    assert used_components(resp) == 3 and used_components(resp, threshold=0.05) == 1
