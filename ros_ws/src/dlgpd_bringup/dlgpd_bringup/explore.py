"""`dlgpd explore`: random-exploration episodes through the real node graph, into a bag."""

from __future__ import annotations

import dataclasses
import os
import random
import sys
import threading
import time
from pathlib import Path

import numpy as np

from dlgpd_bringup.graphs import graph_path
from dlgpd_bringup.launcher import GraphSpec, Launcher, NodeSpec, load_graph
from sim_bridge.config import SimConfig


@dataclasses.dataclass
class ExploreResult:
    bag: str
    episodes: int
    transitions: int
    seconds: float
    wall_seconds: float
    command_timeouts: int
    recorder_exit: int | None
    recorder_missing: int = 0
    # extra episodes started near the solved state (--goal-images, --goal-episodes); the
    # episodes and transitions above count them too
    goal_episodes: int = 0
    goal_images: int = 0  # frames the scripted labeller labelled solved


def private_domain_id() -> int:
    """A domain id for a self-contained run, unlikely to collide with `dlgpd up` (42)."""
    domain = 100 + os.getpid() % 100
    if os.environ.get("ROS_DOMAIN_ID") == str(domain):  # never the ambient graph's domain
        domain = 100 + (domain - 99) % 100
    return domain


def prepare_environment(domain_id: int | None = None) -> None:
    """Loopback discovery unless set, and a domain of its own: an exploration graph has the
    standard node and topic names, so sharing the ambient ROS_DOMAIN_ID with a running control
    graph would cross the two (pass ``domain_id`` to choose one)."""
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    os.environ["ROS_DOMAIN_ID"] = str(private_domain_id() if domain_id is None else domain_id)


def scripted_labeller_node(**parameters) -> NodeSpec:
    """The labeler node with ``source: scripted`` and these parameters (labeler.node's), the
    stand-in person of `explore --goal-images` and `control --labeller scripted`."""
    return NodeSpec(
        name="labeler",
        package="labeler",
        executable="labeler",
        parameters={"source": "scripted", **parameters},
    )


def with_parameters(graph: GraphSpec, overrides: dict[str, dict]) -> GraphSpec:
    nodes = []
    for node in graph.nodes:
        params = dict(node.parameters) | overrides.get(node.name, {})
        nodes.append(dataclasses.replace(node, parameters=params))
    return dataclasses.replace(graph, nodes=tuple(nodes))


class _Monitor:
    """The orchestrator's own node: starts the run, counts steps, reads the recorder's counts."""

    def __init__(self, namespace: str) -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from dlgpd_interfaces.msg import StepInfo
        from dlgpd_interfaces.srv import ResetEpisode
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import QoSProfile, ReliabilityPolicy

        rclpy.init(
            args=["--ros-args", "-r", f"__ns:=/{namespace.strip('/')}"] if namespace else None
        )
        from dlgpd_common.total import TotalNode

        self.node = TotalNode("dlgpd_explore")
        self.steps = 0
        self.complete = 0
        self.truncated = 0
        self.timeouts = 0
        self.sim_counters: dict[str, int] = {}
        self.recorder_counts: dict[str, int] = {}
        self.solved_labels = 0
        self._lock = threading.Lock()
        qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        self.node.create_subscription(StepInfo, "sim/step", self._on_step, qos)
        from dlgpd_interfaces.msg import SparseLabel

        self.node.create_subscription(SparseLabel, "labeler/sparse_reward", self._on_label, qos)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, 50)
        self.reset = self.node.create_client(ResetEpisode, "sim_bridge/reset")
        self.ResetEpisode = ResetEpisode
        self.executor = SingleThreadedExecutor()
        self.executor.add_node(self.node)
        self._spin = threading.Thread(target=self._spin_forever, daemon=True)
        self._running = True
        self._spin.start()

    def _spin_forever(self) -> None:
        while self._running:
            self.executor.spin_once(timeout_sec=0.05)

    def _on_step(self, msg) -> None:
        with self._lock:
            self.steps += 1
            self.timeouts = int(msg.command_timeouts)
            if msg.episode_end:
                if msg.truncated:
                    self.truncated += 1
                else:
                    self.complete += 1

    def _on_label(self, msg) -> None:
        if msg.label == 1:
            with self._lock:
                self.solved_labels += 1

    def _on_diag(self, msg) -> None:
        for status in msg.status:
            if "sim_bridge" in status.name:
                with self._lock:
                    self.sim_counters = {kv.key: int(kv.value) for kv in status.values}
            if "recorder" in status.name:
                with self._lock:
                    for kv in status.values:
                        if kv.key.startswith("count:"):
                            self.recorder_counts[kv.key[6:]] = int(kv.value)

    def topic(self, relative: str) -> str:
        return self.node.resolve_topic_name(relative)

    def graph_ready(self) -> bool:
        n = self.node
        return (
            n.count_subscribers(self.topic("camera/image_raw")) >= 2
            and n.count_subscribers(self.topic("sim/step")) >= 2
            and n.count_subscribers(self.topic("joint_states")) >= 1
            and n.count_publishers(self.topic("effort_controller/commands")) >= 1
            and n.count_subscribers(self.topic("effort_controller/commands")) >= 2
            and self.reset.service_is_ready()
        )

    def start(self, seed: int, timeout: float = 10.0, initial_state=None) -> None:
        request = self.ResetEpisode.Request(use_seed=True, seed=seed)
        if initial_state is not None:
            request.initial_state = [float(x) for x in initial_state]
        future = self.reset.call_async(request)
        deadline = time.monotonic() + timeout
        while not future.done():
            if time.monotonic() > deadline:
                raise TimeoutError("sim_bridge did not answer the reset request")
            time.sleep(0.01)
        response = future.result()
        if not response.success:
            raise RuntimeError(f"sim_bridge refused to start: {response.message}")

    def close(self) -> None:
        import rclpy

        self._running = False
        self._spin.join(timeout=1.0)
        self.node.destroy_node()
        rclpy.try_shutdown()


def explore(
    episodes: int,
    bag: str,
    variant: str = "standard",
    seed: int = 0,
    namespace: str = "",
    log_dir: str | None = None,
    verbose: bool = False,
    graph: str = "explore",
    timeout_per_episode: float = 60.0,
    chunk_size: int | None = None,
    domain_id: int | None = None,
    goal_images: int = 0,
    task: str = "pendulum",
    goal_episodes: int = 0,
) -> ExploreResult:
    """Run the exploration graph for ``episodes`` episodes; returns what was recorded.

    ``goal_images`` > 0: a scripted labeller joins the graph (frame mode, no delay: every frame
    within its solved band is labelled 1, in every episode), and after the random episodes
    further episodes start near the solved state (theta 0 +- 0.1, theta_dot +- 0.5, seeded)
    until at least that many frames are labelled solved. They are ordinary 30-frame episodes
    (the pendulum falls under the random torques), so they are valid dynamics data too.

    ``goal_episodes`` > 0 (any task, without labels): after the random episodes, that many more
    start from the task's ``goal`` distribution (near the solved state, seeded), under the same
    random actions. Random starts rarely sit near an unstable goal at low speed (a balanced
    cart-pole), so the GPs would have little evidence where control needs it most.

    ``task``: a ``sim_bridge.tasks`` name; the random planner draws that task's action size
    within its bounds. Goal images exist for the pendulum only (the scripted labeller judges
    the pendulum).
    """
    from sim_bridge.tasks import get_task

    spec_task = get_task(task)
    spec_task.variant(variant)
    if goal_episodes < 0:
        raise ValueError(f"--goal-episodes must be >= 0, got {goal_episodes}")
    if goal_episodes and goal_images:
        raise ValueError(
            "--goal-episodes and --goal-images both add episodes near the solved state; "
            "choose one (--goal-images labels them too)"
        )
    if goal_images and task != "pendulum":
        raise ValueError(
            f"--goal-images needs the pendulum (the scripted labeller judges its angle); task "
            f"{task} has no goal-image recording yet"
        )
    bound = spec_task.action_bound  # the random planner draws within one +-bound
    if episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {episodes}")
    bag_path = Path(bag).resolve()
    if bag_path.exists() and any(bag_path.iterdir()):
        raise FileExistsError(f"bag {bag} already exists; choose another --bag or delete it")
    prepare_environment(domain_id)
    recorder = {"bag": str(bag_path)} | ({"chunk_size": chunk_size} if chunk_size else {})
    spec = with_parameters(
        load_graph(graph_path(graph)),
        {
            "sim_bridge": {
                "max_episodes": episodes,
                "task": task,
                "variant": variant,
                "seed": seed,
            },
            "planner": {
                "seed": seed * 2 + 1,
                "action_dim": spec_task.action_dim,
                "action_low": -bound,
                "action_high": bound,
            },
            "recorder": recorder,
        },
    )
    if goal_images < 0:
        raise ValueError(f"--goal-images must be >= 0, got {goal_images}")
    if goal_images:
        spec = dataclasses.replace(
            spec,
            nodes=list(spec.nodes)
            + [scripted_labeller_node(mode="frame", delay=0.0, window=0.001, seed=seed)],
        )
    log_dir = log_dir or str(bag_path.parent / "logs" / f"{bag_path.name}")
    # the sim's own default when the graph file does not set it (one source of truth)
    episode_frames = int(_sim_param(spec, "episode_frames", SimConfig().episode_frames))
    launcher = Launcher(
        spec, log_dir, namespace=namespace or None, output=sys.stdout if verbose else None
    )
    started = time.monotonic()
    monitor = None
    launcher.start()
    try:
        monitor = _Monitor(namespace or spec.namespace)
        deadline = time.monotonic() + 30.0
        while not monitor.graph_ready():
            _check_alive(launcher, log_dir)
            if time.monotonic() > deadline:
                raise TimeoutError(f"graph not connected after 30 s; see logs in {log_dir}")
            time.sleep(0.05)
        time.sleep(0.5)  # discovery seen here; give the remote endpoints time to match too
        t0 = time.monotonic()
        monitor.start(seed)
        last_report = 0
        while monitor.complete < episodes:
            _check_alive(launcher, log_dir)
            if monitor.sim_counters.get("episodes", 0) >= episodes and _sim_idle(monitor):
                break  # the sim is done even if this monitor missed a StepInfo
            if time.monotonic() - t0 > timeout_per_episode * episodes:
                raise TimeoutError(
                    f"exploration stalled at {monitor.complete}/{episodes} episodes"
                )
            if monitor.complete != last_report and (verbose or sys.stdout.isatty()):
                print(f"explore: {monitor.complete}/{episodes} episodes", flush=True)
                last_report = monitor.complete
            time.sleep(0.02)
        added = 0
        if goal_images:
            rng = random.Random(f"goal-{seed}")
            while True:
                time.sleep(0.2)  # the labels of the episode that just ended
                if monitor.solved_labels >= goal_images:
                    break
                if added >= goal_images:  # every goal episode labels its first frame
                    raise RuntimeError(
                        f"only {monitor.solved_labels} solved labels after {added} goal "
                        f"episodes; see {log_dir}/labeler.log"
                    )
                state = (rng.uniform(-0.1, 0.1), rng.uniform(-0.5, 0.5))
                added += 1
                _one_episode(monitor, launcher, log_dir, seed + added, state, timeout_per_episode)
        elif goal_episodes:
            rng = np.random.default_rng([seed, 1])  # not the sim's own sampler's stream
            for added in range(1, goal_episodes + 1):
                qpos, qvel = spec_task.initial_state(rng, "goal", spec_task.variant(variant))
                state = np.concatenate([qpos, qvel])
                _one_episode(monitor, launcher, log_dir, seed + added, state, timeout_per_episode)
                if verbose or sys.stdout.isatty():
                    print(f"explore: {added}/{goal_episodes} goal episodes", flush=True)
        seconds = time.monotonic() - t0
        frames = (episodes + added) * episode_frames
        missing = _wait_for_recorder(monitor, frames, timeout=15.0)
        timeouts = monitor.timeouts
    finally:
        if monitor is not None:
            monitor.close()
        codes = launcher.stop()
    if codes.get("recorder") not in (0, None):
        print(
            f"warning: recorder exited with {codes.get('recorder')}; see {log_dir}",
            file=sys.stderr,
        )
    return ExploreResult(
        bag=str(bag_path),
        episodes=episodes + added,
        transitions=(episodes + added) * (episode_frames - 2),
        seconds=seconds,
        wall_seconds=time.monotonic() - started,
        command_timeouts=timeouts,
        recorder_exit=codes.get("recorder"),
        recorder_missing=missing,
        goal_episodes=added,
        goal_images=monitor.solved_labels if monitor is not None else 0,
    )


def _one_episode(monitor, launcher, log_dir, seed: int, state, timeout: float) -> None:
    """Start one episode from ``state`` (joint positions, then velocities) and wait for its
    end."""
    done = monitor.complete
    monitor.start(seed, initial_state=state)
    deadline = time.monotonic() + timeout
    while monitor.complete <= done:
        _check_alive(launcher, log_dir)
        if time.monotonic() > deadline:
            raise TimeoutError(f"the episode from {list(state)} did not end; see {log_dir}")
        time.sleep(0.02)


def _sim_param(spec: GraphSpec, name: str, default):
    for node in spec.nodes:
        if node.name == "sim_bridge":
            return node.parameters.get(name, default)
    return default


def _check_alive(
    launcher: Launcher, log_dir: str, names=("sim_bridge", "planner", "recorder")
) -> None:
    """Raise with the log tail when a node that does not respawn has exited."""
    for name in names:
        child = launcher.child(name)
        if child.spec.respawn:
            continue
        if child.process is not None and child.process.poll() is not None:
            tail = ""
            try:
                tail = "\n".join(child.log_path.read_text().splitlines()[-15:])
            except OSError:
                pass
            raise RuntimeError(
                f"{name} exited with code {child.process.returncode}; log {child.log_path}:\n{tail}"
            )


def _sim_idle(monitor: _Monitor) -> bool:
    before = monitor.sim_counters.get("frames", -1)
    time.sleep(1.2)  # diagnostics come once a second
    return monitor.sim_counters.get("frames", -2) == before


def _wait_for_recorder(monitor: _Monitor, steps: int, timeout: float) -> int:
    """Wait until the recorder reports as many frames and steps as the sim published, as long
    as its counts still grow (at most ``timeout`` s without progress); returns how many
    frames or steps it is missing (0 = all recorded)."""
    step_topic, image_topic = monitor.topic("sim/step"), monitor.topic("camera/image_raw")
    deadline, last = time.monotonic() + timeout, None
    missing = steps
    while time.monotonic() < deadline:
        counts = dict(monitor.recorder_counts)
        missing = max(0, steps - min(counts.get(step_topic, 0), counts.get(image_topic, 0)))
        if not missing:
            return 0
        if counts != last:
            deadline, last = time.monotonic() + timeout, counts
        time.sleep(0.05)
    print(
        f"warning: recorder reported {monitor.recorder_counts} of {steps} steps", file=sys.stderr
    )
    return missing
