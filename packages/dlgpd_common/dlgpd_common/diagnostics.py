"""The one shape every node's /diagnostics has: a status "<node>: counters" with key/values."""

from __future__ import annotations

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.node import Node

OK, WARN, ERROR = DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR
# the graph's own topics, whose readers say nothing about the node's data
_PLUMBING = ("/rosout", "/parameter_events", "/diagnostics")


def matched_readers(node: Node) -> dict[str, int]:
    """``"readers:<topic>"`` -> how many subscriptions each of the node's data publishers has
    matched: seen from the publisher, the side that decides whether a message reaches a reader
    (a client that only sees a reader on the graph cannot tell whether it is matched yet)."""
    return {
        f"readers:{pub.topic_name}": pub.get_subscription_count()
        for pub in node.publishers
        if pub.topic_name not in _PLUMBING
    }


def microseconds(name: str, seconds, quantiles=(50, 95)) -> dict[str, int]:
    """``"<name>_us_p<q>"`` -> the ``q``-th percentile of the durations ``seconds``, in whole
    microseconds (the timing keys of the nodes' counters)."""
    values = np.asarray(seconds, dtype=np.float64)
    return {f"{name}_us_p{q}": round(float(np.percentile(values, q)) * 1e6) for q in quantiles}


def publish_counters(
    node: Node, publisher, values: dict, level=OK, message: str = "", hardware_id: str = ""
) -> None:
    """Publish ``values`` (in their order, as strings) under ``"<fully qualified name>: counters"``
    (the name `dlgpd control` and the tests look for). A ``TotalNode`` adds its count of
    callbacks that raised (``callback_errors``); every node, its publishers' matched readers
    (``matched_readers``)."""
    if hasattr(node, "callback_error_count"):
        values = dict(values) | {"callback_errors": node.callback_error_count()}
    values = dict(values) | matched_readers(node)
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
