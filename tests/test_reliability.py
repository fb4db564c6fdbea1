"""Reliability suite: a hostile client against the running graph, and SIGKILL of each node.

The graph is the shipped control graph's set of nodes (sim, encoder, gp_dynamics, planner,
recorder) as real processes over DDS, on the shipped model.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import threading
import time

import numpy as np
import pytest

from conftest import REPO, control_nodes, node_log
from dlgpd_common.stamps import stamp_ns
from planner.policies import PlannerConfig

pytestmark = pytest.mark.slow

TRIAL_SEEDS = (1, 2, 3)
_LIVE = PlannerConfig()
LIVE_CEM = {k: getattr(_LIVE, k) for k in ("candidates", "elites", "iterations", "horizon")}
NODES = ("sim_bridge", "latent_encoder", "gp_dynamics", "planner", "recorder")


@pytest.fixture(scope="module")
def reliability_root(evidence_bags):
    """50 standard exploration episodes under the shared bag root (enough evidence to swing up)."""
    root = evidence_bags["root"]
    bag = root / "explore_50"
    if not bag.exists():
        env = dict(os.environ)
        env.pop("ROS_DOMAIN_ID", None)
        subprocess.run(
            [
                str(REPO / "dlgpd"),
                "explore",
                "--episodes",
                "50",
                "--bag",
                str(bag),
                "--seed",
                "21",
            ],
            check=True,
            cwd=REPO,
            env=env,
            capture_output=True,
            timeout=300,
        )
    return root


def graph(root, bag, chunk: int = 256 * 1024, frames: int = 151) -> list[dict]:
    nodes = control_nodes(root, frames=frames, evidence="explore_50", rollouts=50, **LIVE_CEM)
    for node in nodes:
        node["respawn"] = True  # as the shipped control graph
        node["respawn_delay"] = 0.5
    nodes.append(
        {
            "name": "recorder",
            "package": "recording",
            "executable": "recorder",
            "respawn": True,
            "respawn_delay": 0.5,
            "parameters": {"bag": str(bag), "chunk_size": chunk},
        }
    )
    return nodes


@pytest.fixture
def client(ros_domain):
    from dlgpd_bringup.control import GraphClient

    c = GraphClient()
    yield c
    c.close()


# -- hostile inputs ---------------------------------------------------------------------------
def hostile_images(rng, n):
    from sensor_msgs.msg import Image

    shapes = [
        (64, 64, "rgb8", 192, 64 * 64 * 3 - 1),
        (64, 64, "bgr8", 192, 64 * 64 * 3),
        (0, 0, "rgb8", 0, 0),
        (2**31, 2**31, "rgb8", 2**32 - 1, 12),
        (64, 64, "rgb8", 10, 640),
        (1, 100_000, "rgb8", 300_000, 300_000),
        (64, 64, "\x00" * 10, 192, 64 * 64 * 3),
        (64, 64, "x" * 10_000, 192, 10),
        (64, 64, "rgb8", 192, 0),
        (8, 8, "mono16", 16, 128),
    ]
    for k in range(n):
        h, w, enc, step, size = shapes[k % len(shapes)]
        msg = Image(height=h, width=w, encoding=enc, step=step, data=bytes(size))
        msg.header.stamp.sec = int(rng.integers(0, 2**31))
        msg.header.stamp.nanosec = int(rng.integers(0, 10**9))
        yield msg


def hostile_steps(rng, n):
    from dlgpd_interfaces.msg import StepInfo

    for k in range(n):
        msg = StepInfo(
            episode=int(rng.integers(0, 2**32)),
            step=int(rng.choice([0, 1, 2**32 - 1, int(rng.integers(0, 2**32))])),
            effort=[[], [math.nan], [math.inf, -math.inf], [1e308] * 7, [0.0] * 10_000][k % 5],
            reward=[math.nan, -math.inf, 1e308, 0.0][k % 4],
            episode_end=bool(k % 3 == 0),
            truncated=bool(k % 7 == 0),
            task=["pendulum", "", "x" * 10_000, "cartpole\x00"][k % 4],
            variant=["standard", "no_such_variant", "\x00"][k % 3],
        )
        msg.header.stamp.sec = int(rng.integers(0, 2**31))
        yield msg


def hostile_commands(rng, n):
    from std_msgs.msg import Float64MultiArray

    arrays = [[], [math.nan], [math.inf], [-math.inf], [1e308], [0.0, 0.0], [1.0] * 100_000]
    for k in range(n):
        yield Float64MultiArray(data=arrays[k % len(arrays)])


def hostile_latents(rng, n):
    from dlgpd_interfaces.msg import Latent

    means = [[], [math.nan] * 3, [math.inf, 0.0, 0.0], [0.0] * 2, [0.0] * 10_000, [1e38] * 3]
    for k in range(n):
        msg = Latent(
            mean=means[k % len(means)],
            std=[1.0] * (k % 4),
            model_id=["", "unknown_model", "x" * 5000][k % 3],
            episode=int(rng.integers(0, 2**32)),
            step=int(rng.integers(0, 2**32)),
        )
        msg.header.stamp.sec = int(rng.integers(0, 2**31))
        yield msg


def hostile_snapshots(rng, n):
    from dlgpd_interfaces.msg import DynamicsSnapshot, GPMeans

    def means(g, din, points, lengths=None, bad=None):
        m = GPMeans(num_gps=g, input_dim=din, num_points=points, prior="identity")
        sizes = lengths or (g * din, g * points * din, g * points)
        m.lengthscale = [1.0] * sizes[0]
        m.points = [0.5] * sizes[1]
        m.weights = [bad if bad is not None else 0.1] * sizes[2]
        return m

    cases = [
        lambda: (means(3, 4, 5), means(1, 4, 5), 3, 1),  # reward with identity prior
        lambda: (means(3, 4, 5, bad=math.nan), means(1, 4, 5), 3, 1),
        lambda: (means(3, 4, 5, lengths=(1, 2, 3)), means(1, 4, 5), 3, 1),
        lambda: (means(2**31, 4, 2**31, lengths=(0, 0, 0)), means(1, 4, 5), 3, 1),
        lambda: (means(3, 4, 5), means(1, 4, 5), 3, 7),  # wrong action_dim
        lambda: (means(3, 4, 5), means(1, 4, 5), 10_000, 1),
        lambda: (means(3, 9, 5), means(1, 4, 5), 3, 1),
    ]
    for k in range(n):
        transition, reward, d, a = cases[k % len(cases)]()
        yield DynamicsSnapshot(
            evidence_id=f"hostile{k}",
            checkpoint_id="nope",
            posterior="sparse",
            latent_dim=d,
            action_dim=a,
            transition=transition,
            reward=reward,
        )


def hostile_evidence(rng, n):
    from dlgpd_interfaces.msg import EvidenceInfo

    for k in range(n):
        yield EvidenceInfo(
            evidence_id=["", "unknown", "x" * 10_000][k % 3],
            source_bags=["\x00", "../" * 1000][: k % 3],
            transitions=int(rng.integers(0, 2**32)),
            checkpoint_id="other",
        )


def hostile_resets(n):
    from dlgpd_interfaces.srv import ResetEpisode

    states = [[math.nan, 0.0], [0.0], [0.0, 0.0, 0.0], [0.0, 9.0], [math.inf, 0.0], [0.0] * 1000]
    # (a NUL ends a string on the wire: "standard\x00..." would arrive as a valid "standard")
    variants = ["no_such", "x" * 100_000, "no\x00standard", "../mass_1.5"]
    for k in range(n):
        if k % 2:
            yield ResetEpisode.Request(initial_state=states[k % len(states)])
        else:
            yield ResetEpisode.Request(variant=variants[k % len(variants)], use_seed=True, seed=k)


def hostile_swaps(root, outside, n):
    from dlgpd_interfaces.srv import SwapEvidence

    link = root / "escape_link"
    if not link.exists():
        link.symlink_to(outside, target_is_directory=True)
    paths = [
        ["x" * 100_000],
        ["..\x00explore_50"],  # arrives as "..": outside the root
        ["../" * 50 + "etc"],
        ["/etc"],
        ["escape_link"],
        [""],
        [],
        ["explore_50"] * 1000,
        ["no_such_bag"],
        ["a/" * 3000],
        ["\n\r\t"],
    ]
    for k in range(n):
        request = SwapEvidence.Request(
            bag_paths=paths[k % len(paths)],
            max_rollouts=int([0, 2**32 - 1, 1][k % 3]),
            model=["both", "dynamics", "x" * 100_000, ""][k % 4],
            mode=["replace", "append", "delete", "x\x00append", ""][k % 5],
        )
        if not request.bag_paths and request.mode == "append":
            request.mode = "replace"  # (a valid growth by the episodes lived so far)
        yield request


def hostile_parameter_requests(n):
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters

    values = [
        ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=math.nan),
        ParameterValue(type=ParameterType.PARAMETER_STRING, string_value="x" * 100_000),
        ParameterValue(type=ParameterType.PARAMETER_INTEGER, integer_value=-(2**63)),
        ParameterValue(type=ParameterType.PARAMETER_NOT_SET),
        ParameterValue(type=ParameterType.PARAMETER_BYTE_ARRAY, byte_array_value=[b"\x00"] * 10),
    ]
    names = ["candidates", "model", "mode", "bag", "\x00", "x" * 5000, "use_sim_time", "horizon"]
    for k in range(n):
        yield SetParameters.Request(
            parameters=[Parameter(name=names[k % len(names)], value=values[k % len(values)])]
        )


def plans(client) -> list:
    """A copy of the client's PlanInfo log (arrival, stamp, method, evidence id, action)."""
    with client._lock:
        return list(client.plan_log)


def diagnostics_of(client, name: str) -> dict:
    return client.fresh_diag(name, after=time.monotonic(), timeout=5.0)


# one rerun: in a full-suite run on a slow 2-core machine (2026-12-16, epochs 2.4x slower than
# before) the trials after the hostile phase swung up 0 of 2 once; alone it passed (150 s).
@pytest.mark.flaky(reruns=1)
def test_hostile_client_kills_no_node_and_a_trial_still_succeeds(
    reliability_root, run_graph, client, ros_probe, tmp_path
):
    from diagnostic_msgs.msg import DiagnosticArray  # noqa: F401 (the client follows it)
    from dlgpd_interfaces.msg import DynamicsSnapshot, EvidenceInfo, Latent, StepInfo
    from dlgpd_interfaces.srv import ResetEpisode, SwapEvidence
    from rcl_interfaces.srv import SetParameters
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Image
    from std_msgs.msg import Float64MultiArray

    root = reliability_root
    bag = tmp_path / "hostile_bag"
    launcher = run_graph(graph(root, bag))
    client.wait_ready(120.0)
    evidence = client.evidence.evidence_id
    before = [client.run_episode(seed=seed) for seed in TRIAL_SEEDS]
    node, rng = ros_probe.node, np.random.default_rng(0)
    qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
    latched = QoSProfile(
        depth=1,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL,
    )
    topics = [
        (Image, "camera/image_raw", hostile_images, qos),
        (StepInfo, "sim/step", hostile_steps, qos),
        (Float64MultiArray, "effort_controller/commands", hostile_commands, qos),
        (Latent, "latent", hostile_latents, qos),
        (DynamicsSnapshot, "gp_dynamics/snapshot", hostile_snapshots, latched),
        (EvidenceInfo, "gp_dynamics/evidence", hostile_evidence, latched),
    ]
    sent = {}
    for msg_type, topic, make, profile in topics:
        pub = node.create_publisher(msg_type, topic, profile)
        ros_probe.wait_for(lambda pub=pub: pub.get_subscription_count() > 0, 30, topic)
        sent[topic] = 0
        for msg in make(rng, 1000):
            pub.publish(msg)
            sent[topic] += 1
            if sent[topic] % 50 == 0:
                time.sleep(0.02)  # let the graph breathe: we test robustness, not queue depth
    services = {"sim_bridge/reset": (ResetEpisode, list(hostile_resets(100)))}
    services["gp_dynamics/swap_evidence"] = (
        SwapEvidence,
        list(hostile_swaps(root, tmp_path, 110)),
    )
    for name in NODES:
        services[f"{name}/set_parameters"] = (SetParameters, list(hostile_parameter_requests(100)))
    answers = {}
    for name, (srv_type, requests) in services.items():
        cli = node.create_client(srv_type, name)
        assert cli.wait_for_service(timeout_sec=20), name
        answers[name] = [ros_probe.call(cli, r, timeout=60.0) for r in requests]
    # every service answered every request, and refused the hostile ones
    for name in ("sim_bridge/reset", "gp_dynamics/swap_evidence"):
        assert len(answers[name]) >= 100 and not any(a.success for a in answers[name]), name
        assert all(a.message for a in answers[name]), name
    swaps = answers["gp_dynamics/swap_evidence"]
    assert all("stays in force" in a.message for a in swaps), {a.message for a in swaps}
    for name in NODES:
        requests = services[f"{name}/set_parameters"][1]
        results = [r for a in answers[f"{name}/set_parameters"] for r in a.results]
        accepted = [
            (q.parameters[0].name[:20], q.parameters[0].value.type)
            for q, r in zip(requests, results, strict=True)
            if r.successful
        ]
        assert len(results) == 100 and not accepted, (name, accepted)
    time.sleep(1.5)  # the real heartbeat and snapshot are the newest again
    # no node died, none was respawned
    assert all(launcher.child(n).starts == 1 for n in NODES), launcher.restarts()
    assert all(pid is not None for pid in launcher.pids().values()), launcher.pids()
    counts = {n: diagnostics_of(client, n) for n in NODES}
    guarded = {n: int(c.get("callback_errors", -1)) for n, c in counts.items()}
    assert all(v >= 0 for v in guarded.values()), counts  # every node reports its guard count
    # the snapshot topic keeps only the newest message (transient-local, depth 1): many hostile
    # ones are overwritten before the planner reads them; every one it read was rejected
    if "gp_dynamics/snapshot" in sent:
        assert int(counts["planner"].get("snapshots_rejected", 0)) >= 1
    assert counts["planner"]["evidence_id"] == evidence
    assert counts["gp_dynamics"]["evidence_id"] == evidence
    print(f"hostile messages {sent}; callbacks stopped by the final guard: {guarded}")
    # ... and the graph still swings the pendulum up
    # Yardstick: the same three starts before the hostile phase. (The live CEM does not swing
    # up every start on every evidence draw - the planner issue's subject - so "still
    # succeeds" means: as before, and at least once.)
    after = [client.run_episode(seed=seed) for seed in TRIAL_SEEDS]
    print(
        "trials before / after the hostile phase:",
        [round(r.total, 1) for r in before],
        [round(r.total, 1) for r in after],
    )
    assert all(len(r.rewards) == 150 and r.zero_plans == 0 for r in after), after
    assert sum(r.success for r in after) >= max(1, sum(r.success for r in before) - 1)
    # the recorded bag, garbage included, still reads into a dataset
    client.wait_for_recorder()
    from recording.dataset import load_episodes

    launcher.stop()
    data = load_episodes(bag)
    assert any(e.transitions == 149 for e in data.episodes), data.skipped


# -- SIGKILL each node ------------------------------------------------------------------------
def control_back(client, killed: float, timeout: float = 60.0) -> float:
    """When CEM control resumed after a kill: the start of the first run of >= 20 consecutive
    CEM plans (no zero plan, no gap > 0.3 s) that is still going 2.5 s after the kill (a run
    that ends earlier is the planner finishing on stale dynamics, not a recovery)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        log = [p for p in plans(client) if p[0] > killed - 0.2]
        start = None
        for i, p in enumerate(log):
            broken = p[2] != "cem" or (i and p[0] - log[i - 1][0] > 0.3)
            if broken:
                start = i if p[2] == "cem" else None
            elif start is None:
                start = i
            if start is not None and i - start + 1 >= 20 and p[0] > killed + 2.5:
                return log[start][0]
        time.sleep(0.1)
    log = [p for p in plans(client) if p[0] > killed - 0.2]
    gaps = [b[0] - a[0] for a, b in zip(log, log[1:], strict=False)]
    raise TimeoutError(
        f"CEM control did not resume within {timeout} s of the kill: {len(log)} plans since, "
        f"methods {sorted({p[2] for p in log})}, largest gap {max(gaps, default=0):.2f} s"
    )


def test_every_node_killed_mid_episode_is_respawned_and_control_resumes(
    reliability_root, run_graph, client, tmp_path
):
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rosbags.rosbag2 import Reader
    from sensor_msgs.msg import Image

    from recording.bag import read_messages, recover
    from recording.info import bag_info
    from recording.types import typestore

    chunk = 32 * 1024
    bag = tmp_path / "killed_bag"
    nodes = graph(reliability_root, bag, chunk=chunk, frames=1000)
    nodes[0]["parameters"]["mode"] = "realtime"  # 20 Hz: the robot does not wait for us
    launcher = run_graph(nodes)
    client.wait_ready(120.0)
    image_times: list[tuple[int, float]] = []
    lock = threading.Lock()

    def on_image(msg):
        with lock:
            image_times.append((stamp_ns(msg.header.stamp), time.monotonic()))

    client.node.create_subscription(
        Image,
        "camera/image_raw",
        on_image,
        QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE),
    )
    result = {}
    runner = threading.Thread(target=lambda: result.setdefault("ep", client.run_episode(7)))
    runner.start()
    kills = {}
    control_back(client, time.monotonic())  # planning before the first kill
    for name in ("recorder", "latent_encoder", "planner", "gp_dynamics"):
        child = launcher.child(name)
        old_pid = child.process.pid
        os.killpg(old_pid, signal.SIGKILL)
        killed = time.monotonic()
        while not (child.process.pid != old_pid and child.process.poll() is None):
            assert time.monotonic() - killed < 10, f"{name} not respawned"
            time.sleep(0.01)
        respawned = time.monotonic() - killed
        resumed = control_back(client, killed)
        kills[name] = {"at": killed, "respawn_s": respawned, "control_back_s": resumed - killed}
        assert runner.is_alive(), f"the episode ended before control came back after {name}"
    runner.join(timeout=300)
    record = result["ep"]
    assert len(record.rewards) == 999 and not record.lost
    # the sim (the robot) dies mid-episode: that episode is lost, the next one is controlled
    runner = threading.Thread(target=lambda: result.update(lost=client.run_episode(8)))
    runner.start()
    control_back(client, time.monotonic())
    sim = launcher.child("sim_bridge")
    old_pid = sim.process.pid
    os.killpg(old_pid, signal.SIGKILL)
    killed = time.monotonic()
    while not (sim.process.pid != old_pid and sim.process.poll() is None):
        assert time.monotonic() - killed < 10, "sim_bridge not respawned"
        time.sleep(0.01)
    kills["sim_bridge"] = {"at": killed, "respawn_s": time.monotonic() - killed}
    runner.join(timeout=60)
    assert "sim_bridge restarted" in result["lost"].lost, result["lost"]
    after_sim = client.run_episode(9)
    assert len(after_sim.rewards) == 999 and not after_sim.lost
    assert sum(1 for p in plans(client) if p[0] > killed and p[2] == "cem") >= 900
    kills["sim_bridge"]["control_back_s"] = (
        min(p[0] for p in plans(client) if p[0] > killed and p[2] == "cem") - killed
    )
    print({n: {k: round(v, 2) for k, v in d.items() if k != "at"} for n, d in kills.items()})
    assert all(k["respawn_s"] <= 2.0 for k in kills.values()), kills
    assert launcher.restarts() == {n: 1 for n in kills}
    client.wait_for_recorder()
    stopping = time.monotonic()  # the realtime sim publishes on while the graph stops
    codes = launcher.stop()
    # the bag: the killed recorder's file repaired and kept, the respawned one's continues it
    info = bag_info(bag)
    assert info["recorder_restarts"] == 1 and len(info["files"]) >= 2, info["files"]
    assert recover(bag).rewritten == [], (codes, node_log(launcher, "recorder")[-3000:])
    with Reader(bag) as reader:
        assert reader.message_count == sum(f["messages"] for f in info["files"])
    store = typestore()
    stamps = {
        stamp_ns(store.deserialize_cdr(m.data, m.msgtype).header.stamp)
        for m in read_messages(bag, topics={"/camera/image_raw"})
    }
    killed_at = kills["recorder"]["at"]
    with lock:
        seen = list(image_times)
    before = [t for t, arrival in seen if arrival < killed_at - 0.5]
    after = [t for t, arrival in seen if killed_at + 5.0 < arrival < stopping - 0.5]
    lost_before_kill = [t for t in before if t not in stamps]
    # everything that reached the recorder up to its last complete chunk is in the bag
    assert len(lost_before_kill) * 64 * 64 * 3 <= 2 * chunk, len(lost_before_kill)
    missing = [t for t in after if t not in stamps]
    assert after and not missing, (len(after), missing[:20])  # the respawned one records again
    print(
        f"recorder kill: {len(lost_before_kill)} frames lost from before the kill, gap "
        f"{[f.get('gap_s') for f in info['files'] if f.get('continued_after_crash')]} s"
    )
