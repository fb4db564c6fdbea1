"""`dlgpd train` / `dlgpd evaluate` through the real CLI: errors and a tiny real run."""

import json
import subprocess

import pytest

from conftest import REPO
from recording.bag import BagWriter, TopicSpec


def dlgpd(*args, timeout=900):
    return subprocess.run(
        [str(REPO / "dlgpd"), *map(str, args)], capture_output=True, text=True, timeout=timeout
    )


def test_train_names_the_missing_topic(tmp_path):
    bag = tmp_path / "no_steps"
    with BagWriter(bag, [TopicSpec("/camera/image_raw", "sensor_msgs/msg/Image")]):
        pass
    result = dlgpd("train", "--bags", bag, "--out", tmp_path / "m", "--epochs", "1")
    assert result.returncode == 2
    assert "no sim/step topic" in result.stderr


def test_train_refuses_a_missing_bag_and_evaluate_a_missing_model(tmp_path):
    result = dlgpd("train", "--bags", tmp_path / "nope", "--out", tmp_path / "m")
    assert result.returncode == 2 and "does not exist" in result.stderr
    result = dlgpd("evaluate", "--model", tmp_path / "nomodel", "--evidence", tmp_path)
    assert result.returncode == 2 and "is missing; train a model" in result.stderr


@pytest.mark.slow
def test_tiny_train_and_evaluate_end_to_end(tmp_path, ros_domain):
    bag = tmp_path / "explore"
    assert dlgpd("explore", "--episodes", "12", "--bag", bag, "--seed", "3").returncode == 0
    out = tmp_path / "model"
    result = dlgpd("train", "--bags", bag, "--out", out, "--epochs", "3", "--batch", "112")
    assert result.returncode == 0, result.stderr[-2000:]
    record = json.loads((out / "model.json").read_text())
    assert record["source_bags"][0]["sha256"] and record["episodes"] == 12
    assert record["command"].startswith("./dlgpd train --bags")
    assert len(record["normalisation"]["mean"]) == 3
    for name in ("losses.png", "latents.png", "model.safetensors"):
        assert (out / name).stat().st_size > 1000
    report = tmp_path / "eval.json"
    result = dlgpd(
        "evaluate",
        "--model",
        out,
        "--evidence",
        bag,
        "--max-rollouts",
        "5",
        "--episodes",
        "1",
        "--steps",
        "10",
        "--cem",
        "fast",
        "--json",
        report,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    data = json.loads(report.read_text())
    assert len(data["episodes"]) == 1 and len(data["episodes"][0]["rewards"]) == 10
    assert data["successes"] in (0, 1) and data["mean_return"] == data["episodes"][0]["return"]
