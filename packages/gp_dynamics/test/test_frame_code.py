"""The position-and-difference latent (``frame_code``): encoder, decoder, training terms."""

import dataclasses

import pytest
import torch
from gp_dynamics import training
from gp_dynamics.model import DLGPDModel, load_model
from latent_encoder.networks import Decoder, Encoder, NetworkConfig
from torch.nn import functional as F

FRAME = NetworkConfig("tiny", 16, (8, 8), 4, (8, 8), frame_code=2)


def test_the_latent_is_the_newer_code_and_its_change():
    torch.manual_seed(0)
    encoder, decoder = Encoder(FRAME), Decoder(FRAME)
    f1, f2 = torch.rand(5, 3, 16, 16), torch.rand(5, 3, 16, 16)
    mean, std = encoder(torch.cat([f1, f2], 1))
    c1, s1 = encoder.encode_frames(f1)
    c2, s2 = encoder.encode_frames(f2)
    torch.testing.assert_close(mean, torch.cat([c2, c2 - c1], 1))
    torch.testing.assert_close(std, torch.cat([s2, (s1**2 + s2**2).sqrt()], 1))
    # the decoder draws frame 1 from c1 = first half - second half, frame 2 from c2
    drawn = decoder(mean)
    torch.testing.assert_close(drawn[:, :3], decoder.decode_frames(c1))
    torch.testing.assert_close(drawn[:, 3:], decoder.decode_frames(c2))
    # swapping the frames flips the change and keeps the codes
    swapped, _ = encoder(torch.cat([f2, f1], 1))
    torch.testing.assert_close(swapped[:, 2:], -mean[:, 2:])


def test_frame_code_config_is_checked():
    with pytest.raises(ValueError, match="latent_dim 2M"):
        NetworkConfig("tiny", 16, (8, 8), 3, (8, 8), frame_code=2)
    with pytest.raises(ValueError, match="does not fit"):
        training.TrainConfig(frame_code=2, latent_dim=3)
    with pytest.raises(ValueError, match="motion_weight"):
        training.TrainConfig(frame_code=2, motion_weight=30)
    config = training.TrainConfig(frame_code=3)
    assert config.network_config().latent_dim == 6
    assert config.network_config().frame_code == 3


def test_frame_code_terms_equal_the_stacked_sums():
    """Encoding each frame once gives the reconstruction of every O' by the decoder of the
    whole latent (inner frames counted twice) and the entropy of both frames' codes."""
    torch.manual_seed(1)
    model = DLGPDModel(FRAME)
    obs_frames = torch.rand(3, 6, 3, 16, 16)  # 3 episodes, T + 2 = 6 frames
    obs = torch.cat([obs_frames[:, :-1], obs_frames[:, 1:]], 2)  # E x (T+1) x 6 x R x R
    torch.manual_seed(2)
    latent, reconstruction, entropy = training._frame_code_terms(model, obs, 0.0)
    e, t1 = obs.shape[:2]
    assert latent.shape == (e, t1, 4)
    # the shared frame's code is one sample: c(f_t) of latent t is c(f_t) of latent t - 1
    torch.testing.assert_close(latent[:, 1:, :2] - latent[:, 1:, 2:], latent[:, :-1, :2])
    logits = model.decoder(latent[:, 1:].reshape(-1, 4))
    target = obs[:, 1:].reshape(-1, 6, 16, 16)
    expected = F.binary_cross_entropy_with_logits(logits, target, reduction="sum") / (e * 4)
    torch.testing.assert_close(reconstruction, expected)
    (_, _), (s1, s2) = model.encoder.frame_codes(obs[:, 1:].reshape(-1, 6, 16, 16))
    torch.testing.assert_close(entropy, (s1.log().sum(-1) + s2.log().sum(-1)).mean())


def test_a_frame_code_model_trains_saves_and_loads(tmp_path):
    from test_gp import fake_rollouts

    rollouts = fake_rollouts()
    config = training.TrainConfig(
        epochs=8,
        batch_transitions=24,
        validation_episodes=1,
        validation_evidence=3,
        validation_horizon=3,
        threads=1,
        frame_code=2,
    )
    old = training.CONFIGS.copy()
    training.CONFIGS["fast"] = dataclasses.replace(FRAME, frame_code=0, latent_dim=3)
    try:
        model, logs, _ = training.train(rollouts, config)
    finally:
        training.CONFIGS.update(old)
    assert model.latent_dim == 4 and model.network.frame_code == 2
    assert logs[-1].reconstruction < logs[0].reconstruction
    model.save(tmp_path / "m", {})
    loaded = load_model(tmp_path / "m").model
    obs = rollouts.observations(0)[0]
    torch.testing.assert_close(loaded.encode_mean(obs), model.encode_mean(obs))
    # the latent_encoder node's loader gives the same latent
    from latent_encoder.checkpoint import load_encoder

    node_mean, _ = load_encoder(tmp_path / "m").encode(obs)
    torch.testing.assert_close(node_mean, model.encode_mean(obs))
