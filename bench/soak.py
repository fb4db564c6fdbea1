"""Soak benchmark (`make soak`, not in CI): the live graph at 20 Hz for an hour of trials.

`dlgpd control --realtime --serve` runs the shipped graph (sim, encoder, gp_dynamics, planner,
recorder); this script runs swing-up trials against it back to back and swaps the GP evidence
every ``--swap-minutes`` (alternating standard and mass_1.5 evidence, the trials' variant
following it). Reported in bench/results/soak.json: RSS of every node at the start, every
window and the end; per window (``--window-minutes``): trials, successes, mean return, latency
p50/p95, deadline misses, zero plans; every swap's time; the bag's size.

Usage: python bench/soak.py [--minutes 60] [--swap-minutes 5] [--window-minutes 10]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "bench" / "results" / "soak.json"
EVIDENCE = (("pendulum_evidence", "standard"), ("pendulum_mass_1.5", "mass_1.5"))


def node_processes(root_pid: int) -> dict[str, int]:
    """Node name -> pid of the graph's processes (children of the control process)."""
    out = {}
    for status in Path("/proc").glob("[0-9]*/status"):
        try:
            fields = dict(
                line.split(":\t", 1) for line in status.read_text().splitlines() if ":\t" in line
            )
            if int(fields.get("PPid", "0")) != root_pid:
                continue
            cmdline = (status.parent / "cmdline").read_bytes().split(b"\0")
        except (OSError, ValueError):
            continue
        for arg in cmdline:
            if arg.startswith(b"__node:="):
                out[arg.split(b"=", 1)[1].decode()] = int(status.parent.name)
    return out


def rss_mb(pids: dict[str, int]) -> dict[str, float]:
    out = {}
    for name, pid in pids.items():
        try:
            for line in Path(f"/proc/{pid}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    out[name] = int(line.split()[1]) / 1024
        except OSError:
            out[name] = float("nan")
    return out


def window_summary(records: list, seconds: float) -> dict:
    latency = [x for r in records for x in r.latency_ms]
    return {
        "trials": len(records),
        "successes": int(sum(r.success for r in records)),
        "mean_return": float(np.mean([r.total for r in records])) if records else float("nan"),
        "latency_ms_p50": float(np.percentile(latency, 50)) if latency else float("nan"),
        "latency_ms_p95": float(np.percentile(latency, 95)) if latency else float("nan"),
        "deadline_misses": int(sum(r.deadline_misses for r in records)),
        "zero_plans": int(sum(r.zero_plans for r in records)),
        "variants": sorted({r.variant for r in records}),
        "seconds": seconds,
    }


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--minutes", type=float, default=60.0)
    parser.add_argument("--swap-minutes", type=float, default=5.0)
    parser.add_argument("--window-minutes", type=float, default=10.0)
    parser.add_argument("--domain-id", type=int, default=77)
    parser.add_argument("--out", default=str(RESULTS))
    args = parser.parse_args(argv)
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    os.environ["ROS_DOMAIN_ID"] = str(args.domain_id)
    missing = [b for b, _ in EVIDENCE if not (REPO / "bags" / b / "metadata.yaml").is_file()]
    if missing:
        print(f"soak: missing bags {missing}; run tools/make_bags.sh first", file=sys.stderr)
        return 2
    bag = REPO / "bags" / f"soak-{time.strftime('%Y%m%d-%H%M%S')}"
    log = open(bag.parent / f"{bag.name}.log", "w")  # noqa: SIM115 (lives as long as the graph)
    control = subprocess.Popen(
        [
            str(REPO / "dlgpd"),
            "control",
            "--evidence",
            f"bags/{EVIDENCE[0][0]}",
            "--max-rollouts",
            "50",
            "--realtime",
            "--episodes",
            "0",
            "--serve",
            "--bag",
            str(bag),
        ],
        cwd=REPO,
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    sys.path[:0] = [str(REPO / "ros_ws" / "src" / "dlgpd_bringup")]
    from dlgpd_bringup.control import GraphClient

    client = None
    result: dict = {"minutes": args.minutes, "swap_minutes": args.swap_minutes, "bag": str(bag)}
    try:
        deadline = time.monotonic() + 180
        while "graph keeps running" not in (bag.parent / f"{bag.name}.log").read_text():
            if control.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"control did not come up; see {log.name}")
            time.sleep(0.5)
        client = GraphClient(name="dlgpd_soak")
        client.wait_ready(60.0)
        pids = node_processes(control.pid)
        result["rss_mb"] = [{"t_min": 0.0, **rss_mb(pids)}]
        started = time.monotonic()
        next_swap = started + args.swap_minutes * 60
        next_window = started + args.window_minutes * 60
        window, windows, swaps, seed, which = [], [], [], 0, 0
        window_start = started
        while time.monotonic() - started < args.minutes * 60:
            variant = EVIDENCE[which][1]
            record = client.run_episode(seed, variant)
            seed += 1
            window.append(record)
            now = time.monotonic()
            print(
                f"soak {(now - started) / 60:5.1f} min: {variant} return {record.total:8.1f} "
                f"success {record.success} misses {record.deadline_misses}",
                flush=True,
            )
            if now >= next_window:
                windows.append(window_summary(window, now - window_start))
                result["rss_mb"].append({"t_min": (now - started) / 60, **rss_mb(pids)})
                window, window_start, next_window = [], now, next_window + args.window_minutes * 60
            if now >= next_swap:
                which = 1 - which
                response = client.swap([EVIDENCE[which][0]], 50)
                swaps.append(
                    {
                        "t_min": (now - started) / 60,
                        "to": EVIDENCE[which][0],
                        "success": bool(response.success),
                        "seconds": float(response.seconds),
                    }
                )
                next_swap += args.swap_minutes * 60
        if window:
            windows.append(window_summary(window, time.monotonic() - window_start))
        result["rss_mb"].append({"t_min": (time.monotonic() - started) / 60, **rss_mb(pids)})
        result["windows"], result["swaps"] = windows, swaps
        result["node_restarts"] = {
            name: pid for name, pid in node_processes(control.pid).items() if pids.get(name) != pid
        }
    finally:
        if client is not None:
            client.close()
        control.send_signal(signal.SIGTERM)
        control.wait(timeout=30)
        log.close()
    result["bag_mb"] = sum(f.stat().st_size for f in bag.glob("*.mcap")) / 2**20
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2))
    first, last = result["rss_mb"][0], result["rss_mb"][-1]
    print(json.dumps({"windows": result["windows"], "swaps": result["swaps"]}, indent=1))
    print(
        "RSS MB start -> end: "
        + ", ".join(f"{n} {first[n]:.0f} -> {last.get(n, float('nan')):.0f}" for n in pids)
        + f"; bag {result['bag_mb']:.0f} MB; written to {args.out}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
