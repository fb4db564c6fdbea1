"""sim_bridge as a real process: bad effort commands and bad reset requests never crash it."""

import math

import pytest
from diagnostic_msgs.msg import DiagnosticArray
from dlgpd_interfaces.msg import Latent, StepInfo
from dlgpd_interfaces.srv import ResetEpisode
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Image, JointState
from std_msgs.msg import Float64MultiArray

from conftest import MODEL, node_log

QOS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
SIM = {
    "name": "sim_bridge",
    "package": "sim_bridge",
    "executable": "sim_bridge",
    "parameters": {
        "mode": "lockstep",
        "wait_for_subscribers": 1,
        "command_timeout": 5.0,
        "episode_frames": 200,
        "initial_state": "swingup",
    },
}


class SimProbe:
    def __init__(self, probe):
        node = probe.node
        self.probe = probe
        self.frames, self.steps, self.joints, self.diag = [], [], [], {}
        node.create_subscription(Image, "camera/image_raw", self.frames.append, QOS)
        node.create_subscription(StepInfo, "sim/step", self.steps.append, QOS)
        node.create_subscription(JointState, "joint_states", self.joints.append, QOS)
        node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, 10)
        self.commands = node.create_publisher(Float64MultiArray, "effort_controller/commands", QOS)
        self.reset = node.create_client(ResetEpisode, "sim_bridge/reset")

    def _on_diag(self, msg):
        for status in msg.status:
            if "sim_bridge" in status.name:
                self.diag = {kv.key: int(kv.value) for kv in status.values}

    def send_and_step(self, data):
        """Answer the newest frame with ``data``; return the StepInfo of that step."""
        n = len(self.steps)
        self.commands.publish(Float64MultiArray(data=data))
        self.probe.wait_for(lambda: len(self.steps) > n, 10, "StepInfo after a command")
        return self.steps[n]


@pytest.fixture
def sim(run_graph, ros_probe):
    sim_probe = SimProbe(ros_probe)
    launcher = run_graph([SIM])
    ros_probe.wait_for(lambda: len(sim_probe.frames) >= 1, 30, "the first frame")
    sim_probe.launcher = launcher
    return sim_probe


def test_bad_commands_are_sanitised_and_counted(sim):
    cases = [
        ([0.5], 0.5),
        ([float("nan")], 0.0),
        ([float("inf")], 0.0),
        ([-float("inf")], 0.0),
        ([5.0], 2.0),
        ([-7.0], -2.0),
        ([1.0, 2.0], 0.0),
        ([], 0.0),
        ([1.5], 1.5),
    ]
    for data, expected in cases:
        step = sim.send_and_step(data)
        assert list(step.effort) == [expected], f"command {data}"
        assert math.isfinite(step.reward)
    sim.probe.wait_for(
        lambda: sim.diag.get("commands_received", 0) >= len(cases), 5, "diagnostics"
    )
    assert sim.diag["commands_nonfinite"] == 3
    assert sim.diag["commands_clipped"] == 2
    assert sim.diag["commands_length"] == 2
    assert sim.diag["loop_errors"] == 0
    # the readers each publisher has matched, seen from the publisher (the probe is the one
    # reader of the frames and steps; no one reads /clock); the graph's plumbing is left out
    readers = {k: v for k, v in sim.diag.items() if k.startswith("readers:")}
    assert readers["readers:/camera/image_raw"] == readers["readers:/sim/step"] == 1
    assert readers["readers:/clock"] == 0 and "readers:/diagnostics" not in readers
    assert sim.launcher.running() == ["sim_bridge"]
    assert "bad effort command" in node_log(sim.launcher, "sim_bridge")


def test_bad_reset_requests_fail_cleanly(sim):
    bad = [
        ResetEpisode.Request(initial_state=[0.1, 0.2, 0.3]),
        ResetEpisode.Request(initial_state=[float("nan"), 0.0]),
        ResetEpisode.Request(initial_state=[0.0, 20.0]),
        ResetEpisode.Request(variant="heavy_pole"),
    ]
    sim.probe.wait_for(sim.reset.service_is_ready, 10, "the reset service")
    for request in bad:
        response = sim.probe.call(sim.reset, request)
        assert not response.success and response.message, request
    step = sim.send_and_step([0.0])  # still stepping the same episode
    assert step.episode == 0 and not step.episode_end

    n_joints = len(sim.joints)
    response = sim.probe.call(
        sim.reset, ResetEpisode.Request(initial_state=[0.3, -1.0], variant="mass_1.5")
    )
    assert response.success and response.episode == 1
    # wake the lockstep wait; a command that arrives before the new episode's first frame is
    # not its answer (a slow machine), so send again until episode 1 steps
    for _ in range(50):
        sim.commands.publish(Float64MultiArray(data=[0.0]))
        try:
            sim.probe.wait_for(lambda: any(s.episode == 1 for s in sim.steps), 0.4, "ep 1")
            break
        except TimeoutError:
            continue
    else:
        raise TimeoutError("episode 1 never stepped")
    truncated = [s for s in sim.steps if s.episode == 0 and s.episode_end]
    assert truncated and truncated[0].truncated
    sim.probe.wait_for(
        lambda: any(abs(j.position[0] - 0.3) < 1e-9 for j in sim.joints[n_joints:]),
        5,
        "joint_states at the requested initial state",
    )
    first = next(j for j in sim.joints[n_joints:] if abs(j.position[0] - 0.3) < 1e-9)
    assert first.velocity[0] == pytest.approx(-1.0)
    assert next(s for s in sim.steps if s.episode == 1).variant == "mass_1.5"
    sim.probe.wait_for(lambda: sim.diag.get("resets_rejected", 0) == 4, 5, "diagnostics")
    assert sim.launcher.running() == ["sim_bridge"]


def test_lockstep_publishes_an_unanswered_frame_again_and_never_steps_on_zero(
    run_graph, ros_probe
):
    probe = SimProbe(ros_probe)
    sim = dict(SIM, parameters=dict(SIM["parameters"], command_timeout=0.3))
    launcher = run_graph([sim])
    ros_probe.wait_for(lambda: len(probe.frames) >= 3, 30, "the first frame, published again")
    assert not probe.steps, "the sim stepped without a command"
    stamps = {(f.header.stamp.sec, f.header.stamp.nanosec) for f in probe.frames}
    assert len(stamps) == 1 and len({bytes(f.data) for f in probe.frames}) == 1
    step = probe.send_and_step([0.7])
    assert list(step.effort) == [0.7] and step.step == 0
    ros_probe.wait_for(lambda: probe.diag.get("command_timeouts", 0) >= 2, 5, "diagnostics")
    assert "publishing it again" in node_log(launcher, "sim_bridge")


def test_a_repeated_frame_gets_its_latent_again(run_graph, ros_probe):
    """Lockstep control survives a lost answer: the sim repeats the frame, the encoder repeats
    the frame's latent (instead of dropping the duplicate), so a planner can answer it."""
    probe = SimProbe(ros_probe)
    latents = []
    ros_probe.node.create_subscription(Latent, "latent", latents.append, QOS)
    sim = dict(SIM, parameters=dict(SIM["parameters"], command_timeout=0.5))
    encoder = {
        "name": "latent_encoder",
        "package": "latent_encoder",
        "executable": "latent_encoder",
        "parameters": {"model": MODEL},
    }
    sim["parameters"]["wait_for_subscribers"] = 2
    run_graph([encoder, sim])
    ros_probe.wait_for(lambda: len(latents) >= 3, 60, "the first latent, published again")
    stamps = {(m.header.stamp.sec, m.header.stamp.nanosec) for m in latents}
    assert len(stamps) == 1 and len({tuple(m.mean) for m in latents}) == 1
    assert latents[0].episode == 0 and latents[0].step == 0
    probe.send_and_step([0.3])
    ros_probe.wait_for(lambda: any(m.step == 1 for m in latents), 10, "the next latent")


def test_a_two_joint_task_publishes_every_joint_and_takes_two_efforts(run_graph, ros_probe):
    """`task: reacher`: joint_states names both joints, a 2-effort command is applied as sent
    (the StepInfo says which task), a 1-effort command is zeros and counted, and a reset takes
    both positions then both velocities."""
    probe = SimProbe(ros_probe)
    params = dict(SIM["parameters"], task="reacher", variant="swapped_motors")
    launcher = run_graph([dict(SIM, parameters=params)])
    ros_probe.wait_for(lambda: len(probe.frames) >= 1 and probe.joints, 30, "the first frame")
    assert list(probe.joints[0].name) == ["shoulder", "elbow"]
    assert len(probe.joints[0].position) == len(probe.joints[0].velocity) == 2
    step = probe.send_and_step([0.25, -2.0])
    assert list(step.effort) == [0.25, -1.0] and step.task == "reacher"
    assert step.variant == "swapped_motors" and math.isfinite(step.reward) and step.reward < 0
    assert list(probe.send_and_step([0.5]).effort) == [0.0, 0.0]
    ros_probe.wait_for(probe.reset.service_is_ready, 10, "the reset service")
    refused = ros_probe.call(probe.reset, ResetEpisode.Request(initial_state=[0.1, 0.2]))
    assert not refused.success and "shoulder position, elbow position" in refused.message
    n_joints = len(probe.joints)
    ok = ros_probe.call(probe.reset, ResetEpisode.Request(initial_state=[0.1, 0.2, 0.3, -0.4]))
    assert ok.success
    probe.commands.publish(Float64MultiArray(data=[0.0, 0.0]))  # wakes the lockstep wait
    ros_probe.wait_for(
        lambda: any(abs(j.position[0] - 0.1) < 1e-9 for j in probe.joints[n_joints:]),
        10,
        "joint_states at the requested state",
    )
    first = next(j for j in probe.joints[n_joints:] if abs(j.position[0] - 0.1) < 1e-9)
    assert list(first.position) == pytest.approx([0.1, 0.2])
    assert list(first.velocity) == pytest.approx([0.3, -0.4])
    ros_probe.wait_for(lambda: probe.diag.get("commands_length", 0) >= 1, 5, "diagnostics")
    assert probe.diag["loop_errors"] == 0 and launcher.running() == ["sim_bridge"]
