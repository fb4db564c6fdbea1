"""Summaries of a bag for `dlgpd bag info`."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import yaml

from recording.bag import METADATA, FileReport, read_messages, topic_specs
from recording.types import typestore

STEP_TYPE = "dlgpd_interfaces/msg/StepInfo"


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
    for m in read_messages(bag, reports=reports):
        counts[m.topic] += 1
        first = m.log_time if first is None else min(first, m.log_time)
        last = m.log_time if last is None else max(last, m.log_time)
        if m.msgtype == STEP_TYPE:
            msg = store.deserialize_cdr(m.data, m.msgtype)
            episodes.setdefault(m.topic, set()).add(int(msg.episode))
            if msg.episode_end:
                kind = "truncated" if msg.truncated else "complete"
                complete_episodes.setdefault(m.topic, Counter())[kind] += 1
    return {
        "path": str(bag),
        "metadata": (bag / METADATA).is_file() if bag.is_dir() else False,
        "files": [
            {
                "path": Path(r.path).name,
                "complete": r.complete,
                "messages": r.messages,
                **({"error": r.error} if r.error else {}),
            }
            for r in reports
        ],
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
            }
            for topic, ids in episodes.items()
        },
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
        lines.append(f"  {f['path']:<28} {f['messages']:>8} msgs  {state}")
    lines.append("Topics:")
    width = max((len(t["name"]) for t in info["topics"]), default=10)
    for t in info["topics"]:
        qos = ",".join(sorted(set(t["qos"]))) or "-"
        lines.append(f"  {t['name']:<{width}}  {t['type']:<36} {t['count']:>8}  qos {qos}")
    for topic, ep in info["episodes"].items():
        lines.append(
            f"Episodes ({topic}): {ep['complete']} complete, {ep['truncated']} truncated, "
            f"{ep['seen']} seen"
        )
    return "\n".join(lines)


def dump_yaml(info: dict) -> str:
    return yaml.safe_dump(info, sort_keys=False)
