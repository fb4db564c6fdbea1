"""A crash-tolerant split writer for rosbag2 MCAP bags (layout: ``recording.bag_format``).

Files are opened unbuffered, so every chunk the MCAP writer finishes is in the operating
system's page cache at once: a writer killed with SIGKILL loses only the chunk it was filling
(at most ``chunk_size`` bytes before compression). With ``append=True`` a writer continues a
bag that a killed writer left behind: damaged files are repaired first (``recording.recover``),
new messages go to the next split file, and metadata.yaml lists every file.
"""

from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import yaml
from mcap.writer import CompressionType, Writer

from recording.bag_format import (
    ROS_DISTRO,
    BagError,
    DirectFile,
    FileStats,
    NoAliasDumper,
    TopicSpec,
    read_custom_data,
    write_metadata,
)
from recording.bag_reader import mcap_files
from recording.recover import repair_file
from recording.types import typestore


@dataclass
class _OpenFile:
    stream: DirectFile
    writer: Writer
    stats: FileStats
    channels: dict[str, int] = field(default_factory=dict)
    schemas: dict[str, int] = field(default_factory=dict)


class BagWriter:
    """Write raw CDR messages into a split rosbag2 MCAP bag.

    Args:
        path: bag directory to create (must not exist, or be empty).
        topics: the topics that will be written.
        chunk_size: uncompressed bytes per MCAP chunk; the most a SIGKILL can lose.
        max_file_bytes: start a new file (split) when the current one exceeds this size.
        max_file_seconds: start a new file after this many seconds of log time (0 = never).
        append: continue an existing bag (what a respawned recorder does): its files are
            repaired where damaged and kept, new messages go to the next split file, and
            metadata.yaml lists every file and records the continuation in ``custom_data``
            (``dlgpd.continued``: how often, ``dlgpd.repaired``: files rewritten,
            ``dlgpd.gaps_before``: the first file of each continuation).
    """

    def __init__(
        self,
        path: str | Path,
        topics: list[TopicSpec],
        chunk_size: int = 256 * 1024,
        max_file_bytes: int = 64 * 1024 * 1024,
        max_file_seconds: float = 0.0,
        append: bool = False,
    ) -> None:
        self.path = Path(path)
        existing = self.path.is_dir() and any(self.path.iterdir())
        if existing and not append:
            raise FileExistsError(f"bag directory {self.path} exists and is not empty")
        if chunk_size < 1024:
            raise ValueError(f"chunk_size must be >= 1024 bytes, got {chunk_size}")
        self.path.mkdir(parents=True, exist_ok=True)
        self.topics = {t.name: t for t in topics}
        if len(self.topics) != len(topics):
            raise ValueError("each topic may be listed once")
        store = typestore()
        self._msgdefs = {}
        for t in topics:
            if t.msgtype not in store.fielddefs:
                raise ValueError(f"unknown message type {t.msgtype!r} for topic {t.name}")
            text, _ = store.generate_msgdef(t.msgtype, ros_version=2)
            self._msgdefs[t.msgtype] = (text, store.hash_rihs01(t.msgtype))
        self.chunk_size = chunk_size
        self.max_file_bytes = max_file_bytes
        self.max_file_ns = int(max_file_seconds * 1e9)
        self.files: list[FileStats] = []
        self.counts: Counter[str] = Counter()
        self.custom_data: dict[str, str] = {}
        self.repaired: list[str] = []
        self._closed = False
        if existing:
            self._continue_existing()
        self._open: _OpenFile | None = self._new_file()  # an empty bag is still a valid bag
        if existing:  # the continuation is on record even if this writer is killed too
            write_metadata(
                self.path, list(self.topics.values()), self.files, self.counts, self.custom_data
            )

    def _continue_existing(self) -> None:
        try:
            files = mcap_files(self.path)
        except BagError:
            files = []  # a directory with no .mcap yet: start at file 0
        for file in files:
            _, stats, counts = repair_file(file)
            self.files.append(stats)
            self.counts.update(counts)
        custom = read_custom_data(self.path)
        self.repaired = [f.name for f in files if (self.path / f"{f.stem}.mcap.damaged").exists()]
        gaps = [g for g in custom.get("dlgpd.gaps_before", "").split(",") if g]
        custom["dlgpd.continued"] = str(int(custom.get("dlgpd.continued", "0")) + 1)
        custom["dlgpd.repaired"] = ",".join(self.repaired)
        custom["dlgpd.gaps_before"] = ",".join(gaps + [self._file_name(len(self.files))])
        self.custom_data = custom

    def _file_name(self, index: int) -> str:
        return f"{self.path.name}_{index}.mcap"

    # -- writing ----------------------------------------------------------------------------
    def set_offered_qos(self, topic: str, profiles: list[dict]) -> None:
        """Record the publishers' QoS for ``topic``; call before its first message."""
        spec = self.topics[topic]
        self.topics[topic] = TopicSpec(spec.name, spec.msgtype, tuple(profiles))

    def _new_file(self) -> _OpenFile:
        name = self._file_name(len(self.files))
        stream = DirectFile(self.path / name)
        writer = Writer(stream, chunk_size=self.chunk_size, compression=CompressionType.ZSTD)
        writer.start(profile="ros2", library="dlgpd-recording")
        stats = FileStats(name)
        self.files.append(stats)
        return _OpenFile(stream, writer, stats)

    def _channel(self, opened: _OpenFile, topic: str) -> int:
        """Channel id of ``topic`` in the open file, registering schema and channel once."""
        if topic in opened.channels:
            return opened.channels[topic]
        spec = self.topics[topic]
        text, rihs01 = self._msgdefs[spec.msgtype]
        if spec.msgtype not in opened.schemas:
            opened.schemas[spec.msgtype] = opened.writer.register_schema(
                spec.msgtype, "ros2msg", text.encode()
            )
        qos_text = yaml.dump(
            list(spec.offered_qos_profiles), Dumper=NoAliasDumper, sort_keys=False
        ).strip()
        opened.channels[topic] = opened.writer.register_channel(
            topic,
            "cdr",
            opened.schemas[spec.msgtype],
            {"offered_qos_profiles": qos_text, "topic_type_hash": rihs01},
        )
        return opened.channels[topic]

    def write(
        self,
        topic: str,
        data: bytes,
        log_time: int | None = None,
        publish_time: int | None = None,
    ) -> None:
        """Append one serialized message; ``log_time`` (received) and ``publish_time`` (sent,
        the DDS source timestamp) in ns, system clock (defaults: now, and the log time)."""
        if self._closed:
            raise BagError(f"bag {self.path} is closed")
        if topic not in self.topics:
            raise KeyError(f"topic {topic} was not declared for bag {self.path}")
        t = time.time_ns() if log_time is None else int(log_time)
        if self._open is not None and self._should_split(t):
            self._close_file()
        if self._open is None:
            self._open = self._new_file()
        channel = self._channel(self._open, topic)
        sent = t if publish_time is None else int(publish_time)
        self._open.writer.add_message(channel, t, bytes(data), sent)
        self._open.stats.add(t)
        self.counts[topic] += 1

    def _should_split(self, t: int) -> bool:
        opened = self._open
        assert opened is not None
        if opened.stream.tell() >= self.max_file_bytes:
            return True
        return bool(
            self.max_file_ns and opened.stats.count and t - opened.stats.start >= self.max_file_ns
        )

    def _close_file(self) -> None:
        opened, self._open = self._open, None
        if opened is None:
            return
        opened.writer.add_metadata(
            "rosbag2", {"serialized_metadata": "", "ros_distro": ROS_DISTRO}
        )
        opened.writer.finish()
        opened.stream.close()

    def close(self) -> None:
        """Finish the open file and write metadata.yaml."""
        if self._closed:
            return
        self._close_file()
        self._closed = True
        write_metadata(
            self.path, list(self.topics.values()), self.files, self.counts, self.custom_data
        )

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
