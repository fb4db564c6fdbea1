"""A multi-joint task's episodes through the dataset: every joint's ground truth and K-dim
actions reach Episode / Rollouts (the reacher: 2 joints, 2 torques)."""

import json
import subprocess

import numpy as np
import pytest
import torch
from gp_dynamics.data import load_rollouts
from gp_dynamics.training import state_decodability

from conftest import REPO
from recording.dataset import load_episodes
from recording.info import bag_info, format_info
from recording.offline import OfflineBag
from sim_bridge.tasks import TaskEnv, get_task, sanitize_action


def dlgpd(*args, timeout=900):
    return subprocess.run(
        [str(REPO / "dlgpd"), *map(str, args)], capture_output=True, text=True, timeout=timeout
    )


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


# per task: its joints, actions, and a check of a reward it earns (reacher: minus a distance;
# cart-pole: DMC's reward in [0, 1])
TASK_CASES = {
    "reacher": (2, 2, lambda r: r < 0),
    "cartpole": (2, 1, lambda r: 0 <= r <= 1),
}


@pytest.mark.slow
@pytest.mark.parametrize("task", sorted(TASK_CASES))
def test_explore_train_evaluate_and_control_another_task_through_the_cli(
    task, tmp_path, ros_domain
):
    """`dlgpd explore --task T` records every joint and the task's random actions through the
    real graph; `dlgpd train --task T` learns a model with its action size; `judge`,
    `evaluate` (offline, CEM + iLQR on the GP snapshot) and `control` (the live graph) run
    on it with the task's bounds; a pendulum training refuses the bag, naming the task."""
    joints, k, plausible = TASK_CASES[task]
    bag = tmp_path / task
    explore = ("explore", "--task", task, "--episodes", "10", "--goal-episodes", "2")
    result = dlgpd(*explore, "--bag", bag, "--seed", "5")
    assert result.returncode == 0, result.stderr[-2000:]
    assert "12 episodes" in result.stdout and "2 of them from the goal" in result.stdout
    data = load_episodes(bag)
    assert len(data.episodes) == 12 and {e.task for e in data.episodes} == {task}
    spec = get_task(task)
    variant = spec.variant("standard")
    starts_solved = [  # the random starts first, then the goal distribution's
        spec.solved(e.states[0, :joints], e.states[0, joints:], variant) for e in data.episodes
    ]
    assert starts_solved[10:] == [True, True] and sum(starts_solved[:10]) < 5
    actions = np.concatenate([e.actions for e in data.episodes])
    assert actions.shape[1] == k and np.abs(actions).max() <= 1.0 and actions.std(0).min() > 0.4
    assert data.episodes[0].states.shape == (30, 2 * joints)
    info = bag_info(bag)
    assert info["episodes"]["/sim/step"]["tasks"] == [f"{task}/standard"]
    assert f"task/variant {task}/standard" in format_info(info)
    refused = dlgpd("train", "--bags", bag, "--out", tmp_path / "p", "--epochs", "1")
    assert (
        refused.returncode == 2 and f"holds task '{task}', expected 'pendulum'" in refused.stderr
    )
    out = tmp_path / "model"
    args = ["--bags", bag, "--out", out, "--task", task, "--epochs", "2", "--batch", "112"]
    result = dlgpd("train", *args)
    assert result.returncode == 0, result.stderr[-2000:]
    record = json.loads((out / "model.json").read_text())
    assert record["task"] == task and record["action_dim"] == k
    assert f"--task {task}" in record["command"]
    assert set(record["validation"]["state_r2"]) >= {"cos_1", "velocity_1"}
    judged = dlgpd("judge", "--model", out, "--bags", bag, "--evidence-rollouts", "5")
    assert judged.returncode in (0, 1) and "on 7 episodes of" in judged.stdout
    report = tmp_path / "eval.json"
    args = ["--model", out, "--evidence", bag, "--max-rollouts", "5", "--episodes", "1"]
    result = dlgpd("evaluate", *args, "--steps", "10", "--cem", "fast", "--json", report)
    assert result.returncode == 0, result.stderr[-2000:]
    data = json.loads(report.read_text())
    assert data["task"] == task and len(data["episodes"][0]["rewards"]) == 10
    assert all(plausible(r) for r in data["episodes"][0]["rewards"])
    assert data["cem"]["action_low"] == -1.0 and data["cem"]["action_high"] == 1.0
    # the live graph takes the task from the model: K efforts from the planner to the sim
    control_bag, summary = tmp_path / "control", tmp_path / "control.json"
    run = dlgpd(
        *("control", "--model", out, "--evidence", bag, "--bag-root", tmp_path),
        *("--max-rollouts", "5", "--episodes", "1", "--steps", "20", "--candidates", "50"),
        *("--iterations", "2", "--bag", control_bag, "--json", summary),
    )
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    (trial,) = json.loads(summary.read_text())["episodes"]
    assert trial["task"] == task and len(trial["rewards"]) == 20
    assert all(plausible(r) for r in trial["rewards"]) and trial["zero_plans"] == 0
    (episode,) = load_episodes(control_bag).episodes
    assert episode.task == task and episode.actions.shape == (19, k)
    assert np.abs(episode.actions).max() <= 1.0 and episode.states.shape == (21, 2 * joints)
    goal = ["--goal-images", "3", "--episodes", "1", "--bag", tmp_path / "g"]
    bad = dlgpd("explore", "--task", task, *goal)
    assert bad.returncode == 2 and "--goal-images needs the pendulum" in bad.stderr
