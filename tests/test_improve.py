"""`dlgpd improve` end to end: the SOLAR loop offline on a real goal-image bag, real model."""

import json
import os
import subprocess

import pytest
from gp_dynamics.success import SuccessModel

from conftest import MODEL, REPO

pytestmark = pytest.mark.slow

STEPS, EPISODES = 15, 2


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
    run = improve(labelled_bag, out)
    assert run.returncode == 0, run.stdout + run.stderr
    history = json.loads((out / "improve.json").read_text())["iterations"]
    assert [h["iteration"] for h in history] == [1, 2]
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


def test_the_keyboard_labeller_is_refused_offline_with_the_way_to_label(labelled_bag, tmp_path):
    run = improve(labelled_bag, tmp_path / "keyboard", "--labeller", "keyboard")
    assert run.returncode != 0
    assert "dlgpd label" in run.stderr and "Traceback" not in run.stderr
