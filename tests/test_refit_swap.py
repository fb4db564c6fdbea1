"""A hyperparameter refit in a live evidence swap (real gp_dynamics node, real DDS): the node
goes on serving while the refit is built, the old evidence stays in force until the refitted
snapshot is out, a request that arrives meanwhile waits its turn, bad step counts are refused."""

from __future__ import annotations

import time

import numpy as np
import pytest

from conftest import gp_dynamics_node

pytestmark = pytest.mark.slow


def test_a_refit_swap_is_built_off_the_executor_and_a_second_request_waits(
    evidence_bags, run_graph, ros_probe
):
    from diagnostic_msgs.msg import DiagnosticArray
    from dlgpd_interfaces.msg import DynamicsSnapshot, EvidenceInfo
    from dlgpd_interfaces.srv import SwapEvidence
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    # the start evidence is refitted too
    run_graph([gp_dynamics_node(evidence_bags["root"], refit_steps=2, refit_points=0)])
    node = ros_probe.node
    latched = QoSProfile(
        depth=1,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL,
    )
    infos: list[tuple[float, EvidenceInfo]] = []
    snapshots: dict[str, DynamicsSnapshot] = {}
    diagnostics: list[float] = []
    node.create_subscription(
        EvidenceInfo,
        "gp_dynamics/evidence",
        lambda m: infos.append((time.monotonic(), m)),
        latched,
    )
    node.create_subscription(
        DynamicsSnapshot,
        "gp_dynamics/snapshot",
        lambda m: snapshots.__setitem__(m.evidence_id, m),
        latched,
    )

    def on_diag(msg: DiagnosticArray) -> None:
        if any(s.name.startswith("/gp_dynamics") for s in msg.status):
            diagnostics.append(time.monotonic())

    node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, 50)
    swap = node.create_client(SwapEvidence, "gp_dynamics/swap_evidence")
    ros_probe.wait_for(lambda: swap.service_is_ready() and infos, 120, "gp_dynamics")
    start = infos[-1][1]
    assert start.refit_steps == 2, start

    # a long refit (250 steps on all 224 transitions, seconds) and, while it is built, a plain swap
    refit_request = SwapEvidence.Request(
        bag_paths=["explore_mass_1.5"], max_rollouts=8, refit_steps=250
    )
    plain_request = SwapEvidence.Request(bag_paths=["explore_mass_1.5"], max_rollouts=8)
    t0 = time.monotonic()
    refit_future = swap.call_async(refit_request)
    time.sleep(0.3)
    plain_future = swap.call_async(plain_request)
    done_at: dict[str, float] = {}
    ros_probe.wait_for(
        lambda: (
            (refit_future.done() and done_at.setdefault("refit", time.monotonic()))
            and plain_future.done()
        ),
        180,
        "both swaps",
    )
    plain_done = time.monotonic()
    refitted, plain = refit_future.result(), plain_future.result()
    assert refitted.success, refitted.message
    assert plain.success, plain.message
    took = done_at["refit"] - t0
    assert took > 2.5, f"a refit of {took:.1f} s is too short to show the node serving meanwhile"
    assert "hyperparameters refitted in 250 steps on 224 transitions" in refitted.message
    # the diagnostics timer kept running on the executor while the refit was built
    during = [t for t in diagnostics if t0 <= t <= done_at["refit"]]
    gaps = np.diff([t0, *during, done_at["refit"]])
    assert gaps.max() < 2.5, (gaps, took)
    # the old evidence stayed in force until the refitted snapshot was out
    before = [m.evidence_id for t, m in infos if t < done_at["refit"] - 0.5]
    assert set(before) == {start.evidence_id}, set(before)
    # the plain request waited for the refit and came last: its version is the one in force
    assert plain_done >= done_at["refit"] and plain.evidence_id != refitted.evidence_id
    ros_probe.wait_for(lambda: infos[-1][1].evidence_id == plain.evidence_id, 10, "plain")
    assert infos[-1][1].refit_steps == 0
    # the same transitions, other hyperparameters: the snapshots' lengthscales differ
    ros_probe.wait_for(lambda: {refitted.evidence_id, plain.evidence_id} <= set(snapshots), 10)
    a = np.asarray(snapshots[refitted.evidence_id].transition.lengthscale)
    b = np.asarray(snapshots[plain.evidence_id].transition.lengthscale)
    assert a.shape == b.shape and not np.allclose(a, b)
    assert refitted.transitions == plain.transitions == 8 * 28

    # an absurd step count is refused at once, the evidence in force stays
    absurd = ros_probe.call(
        swap, SwapEvidence.Request(bag_paths=["explore_standard"], refit_steps=10**6), 30
    )
    assert not absurd.success and "refit_steps must be in [0, 1000]" in absurd.message
    assert absurd.evidence_id == plain.evidence_id
