"""Replay a bag: which messages, in what order, at what wall-clock time (ROS-free core).

`dlgpd bag play` (dlgpd_bringup.play_cmd) publishes what ``Playback`` yields; this module only
reads the bag, filters and renames topics, and schedules messages by their recorded log time,
so it is tested without ROS.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from mcap.reader import make_reader

from recording.bag_format import BagError, BagMessage, TopicSpec
from recording.bag_reader import FileReport, mcap_files, read_messages, topic_specs

CLOCK_TOPIC = "/clock"


def parse_remaps(items: list[str] | tuple[str, ...]) -> dict[str, str]:
    """``["OLD:=NEW", ...]`` -> {"/OLD": "/NEW"} (names made absolute, as the bag stores them)."""
    remaps = {}
    for item in items:
        old, sep, new = item.partition(":=")
        if not sep or not old.strip() or not new.strip():
            raise ValueError(f"--remap needs OLD:=NEW, got {item!r}")
        remaps[absolute(old.strip())] = absolute(new.strip())
    return remaps


def absolute(topic: str) -> str:
    return topic if topic.startswith("/") else "/" + topic


@dataclass(frozen=True)
class PlayOptions:
    rate: float = 1.0
    loop: bool = False
    topics: tuple[str, ...] = ()  # empty: every topic
    remap: dict[str, str] = field(default_factory=dict)
    start_offset: float = 0.0  # seconds of bag time skipped at the start
    clock: bool = False

    def __post_init__(self) -> None:
        if not self.rate > 0:
            raise ValueError(f"--rate must be > 0, got {self.rate}")
        if not self.start_offset >= 0:
            raise ValueError(f"--start-offset must be >= 0 s, got {self.start_offset}")


@dataclass
class FileCheck:
    """One .mcap file before playing: complete (valid footer) or damaged (why)."""

    path: str
    complete: bool
    reason: str = ""


def check_files(bag: str | Path) -> list[FileCheck]:
    """Every file of the bag with whether its summary (footer) is readable."""
    checks = []
    for file in mcap_files(bag):
        try:
            with open(file, "rb") as f:
                if make_reader(f).get_summary() is None:
                    raise BagError("no summary section")
            checks.append(FileCheck(str(file), True))
        except Exception as exc:  # noqa: BLE001 (any unreadable footer: say which and why)
            checks.append(FileCheck(str(file), False, f"{type(exc).__name__}: {exc}"))
    return checks


class Playback:
    """The messages of one bag to publish, with the wall-clock offset of each from the start.

    ``topics``: the played topics and their recorded specs (type, offered QoS), under their
    output (remapped) names. Iterating yields ``(seconds_after_start, output_topic, message)``
    in log-time order: ``(log_time - first) / rate``; with ``loop`` the bag starts again after
    its last message (one frame period later), forever. ``reports`` fills with what reading
    each file found (a damaged file plays up to its damage).
    """

    def __init__(self, bag: str | Path, options: PlayOptions) -> None:
        self.bag = Path(bag)
        self.options = options
        self.checks = check_files(self.bag)
        specs = {s.name: s for s in topic_specs(self.bag)}
        wanted = {absolute(t) for t in options.topics}
        unknown = sorted(wanted - set(specs))
        if unknown:
            raise BagError(
                f"bag {self.bag} has no topic {', '.join(unknown)} (has {sorted(specs)})"
            )
        self.selected = sorted(wanted or set(specs))
        if options.clock and CLOCK_TOPIC in self.selected:
            raise BagError(
                f"bag {self.bag} records {CLOCK_TOPIC} itself; play that (it is the recorded "
                f"sim time) or leave it out with --topics, but not both with --clock"
            )
        self.topics: dict[str, TopicSpec] = {}
        for name in self.selected:
            out = options.remap.get(name, name)
            if out in self.topics:
                raise BagError(f"--remap maps two played topics onto {out}")
            spec = specs[name]
            self.topics[out] = TopicSpec(out, spec.msgtype, spec.offered_qos_profiles)
        self.reports: list[FileReport] = []
        self.first_time, self.last_time = self._time_range()
        if self.first_time is None:
            reasons = "; ".join(
                f"{Path(c.path).name}: {c.reason}" for c in self.checks if c.reason
            )
            raise BagError(
                f"bag {self.bag} has no readable message on the played topics"
                + (
                    f" ({reasons}); `dlgpd bag recover {self.bag}` repairs what it can"
                    if reasons
                    else ""
                )
            )
        self.start_time = self.first_time + int(options.start_offset * 1e9)

    @property
    def damaged(self) -> list[FileCheck]:
        return [c for c in self.checks if not c.complete]

    def _messages(self, reports: list[FileReport] | None = None) -> Iterator[BagMessage]:
        return read_messages(self.bag, set(self.selected), reports)

    def _time_range(self) -> tuple[int | None, int | None]:
        first = last = None
        for message in self._messages():
            first = message.log_time if first is None else min(first, message.log_time)
            last = message.log_time if last is None else max(last, message.log_time)
        return first, last

    @property
    def duration(self) -> float:
        """Seconds of bag time that play (after the start offset), at rate 1."""
        return max(0.0, (self.last_time - self.start_time) / 1e9)

    def __iter__(self) -> Iterator[tuple[float, str, BagMessage]]:
        rate, base = self.options.rate, 0.0
        span = (self.last_time - self.start_time) / 1e9
        while True:
            self.reports = []
            gap = None
            previous = None
            for message in self._messages(self.reports):
                if message.log_time < self.start_time:
                    continue
                if previous is not None and gap is None and message.log_time > previous:
                    gap = (message.log_time - previous) / 1e9
                previous = message.log_time
                offset = base + (message.log_time - self.start_time) / 1e9 / rate
                yield offset, self.options.remap.get(message.topic, message.topic), message
            if not self.options.loop:
                return
            base += (span + (gap or 0.05)) / rate
