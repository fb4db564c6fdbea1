"""The one shape every node's /diagnostics has: a status "<node>: counters" with key/values."""

from __future__ import annotations

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.node import Node

OK, WARN, ERROR = DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR


def publish_counters(
    node: Node, publisher, values: dict, level=OK, message: str = "", hardware_id: str = ""
) -> None:
    """Publish ``values`` (in their order, as strings) under ``"<fully qualified name>: counters"``
    (the name `dlgpd control` and the tests look for). A ``TotalNode`` adds its count of
    callbacks that raised (``callback_errors``)."""
    if hasattr(node, "callback_error_count"):
        values = dict(values) | {"callback_errors": node.callback_error_count()}
    status = DiagnosticStatus(
        level=level,
        name=f"{node.get_fully_qualified_name()}: counters",
        message=message,
        hardware_id=hardware_id,
        values=[KeyValue(key=str(k), value=str(v)) for k, v in values.items()],
    )
    msg = DiagnosticArray(status=[status])
    msg.header.stamp = node.get_clock().now().to_msg()
    publisher.publish(msg)
