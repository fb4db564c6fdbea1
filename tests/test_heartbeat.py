"""gp_dynamics keeps its heartbeat while a swap is being built (real node, real DDS)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from conftest import gp_dynamics_node

pytestmark = pytest.mark.slow


def test_heartbeat_goes_on_while_swaps_are_built(evidence_bags, run_graph, ros_probe):
    """The planner holds zero effort after ``dynamics_timeout`` without a heartbeat, so the
    heartbeat must not wait for a swap: swaps back to back for several seconds, and no gap
    between heartbeats reaches 3/4 of the shortest swap (a heartbeat that waited for the swaps
    would leave gaps of a whole swap; measured: gaps of 0.10-0.11 s against swaps of 0.3 s)."""
    from dlgpd_interfaces.msg import EvidenceInfo
    from dlgpd_interfaces.srv import SwapEvidence
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    root = evidence_bags["root"]
    run_graph([gp_dynamics_node(root, heartbeat_period=0.02)])
    node = ros_probe.node
    arrivals: list[tuple[float, str]] = []
    latched = QoSProfile(
        depth=1,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL,
    )
    node.create_subscription(
        EvidenceInfo,
        "gp_dynamics/evidence",
        lambda m: arrivals.append((time.monotonic(), m.evidence_id)),
        latched,
    )
    swap = node.create_client(SwapEvidence, "gp_dynamics/swap_evidence")
    ros_probe.wait_for(lambda: swap.service_is_ready() and arrivals, 90, "gp_dynamics")
    started, took, ids = time.monotonic(), [], []
    first = arrivals[-1][1]
    while time.monotonic() - started < 6.0:  # two evidence sets in turn: each swap changes it
        bags = ["explore_standard", "explore_mass_1.5"]
        request = SwapEvidence.Request(bag_paths=bags, max_rollouts=16 - len(took) % 2)
        t0 = time.monotonic()
        response = ros_probe.call(swap, request, timeout=60)
        assert response.success, response.message
        took.append(time.monotonic() - t0)
        ids.append(response.evidence_id)
    ended = time.monotonic()
    time.sleep(0.6)
    during = [t for t, _ in arrivals if started <= t <= ended]
    gaps = np.diff([started, *during, ended])
    allowed = 0.75 * min(took)
    assert allowed >= 5 * 0.02, f"swaps of {took} s are too short to test the heartbeat"
    assert gaps.max() < allowed, (gaps.max(), took)
    assert len(set(ids)) == 2 and first not in ids[1::2]
    # every heartbeat names evidence that was in force, and the last one the final swap's
    assert {i for _, i in arrivals} <= {first, *ids} and arrivals[-1][1] == ids[-1]
