"""gp_dynamics core: posterior vs a numpy reference, gpytorch agreement, checkpoints, training."""

import json
import subprocess
import sys

import gpytorch
import numpy as np
import pytest
import torch
from gp_dynamics.gps import TransitionGP, enforce_noise_floor, snr_penalty
from gp_dynamics.model import CheckpointError, DLGPDModel, Dynamics, load_model
from gp_dynamics.posterior import MEAN_CONSTANT, MEAN_IDENTITY, GPHyper, GPPosterior
from latent_encoder.networks import NetworkConfig

TINY = NetworkConfig("tiny", 16, (8, 8), 3, (8, 8))


def numpy_posterior(ls, os_, noise, x, y, xq, prior):
    """Textbook GP regression (Rasmussen & Williams eq. 2.25/2.26) in numpy, one GP."""

    def k(a, b):
        d = ((a[:, None, :] - b[None, :, :]) / ls) ** 2
        return os_ * np.exp(-0.5 * d.sum(-1))

    kxx = k(x, x) + noise * np.eye(len(x))
    kqx = k(xq, x)
    mean = prior(xq) + kqx @ np.linalg.solve(kxx, y - prior(x))
    var = os_ - np.einsum("ij,ji->i", kqx, np.linalg.solve(kxx, kqx.T))
    return mean, var


def test_posterior_matches_numpy_reference():
    rng = np.random.default_rng(0)
    x, xq = rng.normal(size=(40, 4)), rng.normal(size=(25, 4))
    y = np.stack([np.sin(x[:, 0]) + x[:, g] for g in range(3)])
    hyper = GPHyper(
        torch.tensor(rng.uniform(0.5, 2.0, (3, 4))),
        torch.tensor([1.0, 0.5, 2.0]),
        torch.tensor([0.1, 0.05, 0.2]),
        MEAN_IDENTITY,
    )
    post = GPPosterior(hyper, torch.tensor(x), torch.tensor(y))
    mean, var = post.mean_and_variance(torch.tensor(xq))
    for g in range(3):
        ref_mean, ref_var = numpy_posterior(
            hyper.lengthscale[g].numpy(),
            float(hyper.outputscale[g]),
            float(hyper.noise[g]),
            x,
            y[g],
            xq,
            lambda z, g=g: z[:, g],
        )
        np.testing.assert_allclose(mean[g].numpy(), ref_mean, atol=1e-5)
        np.testing.assert_allclose(var[g].numpy(), ref_var, atol=1e-5)
        np.testing.assert_allclose(post.mean(torch.tensor(xq))[g].numpy(), ref_mean, atol=1e-5)
    constant = GPHyper(
        hyper.lengthscale[:1],
        hyper.outputscale[:1],
        hyper.noise[:1],
        MEAN_CONSTANT,
        torch.tensor([-5.0]),
    )
    post = GPPosterior(constant, torch.tensor(x), torch.tensor(y[:1]))
    ref, _ = numpy_posterior(
        hyper.lengthscale[0].numpy(), 1.0, 0.1, x, y[0], xq, lambda z: np.full(len(z), -5.0)
    )
    np.testing.assert_allclose(post.mean(torch.tensor(xq))[0].numpy(), ref, atol=1e-5)


def test_posterior_agrees_with_gpytorch_and_jacobian_is_exact():
    torch.manual_seed(1)
    gp = TransitionGP(3, 1).double()
    with torch.no_grad():
        gp.covar_module.base_kernel.lengthscale = torch.rand(3, 1, 4).double() + 0.5
    x = torch.randn(30, 4, dtype=torch.float64)
    y = torch.randn(3, 30, dtype=torch.float64)
    gp.set_train_data(gp.batched_inputs(x), y, strict=False)
    gp.eval()
    xq = torch.randn(7, 4, dtype=torch.float64)
    with torch.no_grad(), gpytorch.settings.fast_computations(False, False, False):
        ref = gp(gp.batched_inputs(xq)).mean
    from gp_dynamics.gps import hyperparameters

    post = GPPosterior(GPHyper(**hyperparameters(gp), mean=MEAN_IDENTITY), x, y)
    torch.testing.assert_close(post.mean(xq), ref, atol=1e-5, rtol=1e-5)
    jac = post.jacobian_mean(xq)
    numeric = torch.autograd.functional.jacobian(lambda z: post.mean(z[None])[:, 0], xq[0])
    torch.testing.assert_close(jac[:, 0], numeric, atol=1e-6, rtol=1e-6)


def test_noise_floor_and_snr_penalty():
    gp = TransitionGP(3, 1)
    gp.likelihood.noise = 1e-6
    enforce_noise_floor(gp)
    assert torch.all(gp.likelihood.noise >= 1e-3 * gp.covar_module.outputscale - 1e-9)
    gp.likelihood.noise = gp.covar_module.outputscale.detach()[:, None]
    assert float(snr_penalty(gp)) == pytest.approx(0.0, abs=1e-9)
    gp.likelihood.noise = 1e-4 * gp.covar_module.outputscale.detach()[:, None]
    assert float(snr_penalty(gp)) == pytest.approx(3 * 2.0**8, rel=1e-4)  # SNR 100 -> (2)^8


def fake_rollouts(episodes=6, steps=8, resolution=16, seed=0):
    from gp_dynamics.data import Rollouts

    g = torch.Generator().manual_seed(seed)
    frames = torch.zeros(episodes, steps + 2, 3, resolution, resolution)
    angles = torch.rand(episodes, 1, generator=g) * 6.28 + 0.3 * torch.arange(steps + 2)
    cols = ((torch.sin(angles) + 1) * (resolution - 1) / 2).long()
    for e in range(episodes):
        for t in range(steps + 2):
            frames[e, t, 0, :, cols[e, t]] = 1.0  # a vertical red line moving sideways
    actions = torch.rand(episodes, steps, 1, generator=g) * 4 - 2
    rewards = -torch.cos(angles[:, 1:-1]) - 1
    states = torch.stack([angles, torch.zeros_like(angles)], -1).double()
    return Rollouts(frames, actions, rewards, states, ["standard"] * episodes, ["fake"])


def test_training_runs_and_lowers_the_loss():
    from gp_dynamics import training

    rollouts = fake_rollouts()
    config = training.TrainConfig(
        epochs=15,
        batch_transitions=24,
        validation_episodes=1,
        validation_evidence=3,
        validation_horizon=3,
        threads=1,
    )
    old = training.CONFIGS.copy()
    training.CONFIGS["fast"] = TINY
    try:
        model, logs, validation = training.train(rollouts, config)
    finally:
        training.CONFIGS.update(old)
    assert logs[-1].loss < logs[0].loss
    assert logs[-1].reconstruction < logs[0].reconstruction
    assert validation["horizon"] == 3 and len(validation["latent_rmse"]) == 3
    assert set(validation["state_r2"]) == {"cos", "sin", "theta_dot"}
    assert torch.all(model.latent_std > 0)


def test_save_load_predicts_identically_and_rejects_bad_checkpoints(tmp_path):
    from gp_dynamics.evidence import build_evidence

    torch.manual_seed(0)
    model = DLGPDModel(TINY)
    model.latent_mean.copy_(torch.tensor([0.1, -0.2, 0.3]))
    model.latent_std.copy_(torch.tensor([1.5, 0.5, 2.0]))
    model.eval()
    rollouts = fake_rollouts()
    checkpoint = model.save(tmp_path / "m", {"note": "test"})
    loaded = load_model(tmp_path / "m")
    assert loaded.checkpoint_id == checkpoint
    ev_a = build_evidence(model, rollouts)
    ev_b = build_evidence(loaded.model, rollouts)
    assert ev_a.evidence_id == ev_b.evidence_id
    s = torch.randn(5, 3)
    a = torch.randn(5, 1)
    da, db = Dynamics(model, ev_a), Dynamics(loaded.model, ev_b)
    torch.testing.assert_close(da.step(s, a), db.step(s, a), atol=0, rtol=0)
    torch.testing.assert_close(da.reward_of(s, a), db.reward_of(s, a), atol=0, rtol=0)
    record = json.loads((tmp_path / "m" / "model.json").read_text())
    assert record["normalisation"]["std"] == pytest.approx([1.5, 0.5, 2.0])

    weights = tmp_path / "m" / "model.safetensors"
    data = bytearray(weights.read_bytes())
    data[-10] ^= 0xFF
    weights.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="corrupted or was replaced"):
        load_model(tmp_path / "m")
    with pytest.raises(CheckpointError, match="missing"):
        load_model(tmp_path / "nothing")
    other = DLGPDModel(NetworkConfig("tiny", 16, (8, 8), 2, (8, 8)))
    other.save(tmp_path / "o", {})
    record = json.loads((tmp_path / "o" / "model.json").read_text())
    record["network"]["latent_dim"] = 3
    (tmp_path / "o" / "model.json").write_text(json.dumps(record))
    with pytest.raises(CheckpointError, match="does not fit"):
        load_model(tmp_path / "o")


def test_core_imports_no_ros():
    code = (
        "import sys, gp_dynamics.training, gp_dynamics.model, gp_dynamics.objective; "
        "assert 'rclpy' not in sys.modules"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_multistep_loss_is_the_held_out_gp_prediction_error():
    from gp_dynamics.training import multistep_loss

    torch.manual_seed(3)
    gp = TransitionGP(3, 1).double()
    gp.likelihood.noise = 1e-4
    actions = torch.rand(6, 8, 1, dtype=torch.float64) * 4 - 2
    walk = torch.randn(6, 9, 3, dtype=torch.float64).cumsum(1) * 0.3
    latent = walk.clone().requires_grad_(True)
    # horizon 1 is the mean squared error of gpytorch's posterior mean, conditioned on the
    # first half of the episodes, on every transition of the second half
    loss = multistep_loss(gp, latent, actions, horizon=1)
    x = torch.cat([walk[:3, :-1].reshape(-1, 3), actions[:3].reshape(-1, 1)], 1)
    gp.eval()
    gp.set_train_data(gp.batched_inputs(x), walk[:3, 1:].reshape(-1, 3).T, strict=False)
    xq = torch.cat([walk[3:, :-1].reshape(-1, 3), actions[3:].reshape(-1, 1)], 1)
    with torch.no_grad(), gpytorch.settings.fast_computations(False, False, False):
        predicted = gp(gp.batched_inputs(xq)).mean.T
    reference = (predicted - walk[3:, 1:].reshape(-1, 3)).pow(2).mean()
    assert float(loss.detach()) == pytest.approx(float(reference), rel=1e-4)
    loss.backward()  # differentiable in the latents of both halves
    assert latent.grad[:3].abs().sum() > 0 and latent.grad[3:].abs().sum() > 0
    gp.train()
    # episodes the GP has seen exactly are predicted along the whole horizon, drift-free;
    # unrelated ones are not, and the horizon is capped at the episode length
    seen = torch.cat([walk[:3], walk[:3]])
    seen_actions = torch.cat([actions[:3], actions[:3]])
    assert float(multistep_loss(gp, seen, seen_actions, horizon=8)) < 1e-4
    assert float(multistep_loss(gp, walk, actions, horizon=8)) > 0.05
    assert float(multistep_loss(gp, walk, actions, horizon=50)) == pytest.approx(
        float(multistep_loss(gp, walk, actions, horizon=8))
    )


@pytest.mark.parametrize("frame_code", [0, 2])
def test_predicted_frames_scores_each_prediction_against_the_observation_it_predicts(frame_code):
    import dataclasses

    import torch.nn.functional as F
    from gp_dynamics.training import batch_loss, predicted_frames

    torch.manual_seed(5)
    network = dataclasses.replace(TINY, frame_code=frame_code, latent_dim=2 * frame_code or 3)
    model = DLGPDModel(network, 1)
    with torch.no_grad():  # sharper logits, so a misaligned target costs visibly more
        for p in model.decoder.parameters():
            p.mul_(4.0)
    obs = fake_rollouts(episodes=5, steps=6).observations(slice(None))  # 5 x 7 x 6 x 16 x 16
    e, t1, d, horizon = 5, 7, model.latent_dim, 3
    starts = t1 - horizon
    predicted = [torch.randn((e - e // 2) * starts, d) for _ in range(horizon)]
    got = predicted_frames(model, predicted, obs)

    # one prediction at a time: horizon h's row q * starts + j predicts episode e//2 + q at
    # step j + h + 1 (stacked: the whole observation; frame code: the newer frame from the code)
    def reference(offset):
        total = 0.0
        for h in range(horizon):
            for q in range(e - e // 2):
                for j in range(starts):
                    state = predicted[h][q * starts + j][None]
                    target = obs[e // 2 + q, j + h + offset][None]
                    if frame_code:
                        logits, target = model.decoder.decode_frames(state[:, :2]), target[:, 3:]
                    else:
                        logits = model.decoder(state)
                    bce = F.binary_cross_entropy_with_logits(logits, target, reduction="sum")
                    total += float(bce)
        return total / ((e - e // 2) * starts) / horizon

    aligned, one_early = reference(1), reference(0)
    assert float(got) == pytest.approx(aligned, rel=1e-5)
    assert abs(float(got) - aligned) < abs(float(got) - one_early) / 10
    # in the batch loss the term is reported, weighted, and reaches the encoder
    actions = torch.rand(e, t1 - 1, 1) * 4 - 2
    rewards = torch.rand(e, t1 - 1)
    torch.manual_seed(7)  # the same latent samples in both
    off, terms_off = batch_loss(model, obs, actions, rewards, multistep_horizon=horizon)
    model.zero_grad()
    torch.manual_seed(7)
    on, terms = batch_loss(
        model, obs, actions, rewards, multistep_horizon=horizon, predict_weight=2.0
    )
    assert terms_off["predict"] == 0.0 and terms["predict"] > 0
    assert float(on - off) == pytest.approx(2.0 * terms["predict"], rel=1e-4)
    on.backward()
    assert sum(p.grad.abs().sum() for p in model.encoder.parameters() if p.grad is not None) > 0
