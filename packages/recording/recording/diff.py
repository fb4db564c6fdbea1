"""Compare one topic of two bags message by message, matched by header stamp (ROS-free).

`dlgpd bag diff A B --topic latent`: e.g. the latents a retrained encoder computes on a replayed
run against the ones recorded live. Numeric fields (arrays included) are compared by their
largest absolute difference, other fields for equality.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from recording.bag_reader import read_messages
from recording.play import absolute
from recording.types import typestore


@dataclass
class DiffReport:
    topic: str
    count_a: int
    count_b: int
    matched: int
    only_a: int
    only_b: int
    duplicates: Counter = field(default_factory=Counter)  # repeated stamps per bag (last kept)
    max_abs: dict[str, float] = field(default_factory=dict)  # numeric field -> largest |a - b|
    unequal: Counter = field(default_factory=Counter)  # other field -> messages that differ
    shape_mismatch: Counter = field(default_factory=Counter)  # array field -> length differs

    def same(self, tolerance: float, ignore: tuple[str, ...] = ()) -> bool:
        """Whether every message matched and every compared field agrees within ``tolerance``."""
        keep = [k for k in self.max_abs if k not in ignore]
        return (
            self.matched > 0
            and not self.only_a
            and not self.only_b
            and all(self.max_abs[k] <= tolerance for k in keep)
            and not any(n for k, n in self.unequal.items() if k not in ignore)
            and not any(n for k, n in self.shape_mismatch.items() if k not in ignore)
        )


def _fields(msg, prefix: str = "") -> dict[str, object]:
    """Flatten a deserialized message into {dotted field name: value} (arrays kept whole)."""
    out: dict[str, object] = {}
    names = getattr(msg, "__dataclass_fields__", None)
    if names is None:
        out[prefix or "value"] = msg
        return out
    for name in names:
        if name == "__msgtype__":
            continue
        value = getattr(msg, name)
        key = f"{prefix}{name}"
        if hasattr(value, "__dataclass_fields__"):
            out.update(_fields(value, key + "."))
        else:
            out[key] = value
    return out


def _load(bag: str | Path, topic: str, duplicates: Counter, label: str) -> dict:
    store = typestore()
    found: dict = {}
    for index, m in enumerate(read_messages(bag, {topic})):
        msg = store.deserialize_cdr(m.data, m.msgtype)
        header = getattr(msg, "header", None)
        key = (header.stamp.sec, header.stamp.nanosec) if header is not None else index
        if key in found:
            duplicates[label] += 1
        found[key] = _fields(msg)
    return found


def diff_topic(a: str | Path, b: str | Path, topic: str) -> DiffReport:
    """Match ``topic``'s messages of bags ``a`` and ``b`` by header stamp (by index without a
    header) and compare every field."""
    topic = absolute(topic)
    duplicates: Counter = Counter()
    left, right = _load(a, topic, duplicates, "a"), _load(b, topic, duplicates, "b")
    keys = sorted(set(left) & set(right))
    report = DiffReport(
        topic,
        len(left),
        len(right),
        len(keys),
        len(set(left) - set(right)),
        len(set(right) - set(left)),
        duplicates,
    )
    for key in keys:
        for name, x in left[key].items():
            y = right[key].get(name)
            if (
                isinstance(x, np.ndarray)
                or isinstance(x, (int, float))
                and not isinstance(x, bool)
            ):
                xa, ya = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
                if xa.shape != ya.shape:
                    report.shape_mismatch[name] += 1
                    continue
                worst = float(np.max(np.abs(xa - ya))) if xa.size else 0.0
                report.max_abs[name] = max(report.max_abs.get(name, 0.0), worst)
            elif x != y:
                report.unequal[name] += 1
    return report
