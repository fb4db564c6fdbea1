"""The shared `main()` body of every node: init, spin, treat Ctrl-C / shutdown as normal exit."""

from __future__ import annotations

from collections.abc import Callable

import rclpy
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.node import Node


def spin_node(
    make_node: Callable[[], Node], args: list[str] | None = None, threads: int = 1
) -> None:
    """Create the node, spin it until Ctrl-C or SIGTERM, then destroy it and shut down.

    ``threads`` > 1 spins a MultiThreadedExecutor (for nodes whose slow callbacks, in their own
    callback group, must not block the others); one thread is much cheaper per message.
    """
    rclpy.init(args=args)
    node = None
    try:
        node = make_node()
        if threads > 1:
            executor = MultiThreadedExecutor(num_threads=threads)
            executor.add_node(node)
            executor.spin()
        else:
            rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
