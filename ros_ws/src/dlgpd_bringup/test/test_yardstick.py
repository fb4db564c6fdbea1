"""The perfect-model yardstick: CEM on the simulator's equations solves every variant, and the
command writes what it prints."""

import dataclasses
import json
import subprocess
import sys

import pytest
from gp_dynamics.store import GPDynamicsConfig

from dlgpd_bringup.evaluate_cmd import CEM_PRESETS
from dlgpd_bringup.yardstick import perfect_trial
from planner.policies import PlannerConfig
from sim_bridge.pendulum import exact_value, get_variant
from sim_bridge.tasks import get_task


def test_fast_preset_is_the_live_planners_cem():
    assert CEM_PRESETS["fast"] == PlannerConfig(policy="cem").cem()


@pytest.mark.parametrize("variant", ["mass_1.5", "inverted_action"])
def test_perfect_model_swings_up_changed_pendulums(variant):
    trial = perfect_trial(CEM_PRESETS["fast"], variant, seed=0)
    assert trial.success, trial.total
    # hanging still from the bottom scores about -1480; a swing-up stays far above it
    assert trial.total > -700


def test_exact_value_makes_the_live_cem_size_swing_up_faster():
    """With the pendulum's exact value at each plan's final state, the live CEM's size (100 x
    10, horizon 10) swings up near the optimum: -305 from start 0 (without the value -419 at
    horizon 10, and the paper's 1000 x 30 at horizon 20 -324)."""
    value = exact_value(get_variant("standard"), GPDynamicsConfig.value_gamma)
    trial = perfect_trial(CEM_PRESETS["fast"], "standard", seed=0, value=value)
    assert trial.success and trial.total > -330, trial.total


def test_exact_value_is_refused_for_tasks_without_one():
    proc = subprocess.run(
        [sys.executable, "-m", "dlgpd_bringup.cli", "yardstick", "--task", "cartpole"]
        + ["--value", "exact", "--episodes", "1"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode != 0 and "needs the pendulum" in proc.stderr, proc.stderr


def test_yardstick_command_writes_its_record(tmp_path):
    out = tmp_path / "y.json"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "dlgpd_bringup.cli",
            "yardstick",
            "--variant",
            "mass_0.2",
            "--episodes",
            "1",
            "--steps",
            "30",
            "--json",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    record = json.loads(out.read_text())["mass_0.2"]
    assert len(record["episodes"]) == 1 and f"{record['mean_return']:8.1f}" in proc.stdout


@pytest.mark.slow
@pytest.mark.parametrize(("task", "seed"), [("cartpole", 0), ("cartpole", 1), ("reacher", 0)])
def test_perfect_model_solves_the_other_tasks_at_the_live_budget(task, seed):
    """The new tasks are solvable by the live planner's CEM on the true dynamics (MuJoCo
    rollouts), within the trial length, from their evaluation start. The cart-pole's start
    seed 1 fails at a 15-step horizon (balanced, the cart drifts off the centre), seed 0 does
    not, so seed 0 alone passed the horizon that lost two of three yardstick trials."""
    horizon = get_task(task).plan_horizon or CEM_PRESETS["fast"].horizon  # what dlgpd uses
    config = dataclasses.replace(CEM_PRESETS["fast"], horizon=horizon)
    trial = perfect_trial(config, "standard", seed=seed, task=task)
    assert trial.task == task and len(trial.rewards) == 150
    assert trial.success, (task, trial.total, sum(trial.solved))
