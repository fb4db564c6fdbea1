"""`dlgpd control`, `dlgpd trials`, `dlgpd swap-evidence`: swing-up trials through the live graph.

`control` launches sim_bridge, latent_encoder, gp_dynamics, planner and recorder, runs K trials
and stops (or, with --serve, keeps the graph up). `trials` runs trials against a graph that is
already up, `swap-evidence` calls gp_dynamics' ~/swap_evidence. The trial client measures
frame-in -> command-out latency as the time from a camera frame's arrival to the arrival of
the PlanInfo with the same stamp (the planner publishes it right after the command), both as
DDS reception times, so the client's own callback delays are not counted.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import threading
import time
from collections import defaultdict, deque
from pathlib import Path

import numpy as np

from dlgpd_bringup.evaluation import TaskScore, held_text
from dlgpd_bringup.evaluation import percentiles as _percentiles
from dlgpd_bringup.explore import _check_alive, scripted_labeller_node, with_parameters
from dlgpd_bringup.graphs import graph_path
from dlgpd_bringup.launcher import Launcher, load_graph
from dlgpd_common.stamps import stamp_ns
from planner.policies import DEADLINE_MARGIN, PlannerConfig, labels_corners
from sim_bridge.tasks import Task, get_task, task_of_record

DEFAULT_DOMAIN = "42"
# the planner's per-episode times in /diagnostics that an episode record keeps (microseconds)
PLANNER_TIMES = (
    "decide_us_p50",
    "decide_us_p95",
    "publish_us_p95",
    "frame_age_us_p50",
    "frame_age_us_p95",
    "ahead_us_p50",
    "ahead_us_p95",
)


def prepare_environment(domain_id: int | None = None) -> None:
    """Loopback discovery unless set; ``domain_id``, else $ROS_DOMAIN_ID, else 42 (as `dlgpd up`),
    so `control`, `trials` and `swap-evidence` find each other."""
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    if domain_id is not None:
        os.environ["ROS_DOMAIN_ID"] = str(domain_id)
    os.environ.setdefault("ROS_DOMAIN_ID", DEFAULT_DOMAIN)


@dataclasses.dataclass
class EpisodeRecord(TaskScore):
    episode: int
    seed: int
    variant: str
    rewards: list[float]
    latency_ms: list[float]
    deadline_misses: int
    command_timeouts: int
    zero_plans: int
    evidence_ids: list[str]
    growth: str = ""
    lost: str = ""  # why the episode ended without its end (e.g. the sim restarted)
    task: str = "pendulum"
    # per step: the task's solved rule on the ground truth the frame showed (joint_states)
    solved: list[bool] = dataclasses.field(default_factory=list)
    # per answered frame: the planner's own compute time (PlanInfo.compute_time)
    compute_ms: list[float] = dataclasses.field(default_factory=list)
    # the planner's diagnostics at the episode's end: its decision time alone (controller, no
    # publishing) p50 / p95 and the time to publish command and PlanInfo, p95 (microseconds)
    planner_times: dict = dataclasses.field(default_factory=dict)
    # plans made without the terminal value (planner value_support); None: the planner's
    # diagnostics after the episode did not arrive
    plans_without_value: int | None = None
    plans_ahead: int | None = None  # decisions from a plan made ahead (planner plan_ahead)
    # batches of CEM candidates scored by rollout workers (planner rollout_workers), and the
    # workers alive at the episode's end; None without any
    worker_batches: int | None = None
    rollout_workers: int | None = None

    @property
    def success(self) -> bool:
        return not self.lost and TaskScore.success.fget(self)


class GraphClient:
    """The orchestrator's node: resets episodes, follows steps, plans, evidence and counters."""

    def __init__(self, namespace: str = "", name: str = "dlgpd_control") -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from dlgpd_interfaces.msg import EvidenceInfo, PlanInfo, StepInfo
        from dlgpd_interfaces.srv import ResetEpisode, SwapEvidence
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import Image, JointState

        self.context = rclpy.Context()
        ros_args = ["--ros-args", "-r", f"__ns:=/{namespace.strip('/')}"] if namespace else []
        rclpy.init(args=["dlgpd"] + ros_args, context=self.context)
        from dlgpd_common.total import TotalNode

        self.node = TotalNode(name, context=self.context)
        self._lock = threading.Lock()
        self.steps: dict[int, list] = defaultdict(list)  # episode -> StepInfo
        self.ended: set[int] = set()
        # stamp -> when the frame reached this process (its DDS reception time, system clock
        # seconds: the latency does not include this client's own callback delays)
        self.image_arrival: dict[int, float] = {}
        # stamp -> (positions, velocities) of the ground truth: the task's success rule on
        # every frame, and the true reward of a sim that does not publish its reward
        # (publish_reward false, runs that learn from labels)
        self.truth: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        # stamp -> (DDS reception time as image_arrival, method, evidence id, planner compute s)
        self.plans: dict[int, tuple[float, str, str, float]] = {}
        self.evidence = None
        # (arrival, stamp, method, evidence id, first action) of recent PlanInfo, for checks
        self.plan_log: deque = deque(maxlen=20000)
        self.diag: dict[str, dict[str, str]] = {}
        self.diag_time: dict[str, float] = {}
        qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        latched = QoSProfile(
            depth=1,
            reliability=ReliabilityPolicy.RELIABLE,
            durability=DurabilityPolicy.TRANSIENT_LOCAL,
        )
        n = self.node
        n.create_subscription(StepInfo, "sim/step", self._on_step, qos)
        n.create_subscription(Image, "camera/image_raw", self._on_image, qos)
        n.create_subscription(JointState, "joint_states", self._on_joints, qos)
        n.create_subscription(PlanInfo, "planner/info", self._on_plan, qos)
        n.create_subscription(EvidenceInfo, "gp_dynamics/evidence", self._on_evidence, latched)
        n.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, 50)
        self.reset_client = n.create_client(ResetEpisode, "sim_bridge/reset")
        self.swap_client = n.create_client(SwapEvidence, "gp_dynamics/swap_evidence")
        self.ResetEpisode, self.SwapEvidence = ResetEpisode, SwapEvidence
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(n)
        self._running = True
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    # -- callbacks --------------------------------------------------------------------------
    def _spin(self) -> None:
        while self._running:
            self.executor.spin_once(timeout_sec=0.05)

    def _on_image(self, msg, info) -> None:
        with self._lock:
            self.image_arrival[stamp_ns(msg.header.stamp)] = info["received_timestamp"] / 1e9

    def _on_joints(self, msg) -> None:
        if len(msg.position) and len(msg.position) == len(msg.velocity):
            state = (np.asarray(msg.position, float), np.asarray(msg.velocity, float))
            with self._lock:
                self.truth[stamp_ns(msg.header.stamp)] = state
                while len(self.truth) > 20_000:
                    self.truth.pop(next(iter(self.truth)))

    def _score_step(self, step) -> tuple[float, bool]:
        """The step's reward - the sim's, or (publish_reward false) the task's reward of the
        ground truth shown in the frame and the effort applied after it - and whether that
        ground truth is solved by the task's rule (False when no joint_states came)."""
        task = get_task(step.task)
        variant = task.variant(step.variant)
        state = self.truth.pop(stamp_ns(step.header.stamp), None)
        solved = state is not None and bool(task.solved(*state, variant))
        if math.isfinite(step.reward):
            return float(step.reward), solved
        if state is None:
            return float("nan"), solved
        ctrl = task.actuation(variant, np.asarray(step.effort, dtype=float))
        return float(task.reward(*state, ctrl, variant)), solved

    def _on_plan(self, msg, info) -> None:
        now, stamp = time.monotonic(), stamp_ns(msg.header.stamp)
        first = msg.planned_actions[0] if len(msg.planned_actions) else float("nan")
        received = info["received_timestamp"] / 1e9
        with self._lock:
            # the first answer per frame (a later latent-timeout zero reuses the last stamp)
            self.plans.setdefault(stamp, (received, msg.method, msg.evidence_id, msg.compute_time))
            self.plan_log.append((now, stamp, msg.method, msg.evidence_id, float(first)))

    def _on_step(self, msg) -> None:
        with self._lock:
            self.steps[int(msg.episode)].append(msg)
            if msg.episode_end:
                self.ended.add(int(msg.episode))

    def _on_evidence(self, msg) -> None:
        self.evidence = msg

    def _on_diag(self, msg) -> None:
        for status in msg.status:
            name = status.name.split(":")[0].strip().rsplit("/", 1)[-1]
            with self._lock:
                self.diag[name] = {kv.key: kv.value for kv in status.values}
                self.diag_time[name] = time.monotonic()

    # -- helpers ----------------------------------------------------------------------------
    def topic(self, relative: str) -> str:
        return self.node.resolve_topic_name(relative)

    def _call(self, client, request, timeout: float, discovery: float = 15.0):
        if not client.wait_for_service(timeout_sec=min(timeout, discovery)):
            raise TimeoutError(f"service {client.srv_name} is not available")
        future = client.call_async(request)
        deadline = time.monotonic() + timeout
        while not future.done():
            if time.monotonic() > deadline:
                raise TimeoutError(f"no answer from {client.srv_name} within {timeout:.0f} s")
            time.sleep(0.005)
        return future.result()

    def fresh_diag(self, name: str, after: float, timeout: float = 3.0) -> dict[str, str]:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self._lock:
                if self.diag_time.get(name, -1.0) > after:
                    return dict(self.diag[name])
            time.sleep(0.02)
        return dict(self.diag.get(name, {}))

    def _subscribers(self, relative: str) -> set[str]:
        """Names of the nodes subscribed to a topic (so this client's own reader never counts)."""
        infos = self.node.get_subscriptions_info_by_topic(self.topic(relative))
        return {i.node_name for i in infos}

    def labeller_ready(self) -> bool:
        """A labeller follows the sim's steps and the recorder records its labels (a labeller or
        recorder that joins late misses labels)."""
        return "labeler" in self._subscribers("sim/step") and self.recorder_matched(
            "labeler", "labeler/sparse_reward"
        )

    def recorder_matched(self, publisher: str, relative: str) -> bool:
        """The recorder reads ``relative`` and the node ``publisher`` has matched every reader
        the graph shows on it (its diagnostics' ``readers:<topic>``): only then does a message
        published now reach the bag (reliable, volatile: what goes out before is lost)."""
        topic = self.topic(relative)
        infos = self.node.get_subscriptions_info_by_topic(topic)
        if "recorder" not in {i.node_name for i in infos}:
            return False
        with self._lock:
            matched = self.diag.get(publisher, {}).get(f"readers:{topic}", "-1")
        return int(matched) >= len(infos)

    def wait_ready(
        self,
        timeout: float,
        alive=lambda: None,
        evidence: bool = True,
        labeller: bool = False,
        recorder: bool = False,
    ) -> None:
        """Until the sim, encoder, planner and gp_dynamics are connected and planning is possible
        (``evidence`` False: a graph without gp_dynamics, a D2E policy's; ``labeller``: and a
        labeller node is on the graph, ``labeller_ready``; ``recorder``: and the encoder's and the
        planner's publishers have matched the recorder (``recorder_matched``) - the lockstep sim
        waits for it on its own topics only, so on a slow machine the first plans of an episode
        could go out before the planner matched the recorder, and miss the bag)."""
        deadline = time.monotonic() + timeout
        while True:
            alive()
            planner = self.diag.get("planner", {})
            recorded = not recorder or (
                self.recorder_matched("planner", "planner/info")
                and self.recorder_matched("latent_encoder", "latent")
            )
            ready = (
                self.reset_client.service_is_ready()
                and "latent_encoder" in self._subscribers("camera/image_raw")
                and "planner" in self._subscribers("latent")
                and "sim_bridge" in self._subscribers("effort_controller/commands")
                and (
                    not evidence
                    or self.evidence is not None
                    and planner.get("evidence_id", "") == self.evidence.evidence_id
                )
                and (not labeller or self.labeller_ready())
                and recorded
            )
            if ready:
                time.sleep(0.5)  # seen from here; give the nodes' own endpoints time to match
                return
            if time.monotonic() > deadline:
                raise TimeoutError(
                    f"graph not ready after {timeout:.0f} s (evidence "
                    f"{'received' if self.evidence else 'missing'}, planner {planner or 'silent'}"
                    + (
                        f", labeller {'ready' if self.labeller_ready() else 'missing'}"
                        if labeller
                        else ""
                    )
                    + ("" if recorded else ", recorder not yet matched by planner and encoder")
                    + ")"
                )
            time.sleep(0.05)

    def run_episode(
        self,
        seed: int,
        variant: str = "",
        initial_state: tuple[float, float] | None = None,
        timeout: float = 600.0,
        alive=lambda: None,
    ) -> EpisodeRecord:
        before = self.fresh_diag("sim_bridge", after=-1.0)
        with self._lock:  # between episodes the planner is idle: its last counters hold
            planned_before = dict(self.diag.get("planner", {}))
        request = self.ResetEpisode.Request(use_seed=True, seed=seed, variant=variant)
        if initial_state is not None:
            request.initial_state = [float(x) for x in initial_state]
        response = self._call(self.reset_client, request, 10.0)
        if not response.success:
            raise RuntimeError(f"sim_bridge refused the reset: {response.message}")
        episode = int(response.episode)
        deadline = time.monotonic() + timeout
        lost = ""
        while episode not in self.ended:
            alive()
            if time.monotonic() > deadline:
                raise TimeoutError(f"episode {episode} did not end within {timeout:.0f} s")
            with self._lock:
                starts = self.diag.get("sim_bridge", {}).get("starts")
            if starts is not None and starts != before.get("starts", starts):
                lost = f"sim_bridge restarted (start {starts}) during the episode"
                break
            time.sleep(0.01)
        ended_at = time.monotonic()
        with self._lock:
            infos = list(self.steps.pop(episode, []))
        after = self.fresh_diag("sim_bridge", after=ended_at)
        planner = self.fresh_diag("planner", after=ended_at, timeout=1.5)  # 1 Hz diagnostics
        fresh = planner.get("times_episode") == str(episode)
        planner_times = (
            {k: int(planner[k]) for k in PLANNER_TIMES if k in planner} if fresh else {}
        )

        def planned(key: str) -> int | None:
            """This episode's count of a planner counter; None without its diagnostics (or
            a new planner)."""
            n = int(planner.get(key, 0)) - int(planned_before.get(key, 0))
            return n if fresh and n >= 0 else None

        without_value, ahead = planned("plans_without_value"), planned("plans_ahead")
        workers = (
            int(planner["rollout_workers"]) if fresh and "rollout_workers" in planner else None
        )
        batches = planned("worker_batches") if workers is not None else None
        stamps = [stamp_ns(s.header.stamp) for s in infos if len(s.effort)]
        latency, compute, zeros, ids = [], [], 0, []
        time.sleep(0.05)  # the PlanInfo of the last frame
        with self._lock:
            for t in stamps:
                plan = self.plans.pop(t, None)
                arrived = self.image_arrival.pop(t, None)
                if plan is None:
                    continue
                if arrived is not None:
                    latency.append((plan[0] - arrived) * 1e3)
                compute.append(plan[3] * 1e3)
                zeros += plan[1] == "zero"
                if plan[2] and (not ids or ids[-1] != plan[2]):
                    ids.append(plan[2])

            scored = [self._score_step(s) for s in infos if len(s.effort)]
        rewards, solved = [r for r, _ in scored], [f for _, f in scored]

        def delta(key: str) -> int:
            return int(after.get(key, 0)) - int(before.get(key, 0))

        return EpisodeRecord(
            episode=episode,
            seed=seed,
            variant=infos[-1].variant if infos else variant,
            rewards=rewards,
            latency_ms=latency,
            deadline_misses=delta("deadline_misses"),
            command_timeouts=delta("command_timeouts"),
            zero_plans=zeros,
            evidence_ids=ids,
            lost=lost,
            task=infos[-1].task if infos else "pendulum",
            solved=solved,
            compute_ms=compute,
            planner_times=planner_times,
            plans_without_value=without_value,
            plans_ahead=ahead,
            worker_batches=batches,
            rollout_workers=workers,
        )

    def wait_for_recorder(self, timeout: float = 10.0) -> bool:
        """Until the recorder reports every frame's latent (it lags a little behind the graph)."""
        deadline = time.monotonic() + timeout
        image, latent = self.topic("camera/image_raw"), self.topic("latent")
        while time.monotonic() < deadline:
            counts = self.fresh_diag("recorder", after=time.monotonic(), timeout=2.0)
            frames = int(counts.get(f"count:{image}", 0))
            if frames and int(counts.get(f"count:{latent}", 0)) >= frames:
                return True
        return False

    def swap(
        self,
        bag_paths: list[str],
        max_rollouts: int = 0,
        model: str = "both",
        timeout=300.0,
        refit_steps: int = 0,
    ):
        request = self.SwapEvidence.Request(
            bag_paths=list(bag_paths),
            max_rollouts=max_rollouts,
            model=model,
            refit_steps=refit_steps,
        )
        return self._call(self.swap_client, request, timeout)

    def grow_live(self, attempts: int = 10) -> str:
        """Append the episode just completed to the evidence (SwapEvidence mode "append").

        gp_dynamics completes an episode once the encoder's latent of its last frame has
        arrived, a moment after the episode's end: retry briefly while it has none."""
        for _ in range(attempts):
            request = self.SwapEvidence.Request(bag_paths=[], mode="append")
            response = self._call(self.swap_client, request, 120.0)
            if response.success or "nothing to append" not in response.message:
                break
            time.sleep(0.1)
        state = "ok" if response.success else "FAILED"
        return f"{state} ({response.seconds:.2f} s): {response.message}"

    def close(self) -> None:
        self._running = False
        self._thread.join(timeout=1.0)
        self.node.destroy_node()
        self.context.try_shutdown()


def print_episode(k: int, r: EpisodeRecord) -> None:
    lat = _percentiles(r.latency_ms)
    print(
        f"  episode {k} (seed {r.seed}, {r.variant}): return {r.total:9.1f}  success "
        f"{str(r.success):5} ({held_text(r.held_from)})  "
        f"latency p50 {lat['p50']:.1f} ms p95 {lat['p95']:.1f} ms  "
        f"planner compute p95 {_percentiles(r.compute_ms)['p95']:.2f} ms (deciding "
        + f"{r.planner_times.get('decide_us_p95', float('nan')) / 1e3:.2f}"
        + (
            f", frame age p95 {r.planner_times['frame_age_us_p95'] / 1e3:.2f}"
            if "frame_age_us_p95" in r.planner_times
            else ""
        )
        + ")  "
        f"deadline misses {r.deadline_misses}  zero plans {r.zero_plans}  "
        + (f"without value {r.plans_without_value}  " if r.plans_without_value else "")
        + (f"planned ahead {r.plans_ahead}  " if r.plans_ahead else "")
        + (
            f"rollout workers {r.rollout_workers} ({r.worker_batches} batches)  "
            if r.rollout_workers is not None
            else ""
        )
        + "evidence "
        f"{','.join(r.evidence_ids) or '-'}" + (f"  LOST: {r.lost}" if r.lost else ""),
        flush=True,
    )


def summary(records: list[EpisodeRecord], extra: dict) -> dict:
    latency = [x for r in records for x in r.latency_ms]
    return {
        "episodes": [
            {
                "return": r.total,
                "success": r.success,
                "rewards": r.rewards,
                "seed": r.seed,
                "task": r.task,
                "variant": r.variant,
                "solved_steps": int(sum(r.solved)),
                "held_from": r.held_from,
                "latency_ms": _percentiles(r.latency_ms),
                "compute_ms": _percentiles(r.compute_ms),
                "planner_times_us": r.planner_times,
                "deadline_misses": r.deadline_misses,
                "command_timeouts": r.command_timeouts,
                "zero_plans": r.zero_plans,
                "plans_without_value": r.plans_without_value,
                "plans_ahead": r.plans_ahead,
                **(
                    {"rollout_workers": r.rollout_workers, "worker_batches": r.worker_batches}
                    if r.rollout_workers is not None
                    else {}
                ),
                "evidence_ids": r.evidence_ids,
                **({"growth": r.growth} if r.growth else {}),
                **({"lost": r.lost} if r.lost else {}),
            }
            for r in records
        ],
        "mean_return": float(np.mean([r.total for r in records])) if records else float("nan"),
        "successes": int(sum(r.success for r in records)),
        "latency_ms": _percentiles(latency),
        "deadline_misses": int(sum(r.deadline_misses for r in records)),
    } | extra


def run_trials(
    client: GraphClient, episodes: int, seed: int, variant: str, alive, grow: bool = False
) -> list:
    records = []
    for k in range(episodes):
        record = client.run_episode(seed + k, variant, alive=alive)
        records.append(record)
        print_episode(k, record)
        if grow:
            record.growth = client.grow_live()
            print(f"    growth: {record.growth}", flush=True)
    return records


def _write_json(path: str | None, record: dict) -> None:
    if path:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(json.dumps(record, indent=2))


def _report_restarts(restarts: dict[str, int], bag: Path) -> None:
    """Say which nodes died and were respawned; the trials went on without them meanwhile."""
    for name, count in restarts.items():
        note = (
            f"; the bag has a gap per restart (`dlgpd bag info {bag}`)"
            if name == "recorder"
            else ""
        )
        print(
            f"control: warning: {name} died and was respawned {count} time(s){note}",
            file=sys.stderr,
            flush=True,
        )


def _relative_bags(bags: list[str], root: Path) -> list[str]:
    out = []
    for b in bags:
        p = Path(b).resolve()
        if not p.is_relative_to(root):
            raise SystemExit(f"dlgpd control: evidence bag {b} is not under --bag-root {root}")
        out.append(str(p.relative_to(root)))
    return out


def _preflight(
    model: str, bags: list[Path], method: str | None, policy: str | None
) -> tuple[Task, dict]:
    """Fail in a second, not after the start timeout, when a node could only crash-loop;
    returns the model's task (models from before the task layer: the pendulum) and record."""
    from gp_dynamics.fitness import unfit_warning
    from latent_encoder.checkpoint import CheckpointError, read_checkpoint

    from planner.actor import PolicyError, load_policy

    try:
        record, _ = read_checkpoint(model)
    except CheckpointError as exc:
        raise SystemExit(f"dlgpd control: {exc}") from None
    if method == "policy" and not policy:
        raise SystemExit("dlgpd control: --method policy needs --policy FILE (train-policy)")
    if policy:
        try:
            load_policy(policy, record["checkpoint_id"])
        except PolicyError as exc:
            raise SystemExit(f"dlgpd control: {exc}") from None
    warning = unfit_warning(record, model)
    if warning:
        print(f"dlgpd control: {warning}", file=sys.stderr, flush=True)
    for bag in bags if record.get("family") != "d2e" else []:  # d2e: no evidence is read
        if not bag.is_dir() or not any(bag.glob("*.mcap")):
            raise SystemExit(f"dlgpd control: evidence bag {bag} does not exist or has no .mcap")
    return task_of_record(record), record  # task_parameters refuses what it cannot bound


def scripted_labeller(args, task: Task):
    """The scripted labeller node of `dlgpd control --labeller scripted` (labeler.scripted: the
    pendulum's solved band, judged from joint_states, with a reaction delay and flips)."""
    if task.name != "pendulum":
        raise SystemExit(
            f"dlgpd control: the scripted labeller judges the pendulum's angle; task {task.name}"
        )
    return scripted_labeller_node(
        mode=args.label_mode,
        delay=args.label_delay,
        flip_rate=args.label_flip_rate,
        seed=args.seed,
    )


def task_parameters(task: Task) -> dict[str, dict]:
    """The graph's parameters that follow from the model's task (one source: the task)."""
    return {
        "sim_bridge": {"task": task.name},
        "gp_dynamics": {"task": task.name},
        "planner": {
            "action_dim": task.action_dim,
            "action_low": -task.action_bound,
            "action_high": task.action_bound,
        },
    }


def realtime_deadline(args, task: Task) -> float | None:
    """The planner's deadline parameter: ``--deadline`` when given, else with ``--realtime``
    the sim's period (the task's dt at the sim's realtime factor) minus DEADLINE_MARGIN; None
    (the planner's default, off) in lockstep, which has no deadline."""
    if getattr(args, "deadline", None) is not None:
        return args.deadline
    if not args.realtime:
        return None
    from sim_bridge.config import SimConfig

    return max(0.0, task.dt / SimConfig.realtime_factor - DEADLINE_MARGIN)


def ahead_default(requested: bool | None, d2e: bool) -> bool | None:
    """``plan_ahead`` for a run: as requested; on a d2e model off unless requested (None: the
    planner's default). Live on `models/d2e_pendulum` planning ahead cut the latency p95 from
    34 to 8 ms, but cem_ilqr solved 9 of 12 swing-ups where planning between frame and command
    solved 30 of 30 (README, "The D2E world model")."""
    if requested is None and d2e:
        return False
    return requested


def _checked_parameters(spec, name: str, config):
    """Node ``name``'s parameters in ``spec`` (None: the graph has no such node), checked by its
    ``config`` class: a bad value is refused here, since the node would refuse it at start and
    the graph never become ready."""
    parameters = next((n.parameters for n in spec.nodes if n.name == name), None)
    if parameters is not None:
        try:
            config(**dict(parameters))
        except ValueError as exc:
            raise SystemExit(f"dlgpd control: {name}: {exc}") from None
    return parameters


def control(args) -> int:
    """`dlgpd control`: the whole graph, K trials, recorded."""
    prepare_environment(args.domain_id)
    root = Path(args.bag_root).resolve()
    evidence = _relative_bags(args.evidence, root)
    task, model_record = _preflight(
        args.model, [root / e for e in evidence], args.method, args.policy
    )
    task.variant(args.variant)
    d2e = model_record.get("family") == "d2e"  # the lag-stacked state, no gp_dynamics
    if d2e:
        given = [
            flag
            for flag, value in (
                ("--grow-evidence", args.grow_evidence),
                ("--success-model", args.success_model),
                ("--value-gamma", args.value_gamma),
                ("--inducing-points", args.inducing_points),
                ("--refit-steps", getattr(args, "refit_steps", None)),
            )
            if value
        ]
        if given:
            raise SystemExit(f"dlgpd control: {', '.join(given)} need gp_dynamics (a DLGPD model)")
    stamp = time.strftime("%Y%m%d-%H%M%S")
    bag = Path(args.bag or f"bags/control-{stamp}").resolve()
    if bag.exists() and any(bag.iterdir()):
        raise SystemExit(f"dlgpd control: bag {bag} already exists; choose another --bag")
    log_dir = Path(args.log_dir or bag.parent / "logs" / bag.name)
    planner = {"seed": args.seed, "threads": args.threads}
    planner |= {
        k: v
        for k, v in (
            ("horizon", args.horizon if args.horizon is not None else task.plan_horizon),
            ("candidates", args.candidates),
            ("iterations", args.iterations),
            ("noise_beta", args.noise_beta),
            (
                "corners",
                labels_corners(getattr(args, "corners", None), bool(args.success_model)),
            ),
            ("method", args.method),
            ("coast_steps", args.coast_steps),
            ("value_along", getattr(args, "value_along", None)),
            ("value_support", getattr(args, "value_support", None)),
            ("plan_ahead", ahead_default(getattr(args, "plan_ahead", None), d2e)),
            ("ahead_radius", getattr(args, "ahead_radius", None)),
            ("plan_budget", getattr(args, "plan_budget", None)),
            ("budget_quantile", args.budget_quantile),
            ("rollout_workers", getattr(args, "rollout_workers", None)),
            ("deadline", realtime_deadline(args, task)),
            ("policy_file", str(Path(args.policy).resolve()) if args.policy else None),
            # a d2e model: cem, ilqr and cem_ilqr plan on its recurrent GP in the planner
            ("world_model", str(Path(args.model).resolve()) if d2e else None),
        )
        if v is not None
    }
    if args.candidates is not None:  # as evaluate's: a tenth are elites, at most all kept
        planner["elites"] = max(1, args.candidates // 10)
        planner["keep_elites"] = min(PlannerConfig.keep_elites, planner["elites"])
    spec = with_parameters(
        load_graph(graph_path(args.graph)),
        {
            "sim_bridge": {
                "mode": "realtime" if args.realtime else "lockstep",
                "variant": args.variant,
                "episode_frames": args.steps + 1,
                "seed": args.seed,
            },
            "latent_encoder": {"model": args.model},
            "gp_dynamics": {
                "model": args.model,
                "bag_root": str(root),
                "evidence": evidence,
                "max_rollouts": args.max_rollouts,
                "evidence_seed": args.evidence_seed,
                "posterior": args.posterior,
                "state_file": str(log_dir / "gp_dynamics_state.json"),
            }
            | (
                {"max_evidence_transitions": args.max_evidence_transitions}
                if args.max_evidence_transitions is not None
                else {}
            ),
            "planner": planner,
            "recorder": {"bag": str(bag)},
        },
    )
    spec = with_parameters(spec, task_parameters(task))
    if d2e:
        spec = dataclasses.replace(
            spec, nodes=tuple(n for n in spec.nodes if n.name != "gp_dynamics")
        )
    planner_config = dict(_checked_parameters(spec, "planner", PlannerConfig))
    if args.inducing_points is not None:
        spec = with_parameters(spec, {"gp_dynamics": {"inducing_points": args.inducing_points}})
    if args.value_gamma is not None:
        spec = with_parameters(spec, {"gp_dynamics": {"value_gamma": args.value_gamma}})
    refit_steps = getattr(args, "refit_steps", None)
    if refit_steps is not None:
        spec = with_parameters(spec, {"gp_dynamics": {"refit_steps": refit_steps}})
    if args.success_model:  # SOLAR: plan on learned success, no dense reward leaves the sim
        labels = {"reward": "labels", "success_model": str(Path(args.success_model).resolve())}
        spec = with_parameters(
            spec, {"gp_dynamics": labels, "sim_bridge": {"publish_reward": False}}
        )
    from gp_dynamics.store import GPDynamicsConfig

    _checked_parameters(spec, "gp_dynamics", GPDynamicsConfig)
    labeller = getattr(args, "labeller", None)
    if labeller == "scripted":  # stands in for a person: judges from the ground truth
        spec = dataclasses.replace(
            spec, nodes=tuple(spec.nodes) + (scripted_labeller(args, task),)
        )
    launcher = Launcher(
        spec,
        str(log_dir),
        namespace=args.namespace or None,
        output=sys.stdout if args.verbose else None,
    )
    print(
        f"control: model {args.model}, "
        + (
            "no evidence (a d2e model: its recurrent GP carries its own inducing points), "
            if d2e
            else f"evidence {evidence} ({args.max_rollouts} rollouts), "
        )
        + f"variant {args.variant}, {'real time' if args.realtime else 'lockstep'}, "
        f"ROS_DOMAIN_ID={os.environ['ROS_DOMAIN_ID']}, bag {bag}, logs {log_dir}",
        flush=True,
    )
    names = [n.name for n in spec.nodes]
    alive = lambda: _check_alive(launcher, str(log_dir), names)  # noqa: E731
    client = None
    launcher.start()
    code = 0
    try:
        client = GraphClient(args.namespace or spec.namespace)
        client.wait_ready(args.start_timeout, alive, evidence=not d2e, recorder=True)
        if labeller == "keyboard":  # a person labels from another terminal
            print(
                f"control: waiting for a labeller: run `ROS_DOMAIN_ID="
                f"{os.environ['ROS_DOMAIN_ID']} ./dlgpd label"
                + (f" --namespace {args.namespace}" if args.namespace else "")
                + "` in another terminal",
                flush=True,
            )
        if labeller:
            client.wait_ready(args.labeller_timeout, alive, evidence=not d2e, labeller=True)
            print("control: labeller on the graph; its labels are recorded", flush=True)
        ev = client.evidence
        if d2e:
            method = planner_config.get("method", PlannerConfig.method)
            print(
                f"control: d2e model, method {method} on the lag-stacked state"
                + (
                    ""
                    if method == "policy"
                    else " (the planner plans on the recurrent GP's means, terminal value: "
                    + ("the policy's critic" if args.policy else "none")
                    + ")"
                )
                + " (no gp_dynamics)",
                flush=True,
            )
        else:
            print(
                f"control: evidence {ev.evidence_id} in force ({ev.rollouts} rollouts, "
                f"{ev.transitions} transitions, {ev.posterior} posterior"
                + (
                    f", hyperparameters refitted in {ev.refit_steps} steps"
                    if ev.refit_steps
                    else ""
                )
                + ")",
                flush=True,
            )
        records = run_trials(
            client, args.episodes, args.seed, args.variant, alive, grow=args.grow_evidence
        )
        record = summary(
            records,
            {
                "model": args.model,
                "family": model_record.get("family", "dlgpd"),
                "checkpoint_id": model_record["checkpoint_id"],
                "evidence": None
                if d2e
                else {
                    "bags": list(args.evidence),
                    "rollouts": int(ev.rollouts),
                    "evidence_seed": args.evidence_seed,
                    "evidence_id": ev.evidence_id,
                    "refit_steps": int(ev.refit_steps),
                },
                "variant": args.variant,
                "mode": "realtime" if args.realtime else "lockstep",
                "planner": planner_config,
                "cem": dataclasses.asdict(PlannerConfig(**planner_config).cem()),
                "posterior": args.posterior,
                "grow_evidence": bool(args.grow_evidence),
                "bag": str(bag),
            },
        )
        record["node_restarts"] = launcher.restarts()
        lat = record["latency_ms"]
        print(
            f"mean return {record['mean_return']:.1f}, successes {record['successes']}/"
            f"{len(records)}, latency p50 {lat['p50']:.1f} ms p95 {lat['p95']:.1f} ms, deadline "
            f"misses {record['deadline_misses']}; bag {bag}",
            flush=True,
        )
        _report_restarts(record["node_restarts"], bag)
        _write_json(args.json, record)
        if records and not client.wait_for_recorder():
            print("control: warning: the recorder did not confirm every latent", file=sys.stderr)
        if args.serve:
            client.close()  # stop following the topics: `dlgpd trials` clients do that
            client = None
            print("control: graph keeps running (Ctrl-C to stop)", flush=True)
            while True:
                alive()
                time.sleep(0.2)
    except KeyboardInterrupt:
        pass
    except (TimeoutError, RuntimeError) as exc:
        print(f"dlgpd control: error: {exc}; logs in {log_dir}", file=sys.stderr)
        code = 1
    finally:
        if client is not None:
            client.close()
        launcher.stop()
    return code


def trials(args) -> int:
    """`dlgpd trials`: swing-up trials against a running control graph."""
    prepare_environment(args.domain_id)
    client = GraphClient(args.namespace, name="dlgpd_trials")
    try:
        client.wait_ready(args.start_timeout)
        records = run_trials(client, args.episodes, args.seed, args.variant, lambda: None)
        record = summary(
            records, {"variant": args.variant, "evidence_id": client.evidence.evidence_id}
        )
        print(
            f"mean return {record['mean_return']:.1f}, successes {record['successes']}/"
            f"{len(records)}, latency p95 {record['latency_ms']['p95']:.1f} ms",
            flush=True,
        )
        _write_json(args.json, record)
    except TimeoutError as exc:
        print(
            f"dlgpd trials: error: {exc} (is `dlgpd control --serve` running in domain "
            f"{os.environ['ROS_DOMAIN_ID']}?)",
            file=sys.stderr,
        )
        return 1
    finally:
        client.close()
    return 0


def swap_evidence(args) -> int:
    """`dlgpd swap-evidence`: one ~/swap_evidence call; exit 0 when the swap succeeded."""
    if not 0 <= args.refit_steps <= 2**32 - 1:
        raise SystemExit(
            f"dlgpd swap-evidence: --refit-steps must be >= 0, got {args.refit_steps}"
        )
    prepare_environment(args.domain_id)
    client = GraphClient(args.namespace, name="dlgpd_swap")
    try:
        response = client.swap(
            args.bags, args.max_rollouts, args.model, args.timeout, args.refit_steps
        )
    except TimeoutError as exc:
        print(
            f"dlgpd swap-evidence: error: {exc} (domain {os.environ['ROS_DOMAIN_ID']})",
            file=sys.stderr,
        )
        return 1
    finally:
        client.close()
    state = "succeeded" if response.success else "FAILED"
    print(
        f"swap {state} in {response.seconds:.2f} s: {response.message} (evidence "
        f"{response.evidence_id}, {response.transitions} transitions)"
    )
    return 0 if response.success else 1
