"""`dlgpd bag play` end to end: a recorded lockstep control run replayed into a fresh encoder."""

import os
import re
import shutil
import subprocess
import sys
import time

import pytest

from conftest import MODEL, REPO, control_command

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def control_bag(evidence_bags, tmp_path_factory):
    """A recorded 60-step lockstep control trial (sim, encoder, gp_dynamics, planner)."""
    root = evidence_bags["root"]
    out = tmp_path_factory.mktemp("played")
    bag = out / "control"
    proc = subprocess.run(
        control_command(root, bag, out / "run.json", 60),
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return bag


def play(bag, domain, *extra, timeout=120):
    proc = subprocess.run(
        [str(REPO / "dlgpd"), "bag", "play", str(bag), "--domain-id", str(domain), *extra],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return proc


def test_replayed_frames_give_the_recorded_latents(
    control_bag, run_graph, ros_probe, ros_domain, tmp_path
):
    from dlgpd_interfaces.msg import Latent

    from recording.diff import diff_topic

    replay = tmp_path / "replay"
    launcher = run_graph(
        [
            {
                "name": "latent_encoder",
                "package": "latent_encoder",
                "executable": "latent_encoder",
                "parameters": {"model": MODEL},
            },
            {
                "name": "recorder",
                "package": "recording",
                "executable": "recorder",
                "parameters": {
                    "bag": str(replay),
                    "topics": ["latent:dlgpd_interfaces/msg/Latent"],
                },
            },
        ]
    )
    latents = []
    node = ros_probe.node
    node.create_subscription(Latent, "/latent", latents.append, 100)
    ros_probe.wait_for(
        lambda: (
            node.count_subscribers("/camera/image_raw") >= 1
            and node.count_subscribers("/latent") >= 2
            and node.count_publishers("/latent") >= 1
        ),
        60,
        "the encoder and the recorder",
    )
    # the sim is absent: its frames and steps come from the bag, nothing else
    play(
        control_bag,
        ros_domain,
        "--topics",
        "camera/image_raw",
        "sim/step",
        "--wait-for-subscribers",
        "1",
    )
    ros_probe.wait_for(lambda: len(latents) >= 61, 30, "61 latents")
    time.sleep(1.0)  # the recorder's copy of the last one
    launcher.stop()
    report = diff_topic(control_bag, replay, "latent")
    assert report.count_a == 61 and report.matched == 61, report
    assert report.only_a == 0 and report.only_b == 0
    assert report.max_abs["mean"] <= 1e-6 and report.max_abs["std"] <= 1e-6, report.max_abs
    assert report.same(1e-6), report
    cli = subprocess.run(
        [
            str(REPO / "dlgpd"),
            "bag",
            "diff",
            str(control_bag),
            str(replay),
            "--topic",
            "latent",
            "--tolerance",
            "1e-6",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert cli.returncode == 0 and "61 matched by stamp" in cli.stdout, cli.stdout + cli.stderr


def wall_seconds(proc) -> float:
    return float(re.search(r"messages on \d+ topics in ([0-9.]+) s", proc.stdout).group(1))


def test_rate_two_halves_the_wall_time_and_a_truncated_bag_plays_to_its_damage(
    control_bag, ros_domain, tmp_path
):
    topics = ("--topics", "camera/image_raw", "sim/step", "joint_states")
    once = wall_seconds(play(control_bag, ros_domain, *topics))
    twice = wall_seconds(play(control_bag, ros_domain, *topics, "--rate", "2"))
    # the lockstep run's 60 steps span 0.8-1.2 s of bag time, depending on the machine's load
    # (0.78 s once gp_dynamics stopped busy-polling); long enough to time a rate of 2
    assert once > 0.5
    assert twice == pytest.approx(once / 2, rel=0.10), (once, twice)
    damaged = tmp_path / "damaged"
    shutil.copytree(control_bag, damaged)
    (file,) = damaged.glob("*.mcap")
    data = file.read_bytes()
    file.write_bytes(data[: len(data) * 2 // 3])
    proc = play(damaged, ros_domain, "--rate", "4")
    assert "is damaged" in proc.stderr and "bag recover" in proc.stderr, proc.stderr
    played = int(re.search(r"played its (\d+) readable messages", proc.stderr).group(1))
    assert played > 0


def test_clock_loop_and_ctrl_c(control_bag, ros_probe, ros_domain):
    """--clock publishes /clock from the bag's time (and refuses a bag that records /clock);
    --loop plays until Ctrl-C, which stops it cleanly."""
    import signal

    from rosgraph_msgs.msg import Clock

    ticks = []
    ros_probe.node.create_subscription(Clock, "/clock", ticks.append, 100)
    # start it with SIGINT at its default: in full runs the player was found looping on after
    # SIGINT (its stack, dumped below, in the playing loop), as if it had inherited an ignored
    # SIGINT; a disposition reset here survives the exec into the player
    default_sigint = (
        "import os, signal, sys; signal.signal(signal.SIGINT, signal.SIG_DFL); "
        "os.execv(sys.argv[1], sys.argv[1:])"
    )
    proc = subprocess.Popen(
        [
            sys.executable,
            "-c",
            default_sigint,
            str(REPO / "dlgpd"),
            "bag",
            "play",
            str(control_bag),
            "--domain-id",
            str(ros_domain),
            "--topics",
            "camera/image_raw",
            "--clock",
            "--loop",
            "--rate",
            "4",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=os.environ | {"PYTHONFAULTHANDLER": "1"},  # SIGABRT dumps every thread's stack
    )
    try:
        ros_probe.wait_for(lambda: len(ticks) >= 40, 60, "40 /clock messages")
        proc.send_signal(signal.SIGINT)
        try:
            out, err = proc.communicate(timeout=20)
        except subprocess.TimeoutExpired:  # where is it stuck? (seen in full runs only)
            proc.send_signal(signal.SIGABRT)
            out, err = proc.communicate(timeout=20)
            pytest.fail(f"the player did not stop within 20 s of SIGINT; its stacks:\n{err}")
    finally:
        proc.kill()
    assert proc.returncode == 0, out + err
    assert "stopped by Ctrl-C" in out, out
    # the bag time advances within a loop (0.1 s of it per tick at 40 Hz and rate 4) and only
    # ever goes back to the bag's start, when the loop starts again (a 60-step lockstep run
    # lasts 2-4 s of recorded time: one loop is 20-40 ticks, so where the first 40 received
    # ticks wrap depends on the machine; the rule below does not)
    times = [t.clock.sec + t.clock.nanosec * 1e-9 for t in ticks]
    steps = [b - a for a, b in zip(times[:-1], times[1:], strict=True)]
    start = min(times)
    for i, step in enumerate(steps):
        if step < 0:
            assert abs(times[i + 1] - start) < 0.2, (i, [round(s, 3) for s in steps])
    forward = sorted(s for s in steps if s >= 0)
    assert 0.07 < forward[len(forward) // 2] < 0.13, [round(s, 3) for s in steps]
    refused = subprocess.run(
        [str(REPO / "dlgpd"), "bag", "play", str(control_bag), "--clock"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert refused.returncode != 0 and "records /clock itself" in refused.stderr
