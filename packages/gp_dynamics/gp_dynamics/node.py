"""gp_dynamics node: owns the evidence, publishes it as mean snapshots, serves ~/swap_evidence.

It also follows ``latent`` and ``sim/step`` and collects each episode the graph completes
(``gp_dynamics.live``); a SwapEvidence request with mode "append" and no bag paths (or the
``grow_live`` parameter) appends those episodes to the evidence: online evidence growth.

Planners evaluate the published snapshot locally (one plan = one snapshot), so prediction never
waits for this node and continues on the old evidence while a swap is being built here.

One executor thread runs every callback. A swap or growth (seconds; a hyperparameter refit adds
more) is built on a thread of its own while the service callback, a coroutine, waits for it, so
the executor goes on taking latents, steps and the diagnostics timer meanwhile. The service and
the live-growth timer share a mutually exclusive callback group of their own: builds run one
after another, a request that arrives during one waits for it. The heartbeat has a thread of
its own too. (rclpy's MultiThreadedExecutor, used here before, kept
this node at 30-96 % of a core in a 20 Hz run, spinning in its wait-set loop, and its heartbeat
fell silent for up to 2.5 s, so the planner held zero effort for up to 15 steps of an episode;
docs/NOTEBOOK.md, "The gp_dynamics heartbeat".)
"""

from __future__ import annotations

import threading
import time
from collections import Counter

import torch
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray
from dlgpd_interfaces.msg import DynamicsSnapshot, EvidenceInfo, Latent, StepInfo
from dlgpd_interfaces.srv import SwapEvidence
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.task import Future

from dlgpd_common.diagnostics import ERROR, OK, publish_counters
from dlgpd_common.ros_params import declare_config
from dlgpd_common.spin import spin_node
from dlgpd_common.stamps import stamp_ns
from dlgpd_common.total import TotalNode
from gp_dynamics.live import EpisodeCollector
from gp_dynamics.model import load_model
from gp_dynamics.snapshot_msg import snapshot_msg
from gp_dynamics.store import DESCRIPTIONS, EvidenceStore, GPDynamicsConfig, SwapError

LATCHED = QoSProfile(
    depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL
)


MODES = ("replace", "append")


def _time(t: float) -> Time:
    sec = int(t)
    return Time(sec=sec, nanosec=int((t - sec) * 1e9))


class GPDynamicsNode(TotalNode):
    def __init__(self) -> None:
        super().__init__("gp_dynamics")
        self.config: GPDynamicsConfig = declare_config(self, GPDynamicsConfig, DESCRIPTIONS)
        torch.set_num_threads(self.config.threads)
        self.loaded = load_model(self.config.model)
        self.store = EvidenceStore(self.loaded, self.config)
        self.counters = Counter(
            swaps_succeeded=0,
            swaps_failed=0,
            growths=0,
            versions_from_unfinished_bags=0,
            heartbeat_errors=0,
        )
        self.snapshot_pub = self.create_publisher(DynamicsSnapshot, "~/snapshot", LATCHED)
        self.evidence_pub = self.create_publisher(EvidenceInfo, "~/evidence", LATCHED)
        self.diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self._announcing = threading.Lock()  # announcements and heartbeats, one at a time
        self._announced = None  # the version whose snapshot was published last
        log = self.get_logger()
        try:
            version, how = self.store.start()
            if self.config.labels:
                log.info(
                    f"gp_dynamics: reward labels - planners score states with the success model "
                    f"of {list(version.success_bags) or str(self.config.success_path)}; no "
                    "recorded reward is read"
                )
            log.info(
                f"gp_dynamics: model {self.config.model} ({self.loaded.checkpoint_id}); {how}: "
                f"{list(version.bag_paths)}, {version.evidence.rollouts} rollouts, "
                f"{version.evidence.transitions} transitions, evidence {version.evidence_id} "
                f"({self.config.posterior} posterior{_refit_text(version)}, built in "
                f"{version.seconds:.2f} s)"
            )
            self._warn(version)
            self._publish(version)
        except SwapError as exc:
            log.error(
                f"gp_dynamics: no evidence in force ({exc}); planners hold zero effort until a "
                "~/swap_evidence call succeeds"
            )
        model = self.loaded.model
        self.collector = EpisodeCollector(
            model.latent_dim,
            model.action_dim,
            self.loaded.checkpoint_id,
            self.config.task,
            rewards=not self.config.labels,
        )
        deep = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        self.create_subscription(Latent, "latent", self._on_latent, deep)
        self.create_subscription(StepInfo, "sim/step", self._on_step, deep)
        self._wake = self.create_guard_condition(lambda: None)  # a build finished: resume
        builds = MutuallyExclusiveCallbackGroup()  # one swap or growth at a time, in turn
        self.create_service(SwapEvidence, "~/swap_evidence", self._on_swap, callback_group=builds)
        self.create_timer(0.5, self._grow_live, callback_group=builds)
        self.create_timer(1.0, self._publish_diagnostics)
        self._stopping = threading.Event()
        self._beating = threading.Thread(target=self._heartbeats, name="heartbeat", daemon=True)
        self._beating.start()

    def _evidence_info(self, version) -> EvidenceInfo:
        e = version.evidence
        return EvidenceInfo(
            evidence_id=version.evidence_id,
            source_bags=list(version.bag_paths),
            transitions=e.transitions,
            rollouts=e.rollouts,
            checkpoint_id=e.checkpoint_id,
            stamp=_time(version.installed),
            variants=list(e.variants),
            posterior=self.config.posterior,
            inducing_points=self.config.inducing_points
            if self.config.posterior == "sparse"
            else 0,
            refit_steps=version.refit_steps,
        )

    def _publish(self, version) -> None:
        model = self.loaded.model
        msg = snapshot_msg(
            version,
            self.loaded.checkpoint_id,
            self.config.posterior,
            model.latent_dim,
            model.action_dim,
        )
        msg.header.stamp = self.get_clock().now().to_msg()
        self.snapshot_pub.publish(msg)  # the snapshot first: its id is announced only after
        with self._announcing:  # no heartbeat of the version before can follow this one
            self._announced = version
            self.evidence_pub.publish(self._evidence_info(version))

    def _heartbeats(self) -> None:
        """The heartbeat thread: republish the announced evidence every ``heartbeat_period``
        (never a version whose snapshot is not out yet) until the node is destroyed."""
        while not self._stopping.wait(self.config.heartbeat_period):
            with self._announcing:
                if self._announced is None:
                    continue
                try:
                    self.evidence_pub.publish(self._evidence_info(self._announced))
                except Exception as exc:  # noqa: BLE001 (never let the heartbeat thread die)
                    if self._stopping.is_set() or not self.context.ok():
                        return  # shutdown under a publish: the thread ends
                    self.counters["heartbeat_errors"] += 1
                    self.get_logger().error(
                        f"heartbeat failed: {type(exc).__name__}: {exc}",
                        throttle_duration_sec=10.0,
                    )

    def destroy_node(self) -> None:
        self._stopping.set()
        self._beating.join(timeout=2 * self.config.heartbeat_period + 1.0)
        super().destroy_node()

    def _refusal(self, response, started: float, reason: str, old):
        self.counters["swaps_failed"] += 1
        response.success = False
        response.message = (
            f"{reason}; evidence {old.evidence_id if old else 'none'} stays in force"
        )
        response.evidence_id = old.evidence_id if old else ""
        response.transitions = old.evidence.transitions if old else 0
        response.seconds = time.monotonic() - started
        self.get_logger().warning(response.message)
        return response

    async def _off_thread(self, build):
        """``build()`` run on a thread of its own; its result (or exception) once it is done.
        The executor serves other callbacks meanwhile and is woken when the build ends."""
        done = Future()

        def work() -> None:
            try:
                done.set_result(build())
            except BaseException as exc:  # noqa: BLE001 (handed to the waiting coroutine)
                done.set_exception(exc)
            finally:
                self._wake.trigger()

        threading.Thread(target=work, name="evidence-build", daemon=True).start()
        return await done

    async def _on_swap(self, request: SwapEvidence.Request, response: SwapEvidence.Response):
        started = time.monotonic()
        old = self.store.current
        mode = request.mode or "replace"
        if mode not in MODES:
            return self._refusal(
                response, started, f"mode must be one of {MODES}, got {request.mode[:40]!r}", old
            )
        steps = int(request.refit_steps)
        if mode == "append":
            return await self._grow(
                list(request.bag_paths), int(request.max_rollouts), response, steps
            )
        paths, max_rollouts, which = (
            list(request.bag_paths),
            int(request.max_rollouts),
            request.model,
        )
        try:
            version = await self._off_thread(
                lambda: self.store.swap(paths, max_rollouts, which, refit_steps=steps)
            )
        except SwapError as exc:
            return self._refusal(response, started, f"swap refused: {exc}", old)
        self._publish(version)
        self.counters["swaps_succeeded"] += 1
        response.success = True
        response.evidence_id = version.evidence_id
        response.transitions = version.evidence.transitions
        response.seconds = time.monotonic() - started
        response.message = (
            f"evidence {version.evidence_id} in force: {version.evidence.rollouts} rollouts, "
            f"{version.evidence.transitions} transitions of {list(version.evidence.variants)} "
            f"from {list(version.bag_paths)}"
            + (
                f", success model fitted to the labels of {list(version.success_bags)}"
                if version.success_bags
                else ""
            )
            + _refit_text(version)
            + f" (was {old.evidence_id if old else 'none'})"
            + self._warn(version)
        )
        self.get_logger().info(f"swap: {response.message} in {response.seconds:.2f} s")
        return response

    def _warn(self, version) -> str:
        """``version``'s note as a message suffix, logged and counted ("" without a note)."""
        if not version.note:
            return ""
        self.counters["versions_from_unfinished_bags"] += 1
        self.get_logger().warning(f"evidence {version.evidence_id}: {version.note}")
        return f"; WARNING: {version.note}"

    async def _grow(
        self, bag_paths: list[str], max_rollouts: int, response=None, refit_steps: int = 0
    ):
        """Append bags' rollouts, or (no bags) the live episodes collected since last time."""
        started = time.monotonic()
        old = self.store.current
        live = [] if bag_paths else self.collector.take()
        try:
            version, appended, evicted = await self._off_thread(
                lambda: self.store.grow(bag_paths, max_rollouts, live, refit_steps)
            )
        except SwapError as exc:
            self.collector.put_back(live)
            if response is None:
                self.get_logger().warning(f"growth failed: {exc}", throttle_duration_sec=10.0)
                return None
            return self._refusal(response, started, f"growth refused: {exc}", old)
        self._publish(version)
        self.counters["growths"] += 1
        self.counters["live_episodes_appended"] += len(live)
        self.counters["transitions_evicted"] += evicted
        e = version.evidence
        message = (
            f"evidence {version.evidence_id} in force: appended {appended} rollout(s) "
            f"({'live episodes ' + ','.join(str(x.episode) for x in live) if live else bag_paths}), "
            f"evicted {evicted} oldest transitions; now {e.rollouts} rollouts, {e.transitions} "
            f"transitions of {list(e.variants)}{_refit_text(version)} "
            f"(was {old.evidence_id if old else 'none'})" + self._warn(version)
        )
        self.get_logger().info(f"growth: {message} in {time.monotonic() - started:.2f} s")
        if response is None:
            return None
        response.success = True
        response.evidence_id = version.evidence_id
        response.transitions = e.transitions
        response.seconds = time.monotonic() - started
        response.message = message
        return response

    async def _grow_live(self) -> None:
        if self.config.grow_live and self.collector.pending:
            await self._grow([], 0)

    def _on_latent(self, msg: Latent) -> None:
        self.collector.on_latent(stamp_ns(msg.header.stamp), msg.mean, msg.model_id)

    def _on_step(self, msg: StepInfo) -> None:
        self.collector.on_step(
            stamp_ns(msg.header.stamp),
            int(msg.episode),
            int(msg.step),
            msg.effort,
            float(msg.reward),
            bool(msg.episode_end),
            bool(msg.truncated),
            msg.task,
            msg.variant,
        )

    def _publish_diagnostics(self) -> None:
        version = self.store.current
        publish_counters(
            self,
            self.diag_pub,
            self.counters
            | {f"live_{k}": v for k, v in sorted(self.collector.counters.items())}
            | {
                "live_episodes_pending": self.collector.pending,
                "evidence_transitions": version.evidence.transitions if version else 0,
                "evidence_id": version.evidence_id if version else "",
                "state_file_error": self.store.state_error,
            },
            OK if version else ERROR,
            f"evidence {version.evidence_id}" if version else "no evidence in force",
            self.loaded.checkpoint_id,
        )


def _refit_text(version) -> str:
    """How ``version``'s hyperparameters came about, as a message part ("" = trained ones)."""
    if not version.refit_steps:
        return ""
    info = version.refit
    if info is None:
        return f", hyperparameters of an earlier {version.refit_steps}-step refit"
    return (
        f", hyperparameters refitted in {info.steps} steps on {info.points[0]} transitions "
        f"({info.seconds:.1f} s; transition NLL {info.transition_nll[0]:.2f} -> "
        f"{info.transition_nll[1]:.2f})"
    )


def main(args=None) -> None:
    spin_node(GPDynamicsNode, args)


if __name__ == "__main__":
    main()
