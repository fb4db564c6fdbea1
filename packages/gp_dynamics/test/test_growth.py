"""Online evidence growth: live episodes from latents + steps, appended atomically, bounded."""

import numpy as np
import pytest
import torch
from gp_dynamics.data import load_rollouts
from gp_dynamics.evidence import build_evidence
from gp_dynamics.live import EpisodeCollector
from gp_dynamics.model import load_model
from gp_dynamics.store import EvidenceStore, GPDynamicsConfig, SwapError

from conftest import REPO

DT = 50_000_000


@pytest.fixture(scope="module")
def loaded():
    return load_model(REPO / "models" / "pendulum")


def feed_episode(collector, loaded, rollouts, index, episode, t0, model_id=None, order="steps"):
    """Feed one recorded rollout as the live graph would: StepInfo per frame, Latent per frame."""
    model = loaded.model
    obs = rollouts.observations(index)[0]  # (T+1) x 6 x R x R: o_1 .. o_T+1 = [i_k-1, i_k]
    latents = model.encode_mean(obs).numpy()
    frames = rollouts.frames.shape[1]  # T + 2 frames: steps 0 .. T+1
    actions, rewards = rollouts.actions[index].numpy(), rollouts.rewards[index].numpy()
    steps, lats = [], []
    for k in range(frames):
        stamp = t0 + k * DT
        end = k == frames - 1
        effort = [] if end else (actions[k - 1] if k >= 1 else [0.0])
        reward = 0.0 if end or k == 0 else float(rewards[k - 1])
        steps.append((stamp, episode, k, effort, reward, end, False, "pendulum", "standard"))
        if k >= 1:
            lats.append((stamp, latents[k - 1], model_id or loaded.checkpoint_id))
    first, second = (steps, lats) if order == "steps" else (lats, steps)
    for item in first:
        (collector.on_step if order == "steps" else collector.on_latent)(*item)
    for item in second:
        (collector.on_latent if order == "steps" else collector.on_step)(*item)


def test_live_episodes_equal_the_recorded_evidence(loaded, evidence_bags):
    model = loaded.model
    rollouts = load_rollouts([evidence_bags["standard"]], model.network.resolution, 2)
    collector = EpisodeCollector(model.latent_dim, 1, loaded.checkpoint_id, "pendulum")
    feed_episode(collector, loaded, rollouts, 0, episode=3, t0=10**9)
    feed_episode(collector, loaded, rollouts, 1, episode=4, t0=2 * 10**9, order="latents")
    feed_episode(collector, loaded, rollouts, 1, episode=5, t0=3 * 10**9, model_id="other")
    live = collector.take()
    assert [e.episode for e in live] == [3, 4] and collector.take() == []
    assert collector.counters["latents_other_model"] == 29
    recorded = build_evidence(model, rollouts)
    states = torch.cat([e.states for e in live])
    assert torch.allclose(states, recorded.states, atol=1e-6)
    assert torch.allclose(
        torch.cat([e.next_states for e in live]), recorded.next_states, atol=1e-6
    )
    assert torch.equal(torch.cat([e.actions for e in live]), recorded.actions)
    assert torch.equal(torch.cat([e.rewards for e in live]), recorded.rewards)


def test_collector_drops_bad_input_and_truncated_episodes(loaded):
    c = EpisodeCollector(3, 1, "m", "pendulum")
    c.on_latent(1, [np.nan, 0, 0], "m")
    c.on_latent(2, [0, 0], "m")
    c.on_step(1, 0, 0, [np.inf], 0.0, False, False, "pendulum", "standard")
    c.on_step(1, 1, 0, [0.0], 0.0, False, False, "cartpole", "standard")
    c.on_step(1, 2, 0, [0.0], 0.0, False, True, "pendulum", "standard")
    for k in range(5):
        c.on_latent(10 + k, [k, 0, 0], "m")
    for k in range(2):
        c.on_step(10 + k, 2, k, [0.0], -1.0, False, False, "pendulum", "standard")  # truncated
    assert c.counters == {
        "latents_malformed": 2,
        "steps_malformed": 1,
        "steps_other_task": 1,
        "episodes_truncated": 1,
    }
    assert c.take() == []


def test_growth_appends_evicts_oldest_and_failures_keep_the_old(loaded, evidence_bags, tmp_path):
    model = loaded.model
    root = evidence_bags["root"]
    state = tmp_path / "state.json"
    config = GPDynamicsConfig(
        bag_root=str(root),
        evidence=("explore_standard",),
        max_rollouts=2,
        max_evidence_transitions=28 * 3,
        state_file=str(state),
    )
    store = EvidenceStore(loaded, config)
    with pytest.raises(SwapError, match="needs evidence in force"):
        store.grow(live=[])
    store.start()
    base = store.current
    with pytest.raises(SwapError, match="nothing to append"):
        store.grow()
    with pytest.raises(SwapError, match="does not exist"):
        store.grow(["missing"])
    assert store.current is base
    rollouts = load_rollouts([evidence_bags["mass_1.5"]], model.network.resolution, 2)
    collector = EpisodeCollector(model.latent_dim, 1, loaded.checkpoint_id, "pendulum")
    for i in range(2):
        feed_episode(collector, loaded, rollouts, i, episode=i, t0=(i + 1) * 10**9)
    live = collector.take()
    version, appended, evicted = store.grow(live=live[:1])
    assert appended == 1 and evicted == 0 and version.evidence.transitions == 84
    assert version.evidence.rollouts == 3 and version.bag_paths[-1] == "live"
    version, appended, evicted = store.grow(live=live[1:])
    assert evicted == 28 and version.evidence.transitions == 84  # the oldest rollout left
    assert torch.equal(version.evidence.states[:28], base.evidence.states[28:])
    assert torch.equal(version.evidence.actions[-28:], live[1].actions)
    assert version.evidence.segments == (("standard", 28),) * 3
    # a respawned node comes back with the grown evidence (live episodes are in no bag)
    again = EvidenceStore(loaded, config)
    restored, how = again.start()
    assert "grown evidence" in how and restored.evidence_id == version.evidence_id
