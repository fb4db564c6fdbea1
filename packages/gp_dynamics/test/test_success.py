"""SOLAR's success model: logistic regression with a quadratic cost, any latent/action size."""

import json

import numpy as np
import pytest
from gp_dynamics.success import SuccessModel, fit_success, free_dims, quadratic_features


@pytest.mark.parametrize("latent_dim, action_dim", [(3, 1), (5, 2)])
def test_a_quadratic_success_region_is_learned_from_noisy_labels(latent_dim, action_dim):
    rng = np.random.default_rng(0)
    goal = rng.normal(size=latent_dim)

    def truth(s, a):
        return (((s - goal) ** 2).sum(1) + 0.1 * (a**2).sum(1)) < latent_dim

    s = goal + rng.normal(size=(4000, latent_dim)) * 1.2
    a = rng.uniform(-2, 2, size=(4000, action_dim))
    y = truth(s, a).astype(float)
    flips = rng.random(len(y)) < 0.1  # a labeller wrong one time in ten
    y[flips] = 1 - y[flips]
    # a bounded success region needs the quadratic terms: SOLAR's plain fit (curvature 1)
    model = fit_success(s[:3000], a[:3000], y[:3000], curvature=1.0)
    # ranking of held-out states (AUC against the true, unflipped success)
    score = model.logits(s[3000:], a[3000:])
    true = truth(s[3000:], a[3000:])
    ranks = np.argsort(np.argsort(score)) + 1
    auc = (ranks[true].sum() - true.sum() * (true.sum() + 1) / 2) / (true.sum() * (~true).sum())
    assert auc > 0.95, auc
    # the most likely state is the goal (the fitted C is a bowl around it)
    assert model.logits(goal[None], np.zeros((1, action_dim)))[0] > np.percentile(score, 99)
    reward = model.log_probability(s[3000:], a[3000:])
    assert (reward <= 0).all() and np.isfinite(reward).all()
    # the reward ranks states by closeness to the goal even where success is unlikely
    far, farther = goal + 4.0, goal + 8.0
    zero = np.zeros((1, action_dim))
    assert model.log_probability(far[None], zero) > model.log_probability(farther[None], zero)
    again = SuccessModel.from_dict(json.loads(json.dumps(model.to_dict())))
    assert np.allclose(again.logits(s[:5], a[:5]), model.logits(s[:5], a[:5]))
    with pytest.raises(ValueError, match="expected latent"):
        model.logits(s[:2, :-1], a[:2])


def test_refusals_and_features():
    assert quadratic_features(np.array([[1.0, 2.0]])).tolist() == [[1.0, 2.0, 1.0, 2.0, 4.0]]
    with pytest.raises(ValueError, match="both labels"):
        fit_success(np.zeros((4, 3)), np.zeros((4, 1)), np.ones(4))
    with pytest.raises(ValueError, match="0 or 1"):
        fit_success(np.zeros((2, 3)), np.zeros((2, 1)), np.array([0, 2]))
    with pytest.raises(ValueError, match="one row per label"):
        fit_success(np.zeros((3, 3)), np.zeros((2, 1)), np.array([0, 1]))


def test_penalising_curvature_removes_the_hanging_local_optimum():
    """Failed labels crowd around 'hanging' (random exploration), solved ones sit at 'upright'
    of a ring-shaped latent: a free quadratic logit bends back along the ring, so log p rises
    again towards hanging and a planner climbing it stays down; with the curvature penalised it
    falls all the way from upright to hanging."""
    rng = np.random.default_rng(0)

    def ring(t):
        return np.stack([np.cos(t), np.sin(t), 0.3 * np.sin(t) * np.cos(t)], 1)

    failed = np.concatenate([np.pi + rng.normal(0, 0.6, 3000), rng.uniform(-np.pi, np.pi, 300)])
    failed = failed[np.abs((failed + np.pi) % (2 * np.pi) - np.pi) > 0.3]
    t = np.concatenate([failed, rng.normal(0, 0.15, 150)])
    y = np.concatenate([np.zeros(len(failed)), np.ones(150)])
    s = ring(t) + rng.normal(0, 0.02, (len(t), 3))
    a = rng.uniform(-2, 2, (len(t), 1))
    probe = ring(np.linspace(0, np.pi, 10))  # upright ... hanging
    zero = np.zeros((10, 1))
    free = fit_success(s, a, y, curvature=1.0).log_probability(probe, zero)
    assert free[-1] > free.min() + 1.0  # hanging is a local optimum of the free fit
    ramp = fit_success(s, a, y, curvature=100.0).log_probability(probe, zero)
    assert (np.diff(ramp) < 0).all(), ramp  # falls all the way down
    with pytest.raises(ValueError, match="curvature"):
        fit_success(s, a, y, curvature=0.0)


def test_free_entries_keep_their_quadratic_under_the_curvature_penalty():
    """A position-and-difference latent: solved = upright (a point of the position ring) *and*
    slow (a bounded band of the velocity code). With every quadratic term penalised the logit is
    linear in the velocity code and cannot prefer rest to speed at upright; with the velocity
    code and the action free (``free_dims``) it does, while along the ring it still falls all
    the way from upright to hanging."""
    rng = np.random.default_rng(1)
    n = 6000
    angle = np.concatenate([rng.uniform(-np.pi, np.pi, n), rng.normal(0, 0.15, 400)])
    speed = np.concatenate([rng.normal(0, 3.0, n), rng.normal(0, 0.6, 400)])
    wrapped = np.abs((angle + np.pi) % (2 * np.pi) - np.pi)
    y = ((wrapped <= 0.3) & (np.abs(speed) <= 1.5)).astype(float)
    s = np.stack([np.cos(angle), np.sin(angle), 0.3 * speed, 0.1 * speed], 1)
    s += rng.normal(0, 0.02, s.shape)
    a = rng.uniform(-2, 2, (len(y), 1))

    class Network:
        frame_code = 2

    class Model:
        network, action_dim = Network(), 1

    assert free_dims(Model()) == (2, 3, 4)
    Network.frame_code = 0
    assert free_dims(Model()) == ()

    def at(angles, speeds):
        return np.stack([np.cos(angles), np.sin(angles), 0.3 * speeds, 0.1 * speeds], 1)

    zero = np.zeros((2, 1))
    upright = at(np.zeros(2), np.array([0.0, 4.0]))  # at rest, fast
    ramp = fit_success(s, a, y, curvature=1000.0)
    free = fit_success(s, a, y, curvature=1000.0, free=(2, 3, 4))
    slow, fast = free.log_probability(upright, zero)
    assert slow > fast + 2.0  # rest at upright is worth far more than flying through it
    r_slow, r_fast = ramp.log_probability(upright, zero)
    assert slow - fast > 3 * abs(r_slow - r_fast)  # a ramp can hardly tell them apart
    ring = free.log_probability(at(np.linspace(0, np.pi, 10), np.zeros(10)), np.zeros((10, 1)))
    assert (np.diff(ring) < 0).all(), ring
    with pytest.raises(ValueError, match="free"):
        fit_success(s, a, y, free=(5,))
