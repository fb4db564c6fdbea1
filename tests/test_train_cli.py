"""`dlgpd train` / `dlgpd evaluate` through the real CLI: errors and a tiny real run."""

import json
import subprocess

import numpy as np
import pytest
from gp_dynamics.training import PRESETS

from conftest import REPO
from planner.policies import PlannerConfig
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


def test_stacked_encoder_options_name_the_stacked_recipe(tmp_path):
    """--latent-dim and --motion-weight shape the stacked-frame encoder: with the default recipe
    (the position-and-difference latent) they are refused before any data is read."""
    for extra in (("--latent-dim", "5"), ("--motion-weight", "30")):
        result = dlgpd("train", "--bags", tmp_path, "--out", tmp_path / "m", "--force", *extra)
        assert result.returncode == 2, result.stderr[-2000:]
        assert f"{extra[0]} set the stacked-frame encoder" in result.stderr
        assert "add --config stacked" in result.stderr


@pytest.mark.slow
def test_tiny_train_and_evaluate_end_to_end(tmp_path, ros_domain):
    bag = tmp_path / "explore"
    assert dlgpd("explore", "--episodes", "12", "--bag", bag, "--seed", "3").returncode == 0
    out = tmp_path / "model"
    train = ("train", "--bags", bag, "--out", out, "--epochs", "3", "--batch", "112")
    result = dlgpd(*train, "--threads", "1")
    assert result.returncode == 0, result.stderr[-2000:]
    record = json.loads((out / "model.json").read_text())
    assert record["train_config"]["threads"] == 1 and record["machine"]["threads"] == 1
    assert record["source_bags"][0]["sha256"] and record["episodes"] == 12
    assert record["command"].startswith("./dlgpd train --bags")
    latent = PRESETS["fast"].network_config().latent_dim  # the default recipe's: 4
    assert record["train_config"]["frame_code"] == PRESETS["fast"].frame_code
    assert len(record["normalisation"]["mean"]) == latent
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
        "--noise-beta",
        "0",
        "--refit-steps",
        "3",
        "--json",
        report,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    data = json.loads(report.read_text())
    refit = data["refit"]  # the GPs' hyperparameters re-fitted on the 5 rollouts first
    assert refit["steps"] == 3 and refit["transition_nll"][1] < refit["transition_nll"][0]
    assert "3 hyperparameter refit steps" in result.stdout
    assert len(data["episodes"]) == 1 and len(data["episodes"][0]["rewards"]) == 10
    assert data["cem"]["noise_beta"] == 0.0 and data["cem"]["candidates"] == 100
    assert data["cem"]["horizon"] == PlannerConfig().horizon  # --cem fast: the live planner's
    assert data["evidence"]["files_without_footer"] == [] and "MCAP footer" not in result.stderr
    assert data["successes"] in (0, 1) and data["mean_return"] == data["episodes"][0]["return"]
    # method policy: an actor-critic learned in imagination on these GPs, then run by evaluate
    policy = tmp_path / "policy"
    common = ("--model", out, "--evidence", bag, "--max-rollouts", "5")
    result = dlgpd("train-policy", *common, "--updates", "20", "--out", policy)
    assert result.returncode == 0, result.stderr[-2000:]
    learned = json.loads(policy.with_suffix(".json").read_text())
    assert learned["checkpoint_id"] == record["checkpoint_id"] and learned["latent_dim"] == latent
    assert learned["evidence"]["rollouts"] == 5 and len(learned["history"]) == 1
    assert policy.with_suffix(".png").stat().st_size > 1000
    run = ("evaluate", *common, "--episodes", "1", "--steps", "10", "--method", "policy")
    result = dlgpd(*run, "--policy", policy, "--json", tmp_path / "policy_eval.json")
    assert result.returncode == 0, result.stderr[-2000:]
    data = json.loads((tmp_path / "policy_eval.json").read_text())
    assert data["method"] == "policy" and data["policy"]["policy_id"] == learned["policy_id"]
    assert len(data["episodes"][0]["rewards"]) == 10
    result = dlgpd(*run)
    assert result.returncode != 0 and "needs --policy" in result.stderr
    # two seeds judged by two real trials each; the kept one replays its selection returns
    chosen = tmp_path / "chosen"
    select = ("--updates", "20", "--seeds", "2", "--select-trials", "2", "--select-seed", "7")
    result = dlgpd("train-policy", *common, *select, "--out", chosen)
    assert result.returncode == 0, result.stderr[-2000:]
    selection = json.loads(chosen.with_suffix(".json").read_text())["selection"]
    rows = selection["candidates"]
    assert [r["seed"] for r in rows] == [0, 1] and selection["variant"] == "standard"
    assert selection["real_steps"] == 2 * 2 * 150 and selection["select_seed"] == 7
    best = max(rows, key=lambda r: r["selection_return"])
    assert selection["kept_seed"] == best["seed"]
    replay = tmp_path / "replay.json"
    again = ("--episodes", "2", "--seed", "7", "--method", "policy", "--policy", chosen)
    result = dlgpd("evaluate", *common, *again, "--json", replay)
    assert result.returncode == 0, result.stderr[-2000:]
    returns = [e["return"] for e in json.loads(replay.read_text())["episodes"]]
    assert returns == pytest.approx(best["selection_returns"], abs=1e-2)
    result = dlgpd("train-policy", *common, "--seeds", "2", "--out", tmp_path / "no")
    assert result.returncode != 0 and "--seeds needs --select-trials" in result.stderr
    # the verdict set: the held-out episodes and the training episodes after the GP evidence
    judged = record["validation"]["verdict_set"]
    assert judged["held_out"] == 10 and judged["episodes"] == 10  # 2 training < 50 evidence
    assert record["fitness"]["latent_rmse"] == judged["latent_rmse"][-1]
    assert 0 <= judged["decision_error"] == record["fitness"]["decision_error"] < 10
    assert judged["decision_segments"] == 10 * (28 + 1 - 10) and judged["decision_pairs"] > 0
    # `judge --verdict-set` rebuilds that set from the record and judges it again
    result = dlgpd("judge", "--model", out, "--verdict-set", "--threads", "1")
    assert result.returncode in (0, 1), result.stderr[-2000:]
    assert "its own training's verdict set" in result.stdout
    assert f"h10 {judged['latent_rmse'][-1]:.3f}; image MAE" in result.stdout
    assert f"decision error h10 {judged['decision_error']:.3f}" in result.stdout
    both = dlgpd("judge", "--model", out, "--verdict-set", "--bags", bag)
    assert both.returncode == 2 and "not both or neither" in both.stderr
    # `judge` on the bag: GPs on 5 rollouts predict the other 7; --write appends it
    result = dlgpd("judge", "--model", out, "--bags", bag, "--evidence-rollouts", "5", "--write")
    assert result.returncode in (0, 1), result.stderr[-2000:]
    assert "on 7 episodes of" in result.stdout and "only 7 of the 150 episodes" in result.stdout
    after = json.loads((out / "model.json").read_text())
    (entry,) = after["judgements"]
    assert entry["episodes"] == 7 and entry["evidence_rollouts"] == 5
    assert entry["bags"][0]["sha256"] == record["source_bags"][0]["sha256"]
    assert entry["fitness"]["fit"] is (result.returncode == 0)
    assert after["checkpoint_id"] == record["checkpoint_id"]
    assert {k: after[k] for k in record} == record  # nothing else in the record changed
    too_few = dlgpd("judge", "--model", out, "--bags", bag, "--evidence-rollouts", "12")
    assert too_few.returncode == 2 and "at least one more to predict" in too_few.stderr


@pytest.mark.slow
def test_retries_train_the_next_seed_while_unfit_and_keep_the_best(tmp_path, ros_domain):
    """Ten epochs are never fit: --retries 1 trains seeds 5 and 1005, each stopped by a plateau
    check no run passes, keeps the better verdict margin in OUT with both attempts listed; the
    same command with --resume reuses both."""
    from gp_dynamics.model import load_model

    bag = tmp_path / "explore"
    assert dlgpd("explore", "--episodes", "12", "--bag", bag, "--seed", "4").returncode == 0
    out = tmp_path / "model"
    args = ["train", "--bags", bag, "--out", out, "--batch", "112", "--epochs", "12"]
    args += ["--plateau-check", "10", "--plateau-drop", "0.99"]
    result = dlgpd(*args, "--seed", "5", "--retries", "1")
    assert result.returncode == 0, result.stderr[-2000:]
    assert "attempt seed 5 judged NOT FIT; retrying with seed 1005 (1 left)" in result.stdout
    assert "attempt seed 1005 judged NOT FIT; no retries left" in result.stdout
    assert result.stdout.count("stuck, stopped after 10 epochs") == 2
    assert "training stopped after epoch 10" in result.stdout
    record = json.loads((out / "model.json").read_text())
    attempts = record["attempts"]
    assert [a["seed"] for a in attempts] == [5, 1005] and not any(a["fit"] for a in attempts)
    assert all(a["stopped_on_plateau"] for a in attempts)
    assert "--plateau-check 10 --plateau-drop 0.99" in record["command"]

    from gp_dynamics.fitness import margin

    assert all(a["decision_error"] is not None for a in attempts)  # ranked by decisions too
    best = min(
        attempts,
        key=lambda a: margin(
            a["latent_rmse"],
            a["image_mae"],
            a["reward_rmse"],
            a["decision_error"],
            a["reward_aliasing"],
        ),
    )
    assert record["checkpoint_id"] == best["checkpoint_id"] and record["seed"] == best["seed"]
    assert load_model(out).checkpoint_id == best["checkpoint_id"]  # weights and record agree
    for a in attempts:
        attempt = out / "attempts" / f"seed{a['seed']}"
        assert load_model(attempt).checkpoint_id == a["checkpoint_id"]
    assert f"kept seed {best['seed']}" in result.stdout
    again = dlgpd(*args, "--seed", "5", "--retries", "1", "--resume")
    assert again.returncode == 0, again.stderr[-2000:]
    assert again.stderr.count("finished before: reused") == 2
    assert json.loads((out / "model.json").read_text())["attempts"] == attempts
    refused = dlgpd(*args, "--seed", "5", "--retries", "-1", "--force")
    assert refused.returncode == 2 and "--retries must be >= 0" in refused.stderr


@pytest.mark.slow
def test_train_on_control_and_exploration_bags_then_kill_and_resume(tmp_path, ros_domain):
    """A control run (149-transition episodes) trains together with exploration episodes; a
    run killed after an epoch and resumed ends with the uninterrupted run's checkpoint."""
    import os
    import signal
    import time

    explore_bag, control_bag = tmp_path / "explore", tmp_path / "control"
    assert dlgpd("explore", "--episodes", "6", "--bag", explore_bag, "--seed", "5").returncode == 0
    run = dlgpd(
        "control",
        "--evidence",
        explore_bag,
        "--bag-root",
        tmp_path,
        "--max-rollouts",
        "6",
        "--episodes",
        "1",
        "--steps",
        "60",
        "--candidates",
        "50",
        "--iterations",
        "2",
        "--bag",
        control_bag,
    )
    assert run.returncode == 0, run.stdout + run.stderr
    common = ["--bags", explore_bag, control_bag, "--epochs", "4", "--batch", "112", "--seed", "3"]
    whole = tmp_path / "whole"
    result = dlgpd("train", *common, "--out", whole)
    assert result.returncode == 0, result.stderr[-2000:]
    record = json.loads((whole / "model.json").read_text())
    # 6 exploration episodes (28 transitions) + one control episode of 59 -> 2 windows
    assert record["episodes"] == 8 and record["source_episodes"] == 7
    assert record["dropped"] == {"short_episodes": 0, "remainder_transitions": 3}
    assert not (whole / "train_state.pt").exists()

    killed = tmp_path / "killed"
    proc = subprocess.Popen(
        [str(REPO / "dlgpd"), "train", *map(str, common), "--out", str(killed)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    state = killed / "train_state.pt"
    deadline = time.monotonic() + 300
    while not state.exists():
        assert proc.poll() is None and time.monotonic() < deadline
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (killed / "model.json").exists()
    refused = dlgpd("train", *common, "--out", killed)
    assert refused.returncode == 2 and "add --resume" in refused.stderr
    resumed = dlgpd("train", *common, "--out", killed, "--resume")
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert "resumed after epoch" in resumed.stderr
    again = json.loads((killed / "model.json").read_text())
    assert again["checkpoint_id"] == record["checkpoint_id"] and again["resumed"]
    other = dlgpd("train", *common[:-1], "4", "--out", killed, "--resume")
    assert other.returncode == 2 and "nothing to resume" in other.stderr

    tuned = tmp_path / "tuned"
    result = dlgpd(
        "train",
        "--bags",
        control_bag,
        "--epochs",
        "1",
        "--batch",
        "56",
        "--out",
        tuned,
        "--init",
        whole,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    record = json.loads((tuned / "model.json").read_text())
    assert record["init"]["checkpoint_id"] == again["checkpoint_id"]
    assert "--init" in record["command"]


def test_train_d2e_refuses_dlgpd_flags_and_the_reverse(tmp_path):
    result = dlgpd(
        "train", "--bags", tmp_path, "--out", tmp_path / "m", "--config", "d2e", "--epochs", "3"
    )
    assert result.returncode == 2 and "--epochs apply to the DLGPD recipes" in result.stderr
    result = dlgpd("train", "--bags", tmp_path, "--out", tmp_path / "m", "--updates", "3")
    assert result.returncode == 2 and "--updates apply to --config d2e only" in result.stderr


@pytest.mark.slow
def test_tiny_d2e_model_trains_learns_a_policy_and_runs_trials(
    tmp_path, evidence_bags, ros_domain
):
    out = tmp_path / "d2e"
    result = dlgpd(
        "train",
        "--bags",
        evidence_bags["standard"],
        "--out",
        out,
        "--config",
        "d2e",
        "--updates",
        "3",
        "--latent-dim",
        "4",
        "--seed",
        "1",
        "--network",
        "fast",
        "--lr",
        "0.002",
        "--motion-weight",
        "30",
        "--initial-std",
        "0.0101",
        "--multistep-weight",
        "2",
        "--multistep-horizon",
        "4",
        "--inducing",
        "16",
        "--lag",
        "2",
    )
    assert result.returncode == 0, result.stderr[-2000:]
    record = json.loads((out / "model.json").read_text())
    assert record["family"] == "d2e" and record["updates"] == 3
    assert record["command"].endswith(
        " --config d2e --updates 3 --seed 1 --lr 0.002 --motion-weight 30.0 --initial-std 0.0101"
        " --multistep-weight 2.0 --multistep-horizon 4 --latent-dim 4 --network fast --inducing 16 --lag 2"
    )
    assert record["d2e"]["learning_rate"] == 0.002 and record["d2e"]["transition_weight"] == 1
    assert record["d2e"]["motion_weight"] == 30 and record["d2e"]["initial_std"] == 0.0101
    assert record["d2e"]["multistep_weight"] == 2 and record["d2e"]["multistep_horizon"] == 4
    assert record["d2e"]["rgp"]["inducing"] == 16 and record["d2e"]["rgp"]["lag"] == 2
    assert record["network"]["latent_dim"] == 4 and record["network"]["resolution"] == 32
    assert 1 <= record["validation"]["used_components"] <= 12
    for name in ("losses.png", "components.png", "model.safetensors"):
        assert (out / name).stat().st_size > 1000
    assert "mixture components used" in result.stdout
    bag = evidence_bags["standard"]
    policy = tmp_path / "policy"
    learned = dlgpd(
        "train-policy", "--model", out, "--evidence", bag, "--updates", "20", "--out", policy
    )
    assert learned.returncode == 0, learned.stderr[-2000:]
    assert "lag-stacked states (size 9)" in learned.stdout  # 2 latents of 4 and one action
    policy_record = json.loads(policy.with_suffix(".json").read_text())
    assert policy_record["family"] == "d2e" and policy_record["latent_dim"] == 9
    assert policy_record["checkpoint_id"] == record["checkpoint_id"]
    short = ["--episodes", "1", "--steps", "6", "--evidence", bag, "--json"]
    for method, extra in (
        ("policy", ["--policy", policy]),
        ("cem", ["--candidates", "20", "--iterations", "2", "--horizon", "5"]),
        ("ilqr", ["--horizon", "5"]),
        ("cem_ilqr", ["--candidates", "20", "--iterations", "2", "--horizon", "5"]),
        # the critic as terminal value, planning each next step ahead
        ("ilqr", ["--horizon", "5", "--policy", policy, "--plan-ahead"]),
    ):
        trial = dlgpd(
            "evaluate", "--model", out, "--method", method, *extra, *short, tmp_path / method
        )
        assert trial.returncode == 0, trial.stderr[-2000:]
        result = json.loads((tmp_path / method).read_text())
        assert result["family"] == "d2e" and result["method"] == method
        assert len(result["episodes"]) == 1 and len(result["episodes"][0]["rewards"]) == 6
        valued = method != "policy" and "--policy" in extra
        assert result["plan_ahead"] == ("--plan-ahead" in extra)  # off unless asked for
        if "--plan-ahead" not in extra:  # and the trials did as recorded
            assert result["episodes"][0]["plans_ahead"] == 0
        assert (result["terminal_value"] is not None) == valued
        assert ("terminal value: the critic of" in trial.stdout) == valued
    assert result["terminal_value"]["critic_of"] == policy_record["policy_id"]
    # asked for, the planners plan each next step ahead (a d2e model's default: not)
    assert result["plan_ahead"] and result["episodes"][0]["plans_ahead"] >= 0
    assert "planning each next step ahead" in trial.stdout
    assert result["terminal_value"]["weight"] == pytest.approx(
        policy_record["config"]["gamma"] ** 5
    )
    assert result["ilqr_iterations"] == PlannerConfig().ilqr_iterations
    # two seeds, each judged by one real trial from start 9 (d2e's trials: the lagged state)
    chosen = tmp_path / "chosen"
    select = ("--updates", "4", "--seeds", "2", "--select-trials", "1", "--select-seed", "9")
    learned = dlgpd("train-policy", "--model", out, "--evidence", bag, *select, "--out", chosen)
    assert learned.returncode == 0, learned.stderr[-2000:]
    selection = json.loads(chosen.with_suffix(".json").read_text())["selection"]
    assert [r["seed"] for r in selection["candidates"]] == [0, 1]
    assert selection["real_steps"] == 2 * 150 and selection["kept_seed"] in (0, 1)
    refused = dlgpd("evaluate", "--model", out, "--evidence", bag, "--reward-samples", "3")
    assert refused.returncode != 0 and "--reward-samples apply to DLGPD models" in refused.stderr
    refused = dlgpd("evaluate", "--model", out, "--evidence", bag, "--refit-steps", "3")
    assert refused.returncode != 0 and "--refit-steps apply to DLGPD models" in refused.stderr
    refused = dlgpd(
        "evaluate", "--model", out, "--evidence", bag, "--plan-ahead", "--method", "policy",
        "--policy", policy,
    )  # fmt: skip
    assert refused.returncode != 0 and "--plan-ahead plans with cem" in refused.stderr
    refused = dlgpd("judge", "--model", out, "--bags", bag)
    assert refused.returncode == 2 and "is a d2e model" in refused.stderr
    # Dream to Explore's loop: world model, actor-critic, one real episode, per iteration
    loop = tmp_path / "loop"
    ran = dlgpd(
        "d2e", "--init", out, "--bags", bag, "--out", loop, "--iterations", "2",
        "--model-updates", "2", "--policy-updates", "3", "--steps", "30",
        "--init-policy", policy, "--collected-share", "0.5", "--select-trials", "2",
    )  # fmt: skip
    assert ran.returncode == 0, ran.stderr[-2000:]
    written = json.loads((loop / "curve.json").read_text())
    assert written["config"]["collected_share"] == 0.5
    curve = written["curve"]
    # iteration 0: the --init-policy actor on --init, its two selection trials and no episode
    assert [c["iteration"] for c in curve] == [0, 1, 2]
    assert curve[0]["collected_return"] is None and curve[0]["reconstruction"] is None
    assert curve[0]["replay_rollouts"] == curve[1]["replay_rollouts"] - 1
    # one real episode and two selection trials each
    assert curve[2]["env_steps"] - curve[1]["env_steps"] == 30 + 2 * 30
    assert curve[1]["env_steps"] - curve[0]["env_steps"] == 30 + 2 * 30
    assert curve[2]["replay_rollouts"] == curve[1]["replay_rollouts"] + 1  # 28 transitions
    assert (loop / "curve.png").stat().st_size > 1000
    assert "iteration 0 (--init-policy on --init)" in ran.stdout
    # the loop keeps the iteration whose actor did best in its selection trials (a tie: later),
    # iteration 0 included
    scores = [c["selection_return"] for c in curve]
    kept = max(i for i, score in enumerate(scores) if score == max(scores))
    assert written["selected_iteration"] == kept
    continued = json.loads((loop / "policy.json").read_text())
    assert continued["history"][: len(policy_record["history"])] == policy_record["history"]
    # train-policy's 20 updates, then 3 per iteration up to the kept one (none for iteration 0)
    assert continued["history"][-1]["update"] == 20 + kept * 3
    assert continued["kept_iteration"] == kept
    looped = json.loads((loop / "model" / "model.json").read_text())
    assert looped["kept_iteration"] == kept and looped["updates"] == 3 + kept * 2
    assert looped["init"]["checkpoint_id"] == record["checkpoint_id"]
    # the kept model and policy are that iteration's: they replay its selection trials
    replayed = tmp_path / "replayed.json"
    again = dlgpd(
        "evaluate", "--model", loop / "model", "--method", "policy", "--policy", loop / "policy",
        "--episodes", "2", "--seed", "5000", "--steps", "30", "--evidence", bag, "--json",
        replayed,
    )  # fmt: skip
    assert again.returncode == 0, again.stderr[-2000:]
    returns = [e["return"] for e in json.loads(replayed.read_text())["episodes"]]
    assert np.mean(returns) == pytest.approx(scores[kept], abs=1e-6)
    # train-policy continues a policy of the same model, and refuses another model's
    more = dlgpd(
        "train-policy", "--model", out, "--evidence", bag, "--updates", "4",
        "--init-policy", policy, "--out", tmp_path / "more",
    )  # fmt: skip
    assert more.returncode == 0, more.stderr[-2000:]
    history = json.loads((tmp_path / "more.json").read_text())["history"]
    assert history[-1]["update"] == 20 + 4
    refused = dlgpd(
        "train-policy", "--model", out, "--evidence", bag, "--init-policy", loop / "policy",
        "--out", tmp_path / "other",
    )  # fmt: skip
    assert refused.returncode != 0 and "--init-policy" in refused.stderr
    assert "latent space of model" in refused.stderr
    trial = dlgpd(
        "evaluate", "--model", loop / "model", "--method", "policy", "--policy", loop / "policy",
        *short, tmp_path / "looped",
    )  # fmt: skip
    assert trial.returncode == 0, trial.stderr[-2000:]
    # the live graph runs the loop's policy: no gp_dynamics, every plan the actor's
    run, bag = tmp_path / "live.json", tmp_path / "live_bag"
    live = dlgpd(
        "control", "--model", loop / "model", "--method", "policy", "--policy", loop / "policy",
        "--episodes", "1", "--steps", "20", "--bag", bag, "--json", run,
    )  # fmt: skip
    assert live.returncode == 0, live.stdout[-2000:] + live.stderr[-2000:]
    assert "no gp_dynamics" in live.stdout
    assert "no evidence (a d2e model" in live.stdout and "evidence [" not in live.stdout
    result = json.loads(run.read_text())
    assert result["family"] == "d2e" and result["evidence"] is None
    (episode,) = result["episodes"]
    assert len(episode["rewards"]) == 20 and episode["zero_plans"] == 0
    from recording.bag import read_messages
    from recording.types import typestore

    store = typestore()
    methods = [
        store.deserialize_cdr(m.data, m.msgtype).method
        for m in read_messages(bag)
        if m.topic == "/planner/info"
    ]
    used = [m for m in methods if m != "zero"]  # (zeros outside the episode: none inside)
    assert len(used) >= 20 and set(used) == {"policy"}
    # and cem_ilqr in the planner node, on the recurrent GP's means with the critic as value
    run, bag = tmp_path / "mpc.json", tmp_path / "mpc_bag"
    live = dlgpd(
        "control", "--model", loop / "model", "--method", "cem_ilqr", "--policy", loop / "policy",
        "--candidates", "20", "--iterations", "2", "--horizon", "5", "--episodes", "1",
        "--steps", "10", "--bag", bag, "--json", run,
    )  # fmt: skip
    assert live.returncode == 0, live.stdout[-2000:] + live.stderr[-2000:]
    assert "method cem_ilqr on the lag-stacked state" in live.stdout
    assert "terminal value: the policy's critic" in live.stdout
    mpc = json.loads(run.read_text())
    assert mpc["planner"]["plan_ahead"] is False  # a d2e model's default (ahead_default)
    (episode,) = mpc["episodes"]
    assert len(episode["rewards"]) == 10 and episode["zero_plans"] == 0
    methods = [
        store.deserialize_cdr(m.data, m.msgtype).method
        for m in read_messages(bag)
        if m.topic == "/planner/info"
    ]
    used = [m for m in methods if m != "zero"]
    assert len(used) >= 10 and set(used) == {"cem_ilqr"}
