"""spin_node: a stop signal lets the running callback finish, then the node is destroyed."""

import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

NODE = textwrap.dedent(
    """
    import sys, time
    from pathlib import Path
    from rclpy.node import Node
    from dlgpd_common.spin import spin_node

    marks = Path(sys.argv[1])

    def mark(text):
        with marks.open("a") as f:
            f.write(text + "\\n")

    class Busy(Node):
        def __init__(self):
            super().__init__("spin_under_test")
            self.create_timer(0.05, self.work)
            mark("ready")

        def work(self):
            if sys.argv[2] == "idle":
                return
            mark("start")
            end = time.monotonic() + 1.5
            n = 0
            while time.monotonic() < end:  # pure-Python work, like writing an MCAP chunk
                n += sum(range(100))
            mark("end")

        def destroy_node(self):
            mark("destroyed")
            super().destroy_node()

    spin_node(Busy)
    mark("exited")
    """
)


def run_until(marks, wanted, timeout):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if marks.exists() and wanted in marks.read_text().split():
            return
        time.sleep(0.01)
    raise TimeoutError(f"no {wanted!r} mark in {timeout} s: {marks.read_text()!r}")


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
@pytest.mark.parametrize("load", ["busy", "idle"])
def test_stop_signal_finishes_the_callback_then_destroys_the_node(tmp_path, ros_domain, sig, load):
    script, marks = tmp_path / "node.py", tmp_path / "marks"
    script.write_text(NODE)
    proc = subprocess.Popen(
        [sys.executable, str(script), str(marks), load],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    try:
        run_until(marks, "start" if load == "busy" else "ready", 30)
        time.sleep(0.3)  # inside the callback's work (busy) or waiting in the executor (idle)
        sent = time.monotonic()
        os.kill(proc.pid, sig)
        out, _ = proc.communicate(timeout=10)
        stopped = time.monotonic() - sent
    finally:
        proc.kill()
    lines = marks.read_text().split()
    expected = ["ready", "start", "end", "destroyed", "exited"]
    if load == "idle":
        expected = ["ready", "destroyed", "exited"]
    assert lines == expected, out.decode()
    assert proc.returncode == 0, out.decode()
    assert b"Traceback" not in out, out.decode()
    assert stopped < (3.0 if load == "busy" else 1.5)
