"""Summaries of a bag for `dlgpd bag info`."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np
import yaml

from recording.bag import METADATA, FileReport, read_messages, topic_specs
from recording.bag_format import header_stamp, read_custom_data
from recording.types import typestore

STEP_TYPE = "dlgpd_interfaces/msg/StepInfo"
LABEL_TYPE = "dlgpd_interfaces/msg/SparseLabel"
# the control chain of one frame, by the message types that carry its stamp: the sim's tick
# (/clock), the frame, its latent and the plan answering it (PlanInfo follows the command)
CHAIN = (
    ("tick", "rosgraph_msgs/msg/Clock"),
    ("image", "sensor_msgs/msg/Image"),
    ("latent", "dlgpd_interfaces/msg/Latent"),
    ("plan", "dlgpd_interfaces/msg/PlanInfo"),
)


class _Chain:
    """Per frame stamp, when each link of CHAIN was sent (MCAP publish times: the senders'
    DDS source timestamps), for the latency table of `dlgpd bag info`."""

    def __init__(self) -> None:
        self.kinds = {msgtype: name for name, msgtype in CHAIN}
        self.sent: dict[str, dict[int, int]] = {name: {} for name, _ in CHAIN}
        self.senders_times = False  # a bag written before the recorder kept publish times

    def add(self, m) -> None:
        name = self.kinds.get(m.msgtype)
        if name is None:
            return
        try:
            sec, nanosec = header_stamp(m.data)
        except ValueError:  # too short to carry a stamp: not part of any frame's chain
            return
        # the first answer per frame
        self.sent[name].setdefault(sec * 1_000_000_000 + nanosec, m.publish_time)
        self.senders_times |= bool(m.publish_time) and m.publish_time != m.log_time

    def summary(self) -> dict:
        """p50 / p95 / max in ms of each link and of tick -> plan over the frames that have
        the whole chain, and how many plans were sent more than one sim period after their
        tick (a realtime sim's deadline misses; lockstep waits for them)."""
        if not self.senders_times:
            return {}
        frames = sorted(set.intersection(*(set(v) for v in self.sent.values())))
        if len(frames) < 2:
            return {}
        times = np.array([[self.sent[name][f] for name, _ in CHAIN] for f in frames], float)
        links = {
            f"{a}->{b}": times[:, i + 1] - times[:, i]
            for i, ((a, _), (b, _)) in enumerate(zip(CHAIN[:-1], CHAIN[1:], strict=True))
        } | {"tick->plan": times[:, -1] - times[:, 0]}
        period = float(np.median(np.diff(np.array(frames, float))))
        return {
            "frames": len(frames),
            "period_ms": period / 1e6,
            "links_ms": {
                k: {q: float(np.percentile(v, p)) / 1e6 for q, p in (("p50", 50), ("p95", 95))}
                | {"max": float(v.max()) / 1e6}
                for k, v in links.items()
            },
            "plans_after_one_period": int((links["tick->plan"] > period).sum()),
        }


def bag_info(path: str | Path) -> dict:
    """Topics, types, counts, duration, files and episodes of a bag (read from the data)."""
    bag = Path(path)
    specs = {s.name: s for s in topic_specs(bag)}
    reports: list[FileReport] = []
    counts: Counter[str] = Counter()
    first, last = None, None
    episodes: dict[str, set] = {}
    complete_episodes: dict[str, Counter] = {}
    store = typestore()
    labels: dict[str, Counter] = {}  # label topic -> {"solved", "failed"} counts
    span: dict[int, list[int]] = {}  # file index -> [first, last] log time
    tasks: dict[str, set] = {}  # step topic -> "task/variant" of its episodes
    chain = _Chain()
    for m in read_messages(bag, reports=reports):
        counts[m.topic] += 1
        chain.add(m)
        file_span = span.setdefault(len(reports) - 1, [m.log_time, m.log_time])
        file_span[0], file_span[1] = min(file_span[0], m.log_time), max(file_span[1], m.log_time)
        first = m.log_time if first is None else min(first, m.log_time)
        last = m.log_time if last is None else max(last, m.log_time)
        if m.msgtype == LABEL_TYPE:
            msg = store.deserialize_cdr(m.data, m.msgtype)
            kind = {1: "solved", 0: "failed"}.get(int(msg.label), "malformed")
            labels.setdefault(m.topic, Counter())[kind] += 1
        if m.msgtype == STEP_TYPE:
            msg = store.deserialize_cdr(m.data, m.msgtype)
            episodes.setdefault(m.topic, set()).add(int(msg.episode))
            tasks.setdefault(m.topic, set()).add(f"{msg.task}/{msg.variant}")
            if msg.episode_end:
                kind = "truncated" if msg.truncated else "complete"
                complete_episodes.setdefault(m.topic, Counter())[kind] += 1
    custom = read_custom_data(bag) if bag.is_dir() else {}
    continued_at = {g for g in custom.get("dlgpd.gaps_before", "").split(",") if g}
    files = []
    for i, r in enumerate(reports):
        entry = {
            "path": Path(r.path).name,
            "complete": r.complete,
            "messages": r.messages,
            **({"error": r.error} if r.error else {}),
        }
        if i in span:
            entry["start_ns"], entry["end_ns"] = span[i]
        if entry["path"] in continued_at:
            before = [span[k][1] for k in span if k < i]
            entry["continued_after_crash"] = True
            if before and i in span:
                entry["gap_s"] = (span[i][0] - max(before)) / 1e9
        files.append(entry)
    return {
        "path": str(bag),
        "metadata": (bag / METADATA).is_file() if bag.is_dir() else False,
        "recorder_restarts": int(custom.get("dlgpd.continued", "0") or 0),
        "repaired_files": [f for f in custom.get("dlgpd.repaired", "").split(",") if f],
        "files": files,
        "duration_s": ((last - first) / 1e9) if first is not None else 0.0,
        "start_ns": first or 0,
        "messages": sum(counts.values()),
        "topics": [
            {
                "name": name,
                "type": specs[name].msgtype,
                "count": counts[name],
                "qos": [
                    q.get("reliability", "?") + "/" + q.get("durability", "?")
                    for q in specs[name].offered_qos_profiles
                ],
            }
            for name in sorted(specs)
        ],
        "episodes": {
            topic: {
                "seen": len(ids),
                "complete": complete_episodes.get(topic, Counter())["complete"],
                "truncated": complete_episodes.get(topic, Counter())["truncated"],
                "tasks": sorted(tasks.get(topic, ())),
            }
            for topic, ids in episodes.items()
        },
        "labels": {topic: dict(c) for topic, c in labels.items()},
        "latency": chain.summary(),
    }


def format_info(info: dict) -> str:
    """Human-readable `bag info` text."""
    lines = [
        f"Bag:       {info['path']}",
        f"Metadata:  {'metadata.yaml present' if info['metadata'] else 'MISSING (run dlgpd bag recover)'}",
        f"Duration:  {info['duration_s']:.3f} s",
        f"Messages:  {info['messages']}",
        "Files:",
    ]
    for f in info["files"]:
        state = "complete" if f["complete"] else f"INCOMPLETE ({f.get('error', 'no footer')})"
        if f.get("continued_after_crash"):
            gap = f" after a {f['gap_s']:.2f} s gap" if "gap_s" in f else ""
            state += f"; recorder respawned{gap}"
        lines.append(f"  {f['path']:<28} {f['messages']:>8} msgs  {state}")
    if info.get("recorder_restarts"):
        lines.append(
            f"Recorder:  continued after {info['recorder_restarts']} crash(es); repaired "
            f"{', '.join(info['repaired_files']) or 'no file'} (originals kept as *.mcap.damaged)"
        )
    lines.append("Topics:")
    width = max((len(t["name"]) for t in info["topics"]), default=10)
    for t in info["topics"]:
        qos = ",".join(sorted(set(t["qos"]))) or "-"
        lines.append(f"  {t['name']:<{width}}  {t['type']:<36} {t['count']:>8}  qos {qos}")
    for topic, ep in info["episodes"].items():
        partial = ep["seen"] - ep["complete"] - ep["truncated"]
        lines.append(
            f"Episodes ({topic}): {ep['complete']} complete, {ep['truncated']} truncated, "
            f"{ep['seen']} seen"
            + (f" ({partial} without end: gap or still running)" if partial > 0 else "")
            + (f"; task/variant {', '.join(ep['tasks'])}" if ep.get("tasks") else "")
        )
    for topic, count in info.get("labels", {}).items():
        lines.append(
            f"Labels ({topic}): {count.get('solved', 0)} solved, {count.get('failed', 0)} failed"
            + (f", {count['malformed']} malformed" if count.get("malformed") else "")
        )
    timing = info.get("latency")
    if timing:
        lines.append(
            f"Latency ({timing['frames']} frames, from the senders' times; p50 / p95 / max):"
        )
        for link, q in timing["links_ms"].items():
            lines.append(f"  {link:<14} {q['p50']:7.1f} {q['p95']:7.1f} {q['max']:7.1f} ms")
        lines.append(
            f"  plans sent more than one period ({timing['period_ms']:.0f} ms of sim time) "
            f"after their tick: {timing['plans_after_one_period']} (realtime: too late for the "
            "next tick)"
        )
    return "\n".join(lines)


def dump_yaml(info: dict) -> str:
    return yaml.safe_dump(info, sort_keys=False)
