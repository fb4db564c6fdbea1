"""Shared fixtures: loopback-only DDS and a private ROS domain for every test."""

from __future__ import annotations

import itertools
import os
import shutil
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("DLGPD_ROOT", str(REPO))

_counter = itertools.count()


def _next_domain() -> int:
    # 120..229: clear of `dlgpd up` (42) and `dlgpd explore` (100..199 by pid is fine: tests pin
    # their own). Spread by pid so parallel test runs on one machine do not share domains.
    return 120 + (os.getpid() * 7 + next(_counter) * 13) % 110


@pytest.fixture
def ros_domain(monkeypatch) -> int:
    """A fresh ROS_DOMAIN_ID for this test, exported to the processes it starts."""
    domain = _next_domain()
    monkeypatch.setenv("ROS_DOMAIN_ID", str(domain))
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    return domain


class RosProbe:
    """A test-side rclpy node in its own context, spun in a background thread."""

    def __init__(self, domain: int, name: str = "test_probe") -> None:
        import threading

        import rclpy
        from rclpy.executors import SingleThreadedExecutor

        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.node = rclpy.create_node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._running = True
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        while self._running and self.context.ok():
            self.executor.spin_once(timeout_sec=0.05)

    def wait_for(self, predicate, timeout: float = 20.0, what: str = "condition") -> None:
        import time

        deadline = time.monotonic() + timeout
        while not predicate():
            if time.monotonic() > deadline:
                raise TimeoutError(f"timed out after {timeout} s waiting for {what}")
            time.sleep(0.02)

    def call(self, client, request, timeout: float = 10.0):
        future = client.call_async(request)
        self.wait_for(future.done, timeout, f"service {client.srv_name}")
        return future.result()

    def close(self) -> None:
        self._running = False
        self._thread.join(timeout=2.0)
        self.node.destroy_node()
        self.context.try_shutdown()


@pytest.fixture
def ros_probe(ros_domain):
    probe = RosProbe(ros_domain)
    yield probe
    probe.close()


@pytest.fixture
def run_graph(tmp_path, ros_domain):
    """Start a graph (list of node dicts as in a graph YAML) as real processes; stopped after."""
    from dlgpd_bringup.launcher import Launcher, parse_graph

    launchers = []

    def start(nodes: list[dict], namespace: str = ""):
        graph = parse_graph({"nodes": nodes, "namespace": namespace})
        launcher = Launcher(graph, tmp_path / f"logs{len(launchers)}", output=None)
        launcher.start()
        launchers.append(launcher)
        return launcher

    yield start
    for launcher in launchers:
        launcher.stop()


def node_log(launcher, name: str) -> str:
    try:
        return launcher.child(name).log_path.read_text()
    except OSError:
        return ""


def graph_logs(launcher, tail: int = 40) -> str:
    """The last ``tail`` lines of every node's log, each under its name (for failure messages
    that must say which node stopped, not only the one the test watched)."""
    parts = []
    for name in launcher.pids():
        lines = node_log(launcher, name).splitlines()[-tail:]
        parts.append(f"--- {name} (last {len(lines)} lines) ---\n" + "\n".join(lines))
    return "\n".join(parts)


@pytest.fixture(scope="session")
def evidence_bags(tmp_path_factory) -> dict[str, Path]:
    """Small exploration bags recorded by the real `dlgpd explore` (standard and mass_1.5),
    under one bag root: {"root": ..., "standard": ..., "mass_1.5": ...}."""
    import subprocess

    root = tmp_path_factory.mktemp("bag_root")
    out = {"root": root}
    env = dict(os.environ)
    env.pop("ROS_DOMAIN_ID", None)  # explore picks a private domain
    for variant, seed, episodes in (("standard", 11, 8), ("mass_1.5", 12, 8)):
        bag = root / f"explore_{variant}"
        subprocess.run(
            [
                str(REPO / "dlgpd"),
                "explore",
                "--episodes",
                str(episodes),
                "--bag",
                str(bag),
                "--variant",
                variant,
                "--seed",
                str(seed),
            ],
            check=True,
            cwd=REPO,
            env=env,
            capture_output=True,
            timeout=180,
        )
        out[variant] = bag
    return out


@pytest.fixture(scope="session")
def labelled_bag(evidence_bags) -> Path:
    """A bag with labels, under the evidence bag root: 3 exploration episodes and goal-image
    episodes whose solved frames the scripted labeller marked (`dlgpd explore --goal-images`)."""
    import subprocess

    bag = evidence_bags["root"] / "goal"
    env = dict(os.environ)
    env.pop("ROS_DOMAIN_ID", None)  # explore picks a private domain
    run = subprocess.run(
        [str(REPO / "dlgpd"), "explore", "--episodes", "3", "--bag", str(bag), "--seed", "4"]
        + ["--goal-images", "25"],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert run.returncode == 0, run.stdout + run.stderr
    return bag


def other_task_bag(source: Path, target: Path) -> Path:
    """A copy of ``source`` whose StepInfo messages claim another task (once per target)."""
    from recording.bag import BagWriter, TopicSpec, read_messages
    from recording.types import typestore

    if target.exists():
        return target
    store = typestore()
    messages = list(read_messages(source))
    topics = {m.topic: m.msgtype for m in messages}
    with BagWriter(target, [TopicSpec(t, ty) for t, ty in topics.items()]) as writer:
        for m in messages:
            data = m.data
            if m.msgtype.endswith("StepInfo"):
                msg = store.deserialize_cdr(m.data, m.msgtype)
                msg.task = "cartpole"
                data = store.serialize_cdr(msg, m.msgtype)
            writer.write(m.topic, data, log_time=m.log_time)
    return target


def empty_bag(target: Path) -> Path:
    """A valid bag with a sim/step topic and no messages."""
    from recording.bag import BagWriter, TopicSpec

    if not target.exists():
        BagWriter(target, [TopicSpec("/sim/step", "dlgpd_interfaces/msg/StepInfo")]).close()
    return target


MODEL = str(REPO / "models" / "pendulum")


def gp_dynamics_node(root, **parameters) -> dict:
    """gp_dynamics alone (a graph node dict) on the small test evidence under ``root``: the
    shipped model, 8 rollouts of explore_standard, plus ``parameters``."""
    return {
        "name": "gp_dynamics",
        "package": "gp_dynamics",
        "executable": "gp_dynamics",
        "parameters": {
            "model": MODEL,
            "bag_root": str(root),
            "evidence": ["explore_standard"],
            "max_rollouts": 8,
        }
        | parameters,
    }


def control_command(root, bag, json_path, steps: int) -> list[str]:
    """`dlgpd control`: one lockstep trial of ``steps`` steps on the small test evidence, light
    CEM settings, recorded to ``bag``."""
    return [
        str(REPO / "dlgpd"),
        "control",
        "--evidence",
        str(root / "explore_standard"),
        "--bag-root",
        str(root),
        "--max-rollouts",
        "8",
        "--episodes",
        "1",
        "--steps",
        str(steps),
        "--candidates",
        "100",
        "--iterations",
        "3",
        "--bag",
        str(bag),
        "--json",
        str(json_path),
    ]


def control_nodes(
    root,
    mode="lockstep",
    frames=121,
    evidence="explore_standard",
    rollouts=8,
    dynamics=None,
    sim=None,
    **planner,
) -> list[dict]:
    """The control graph (sim, encoder, gp_dynamics, planner) for tests, light CEM settings;
    ``dynamics`` / ``sim``: extra gp_dynamics / sim_bridge parameters, ``planner``: extra
    planner parameters."""
    return [
        {
            "name": "sim_bridge",
            "package": "sim_bridge",
            "executable": "sim_bridge",
            "parameters": {
                "mode": mode,
                "initial_state": "swingup",
                "episode_frames": frames,
                "max_episodes": 1,
                "autostart": False,
                "command_timeout": 2.0,
            }
            | (sim or {}),
        },
        {
            "name": "latent_encoder",
            "package": "latent_encoder",
            "executable": "latent_encoder",
            "parameters": {"model": MODEL},
        },
        {
            "name": "gp_dynamics",
            "package": "gp_dynamics",
            "executable": "gp_dynamics",
            "respawn": True,
            "respawn_delay": 0.5,
            "parameters": {
                "model": MODEL,
                "bag_root": str(root),
                "evidence": [evidence],
                "max_rollouts": rollouts,
            }
            | (dynamics or {}),
        },
        {
            "name": "planner",
            "package": "planner",
            "executable": "planner",
            "parameters": {
                "policy": "cem",
                "method": "cem",
                "candidates": 100,
                "elites": 10,
                "iterations": 3,
                "horizon": 20,
            }
            | planner,
        },
    ]


# A page as a person sees it: opened in headless Chromium (Debian's chromium and chromium-driver,
# which `make test` installs), driven over WebDriver (selenium).
CHROMEDRIVER = "/usr/bin/chromedriver"

# every <img> of the page once the load event has fired: its source, whether the browser has
# finished with it, and the size it decoded (0 x 0: missing or not an image)
IMAGES_JS = """
return Array.from(document.images).map(img => ({
  src: img.getAttribute('src'), complete: img.complete,
  width: img.naturalWidth, height: img.naturalHeight}));
"""


def images_shown(page: Path, timeout: float = 60.0) -> dict:
    """Open ``page`` (a file) in headless Chromium and return its title, its ``<h2>`` headings
    and every image as the browser decoded it."""
    if not (Path(CHROMEDRIVER).exists() and shutil.which("chromium")):
        raise RuntimeError(
            "Chromium is missing: `make test` installs Debian's chromium and chromium-driver "
            "(as root: apt-get install chromium chromium-driver)"
        )
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service
    from selenium.webdriver.support.ui import WebDriverWait

    options = webdriver.ChromeOptions()
    options.binary_location = shutil.which("chromium")
    # --no-sandbox: CI runs as root, where Chromium's sandbox refuses to start
    for flag in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage"):
        options.add_argument(flag)
    options.add_argument("--window-size=1400,1000")
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=options)
    try:
        driver.set_page_load_timeout(timeout)
        driver.get(Path(page).resolve().as_uri())
        WebDriverWait(driver, timeout).until(
            lambda d: d.execute_script(
                "return document.readyState === 'complete' && "
                "Array.from(document.images).every(i => i.complete)"
            )
        )
        return {
            "title": driver.title,
            "headings": [e.text for e in driver.find_elements("tag name", "h2")],
            "images": driver.execute_script(IMAGES_JS),
        }
    finally:
        driver.quit()
