"""labeler node: sparse success labels on labeler/sparse_reward from a keyboard or a script.

Follows ``sim/step`` (episode, step, frame stamp); a label carries the stamp of the camera frame
it labels (``sim/step`` stamps its step with that frame's stamp). ``source: keyboard`` reads
the controlling terminal (s or space = solved, f = failed, u = undo, q = quit) and draws a
status line; ``source: scripted`` judges from ``joint_states`` (labeler.scripted).
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass

from diagnostic_msgs.msg import DiagnosticArray
from dlgpd_interfaces.msg import SparseLabel, StepInfo
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState

from dlgpd_common.diagnostics import OK, WARN, publish_counters
from dlgpd_common.ros_params import declare_config
from dlgpd_common.spin import spin_node
from dlgpd_common.stamps import stamp_ns
from dlgpd_common.total import TotalNode
from labeler.core import KEYS, LabelConfig, Labeler
from labeler.scripted import ScriptedConfig, ScriptedJudge
from labeler.terminal import NoTerminal, Terminal

SOURCES = ("keyboard", "scripted")


@dataclass(frozen=True)
class LabelerParams:
    source: str = "keyboard"
    mode: str = "episode"
    last_n: int = 5
    window: float = 0.5
    angle: float = 0.3
    velocity: float = 1.5
    delay: float = 0.2
    flip_rate: float = 0.0
    seed: int = 0
    fall: float = 1.0

    def __post_init__(self) -> None:
        if self.source not in SOURCES:
            raise ValueError(f"source must be one of {SOURCES}, got {self.source!r}")
        self.label_config()
        self.scripted_config()

    def label_config(self) -> LabelConfig:
        return LabelConfig(self.mode, self.last_n, self.window)

    def scripted_config(self) -> ScriptedConfig:
        return ScriptedConfig(
            self.angle, self.velocity, self.delay, self.flip_rate, self.seed, self.fall
        )


DESCRIPTIONS = {
    "source": "keyboard: a person presses keys in this node's terminal; scripted: judged from "
    "joint_states (stands in for a person in experiments and CI)",
    "mode": "episode: at an episode's end its last last_n frames get 1 if solved was pressed "
    "during it, else 0 (SOLAR); frame: frames within window s after a press get its label",
    "last_n": "episode mode: frames labelled at each episode's end",
    "window": "frame mode: seconds after a press whose frames it labels",
    "angle": "scripted: solved when |angle from upright| <= this (rad) ...",
    "velocity": "scripted: ... and |angular velocity| <= this (rad/s)",
    "delay": "scripted: reaction time in seconds",
    "flip_rate": "scripted: probability that a label is sent flipped (seeded)",
    "seed": "scripted: seed of the label flips",
    "fall": "scripted, episode mode: after a solved press it presses failed when the pendulum "
    "is more than this (rad) from upright again (a person withdrawing the press)",
}


class LabelerNode(TotalNode):
    def __init__(self) -> None:
        super().__init__("labeler")
        self.params: LabelerParams = declare_config(self, LabelerParams, DESCRIPTIONS)
        # the terminal first: without one the keyboard labeller refuses to start
        self.terminal = Terminal() if self.params.source == "keyboard" else None
        self.labeler = Labeler(self.params.label_config())
        self.judge = (
            ScriptedJudge(self.params.scripted_config(), self.params.mode)
            if self.params.source == "scripted"
            else None
        )
        qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        self.label_pub = self.create_publisher(SparseLabel, "labeler/sparse_reward", qos)
        self.diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.create_subscription(StepInfo, "sim/step", self._on_step, qos)
        if self.judge is not None:
            self.create_subscription(JointState, "joint_states", self._on_joints, qos)
        self.create_timer(0.02, self._tick)
        self.create_timer(1.0, self._publish_diagnostics)
        self.get_logger().info(
            f"labeler: {self.params.source}, {self.params.mode} mode"
            + (" - keys: s/space solved, f failed, u undo, q quit" if self.terminal else "")
        )

    def _label_time(self, stamp: int) -> float:
        """The labeller's clock: the sim's (frame stamps) for the scripted judge, the wall
        clock for a person."""
        return stamp / 1e9 if self.judge is not None else time.monotonic()

    def _on_step(self, msg: StepInfo) -> None:
        stamp = stamp_ns(msg.header.stamp)
        now = self._label_time(stamp)
        if self.judge is not None:
            for kind, at in self.judge.due(now, self.labeler.episode):
                self._press(kind, at)  # timed when the judged frame was shown
        try:
            self.labeler.on_step(
                int(msg.episode), int(msg.step), stamp, bool(msg.episode_end), now
            )
        except ValueError as exc:
            self.labeler.counters["steps_rejected"] += 1
            if self.labeler.counters["steps_rejected"] == 1:
                self.get_logger().warning(
                    f"sim/step rejected ({exc}); further ones are only counted in /diagnostics"
                )
        self._send()

    def _on_joints(self, msg: JointState) -> None:
        if len(msg.position) < 1 or len(msg.velocity) < 1:
            self.labeler.counters["joint_states_rejected"] += 1
            return
        self.judge.on_state(
            self.labeler.episode,
            float(msg.position[0]),
            float(msg.velocity[0]),
            self._label_time(stamp_ns(msg.header.stamp)),
        )

    def _tick(self) -> None:
        if self.terminal is None:
            return  # the scripted judge runs on the sim's clock, in _on_step
        now = time.monotonic()
        for key in self.terminal.read_keys():
            if key in ("q", "Q"):
                self.get_logger().info("q pressed: stopping")
                self.terminal.restore()
                self.context.try_shutdown()  # spin ends after this callback
                return
            kind = KEYS.get(key.lower())
            if kind is None:
                self.labeler.counters["unknown_keys"] += 1
                continue
            self._press(kind, now)
        self.labeler.flush(now)
        self._send()
        self.terminal.status(self.labeler.status())

    def _press(self, kind: str, now: float) -> None:
        before = self.labeler.counters["presses_without_episode"]
        event = self.labeler.press(kind, now)
        if self.labeler.counters["presses_without_episode"] > before and self.terminal is None:
            self.get_logger().warning(f"label refused: {event}")

    def _send(self) -> None:
        labels = self.labeler.take()
        if self.judge is not None:
            labels = self.judge.flip(labels)
        for label in labels:
            msg = SparseLabel(label=label.label, source=self.params.source, episode=label.episode)
            msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(label.stamp_ns, 1_000_000_000)
            msg.header.frame_id = "camera"
            self.label_pub.publish(msg)

    def _publish_diagnostics(self) -> None:
        values = {"labels_sent": self.labeler.sent} | dict(self.labeler.counters)
        if self.judge is not None:
            values["labels_flipped"] = self.judge.flipped
            values["presses_late"] = self.judge.late
        problems = sum(
            self.labeler.counters[k]
            for k in ("steps_rejected", "presses_without_episode", "joint_states_rejected")
        )
        publish_counters(
            self, self.diag_pub, values, WARN if problems else OK, self.labeler.status()
        )

    def destroy_node(self) -> None:
        if self.terminal is not None:
            self.terminal.restore()
        super().destroy_node()


def main(args=None) -> None:
    try:
        spin_node(LabelerNode, args)
    except NoTerminal as exc:
        print(f"labeler: error: {exc}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
