"""Bag playback schedule and bag diff (ROS-free cores of `dlgpd bag play` / `bag diff`)."""

import shutil
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))
from test_bag import IMAGE, image_cdr  # noqa: E402 (the bag tests' message maker)

from recording.bag import BagError, BagWriter, TopicSpec, qos_dict
from recording.diff import diff_topic
from recording.play import Playback, PlayOptions, parse_remaps
from recording.types import typestore

CLOCK = "rosgraph_msgs/msg/Clock"
MS = 1_000_000


def clock_cdr(k: int) -> bytes:
    store = typestore()
    Clock, Time = store.types[CLOCK], store.types["builtin_interfaces/msg/Time"]
    return store.serialize_cdr(Clock(clock=Time(sec=k, nanosec=0)), CLOCK)


def write_bag(path, frames: int = 40, period_ms: int = 50, split_bytes: int = 0, clock=False):
    """Images every ``period_ms`` (and /clock beside each), in several files if asked."""
    topics = [TopicSpec("/camera/image_raw", IMAGE, (qos_dict(),))]
    if clock:
        topics.append(TopicSpec("/clock", CLOCK, (qos_dict(),)))
    with BagWriter(
        path, topics, chunk_size=4096, max_file_bytes=split_bytes or 64 * 1024 * 1024
    ) as writer:
        for k in range(frames):
            writer.write(
                "/camera/image_raw", image_cdr(k), log_time=10_000 * MS + k * period_ms * MS
            )
            if clock:
                writer.write("/clock", clock_cdr(k), log_time=10_000 * MS + k * period_ms * MS)
    return path


def test_schedule_follows_the_recorded_times_scaled_by_the_rate(tmp_path):
    bag = write_bag(tmp_path / "b", split_bytes=6000)
    assert len(list(bag.glob("*.mcap"))) > 2  # a split bag plays as one
    plain = list(Playback(bag, PlayOptions()))
    assert [round(t, 6) for t, _, _ in plain] == [round(0.05 * k, 6) for k in range(40)]
    fast = list(Playback(bag, PlayOptions(rate=2.0)))
    assert fast[-1][0] == pytest.approx(plain[-1][0] / 2)
    late = list(Playback(bag, PlayOptions(start_offset=1.0)))
    assert len(late) == 20 and late[0][0] == 0.0
    assert [m.data for _, _, m in late] == [m.data for _, _, m in plain[20:]]
    remapped = Playback(bag, PlayOptions(remap=parse_remaps(["camera/image_raw:=cam0/image"])))
    assert list(remapped.topics) == ["/cam0/image"]
    assert {topic for _, topic, _ in remapped} == {"/cam0/image"}
    looped = Playback(bag, PlayOptions(loop=True))
    first_110 = [t for (t, _, _), _ in zip(looped, range(110), strict=False)]
    assert first_110[40] == pytest.approx(first_110[39] + 0.05)  # next loop, one period later
    assert first_110[80] == pytest.approx(2 * 40 * 0.05)
    assert all(b > a for a, b in zip(first_110[:-1], first_110[1:], strict=True))


def test_topics_clock_and_bad_options_are_refused_with_reasons(tmp_path):
    bag = write_bag(tmp_path / "b", frames=5, clock=True)
    only = Playback(bag, PlayOptions(topics=("camera/image_raw",), clock=True))
    assert {topic for _, topic, _ in only} == {"/camera/image_raw"}
    with pytest.raises(BagError, match="records /clock itself"):
        Playback(bag, PlayOptions(clock=True))
    with pytest.raises(BagError, match="no topic /nope"):
        Playback(bag, PlayOptions(topics=("nope",)))
    with pytest.raises(ValueError, match="OLD:=NEW"):
        parse_remaps(["camera/image_raw"])
    with pytest.raises(ValueError, match="rate"):
        PlayOptions(rate=0)
    with pytest.raises(BagError, match="two played topics"):
        Playback(bag, PlayOptions(remap={"/clock": "/camera/image_raw"}))
    with pytest.raises(BagError, match="does not exist"):
        Playback(tmp_path / "missing", PlayOptions())


def test_a_truncated_bag_plays_up_to_its_damage_and_garbage_is_refused(tmp_path):
    bag = write_bag(tmp_path / "b", frames=60)
    (file,) = bag.glob("*.mcap")
    data = file.read_bytes()
    file.write_bytes(data[: len(data) // 2])  # the writer killed mid-run: no footer
    playback = Playback(bag, PlayOptions())
    assert [c.complete for c in playback.checks] == [False]
    played = list(playback)
    assert 10 < len(played) < 60
    (report,) = playback.reports
    assert not report.complete and report.messages == len(played)
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "junk_0.mcap").write_bytes(b"not an mcap file at all" * 10)
    with pytest.raises(BagError, match="no readable message.*bag recover"):
        Playback(junk, PlayOptions())


def test_diff_matches_by_stamp_and_reports_the_largest_difference(tmp_path):
    a = write_bag(tmp_path / "a", frames=10)
    b = tmp_path / "b"
    shutil.copytree(a, b)
    same = diff_topic(a, b, "camera/image_raw")
    assert same.matched == 10 and same.same(0.0)
    assert same.max_abs["data"] == 0.0
    store = typestore()
    c = tmp_path / "c"
    with BagWriter(c, [TopicSpec("/camera/image_raw", IMAGE, (qos_dict(),))]) as writer:
        for k in range(1, 11):  # one frame less at the start, one more at the end
            raw = image_cdr(k)
            if k == 5:
                msg = store.deserialize_cdr(raw, IMAGE)
                data = msg.data.copy()
                data[0] = (int(data[0]) + 7) % 256
                header = type(msg.header)(stamp=msg.header.stamp, frame_id="other")
                msg = type(msg)(**{**msg.__dict__, "data": data, "header": header})
                raw = store.serialize_cdr(msg, IMAGE)
            writer.write("/camera/image_raw", raw, log_time=k)
    report = diff_topic(a, c, "/camera/image_raw")
    assert (report.matched, report.only_a, report.only_b) == (9, 1, 1)
    assert report.max_abs["data"] == 7.0 or report.max_abs["data"] == 249.0
    assert report.unequal["header.frame_id"] == 1
    assert not report.same(300.0)
