"""The rosbag2 MCAP bag format as we write it: names, topics, metadata.yaml (version 9).

Layout of a bag directory (what ``ros2 bag record -s mcap`` writes, metadata version 9)::

    NAME/metadata.yaml      written on close (and by ``recover``)
    NAME/NAME_0.mcap        one file per split, zstd chunks, ros2msg schemas, cdr messages
    NAME/NAME_1.mcap ...

Writing: ``recording.bag_writer``; reading (also of files a killed writer left without a footer):
``recording.bag_reader``; repairing: ``recording.recover``.
"""

from __future__ import annotations

import os
import struct
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import yaml

from recording.types import typestore

METADATA = "metadata.yaml"
STORAGE = "mcap"
ROS_DISTRO = "jazzy"


class BagError(RuntimeError):
    """A bag that cannot be read: missing, not a bag, or damaged beyond recovery."""


@dataclass(frozen=True)
class TopicSpec:
    """A recorded topic: name, ROS type (pkg/msg/Type) and offered QoS (v9 metadata dicts)."""

    name: str
    msgtype: str
    offered_qos_profiles: tuple[dict, ...] = ()


def header_stamp(data: bytes) -> tuple[int, int]:
    """(sec, nanosec) of a serialized stamped message: its CDR starts with the encapsulation
    (byte 1: 1 = little endian) and then the std_msgs/Header's stamp (or, for
    rosgraph_msgs/Clock, its clock)."""
    if len(data) < 12:
        raise ValueError(f"{len(data)} bytes are too short for a stamped message")
    return struct.unpack_from("<iI" if data[1] & 1 else ">iI", data, 4)


@dataclass(frozen=True)
class BagMessage:
    topic: str
    msgtype: str
    log_time: int  # when the recorder received it (ns, system clock)
    data: bytes
    # when its publisher sent it (the DDS source timestamp, rosbag2's send time); bags
    # recorded before the recorder kept it hold the log time here
    publish_time: int = 0


def qos_dict(
    reliability: str = "reliable",
    durability: str = "volatile",
    depth: int = 10,
    history: str = "keep_last",
) -> dict:
    """One offered QoS profile as rosbag2 metadata version 9 writes it."""
    infinite = {"sec": 9223372036, "nsec": 854775807}
    return {
        "history": history,
        "depth": depth,
        "reliability": reliability,
        "durability": durability,
        "deadline": infinite,
        "lifespan": infinite,
        "liveliness": "automatic",
        "liveliness_lease_duration": infinite,
        "avoid_ros_namespace_conventions": False,
    }


@dataclass
class FileStats:
    path: str
    start: int = 2**63 - 1
    end: int = 0
    count: int = 0

    def add(self, t: int) -> None:
        self.start = min(self.start, t)
        self.end = max(self.end, t)
        self.count += 1


class DirectFile:
    """An unbuffered file for the MCAP writer: every write reaches the OS before it returns.

    (The mcap Writer wraps a ``RawIOBase`` in a ``BufferedWriter``; this class is deliberately
    not one, so nothing stays in a user-space buffer when the process is killed.)
    """

    def __init__(self, path: Path) -> None:
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        self._pos = 0

    def write(self, data: bytes | memoryview) -> int:
        view = memoryview(data)
        while view:
            written = os.write(self._fd, view)
            view = view[written:]
            self._pos += written
        return len(data)

    def tell(self) -> int:
        return self._pos

    def flush(self) -> None:
        pass

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


class NoAliasDumper(yaml.SafeDumper):
    def ignore_aliases(self, data) -> bool:
        return True


def write_metadata(
    path: Path,
    topics: list[TopicSpec],
    files: list[FileStats],
    counts: Counter[str],
    custom_data: dict[str, str] | None = None,
) -> None:
    """Write rosbag2 metadata.yaml (version 9) atomically."""
    store = typestore()
    used = [f for f in files if f.count]
    start = min((f.start for f in used), default=0)
    end = max((f.end for f in used), default=0)
    info = {
        "version": 9,
        "storage_identifier": STORAGE,
        "duration": {"nanoseconds": max(0, end - start)},
        "starting_time": {"nanoseconds_since_epoch": start},
        "message_count": sum(counts.values()),
        "topics_with_message_count": [
            {
                "topic_metadata": {
                    "name": t.name,
                    "type": t.msgtype,
                    "serialization_format": "cdr",
                    "offered_qos_profiles": list(t.offered_qos_profiles),
                    "type_description_hash": store.hash_rihs01(t.msgtype),
                },
                "message_count": counts[t.name],
            }
            for t in topics
        ],
        "compression_format": "",
        "compression_mode": "",
        "relative_file_paths": [f.path for f in files],
        "files": [
            {
                "path": f.path,
                "starting_time": {"nanoseconds_since_epoch": f.start if f.count else 0},
                "duration": {"nanoseconds": max(0, f.end - f.start) if f.count else 0},
                "message_count": f.count,
            }
            for f in files
        ],
        "custom_data": dict(custom_data) if custom_data else None,
        "ros_distro": ROS_DISTRO,
    }
    tmp = path / (METADATA + ".tmp")
    tmp.write_text(
        yaml.dump({"rosbag2_bagfile_information": info}, Dumper=NoAliasDumper, sort_keys=False)
    )
    os.replace(tmp, path / METADATA)


def read_custom_data(path: Path) -> dict[str, str]:
    """``custom_data`` of a bag's metadata.yaml ({} when absent or unreadable)."""
    meta = Path(path) / METADATA
    try:
        info = yaml.safe_load(meta.read_text())["rosbag2_bagfile_information"]
        return {str(k): str(v) for k, v in (info.get("custom_data") or {}).items()}
    except (OSError, yaml.YAMLError, KeyError, TypeError, AttributeError):
        return {}
