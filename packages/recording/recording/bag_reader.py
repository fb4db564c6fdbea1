"""Read rosbag2 MCAP bags, including files a killed writer left without a footer."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import yaml
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader

from recording.bag_format import METADATA, BagError, BagMessage, TopicSpec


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


def read_complete(path: Path, report: FileReport) -> Iterator[tuple[Schema, Channel, Message]]:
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


def read_stream(path: Path, report: FileReport) -> Iterator[tuple[Schema, Channel, Message]]:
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
            source = list(read_complete(file, report))
        except Exception:  # noqa: BLE001 (no footer / summary: fall back to streaming)
            report.messages = 0
            report.complete = False
            source = read_stream(file, report)
        buffered = []
        for schema, channel, message in source:
            if topics is None or channel.topic in topics:
                msgtype = schema.name if schema is not None else ""
                buffered.append(
                    BagMessage(
                        channel.topic,
                        msgtype,
                        message.log_time,
                        message.data,
                        message.publish_time,
                    )
                )
        buffered.sort(key=lambda m: m.log_time)
        yield from buffered


def topic_specs(path: str | Path) -> list[TopicSpec]:
    """Topics of a bag from its files' channels and schemas (works without metadata.yaml)."""
    specs: dict[str, TopicSpec] = {}
    for file in mcap_files(path):
        report = FileReport(str(file), complete=False)
        try:
            it = read_complete(file, report)
            for schema, channel, _ in it:
                _add_spec(specs, schema, channel)
        except Exception:  # noqa: BLE001
            for schema, channel, _ in read_stream(file, report):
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
