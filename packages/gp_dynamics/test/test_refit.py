"""Re-fitting the GP hyperparameters on an evidence version: a copy of the model whose GPs fit
that evidence better, the original untouched."""

import pytest
import torch
from gp_dynamics.evidence import Evidence
from gp_dynamics.model import DLGPDModel, Dynamics
from gp_dynamics.refit import refit
from latent_encoder.networks import NetworkConfig

TINY = NetworkConfig("tiny", 16, (8, 8), 3, (8, 8))


def system(n: int, seed: int) -> tuple[torch.Tensor, ...]:
    """A smooth 3-D latent system with fast structure in s0 (lengthscale ~0.3), which the
    untrained GPs' default lengthscales (~0.7) blur."""
    g = torch.Generator().manual_seed(seed)
    s = torch.rand(n, 3, generator=g) * 4 - 2
    a = torch.rand(n, 1, generator=g) * 2 - 1
    step = torch.stack(
        [0.4 * torch.sin(3 * s[:, 0]), 0.3 * a[:, 0], 0.2 * torch.cos(3 * s[:, 0]) * s[:, 2]], 1
    )
    nxt = s + step + 0.01 * torch.randn(n, 3, generator=g)
    r = torch.cos(3 * s[:, 0]) - 0.1 * a[:, 0] ** 2 + 0.01 * torch.randn(n, generator=g)
    return s, a, nxt, r


def evidence(n: int, seed: int) -> Evidence:
    s, a, nxt, r = system(n, seed)
    return Evidence(s, a, nxt, s, a, r, evidence_id=f"synthetic-{seed}")


def test_refit_fits_the_evidence_better_and_leaves_the_model_alone():
    torch.manual_seed(0)
    model = DLGPDModel(TINY)
    model.eval()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    ev = evidence(300, seed=1)
    fitted, info = refit(model, ev, steps=60, lr=0.05)
    # the original model: every weight and hyperparameter as it was
    for key, value in model.state_dict().items():
        torch.testing.assert_close(value, before[key], atol=0, rtol=0)
    # the copy: same encoder and reward constant, other GP hyperparameters
    after = fitted.state_dict()
    for key in before:
        if not (key.startswith("transition.") or key.startswith("reward.")):
            torch.testing.assert_close(after[key], before[key], atol=0, rtol=0)
    assert float(fitted.reward.mean_module.constant) == float(model.reward.mean_module.constant)
    assert not torch.equal(
        fitted.transition_hyper().lengthscale, model.transition_hyper().lengthscale
    )
    assert info.steps == 60 and info.seconds > 0
    assert info.transition_nll[1] < info.transition_nll[0] - 0.5
    assert info.reward_nll[1] < info.reward_nll[0] - 0.1
    # and it predicts held-out transitions and rewards of the same system better
    s, a, nxt, r = system(200, seed=2)
    old, new = Dynamics(model, ev), Dynamics(fitted, ev)
    old_err = (old.step(s, a) - nxt).pow(2).mean()
    new_err = (new.step(s, a) - nxt).pow(2).mean()
    assert new_err < 0.7 * old_err, (float(new_err), float(old_err))
    old_r = (old.reward_of(s, a) - r).pow(2).mean()
    new_r = (new.reward_of(s, a) - r).pow(2).mean()
    assert new_r < 0.7 * old_r, (float(new_r), float(old_r))


def test_refit_refuses_nonsense_settings():
    model = DLGPDModel(TINY)
    ev = evidence(20, seed=3)
    with pytest.raises(ValueError, match="steps must be >= 1"):
        refit(model, ev, steps=0)
    with pytest.raises(ValueError, match="learning rate"):
        refit(model, ev, steps=1, lr=0.0)
