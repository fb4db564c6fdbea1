"""Training on episodes of any length (windows), fine-tuning and bit-exact resume."""

import numpy as np
import pytest
import torch
from gp_dynamics import fitness, training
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


SELECTING = training.TrainConfig(**{**CONFIG.__dict__, "select_every": 1, "select_from": 0.0})


def test_selection_keeps_the_best_validated_checkpoint_and_trains_as_without(tiny_network):
    rollouts = fake(episodes=8)
    plain, plain_logs, _ = training.train(rollouts, CONFIG, log=lambda _: None)
    chosen, logs, validation = training.train(rollouts, SELECTING, log=lambda _: None)
    # validating draws no random numbers: the run trains exactly as without selection
    assert [e.loss for e in logs] == [e.loss for e in plain_logs]
    picked = validation["selection"]
    scores = {c["epoch"]: c["margin"] for c in picked["checkpoints"]}
    assert sorted(scores) == [1, 2, 3, 4] and picked["from_epoch"] == 1
    epoch = picked["chosen_epoch"]
    assert epoch == min(scores, key=scores.get)  # the verdict's best margin
    for c in picked["checkpoints"]:  # margin: the worse of the two numbers over its limit
        limits = (fitness.MAX_LATENT_RMSE, fitness.MAX_IMAGE_MAE)
        expected = max(c["latent_rmse"] / limits[0], c["image_mae"] / limits[1])
        assert c["margin"] == pytest.approx(expected)
    # the returned weights are the chosen epoch's: their verdict-set numbers are that epoch's
    latent = next(c["latent_rmse"] for c in picked["checkpoints"] if c["epoch"] == epoch)
    assert validation["verdict_set"]["latent_rmse"][-1] == pytest.approx(latent, rel=1e-6)
    same = all(
        torch.equal(a, b)
        for a, b in zip(plain.state_dict().values(), chosen.state_dict().values(), strict=True)
    )
    assert same == (picked["chosen_epoch"] == 4)
    # three start points per held-out episode (first step, last with a full horizon, between)
    assert validation["start_steps"] == [0, 2, 4]  # 7 observations, horizon 2


def test_resume_keeps_the_selection(tmp_path, tiny_network):
    rollouts = fake(episodes=8)
    whole, _, whole_val = training.train(rollouts, SELECTING, log=lambda _: None)
    state = tmp_path / "train_state.pt"

    def kill_after_two(entry) -> None:
        if entry.epoch == 2:
            raise Killed

    with pytest.raises(Killed):
        training.train(rollouts, SELECTING, kill_after_two, lambda _: None, state_path=state)
    resumed, _, val = training.train(
        rollouts, SELECTING, None, lambda _: None, state_path=state, resume=True
    )
    assert val["selection"] == whole_val["selection"]
    for a, b in zip(whole.state_dict().values(), resumed.state_dict().values(), strict=True):
        assert torch.equal(a, b)


def test_learning_rate_schedule_and_selection_epochs():
    config = training.TrainConfig(epochs=11, learning_rate=1e-2, final_learning_rate=1e-3)
    rates = [config.learning_rate_at(e) for e in range(11)]
    assert rates[0] == pytest.approx(1e-2) and rates[-1] == pytest.approx(1e-3)
    assert rates[5] == pytest.approx(5.5e-3)  # half way down the half cosine
    assert all(a > b for a, b in zip(rates[:-1], rates[1:], strict=True))
    assert training.TrainConfig(epochs=5).learning_rate_at(3) == 3e-3  # constant by default
    every = training.TrainConfig(epochs=250, select_every=10, select_from=0.4)
    assert [e for e in range(1, 251) if every.selects_at(e)] == list(range(100, 251, 10))
    odd = training.TrainConfig(epochs=25, select_every=10, select_from=0.5)
    assert [e for e in range(1, 26) if odd.selects_at(e)] == [20, 25]  # the last epoch too
    assert not any(training.TrainConfig(epochs=5).selects_at(e) for e in range(1, 6))
    ramp = training.TrainConfig(transition_weight=20.0, transition_warmup=4)
    assert [ramp.transition_weight_at(e) for e in range(6)] == [5.0, 10.0, 15.0, 20.0, 20.0, 20.0]
    assert training.TrainConfig().transition_weight_at(0) == 20.0  # full weight by default
    decay = training.TrainConfig(epochs=11, transition_weight=20.0, final_transition_weight=2.0)
    weights = [decay.transition_weight_at(e) for e in range(11)]
    assert weights[0] == pytest.approx(20.0) and weights[-1] == pytest.approx(2.0)
    assert weights[5] == pytest.approx(11.0)  # half way down the half cosine
    for bad in (
        {"final_learning_rate": 0.0},
        {"select_every": -1},
        {"select_from": 1.5},
        {"transition_warmup": -1},
        {"latent_dim": -1},
        {"transition_weight": 0.0},
        {"final_transition_weight": -1.0},
        {"multistep_weight": -1.0},
        {"multistep_horizon": 0},
        {"sample_noise": 1.0},
    ):
        with pytest.raises(ValueError):
            training.TrainConfig(**bad)


def test_the_transition_warmup_weights_the_gp_term_of_the_early_epochs(tiny_network):
    rollouts = fake()
    _, plain, _ = training.train(rollouts, CONFIG, log=lambda _: None)
    one = training.TrainConfig(**{**CONFIG.__dict__, "transition_warmup": 1})
    _, same, _ = training.train(rollouts, one, log=lambda _: None)
    assert [e.loss for e in same] == [e.loss for e in plain]  # a one-epoch ramp is no ramp
    ramp = training.TrainConfig(**{**CONFIG.__dict__, "transition_warmup": 3})
    _, ramped, _ = training.train(rollouts, ramp, log=lambda _: None)
    assert ramped[0].loss != plain[0].loss and ramped[-1].loss != plain[-1].loss


def test_a_latent_size_other_than_the_networks(tiny_network):
    wide = training.TrainConfig(**{**CONFIG.__dict__, "latent_dim": 5})
    assert wide.network_config().latent_dim == 5 and CONFIG.network_config().latent_dim == 3
    model, _, validation = training.train(fake(), wide, log=lambda _: None)
    assert model.latent_dim == 5
    assert model.transition_hyper().lengthscale.shape == (5, 5 + 1)  # G x (latent + action)
    assert len(validation["latent_rmse"]) == CONFIG.validation_horizon
    assert all(np.isfinite(validation["latent_rmse"]))


def test_candidates_continue_the_best_initialisation(tiny_network):
    rollouts = fake(episodes=8)
    plain, plain_logs, _ = training.train(rollouts, CONFIG, log=lambda _: None)
    config = training.TrainConfig(**{**CONFIG.__dict__, "candidates": 3, "candidate_epochs": 2})
    said = []
    model, logs, validation = training.train(rollouts, config, log=said.append)
    seeds = [c["seed"] for c in validation["candidates"]]
    assert seeds == [0, 1000, 2000] and all(c["epochs"] == 2 for c in validation["candidates"])
    scores = [c["margin"] for c in validation["candidates"]]
    kept = scores.index(min(scores))
    assert f"kept candidate {kept + 1}" in " ".join(said)
    assert [e.epoch for e in logs] == [1, 2, 3, 4]
    same = all(
        torch.equal(a, b)
        for a, b in zip(plain.state_dict().values(), model.state_dict().values(), strict=True)
    )
    # candidate 0 is the run without candidates: kept, it ends with the same weights
    assert same == (kept == 0)
    if kept == 0:
        assert [e.loss for e in logs] == [e.loss for e in plain_logs]
    with pytest.raises(ValueError, match="candidates"):
        training.TrainConfig(candidates=0)


def test_the_sample_noise_floor_is_relative_to_the_batch_spread():
    torch.manual_seed(0)
    mean = torch.randn(4000, 3) * torch.tensor([1.0, 10.0, 0.1])
    tiny = torch.full_like(mean, 0.01)
    noise = training.reparametrised_sample(mean, tiny, 0.05) - mean
    expected = 0.05 * mean.std(0)  # 0.05, 0.5, 0.01 (the encoder's 0.01 wins there)
    expected = torch.maximum(expected, torch.tensor(0.01))
    assert torch.allclose(noise.std(0), expected, rtol=0.06)
    plain = training.reparametrised_sample(mean, tiny) - mean  # off: the encoder's sigma
    assert torch.allclose(plain.std(0), torch.full((3,), 0.01), rtol=0.06)


def test_motion_weights_raise_only_the_pixels_that_changed_between_the_frames():
    obs = torch.zeros(2, 6, 4, 4)
    obs[0, 3:, 1, 2] = 1.0  # a pixel lit in the second frame only (all colour channels)
    obs[1, 0, 0, 0] = 0.6  # one colour channel dimmed between the frames: |change| 0.6 / 3
    obs[1, 3, 0, 0] = 0.0
    weights = training.motion_weights(obs, 10.0).clone()
    assert weights.shape == obs.shape
    assert torch.allclose(weights[0, :, 1, 2], torch.full((6,), 11.0))  # both frames' channels
    assert torch.allclose(weights[1, :, 0, 0], torch.full((6,), 3.0))
    weights[0, :, 1, 2] = 1.0
    weights[1, :, 0, 0] = 1.0
    assert torch.equal(weights, torch.ones_like(obs))  # everything else: plain BCE
    with pytest.raises(ValueError, match="motion_weight"):
        training.TrainConfig(motion_weight=-1.0)


def test_initial_std_starts_every_input_at_the_same_encoder_sigma():
    config = training.TrainConfig(initial_std=0.02)

    class Data:
        rewards = torch.linspace(-5.0, 0.0, 56).reshape(2, 28)

    model = training._fresh_model(config.network_config(), 1, Data, 28, config, None)
    _, std = model.encoder(torch.rand(7, 6, 32, 32))
    assert torch.allclose(std, torch.full_like(std, 0.02), atol=1e-6)
    plain = training._fresh_model(
        config.network_config(), 1, Data, 28, training.TrainConfig(), None
    )
    assert plain.encoder(torch.rand(7, 6, 32, 32))[1].mean() > 0.5  # the paper's: about 1
    with pytest.raises(ValueError, match="initial_std"):
        training.TrainConfig(initial_std=0.01)


def test_candidates_can_be_ranked_by_their_training_loss(tiny_network):
    rollouts = fake(episodes=8)
    config = training.TrainConfig(
        **{**CONFIG.__dict__, "candidates": 3, "candidate_epochs": 2, "candidate_score": "loss"}
    )
    said = []
    _, logs, validation = training.train(rollouts, config, log=said.append)
    losses = [c["loss"] for c in validation["candidates"]]
    kept = losses.index(min(losses))
    assert f"kept candidate {kept + 1}" in " ".join(said)
    # the kept candidate's own first epochs are the run's log
    assert logs[1].loss == losses[kept]
    with pytest.raises(ValueError, match="candidate_score"):
        training.TrainConfig(candidate_score="best")


def test_plateau_check_compares_the_lows_of_two_windows():
    # a run that left its plateau (250) by epoch 70, and one that never did
    left = [600.0] * 15 + [250.0] * 30 + [220.0] * 10 + [180.0] * 15
    stayed = [600.0] * 15 + [250.0] * 45 + [244.0] * 10
    check = training.plateau_stuck(left, 70, 0.1)
    assert check["half_way_epoch"] == 35 and check["half_way_reconstruction"] == 250.0
    assert check["reconstruction"] == 180.0 and check["ratio"] == pytest.approx(0.72)
    assert not check["stuck"]
    assert training.plateau_stuck(stayed, 70, 0.1)["stuck"]
    assert not training.plateau_stuck(stayed, 70, 0.02)["stuck"]  # a 2.4 % fall is enough
    # only the window lows count: one noisy epoch does not decide it
    assert not training.plateau_stuck(left[:65] + [400.0] + left[66:], 70, 0.1)["stuck"]
    with pytest.raises(ValueError, match="needs"):
        training.plateau_stuck(left[:60], 70, 0.1)
    with pytest.raises(ValueError, match="plateau_check must be 0"):
        training.TrainConfig(epochs=100, plateau_check=5)
    with pytest.raises(ValueError, match="plateau_check must be 0"):
        training.TrainConfig(epochs=100, plateau_check=101)
    with pytest.raises(ValueError, match="plateau_drop"):
        training.TrainConfig(plateau_check=70, plateau_drop=1.0)


def test_a_run_stuck_at_the_plateau_check_stops_unfit_and_resumes_stopped(tmp_path, tiny_network):
    rollouts = fake(episodes=8)
    # no run falls by 99 % between epochs 5 and 10: this one stops after epoch 10 of 14
    stuck = training.TrainConfig(
        **{**CONFIG.__dict__, "epochs": 14, "plateau_check": 10, "plateau_drop": 0.99}
    )
    lines = []
    model, logs, validation = training.train(rollouts, stuck, log=lines.append)
    assert [e.epoch for e in logs] == list(range(1, 11))
    check = validation["plateau_check"]
    assert check["stuck"] and check["epoch"] == 10 and check["half_way_epoch"] == 5
    assert check["ratio"] == pytest.approx(
        min(e.reconstruction for e in logs[5:]) / min(e.reconstruction for e in logs[:5])
    )
    assert any("stuck on a plateau, the run stops here" in line for line in lines)
    judged = fitness.verdict(validation)
    assert not judged.fit and judged.reasons[0].startswith("training stopped after epoch 10")
    assert "--retries" in judged.reasons[0]
    # a check that passes changes nothing: the run trains every epoch as without it
    passing = training.TrainConfig(**{**stuck.__dict__, "plateau_drop": 1e-9, "epochs": 12})
    plain = training.TrainConfig(**{**CONFIG.__dict__, "epochs": 12})
    _, passed_logs, passed = training.train(rollouts, passing, log=lambda _: None)
    _, plain_logs, _ = training.train(rollouts, plain, log=lambda _: None)
    assert not passed["plateau_check"]["stuck"]
    assert [e.loss for e in passed_logs] == [e.loss for e in plain_logs]
    # a stopped run killed before its model was saved resumes as stopped: no more epochs
    state = tmp_path / "train_state.pt"

    def kill_at_ten(entry) -> None:
        if entry.epoch == 10:
            raise Killed

    with pytest.raises(Killed):
        training.train(rollouts, stuck, kill_at_ten, lambda _: None, state_path=state)
    resumed, resumed_logs, again = training.train(
        rollouts, stuck, None, lambda _: None, state_path=state, resume=True
    )
    assert len(resumed_logs) == 10 and again["plateau_check"] == check
    for a, b in zip(model.state_dict().values(), resumed.state_dict().values(), strict=True):
        assert torch.equal(a, b)
