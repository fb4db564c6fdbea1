"""The neural baseline: real training on small synthetic latent dynamics, fine-tuning, planning
interface, files. Sizes are not the pendulum's (D=4, K=2) to keep the code dimension-generic."""

import pytest
import torch
from gp_dynamics.neural import (
    LatentEnsemble,
    NeuralConfig,
    NeuralMean,
    finetune,
    load_ensemble,
    save_ensemble,
    train_ensemble,
)

D, K = 4, 2


def _data(n: int, sign: float = 1.0, seed: int = 0):
    """x = (s, a) -> y = (s' - s, r): a smooth nonlinear system; ``sign`` flips the actuation."""
    g = torch.Generator().manual_seed(seed)
    s = torch.randn(n, D, generator=g)
    a = torch.rand(n, K, generator=g) * 4 - 2
    drive = torch.cat([a, a], 1)
    delta = 0.1 * torch.sin(s.roll(1, 1)) + 0.2 * sign * drive
    reward = -(s.pow(2).sum(1, keepdim=True)) - 0.1 * a.pow(2).sum(1, keepdim=True)
    return torch.cat([s, a], 1), torch.cat([delta, reward], 1)


def _mse(net: LatentEnsemble, x, y) -> float:
    with torch.no_grad():
        return float(((net(x) - y) / net.out_std).pow(2).mean())


CONFIG = NeuralConfig(members=3, hidden=64, epochs=25, finetune_steps=150)


@pytest.fixture(scope="module")
def base():
    x, y = _data(3000)
    net, record = train_ensemble(x, y, CONFIG, log=None)
    return net, record


def test_training_learns_the_dynamics(base):
    net, record = base
    x, y = _data(500, seed=1)  # fresh points
    untrained = LatentEnsemble(D, K, CONFIG)
    untrained.set_statistics(*_data(3000))
    assert _mse(net, x, y) < 0.05, "the ensemble should fit a smooth system closely"
    assert _mse(net, x, y) < 0.2 * _mse(untrained, x, y)
    assert record["held_out_mse"] < 0.05
    assert 1 <= record["best_epoch"] <= CONFIG.epochs
    assert len(record["held_out_mse_per_epoch"]) == CONFIG.epochs


def test_finetuning_adapts_to_changed_dynamics_and_leaves_the_base_alone(base):
    net, _ = base
    x_new, y_new = _data(300, sign=-1.0, seed=2)  # inverted actuation, few transitions
    x_test, y_test = _data(500, sign=-1.0, seed=3)
    before = _mse(net, x_test, y_test)
    reference = net(x_test).detach().clone()
    tuned, seconds = finetune(net, x_new, y_new, CONFIG)
    assert seconds > 0
    assert _mse(tuned, x_test, y_test) < 0.5 * before
    assert torch.equal(net(x_test).detach(), reference), "fine-tuning must work on a copy"
    same, _ = finetune(net, x_new, y_new, CONFIG)
    assert torch.equal(same(x_test).detach(), tuned(x_test).detach()), "seeded: reproducible"


def test_rollout_returns_follow_the_mean_prediction(base):
    net, _ = base
    mean = NeuralMean(net)
    start = torch.randn(D)
    actions = torch.rand(7, 5, K) * 2 - 1
    got = mean.rollout_returns(start, actions)
    assert got.shape == (7,)
    state, total = start.expand(7, D), torch.zeros(7)
    with torch.no_grad():
        for t in range(5):
            out = net(torch.cat([state, actions[:, t]], 1))
            total += out[:, -1]
            state = state + out[:, :-1]
    torch.testing.assert_close(got, total)


def test_a_terminal_value_on_its_own_predictions(base):
    """fit_value iterates the ensemble's step; the plan's return adds V at its final state."""
    from gp_dynamics.value import ValueConfig, fit_value

    net, _ = base
    mean = NeuralMean(net)
    x, _ = _data(200, seed=4)
    nxt, reward = mean(x)
    with torch.no_grad():
        out = net(x)
    torch.testing.assert_close(nxt, x[:, :D] + out[:, :-1])
    torch.testing.assert_close(reward, out[:, -1])
    value = fit_value(mean, x[:, :D], K, -2.0, 2.0, ValueConfig(gamma=0.9, support_points=100))
    start, actions = torch.randn(D), torch.rand(6, 4, K) * 2 - 1
    plain = mean.rollout_returns(start, actions)
    mean.value = value
    state = start.expand(6, D)
    with torch.no_grad():
        for t in range(4):
            state = state + net(torch.cat([state, actions[:, t]], 1))[:, :-1]
    torch.testing.assert_close(mean.rollout_returns(start, actions), plain + value(state).float())
    # near the origin (the reward's peak) the value is higher than far out
    assert float(value(torch.zeros(1, D))) > float(value(torch.full((1, D), 2.0)))


def test_files_round_trip_and_refuse_another_encoder(base, tmp_path):
    net, record = base
    path = tmp_path / "neural.pt"
    save_ensemble(path, net, record | {"checkpoint_id": "abc"})
    loaded, loaded_record = load_ensemble(path, "abc")
    x, _ = _data(50, seed=4)
    torch.testing.assert_close(loaded(x), net(x))
    assert loaded_record["held_out_mse"] == record["held_out_mse"]
    with pytest.raises(ValueError, match="checkpoint"):
        load_ensemble(path, "another")
    with pytest.raises(FileNotFoundError, match="train-neural"):
        load_ensemble(tmp_path / "missing.pt")


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="members"):
        NeuralConfig(members=0)
    with pytest.raises(ValueError, match="validation_fraction"):
        NeuralConfig(validation_fraction=1.0)
    with pytest.raises(ValueError, match="at least 10"):
        train_ensemble(*_data(5), CONFIG, log=None)
