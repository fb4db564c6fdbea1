"""The first frame reaches the bag on every topic: a sim with ``wait_for_recorder`` holds its
first frame until a late recorder reads (and has matched) every topic it publishes."""

import time

import pytest
from diagnostic_msgs.msg import DiagnosticArray

from recording.bag import read_messages
from recording.types import typestore

pytestmark = pytest.mark.slow

FRAMES = 20
SIM_TOPICS = ("/camera/image_raw", "/camera/camera_info", "/joint_states", "/sim/step", "/clock")


def sim_node(**parameters) -> dict:
    return {
        "name": "sim_bridge",
        "package": "sim_bridge",
        "executable": "sim_bridge",
        "parameters": {
            "mode": "lockstep",
            "episode_frames": FRAMES,
            "max_episodes": 1,
            "command_timeout": 30.0,
            "wait_for_subscribers": 1,  # the planner: the episode runs as soon as it is there
            "wait_for_recorder": True,
        }
        | parameters,
    }


PLANNER = {
    "name": "planner",
    "package": "planner",
    "executable": "planner",
    "parameters": {"policy": "random"},
}


def stamp_ns(data: bytes, msgtype: str) -> int:
    msg = typestore().deserialize_cdr(data, msgtype)
    t = msg.clock if msgtype.endswith("Clock") else msg.header.stamp
    return t.sec * 10**9 + t.nanosec


def test_a_late_recorder_still_gets_the_first_frame(run_graph, ros_probe, tmp_path):
    counts: dict[str, int] = {}

    def on_diag(msg):
        for status in msg.status:
            if "recorder" in status.name:
                counts.update(
                    {kv.key[6:]: int(kv.value) for kv in status.values if kv.key[:6] == "count:"}
                )

    ros_probe.node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, 50)
    run_graph([sim_node(), PLANNER])
    time.sleep(4.0)  # without the wait the sim would have run its whole episode by now
    bag = tmp_path / "late"
    recorder = run_graph(
        [
            {
                "name": "recorder",
                "package": "recording",
                "executable": "recorder",
                "parameters": {"bag": str(bag)},
            }
        ]
    )
    ros_probe.wait_for(
        lambda: (
            counts.get("/camera/image_raw", 0) >= FRAMES
            and counts.get("/joint_states", 0) >= FRAMES
            and counts.get("/sim/step", 0) >= FRAMES
        ),
        60,
        f"{FRAMES} recorded frames",
    )
    recorder.stop()
    stamps: dict[str, list[int]] = {}
    for m in read_messages(bag, set(SIM_TOPICS)):
        stamps.setdefault(m.topic, []).append(stamp_ns(m.data, m.msgtype))
        # the publish time is the sender's (DDS source timestamp): sent before it was received
        assert 0 < m.publish_time <= m.log_time, (m.topic, m.publish_time, m.log_time)
    dt_ns = 50_000_000
    for topic in SIM_TOPICS:
        got = sorted(stamps.get(topic, []))
        assert got == [k * dt_ns for k in range(FRAMES)], f"{topic}: stamps {got[:3]}..."


def test_without_a_recorder_the_sim_starts_after_its_timeout_and_counts_it(run_graph, ros_probe):
    diag: dict[str, int] = {}

    def on_diag(msg):
        for status in msg.status:
            if "sim_bridge" in status.name:
                diag.update({kv.key: int(kv.value) for kv in status.values})

    ros_probe.node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, 50)
    launcher = run_graph([sim_node(start_timeout=1.0), PLANNER])
    ros_probe.wait_for(lambda: diag.get("episodes", 0) >= 1, 60, "the episode")
    ros_probe.wait_for(lambda: diag.get("frames", 0) >= FRAMES, 60, "the frames")
    assert diag["recorder_unmatched_starts"] == 1
    log = launcher.child("sim_bridge").log_path.read_text()
    assert "recorder not matched" in log and "starting anyway" in log
