"""Training on episodes of any length (windows), fine-tuning and bit-exact resume."""

import numpy as np
import pytest
import torch
from gp_dynamics import training
from gp_dynamics.data import Rollouts, episode_windows, from_episodes
from latent_encoder.networks import NetworkConfig

from recording.bag import BagError
from recording.dataset import Episode

TINY = NetworkConfig("tiny", 16, (8, 8), 3, (8, 8))


def episode(transitions: int, seed: int = 0) -> Episode:
    rng = np.random.default_rng(seed)
    frames = rng.integers(0, 255, (transitions + 2, 16, 16, 3), dtype=np.uint8)
    frames[:, 0, 0, 0] = np.arange(transitions + 2)  # frame index, to check the windows
    states = np.stack([np.arange(transitions + 2.0), np.zeros(transitions + 2)], 1)
    return Episode(
        bag="b",
        episode=seed,
        task="pendulum",
        variant="standard",
        frames=frames,
        actions=np.arange(1.0, transitions + 1)[:, None],  # a_1 .. a_T
        rewards=-np.arange(1.0, transitions + 1),
        states=states,
        stamps=np.arange(transitions + 2),
        first_action=np.zeros(1),
    )


def test_windows_cover_every_transition_once_and_count_what_is_dropped():
    long, short, exact = episode(149, 1), episode(20, 2), episode(28, 3)
    assert [(s.start, s.stop) for s in episode_windows(long, 28)][:2] == [(0, 30), (28, 58)]
    rollouts = from_episodes([long, short, exact], 16, ["b"], window=28)
    assert rollouts.episodes == 5 + 1 and rollouts.source_episodes == 3
    assert rollouts.dropped == {"short_episodes": 1, "remainder_transitions": 149 - 140}
    assert rollouts.frames.shape == (6, 30, 3, 16, 16)
    # the windows of the long episode, in order: actions a_1..a_140, each exactly once
    actions = rollouts.actions[:5].reshape(-1)
    assert torch.equal(actions, torch.arange(1.0, 141))
    # window k starts at frame 28 k: the frame index written into pixel (0, 0)
    first_pixels = (rollouts.frames[:5, 0, 0, 0, 0] * 255).round()
    assert torch.equal(first_pixels, torch.tensor([0.0, 28, 56, 84, 112]))
    # ground truth follows the same frames
    assert torch.equal(rollouts.states[1, :, 0], torch.arange(28.0, 58, dtype=torch.float64))
    assert torch.equal(rollouts.rewards[1], -torch.arange(29.0, 57))
    with pytest.raises(BagError, match="no episode .* has 28 transitions"):
        from_episodes([short], 16, ["b"], window=28)


def fake(episodes: int = 6, t: int = 6, seed: int = 0) -> Rollouts:
    g = torch.Generator().manual_seed(seed)
    frames = torch.rand(episodes, t + 2, 3, 16, 16, generator=g)
    actions = torch.rand(episodes, t, 1, generator=g) * 4 - 2
    rewards = -torch.rand(episodes, t, generator=g)
    states = torch.zeros(episodes, t + 2, 2, dtype=torch.float64)
    return Rollouts(frames, actions, rewards, states, ["standard"] * episodes, ["fake"])


CONFIG = training.TrainConfig(
    epochs=4,
    batch_transitions=18,
    validation_episodes=1,
    validation_evidence=3,
    validation_horizon=2,
    threads=1,
)


@pytest.fixture
def tiny_network():
    old = training.CONFIGS.copy()
    training.CONFIGS["fast"] = TINY
    yield
    training.CONFIGS.clear()
    training.CONFIGS.update(old)


class Killed(Exception):
    pass


def test_resumed_run_ends_with_the_uninterrupted_weights(tmp_path, tiny_network):
    rollouts = fake()
    fingerprint = {"data": "fake", "epochs": CONFIG.epochs}
    whole, logs_whole, _ = training.train(rollouts, CONFIG, log=lambda _: None)

    state = tmp_path / "train_state.pt"

    def kill_after_two(entry) -> None:
        if entry.epoch == 2:
            raise Killed  # the state of epoch 2 is on disk before progress is reported

    with pytest.raises(Killed):
        training.train(
            rollouts,
            CONFIG,
            kill_after_two,
            lambda _: None,
            state_path=state,
            fingerprint=fingerprint,
        )
    assert torch.load(state, weights_only=True)["epoch"] == 2
    resumed, logs, _ = training.train(
        rollouts,
        CONFIG,
        None,
        lambda _: None,
        state_path=state,
        resume=True,
        fingerprint=fingerprint,
    )
    assert [e.epoch for e in logs] == [1, 2, 3, 4]
    assert [e.loss for e in logs] == [e.loss for e in logs_whole]
    a, b = whole.state_dict(), resumed.state_dict()
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key

    with pytest.raises(training.ResumeError, match="another run"):
        training.train(
            rollouts, CONFIG, state_path=state, resume=True, fingerprint={"data": "other"}
        )
    state.write_bytes(b"not a state")
    with pytest.raises(training.ResumeError, match="damaged"):
        training.train(rollouts, CONFIG, state_path=state, resume=True, fingerprint=fingerprint)


def test_init_fine_tunes_from_the_given_weights(tiny_network):
    rollouts = fake()
    base, _, _ = training.train(rollouts, CONFIG, log=lambda _: None)
    one_epoch = training.TrainConfig(**{**CONFIG.__dict__, "epochs": 1, "seed": 5})
    tuned, logs, _ = training.train(rollouts, one_epoch, log=lambda _: None, init=base)
    fresh, fresh_logs, _ = training.train(rollouts, one_epoch, log=lambda _: None)
    # starting from the trained weights, the first epoch's loss is that of a trained model
    assert logs[0].loss < fresh_logs[0].loss
    drift = max(
        float((p - q).detach().abs().max())
        for p, q in zip(base.encoder.parameters(), tuned.encoder.parameters(), strict=True)
    )
    assert 0 < drift < 0.1  # moved, but stayed near the initial weights
    training.CONFIGS["fast"] = NetworkConfig("wider", 16, (8, 16), 3, (16, 8))
    with pytest.raises(ValueError, match="--init model has network"):
        training.train(rollouts, one_epoch, init=base)
