"""Repair bags whose writer was killed: rewrite damaged files from their complete chunks."""

from __future__ import annotations

import os
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

from mcap.writer import CompressionType, Writer

from recording.bag_format import (
    ROS_DISTRO,
    BagError,
    DirectFile,
    FileStats,
    read_custom_data,
    write_metadata,
)
from recording.bag_reader import FileReport, mcap_files, read_complete, read_stream, topic_specs


@dataclass
class RecoverReport:
    files: list[FileReport]
    messages: int
    rewritten: list[str]


def repair_file(file: Path) -> tuple[FileReport, FileStats, Counter[str]]:
    """Read one .mcap file; if it has no valid footer, rewrite it from its complete chunks
    (the damaged original is kept as ``*.mcap.damaged``). Returns what was read, the file's
    time range and message count, and the messages per topic."""
    report = FileReport(str(file), complete=False)
    try:
        messages = list(read_complete(file, report))
    except Exception:  # noqa: BLE001 (no footer / summary: fall back to streaming)
        report.messages, report.complete = 0, False
        messages = list(read_stream(file, report))
    stats, counts = FileStats(file.name), Counter()
    for _, channel, message in messages:
        stats.add(message.log_time)
        counts[channel.topic] += 1
    if not report.complete:
        _rewrite(file, messages)
    return report, stats, counts


def _rewrite(file: Path, messages: list) -> None:
    tmp = file.with_suffix(".mcap.tmp")
    tmp.unlink(missing_ok=True)
    stream = DirectFile(tmp)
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
    os.replace(file, file.with_suffix(".mcap.damaged"))
    os.replace(tmp, file)


def recover(path: str | Path) -> RecoverReport:
    """Make a bag whose recorder was killed complete again, in place.

    Every file without a valid footer is rewritten from its complete chunks (the damaged
    original is kept as ``*.mcap.damaged``), and metadata.yaml is rebuilt from all files.
    A bag that is already complete only gets its metadata.yaml checked and rewritten. A bag
    continued by a respawned recorder (several files with gaps between them) is handled file
    by file the same way; its restart record in metadata.yaml is kept.
    """
    bag = Path(path)
    if not bag.is_dir():
        raise BagError(f"bag directory {bag} does not exist")
    files = mcap_files(bag)
    specs = topic_specs(bag)
    reports: list[FileReport] = []
    rewritten: list[str] = []
    stats: list[FileStats] = []
    counts: Counter[str] = Counter()
    for file in files:
        report, stat, file_counts = repair_file(file)
        reports.append(report)
        stats.append(stat)
        counts.update(file_counts)
        if not report.complete:
            rewritten.append(file.name)
    write_metadata(bag, specs, stats, counts, read_custom_data(bag))
    return RecoverReport(reports, sum(r.messages for r in reports), rewritten)
