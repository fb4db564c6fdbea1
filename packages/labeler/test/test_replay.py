"""The scripted labeller replayed over an offline episode (``dlgpd improve``), ROS-free."""

import math

import pytest
from labeler.core import LabelConfig, Labeler
from labeler.scripted import ScriptedConfig, ScriptedJudge, replay_episode

DT = 0.05


def _episode(solved_from: int, frames: int = 40):
    """Hanging until frame ``solved_from``, upright and still from there on."""
    return [(0.02, 0.1) if k >= solved_from else (math.pi, 0.0) for k in range(frames)]


def test_frame_mode_labels_the_frames_after_each_delayed_press():
    config = ScriptedConfig(delay=0.2)
    labels = replay_episode(
        _episode(10), DT, 3, ScriptedJudge(config, "frame"), Labeler(LabelConfig("frame"))
    )
    frames = sorted({round(label.stamp_ns / 1e9 / DT) for label in labels})
    # the first press sees frame 10 and lands 0.2 s = 4 frames later; frames before are unlabelled
    assert frames[0] == 14 and frames[-1] == 39 and frames == list(range(14, 40))
    assert all(label.label == 1 and label.episode == 3 for label in labels)


@pytest.mark.parametrize("solved_from, expected", [(10, 1), (38, 0), (99, 0)])
def test_episode_mode_labels_the_last_frames_by_whether_solved_was_pressed(solved_from, expected):
    # solved at frame 38 of 40: its press would land after the episode ended, so it is late
    judge = ScriptedJudge(ScriptedConfig(delay=0.2), "episode")
    labels = replay_episode(
        _episode(solved_from), DT, 0, judge, Labeler(LabelConfig("episode", last_n=5))
    )
    assert [round(label.stamp_ns / 1e9 / DT) for label in labels] == [35, 36, 37, 38, 39]
    assert {label.label for label in labels} == {expected}
    assert judge.late == (1 if solved_from == 38 else 0)


@pytest.mark.parametrize(
    "phases, expected",
    [
        ([(10, 0.02), (20, 1.5)], 0),  # up at 10, fell at 20 (1.5 rad from upright): failed
        ([(10, 0.02), (20, 0.8)], 1),  # wobbles to 0.8 rad, inside the fall limit: solved
        ([(10, 0.02), (20, 2.0), (28, 0.02)], 1),  # fell, and back up before the end: solved
    ],
)
def test_episode_mode_withdraws_solved_when_the_pendulum_falls_again(phases, expected):
    """A person watching presses "failed" when a solved pendulum falls; the episode's label is
    what the judge saw last, so the last frames of a fallen episode are not labelled solved."""
    states = []
    for k in range(40):
        angle = next((a for start, a in reversed(phases) if k >= start), math.pi)
        states.append((angle, 0.1))
    judge = ScriptedJudge(ScriptedConfig(delay=0.2), "episode")
    labels = replay_episode(states, DT, 0, judge, Labeler(LabelConfig("episode", last_n=5)))
    assert [round(label.stamp_ns / 1e9 / DT) for label in labels] == [35, 36, 37, 38, 39]
    assert {label.label for label in labels} == {expected}
    assert judge.late == 0


def test_flips_follow_the_rate_and_the_seed():
    def run(seed):
        judge = ScriptedJudge(ScriptedConfig(delay=0.0, flip_rate=0.3, seed=seed), "frame")
        labels = replay_episode(_episode(0, 400), DT, 0, judge, Labeler(LabelConfig("frame")))
        return [label.label for label in labels], judge.flipped

    (labels, flipped), (again, _) = run(1), run(1)
    assert labels == again and flipped == labels.count(0)
    assert 0.2 < flipped / len(labels) < 0.4
