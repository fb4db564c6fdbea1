"""The live control graph through real processes: control CLI, evidence swaps, failures."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import threading
import time

import pytest

from conftest import (
    REPO,
    control_command,
    control_nodes,
    empty_bag,
    graph_logs,
    node_log,
    other_task_bag,
)

MODEL = str(REPO / "models" / "pendulum")
pytestmark = pytest.mark.slow


@pytest.fixture
def client(ros_domain):
    from dlgpd_bringup.control import GraphClient

    c = GraphClient()
    yield c
    c.close()


def test_control_cli_runs_a_recorded_lockstep_episode(evidence_bags, tmp_path, ros_domain):
    """Also: --value-support reaches the planner node (so large that every plan runs without
    the terminal value), and the episode counts those plans and the plans made ahead from its
    diagnostics."""
    root = evidence_bags["root"]
    out, bag = tmp_path / "run.json", tmp_path / "bag"
    proc = subprocess.run(
        control_command(root, bag, out, 30) + ["--value-support", "1e9"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    record = json.loads(out.read_text())
    (episode,) = record["episodes"]
    assert len(episode["rewards"]) == 30
    assert episode["zero_plans"] == 0 and len(episode["evidence_ids"]) == 1
    assert episode["evidence_ids"] == [record["evidence"]["evidence_id"]]
    assert record["latency_ms"]["p50"] > 0 and record["mode"] == "lockstep"
    assert "latency p50" in proc.stdout
    from recording.bag import read_messages
    from recording.types import typestore

    store, counts, plans, stamps = typestore(), {}, [], {}
    for m in read_messages(bag):
        counts[m.topic] = counts.get(m.topic, 0) + 1
        if m.topic == "/planner/info":
            plans.append(store.deserialize_cdr(m.data, m.msgtype))
        if m.topic in ("/camera/image_raw", "/latent"):
            header = store.deserialize_cdr(m.data, m.msgtype).header
            stamps.setdefault(m.topic, set()).add((header.stamp.sec, header.stamp.nanosec))
    # 31 frames for 30 steps; lockstep publishes a frame again (same stamp) when no command
    # answers it within command_timeout (a slow plan on a loaded machine), so count stamps
    assert len(stamps["/camera/image_raw"]) == 31 and len(stamps["/latent"]) == 31
    assert counts["/gp_dynamics/snapshot"] == 1
    planned = [p for p in plans if p.method == "cem_ilqr"]  # the planner's default method
    assert len(planned) >= 30
    assert {p.evidence_id for p in planned} == set(episode["evidence_ids"])
    assert episode["plans_without_value"] >= 30, episode["plans_without_value"]
    assert "without value" in proc.stdout
    # the planner plans ahead by default: every step after the first answered from a plan made
    # after the step before's command, corrected for the latent's deviation from its prediction
    assert episode["plans_ahead"] >= 25, episode["plans_ahead"]
    assert "planned ahead" in proc.stdout


def _workers_of_domain(domain: int) -> list[int]:
    """pids of rollout worker processes (python -m planner.workers) started in this ROS
    domain (their environment says which)."""
    pids = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            cmdline = open(f"/proc/{entry}/cmdline", "rb").read().split(b"\0")
            environ = open(f"/proc/{entry}/environ", "rb").read().split(b"\0")
        except OSError:
            continue
        if b"planner.workers" in cmdline and f"ROS_DOMAIN_ID={domain}".encode() in environ:
            pids.append(int(entry))
    return pids


def test_control_with_a_rollout_worker_scores_through_it_and_leaves_no_process(
    evidence_bags, tmp_path, ros_domain
):
    """--rollout-workers reaches the planner node: its worker scores a share of every CEM
    batch (counted in the episode's record from the planner's diagnostics), nothing is lost,
    and the worker is gone when the graph is."""
    root = evidence_bags["root"]
    out, bag = tmp_path / "run.json", tmp_path / "bag"
    extra = ["--rollout-workers", "1", "--candidates", "200", "--horizon", "20"]
    proc = subprocess.run(
        control_command(root, bag, out, 20) + extra,
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    (episode,) = json.loads(out.read_text())["episodes"]
    assert episode["zero_plans"] == 0 and len(episode["rewards"]) == 20
    assert episode["rollout_workers"] == 1, episode
    assert episode["worker_batches"] >= 20, episode  # at least one batch a plan
    assert "rollout workers 1" in proc.stdout
    deadline = time.monotonic() + 5.0
    while _workers_of_domain(ros_domain) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert _workers_of_domain(ros_domain) == []


def test_control_with_a_learned_policy(evidence_bags, tmp_path, ros_domain):
    """train-policy on the test evidence, then the live graph runs method policy: every plan
    is the actor's, and the planner reports its decision time apart from publishing."""
    root = evidence_bags["root"]
    policy = tmp_path / "policy"
    learn = [str(REPO / "dlgpd"), "train-policy", "--model", MODEL, "--out", str(policy)]
    learn += ["--evidence", str(root / "explore_standard"), "--max-rollouts", "8"]
    proc = subprocess.run([*learn, "--updates", "30"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    out, bag = tmp_path / "run.json", tmp_path / "bag"
    command = control_command(root, bag, out, 20) + ["--method", "policy", "--policy", str(policy)]
    proc = subprocess.run(command, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    (episode,) = json.loads(out.read_text())["episodes"]
    assert len(episode["rewards"]) == 20 and episode["zero_plans"] == 0
    times = episode["planner_times_us"]
    assert 0 < times["decide_us_p50"] <= times["decide_us_p95"] and times["publish_us_p95"] > 0
    from recording.bag import read_messages
    from recording.types import typestore

    store = typestore()
    plans = [
        store.deserialize_cdr(m.data, m.msgtype)
        for m in read_messages(bag)
        if m.topic == "/planner/info"
    ]
    used = [p for p in plans if p.method != "zero"]
    assert len(used) >= 20 and {p.method for p in used} == {"policy"}
    assert all(len(p.planned_actions) == 1 for p in used)
    proc = subprocess.run(
        control_command(root, tmp_path / "bag2", tmp_path / "r2.json", 5) + ["--method", "policy"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,  # refused before any node starts
    )
    assert proc.returncode != 0 and "--method policy needs --policy" in proc.stderr
    # the planner's and gp_dynamics' parameters are checked by their configs before any node
    # starts, not after the graph's 120 s wait
    for flag, value, reason in (
        ("--value-support", "-1", "planner: value_support must be >= 0"),
        ("--value-along", "-0.5", "planner: value_along must be >= 0"),
        ("--refit-steps", "-1", "gp_dynamics: refit_steps must be >= 0"),
        ("--inducing-points", "0", "gp_dynamics: inducing_points must be >= 1"),
    ):
        bad = tmp_path / f"bag_{flag[2:]}"
        proc = subprocess.run(
            control_command(root, bad, tmp_path / "r3.json", 5) + [flag, value],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert proc.returncode != 0 and reason in proc.stderr, proc
        assert not bad.exists()


def test_swap_during_an_episode_and_failed_swaps(evidence_bags, run_graph, client, tmp_path):
    root = evidence_bags["root"]
    (root / "broken").mkdir(exist_ok=True)
    (root / "broken" / "broken_0.mcap").write_bytes(b"\x89MCAP0\r\n" + os.urandom(4000))
    empty_bag(root / "empty")
    other_task_bag(evidence_bags["standard"], root / "cartpole")
    launcher = run_graph(control_nodes(root))
    client.wait_ready(90.0)
    old = client.evidence.evidence_id
    result = {}
    runner = threading.Thread(target=lambda: result.setdefault("ep", client.run_episode(3)))
    runner.start()
    client.node.get_logger().info("waiting for plans")
    deadline = time.monotonic() + 60
    while sum(1 for p in client.plan_log if p[2] == "cem") < 20:
        assert time.monotonic() < deadline, node_log(launcher, "planner")
        time.sleep(0.05)
    response = client.swap(["explore_mass_1.5"], 8, "both")
    swapped_at = time.monotonic()
    assert response.success, response.message
    new = response.evidence_id
    assert new != old and response.transitions == 8 * 28 and response.seconds > 0
    reasons = {
        "nothing_here": "does not exist",
        "broken": "cannot use",
        "empty": "no camera/image_raw topic",
        "cartpole": "task 'cartpole'",
        "../elsewhere": "outside the bag root",
    }
    for path, reason in reasons.items():
        failed = client.swap([path], 8, "both")
        assert not failed.success and "stays in force" in failed.message
        assert reason in failed.message, failed.message
        assert failed.evidence_id == new
    runner.join(timeout=120)
    episode = result["ep"]
    assert len(episode.rewards) == 120
    log = [p for p in client.plan_log if p[2] == "cem"]
    ids = [p[3] for p in sorted(log, key=lambda p: p[1])]
    switch = ids.index(new)
    assert switch > 0 and set(ids[:switch]) == {old} and set(ids[switch:]) == {new}
    # every plan that arrived after the swap answer used the new evidence
    assert all(p[3] == new for p in log if p[0] > swapped_at + 0.2)
    assert episode.evidence_ids == [old, new]
    assert client.evidence.evidence_id == new
    # a bag still being recorded (no MCAP footer yet): its complete episodes, with a warning
    (source,) = (root / "explore_standard").glob("*.mcap")
    (root / "still_recording").mkdir(exist_ok=True)
    data = source.read_bytes()
    (root / "still_recording" / source.name).write_bytes(data[: int(len(data) * 0.6)])
    partial = client.swap(["still_recording"], 8, "both")
    assert partial.success and "WARNING" in partial.message, partial.message
    assert f"{source.name}): a bag still being recorded" in partial.message, partial.message


def test_encoder_drops_malformed_images_and_keeps_running(run_graph, ros_probe):
    from diagnostic_msgs.msg import DiagnosticArray
    from dlgpd_interfaces.msg import Latent
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Image

    launcher = run_graph(
        [
            {
                "name": "latent_encoder",
                "package": "latent_encoder",
                "executable": "latent_encoder",
                "parameters": {"model": MODEL, "step_wait": 0.0},
            }
        ]
    )
    qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
    node = ros_probe.node
    pub = node.create_publisher(Image, "camera/image_raw", qos)
    latents, diag = [], {}
    node.create_subscription(Latent, "latent", latents.append, qos)

    def on_diag(msg):
        for s in msg.status:
            if "latent_encoder" in s.name:
                diag.update({kv.key: kv.value for kv in s.values})

    node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, 10)
    ros_probe.wait_for(lambda: pub.get_subscription_count() > 0, 60, "latent_encoder")
    good = bytes([255]) * (64 * 64 * 3)
    bad = [
        Image(height=64, width=64, encoding="mono8", step=64, data=bytes(64 * 64)),
        Image(height=32, width=32, encoding="rgb8", step=96, data=bytes(32 * 96)),
        Image(height=64, width=64, encoding="rgb8", step=200, data=bytes(64 * 200)),
        Image(height=64, width=64, encoding="rgb8", step=192, data=bytes(10)),
    ]
    for k, image in enumerate(bad * 3):
        image.header.stamp.sec = k
        pub.publish(image)
    ok = Image(height=64, width=64, encoding="rgb8", step=192, data=good)
    ok.header.stamp.sec = 100
    pub.publish(ok)
    ros_probe.wait_for(lambda: len(latents) == 1, 20, "a latent from the good frame")
    assert latents[0].header.stamp.sec == 100 and latents[0].step == 0
    with open(os.path.join(MODEL, "model.json")) as f:
        network = json.load(f)["network"]
    assert len(latents[0].mean) == len(latents[0].std) == network["latent_dim"]
    ros_probe.wait_for(lambda: diag.get("dropped_data_length") == "3", 5, "drop counters")
    assert diag["dropped_encoding"] == diag["dropped_size"] == diag["dropped_step"] == "3"
    assert 0 < int(diag["encode_us_p50"]) <= int(diag["encode_us_p95"])  # its own compute
    assert launcher.child("latent_encoder").process.poll() is None
    text = node_log(launcher, "latent_encoder")
    assert text.count("dropped a frame (encoding") == 1  # logged once per kind


def test_killed_gp_dynamics_is_respawned_while_the_planner_holds_zero(
    evidence_bags, run_graph, client
):
    root = evidence_bags["root"]
    launcher = run_graph(
        control_nodes(root, mode="realtime", frames=800, dynamics_timeout=1.0, deadline=0.045)
    )
    client.wait_ready(90.0)
    evidence = client.evidence.evidence_id
    with episode_in_background(client, 5):
        _respawn_checks(client, launcher, evidence)
    # the realtime sim's /clock ticks reach the planner: every plan knows its frame's age
    diag = client.fresh_diag("planner", after=time.monotonic(), timeout=5.0)
    assert int(diag["frame_age_us_p50"]) > 0, diag
    assert int(diag["latents_without_tick"]) <= 2, diag  # at most the first frames
    assert "plans_cut_by_deadline" in diag


class _Stopped(Exception):
    pass


@contextlib.contextmanager
def episode_in_background(client, seed: int, join: float = 30.0):
    """Run ``client.run_episode(seed)`` in a thread; on leaving (the test passed or failed) the
    episode's wait ends and the thread is joined, so no thread outlives its test's graph.
    Yields the thread (``join`` it to wait for the episode's normal end)."""
    stop = threading.Event()

    def alive() -> None:
        if stop.is_set():
            raise _Stopped

    def run() -> None:
        try:
            client.run_episode(seed, alive=alive)
        except _Stopped:
            pass

    runner = threading.Thread(target=run, daemon=True)
    runner.start()
    try:
        yield runner
    finally:
        stop.set()
        runner.join(join)


def _respawn_checks(client, launcher, evidence) -> None:
    deadline = time.monotonic() + 60
    while sum(1 for p in client.plan_log if p[2] == "cem") < 10:
        assert time.monotonic() < deadline
        time.sleep(0.05)
    gp = launcher.child("gp_dynamics").process
    os.killpg(gp.pid, signal.SIGKILL)
    killed = time.monotonic()
    deadline = killed + 60

    def first(after: float, method: str, evidence_id: str | None = None):
        return next(
            (
                p
                for p in list(client.plan_log)
                if p[0] > after and p[2] == method and evidence_id in (None, p[3])
            ),
            None,
        )

    def stuck(what: str) -> str:
        plans = [(round(p[0] - killed, 2), p[2], p[3]) for p in list(client.plan_log)[-5:]]
        return f"{what}; last plans (s after the kill, method, evidence): {plans}\n" + graph_logs(
            launcher
        )

    while first(killed, "zero") is None:
        assert time.monotonic() < deadline, stuck("planner never held zero")
        time.sleep(0.05)
    first_zero = first(killed, "zero")[0]
    while first(first_zero, "cem", evidence) is None:  # planning again on the same evidence
        assert time.monotonic() < deadline, stuck("planner never planned again")
        time.sleep(0.1)
    zeros = [p for p in client.plan_log if p[0] > killed and p[2] == "zero"]
    assert all(p[4] == 0.0 for p in zeros)
    assert first_zero - killed < 3.0  # dynamics_timeout 1 s plus a control step
    assert launcher.child("gp_dynamics").process.pid != gp.pid
    assert "commanding zero effort: gp_dynamics silent" in node_log(launcher, "planner")


def test_planner_method_switch_while_running_and_a_bad_value_is_refused(
    evidence_bags, run_graph, client
):
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters

    launcher = run_graph(control_nodes(evidence_bags["root"], frames=161))
    client.wait_ready(90.0)
    set_params = client.node.create_client(SetParameters, "planner/set_parameters")

    def set_method(value: str):
        value = ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=value)
        request = SetParameters.Request(parameters=[Parameter(name="method", value=value)])
        return client._call(set_params, request, 10.0).results[0]

    def methods():
        with client._lock:
            return [(p[0], p[2]) for p in client.plan_log]

    with episode_in_background(client, 11) as runner:
        deadline = time.monotonic() + 60
        while sum(1 for _, m in methods() if m == "cem") < 20:
            assert time.monotonic() < deadline
            time.sleep(0.05)
        refused = set_method("mppi")
        assert not refused.successful and "method must be one of" in refused.reason
        refused = set_method("policy")  # no policy_file given
        assert not refused.successful and "needs policy_file" in refused.reason
        answer = set_method("ilqr")
        assert answer.successful, answer.reason
        switched = time.monotonic()
        while sum(1 for t, m in methods() if t > switched + 0.2) < 10:
            assert time.monotonic() < deadline + 60, node_log(launcher, "planner")
            time.sleep(0.05)
        after = [m for t, m in methods() if t > switched + 0.2]
        assert after and set(after) <= {"ilqr"}, set(after)  # from the next plan on, only ilqr
        assert set_method("cem_ilqr").successful
        runner.join(timeout=120)  # the episode's normal end
    text = node_log(launcher, "planner")
    assert "method cem -> ilqr" in text and "method ilqr -> cem_ilqr" in text
    fixed = client._call(
        set_params,
        SetParameters.Request(
            parameters=[
                Parameter(
                    name="horizon",
                    value=ParameterValue(type=ParameterType.PARAMETER_INTEGER, integer_value=5),
                )
            ]
        ),
        10.0,
    ).results[0]
    assert not fixed.successful and "read at start-up" in fixed.reason
