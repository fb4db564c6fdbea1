"""End to end: `dlgpd explore` through separate processes gives a complete, exact bag."""

import re
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.rosbag2 import Reader

from conftest import REPO
from recording.dataset import load_episodes
from recording.types import typestore
from sim_bridge import pendulum

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def explore_bag(tmp_path_factory):
    bag = tmp_path_factory.mktemp("explore") / "explore3"
    started = time.monotonic()
    result = subprocess.run(
        [str(REPO / "dlgpd"), "explore", "--episodes", "3", "--bag", str(bag), "--seed", "7"],
        capture_output=True,
        text=True,
        timeout=180,
        env=None,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    assert "3 episodes, 84 transitions" in result.stdout
    assert time.monotonic() - started < 120
    (bag.parent / "explore.out").write_text(result.stdout)
    return bag


def test_rosbags_reads_every_message(explore_bag):
    with Reader(explore_bag) as reader:
        topics = {c.topic: c for c in reader.connections}
        assert {
            "/camera/image_raw",
            "/sim/step",
            "/joint_states",
            "/effort_controller/commands",
        } <= set(topics)
        count = sum(1 for _ in reader.messages())
        assert count == reader.message_count > 0
        assert reader.connections[0].ext.offered_qos_profiles, "offered QoS recorded"
        store = typestore()
        for connection, _, raw in reader.messages(connections=[topics["/sim/step"]]):
            msg = store.deserialize_cdr(raw, connection.msgtype)
            assert msg.task == "pendulum"


def test_mcap_library_reads_every_message(explore_bag):
    total = 0
    for file in sorted(Path(explore_bag).glob("*.mcap")):
        with open(file, "rb") as stream:
            reader = make_reader(stream, decoder_factories=[DecoderFactory()])
            assert reader.get_header().profile == "ros2"
            for schema, channel, _message, _decoded in reader.iter_decoded_messages():
                assert schema.encoding == "ros2msg" and channel.message_encoding == "cdr"
                total += 1
    with Reader(explore_bag) as reader:
        assert total == reader.message_count


def _repeats_of(out) -> Counter:
    """What the loader may skip of an explore run: one repeated frame per command timeout that
    explore reported (``out`` is its stdout, a path or the text)."""
    text = out if isinstance(out, str) else out.read_text()
    timeouts = int(re.search(r"command timeouts (\d+)", text)[1])
    return Counter(repeated_frames=timeouts) if timeouts else Counter()


def test_dataset_shapes_and_rewards_match_ground_truth(explore_bag):
    dataset = load_episodes(explore_bag)
    # Under load a frame can go unanswered for command_timeout (e.g. the policy's subscription
    # still matching at start-up): lockstep then publishes the same frame again, which the
    # loader skips as a repeat. Nothing else may be skipped, and every repeat is one timeout.
    assert len(dataset.episodes) == 3
    assert dataset.skipped == _repeats_of(explore_bag.parent / "explore.out")
    store = typestore()
    with Reader(explore_bag) as reader:
        conns = [c for c in reader.connections if c.topic == "/effort_controller/commands"]
        commands = [
            list(store.deserialize_cdr(raw, c.msgtype).data)
            for c, _, raw in reader.messages(connections=conns)
        ]
    sent = []
    for episode in dataset.episodes:
        assert episode.frames.shape == (30, 64, 64, 3) and episode.frames.dtype == np.uint8
        assert episode.actions.shape == (28, 1) and episode.rewards.shape == (28,)
        assert episode.states.shape == (30, 2) and episode.variant == "standard"
        assert np.all(np.diff(episode.stamps) == 50_000_000)
        assert np.all(np.abs(episode.actions) <= 2.0)
        assert abs(episode.states[0, 0]) <= np.pi and abs(episode.states[0, 1]) <= 8.0
        expected = [
            pendulum.reward(*episode.states[k + 1], float(episode.actions[k, 0]))
            for k in range(28)
        ]
        np.testing.assert_allclose(episode.rewards, expected, rtol=1e-12, atol=1e-12)
        # the physics between recorded frames is the gym pendulum's
        for k in range(29):
            a = float(episode.first_action[0]) if k == 0 else float(episode.actions[k - 1, 0])
            theta, theta_dot = pendulum.reference_step(
                *episode.states[k], a, pendulum.VARIANTS["standard"]
            )
            assert episode.states[k + 1] == pytest.approx([theta, theta_dot], abs=1e-6)
        sent.append([float(episode.first_action[0])] + [float(a) for a in episode.actions[:, 0]])
    # the efforts in StepInfo are exactly the commands the planner published, in order
    # (the planner also answers each episode's last frame; the sim consumes that answer
    # without applying it, which keeps every command paired with its frame)
    applied = [c[0] for c in commands]
    position = 0
    for episode_actions in sent:
        window = applied[position : position + 29]
        assert window == pytest.approx(episode_actions, abs=0)
        position += 30
    frames_differ = [not np.array_equal(e.frames[0], e.frames[1]) for e in dataset.episodes]
    assert all(frames_differ)


def test_a_bag_still_being_recorded_trains_on_its_complete_episodes_and_says_so(
    explore_bag, tmp_path
):
    """A bag read while its recorder is still writing (no footer, no metadata.yaml yet) gives
    the complete episodes so far; the rollouts name the unfinished file and count the cut
    episode, so ``dlgpd train`` can warn instead of silently training on a fraction."""
    from gp_dynamics.data import load_rollouts

    (source,) = Path(explore_bag).glob("*.mcap")
    partial = tmp_path / "recording"
    partial.mkdir()
    data = source.read_bytes()
    (partial / source.name).write_bytes(data[: int(len(data) * 0.7)])
    rollouts = load_rollouts([partial], 32)
    assert 1 <= rollouts.episodes < 3
    assert rollouts.unfinished == [str(partial / source.name)]
    assert rollouts.dropped["files_without_footer"] == 1
    assert rollouts.dropped["episode_without_end"] == 1  # the episode the cut fell in
    whole = load_rollouts([explore_bag], 32)
    assert whole.episodes == 3 and whole.unfinished == []
    assert "files_without_footer" not in whole.dropped


def test_bag_info_reports_episodes(explore_bag):
    result = subprocess.run(
        [str(REPO / "dlgpd"), "bag", "info", str(explore_bag)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 0, result.stderr
    assert "3 complete, 0 truncated" in result.stdout
    assert "/camera/image_raw" in result.stdout and "sensor_msgs/msg/Image" in result.stdout


def test_the_same_seed_records_the_same_episodes_under_cpu_load(explore_bag, tmp_path):
    """Exploration data is a pure function of its seed: the actions come from (seed, frame
    stamp), and a lockstep sim waits (publishing a frame again) instead of stepping on zero."""
    burners = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(3)]
    try:
        again = tmp_path / "explore3_loaded"
        result = subprocess.run(
            [
                str(REPO / "dlgpd"),
                "explore",
                "--episodes",
                "3",
                "--bag",
                str(again),
                "--seed",
                "7",
            ],
            capture_output=True,
            text=True,
            timeout=300,
        )
    finally:
        for burner in burners:
            burner.kill()
            burner.wait()
    assert result.returncode == 0, result.stdout + result.stderr
    first, second = load_episodes(explore_bag), load_episodes(again)
    assert len(first.episodes) == len(second.episodes) == 3
    for a, b in zip(first.episodes, second.episodes, strict=True):
        np.testing.assert_array_equal(a.frames, b.frames)
        np.testing.assert_array_equal(a.first_action, b.first_action)
        np.testing.assert_array_equal(a.actions, b.actions)
        np.testing.assert_array_equal(a.rewards, b.rewards)
        np.testing.assert_array_equal(a.stamps, b.stamps)
        np.testing.assert_array_equal(a.states, b.states)


def _process_with(argument: str) -> int:
    """The pid of the process whose command line contains ``argument``."""
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode()
            except OSError:
                continue
            if argument in cmdline:
                return int(entry.name)
    raise LookupError(argument)


def test_a_stalled_recorder_paces_the_lockstep_sim_and_loses_nothing(tmp_path):
    """The recorder frozen for at least 8 s (~2400 frames of an unpaced lockstep run on a fast
    machine, beyond every queue depth) and until the sim holds its frames: the sim waits until
    the recorder catches up; the bag is complete."""
    import os
    import signal

    bag = tmp_path / "stalled"
    params = str(tmp_path / "logs" / "stalled" / "recorder.params.yaml")
    run = subprocess.Popen(
        [str(REPO / "dlgpd"), "explore", "--episodes", "150", "--bag", str(bag), "--seed", "9"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        deadline = time.monotonic() + 90
        while sum(f.stat().st_size for f in bag.glob("*.mcap")) < 1_000_000:
            assert run.poll() is None, run.stdout.read()
            assert time.monotonic() < deadline, "the bag did not grow"
            time.sleep(0.05)
        recorder = _process_with(params)
        sim_log = tmp_path / "logs" / "stalled" / "sim_bridge.log"
        os.kill(recorder, signal.SIGSTOP)
        # frozen until the sim says it holds its frames (it warns after 5 s of holding; a slow
        # machine takes longer to get recorder_lag_max frames ahead), at least 8 s
        stopped = time.monotonic()
        while time.monotonic() - stopped < 8.0 or "waiting for the recorder" not in (
            sim_log.read_text() if sim_log.exists() else ""
        ):
            assert time.monotonic() - stopped < 60, "the sim never held its frames"
            time.sleep(0.1)
        os.kill(recorder, signal.SIGCONT)
        out, _ = run.communicate(timeout=180)
    finally:
        run.kill()
    assert run.returncode == 0, out
    assert "150 episodes, 4200 transitions" in out and "warning" not in out, out
    assert "waiting for the recorder" in sim_log.read_text()
    dataset = load_episodes(bag)
    # A frame unanswered for command_timeout (CPU starved while the recorder drains its
    # backlog) is published again and skipped by the loader as a repeat; nothing else may be.
    assert len(dataset.episodes) == 150 and dataset.skipped == _repeats_of(out)
    assert all(len(e.frames) == 30 for e in dataset.episodes)


def test_goal_images_are_solved_frames_labelled_one(tmp_path):
    from labeler.scripted import ScriptedConfig, is_solved

    bag = tmp_path / "goal"
    run = subprocess.run(
        [
            str(REPO / "dlgpd"),
            "explore",
            "--episodes",
            "3",
            "--bag",
            str(bag),
            "--seed",
            "4",
            "--goal-images",
            "25",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert run.returncode == 0, run.stdout + run.stderr
    assert "goal episodes" in run.stdout
    dataset = load_episodes(bag)
    goal = dataset.episodes[3:]
    assert goal and all(abs(e.states[0, 0]) <= 0.1 for e in goal)
    labelled = [(e, k) for e in dataset.episodes for k in np.flatnonzero(e.labels >= 0)]
    assert sum(1 for e, k in labelled if e.labels[k] == 1) >= 25
    rule = ScriptedConfig()
    for e, k in labelled:  # every label is a frame inside the documented solved band
        assert e.labels[k] == 1 and is_solved(e.states[k, 0], e.states[k, 1], rule)
