"""recorder node: subscribes raw (CDR bytes) to the graph's topics and writes a rosbag2 MCAP bag."""

from __future__ import annotations

import importlib
import os
import time
from collections import Counter
from dataclasses import dataclass

from diagnostic_msgs.msg import DiagnosticArray
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Header

from dlgpd_common.diagnostics import ERROR, OK, WARN, publish_counters
from dlgpd_common.ros_params import declare_config
from dlgpd_common.spin import spin_node
from dlgpd_common.total import TotalNode
from recording.bag import BagWriter, TopicSpec
from recording.bag_format import header_stamp

DEFAULT_TOPICS = (
    "camera/image_raw:sensor_msgs/msg/Image",
    "camera/camera_info:sensor_msgs/msg/CameraInfo",
    "joint_states:sensor_msgs/msg/JointState",
    "sim/step:dlgpd_interfaces/msg/StepInfo",
    "effort_controller/commands:std_msgs/msg/Float64MultiArray",
    "planner/info:dlgpd_interfaces/msg/PlanInfo",
    "latent:dlgpd_interfaces/msg/Latent",
    "labeler/sparse_reward:dlgpd_interfaces/msg/SparseLabel",
    "gp_dynamics/evidence:dlgpd_interfaces/msg/EvidenceInfo:transient_local",
    "gp_dynamics/snapshot:dlgpd_interfaces/msg/DynamicsSnapshot:transient_local",
    "/clock:rosgraph_msgs/msg/Clock",
)


@dataclass(frozen=True)
class RecorderConfig:
    bag: str = ""
    topics: tuple[str, ...] = DEFAULT_TOPICS
    chunk_size: int = 256 * 1024
    max_file_mb: float = 64.0
    max_file_seconds: float = 0.0
    depth: int = 1000
    progress_of: str = "camera/image_raw"

    def __post_init__(self) -> None:
        if not self.bag:
            raise ValueError("parameter 'bag' (output bag directory) is required")
        for entry in self.topics:
            parts = entry.split(":")
            if len(parts) not in (2, 3) or "/msg/" not in parts[1]:
                raise ValueError(
                    f"topic entry {entry!r} must be 'topic:pkg/msg/Type[:transient_local]'"
                )
            if len(parts) == 3 and parts[2] not in ("transient_local", "volatile"):
                raise ValueError(f"unknown durability {parts[2]!r} in {entry!r}")
        if self.chunk_size < 1024:
            raise ValueError(f"chunk_size must be >= 1024 bytes, got {self.chunk_size}")
        if not self.max_file_mb > 0:
            raise ValueError(f"max_file_mb must be > 0, got {self.max_file_mb}")
        if self.depth < 1:
            raise ValueError(f"depth must be >= 1, got {self.depth}")


DESCRIPTIONS = {
    "bag": "output bag directory (must not exist or be empty); '{time}' becomes the graph's "
    "start time, e.g. bags/control-{time}. A respawned recorder continues this bag in a new "
    "split file",
    "topics": "entries 'topic:pkg/msg/Type[:transient_local]'; relative names use the namespace",
    "chunk_size": "uncompressed bytes per MCAP chunk: the most a killed recorder can lose",
    "max_file_mb": "split to a new .mcap file beyond this size",
    "max_file_seconds": "split to a new .mcap file after this many seconds (0 = never)",
    "depth": "subscription queue depth (reliable, keep-last)",
    "progress_of": "after each message of this topic is written, its header stamp is published "
    "on ~/progress (std_msgs/Header; a lockstep sim_bridge waits on it) ('' = no progress)",
}


def message_class(msgtype: str):
    package, kind, name = msgtype.split("/")
    return getattr(importlib.import_module(f"{package}.{kind}"), name)


def qos_to_dict(qos) -> dict:
    def duration(d) -> dict:
        ns = d.nanoseconds
        return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}

    return {
        "history": qos.history.name.lower(),
        "depth": int(qos.depth),
        "reliability": qos.reliability.name.lower(),
        "durability": qos.durability.name.lower(),
        "deadline": duration(qos.deadline),
        "lifespan": duration(qos.lifespan),
        "liveliness": qos.liveliness.name.lower(),
        "liveliness_lease_duration": duration(qos.liveliness_lease_duration),
        "avoid_ros_namespace_conventions": bool(qos.avoid_ros_namespace_conventions),
    }


class Recorder(TotalNode):
    def __init__(self) -> None:
        super().__init__("recorder")
        self.config: RecorderConfig = declare_config(self, RecorderConfig, DESCRIPTIONS)
        self.counts: Counter[str] = Counter()
        self.errors: Counter[str] = Counter()
        specs, self._subs, self._qos_known = [], [], set()
        for entry in self.config.topics:
            parts = entry.split(":")
            topic = self.resolve_topic_name(parts[0])
            durability = (
                DurabilityPolicy.TRANSIENT_LOCAL
                if len(parts) == 3 and parts[2] == "transient_local"
                else DurabilityPolicy.VOLATILE
            )
            qos = QoSProfile(
                depth=self.config.depth,
                reliability=ReliabilityPolicy.RELIABLE,
                durability=durability,
            )
            specs.append(TopicSpec(topic, parts[1], ()))
            self._subs.append(
                self.create_subscription(
                    message_class(parts[1]), topic, self._callback(topic), qos, raw=True
                )
            )
        started = os.environ.get("DLGPD_GRAPH_START") or time.strftime("%Y%m%d-%H%M%S")
        self.bag = self.config.bag.replace("{time}", started)
        # a respawned recorder (the launcher counts starts) continues the bag in a new file
        self.restarts = max(0, int(os.environ.get("DLGPD_START_COUNT", "1") or 1) - 1)
        self.writer = BagWriter(
            self.bag,
            specs,
            chunk_size=self.config.chunk_size,
            max_file_bytes=int(self.config.max_file_mb * 1024 * 1024),
            max_file_seconds=self.config.max_file_seconds,
            append=self.restarts > 0,
        )
        if self.restarts:
            self.get_logger().warning(
                f"respawned (start {self.restarts + 1}): continuing {self.bag} in "
                f"{self.writer.files[-1].path} after {len(self.writer.files) - 1} earlier "
                f"file(s), {sum(self.writer.counts.values())} messages kept, repaired "
                f"{self.writer.repaired or 'nothing'}"
            )
        self.diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.progress_topic = (
            self.resolve_topic_name(self.config.progress_of) if self.config.progress_of else ""
        )
        self.progress_pub = self.create_publisher(
            Header, "~/progress", QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE)
        )
        self.create_timer(0.5, self._publish_diagnostics)
        self.get_logger().info(f"recording {len(specs)} topics to {self.bag}")

    def _callback(self, topic: str):
        def on_message(data: bytes, info) -> None:
            try:
                if topic not in self._qos_known:
                    self._qos_known.add(topic)
                    infos = self.get_publishers_info_by_topic(topic)
                    self.writer.set_offered_qos(topic, [qos_to_dict(i.qos_profile) for i in infos])
                # log time: now (as rosbag2 records); publish time: when the publisher sent it
                sent = info.get("source_timestamp") or None
                self.writer.write(topic, data, time.time_ns(), sent)
                self.counts[topic] += 1
                if topic == self.progress_topic:
                    self._publish_progress(topic, data)
            except Exception as exc:  # noqa: BLE001 (log, count, keep recording)
                self.errors[topic] += 1
                if self.errors[topic] == 1:
                    self.get_logger().error(f"cannot record a message on {topic}: {exc!r}")

        return on_message

    def _publish_progress(self, topic: str, data: bytes) -> None:
        """Announce the header stamp of the message just written (read from its raw CDR)."""
        sec, nanosec = header_stamp(data)
        msg = Header(frame_id=topic)
        msg.stamp.sec, msg.stamp.nanosec = sec, nanosec
        self.progress_pub.publish(msg)

    def _publish_diagnostics(self) -> None:
        values = {f"count:{t}": n for t, n in self.counts.items()}
        values |= {f"errors:{t}": n for t, n in self.errors.items()}
        values["restarts"] = self.restarts
        level = ERROR if self.errors else WARN if self.restarts else OK
        message = self.bag + (
            f" (continued after {self.restarts} crash(es))" if self.restarts else ""
        )
        publish_counters(self, self.diag_pub, values, level, message)

    def destroy_node(self) -> None:
        self.writer.close()
        self.get_logger().info(
            f"closed {self.bag}: {sum(self.counts.values())} messages, "
            f"{sum(self.errors.values())} errors"
        )
        super().destroy_node()


def main(args=None) -> None:
    spin_node(Recorder, args)


if __name__ == "__main__":
    main()
