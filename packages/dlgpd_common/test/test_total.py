"""TotalNode: a raising callback is logged, counted and answered; spinning goes on."""

import ast
import time
from pathlib import Path

import rclpy
from rclpy.executors import SingleThreadedExecutor
from std_msgs.msg import String
from std_srvs.srv import Trigger

from dlgpd_common.total import TotalNode

REPO = Path(__file__).resolve().parents[3]


def test_raising_callbacks_are_counted_and_services_still_answer(ros_domain):
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=ros_domain)
    try:
        node = TotalNode("total_under_test", context=context)
        got = []

        def on_message(msg):
            got.append(msg.data)
            raise ValueError("hostile " + msg.data)

        def on_trigger(request, response):
            raise OSError(36, "File name too long")

        node.create_subscription(String, "fuzz", on_message, 10)
        node.create_service(Trigger, "trigger", on_trigger)
        ticks = []
        node.create_timer(0.01, lambda: ticks.append(1) or 1 / 0)
        pub = node.create_publisher(String, "fuzz", 10)
        client = node.create_client(Trigger, "trigger")
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        for k in range(5):
            pub.publish(String(data=str(k)))
        future = client.call_async(Trigger.Request())
        deadline = time.monotonic() + 10
        while (
            len(got) < 5 or not future.done() or len(ticks) < 3
        ) and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)  # would raise out of here without the guard
        assert got == ["0", "1", "2", "3", "4"]
        response = future.result()
        assert not response.success and "File name too long" in response.message
        assert node.callback_errors["subscription fuzz"] == 5
        assert node.callback_errors["service trigger"] == 1
        assert node.callback_error_count() >= 5 + 1 + 3
        node.destroy_node()
    finally:
        context.try_shutdown()


def test_coroutine_callbacks_are_awaited_and_guarded_while_the_executor_goes_on(ros_domain):
    """An async service (in a callback group of its own) that waits for work on another thread
    answers when it is done, and the executor runs a timer meanwhile; a raising async service or
    timer is counted and answered like a plain one (a guard that did not await would answer at
    once with no result)."""
    import threading

    from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
    from rclpy.task import Future

    context = rclpy.Context()
    rclpy.init(context=context, domain_id=ros_domain)
    try:
        node = TotalNode("total_async_under_test", context=context)
        ticks, ticks_while_waiting = [], []

        async def slow(request, response):
            done = Future()
            threading.Timer(1.0, lambda: done.set_result("built")).start()
            started = len(ticks)
            response.message = await done
            ticks_while_waiting.append(len(ticks) - started)
            response.success = True
            return response

        async def hostile(request, response):
            raise RuntimeError("hostile request")

        async def failing_tick():
            ticks.append(1)
            if len(ticks) == 1:
                raise ValueError("first tick")

        node.create_service(Trigger, "slow", slow, callback_group=MutuallyExclusiveCallbackGroup())
        node.create_service(Trigger, "hostile", hostile)
        node.create_timer(0.05, failing_tick)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        futures = [
            node.create_client(Trigger, name).call_async(Trigger.Request())
            for name in ("slow", "hostile")
        ]
        deadline = time.monotonic() + 15
        while not all(f.done() for f in futures) and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        slow_answer, hostile_answer = (f.result() for f in futures)
        assert slow_answer.success and slow_answer.message == "built"
        assert ticks_while_waiting[0] >= 10  # the timer ran on while the service waited
        assert not hostile_answer.success and "hostile request" in hostile_answer.message
        assert node.callback_errors["service hostile"] == 1
        assert node.callback_errors["timer failing_tick"] == 1
        node.destroy_node()
    finally:
        context.try_shutdown()


def test_a_callback_that_takes_the_message_info_gets_it(ros_domain):
    """rclpy passes MessageInfo to callbacks with two parameters; the guard passes it on."""
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=ros_domain)
    try:
        node = TotalNode("total_info_under_test", context=context)
        got = []
        node.create_subscription(String, "timed", lambda msg, info: got.append(info), 10)
        pub = node.create_publisher(String, "timed", 10)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        before = time.time_ns()
        deadline = time.monotonic() + 10
        while not got and time.monotonic() < deadline:
            pub.publish(String(data="x"))
            executor.spin_once(timeout_sec=0.05)
        assert got, "no message"
        assert before <= got[0]["source_timestamp"] <= got[0]["received_timestamp"]
        assert got[0]["received_timestamp"] <= time.time_ns()
        assert node.callback_error_count() == 0
        node.destroy_node()
    finally:
        context.try_shutdown()


def test_every_node_of_the_project_is_a_total_node():
    """No class derives from rclpy's Node directly and nothing calls rclpy.create_node."""
    offenders = []
    for root in ("packages", "ros_ws/src"):
        for path in (REPO / root).rglob("*.py"):
            if "/test/" in str(path) or "build" in path.parts or "install" in path.parts:
                continue
            tree = ast.parse(path.read_text())
            for item in ast.walk(tree):
                if isinstance(item, ast.ClassDef) and item.name != "TotalNode":
                    bases = {getattr(b, "id", getattr(b, "attr", "")) for b in item.bases}
                    if "Node" in bases:
                        offenders.append(f"{path}: class {item.name}(Node)")
                if isinstance(item, ast.Attribute) and item.attr == "create_node":
                    offenders.append(f"{path}:{item.lineno}: create_node")
    assert not offenders, offenders
