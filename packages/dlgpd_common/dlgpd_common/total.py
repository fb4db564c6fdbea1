"""TotalNode: a Node whose callbacks never raise out into the executor.

An exception that escapes a subscription, service or timer callback ends ``rclpy.spin`` and
with it the process: one hostile message or service request would take a node down. Every node
of the project derives from ``TotalNode``, which wraps each callback it registers:

* the exception is logged (the first time per callback and exception type, with the reason;
  later ones are only counted, so a flood cannot fill the log),
* counted in ``callback_errors`` (published in ``/diagnostics`` by ``publish_counters``),
* a service still answers: ``success = False`` and ``message`` carry the reason when the
  response type has those fields.

Callbacks should still validate their input and answer cleanly; this is the final guard.
A coroutine callback (``async def``, which rclpy's executor awaits, e.g. a service that waits
for work on another thread) gets a coroutine guard, so it is still awaited.
"""

from __future__ import annotations

import functools
import inspect
from collections import Counter

from rclpy.node import Node

MESSAGE_LIMIT = 300


def _reason(exc: BaseException) -> str:
    text = f"{type(exc).__name__}: {exc}"
    return text if len(text) <= MESSAGE_LIMIT else text[:MESSAGE_LIMIT] + "..."


class TotalNode(Node):
    """``rclpy.node.Node`` with total subscription, service and timer callbacks."""

    def __init__(self, node_name: str, **kwargs) -> None:
        # set before Node.__init__: it already creates the parameter services through us
        self.callback_errors: Counter[str] = Counter()
        super().__init__(node_name, **kwargs)

    def _guard(self, where: str, exc: BaseException) -> str:
        reason = _reason(exc)
        key = f"{where}: {type(exc).__name__}"
        self.callback_errors[where] += 1
        if self.callback_errors[key + " (logged)"] == 0:
            self.callback_errors[key + " (logged)"] = 1
            self.get_logger().error(
                f"{where} raised {reason}; input dropped, node keeps running (further "
                "errors of this kind are only counted in /diagnostics)"
            )
        return reason

    def callback_error_count(self) -> int:
        return sum(n for k, n in self.callback_errors.items() if not k.endswith("(logged)"))

    def create_subscription(self, msg_type, topic, callback, qos_profile, **kwargs):
        where = f"subscription {topic}"

        # functools.wraps keeps the callback's signature, by which rclpy decides whether to
        # pass the MessageInfo too: pass on whatever it passes
        @functools.wraps(callback)
        def total(*args) -> None:
            try:
                callback(*args)
            except Exception as exc:  # noqa: BLE001 (the final guard: log, count, drop)
                self._guard(where, exc)

        @functools.wraps(callback)
        async def total_async(*args) -> None:
            try:
                await callback(*args)
            except Exception as exc:  # noqa: BLE001 (the final guard: log, count, drop)
                self._guard(where, exc)

        guarded = total_async if inspect.iscoroutinefunction(callback) else total
        return super().create_subscription(msg_type, topic, guarded, qos_profile, **kwargs)

    def create_service(self, srv_type, srv_name, callback, **kwargs):
        where = f"service {srv_name}"

        def refused(exc: Exception):
            reason = self._guard(where, exc)
            fresh = srv_type.Response()
            if hasattr(fresh, "success"):
                fresh.success = False
            if hasattr(fresh, "message"):
                fresh.message = f"request refused: {reason}"
            return fresh

        @functools.wraps(callback)
        def total(request, response):
            try:
                return callback(request, response)
            except Exception as exc:  # noqa: BLE001 (the final guard: answer with the reason)
                return refused(exc)

        @functools.wraps(callback)
        async def total_async(request, response):
            try:
                return await callback(request, response)
            except Exception as exc:  # noqa: BLE001 (the final guard: answer with the reason)
                return refused(exc)

        guarded = total_async if inspect.iscoroutinefunction(callback) else total
        return super().create_service(srv_type, srv_name, guarded, **kwargs)

    def create_timer(self, timer_period_sec, callback, *args, **kwargs):
        where = f"timer {getattr(callback, '__name__', 'callback')}"

        @functools.wraps(callback)
        def total() -> None:
            try:
                callback()
            except Exception as exc:  # noqa: BLE001 (the final guard: log, count, go on)
                self._guard(where, exc)

        @functools.wraps(callback)
        async def total_async() -> None:
            try:
                await callback()
            except Exception as exc:  # noqa: BLE001 (the final guard: log, count, go on)
                self._guard(where, exc)

        guarded = total_async if inspect.iscoroutinefunction(callback) else total
        return super().create_timer(timer_period_sec, guarded, *args, **kwargs)
