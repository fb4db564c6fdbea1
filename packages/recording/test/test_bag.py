"""recording core: bag round trips, splits, crash recovery, dataset extraction errors."""

import os
import signal
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from mcap.reader import make_reader
from rosbags.rosbag2 import Reader

from recording.bag import BagError, BagWriter, TopicSpec, qos_dict, read_messages, recover
from recording.dataset import load_episodes
from recording.info import bag_info, format_info
from recording.types import typestore

IMAGE = "sensor_msgs/msg/Image"
STEP = "dlgpd_interfaces/msg/StepInfo"


def image_cdr(k: int, size: int = 16) -> bytes:
    store = typestore()
    Image = store.types[IMAGE]
    Header = store.types["std_msgs/msg/Header"]
    Time = store.types["builtin_interfaces/msg/Time"]
    pixels = np.random.default_rng(k).integers(0, 256, (size, size, 3), dtype=np.uint8)
    msg = Image(
        header=Header(stamp=Time(sec=k // 20, nanosec=(k % 20) * 50_000_000), frame_id="camera"),
        height=size,
        width=size,
        encoding="rgb8",
        is_bigendian=0,
        step=size * 3,
        data=pixels.reshape(-1),
    )
    return store.serialize_cdr(msg, IMAGE)


def test_roundtrip_is_readable_by_rosbags_and_mcap(tmp_path):
    bag = tmp_path / "b"
    topics = [TopicSpec("/camera/image_raw", IMAGE, (qos_dict(),)), TopicSpec("/sim/step", STEP)]
    with BagWriter(bag, topics, chunk_size=8192, max_file_bytes=30_000) as writer:
        for k in range(100):
            writer.write("/camera/image_raw", image_cdr(k), log_time=1_000 + k)
    files = sorted(bag.glob("*.mcap"))
    assert len(files) > 1, "the size limit should have split the bag"
    with Reader(bag) as reader:
        assert reader.message_count == 100
        conn = next(c for c in reader.connections if c.topic == "/camera/image_raw")
        assert conn.ext.offered_qos_profiles[0].depth == 10
        msgs = list(reader.messages())
        assert [t for _, t, _ in msgs] == [1_000 + k for k in range(100)]
        first = typestore().deserialize_cdr(msgs[0][2], IMAGE)
        assert first.encoding == "rgb8"
    total = 0
    for f in files:
        with open(f, "rb") as stream:
            summary = make_reader(stream).get_summary()
            assert summary.statistics.message_count > 0
            assert {s.encoding for s in summary.schemas.values()} == {"ros2msg"}
            assert all(c.compression == "zstd" for c in summary.chunk_indexes)
            total += summary.statistics.message_count
    assert total == 100
    assert [m.log_time for m in read_messages(bag)] == [1_000 + k for k in range(100)]
    info = bag_info(bag)
    assert info["messages"] == 100 and all(f["complete"] for f in info["files"])


WRITER_SCRIPT = textwrap.dedent(
    """
    import sys
    from recording.bag import BagWriter, TopicSpec
    sys.path.insert(0, {test_dir!r})
    from test_bag import image_cdr
    writer = BagWriter({bag!r}, [TopicSpec("/camera/image_raw", "sensor_msgs/msg/Image")],
                       chunk_size={chunk})
    for k in range(100000):
        writer.write("/camera/image_raw", image_cdr(k), log_time=k + 1)
        print(k + 1, flush=True)  # messages handed to the writer so far
    """
)


@pytest.mark.parametrize("kill_after", [37, 555])
def test_sigkill_loses_at_most_the_open_chunk(tmp_path, kill_after):
    bag = tmp_path / "killed"
    chunk = 16 * 1024
    script = WRITER_SCRIPT.format(test_dir=os.path.dirname(__file__), bag=str(bag), chunk=chunk)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    written = 0
    for line in proc.stdout:
        written = int(line)
        if written >= kill_after:
            proc.send_signal(signal.SIGKILL)
            break
    proc.wait()
    for line in proc.stdout:  # lines the child printed before the kill landed
        written = int(line)
    assert not (bag / "metadata.yaml").exists()
    with pytest.raises(Exception):  # noqa: B017 (both libraries refuse a file with no footer)
        Reader(bag).open()
    recovered = [m.log_time for m in read_messages(bag)]
    assert recovered == list(range(1, len(recovered) + 1)), "every complete chunk, in order"
    # the child may have finished one more write than it printed
    lost = written - len(recovered)
    per_message = len(image_cdr(0)) + 31  # MCAP message record overhead
    assert -1 <= lost and lost * per_message <= chunk + per_message, f"lost {lost} messages"
    report = recover(bag)
    assert report.rewritten and report.messages == len(recovered)
    with Reader(bag) as reader:
        assert reader.message_count == len(recovered)
    assert (bag / "killed_0.mcap.damaged").exists()


def test_missing_and_corrupt_bags_give_clear_errors(tmp_path):
    with pytest.raises(BagError, match="does not exist"):
        list(read_messages(tmp_path / "nope"))
    (tmp_path / "empty").mkdir()
    with pytest.raises(BagError, match="holds no .mcap files"):
        list(read_messages(tmp_path / "empty"))
    corrupt = tmp_path / "corrupt"
    corrupt.mkdir()
    (corrupt / "corrupt_0.mcap").write_bytes(b"this is not an mcap file at all" * 10)
    report = []
    assert list(read_messages(corrupt, reports=report)) == []
    assert not report[0].complete and report[0].error
    with pytest.raises(BagError, match="no camera/image_raw topic"):
        load_episodes(corrupt)


def test_dataset_names_the_missing_topic(tmp_path):
    bag = tmp_path / "frames_only"
    with BagWriter(bag, [TopicSpec("/camera/image_raw", IMAGE)]) as writer:
        writer.write("/camera/image_raw", image_cdr(0))
    with pytest.raises(BagError, match="no sim/step topic"):
        load_episodes(bag)


def test_writer_refuses_bad_input(tmp_path):
    with pytest.raises(ValueError, match="unknown message type"):
        BagWriter(tmp_path / "x", [TopicSpec("/a", "nope_msgs/msg/Nope")])
    writer = BagWriter(tmp_path / "y", [TopicSpec("/a", IMAGE)])
    with pytest.raises(KeyError, match="not declared"):
        writer.write("/b", b"")
    writer.close()
    with pytest.raises(FileExistsError):
        BagWriter(tmp_path / "y", [TopicSpec("/a", IMAGE)])


def test_core_imports_no_ros():
    code = (
        "import sys; import recording.bag, recording.dataset, recording.info; "
        "assert 'rclpy' not in sys.modules"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_a_killed_bag_is_continued_in_a_new_split_file(tmp_path):
    """What a respawned recorder does: repair the killed file, keep it, write the next split."""
    bag = tmp_path / "continued"
    chunk = 16 * 1024
    script = WRITER_SCRIPT.format(test_dir=os.path.dirname(__file__), bag=str(bag), chunk=chunk)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    for line in proc.stdout:
        if int(line) >= 200:
            proc.send_signal(signal.SIGKILL)
            break
    proc.wait()
    kept = [m.log_time for m in read_messages(bag)]
    assert kept and not (bag / "metadata.yaml").exists()
    with pytest.raises(FileExistsError):
        BagWriter(bag, [TopicSpec("/camera/image_raw", IMAGE)])
    writer = BagWriter(bag, [TopicSpec("/camera/image_raw", IMAGE)], chunk_size=chunk, append=True)
    assert writer.repaired == ["continued_0.mcap"] and writer.files[-1].path == "continued_1.mcap"
    meta = (bag / "metadata.yaml").read_text()  # on record before anything new is written
    assert "continued_1.mcap" in meta and "dlgpd.continued: '1'" in meta
    new = list(range(10_000, 10_050))
    for t in new:
        writer.write("/camera/image_raw", image_cdr(t), log_time=t)
    writer.close()
    with Reader(bag) as reader:
        assert reader.message_count == len(kept) + len(new)
        assert [c.topic for c in reader.connections] == ["/camera/image_raw"]
    assert [m.log_time for m in read_messages(bag)] == kept + new
    info = bag_info(bag)
    assert info["recorder_restarts"] == 1 and info["repaired_files"] == ["continued_0.mcap"]
    assert [f["path"] for f in info["files"]] == ["continued_0.mcap", "continued_1.mcap"]
    assert info["files"][1]["continued_after_crash"] and info["files"][1]["gap_s"] > 0
    assert recover(bag).rewritten == []  # nothing left to repair; the record survives recover
    assert bag_info(bag)["recorder_restarts"] == 1


def test_publish_times_are_kept_and_default_to_the_log_time(tmp_path):
    """The recorder passes each message's DDS source timestamp as its MCAP publish time (what
    rosbag2 records as the send time); readers get it back, recover keeps it."""
    bag = tmp_path / "sent"
    with BagWriter(bag, [TopicSpec("/camera/image_raw", IMAGE)]) as writer:
        writer.write("/camera/image_raw", image_cdr(0), log_time=5_000, publish_time=4_200)
        writer.write("/camera/image_raw", image_cdr(1), log_time=6_000)
    messages = list(read_messages(bag))
    assert [(m.log_time, m.publish_time) for m in messages] == [(5_000, 4_200), (6_000, 6_000)]
    with Reader(bag) as reader:
        assert reader.message_count == 2


def test_bag_info_tables_the_control_chain_from_the_senders_times(tmp_path):
    """Per frame: /clock tick -> image -> latent -> PlanInfo, by publish time; frames without
    the whole chain are left out; a plan later than one period after its tick is counted."""
    store = typestore()
    Time = store.types["builtin_interfaces/msg/Time"]
    Header = store.types["std_msgs/msg/Header"]
    Clock = store.types["rosgraph_msgs/msg/Clock"]
    Latent = store.types["dlgpd_interfaces/msg/Latent"]
    PlanInfo = store.types["dlgpd_interfaces/msg/PlanInfo"]
    kinds = {
        "/clock": "rosgraph_msgs/msg/Clock",
        "/camera/image_raw": IMAGE,
        "/latent": "dlgpd_interfaces/msg/Latent",
        "/planner/info": "dlgpd_interfaces/msg/PlanInfo",
    }
    ms, period = 1_000_000, 50_000_000
    bag = tmp_path / "chain"
    with BagWriter(bag, [TopicSpec(t, k) for t, k in kinds.items()]) as writer:
        for k in range(20):
            stamp = Time(sec=k // 20, nanosec=(k % 20) * period)
            header = Header(stamp=stamp, frame_id="")
            tick = 10**12 + k * period
            plan_at = 60 * ms if k == 7 else 40 * ms  # frame 7 is answered late
            msgs = [
                ("/clock", Clock(clock=stamp), 0),
                ("/camera/image_raw", None, 2 * ms),
                (
                    "/latent",
                    Latent(header, np.zeros(1, np.float32), np.ones(1, np.float32), "m", 0, k),
                    10 * ms,
                ),
                (
                    "/planner/info",
                    PlanInfo(header, "cem", 0.0, 0.03, "e", np.zeros(1), 1),
                    plan_at,
                ),
            ]
            for topic, msg, after in msgs[: 3 if k == 19 else 4]:  # frame 19: no plan
                data = image_cdr(k) if msg is None else store.serialize_cdr(msg, kinds[topic])
                writer.write(topic, data, log_time=tick + after + ms, publish_time=tick + after)
    latency = bag_info(bag)["latency"]
    assert latency["frames"] == 19 and latency["period_ms"] == 50.0
    links = latency["links_ms"]
    assert links["tick->image"]["p50"] == 2.0 and links["image->latent"]["max"] == 8.0
    assert links["latent->plan"]["p50"] == 30.0 and links["tick->plan"]["max"] == 60.0
    assert latency["plans_after_one_period"] == 1
    assert "tick->plan" in format_info(bag_info(bag))
    with BagWriter(tmp_path / "old", [TopicSpec("/clock", kinds["/clock"])]) as writer:
        writer.write(
            "/clock", store.serialize_cdr(Clock(clock=Time(sec=0, nanosec=0)), kinds["/clock"]), 5
        )
    assert bag_info(tmp_path / "old")["latency"] == {}  # no senders' times: no table
