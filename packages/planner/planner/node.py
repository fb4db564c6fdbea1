"""planner node: one effort command per input (camera frame or latent) and a PlanInfo.

policy random/zero answers camera frames (exploration). policy cem answers latents by CEM on
the gp_dynamics snapshot; without fresh latents or a live gp_dynamics it commands zero effort.
"""

from __future__ import annotations

import time
from collections import deque

import numpy as np
import torch
from diagnostic_msgs.msg import DiagnosticArray
from dlgpd_interfaces.msg import DynamicsSnapshot, EvidenceInfo, Latent, PlanInfo
from rclpy.clock import Clock, ClockType
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import Image
from std_msgs.msg import Float64MultiArray

from dlgpd_common.diagnostics import OK, WARN, microseconds, publish_counters
from dlgpd_common.ros_params import declare_config
from dlgpd_common.spin import spin_node
from dlgpd_common.stamps import stamp_ns
from dlgpd_common.total import TotalNode
from planner.budget import Deadline
from planner.policies import DESCRIPTIONS, PlannerConfig, make_policy

MAX_LATENT_DIM = 64
TIMES_KEPT = 6000  # 5 minutes of steps at 20 Hz
MAX_SNAPSHOT_POINTS = 100_000  # per GP group; the shipped evidence has at most ~6000

LATCHED = QoSProfile(
    depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL
)


class Planner(TotalNode):
    def __init__(self) -> None:
        super().__init__("planner")
        self.controller = None
        self.config: PlannerConfig = declare_config(
            self, PlannerConfig, DESCRIPTIONS, dynamic={"method": self._set_method}
        )
        qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        self.command_pub = self.create_publisher(
            Float64MultiArray, "effort_controller/commands", qos
        )
        self.info_pub = self.create_publisher(PlanInfo, "planner/info", qos)
        log = self.get_logger()
        if self.config.policy != "cem":
            self.policy = make_policy(self.config)
            self.create_subscription(Image, "camera/image_raw", self._on_image, qos)
            log.info(f"planner: policy {self.policy.name}, seed {self.config.seed}")
            return
        self._setup_cem()

    # -- model-free policies ----------------------------------------------------------------
    def _on_image(self, msg: Image) -> None:
        start = time.perf_counter()
        ns = stamp_ns(msg.header.stamp)
        if ns < 0:
            raise ValueError(f"frame stamp before time zero ({ns} ns)")  # counted, dropped
        action = self.policy.act(ns)
        self._publish(action, self.policy.name, msg.header, start, planned=action)

    def _publish(
        self, action, method, header, start, evidence_id="", predicted=float("nan"), planned=()
    ) -> None:
        action = np.clip(
            np.asarray(action, float), self.config.action_low, self.config.action_high
        )
        self.command_pub.publish(Float64MultiArray(data=[float(a) for a in action]))
        info = PlanInfo(
            method=method,
            predicted_return=float(predicted),
            compute_time=time.perf_counter() - start,
            evidence_id=evidence_id,
            planned_actions=[float(a) for a in np.asarray(planned).reshape(-1)],
            action_dim=self.config.action_dim,
        )
        if header is not None:
            info.header = header
        self.info_pub.publish(info)

    # -- cem --------------------------------------------------------------------------------
    def _setup_cem(self) -> None:
        from gp_dynamics.posterior import FusedMean
        from gp_dynamics.snapshot_msg import msg_to_means

        from planner.control import Controller, RecurrentWorld, Snapshot

        c = self.config
        torch.set_num_threads(c.threads)
        self._FusedMean, self._msg_to_means, self._Snapshot = FusedMean, msg_to_means, Snapshot
        policy = None
        if c.policy_file:  # a bad file stops the start with its reason (spin_node logs it)
            from planner.actor import load_policy

            policy = load_policy(c.policy_file)
            if policy.action_dim != c.action_dim:
                raise ValueError(
                    f"policy_file {c.policy_file} commands {policy.action_dim} actions, this "
                    f"planner {c.action_dim}"
                )
            self.get_logger().info(
                f"policy {policy.policy_id} for model {policy.checkpoint_id} loaded from "
                f"{c.policy_file}"
            )
        world = None
        if c.world_model:  # a d2e model: plan on its recurrent GP (a bad folder stops the start)
            from gp_dynamics import d2e
            from gp_dynamics.rgp import RGPMean

            model, record = d2e.load_model(c.world_model)
            world = RecurrentWorld(RGPMean(model.dynamics), str(record["checkpoint_id"]))
            self.get_logger().info(
                f"world model {record['checkpoint_id']} from {c.world_model}: recurrent GP of "
                f"lag {model.config.rgp.lag}, lag-stacked state of {world.mean.state_dim}"
            )
        self.controller = Controller(
            c.cem(),
            c.action_dim,
            c.dynamics_timeout,
            c.seed,
            c.plan_budget,
            c.method,
            c.ilqr(),
            c.terminal_weight,
            c.coast_steps,
            c.budget_quantile,
            policy,
            c.value_along,
            c.value_support,
            c.plan_ahead,
            c.ahead_radius,
            world,
            c.rollout_workers,
        )
        self._workers_lost = 0
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._last_latent: float | None = None
        self._last_header = None
        self._timed_out = False
        self._last_reason = ""
        # this episode's decision and publication times, frame ages at the plan's start and
        # times of the plans made ahead (s), for the diagnostics: the newest TIMES_KEPT, so a
        # graph that never resets stays bounded in memory and in its 1 Hz percentiles
        self._times: tuple[int, deque, deque, deque, deque] = (-1, *(deque() for _ in range(4)))
        self._deadline = Deadline(c.deadline) if c.deadline > 0 else None
        if self._deadline is not None:  # when each frame's tick was published
            self.create_subscription(
                ClockMsg,
                "/clock",
                self._on_clock,
                QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE),
            )
        self.create_subscription(
            Latent,
            "latent",
            self._on_latent,
            QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE),
        )
        self.create_subscription(
            DynamicsSnapshot, f"{c.dynamics}/snapshot", self._on_snapshot, LATCHED
        )
        self.create_subscription(
            EvidenceInfo, f"{c.dynamics}/evidence", self._on_evidence, LATCHED
        )
        self.diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.create_timer(0.05, self._check_latent_timeout, clock=self._steady)
        self.create_timer(1.0, self._publish_diagnostics)
        self.get_logger().info(
            f"planner: method {c.method}; CEM {c.candidates} x {c.iterations}, iLQR "
            f"{c.ilqr_iterations} iterations, horizon {c.horizon}, warm start "
            f"{c.warm_start}, dynamics from {c.dynamics}, {c.threads} thread(s), budget "
            f"{c.plan_budget * 1e3:.0f} ms"
            + (f", deadline {c.deadline * 1e3:.0f} ms after each tick" if c.deadline else "")
        )

    def _snapshot_problem(self, msg: DynamicsSnapshot) -> str:
        """Why a snapshot cannot be planned on ('' if it can): sizes, values, dimensions."""
        k = self.config.action_dim
        if msg.action_dim != k:
            return f"action_dim {msg.action_dim}, this planner commands {k}"
        d = int(msg.latent_dim)
        if not 1 <= d <= MAX_LATENT_DIM:
            return f"latent_dim {d} outside 1..{MAX_LATENT_DIM}"
        for name, gp, groups in (("transition", msg.transition, d), ("reward", msg.reward, 1)):
            if gp.num_gps != groups or gp.input_dim != d + k:
                return (
                    f"{name} GPs {gp.num_gps} x input {gp.input_dim}, expected {groups} x {d + k}"
                )
            if gp.num_points > MAX_SNAPSHOT_POINTS:
                return f"{name} has {gp.num_points} points (at most {MAX_SNAPSHOT_POINTS})"
            for field in ("lengthscale", "points", "weights", "constant"):
                values = np.asarray(getattr(gp, field), dtype=np.float64)
                if not np.isfinite(values).all():
                    return f"{name}.{field} holds non-finite values"
            if not (np.asarray(gp.lengthscale) > 0).all():
                return f"{name}.lengthscale must be > 0"
        return ""

    def _set_method(self, method) -> None:
        """Parameter callback: switch the method from the next plan on (ValueError refuses)."""
        if self.controller is None:
            raise ValueError("this planner runs a model-free policy; method needs policy cem")
        old = self.controller.method
        self.controller.set_method(str(method))
        self.get_logger().info(f"method {old} -> {method}, from the next plan on")

    def _on_snapshot(self, msg: DynamicsSnapshot) -> None:
        from gp_dynamics.snapshot_msg import msg_to_success, msg_to_value

        problem = self._snapshot_problem(msg)
        try:
            # the snapshot says what to plan on: its reward GP, or (reward labels) the success
            # model gp_dynamics fitted to sparse labels - then the reward GP is not evaluated
            success = None if problem else msg_to_success(msg)
            if not problem and success is not None:
                from gp_dynamics.labelled import LabelledMean

                fused = LabelledMean(
                    self._msg_to_means(msg.transition), self._msg_to_means(msg.reward), success
                )
            elif not problem:
                fused = self._FusedMean(
                    self._msg_to_means(msg.transition), self._msg_to_means(msg.reward)
                )
            if not problem:
                fused.value = msg_to_value(msg)  # terminal value of this evidence version
        except (ValueError, RuntimeError, IndexError) as exc:
            problem = str(exc)
        if problem:
            self.controller.counters["snapshots_rejected"] += 1
            self.get_logger().error(
                f"rejected a dynamics snapshot {msg.evidence_id[:40]!r} ({problem}); keeping "
                "the old one",
                throttle_duration_sec=5.0,
            )
            return
        # one throw-away rollout: allocations and caches warm before the first real deadline
        fused.rollout_returns(
            torch.zeros(fused.latent_dim), torch.zeros(8, 4, self.config.action_dim)
        )
        snapshot = self._Snapshot(msg.evidence_id, fused, msg.checkpoint_id)
        self.controller.on_snapshot(snapshot, time.monotonic())
        self.get_logger().info(
            f"dynamics snapshot {msg.evidence_id} ({msg.posterior}, reward "
            f"{msg.reward_source or 'dense'}"
            + (
                ""
                if fused.value is None
                else f", terminal value of {fused.value.points.shape[0]} support states"
            )
            + ") in use"
        )

    def _on_evidence(self, msg: EvidenceInfo) -> None:
        self.controller.on_heartbeat(msg.evidence_id, time.monotonic())

    def _on_clock(self, msg: ClockMsg, info) -> None:
        self._deadline.tick(stamp_ns(msg.clock), int(info["source_timestamp"]))

    def _on_latent(self, msg: Latent) -> None:
        start = time.perf_counter()
        self._last_latent, self._last_header, self._timed_out = time.monotonic(), msg.header, False
        latent = np.asarray(msg.mean, dtype=np.float64)
        budget, age = None, None
        if self._deadline is not None:
            budget, age = self._deadline.budget(
                stamp_ns(msg.header.stamp), time.time_ns(), self.controller.plan_budget
            )
        decision = self.controller.act(
            latent, int(msg.episode), int(msg.step), time.monotonic(), msg.model_id, budget
        )
        decided = time.perf_counter()
        self._report(decision.reason)
        self._publish(
            decision.action,
            decision.method,
            msg.header,
            start,
            decision.evidence_id,
            decision.predicted_return,
            decision.planned if decision.planned is not None else decision.action,
        )
        if self._times[0] != msg.episode:
            self._times = (int(msg.episode), *(deque(maxlen=TIMES_KEPT) for _ in range(4)))
        self._times[1].append(decided - start)
        self._times[2].append(time.perf_counter() - decided)
        if age is not None:
            self._times[3].append(age)
        preparing = time.perf_counter()  # the command is out: plan the next step ahead
        if self.controller.prepare():
            self._times[4].append(time.perf_counter() - preparing)

    def _report(self, reason: str, quiet: bool = False) -> None:
        """Log each change of state once (not every control step)."""
        if reason != self._last_reason:
            if reason and quiet:
                self.get_logger().info(f"commanding zero effort: {reason}")
            elif reason:
                self.get_logger().warning(f"commanding zero effort: {reason}")
            else:
                self.get_logger().info("planning again")
            self._last_reason = reason

    def _check_latent_timeout(self) -> None:
        if self._last_latent is None or self._timed_out:
            return
        silent = time.monotonic() - self._last_latent
        if silent > self.config.latent_timeout:
            self._timed_out = True  # once per gap: a zero-order-hold sim keeps the zero
            self.controller.counters["latent_timeouts"] += 1
            # info, not a warning: between episodes the sim is idle by design
            self._report(f"no fresh latent for {silent:.2f} s (sim idle?)", quiet=True)
            zero = np.zeros(self.config.action_dim)
            self._publish(zero, "zero", self._last_header, time.perf_counter(), planned=zero)

    def _publish_diagnostics(self) -> None:
        snapshot = self.controller.snapshot
        values = dict(sorted(self.controller.counters.items()))
        values["evidence_id"] = snapshot.evidence_id if snapshot else ""
        if self._deadline is not None:
            values.setdefault("plans_cut_by_deadline", 0)
            values["latents_without_tick"] = self._deadline.unknown
        episode, decide, publish, ages, ahead = self._times
        if decide:  # this episode's: the decision alone, and publishing command and PlanInfo
            values["times_episode"] = episode
            values |= microseconds("decide", decide) | microseconds("publish", publish, (95,))
        if ahead:  # plans made ahead (plan_ahead), after their step's command
            values |= microseconds("ahead", ahead)
        deviations = self.controller.planner.deviations
        if deviations:  # |latent - prediction| of the newest plans made ahead (latent units)
            values["ahead_deviation_p95"] = round(float(np.percentile(deviations, 95)), 4)
        if ages:  # how old frames were when their plans started (tick to latent)
            values |= microseconds("frame_age", ages)
        workers = self.controller.planner.workers
        if workers is not None:  # planner.workers: processes scoring part of CEM's candidates
            values["rollout_workers"] = workers.alive
            values |= workers.counters
            for problem in workers.problems[self._workers_lost :]:
                self.get_logger().warning(
                    f"rollout worker lost ({problem}); {workers.alive} left, the planner "
                    "scores their share itself"
                )
            self._workers_lost = len(workers.problems)
        publish_counters(
            self,
            self.diag_pub,
            values,
            WARN if self._last_reason else OK,
            self._last_reason or "planning",
        )

    def destroy_node(self) -> None:
        self.controller.close()
        super().destroy_node()


def main(args=None) -> None:
    spin_node(Planner, args)


if __name__ == "__main__":
    main()
