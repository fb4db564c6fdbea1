"""rosbag2 MCAP bags: a crash-tolerant split writer and a reader that recovers killed files.

Layout of a bag directory (what ``ros2 bag record -s mcap`` writes, metadata version 9)::

    NAME/metadata.yaml      written on close (and by ``recover``)
    NAME/NAME_0.mcap        one file per split, zstd chunks, ros2msg schemas, cdr messages
    NAME/NAME_1.mcap ...

Crash tolerance: files are opened unbuffered, so every chunk the MCAP writer finishes is in the
operating system's page cache at once. A writer killed with SIGKILL loses only the chunk it
was filling (at most ``chunk_size`` bytes before compression), and ``read_messages`` recovers
all complete chunks of a file without footer; ``recover`` rewrites such a bag into a complete one.
"""

from __future__ import annotations

import os
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import yaml
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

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


@dataclass(frozen=True)
class BagMessage:
    topic: str
    msgtype: str
    log_time: int
    data: bytes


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
class _FileStats:
    path: str
    start: int = 2**63 - 1
    end: int = 0
    count: int = 0

    def add(self, t: int) -> None:
        self.start = min(self.start, t)
        self.end = max(self.end, t)
        self.count += 1


class _DirectFile:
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


class _NoAliasDumper(yaml.SafeDumper):
    def ignore_aliases(self, data) -> bool:
        return True


@dataclass
class _OpenFile:
    stream: _DirectFile
    writer: Writer
    stats: _FileStats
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
    """

    def __init__(
        self,
        path: str | Path,
        topics: list[TopicSpec],
        chunk_size: int = 256 * 1024,
        max_file_bytes: int = 64 * 1024 * 1024,
        max_file_seconds: float = 0.0,
    ) -> None:
        self.path = Path(path)
        if self.path.exists() and any(self.path.iterdir()):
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
        self.files: list[_FileStats] = []
        self.counts: Counter[str] = Counter()
        self._closed = False
        self._open: _OpenFile | None = self._new_file()  # an empty bag is still a valid bag

    # -- writing ----------------------------------------------------------------------------
    def set_offered_qos(self, topic: str, profiles: list[dict]) -> None:
        """Record the publishers' QoS for ``topic``; call before its first message."""
        spec = self.topics[topic]
        self.topics[topic] = TopicSpec(spec.name, spec.msgtype, tuple(profiles))

    def _new_file(self) -> _OpenFile:
        name = f"{self.path.name}_{len(self.files)}.mcap"
        stream = _DirectFile(self.path / name)
        writer = Writer(stream, chunk_size=self.chunk_size, compression=CompressionType.ZSTD)
        writer.start(profile="ros2", library="dlgpd-recording")
        stats = _FileStats(name)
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
            list(spec.offered_qos_profiles), Dumper=_NoAliasDumper, sort_keys=False
        ).strip()
        opened.channels[topic] = opened.writer.register_channel(
            topic,
            "cdr",
            opened.schemas[spec.msgtype],
            {"offered_qos_profiles": qos_text, "topic_type_hash": rihs01},
        )
        return opened.channels[topic]

    def write(self, topic: str, data: bytes, log_time: int | None = None) -> None:
        """Append one serialized message; ``log_time`` in ns (default: wall clock now)."""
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
        self._open.writer.add_message(channel, t, bytes(data), t)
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
        write_metadata(self.path, list(self.topics.values()), self.files, self.counts)

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def write_metadata(
    path: Path, topics: list[TopicSpec], files: list[_FileStats], counts: Counter[str]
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
        "custom_data": None,
        "ros_distro": ROS_DISTRO,
    }
    tmp = path / (METADATA + ".tmp")
    tmp.write_text(
        yaml.dump({"rosbag2_bagfile_information": info}, Dumper=_NoAliasDumper, sort_keys=False)
    )
    os.replace(tmp, path / METADATA)


# -- reading ---------------------------------------------------------------------------------
@dataclass
class FileReport:
    """What reading one .mcap file found."""

    path: str
    complete: bool
    messages: int = 0
    chunks: int = 0
    error: str = ""


def mcap_files(path: str | Path) -> list[Path]:
    """The bag's .mcap files in split order; raises BagError for a missing or empty bag."""
    bag = Path(path)
    if not bag.exists():
        raise BagError(f"bag {bag} does not exist")
    if bag.is_file():
        if bag.suffix != ".mcap":
            raise BagError(f"{bag} is neither a bag directory nor an .mcap file")
        return [bag]
    meta = bag / METADATA
    listed: list[Path] = []
    if meta.is_file():
        try:
            info = yaml.safe_load(meta.read_text())["rosbag2_bagfile_information"]
            listed = [bag / p for p in info.get("relative_file_paths", [])]
        except (yaml.YAMLError, KeyError, TypeError) as exc:
            raise BagError(f"{meta} is not rosbag2 metadata: {exc}") from exc
    found = sorted(bag.glob("*.mcap"), key=_split_index)
    files = listed + [f for f in found if f not in listed]
    files = [f for f in files if f.exists()]
    if not files:
        raise BagError(f"bag {bag} holds no .mcap files")
    return files


def _split_index(p: Path) -> tuple[int, str]:
    tail = p.stem.rsplit("_", 1)[-1]
    return (int(tail) if tail.isdigit() else 1 << 30, p.name)


def _read_complete(path: Path, report: FileReport) -> Iterator[tuple[Schema, Channel, Message]]:
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        if summary is None:
            raise McapError("no summary section")
        report.chunks = len(summary.chunk_indexes)
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            report.messages += 1
            yield schema, channel, message
    report.complete = True


def _read_stream(path: Path, report: FileReport) -> Iterator[tuple[Schema, Channel, Message]]:
    """Yield every message of every complete chunk of a file that may lack its footer."""
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f, skip_magic=False, emit_chunks=False).records:
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Message):
                    channel = channels.get(record.channel_id)
                    if channel is None:
                        continue
                    report.messages += 1
                    yield schemas.get(channel.schema_id), channel, record
        except Exception as exc:  # truncated tail: everything before it has been yielded
            report.error = f"{type(exc).__name__}: {exc}"
            return
    report.complete = not report.error


def read_messages(
    path: str | Path, topics: set[str] | None = None, reports: list[FileReport] | None = None
) -> Iterator[BagMessage]:
    """Yield the bag's messages file by file (log-time order within each file).

    Complete files are read through their index; a file without footer (writer killed) is
    streamed and every complete chunk is recovered. Per-file findings go into ``reports``.
    """
    for file in mcap_files(path):
        report = FileReport(str(file), complete=False)
        if reports is not None:
            reports.append(report)
        try:
            source = list(_read_complete(file, report))
        except Exception:  # noqa: BLE001 (no footer / summary: fall back to streaming)
            report.messages = 0
            report.complete = False
            source = _read_stream(file, report)
        buffered = []
        for schema, channel, message in source:
            if topics is None or channel.topic in topics:
                msgtype = schema.name if schema is not None else ""
                buffered.append(BagMessage(channel.topic, msgtype, message.log_time, message.data))
        buffered.sort(key=lambda m: m.log_time)
        yield from buffered


def topic_specs(path: str | Path) -> list[TopicSpec]:
    """Topics of a bag from its files' channels and schemas (works without metadata.yaml)."""
    specs: dict[str, TopicSpec] = {}
    for file in mcap_files(path):
        report = FileReport(str(file), complete=False)
        try:
            it = _read_complete(file, report)
            for schema, channel, _ in it:
                _add_spec(specs, schema, channel)
        except Exception:  # noqa: BLE001
            for schema, channel, _ in _read_stream(file, report):
                _add_spec(specs, schema, channel)
    meta = Path(path) / METADATA
    if meta.is_file():  # topics declared but never published are listed only there
        try:
            info = yaml.safe_load(meta.read_text())["rosbag2_bagfile_information"]
            for entry in info.get("topics_with_message_count", []):
                t = entry["topic_metadata"]
                specs.setdefault(
                    t["name"],
                    TopicSpec(t["name"], t["type"], tuple(t.get("offered_qos_profiles") or ())),
                )
        except (yaml.YAMLError, KeyError, TypeError):
            pass
    return list(specs.values())


def _add_spec(specs: dict[str, TopicSpec], schema: Schema | None, channel: Channel) -> None:
    if channel.topic in specs or schema is None:
        return
    qos = yaml.safe_load(channel.metadata.get("offered_qos_profiles", "") or "[]") or []
    specs[channel.topic] = TopicSpec(channel.topic, schema.name, tuple(qos))


# -- recovery and summaries ------------------------------------------------------------------
@dataclass
class RecoverReport:
    files: list[FileReport]
    messages: int
    rewritten: list[str]


def recover(path: str | Path) -> RecoverReport:
    """Make a bag whose recorder was killed complete again, in place.

    Every file without a valid footer is rewritten from its complete chunks (the damaged
    original is kept as ``*.mcap.damaged``), and metadata.yaml is rebuilt from all files.
    A bag that is already complete only gets its metadata.yaml checked and rewritten.
    """
    bag = Path(path)
    if not bag.is_dir():
        raise BagError(f"bag directory {bag} does not exist")
    files = mcap_files(bag)
    specs = topic_specs(bag)
    reports: list[FileReport] = []
    rewritten: list[str] = []
    stats: list[_FileStats] = []
    counts: Counter[str] = Counter()
    for file in files:
        report = FileReport(str(file), complete=False)
        reports.append(report)
        try:
            messages = list(_read_complete(file, report))
        except Exception:  # noqa: BLE001
            report.messages, report.complete = 0, False
            messages = list(_read_stream(file, report))
        stat = _FileStats(file.name)
        for _, channel, message in messages:
            stat.add(message.log_time)
            counts[channel.topic] += 1
        stats.append(stat)
        if report.complete:
            continue
        tmp = file.with_suffix(".mcap.tmp")
        tmp.unlink(missing_ok=True)
        stream = _DirectFile(tmp)
        writer = Writer(stream, compression=CompressionType.ZSTD)
        writer.start(profile="ros2", library="dlgpd-recording recover")
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        for schema, channel, message in sorted(messages, key=lambda m: m[2].log_time):
            if channel.id not in channel_ids:
                if schema is None:
                    continue
                if schema.id not in schema_ids:
                    schema_ids[schema.id] = writer.register_schema(
                        schema.name, schema.encoding, schema.data
                    )
                channel_ids[channel.id] = writer.register_channel(
                    channel.topic,
                    channel.message_encoding,
                    schema_ids[schema.id],
                    dict(channel.metadata),
                )
            writer.add_message(
                channel_ids[channel.id],
                message.log_time,
                message.data,
                message.publish_time,
                message.sequence,
            )
        writer.add_metadata("rosbag2", {"serialized_metadata": "", "ros_distro": ROS_DISTRO})
        writer.finish()
        stream.close()
        damaged = file.with_suffix(".mcap.damaged")
        os.replace(file, damaged)
        os.replace(tmp, file)
        rewritten.append(file.name)
    write_metadata(bag, specs, stats, counts)
    return RecoverReport(reports, sum(r.messages for r in reports), rewritten)
