"""The shared `main()` body of every node: init, spin, treat Ctrl-C / shutdown as normal exit."""

from __future__ import annotations

import signal
from collections.abc import Callable

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def _stop_without_raising(signum, frame) -> None:
    """Python-level SIGINT/SIGTERM handler: do nothing here.

    rclpy's own (C-level) handler, installed by ``rclpy.init`` over this one, shuts the context
    down and wakes the executor, which then leaves ``spin`` between callbacks. Python's default
    SIGINT handler would also raise KeyboardInterrupt at whatever bytecode the main thread is
    running, e.g. halfway through the recorder's write of an MCAP chunk, which leaves the bag
    without a valid footer (measured: 5 of 60 writes interrupted that way).
    """


def spin_node(make_node: Callable[[], Node], args: list[str] | None = None) -> None:
    """Create the node, spin it until Ctrl-C or SIGTERM, then destroy it and shut down.

    A stop signal never interrupts a callback: the callback running when it arrives finishes,
    then ``destroy_node`` runs (where nodes close files). One executor thread: rclpy's
    MultiThreadedExecutor kept a 20 Hz node at 30-96 % of a core, spinning in its wait-set loop
    (py-spy), with its timers late by up to 2.5 s (gp_dynamics.node), so work that must go on
    beside a slow callback gets a thread of its own in the node.
    """
    for sig in STOP_SIGNALS:
        signal.signal(sig, _stop_without_raising)
    rclpy.init(args=args)
    node = None
    try:
        node = make_node()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:
        if rclpy.ok():
            raise
        # a stop signal shut the context down under a running callback or the node's
        # construction (e.g. a publish on the dead context): that is a normal stop
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
