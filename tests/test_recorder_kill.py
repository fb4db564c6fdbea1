"""SIGKILL the real recorder node mid-run: every complete chunk is recovered, at most one is lost."""

import os
import signal
import time

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from rosbags.rosbag2 import Reader

from recording.bag import read_messages, recover
from recording.types import typestore

pytestmark = pytest.mark.slow

CHUNK = 32 * 1024


def test_killed_recorder_loses_at_most_one_chunk(run_graph, ros_probe, tmp_path):
    bag = tmp_path / "killed"
    counts: dict[str, int] = {}

    def on_diag(msg):
        for status in msg.status:
            if "recorder" in status.name:
                counts.update(
                    {
                        kv.key[6:]: int(kv.value)
                        for kv in status.values
                        if kv.key.startswith("count:")
                    }
                )

    ros_probe.node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, 50)
    launcher = run_graph(
        [
            {
                "name": "recorder",
                "package": "recording",
                "executable": "recorder",
                "parameters": {"bag": str(bag), "chunk_size": CHUNK, "max_file_mb": 0.03},
            },
            {
                "name": "sim_bridge",
                "package": "sim_bridge",
                "executable": "sim_bridge",
                "parameters": {
                    "mode": "lockstep",
                    "wait_for_subscribers": 2,
                    "command_timeout": 120.0,
                    "episode_frames": 30,
                },
            },
            {
                "name": "planner",
                "package": "planner",
                "executable": "planner",
                "parameters": {"policy": "random"},
            },
        ]
    )
    ros_probe.wait_for(lambda: counts.get("/camera/image_raw", 0) > 250, 60, "250 frames")
    # Freeze the graph: the planner stops answering, so the lockstep sim stops stepping.
    planner = launcher.child("planner").process
    os.kill(planner.pid, signal.SIGSTOP)
    try:
        stable, last = 0, None
        while stable < 4:  # the recorder's counts (every 0.5 s) have settled
            time.sleep(0.5)
            snapshot = dict(counts)
            stable = stable + 1 if snapshot == last else 0
            last = snapshot
        recorder = launcher.child("recorder").process
        os.kill(recorder.pid, signal.SIGKILL)
        recorder.wait(timeout=5)
    finally:
        os.kill(planner.pid, signal.SIGCONT)
    handed = dict(last)
    files = sorted(bag.glob("*.mcap"))
    assert len(files) >= 2, "the bag should have been split into several files"
    assert not (bag / "metadata.yaml").exists()

    recovered: dict[str, list] = {}
    sizes: dict[str, int] = {}
    for m in read_messages(bag):
        recovered.setdefault(m.topic, []).append(m)
        sizes[m.topic] = max(sizes.get(m.topic, 0), len(m.data))
    store = typestore()
    stamps = [
        store.deserialize_cdr(m.data, m.msgtype).header.stamp
        for m in recovered["/camera/image_raw"]
    ]
    ns = np.array([s.sec * 10**9 + s.nanosec for s in stamps])
    assert ns[0] == 0 and np.all(np.diff(ns) > 0), "frames are a gap-free prefix"
    lost_bytes = 0
    for topic, n in handed.items():
        got = len(recovered.get(topic, []))
        assert got <= n
        lost_bytes += (n - got) * (sizes.get(topic, 0) + 31)
    largest = max(sizes.values()) + 31
    print(f"handed {handed}, lost {lost_bytes} B (chunk {CHUNK} B), files {len(files)}")
    assert lost_bytes <= CHUNK + largest, f"lost {lost_bytes} bytes, more than one chunk"

    report = recover(bag)
    with Reader(bag) as reader:
        assert reader.message_count == report.messages == sum(map(len, recovered.values()))
