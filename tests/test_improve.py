"""`dlgpd improve` end to end: the SOLAR loop offline on a real goal-image bag, real model."""

import json
import os
import subprocess

import numpy as np
import pytest
from gp_dynamics.store import EvidenceStore, GPDynamicsConfig
from gp_dynamics.success import SuccessModel

from conftest import MODEL, REPO
from recording.dataset import load_episodes

pytestmark = pytest.mark.slow

STEPS, EPISODES = 30, 2  # 30 frames: one 28-transition rollout of GP evidence each


def improve(bag, out, *extra):
    return subprocess.run(
        [str(REPO / "dlgpd"), "improve", "--model", MODEL, "--labels", str(bag)]
        + ["--evidence", str(bag), "--max-rollouts", "3", "--out", str(out)]
        + ["--iterations", "2", "--episodes", str(EPISODES), "--steps", str(STEPS)]
        + ["--candidates", "20", "--iterations-cem", "2", *extra],
        capture_output=True,
        text=True,
        timeout=600,
        env=os.environ | {"OMP_NUM_THREADS": "1"},
    )


def test_each_iteration_labels_its_episodes_refits_and_grows_the_evidence(labelled_bag, tmp_path):
    out = tmp_path / "loop"
    run = improve(labelled_bag, out, "--grow-evidence", "--mode", "frame")
    assert run.returncode == 0, run.stdout + run.stderr
    history = json.loads((out / "improve.json").read_text())["iterations"]
    assert [h["iteration"] for h in history] == [1, 2]
    # every iteration plans with the terminal value of its own success model, as gp_dynamics
    assert all(h["value_gamma"] == GPDynamicsConfig.value_gamma > 0 for h in history)
    assert run.stdout.count("terminal value gamma") == 2
    first, second = history
    # frame mode: every planned frame of every episode got a label (solved or not)
    labelled = sum(first["new_labels"].values())
    assert labelled == EPISODES * STEPS
    assert sum(second["labels_used"].values()) == sum(first["labels_used"].values()) + labelled
    # each episode's STEPS frames give STEPS - 1 transitions of GP evidence
    assert second["evidence_transitions"] == first["evidence_transitions"] + EPISODES * (STEPS - 1)
    assert all(len(h["returns"]) == EPISODES and h["returns"][0] < 0 for h in history)
    assert [s for h in history for s in h["seeds"]] == list(range(2 * EPISODES))
    record = json.loads((out / "success.json").read_text())
    assert (
        record["model_checkpoint_id"]
        == json.loads((REPO / MODEL / "model.json").read_text())["checkpoint_id"]
    )
    assert sum(record["labels"].values()) == sum(second["labels_used"].values()) + labelled
    SuccessModel.from_dict(record["success_model"])  # usable by evaluate and the planner
    assert (out / "improve.png").stat().st_size > 10_000
    assert "rewards zeroed" in run.stderr
    # every controlled episode is in a bag, as the live graph would have recorded it: frames,
    # ground truth and the labels sent, and no reward
    dataset = load_episodes(out / "episodes")
    assert len(dataset.episodes) == 2 * EPISODES
    assert all(len(e.frames) == STEPS and np.isnan(e.rewards).all() for e in dataset.episodes)
    assert all(e.labels is not None and e.states.shape == (STEPS, 2) for e in dataset.episodes)
    # it is reward evidence for a labels-mode gp_dynamics (a reward swap refits on its labels)
    from gp_dynamics.model import load_model

    config = GPDynamicsConfig(
        model=MODEL,
        bag_root=str(out),
        evidence=("episodes",),
        max_rollouts=0,
        reward="labels",
        success_model=str(out / "success.json"),
    )
    store = EvidenceStore(load_model(MODEL), config)
    version, _ = store.start()
    assert version.evidence.transitions > 0 and bool((version.evidence.rewards == 0).all())
    # dense training refuses bags without rewards, with the reason
    refused = subprocess.run(
        [str(REPO / "dlgpd"), "train", "--bags", str(out / "episodes"), "--out"]
        + [str(tmp_path / "model"), "--epochs", "1"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert refused.returncode != 0 and "without a reward" in refused.stderr


def test_the_keyboard_labeller_is_refused_offline_with_the_way_to_label(labelled_bag, tmp_path):
    run = improve(labelled_bag, tmp_path / "keyboard", "--labeller", "keyboard")
    assert run.returncode != 0
    assert "dlgpd label" in run.stderr and "Traceback" not in run.stderr


def test_the_live_loop_labels_through_the_graph_and_refits(labelled_bag, tmp_path, ros_domain):
    """`improve --live`: each iteration a `dlgpd control` run with the scripted labeller node;
    its recorded labels refit the success model the next iteration plans on."""
    out = tmp_path / "live"
    run = subprocess.run(
        [str(REPO / "dlgpd"), "improve", "--live", "--model", MODEL, "--labels", str(labelled_bag)]
        + ["--evidence", str(labelled_bag), "--bag-root", str(labelled_bag.parent)]
        + ["--max-rollouts", "3", "--out", str(out), "--iterations", "2"]
        + ["--episodes", str(EPISODES), "--steps", str(STEPS), "--mode", "episode"],
        capture_output=True,
        text=True,
        timeout=900,
        env=os.environ | {"OMP_NUM_THREADS": "1"},
    )
    assert run.returncode == 0, run.stdout + run.stderr
    history = json.loads((out / "improve.json").read_text())["iterations"]
    assert [h["iteration"] for h in history] == [1, 2]
    first, second = history
    # episode mode: the labeller labels the last 5 frames of every episode it saw
    assert all(h["labelled_episodes"] == EPISODES for h in history)
    assert all(sum(h["new_labels"].values()) == 5 * EPISODES for h in history)
    assert sum(second["labels_used"].values()) == sum(first["labels_used"].values()) + 5 * EPISODES
    assert [s for h in history for s in h["seeds"]] == list(range(2 * EPISODES))
    planned = [json.loads((out / f"iter{k}" / "success_planned.json").read_text()) for k in (1, 2)]
    assert sum(planned[1]["labels"].values()) == sum(planned[0]["labels"].values()) + 5 * EPISODES
    assert planned[0]["success_model"] != planned[1]["success_model"]  # refitted
    final = json.loads((out / "success.json").read_text())
    assert sum(final["labels"].values()) == sum(planned[1]["labels"].values()) + 5 * EPISODES
    assert final["improve"]["live"] and final["improve"]["labeller"] == "scripted"
    SuccessModel.from_dict(final["success_model"])
    # the iterations' bags: no dense reward anywhere, the labels recorded with the frames
    for k in (1, 2):
        episodes = load_episodes(out / f"iter{k}" / "bag").episodes
        assert len(episodes) == EPISODES
        assert all(np.isnan(e.rewards).all() and (e.labels >= 0).sum() == 5 for e in episodes)
    assert (out / "improve.png").stat().st_size > 10_000


def test_the_live_loop_refuses_offline_settings(labelled_bag, tmp_path):
    run = improve(labelled_bag, tmp_path / "refused", "--live", "--grow-evidence")
    assert run.returncode != 0
    assert "--grow-evidence" in run.stderr and "Traceback" not in run.stderr


def test_a_person_labels_the_live_loop_from_another_terminal(labelled_bag, tmp_path, ros_domain):
    """`improve --live --labeller keyboard` waits for `dlgpd label` in a second (pseudo-)
    terminal; the keys typed there during the trials are the labels the loop refits on."""
    import pty
    import select
    import signal
    import threading
    import time

    out, lines = tmp_path / "keyboard", []
    loop = subprocess.Popen(
        [str(REPO / "dlgpd"), "improve", "--live", "--labeller", "keyboard", "--model", MODEL]
        + ["--labels", str(labelled_bag), "--evidence", str(labelled_bag)]
        + ["--bag-root", str(labelled_bag.parent), "--max-rollouts", "3", "--out", str(out)]
        + ["--iterations", "1", "--episodes", "2", "--steps", "60", "--mode", "episode"]
        + ["--realtime"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=os.environ | {"OMP_NUM_THREADS": "1"},
    )
    reader = threading.Thread(target=lambda: lines.extend(loop.stdout), daemon=True)
    reader.start()

    def wait_line(text: str, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while not any(text in line for line in lines):
            assert loop.poll() is None, "".join(lines)
            assert time.monotonic() < deadline, f"no {text!r} in:\n" + "".join(lines)
            time.sleep(0.1)

    wait_line("waiting for a labeller", 180)
    assert "dlgpd label" in "".join(lines)  # it tells the person what to run
    pid, master = pty.fork()
    if pid == 0:  # the person's terminal
        os.execv(str(REPO / "dlgpd"), [str(REPO / "dlgpd"), "label", "--mode", "episode"])
    try:
        wait_line("labeller on the graph", 120)
        while loop.poll() is None:  # the person holds "solved" through both trials
            os.write(master, b"s")
            if select.select([master], [], [], 0.25)[0]:
                os.read(master, 4096)
        reader.join(10)
        assert loop.returncode == 0, "".join(lines)
    finally:
        if loop.poll() is None:
            loop.kill()
        os.kill(pid, signal.SIGTERM)
        os.waitpid(pid, 0)
    (entry,) = json.loads((out / "improve.json").read_text())["iterations"]
    assert entry["labelled_episodes"] == 2
    assert entry["new_labels"] == {"solved": 10, "failed": 0}  # the last 5 frames of each
    episodes = load_episodes(out / "iter1" / "bag").episodes
    assert [int((e.labels == 1).sum()) for e in episodes] == [5, 5]
    final = json.loads((out / "success.json").read_text())
    assert final["improve"]["labeller"] == "keyboard"
