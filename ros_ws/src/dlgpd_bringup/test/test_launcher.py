"""Graph launcher: YAML validation, environment, signals, respawn, no orphan processes."""

import os
import re
import signal
import subprocess
import sys
import time

import pytest
import yaml

from conftest import REPO
from dlgpd_bringup.launcher import parse_graph, ros_environment

GRAPH = {
    "nodes": [
        {
            "name": "sim_bridge",
            "package": "sim_bridge",
            "executable": "sim_bridge",
            "parameters": {"mode": "realtime", "initial_state": "swingup", "episode_frames": 100},
        },
        {
            "name": "planner",
            "package": "planner",
            "executable": "planner",
            "respawn": True,
            "respawn_delay": 0.5,
            "parameters": {"policy": "zero"},
        },
    ]
}


def test_graph_validation_names_the_problem():
    with pytest.raises(ValueError, match="non-empty 'nodes' list"):
        parse_graph({"nodes": []})
    with pytest.raises(ValueError, match=r"nodes\[0\] lacks \['executable'\]"):
        parse_graph({"nodes": [{"name": "a", "package": "b"}]})
    with pytest.raises(ValueError, match="unknown keys"):
        parse_graph({"nodes": [{"name": "a", "package": "b", "executable": "c", "prams": {}}]})
    with pytest.raises(ValueError, match="used twice"):
        parse_graph({"nodes": [GRAPH["nodes"][0], GRAPH["nodes"][0]]})
    graph = parse_graph(GRAPH | {"namespace": "robot1"})
    assert graph.namespace == "robot1" and graph.nodes[1].respawn


def test_environment_defaults_to_loopback_and_respects_the_user():
    env = ros_environment({})
    assert env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    assert env["ROS_DOMAIN_ID"] == "42"
    env = ros_environment({"ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET", "ROS_DOMAIN_ID": "7"})
    assert env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "SUBNET" and env["ROS_DOMAIN_ID"] == "7"


class Up:
    """`dlgpd up` as a real process; reads child pids from its prefixed output."""

    def __init__(self, tmp_path, extra=(), graph=GRAPH):
        path = tmp_path / "graph.yaml"
        path.write_text(yaml.safe_dump(graph))
        self.proc = subprocess.Popen(
            [str(REPO / "dlgpd"), "up", str(path), "--log-dir", str(tmp_path / "logs"), *extra],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        self.lines: list[str] = []
        self.pids: dict[str, list[int]] = {}
        os.set_blocking(self.proc.stdout.fileno(), False)

    def read(self) -> None:
        while True:
            line = self.proc.stdout.readline()
            if not line:
                return
            self.lines.append(line)
            m = re.match(r"\[(\w+)\] started pid (\d+)", line)
            if m:
                self.pids.setdefault(m.group(1), []).append(int(m.group(2)))

    def wait_for(self, predicate, timeout=30.0, what="output"):
        deadline = time.monotonic() + timeout
        while not predicate():
            self.read()
            if time.monotonic() > deadline:
                raise TimeoutError(f"{what}; output so far:\n{''.join(self.lines[-30:])}")
            time.sleep(0.05)

    def all_pids(self) -> list[int]:
        return [p for pids in self.pids.values() for p in pids]


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as f:  # a zombie is dead too
        return f.read().split()[2] != "Z"


def wait_dead(pids, timeout):
    deadline = time.monotonic() + timeout
    while any(alive(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.05)
    return [p for p in pids if alive(p)]


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_stops_every_child_within_5_s(tmp_path, ros_domain, sig):
    up = Up(tmp_path)
    up.wait_for(lambda: len(up.pids) == 2, what="two nodes started")
    up.wait_for(
        lambda: any("sim_bridge: realtime" in line for line in up.lines), what="sim_bridge running"
    )
    pids = up.all_pids()
    started = time.monotonic()
    up.proc.send_signal(sig)
    up.proc.wait(timeout=10)
    assert time.monotonic() - started < 5.0
    assert wait_dead(pids, 0.5) == []
    assert up.proc.returncode == 0
    logs = {p.name for p in (tmp_path / "logs").iterdir()}
    assert {"sim_bridge.log", "planner.log"} <= logs
    assert "sim_bridge: realtime" in (tmp_path / "logs" / "sim_bridge.log").read_text()


def test_respawn_and_namespace(tmp_path, ros_domain, ros_probe):
    from sensor_msgs.msg import Image

    up = Up(tmp_path, extra=("--namespace", "robot1"))
    up.wait_for(lambda: len(up.pids) == 2, what="two nodes started")
    frames = []
    ros_probe.node.create_subscription(Image, "/robot1/camera/image_raw", frames.append, 10)
    ros_probe.wait_for(lambda: len(frames) > 3, 30, "frames on /robot1/camera/image_raw")
    first = up.pids["planner"][0]
    os.kill(first, signal.SIGKILL)
    up.wait_for(lambda: len(up.pids.get("planner", [])) == 2, what="planner respawned")
    assert any("[planner] exited with code -9" in line for line in up.lines)
    up.proc.send_signal(signal.SIGINT)
    up.proc.wait(timeout=10)
    assert wait_dead(up.all_pids(), 1.0) == []


def test_children_die_with_a_killed_launcher(tmp_path, ros_domain):
    up = Up(tmp_path)
    up.wait_for(lambda: len(up.pids) == 2, what="two nodes started")
    pids = up.all_pids()
    up.proc.send_signal(signal.SIGKILL)
    up.proc.wait(timeout=5)
    assert wait_dead(pids, 5.0) == [], "orphans left behind"


def test_unknown_executable_fails_clearly(tmp_path, ros_domain):
    bad = {"nodes": [{"name": "x", "package": "no_such_pkg", "executable": "x"}]}
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(bad))
    result = subprocess.run(
        [str(REPO / "dlgpd"), "up", str(path)], capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 2
    assert "no_such_pkg" in result.stderr and "not found" in result.stderr


def test_every_subcommand_has_help():
    for args in (
        ["--help"],
        ["up", "--help"],
        ["explore", "--help"],
        ["bag", "--help"],
        ["bag", "info", "--help"],
        ["bag", "recover", "--help"],
    ):
        result = subprocess.run(
            [str(REPO / "dlgpd"), *args], capture_output=True, text=True, timeout=60
        )
        assert result.returncode == 0 and "usage: dlgpd" in result.stdout, args


def test_launcher_imports_no_ros():
    code = "import sys, dlgpd_bringup.launcher; assert 'rclpy' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)
