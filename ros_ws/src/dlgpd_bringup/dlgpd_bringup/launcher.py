"""A small process launcher for ROS 2 graphs: one OS process per node, from a YAML file.

Graph file::

    namespace: ""                # optional; prefixes every node (CLI --namespace overrides)
    nodes:
      - name: sim_bridge         # node name (also the log-file name)
        package: sim_bridge
        executable: sim_bridge   # found as <prefix>/lib/<package>/<executable> (like ros2 run)
        parameters: {mode: lockstep}
        remappings: {camera/image_raw: cam0/image_raw}
        respawn: false
        respawn_delay: 1.0
        env: {SOME_VAR: value}

The launcher never imports rclpy. It sets ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` and a
``ROS_DOMAIN_ID`` unless the caller's environment has them, prefixes each line of a node's
output with its name, keeps a log file per node, respawns nodes that ask for it, and on
``stop()`` (Ctrl-C / SIGTERM) stops every child within ``STOP_TIMEOUT`` seconds: SIGINT, then
SIGTERM, then SIGKILL, each to the child's whole process group. Each child gets
``DLGPD_GRAPH_START`` (the graph's start time) and ``DLGPD_START_COUNT`` (1, then 2 after a
respawn, ...), so a respawned node can tell that it continues an earlier one's work.
"""

from __future__ import annotations

import ctypes
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

import yaml

STOP_TIMEOUT = 5.0
DEFAULT_DOMAIN_ID = 42
_PR_SET_PDEATHSIG = 1
GRAPH_START_ENV = "DLGPD_GRAPH_START"  # the graph's start time, the same for every (re)spawn
START_COUNT_ENV = "DLGPD_START_COUNT"  # 1 for a node's first process, 2 after one respawn...


@dataclass(frozen=True)
class NodeSpec:
    name: str
    package: str
    executable: str
    parameters: dict = field(default_factory=dict)
    remappings: dict = field(default_factory=dict)
    respawn: bool = False
    respawn_delay: float = 1.0
    env: dict = field(default_factory=dict)


@dataclass(frozen=True)
class GraphSpec:
    nodes: tuple[NodeSpec, ...]
    namespace: str = ""


def load_graph(path: str | Path) -> GraphSpec:
    """Read and validate a graph YAML file; errors name the file and the problem."""
    path = Path(path)
    try:
        raw = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"graph file {path} does not exist") from None
    except yaml.YAMLError as exc:
        raise ValueError(f"graph file {path} is not valid YAML: {exc}") from None
    return parse_graph(raw, str(path))


def parse_graph(raw: object, source: str = "<graph>") -> GraphSpec:
    if not isinstance(raw, dict) or not isinstance(raw.get("nodes"), list) or not raw["nodes"]:
        raise ValueError(f"{source}: expected a mapping with a non-empty 'nodes' list")
    known = {f for f in NodeSpec.__dataclass_fields__}
    nodes, names = [], set()
    for i, entry in enumerate(raw["nodes"]):
        if not isinstance(entry, dict):
            raise ValueError(f"{source}: nodes[{i}] must be a mapping")
        unknown = set(entry) - known
        if unknown:
            raise ValueError(f"{source}: nodes[{i}] has unknown keys {sorted(unknown)}")
        missing = {"name", "package", "executable"} - set(entry)
        if missing:
            raise ValueError(f"{source}: nodes[{i}] lacks {sorted(missing)}")
        spec = NodeSpec(**entry)
        if spec.name in names:
            raise ValueError(f"{source}: node name {spec.name!r} is used twice")
        names.add(spec.name)
        for key in ("parameters", "remappings", "env"):
            if not isinstance(getattr(spec, key), dict):
                raise ValueError(f"{source}: nodes[{i}].{key} must be a mapping")
        nodes.append(spec)
    return GraphSpec(tuple(nodes), str(raw.get("namespace", "") or ""))


def ros_environment(base: dict[str, str] | None = None) -> dict[str, str]:
    """The environment for graph processes: loopback-only DDS and a domain id by default."""
    env = dict(os.environ if base is None else base)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    env.setdefault("ROS_DOMAIN_ID", str(DEFAULT_DOMAIN_ID))
    env.setdefault("PYTHONUNBUFFERED", "1")
    env.setdefault("RCUTILS_COLORIZED_OUTPUT", "0")
    return env


def find_executable(package: str, executable: str, env: dict[str, str]) -> str:
    """Locate ``<prefix>/lib/<package>/<executable>`` on AMENT_PREFIX_PATH, as ros2 run does."""
    prefixes = [p for p in env.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    for prefix in prefixes:
        candidate = Path(prefix) / "lib" / package / executable
        if candidate.is_file() and os.access(candidate, os.X_OK):
            return str(candidate)
    raise FileNotFoundError(
        f"executable {executable!r} of package {package!r} not found under AMENT_PREFIX_PATH "
        f"({len(prefixes)} prefixes); run `make setup` or source the workspace"
    )


def _die_with_parent() -> None:
    """preexec_fn: the child gets SIGTERM if the launcher dies (even by SIGKILL)."""
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
    except OSError:
        pass


class _Child:
    def __init__(self, spec: NodeSpec, command: list[str], env: dict, log_path: Path) -> None:
        self.spec = spec
        self.command = command
        self.env = env
        self.log_path = log_path
        self.process: subprocess.Popen | None = None
        self.starts = 0
        self.exit_codes: list[int] = []
        self.pump: threading.Thread | None = None
        self.reaped: subprocess.Popen | None = None
        self.respawn_at: float | None = None


class Launcher:
    """Start a graph's nodes as separate processes and keep them running until ``stop()``.

    Args:
        graph: the graph to run.
        log_dir: one ``<node>.log`` per node goes here.
        namespace: overrides the graph's namespace when not None.
        env: base environment (default: os.environ) - ROS variables it sets are respected.
        output: where prefixed node output goes (default: sys.stdout); None silences it.
    """

    def __init__(
        self,
        graph: GraphSpec,
        log_dir: str | Path,
        namespace: str | None = None,
        env: dict[str, str] | None = None,
        output: TextIO | None = sys.stdout,
    ) -> None:
        self.graph = graph
        self.namespace = graph.namespace if namespace is None else namespace
        self.log_dir = Path(log_dir)
        self.env = ros_environment(env)
        self.output = output
        self._children: list[_Child] = []
        self._lock = threading.Lock()
        self._stopping = threading.Event()
        self._watcher: threading.Thread | None = None

    # -- start ------------------------------------------------------------------------------
    def _command(self, spec: NodeSpec) -> list[str]:
        exe = find_executable(spec.package, spec.executable, self.env)
        params_file = self.log_dir / f"{spec.name}.params.yaml"
        params_file.write_text(
            yaml.safe_dump({"/**": {"ros__parameters": dict(spec.parameters)}}, sort_keys=False)
        )
        command = [exe, "--ros-args", "-r", f"__node:={spec.name}"]
        if self.namespace:
            command += ["-r", f"__ns:=/{self.namespace.strip('/')}"]
        if spec.parameters:
            command += ["--params-file", str(params_file)]
        for src, dst in spec.remappings.items():
            command += ["-r", f"{src}:={dst}"]
        return command

    def start(self) -> None:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        # one graph start time for every node and every respawn (e.g. a recorder's '{time}')
        self.env.setdefault(GRAPH_START_ENV, time.strftime("%Y%m%d-%H%M%S"))
        for spec in self.graph.nodes:
            env = dict(self.env) | {str(k): str(v) for k, v in spec.env.items()}
            child = _Child(spec, self._command(spec), env, self.log_dir / f"{spec.name}.log")
            self._children.append(child)
            self._spawn(child)
        self._watcher = threading.Thread(target=self._watch, name="launcher-watch", daemon=True)
        self._watcher.start()

    def _spawn(self, child: _Child) -> None:
        child.starts += 1
        child.process = subprocess.Popen(
            child.command,
            env=child.env | {START_COUNT_ENV: str(child.starts)},
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            start_new_session=True,
            preexec_fn=_die_with_parent,
        )
        self._say(child.spec.name, f"started pid {child.process.pid} (start {child.starts})")
        child.pump = threading.Thread(
            target=self._pump_output, args=(child, child.process), daemon=True
        )
        child.pump.start()

    def _say(self, name: str, text: str) -> None:
        if self.output is not None:
            with self._lock:
                self.output.write(f"[{name}] {text}\n")
                self.output.flush()

    def _pump_output(self, child: _Child, process: subprocess.Popen) -> None:
        assert process.stdout is not None
        with open(child.log_path, "ab") as log:
            for line in iter(process.stdout.readline, b""):
                log.write(line)
                log.flush()
                self._say(child.spec.name, line.decode(errors="replace").rstrip("\n"))

    # -- supervise --------------------------------------------------------------------------
    def _watch(self) -> None:
        while not self._stopping.is_set():
            now = time.monotonic()
            for child in self._children:
                process = child.process
                if child.respawn_at is not None and now >= child.respawn_at:
                    child.respawn_at = None
                    self._spawn(child)
                    continue
                if process is None or process.poll() is None or child.reaped is process:
                    continue
                child.reaped = process
                child.exit_codes.append(process.returncode)
                self._say(child.spec.name, f"exited with code {process.returncode}")
                if child.spec.respawn:
                    self._say(child.spec.name, f"respawning in {child.spec.respawn_delay} s")
                    child.respawn_at = now + child.spec.respawn_delay
            self._stopping.wait(0.05)

    def pids(self) -> dict[str, int | None]:
        return {
            c.spec.name: (c.process.pid if c.process and c.process.poll() is None else None)
            for c in self._children
        }

    def child(self, name: str) -> _Child:
        for c in self._children:
            if c.spec.name == name:
                return c
        raise KeyError(name)

    def restarts(self) -> dict[str, int]:
        """How often each node that died was started again (only nodes with restarts)."""
        return {c.spec.name: c.starts - 1 for c in self._children if c.starts > 1}

    def running(self) -> list[str]:
        return [name for name, pid in self.pids().items() if pid is not None]

    def wait(self, timeout: float | None = None) -> bool:
        """Block until every child has exited for good (no respawn pending) or the timeout."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            alive = [
                c
                for c in self._children
                if (c.process and c.process.poll() is None)
                or (c.spec.respawn and not self._stopping.is_set())
            ]
            if not alive:
                return True
            if deadline is not None and time.monotonic() > deadline:
                return False
            time.sleep(0.1)

    # -- stop -------------------------------------------------------------------------------
    def stop(self, timeout: float = STOP_TIMEOUT) -> dict[str, int | None]:
        """Stop every child: SIGINT, then SIGTERM, then SIGKILL; return their exit codes."""
        self._stopping.set()
        if self._watcher is not None:
            self._watcher.join(timeout=1.0)
        start = time.monotonic()
        stages = ((signal.SIGINT, 0.6), (signal.SIGTERM, 0.85), (signal.SIGKILL, 0.97))
        for sig, share in stages:
            alive = [c for c in self._children if c.process and c.process.poll() is None]
            if not alive:
                break
            for child in alive:
                try:
                    os.killpg(child.process.pid, sig)
                except ProcessLookupError:
                    pass
            stage_end = start + timeout * share
            while time.monotonic() < stage_end and any(c.process.poll() is None for c in alive):
                time.sleep(0.02)
        codes = {}
        for child in self._children:
            if child.process is not None:
                try:
                    child.process.wait(timeout=max(0.05, start + timeout - time.monotonic()))
                except subprocess.TimeoutExpired:
                    pass
                codes[child.spec.name] = child.process.returncode
                if child.pump is not None:
                    child.pump.join(timeout=0.5)
        return codes
