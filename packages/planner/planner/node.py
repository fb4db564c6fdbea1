"""planner node: answers every camera frame with one effort command."""

from __future__ import annotations

import time

from dlgpd_interfaces.msg import PlanInfo
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Image
from std_msgs.msg import Float64MultiArray

from dlgpd_common.ros_params import declare_config
from dlgpd_common.spin import spin_node
from planner.policies import DESCRIPTIONS, PlannerConfig, make_policy


class Planner(Node):
    def __init__(self) -> None:
        super().__init__("planner")
        self.config: PlannerConfig = declare_config(self, PlannerConfig, DESCRIPTIONS)
        self.policy = make_policy(self.config)
        qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        self.command_pub = self.create_publisher(
            Float64MultiArray, "effort_controller/commands", qos
        )
        self.info_pub = self.create_publisher(PlanInfo, "planner/info", qos)
        self.create_subscription(Image, "camera/image_raw", self._on_image, qos)
        self.get_logger().info(f"planner: policy {self.policy.name}, seed {self.config.seed}")

    def _on_image(self, msg: Image) -> None:
        start = time.perf_counter()
        action = self.policy.act()
        self.command_pub.publish(Float64MultiArray(data=[float(a) for a in action]))
        info = PlanInfo(
            method=self.policy.name,
            predicted_return=float("nan"),
            compute_time=time.perf_counter() - start,
            evidence_id="",
            planned_actions=[float(a) for a in action],
            action_dim=self.config.action_dim,
        )
        info.header = msg.header
        self.info_pub.publish(info)


def main(args=None) -> None:
    spin_node(Planner, args)


if __name__ == "__main__":
    main()
