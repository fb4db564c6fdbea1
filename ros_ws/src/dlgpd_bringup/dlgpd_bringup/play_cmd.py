"""`dlgpd bag play`: publish a bag's raw messages with their recorded QoS and timing."""

from __future__ import annotations

import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from recording.bag_format import TopicSpec
from recording.play import CLOCK_TOPIC, Playback, PlayOptions

PROGRESS_PERIOD = 0.5  # s between progress lines on a terminal (10 s in a log)
ACK_TIMEOUT = 5.0  # s to wait, after the last message, for reliable subscribers to have all


def qos_profile(spec: TopicSpec):
    """The QoS to publish ``spec`` with: what its recorded publishers offered (reliable unless
    all were best effort, transient local only if all were, the deepest history, at least 10)."""
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    profiles = [p for p in spec.offered_qos_profiles if isinstance(p, dict)]
    reliability = {str(p.get("reliability", "")).lower() for p in profiles}
    durability = {str(p.get("durability", "")).lower() for p in profiles}
    depths = [int(p.get("depth") or 0) for p in profiles]
    return QoSProfile(
        depth=max(depths + [10]),
        reliability=ReliabilityPolicy.BEST_EFFORT
        if reliability == {"best_effort"}
        else ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL
        if durability == {"transient_local"}
        else DurabilityPolicy.VOLATILE,
    )


@dataclass
class PlayResult:
    sent: Counter = field(default_factory=Counter)
    skipped_topics: list[str] = field(default_factory=list)
    wall_seconds: float = 0.0
    lateness_ms: list[float] = field(default_factory=list)  # publish time - due time
    interrupted: bool = False
    reports: list = field(default_factory=list)  # per file (last loop): complete or damaged

    def lateness_p95(self) -> float:
        return float(np.percentile(self.lateness_ms, 95)) if self.lateness_ms else 0.0


class _Progress:
    def __init__(self, playback: Playback, stream=sys.stderr) -> None:
        self.playback, self.stream = playback, stream
        self.tty = stream.isatty()
        self.last = 0.0

    def show(self, result: PlayResult, elapsed: float, log_time: int, final: bool = False):
        now = time.monotonic()
        if not final and now - self.last < (PROGRESS_PERIOD if self.tty else 10.0):
            return
        self.last = now
        bag_time = (log_time - self.playback.start_time) / 1e9
        sent = sum(result.sent.values())
        line = (
            f"play: bag time {bag_time:7.2f} / {self.playback.duration:.2f} s, {sent} messages, "
            f"{sent / max(elapsed, 1e-9):7.1f} msg/s"
        )
        if self.tty:
            self.stream.write("\r" + line + ("\n" if final else ""))
        else:
            self.stream.write(line + "\n")
        self.stream.flush()


def play(
    bag: str | Path,
    options: PlayOptions,
    delay: float = 2.0,
    clock_hz: float = 40.0,
    out=sys.stderr,
    wait_for_subscribers: int = 0,
    wait_timeout: float = 60.0,
) -> PlayResult:
    """Publish the bag's messages (raw CDR) at their recorded times scaled by ``options.rate``.

    ``delay``: seconds between creating the publishers and the first message (discovery).
    ``wait_for_subscribers``: before that, wait (at most ``wait_timeout`` s) until every played
    topic has at least that many subscribers, so nothing is published before they listen.
    Ctrl-C (or SIGTERM, raised as KeyboardInterrupt by the CLI) stops it; the result says so.
    """
    import rclpy
    from rclpy.duration import Duration
    from rosgraph_msgs.msg import Clock

    from dlgpd_common.total import TotalNode
    from recording.recorder_node import message_class

    playback = Playback(bag, options)
    for check in playback.damaged:
        print(
            f"play: warning: {Path(check.path).name} is damaged ({check.reason}): its complete "
            f"chunks play, then it stops; `dlgpd bag recover {bag}` rewrites it",
            file=out,
        )
    result = PlayResult()
    context = rclpy.Context()
    rclpy.init(context=context)
    node = TotalNode("bag_player", context=context)
    try:
        publishers = {}
        for topic, spec in playback.topics.items():
            try:
                cls = message_class(spec.msgtype)
            except (ImportError, AttributeError, ValueError) as exc:
                result.skipped_topics.append(topic)
                print(f"play: warning: not playing {topic}: type {spec.msgtype} ({exc})", file=out)
                continue
            publishers[topic] = node.create_publisher(cls, topic, qos_profile(spec))
        if not publishers:
            raise ValueError(f"no topic of {bag} can be published")
        clock_pub = node.create_publisher(Clock, CLOCK_TOPIC, 10) if options.clock else None
        clock_period = 1.0 / clock_hz if clock_hz > 0 else float("inf")
        progress = _Progress(playback, out)
        if wait_for_subscribers:
            deadline = time.monotonic() + wait_timeout
            while any(
                p.get_subscription_count() < wait_for_subscribers for p in publishers.values()
            ):
                if time.monotonic() > deadline:
                    lacking = [
                        t
                        for t, p in publishers.items()
                        if p.get_subscription_count() < wait_for_subscribers
                    ]
                    print(
                        f"play: warning: {lacking} still below {wait_for_subscribers} "
                        f"subscriber(s) after {wait_timeout} s; playing anyway",
                        file=out,
                    )
                    break
                time.sleep(0.05)
        time.sleep(delay)
        start = time.monotonic()
        next_clock = start
        log_time = playback.start_time
        try:
            for offset, topic, message in playback:
                publisher = publishers.get(topic)
                if publisher is None:
                    continue
                due = start + offset
                while True:
                    now = time.monotonic()
                    if clock_pub is not None and now >= next_clock:
                        # bag time now: interpolated back from the next message's time
                        clock_ns = message.log_time - int(max(0.0, due - now) * options.rate * 1e9)
                        msg = Clock()
                        msg.clock.sec, msg.clock.nanosec = divmod(max(clock_ns, 0), 1_000_000_000)
                        clock_pub.publish(msg)
                        next_clock = now + clock_period
                    if now >= due:
                        break
                    time.sleep(min(due - now, next_clock - now if clock_pub else 0.1, 0.1))
                    progress.show(result, time.monotonic() - start, log_time)
                publisher.publish(bytes(message.data))
                result.lateness_ms.append((time.monotonic() - due) * 1e3)
                result.sent[topic] += 1
                log_time = message.log_time
                progress.show(result, time.monotonic() - start, log_time)
        except KeyboardInterrupt:
            result.interrupted = True
        result.wall_seconds = time.monotonic() - start
        result.reports = list(playback.reports)
        # reliable readers still receiving: the last messages must not die with the node
        for publisher in publishers.values():
            if not publisher.wait_for_all_acked(Duration(seconds=ACK_TIMEOUT)):
                print(
                    f"play: warning: {publisher.topic_name}: not every subscriber acknowledged "
                    f"the last messages within {ACK_TIMEOUT} s",
                    file=out,
                )
        progress.show(result, result.wall_seconds, log_time, final=True)
    finally:
        node.destroy_node()
        context.try_shutdown()
    return result


def run_play(args) -> int:
    from dlgpd_bringup.control import prepare_environment
    from recording.play import parse_remaps

    prepare_environment(args.domain_id)
    options = PlayOptions(
        rate=args.rate,
        loop=args.loop,
        topics=tuple(args.topics or ()),
        remap=parse_remaps(args.remap or []),
        start_offset=args.start_offset,
        clock=args.clock is not None,
    )
    result = play(
        args.bag,
        options,
        delay=args.delay,
        clock_hz=args.clock or 0.0,
        wait_for_subscribers=args.wait_for_subscribers,
    )
    for report in result.reports:
        if not report.complete:
            print(
                f"play: {Path(report.path).name} is damaged: played its {report.messages} "
                f"readable messages, then stopped there ({report.error or 'no footer'})",
                file=sys.stderr,
            )
    sent = sum(result.sent.values())
    how = "stopped by Ctrl-C after" if result.interrupted else "played"
    print(
        f"play: {how} {sent} messages on {len(result.sent)} topics in {result.wall_seconds:.2f} s "
        f"(rate {args.rate}; timing error p95 {result.lateness_p95():.2f} ms)"
    )
    return 0
