"""A multi-joint task's episodes through the dataset: every joint's ground truth and K-dim
actions reach Episode / Rollouts (the reacher: 2 joints, 2 torques)."""

import numpy as np
import torch
from gp_dynamics.data import load_rollouts
from gp_dynamics.training import state_decodability

from recording.dataset import load_episodes
from recording.offline import OfflineBag
from sim_bridge.tasks import TaskEnv, sanitize_action


def test_reacher_episodes_keep_every_joint_and_both_torques(tmp_path):
    env = TaskEnv("reacher", image_size=64, seed=1)
    rng = np.random.default_rng(0)
    bag, frames_per_episode, written = tmp_path / "reacher", 30, []
    with OfflineBag(bag, env.task.dt, "reacher", env.task.joint_names, "test") as out:
        for episode in range(3):
            env.reset("random")
            frames, positions, velocities, efforts, rewards = [], [], [], [], []
            for k in range(frames_per_episode):
                qpos, qvel = env.state()
                frames.append(env.render())
                positions.append(qpos)
                velocities.append(qvel)
                if k < frames_per_episode - 1:
                    action, _ = sanitize_action(rng.uniform(-1.5, 1.5, 2), env.task)
                    efforts.append(action)
                    rewards.append(env.step(action).reward)
            out.write_episode(
                episode,
                "standard",
                np.stack(frames),
                np.stack(positions),
                np.stack(velocities),
                np.stack(efforts),
                np.asarray(rewards),
            )
            written.append((np.stack(positions), np.stack(velocities), np.stack(efforts)))
    data = load_episodes(bag)
    assert len(data.episodes) == 3
    for episode, (positions, velocities, efforts) in zip(data.episodes, written, strict=True):
        assert episode.task == "reacher" and episode.states.shape == (frames_per_episode, 4)
        np.testing.assert_array_equal(episode.states, np.hstack([positions, velocities]))
        np.testing.assert_array_equal(episode.first_action, efforts[0])
        np.testing.assert_array_equal(episode.actions, efforts[1:])
    rollouts = load_rollouts([bag], 32, task="reacher")
    assert rollouts.actions.shape == (3, 28, 2) and rollouts.states.shape == (3, 30, 4)
    angles = rollouts.states[:, 1:, :2]
    latents = torch.cat([angles.cos(), angles.sin()], -1)  # a perfect angle encoder
    r2 = state_decodability(latents, rollouts)
    assert set(r2) == {"cos_0", "sin_0", "velocity_0", "cos_1", "sin_1", "velocity_1"}
    assert min(r2[k] for k in ("cos_0", "sin_0", "cos_1", "sin_1")) > 0.9
    assert max(r2["velocity_0"], r2["velocity_1"]) < 0.5  # no velocity in these "latents"
