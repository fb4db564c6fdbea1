"""sim_bridge node: steps a task (``sim_bridge.tasks``), publishes camera frames, takes effort
commands."""

from __future__ import annotations

import math
import os
import threading
import time
from collections import Counter

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray
from dlgpd_interfaces.msg import StepInfo
from dlgpd_interfaces.srv import ResetEpisode
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import CameraInfo, Image, JointState
from std_msgs.msg import Float64MultiArray, Header

from dlgpd_common.diagnostics import ERROR, OK, publish_counters
from dlgpd_common.ros_params import declare_config
from dlgpd_common.spin import spin_node
from dlgpd_common.total import TotalNode
from sim_bridge.config import DESCRIPTIONS, SimConfig
from sim_bridge.tasks import TaskEnv, sanitize_action

RESPAWN_EPISODES = 1_000_000
RESPAWN_STEPS = 100_000_000
FRAME_ID = "camera"


def stamp(t: float) -> Time:
    sec = int(math.floor(t))
    return Time(sec=sec, nanosec=int(round((t - sec) * 1e9)) % 1_000_000_000)


class SimBridge(TotalNode):
    def __init__(self) -> None:
        super().__init__("sim_bridge")
        self.config: SimConfig = declare_config(self, SimConfig, DESCRIPTIONS)
        self.env = TaskEnv(
            self.config.task, self.config.variant, self.config.image_size, self.config.seed
        )
        self.task = self.env.task
        self.counters: Counter[str] = Counter()
        self._lock = threading.Lock()
        self._command_event = threading.Event()
        self._latest_command: np.ndarray | None = None
        self._pending_reset: dict | None = None
        self._episode = -1
        self._step_index = 0
        self._sim_step = 0  # global step count; sim time = _sim_step * dt, monotonic over episodes
        self._stop = threading.Event()
        self._held_command = np.zeros(self.task.action_dim)  # realtime: zero-order hold
        # A respawned sim (the launcher counts starts) must never reuse an episode id or a
        # stamp of its predecessor: it numbers episodes from (starts - 1) * RESPAWN_EPISODES and
        # runs its clock from (starts - 1) * RESPAWN_STEPS steps (~58 days of sim time apart).
        self.starts = max(1, int(os.environ.get("DLGPD_START_COUNT", "1") or 1))
        if self.starts > 1:
            self._episode = (self.starts - 1) * RESPAWN_EPISODES - 1
            self._sim_step = (self.starts - 1) * RESPAWN_STEPS

        # Deep reliable history: a subscriber that lags for a moment (the recorder compressing a
        # chunk) catches up instead of losing samples that keep-last 10 would overwrite.
        qos = QoSProfile(depth=self.config.qos_depth, reliability=ReliabilityPolicy.RELIABLE)
        self.image_pub = self.create_publisher(Image, "camera/image_raw", qos)
        self.info_pub = self.create_publisher(CameraInfo, "camera/camera_info", qos)
        self.joint_pub = self.create_publisher(JointState, "joint_states", qos)
        self.step_pub = self.create_publisher(StepInfo, "sim/step", qos)
        self.clock_pub = self.create_publisher(Clock, "/clock", qos)
        # what a recorder must hear from the first frame on (wait_for_recorder)
        self._data_pubs = (
            self.image_pub,
            self.info_pub,
            self.joint_pub,
            self.step_pub,
            self.clock_pub,
        )
        self.diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.command_sub = self.create_subscription(
            Float64MultiArray, "effort_controller/commands", self._on_command, qos
        )
        self.create_service(ResetEpisode, "~/reset", self._on_reset)
        # lockstep pacing by the recorder: the sim step of the newest recorded frame
        self._recorded_step: int | None = None
        self._recorded_event = threading.Event()
        if self.config.recorder_lag_max:
            self.create_subscription(
                Header,
                "recorder/progress",
                self._on_recorder_progress,
                QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE),
            )
        self.create_timer(1.0, self._publish_diagnostics)
        self._camera_info = self._make_camera_info()
        self._thread = threading.Thread(target=self._run, name="sim_loop", daemon=True)
        self._thread.start()
        if self.starts > 1:
            self.get_logger().warning(
                f"respawned (start {self.starts}): episodes from {self._episode + 1}, sim time "
                f"from {self._sim_step * self.task.dt:.0f} s; the episode that was running is lost"
            )
        self.get_logger().info(
            f"sim_bridge: {self.config.mode}, task {self.task.name}, "
            f"variant {self.config.variant}, "
            f"{self.config.episode_frames} frames/episode, max_episodes {self.config.max_episodes}"
        )

    # -- inputs -----------------------------------------------------------------------------
    def _on_command(self, msg: Float64MultiArray) -> None:
        effort, problem = sanitize_action(list(msg.data), self.task)
        self.counters["commands_received"] += 1
        if problem:
            self.counters[f"commands_{problem}"] += 1
            if self.counters[f"commands_{problem}"] == 1:
                self.get_logger().warning(
                    f"bad effort command ({problem}: {list(msg.data)[:4]}); "
                    "using "
                    + ("the clipped value" if problem == "clipped" else "zero")
                    + "; further ones are only counted in /diagnostics"
                )
        with self._lock:
            self._latest_command = effort
        self._command_event.set()

    def _on_recorder_progress(self, msg: Header) -> None:
        step = round((msg.stamp.sec + msg.stamp.nanosec * 1e-9) / self.task.dt)
        with self._lock:
            if self._recorded_step is None or step > self._recorded_step:
                self._recorded_step = step
        self._recorded_event.set()

    def _await_recorder(self) -> None:
        """Lockstep: hold the next frame while the recorder is too far behind (no deadline)."""
        limit = self.config.recorder_lag_max
        if not limit or self.config.mode != "lockstep":
            return
        waited, warned = time.monotonic(), False
        while not self._stop.is_set():
            with self._lock:
                if self._recorded_step is None:
                    self._recorded_step = self._sim_step - 1  # nothing published yet
                lag = self._sim_step - self._recorded_step
                self._recorded_event.clear()
            if lag <= limit:
                return
            self.counters["recorder_waits"] += 1
            if not warned and time.monotonic() - waited > 5.0:
                warned = True
                self.get_logger().warning(
                    f"waiting for the recorder: {lag} frames behind (recorder_lag_max {limit}); "
                    "lockstep holds the next frame until it catches up"
                )
            self._recorded_event.wait(0.5)

    def _on_reset(self, request: ResetEpisode.Request, response: ResetEpisode.Response):
        try:
            initial = None
            n = len(self.task.joint_names)
            if len(request.initial_state) not in (0, 2 * n):
                raise ValueError(
                    f"initial_state must be empty or [{self._state_names()}] ({2 * n} values), "
                    f"got {len(request.initial_state)} values"
                )
            if request.initial_state:
                values = np.asarray(request.initial_state, dtype=np.float64)
                if not np.all(np.isfinite(values)):
                    raise ValueError("initial_state must be finite")
                speed = self.task.max_speed
                if speed is not None and np.any(np.abs(values[n:]) > speed):
                    raise ValueError(f"velocities must be within +-{speed}")
                initial = (values[:n], values[n:])
            if request.variant:
                self.task.variant(request.variant)
        except ValueError as exc:
            self.counters["resets_rejected"] += 1
            response.success = False
            response.message = str(exc)
            return response
        with self._lock:
            self._pending_reset = {
                "initial": initial,
                "seed": int(request.seed) if request.use_seed else None,
                "variant": request.variant or None,
            }
            next_episode = self._episode + 1
        self._command_event.set()  # wake a lockstep wait so the reset takes effect promptly
        response.success = True
        response.episode = next_episode
        response.message = f"episode {next_episode} starts at the next frame"
        return response

    def _state_names(self) -> str:
        joints = self.task.joint_names
        return ", ".join([f"{j} position" for j in joints] + [f"{j} velocity" for j in joints])

    # -- simulation loop --------------------------------------------------------------------
    def _wait_for_subscribers(self) -> None:
        wanted = self.config.wait_for_subscribers
        deadline = time.monotonic() + self.config.start_timeout
        while wanted and not self._stop.is_set():
            commands_ready = (
                self.config.mode != "lockstep" or self.command_sub.get_publisher_count() >= 1
            )
            if self.image_pub.get_subscription_count() >= wanted and commands_ready:
                time.sleep(0.3)  # let the matched readers finish their handshake
                return
            if time.monotonic() > deadline:
                self.get_logger().warning(
                    f"only {self.image_pub.get_subscription_count()} of {wanted} image "
                    f"subscribers after {self.config.start_timeout} s; starting anyway"
                )
                return
            time.sleep(0.05)

    def _recorder_unmatched(self) -> list[str]:
        """The topics the recorder does not yet read, or that have a reader not yet matched."""
        progress = self.resolve_topic_name("recorder/progress")
        recorders = {
            (info.node_namespace, info.node_name)
            for info in self.get_publishers_info_by_topic(progress)
        }
        if not recorders:
            return [f"no recorder ({progress} has no publisher)"]
        unmatched = []
        for pub in self._data_pubs:
            readers = self.get_subscriptions_info_by_topic(pub.topic_name)
            recorded = any((r.node_namespace, r.node_name) in recorders for r in readers)
            if not recorded or pub.get_subscription_count() < len(readers):
                unmatched.append(pub.topic_name)
        return unmatched

    def _wait_for_recorder(self) -> None:
        if not self.config.wait_for_recorder:
            return
        deadline = time.monotonic() + self.config.start_timeout
        while not self._stop.is_set():
            unmatched = self._recorder_unmatched()
            if not unmatched:
                return
            if time.monotonic() > deadline:
                self.counters["recorder_unmatched_starts"] += 1
                self.get_logger().warning(
                    f"recorder not matched on {', '.join(unmatched)} after "
                    f"{self.config.start_timeout} s; starting anyway (the bag may miss the "
                    "first frames of these topics)"
                )
                return
            time.sleep(0.05)

    def _start_episode(self) -> None:
        with self._lock:
            request, self._pending_reset = self._pending_reset, None
        initial = self.config.initial_state
        if request is not None:
            if request["variant"] and request["variant"] != self.env.variant.name:
                self.env.set_variant(request["variant"])  # rebuilds the model and renderer
            if request["seed"] is not None:
                self.env.seed(request["seed"])
            if request["initial"] is not None:
                initial = request["initial"]
        self.env.reset(initial)
        if self._episode >= 0:
            self._sim_step += 1  # a reset takes one dt: every frame keeps a unique stamp
        self._episode += 1
        self._step_index = 0
        self.counters["episodes"] += 1

    def _run(self) -> None:
        try:
            self._wait_for_subscribers()
            if self.config.autostart:
                self._start_episode()
            elif not self._idle_until_reset():
                return
            self._wait_for_recorder()  # the first frame is published after this
            if self.config.mode == "lockstep":
                self._run_lockstep()
            else:
                self._run_realtime()
        except Exception as exc:  # keep the node alive for diagnostics, but say what happened
            if self._stop.is_set() or not self.context.ok():
                return  # shutting down: a publish raced the context teardown
            self.get_logger().error(f"simulation loop stopped: {exc!r}")
            self.counters["loop_errors"] += 1
        finally:
            self.env.close()  # the EGL context belongs to this thread

    def _episode_over(self) -> bool:
        return self._step_index >= self.config.episode_frames - 1

    def _finish_or_next(self, truncated: bool) -> bool:
        """Publish the episode end; return False when no further episode should run."""
        self._publish_step(None, 0.0, episode_end=True, truncated=truncated)
        if self.config.max_episodes and self._episode + 1 >= self.config.max_episodes:
            with self._lock:
                pending = self._pending_reset is not None
            if not pending:
                self.get_logger().info(f"finished {self._episode + 1} episode(s); idle")
                return self._idle_until_reset()
        self._start_episode()
        return True

    def _idle_until_reset(self) -> bool:
        while not self._stop.is_set():
            with self._lock:
                if self._pending_reset is not None:
                    break
            time.sleep(0.02)
        if self._stop.is_set():
            return False
        self._start_episode()
        return True

    def _take_command(self) -> np.ndarray | None:
        with self._lock:
            command, self._latest_command = self._latest_command, None
        self._command_event.clear()
        return command

    def _await_command(self) -> tuple[np.ndarray | None, bool]:
        """Lockstep: wait for the answer to the frame just published, or a reset request."""
        deadline = time.monotonic() + self.config.command_timeout
        while not self._stop.is_set():
            remaining = deadline - time.monotonic()
            woke = remaining > 0 and self._command_event.wait(remaining)
            command = self._take_command()
            with self._lock:
                reset_pending = self._pending_reset is not None
            if command is not None or reset_pending or not woke:
                return command, reset_pending
        return None, False

    def _run_lockstep(self) -> None:
        while not self._stop.is_set():
            self._await_recorder()
            self._take_command()  # a stale command never answers a new frame
            self._publish_frame()
            command, reset_pending = self._await_command()
            while command is None and not reset_pending and not self._episode_over():
                if self._stop.is_set():
                    return
                # Lockstep has no deadline: never step on an effort nobody sent. The frame may
                # have been lost (a subscriber still matching at start-up) or the controller
                # is restarting: publish the same frame again (same state, same stamp).
                self.counters["command_timeouts"] += 1
                if self.counters["command_timeouts"] == 1:
                    self.get_logger().warning(
                        f"no command {self.config.command_timeout} s after frame "
                        f"{self._step_index} of episode {self._episode}; publishing it again "
                        "(lockstep waits; further ones are only counted in /diagnostics)"
                    )
                self._publish_frame()
                command, reset_pending = self._await_command()
            if self._stop.is_set():
                return
            if self._episode_over():
                # The answer to an episode's last frame is consumed but never applied, so each
                # command stays paired with the frame it answers.
                if not self._finish_or_next(truncated=False):
                    return
                continue
            if reset_pending:
                if not self._finish_or_next(truncated=True):
                    return
                continue
            self._apply(command)

    def _run_realtime(self) -> None:
        period = self.task.dt / self.config.realtime_factor
        next_tick = time.monotonic()
        while not self._stop.is_set():
            self._take_command()
            self._publish_frame()
            if self._step_index == 0:
                # the first frame of an episode may be slow (a new variant's renderer); the
                # planner's deadline counts from its publication
                next_tick = time.monotonic()
            next_tick += period
            delay = next_tick - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            else:
                self.counters["sim_overruns"] += 1
                next_tick = time.monotonic()
            with self._lock:
                reset_pending = self._pending_reset is not None
            if self._episode_over() or reset_pending:
                if not self._finish_or_next(truncated=reset_pending and not self._episode_over()):
                    return
                next_tick = time.monotonic()
                continue
            command = self._take_command()
            if command is None:
                self.counters["deadline_misses"] += 1
                command = self._held_command
            self._held_command = command
            self._apply(command)

    def _apply(self, effort: np.ndarray) -> None:
        result = self.env.step(effort)
        # StepInfo carries the effort before the variant's sign flip or motor swap: what the
        # controller sent (sanitised).
        self._publish_step(effort.tolist(), result.reward, episode_end=False, truncated=False)
        self._step_index += 1
        self._sim_step += 1

    # -- outputs ----------------------------------------------------------------------------
    def _now(self) -> float:
        return self._sim_step * self.task.dt

    def _publish_frame(self) -> None:
        t = stamp(self._now())
        self.clock_pub.publish(Clock(clock=t))
        qpos, qvel = self.env.state()
        joints = JointState(
            name=list(self.task.joint_names), position=qpos.tolist(), velocity=qvel.tolist()
        )
        joints.header.stamp = t
        self.joint_pub.publish(joints)
        pixels = self.env.render()
        image = Image(
            height=pixels.shape[0],
            width=pixels.shape[1],
            encoding="rgb8",
            is_bigendian=0,
            step=pixels.shape[1] * 3,
            data=pixels.tobytes(),
        )
        image.header.stamp = t
        image.header.frame_id = FRAME_ID
        self.image_pub.publish(image)
        self._camera_info.header.stamp = t
        self.info_pub.publish(self._camera_info)
        self.counters["frames"] += 1

    def _publish_step(self, effort, reward: float, episode_end: bool, truncated: bool) -> None:
        msg = StepInfo(
            episode=self._episode,
            step=self._step_index,
            effort=effort or [],
            reward=float(reward) if self.config.publish_reward else math.nan,
            episode_end=episode_end,
            truncated=truncated,
            task=self.task.name,
            variant=self.env.variant.name,
            command_timeouts=self.counters["command_timeouts"],
        )
        msg.header.stamp = stamp(self._now())
        msg.header.frame_id = FRAME_ID
        self.step_pub.publish(msg)

    def _make_camera_info(self) -> CameraInfo:
        size = self.config.image_size
        fovy = float(self.env.model.cam_fovy[0])
        focal = (size / 2.0) / math.tan(math.radians(fovy) / 2.0)
        c = size / 2.0
        info = CameraInfo(height=size, width=size, distortion_model="plumb_bob")
        info.d = [0.0] * 5
        info.k = [focal, 0.0, c, 0.0, focal, c, 0.0, 0.0, 1.0]
        info.r = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
        info.p = [focal, 0.0, c, 0.0, 0.0, focal, c, 0.0, 0.0, 0.0, 1.0, 0.0]
        info.header.frame_id = FRAME_ID
        return info

    def _publish_diagnostics(self) -> None:
        keys = (
            "frames",
            "episodes",
            "commands_received",
            "commands_length",
            "commands_nonfinite",
            "commands_clipped",
            "command_timeouts",
            "deadline_misses",
            "sim_overruns",
            "resets_rejected",
            "loop_errors",
            "recorder_waits",
            "recorder_unmatched_starts",
        )
        publish_counters(
            self,
            self.diag_pub,
            {k: self.counters[k] for k in keys} | {"starts": self.starts},
            ERROR if self.counters["loop_errors"] else OK,
            f"episode {self._episode} step {self._step_index}",
            f"mujoco_{self.task.name}",
        )

    def destroy_node(self) -> None:
        self._stop.set()
        self._command_event.set()
        self._thread.join(timeout=2.0)
        super().destroy_node()


def main(args=None) -> None:
    spin_node(SimBridge, args)


if __name__ == "__main__":
    main()
