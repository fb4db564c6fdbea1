"""Labeler core and scripted judge: SOLAR's episode rule, frame windows, undo, refusals."""

import math

import pytest
from labeler.core import FAILED, SOLVED, UNDO, LabelConfig, Labeler
from labeler.scripted import ScriptedConfig, ScriptedJudge, is_solved


def run_episode(labeler, episode, frames, t0=0.0, presses=(), dt=0.05):
    """Feed ``frames`` steps of ``episode``; ``presses``: (frame index, kind) before that frame."""
    by_frame = {}
    for index, kind in presses:
        by_frame.setdefault(index, []).append(kind)
    for k in range(frames):
        now = t0 + k * dt
        for kind in by_frame.get(k, []):
            labeler.press(kind, now)
        labeler.on_step(episode, k, stamp(episode, k), k == frames - 1, now)
    return labeler.take()


def stamp(episode, k):
    return (episode * 1000 + k) * 50_000_000


def test_episode_mode_labels_the_last_frames_by_whether_solved_was_pressed():
    labeler = Labeler(LabelConfig("episode", last_n=5))
    solved = run_episode(labeler, 0, 30, presses=[(12, SOLVED)])
    assert [(x.stamp_ns, x.label, x.episode) for x in solved] == [
        (stamp(0, k), 1, 0) for k in range(25, 30)
    ]
    failed = run_episode(labeler, 1, 30, t0=10)
    assert [x.label for x in failed] == [0] * 5 and {x.episode for x in failed} == {1}
    # failed withdraws solved; undo takes back the newest press
    withdrawn = run_episode(labeler, 2, 30, t0=20, presses=[(3, SOLVED), (9, FAILED)])
    assert [x.label for x in withdrawn] == [0] * 5
    undone = run_episode(labeler, 3, 30, t0=30, presses=[(3, SOLVED), (9, FAILED), (10, UNDO)])
    assert [x.label for x in undone] == [1] * 5
    assert labeler.sent == 20 and labeler.counters["undone"] == 1


def test_frame_mode_labels_the_frames_of_each_window_and_undo_drops_an_open_one():
    labeler = Labeler(LabelConfig("frame", window=0.12))
    labels = run_episode(labeler, 0, 30, presses=[(4, SOLVED), (20, FAILED)])
    # frames 4, 5, 6 (0.00, 0.05, 0.10 s after the press) for each press
    assert [(x.stamp_ns, x.label) for x in labels] == [(stamp(0, k), 1) for k in (4, 5, 6)] + [
        (stamp(0, k), 0) for k in (20, 21, 22)
    ]
    undone = run_episode(labeler, 1, 30, t0=10, presses=[(4, SOLVED), (5, UNDO)])
    assert undone == [] and labeler.counters["undone"] == 1
    # a window still open at the episode's end closes with it
    late = run_episode(labeler, 2, 30, t0=20, presses=[(29, SOLVED)])
    assert [(x.stamp_ns, x.label) for x in late] == [(stamp(2, 29), 1)]
    # a press timed at a frame already seen (the sim clock, delivered late) labels that frame
    labeler.on_step(3, 0, stamp(3, 0), False, 30.0)
    labeler.on_step(3, 1, stamp(3, 1), False, 30.05)
    labeler.press(SOLVED, 30.0)
    labeler.on_step(3, 2, stamp(3, 2), True, 30.10)
    assert [(x.stamp_ns, x.label) for x in labeler.take()] == [(stamp(3, k), 1) for k in (0, 1, 2)]


def test_presses_without_an_episode_and_bad_steps_are_refused_and_counted():
    labeler = Labeler(LabelConfig())
    assert "no episode running" in labeler.press(SOLVED, 0.0)
    run_episode(labeler, 0, 3)
    labeler.press(SOLVED, 1.0)  # between episodes
    assert labeler.counters["presses_without_episode"] == 2
    labeler.on_step(1, 0, 7, False, 2.0)
    assert "nothing" in labeler.press(UNDO, 2.0)
    labeler.on_step(2, 5, 1, False, 3.0)
    with pytest.raises(ValueError, match="after step 5"):
        labeler.on_step(2, 4, 2, False, 3.1)
    # an episode that never ended (1, 2) is labelled when the next one starts, and counted
    labeler.on_step(3, 0, 3, False, 3.2)
    assert labeler.counters["episodes_without_end"] == 2
    assert [(x.stamp_ns, x.episode) for x in labeler.take()] == [(7, 1), (1, 2)]
    for bad in ({"mode": "sometimes"}, {"last_n": 0}, {"window": 0.0}):
        with pytest.raises(ValueError):
            LabelConfig(**bad)
    assert "ep 3 step 0" in labeler.status()


def test_scripted_judge_presses_late_once_per_episode_and_flips_at_its_rate():
    config = ScriptedConfig(delay=0.2, flip_rate=0.1, seed=3)
    assert is_solved(2 * math.pi + 0.1, 0.5, config) and not is_solved(0.5, 0.0, config)
    assert not is_solved(0.0, 2.0, config)
    judge = ScriptedJudge(config, "episode")
    judge.on_state(0, 0.1, 0.0, now=1.0)
    judge.on_state(0, 0.05, 0.0, now=1.05)  # same episode: no second press
    assert judge.due(1.1, 0) == [] and judge.due(1.25, 0) == [(SOLVED, 1.2)]
    assert judge.due(9.0, 0) == []
    judge.on_state(None, 0.0, 0.0, now=2.0)  # no episode in progress: nothing
    assert judge.due(9.0, 0) == []
    judge.on_state(1, 0.0, 0.0, now=3.0)
    assert judge.due(3.3, 2) == [] and judge.late == 1  # its episode ended first: dropped
    frame_judge = ScriptedJudge(config, "frame")
    for k in range(4):
        frame_judge.on_state(1, 0.0, 0.0, now=k * 0.05)
    assert [t for _, t in frame_judge.due(0.5, 1)] == pytest.approx([0.2, 0.25, 0.3, 0.35])
    labeler = Labeler(LabelConfig("episode", last_n=5))
    sent = []
    for episode in range(400):
        sent += judge.flip(run_episode(labeler, episode, 6, t0=episode, presses=[(1, SOLVED)]))
    flipped = sum(1 for x in sent if x.label == 0) / len(sent)
    assert judge.flipped == sum(1 for x in sent if x.label == 0)
    assert 0.08 < flipped < 0.12
