"""DDS stays on loopback: sniff every interface while `dlgpd explore` runs its graph."""

import os
import socket
import struct
import subprocess
import threading

import pytest

from conftest import REPO

ETH_P_ALL = 0x0003
PACKET_OUTGOING = 4

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(os.geteuid() != 0, reason="raw packet capture needs root (CAP_NET_RAW)"),
]


def udp_ports(frame: bytes) -> tuple[int, int] | None:
    """(src, dst) UDP ports of an Ethernet frame carrying IPv4/IPv6 UDP, else None."""
    if len(frame) < 14:
        return None
    ethertype = struct.unpack("!H", frame[12:14])[0]
    if ethertype == 0x0800 and len(frame) >= 34 and frame[23] == 17:
        ihl = (frame[14] & 0x0F) * 4
        return struct.unpack("!HH", frame[14 + ihl : 18 + ihl])
    if ethertype == 0x86DD and len(frame) >= 58 and frame[20] == 17:
        return struct.unpack("!HH", frame[54:58])
    return None


def test_no_dds_traffic_leaves_loopback(tmp_path, ros_domain):
    sniffer = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.htons(ETH_P_ALL))
    sniffer.settimeout(0.2)
    seen = {"lo": 0, "other": []}
    stop = threading.Event()

    def sniff():
        while not stop.is_set():
            try:
                frame, addr = sniffer.recvfrom(65535)
            except TimeoutError:
                continue
            ports = udp_ports(frame)
            if ports is None or max(ports) < 7400:  # RTPS uses 7400 + 250 * domain + ...
                continue
            if addr[0] == "lo":
                seen["lo"] += 1
            else:
                seen["other"].append((addr[0], addr[2], ports))

    thread = threading.Thread(target=sniff, daemon=True)
    thread.start()
    try:
        result = subprocess.run(
            [str(REPO / "dlgpd"), "explore", "--episodes", "2", "--bag", str(tmp_path / "b")],
            capture_output=True,
            text=True,
            timeout=180,
        )
    finally:
        stop.set()
        thread.join()
        sniffer.close()
    assert result.returncode == 0, result.stderr
    assert seen["lo"] > 100, "the capture works: DDS traffic is visible on loopback"
    assert seen["other"] == [], f"DDS packets outside loopback: {seen['other'][:5]}"
