"""The keyboard labeller through a real pseudo-terminal: keys -> SparseLabel, undo, refusals,
the terminal's mode restored after SIGTERM, and a clear refusal without a terminal."""

import json
import math
import os
import pty
import select
import shutil
import signal
import subprocess
import termios
import time
from collections import Counter

import pytest
from diagnostic_msgs.msg import DiagnosticArray
from dlgpd_interfaces.msg import SparseLabel, StepInfo
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

from conftest import REPO

pytestmark = pytest.mark.slow
EXE = REPO / "ros_ws" / "install" / "labeler" / "lib" / "labeler" / "labeler"
QOS = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
LATCHED = QoSProfile(
    depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL
)
MODEL_DIR = REPO / "models" / "pendulum"  # the shipped model: it has no success.json


class PtyNode:
    """The labeler with a pty as its controlling terminal (pty.fork: setsid + the slave)."""

    def __init__(self, *params: str) -> None:
        args = [str(EXE), "--ros-args"] + [x for p in params for x in ("-p", p)]
        self.pid, self.master = pty.fork()
        if self.pid == 0:  # the child: its controlling terminal is the pty
            os.execv(args[0], args)
        self.output = b""

    def read(self, seconds: float = 0.2) -> str:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            ready = select.select([self.master], [], [], 0.05)[0]
            if ready:
                try:
                    self.output += os.read(self.master, 4096)
                except OSError:
                    break
        return self.output.decode(errors="replace")

    def wait_for(self, text: str, timeout: float = 30.0) -> None:
        deadline = time.monotonic() + timeout
        while text not in self.read(0.1):
            assert time.monotonic() < deadline, f"no {text!r} in {self.output[-2000:]!r}"

    def type(self, keys: str) -> None:
        os.write(self.master, keys.encode())

    def lflag(self) -> int:
        return termios.tcgetattr(self.master)[3]

    def stop(self, sig=signal.SIGTERM) -> int:
        os.kill(self.pid, sig)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            self.read(0.05)
            pid, status = os.waitpid(self.pid, os.WNOHANG)
            if pid:
                return os.waitstatus_to_exitcode(status)
        os.kill(self.pid, signal.SIGKILL)
        os.waitpid(self.pid, 0)
        raise AssertionError("the labeler did not stop within 10 s")


class FakeSim:
    def __init__(self, probe) -> None:
        self.probe = probe
        self.pub = probe.node.create_publisher(StepInfo, "sim/step", QOS)
        self.labels: list = []
        self.diag: dict = {}
        probe.node.create_subscription(
            SparseLabel, "labeler/sparse_reward", self.labels.append, QOS
        )
        probe.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, 10)

    def _on_diag(self, msg) -> None:
        for status in msg.status:
            if "labeler" in status.name:
                self.diag = {kv.key: kv.value for kv in status.values}

    def step(self, episode: int, k: int, end: bool = False) -> None:
        msg = StepInfo(episode=episode, step=k, episode_end=end, task="pendulum")
        msg.header.stamp.sec, msg.header.stamp.nanosec = (
            episode * 100 + k // 20,
            (k % 20) * 50_000_000,
        )
        self.pub.publish(msg)
        time.sleep(0.01)

    def episode(self, episode: int, frames: int = 30, before=None) -> None:
        for k in range(frames):
            if before and k in before:
                before[k]()
                time.sleep(0.15)  # the node reads keys every 20 ms
            self.step(episode, k, end=k == frames - 1)

    def wait_labels(self, n: int) -> list:
        self.probe.wait_for(lambda: len(self.labels) >= n, 10, f"{n} labels")
        time.sleep(0.2)
        return list(self.labels)


def stamps(episode, frames):
    return [(episode * 100 + k // 20, (k % 20) * 50_000_000) for k in frames]


def start(ros_probe, *params) -> tuple[PtyNode, FakeSim]:
    sim = FakeSim(ros_probe)
    node = PtyNode(*params)
    node.wait_for("sent 0")
    ros_probe.wait_for(
        lambda: (
            ros_probe.node.count_publishers("labeler/sparse_reward") >= 1
            and sim.pub.get_subscription_count() >= 1
        ),
        30,
        "the labeler",
    )
    time.sleep(0.5)
    return node, sim


def test_episode_mode_keys_undo_refusals_and_the_terminal_restored(ros_probe):
    node, sim = start(ros_probe, "mode:=episode")
    try:
        assert not node.lflag() & termios.ICANON and not node.lflag() & termios.ECHO
        node.type("f")  # no episode in progress yet: refused, counted
        node.wait_for("no episode running")
        sim.episode(0, before={10: lambda: node.type("s")})
        labels = sim.wait_labels(5)
        assert [(m.label, m.episode, m.source) for m in labels] == [(1, 0, "keyboard")] * 5
        got = [(m.header.stamp.sec, m.header.stamp.nanosec) for m in labels]
        assert got == stamps(0, range(25, 30))
        sim.episode(1, before={5: lambda: node.type("s"), 8: lambda: node.type("u")})
        assert [m.label for m in sim.wait_labels(10)[5:]] == [0] * 5
        sim.step(2, 7)
        sim.step(2, 3)  # the step index went backwards: malformed, counted
        ros_probe.wait_for(lambda: int(sim.diag.get("steps_rejected", 0)) >= 1, 5, "diagnostics")
        assert int(sim.diag["presses_without_episode"]) == 1
        assert "ep 2 step 7" in node.read(0.3)
    finally:
        code = node.stop(signal.SIGTERM)
    assert code == 0
    assert node.lflag() & termios.ICANON and node.lflag() & termios.ECHO, "terminal restored"


def test_frame_mode_labels_the_frames_after_a_press(ros_probe):
    node, sim = start(ros_probe, "mode:=frame", "window:=0.2")
    try:
        sim.episode(0, before={12: lambda: node.type("s")})
        labels = sim.wait_labels(1)
        assert labels and {m.label for m in labels} == {1}
        # the press came before frame 12: the frames published within 0.2 s after it
        frames = [
            m.header.stamp.nanosec // 50_000_000 + 20 * (m.header.stamp.sec % 100) for m in labels
        ]
        assert (
            frames[0] == 12 and frames == list(range(12, 12 + len(frames))) and len(frames) <= 20
        )
        node.type("q")  # q quits cleanly too
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            node.read(0.05)
            pid, status = os.waitpid(node.pid, os.WNOHANG)
            if pid:
                assert os.waitstatus_to_exitcode(status) == 0
                break
        else:
            raise AssertionError("q did not stop the labeler")
    finally:
        try:
            os.kill(node.pid, signal.SIGKILL)
            os.waitpid(node.pid, 0)
        except (ProcessLookupError, ChildProcessError):
            pass


def test_without_a_terminal_it_refuses_with_a_reason(ros_domain):
    proc = subprocess.run(
        [str(EXE)],
        stdin=subprocess.DEVNULL,
        capture_output=True,
        text=True,
        timeout=60,
        start_new_session=True,  # no controlling terminal, as under `dlgpd up`
    )
    assert proc.returncode == 2
    assert "no controlling terminal" in proc.stderr and "dlgpd label" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_scripted_labels_are_recorded_and_joined_to_their_frames(run_graph, ros_probe, tmp_path):
    """sim (lockstep) + random planner + scripted labeller (episode mode) + recorder: each
    episode's last five frames carry its label in the dataset, and bag info counts them."""
    from recording.dataset import load_episodes
    from recording.info import bag_info

    bag = tmp_path / "labelled"
    labelled_run(run_graph, ros_probe, bag, "random", "episode")
    dataset = load_episodes(bag)
    assert len(dataset.episodes) == 8
    labelled = [e for e in dataset.episodes if (e.labels >= 0).any()]
    assert len(labelled) == 8
    for e in labelled:
        marks = e.labels
        assert (marks[-5:] >= 0).all() and (marks[:-5] == -1).all()
        assert len(set(marks[-5:].tolist())) == 1  # one label per episode
    info = bag_info(bag)
    (counts,) = info["labels"].values()
    assert counts.get("solved", 0) + counts.get("failed", 0) == 5 * len(labelled)


def labelled_run(run_graph, probe, bag, initial_state, mode, episodes=8, seed=5):
    """Scripted labels on a random-policy lockstep run, recorded. The sim idles until the
    probe sees the labeller and the recorder on the graph (a late joiner misses labels)."""
    from dlgpd_interfaces.srv import ResetEpisode

    launcher = run_graph(
        [
            {
                "name": "labeler",
                "package": "labeler",
                "executable": "labeler",
                "parameters": {"source": "scripted", "mode": mode, "delay": 0.0, "window": 0.001},
            },
            {
                "name": "recorder",
                "package": "recording",
                "executable": "recorder",
                "parameters": {"bag": str(bag)},
            },
            {
                "name": "planner",
                "package": "planner",
                "executable": "planner",
                "parameters": {"policy": "random", "seed": seed},
            },
            {
                "name": "sim_bridge",
                "package": "sim_bridge",
                "executable": "sim_bridge",
                "parameters": {
                    "mode": "lockstep",
                    "episode_frames": 30,
                    "max_episodes": episodes,
                    "wait_for_subscribers": 2,
                    "start_timeout": 60.0,
                    "initial_state": initial_state,
                    "autostart": False,
                },
            },
        ]
    )
    reset = probe.node.create_client(ResetEpisode, "sim_bridge/reset")
    node = probe.node
    probe.wait_for(
        lambda: (
            reset.service_is_ready()
            and node.count_subscribers("/sim/step") >= 2  # labeller, recorder
            and node.count_subscribers("/joint_states") >= 2
            and node.count_subscribers("/labeler/sparse_reward") >= 1  # recorder
            and node.count_subscribers("/camera/image_raw") >= 2  # planner, recorder
            and node.count_publishers("/effort_controller/commands") >= 1
        ),
        60.0,
        "the labelling graph",
    )
    time.sleep(1.0)  # seen from the probe; let the nodes' own endpoints match too
    response = probe.call(reset, ResetEpisode.Request(use_seed=True, seed=seed))
    assert response.success, response.message
    deadline = time.monotonic() + 120
    while (
        f"finished {episodes} episode(s)" not in (launcher.log_dir / "sim_bridge.log").read_text()
    ):
        assert time.monotonic() < deadline, "the sim did not finish"
        time.sleep(0.2)
    time.sleep(2.0)
    launcher.stop()
    return launcher


def train_success(run_graph, probe, tmp_path):
    """Goal-state episodes labelled frame by frame (solved frames: 1) and exploration episodes
    labelled by SOLAR's episode rule (mostly 0): the success model ranks held-out frames."""
    import json

    from conftest import MODEL

    goal, explore = tmp_path / "goal", tmp_path / "explore"
    labelled_run(run_graph, probe, goal, "goal", "frame")
    labelled_run(run_graph, probe, explore, "random", "episode", episodes=16, seed=6)
    model = tmp_path / "model"
    shutil.copytree(MODEL, model)
    proc = subprocess.run(
        [
            str(REPO / "dlgpd"),
            "train-reward",
            "--model",
            str(model),
            "--bags",
            str(goal),
            str(explore),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    record = json.loads((model / "success.json").read_text())
    assert record["labels"]["solved"] >= 20 and record["labels"]["failed"] >= 40, record["labels"]
    assert record["held_out"]["auc"] > 0.8, record["held_out"]
    assert (
        record["model_checkpoint_id"]
        == json.loads((model / "model.json").read_text())["checkpoint_id"]
    )
    assert "held-out AUC" in proc.stdout
    return model / "success.json"


def test_success_model_from_labels_and_the_planner_planning_on_it(
    run_graph, evidence_bags, ros_probe, tmp_path
):
    """train-reward on scripted labels ranks held-out frames; with reward: labels in the live
    graph gp_dynamics publishes no recorded reward (a zero reward GP and the success model in
    the snapshot), every plan's predicted return is a sum of log probabilities (<= 0), a
    labelled bag swapped in as reward evidence refits the success model, and gp_dynamics
    without a usable success model refuses to start."""
    from dlgpd_interfaces.msg import DynamicsSnapshot, PlanInfo
    from dlgpd_interfaces.srv import SwapEvidence

    from conftest import control_nodes
    from dlgpd_bringup.control import GraphClient

    trained = train_success(run_graph, ros_probe, tmp_path)
    # gp_dynamics starts from a different success model than these bags give (weights halved),
    # so that swapping the bags in as reward evidence visibly refits it
    record = json.loads(trained.read_text())
    record["success_model"]["weights"] = [w / 2 for w in record["success_model"]["weights"]]
    success = tmp_path / "start_success.json"
    success.write_text(json.dumps(record))
    plans, snapshots = [], []
    info = ros_probe.node.create_subscription(PlanInfo, "planner/info", plans.append, QOS)
    ros_probe.node.create_subscription(
        DynamicsSnapshot, "gp_dynamics/snapshot", snapshots.append, LATCHED
    )
    # the labelled bags join the evidence root, to be swapped in as reward evidence
    labelled = [f"{name}_{tmp_path.name}" for name in ("goal", "explore")]
    for name, target in zip(("goal", "explore"), labelled, strict=True):
        shutil.copytree(tmp_path / name, evidence_bags["root"] / target)
    nodes = control_nodes(
        evidence_bags["root"],
        frames=40,
        rollouts=8,
        dynamics={"reward": "labels", "success_model": str(success)},
        sim={"publish_reward": False},  # no dense reward leaves the sim
    )
    steps = []
    ros_probe.node.create_subscription(StepInfo, "sim/step", steps.append, QOS)
    run_graph(nodes)
    client = GraphClient()
    try:
        client.wait_ready(120.0)
        # every plan of the episode is counted: the probe's reader matched the planner's writer
        ros_probe.wait_for(lambda: info.get_publisher_count() >= 1, 30.0, "planner/info")
        record = client.run_episode(3)
        ros_probe.wait_for(lambda: snapshots, 10.0, "a snapshot")
        first = snapshots[-1]
        swap = ros_probe.node.create_client(SwapEvidence, "gp_dynamics/swap_evidence")
        response = ros_probe.call(swap, SwapEvidence.Request(bag_paths=labelled, model="reward"))
        refused = ros_probe.call(
            swap, SwapEvidence.Request(bag_paths=["explore_standard"], model="reward")
        )
    finally:
        client.close()
    assert len(record.rewards) == 39
    # the sim sent no reward; the trial's true return comes from the ground truth
    assert steps and all(math.isnan(s.reward) for s in steps)
    assert all(math.isfinite(r) and r <= 0 for r in record.rewards)
    planned = [p for p in plans if p.method != "zero"]
    assert len(planned) >= 30, (len(plans), Counter(p.method for p in plans))
    returns = [p.predicted_return for p in planned]
    assert all(r <= 0.0 for r in returns), returns[:5]
    assert first.reward_source == "labels" and json.loads(first.success_model)["weights"]
    assert not any(first.reward.weights), "a recorded reward reached the snapshot"
    assert response.success, response.message
    assert response.evidence_id != first.evidence_id and "success model fitted" in response.message
    ros_probe.wait_for(lambda: snapshots[-1].evidence_id == response.evidence_id, 10.0, "swap")
    assert snapshots[-1].success_model != first.success_model
    assert snapshots[-1].transition.weights == first.transition.weights
    assert not refused.success and "cannot fit a success model" in refused.message
    assert response.evidence_id in refused.message  # the swapped version stays in force
    missing = subprocess.run(
        [
            str(REPO / "ros_ws/install/gp_dynamics/lib/gp_dynamics/gp_dynamics"),
            "--ros-args",
            "-p",
            f"model:={MODEL_DIR}",
            "-p",
            "reward:=labels",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert missing.returncode != 0 and "success.json" in missing.stderr + missing.stdout
