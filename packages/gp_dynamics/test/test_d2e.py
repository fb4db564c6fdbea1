"""The D2E world model: chunks with their RGP history, a tiny joint run that learns, and control
on it (the lag-stacked state of a stream, replay start states, CEM's objective)."""

import numpy as np
import pytest
import torch
from gp_dynamics import d2e
from gp_dynamics.d2e_control import LaggedState, encoded_states, rollout_objective
from gp_dynamics.data import from_episodes
from gp_dynamics.rgp import RGPConfig, RGPMean, lagged_inputs, pad_history
from latent_encoder.igmm import IGMMConfig
from latent_encoder.networks import NetworkConfig

from recording.dataset import Episode

TINY = NetworkConfig("tiny", 16, (8, 8), 3, (8, 8))


def moving_dot(transitions: int, seed: int) -> Episode:
    """A dot moving along a row with random pushes: learnable frames and dynamics."""
    rng = np.random.default_rng(seed)
    n = transitions + 2
    actions = rng.uniform(-1, 1, n - 1)
    x = np.zeros(n)
    x[0] = rng.uniform(3, 12)
    for t in range(n - 1):
        x[t + 1] = np.clip(x[t] + actions[t], 1, 14)
    frames = np.full((n, 16, 16, 3), 255, dtype=np.uint8)
    for t in range(n):
        c = int(round(x[t]))
        frames[t, 6:10, c - 1 : c + 2] = 0
    return Episode(
        bag="b",
        episode=seed,
        task="pendulum",
        variant="standard",
        frames=frames,
        actions=actions[1:, None],
        rewards=-np.abs(x[1:-1] - 8) / 8,
        states=np.stack([x, np.zeros(n)], 1),
        stamps=np.arange(n),
        first_action=actions[:1],
    )


@pytest.fixture(scope="module")
def rollouts():
    return from_episodes([moving_dot(12, s) for s in range(16)], 16, ["b"], window=12)


def test_chunks_carry_their_history_and_zero_it_before_the_episode(rollouts):
    g = torch.Generator().manual_seed(0)
    batch = d2e.sample_chunks(rollouts, chunk=5, count=200, lag=2, generator=g)
    assert batch.obs.shape == (200, 1 + 5 + 1, 6, 16, 16)
    assert batch.actions.shape == (200, 1 + 5, 1) and batch.rewards.shape == (200, 5)
    starts = (~batch.real).sum(1)
    assert set(starts.tolist()) <= {0, 1} and 0 < int(starts.sum()) < 200  # some at step 0
    # before the episode: no action; the padded observation repeats step 0's
    assert torch.all(batch.actions[starts == 1, 0] == 0)
    torch.testing.assert_close(batch.obs[starts == 1, 0], batch.obs[starts == 1, 1])
    with pytest.raises(ValueError, match="do not fit"):
        d2e.sample_chunks(rollouts, chunk=13, count=2, lag=2, generator=g)


def test_mixed_chunks_take_their_share_from_the_collected_episodes(rollouts):
    """The D2E loop's share: round(share x count) chunks from the collected episodes (told
    apart here by their frames: the collected dot is black on black), the rest from the
    replay; share 0 or no collected episodes draw exactly as ``sample_chunks``."""
    dark = from_episodes([moving_dot(12, 99)], 16, ["loop"], window=12)
    dark.frames.zero_()
    g = torch.Generator().manual_seed(0)
    batch = d2e.sample_mixed(rollouts, dark, 0.3, 5, 50, 2, g)
    from_dark = batch.obs.flatten(1).amax(1) == 0
    assert batch.obs.shape[0] == 50 and int(from_dark.sum()) == 15
    assert not from_dark[:35].any()  # the replay's first, then the collected ones
    for collected, share in ((dark, 0.0), (None, 0.5)):
        a = d2e.sample_mixed(
            rollouts, collected, share, 5, 20, 2, torch.Generator().manual_seed(1)
        )
        b = d2e.sample_chunks(rollouts, 5, 20, 2, torch.Generator().manual_seed(1))
        torch.testing.assert_close(a.obs, b.obs)
        torch.testing.assert_close(a.actions, b.actions)
    everything = d2e.sample_mixed(rollouts, dark, 1.0, 5, 8, 2, g)
    assert (everything.obs.flatten(1).amax(1) == 0).all()
    with pytest.raises(ValueError, match="share"):
        d2e.sample_mixed(rollouts, dark, 1.5, 5, 8, 2, g)


@pytest.mark.parametrize("prior", ["igmm", "gaussian"])
def test_a_tiny_joint_run_lowers_its_loss(rollouts, prior):
    torch.manual_seed(0)
    config = d2e.D2EConfig(
        prior=prior,
        igmm=IGMMConfig(components=5, style_dim=2),
        rgp=RGPConfig(inducing=16),
        chunk=5,
        chunks=16,
        learning_rate=3e-3,
    )
    model = d2e.D2EModel(TINY, 1, config)
    g = torch.Generator().manual_seed(1)
    d2e.initialise_inducing(model, rollouts, g)
    opt = d2e.optimiser(model)
    logs = [d2e.update(model, opt, rollouts, g) for _ in range(60)]
    first = np.mean([p["loss"] for p in logs[:5]])
    last = np.mean([p["loss"] for p in logs[-5:]])
    assert last < first - 0.1 * abs(first), (first, last)
    assert np.mean([p["reconstruction"] for p in logs[-5:]]) < np.mean(
        [p["reconstruction"] for p in logs[:5]]
    )
    if prior == "igmm":
        assert 1 <= logs[-1]["used_components"] <= 5
    assert all(np.isfinite(p["loss"]) for p in logs)


def test_initial_std_and_motion_weight_act_on_the_vae_terms(rollouts):
    obs = rollouts.observations(slice(0, 2)).reshape(-1, 6, 16, 16)
    plain = d2e.D2EModel(TINY, 1, d2e.D2EConfig(prior="gaussian"))
    started = d2e.D2EModel(TINY, 1, d2e.D2EConfig(prior="gaussian", initial_std=0.05))
    with torch.no_grad():
        _, std = started.encoder.heads(started.encoder.features(obs))
        _, plain_std = plain.encoder.heads(plain.encoder.features(obs))
    torch.testing.assert_close(std, torch.full_like(std, 0.05))
    assert float(plain_std.min()) > 0.3  # the network's own start: sigma about 1
    # the moving dot's pixels weigh W + 1 times: reconstruction grows, the sample stays the same
    weighted = d2e.D2EModel(TINY, 1, d2e.D2EConfig(prior="gaussian", motion_weight=30.0))
    weighted.load_state_dict(plain.state_dict())
    with torch.no_grad():
        a = plain.vae_terms(obs, torch.Generator().manual_seed(0))
        b = weighted.vae_terms(obs, torch.Generator().manual_seed(0))
    torch.testing.assert_close(a["z"], b["z"])
    moved = (obs[:, 3:] != obs[:, :3]).flatten(1).any(1)
    assert 0 < int(moved.sum()) < len(moved)
    assert torch.all(b["reconstruction"][moved] > 1.5 * a["reconstruction"][moved])
    torch.testing.assert_close(b["reconstruction"][~moved], a["reconstruction"][~moved])
    with pytest.raises(ValueError, match="initial_std"):
        d2e.D2EConfig(initial_std=0.01)
    with pytest.raises(ValueError, match="motion_weight"):
        d2e.D2EConfig(motion_weight=-1.0)


def test_the_open_loop_term_rolls_the_rgp_from_the_true_history(rollouts):
    torch.manual_seed(0)
    for lag in (1, 2, 3):
        config = d2e.D2EConfig(prior="gaussian", rgp=RGPConfig(inducing=8, lag=lag), chunk=5)
        model = d2e.D2EModel(TINY, 1, config)
        g = torch.Generator().manual_seed(2)
        d2e.initialise_inducing(model, rollouts, g)
        batch = d2e.sample_chunks(rollouts, 5, 6, lag, g)
        b, n = batch.obs.shape[:2]
        with torch.no_grad():
            z = model.encoder(batch.obs.reshape(b * n, 6, 16, 16))[0].reshape(b, n, -1)
            z = batch.fill_history(z)
            spread = z[:, lag - 1 :].reshape(-1, 3).std(0)
            r_spread = batch.rewards.std()
            # horizon 1 is the one-step error of the ELBOs' own rows
            rows = lagged_inputs(z, batch.actions, lag)
            step, reward = model.dynamics.predict(rows.reshape(-1, rows.shape[-1]))
            one = ((step.reshape(b, -1, 3) + z[:, lag - 1 : -1] - z[:, lag:]) / spread) ** 2
            r_one = ((reward.reshape(b, -1) - batch.rewards) / r_spread) ** 2
            latent, rewarded = d2e.open_loop_error(
                model.dynamics, z, batch.actions, batch.rewards, 1
            )
            torch.testing.assert_close(latent, one.mean())
            torch.testing.assert_close(rewarded, r_one.mean())
            # horizon 5 from the chunk's first step: the RGP's own step, five times
            state = rows[:, 0, : model.dynamics.state_dim]
            errors, r_errors = [], []
            for h in range(5):
                state, reward = model.dynamics.step(state, rows[:, h, -1:])
                errors.append((((state[:, :3] - z[:, lag + h]) / spread) ** 2).mean())
                r_errors.append((((reward - batch.rewards[:, h]) / r_spread) ** 2).mean())
            latent, rewarded = d2e.open_loop_error(
                model.dynamics, z, batch.actions, batch.rewards, 5
            )
            torch.testing.assert_close(latent, torch.stack(errors).mean())
            torch.testing.assert_close(rewarded, torch.stack(r_errors).mean())
    # it trains the encoder and the GPs: gradients reach both
    z = model.encoder(batch.obs.reshape(b * n, 6, 16, 16))[0].reshape(b, n, -1)
    latent, rewarded = d2e.open_loop_error(
        model.dynamics, batch.fill_history(z), batch.actions, batch.rewards, 3
    )
    (latent + rewarded).backward()
    transition = model.dynamics.transition.variational_strategy.base_variational_strategy
    reward_gp = model.dynamics.reward.variational_strategy
    for param in (
        next(model.encoder.parameters()),
        transition._variational_distribution.variational_mean,
        transition.inducing_points,
        model.dynamics.transition.covar_module.base_kernel.raw_lengthscale,
        reward_gp._variational_distribution.variational_mean,
    ):
        assert param.grad is not None and float(param.grad.abs().max()) > 0
    with pytest.raises(ValueError, match="multistep_horizon"):
        d2e.D2EConfig(chunk=5, multistep_horizon=6)
    with pytest.raises(ValueError, match="multistep_weight"):
        d2e.D2EConfig(multistep_weight=-1.0)


def test_validation_rolls_from_every_step_of_the_held_out_episodes(rollouts):
    torch.manual_seed(0)
    config = d2e.D2EConfig(prior="gaussian", rgp=RGPConfig(inducing=8, lag=2), chunk=5)
    model = d2e.D2EModel(TINY, 1, config)
    d2e._identity_normalisation(model)
    d2e.initialise_inducing(model, rollouts, torch.Generator().manual_seed(2))
    one, ten = d2e.validate(model, rollouts, horizon=1), d2e.validate(model, rollouts, horizon=10)
    assert (one["starts"], ten["starts"]) == (12, 3) and len(ten["latent_rmse"]) == 10
    # horizon 1 from every step is the one-step error on the whole episodes' ELBO rows
    with torch.no_grad():
        obs = rollouts.observations(slice(None))
        e, t1 = obs.shape[:2]
        z = model.encoder(obs.reshape(e * t1, 6, 16, 16))[0].reshape(e, t1, -1)
        spread = z.reshape(-1, 3).std(0)
        zp, ap = pad_history(z, rollouts.actions.float(), 2)
        step, reward = model.dynamics.predict(lagged_inputs(zp, ap, 2).reshape(-1, 8))
    latent = (((step.reshape(e, -1, 3) + z[:, :-1] - z[:, 1:]) / spread) ** 2).mean().sqrt()
    rewarded = (reward.reshape(e, -1) - rollouts.rewards.float()).pow(2).mean().sqrt()
    assert one["latent_rmse"][0] == pytest.approx(float(latent), rel=1e-5)
    assert one["reward_rmse_open_loop"][0] == pytest.approx(float(rewarded), rel=1e-5)
    assert ten["latent_rmse"][0] != pytest.approx(one["latent_rmse"][0])  # fewer starts


def test_train_saves_a_checkpoint_that_loads_validates_and_is_refused_as_dlgpd(rollouts, tmp_path):
    from gp_dynamics.model import CheckpointError
    from gp_dynamics.model import load_model as load_dlgpd
    from latent_encoder.checkpoint import load_encoder

    config = d2e.D2EConfig(
        igmm=IGMMConfig(components=4, style_dim=2), rgp=RGPConfig(inducing=8), chunk=5, chunks=8
    )
    model, logs, validations = d2e.train(
        rollouts, TINY, config, updates=20, seed=3, validation_episodes=4, validate_every=10
    )
    assert len(logs) == 20 and [v["update"] for v in validations] == [10, 20]
    last = validations[-1]
    assert last["episodes"] == 4 and len(last["latent_rmse"]) == last["horizon"] == 10
    assert abs(sum(last["component_share"]) - 1) < 1e-3 and 1 <= last["used_components"] <= 4
    checkpoint = d2e.save_model(model, tmp_path / "m", {"validation": last})
    loaded, record = d2e.load_model(tmp_path / "m")
    assert record["checkpoint_id"] == checkpoint and record["family"] == "d2e"
    obs = rollouts.observations(slice(0, 2)).reshape(-1, 6, 16, 16)
    with torch.no_grad():
        torch.testing.assert_close(loaded.encoder(obs)[0], model.encoder(obs)[0])
    # the encoder node reads the same folder: raw latents (identity normalisation)
    encoder = load_encoder(tmp_path / "m")
    torch.testing.assert_close(encoder.encode(obs)[0], model.encoder(obs)[0].detach())
    with pytest.raises(CheckpointError, match="d2e model"):
        load_dlgpd(tmp_path / "m")
    # the same seed trains the same model
    again, _, _ = d2e.train(
        rollouts, TINY, config, updates=20, seed=3, validation_episodes=4, validate_every=10
    )
    assert d2e.save_model(again, tmp_path / "m2", {"validation": last}) == checkpoint


def test_the_stream_state_is_the_training_input_of_the_same_steps():
    d, k, lag = 3, 2, 3
    g = np.random.default_rng(0)
    z, a = g.normal(size=(7, d)), g.normal(size=(6, k))
    rows = lagged_inputs(*pad_history(torch.tensor(z), torch.tensor(a), lag), lag).numpy()
    tracker = LaggedState(d, k, lag)
    assert tracker.state_dim == rows.shape[1] - k
    for t in range(6):
        state = tracker.observe(z[t])
        np.testing.assert_array_equal(state, rows[t, :-k])  # (z_t, z_t-1, z_t-2, a_t-1, a_t-2)
        tracker.acted(a[t])
    tracker.reset()  # a new episode: the history is its first latent again
    np.testing.assert_array_equal(tracker.observe(z[3]), np.concatenate([z[3]] * 3 + [[0] * 4]))
    with pytest.raises(RuntimeError, match="twice"):
        tracker.observe(z[4])
    with pytest.raises(ValueError, match="3 finite"):
        LaggedState(d, k, lag).observe([0.0, np.nan, 1.0])
    with pytest.raises(ValueError, match="2 values"):
        tracker.acted([1.0])
    one = LaggedState(d, k, 1)  # lag 1: the state is the latent alone
    np.testing.assert_array_equal(one.observe(z[0]), z[0])


def test_replay_states_and_the_cem_objective_follow_the_model():
    rollouts = from_episodes([moving_dot(12, s) for s in range(6)], 16, ["b"], window=12)
    config = d2e.D2EConfig(
        igmm=IGMMConfig(components=4, style_dim=2), rgp=RGPConfig(inducing=8), chunk=5, chunks=8
    )
    model, _, _ = d2e.train(rollouts, TINY, config, updates=5, seed=0, validation_episodes=2)
    states = encoded_states(model, rollouts)
    assert states.shape == (6 * 12, 2 * 3 + 1)
    # the first step's history is its own latent and a zero action
    first = states[0]
    torch.testing.assert_close(first[:3], first[3:6])
    assert float(first[6]) == 0.0
    mean = RGPMean(model.dynamics)
    actions = torch.rand(4, 5, 1) * 2 - 1
    objective = rollout_objective(mean, states[0].numpy())
    returns = objective(actions)
    s, total = states[:1].double().expand(4, -1), torch.zeros(4, dtype=torch.float64)
    with torch.no_grad():
        for t in range(5):
            s, r = model.dynamics.step(s.float(), actions[:, t])
            total += r.double()
    torch.testing.assert_close(returns, total, atol=1e-3, rtol=1e-4)
