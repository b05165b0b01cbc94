"""MCAP episode logs: written by our recorder, read by us and by an independent decoder."""

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from wire_helpers import camera, frame, free_endpoint, imu, vio, wait_for

from cropnav.robot_agent.driver import Command
from cropnav.robot_agent.wire import (
    TOPICS,
    Bus,
    BusRecorder,
    EpisodeMetadata,
    LogError,
    LogReader,
    Recorder,
    drive_message,
    imu_message,
    plan_message,
    reading_messages,
)


def _episode(path: Path, seconds: float = 3.0) -> Path:
    meta = EpisodeMetadata(mode="collect", world_seed=7)
    cam = camera()
    with Recorder(path, metadata=meta, chunk_size=256 * 1024) as rec:
        for i in range(int(seconds * 100)):
            t = 10.0 + i * 0.01
            rec.write(TOPICS.IMU, imu_message(imu(t)), log_time=t)
            if i % 10 == 0:
                for topic, msg in reading_messages([frame(t), vio(t)], cam):
                    rec.write(topic, msg, log_time=t)
                rec.write(TOPICS.CMD_APPLIED, drive_message(Command(speed=1.0, steering=0.1), t), log_time=t)
    return path


def _plan():
    k, h = 4, 10
    pos = np.cumsum(np.full((k, h, 3), 0.1, np.float32), axis=1)
    return plan_message(
        t=11.0,
        model="crop_lstm",
        dt=0.3,
        positions=pos,
        orientations=np.zeros((k, h, 3)),
        bumpiness=np.ones((k, h)),
        commands=np.ones((k, h, 2)),
        cost_names=["goal", "bumpy", "ori", "z"],
        costs=np.arange(16, dtype=np.float32).reshape(4, 4),
        chosen=2,
        goal=(5.0, 1.0, 0.0),
        latency=0.05,
    )


def test_independent_decoder_reads_every_field(tmp_path):
    path = tmp_path / "ep.mcap"
    cam = camera()
    f, s, p = frame(), imu(), vio()
    with Recorder(path, metadata=EpisodeMetadata(mode="teleop", world_seed=3)) as rec:
        for topic, msg in reading_messages([f, s, p], cam):
            rec.write(topic, msg, log_time=1.5)
        rec.write(TOPICS.PLAN, _plan(), log_time=1.6)
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        decoded = {ch.topic: (schema, m) for schema, ch, _, m in reader.iter_decoded_messages()}
    assert set(decoded) == {"/raicart/" + t.name for t in (*TOPICS.sensors(), TOPICS.PLAN)}
    schema, m = decoded["/raicart/imu"]
    assert schema.encoding == "ros2msg" and schema.name == "sensor_msgs/msg/Imu"
    assert (m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z) == (0.1, -0.2, 9.81)
    assert m.angular_velocity.z == -0.3 and m.header.frame_id == "base_link"
    assert m.header.stamp.sec == 1 and m.header.stamp.nanosec == 510_000_000
    _, o = decoded["/raicart/odom"]
    assert o.child_frame_id == "base_link" and o.header.frame_id == "odom"
    assert (o.pose.pose.position.x, o.pose.pose.position.y) == (1.0, 2.0)
    assert o.pose.pose.orientation.z == pytest.approx(np.sin(0.25))
    assert o.twist.twist.linear.x == 1.2 and o.twist.twist.angular.z == 0.4
    _, info = decoded["/raicart/camera/camera_info"]
    assert (info.width, info.height) == (336, 188) and list(info.k) == list(cam.K.reshape(-1))
    _, depth = decoded["/raicart/camera/depth/image"]
    assert depth.encoding == "16UC1" and depth.step == 672 and len(depth.data) == 336 * 188 * 2
    mm = np.frombuffer(bytes(depth.data), "<u2").reshape(188, 336)
    assert np.abs(mm / 1000.0 - f.depth).max() < 0.0006
    _, color = decoded["/raicart/camera/color/compressed"]
    assert color.format == "jpeg" and bytes(color.data[:2]) == b"\xff\xd8"
    _, tf = decoded["/raicart/tf_static"]
    assert tf.transforms[0].child_frame_id == cam.frame_id
    assert tf.transforms[0].transform.translation.z == pytest.approx(0.45)
    _, plan = decoded["/raicart/plan"]
    assert plan.num_samples == 4 and plan.horizon == 10 and plan.chosen == 2
    assert list(plan.cost_names) == ["goal", "bumpy", "ori", "z"]
    assert np.allclose(plan.total_cost, [6, 22, 38, 54]) and plan.goal.x == 5.0


def test_reader_metadata_time_order_and_seek(tmp_path):
    path = _episode(tmp_path / "ep.mcap")
    r = LogReader(path)
    assert not r.truncated
    assert r.metadata.mode == "collect" and r.metadata.world_seed == 7 and r.metadata.robot == "raicart"
    assert r.metadata.software_version
    assert r.end_metadata["messages"] == str(r.message_count)
    assert r.start_time == pytest.approx(10.0) and r.duration == pytest.approx(2.99)
    assert r.topics["/raicart/imu"] == "sensor_msgs/msg/Imu"
    times = [m.log_time for m in r.messages()]
    assert times == sorted(times) and len(times) == r.message_count
    later = list(r.seek(12.0, topics=["raicart/imu"]))
    assert len(later) == 100 and later[0].log_time == pytest.approx(12.0)
    assert later[0].decode().header.stamp.sec == 12


def test_killed_recorder_leaves_a_file_readable_to_its_last_chunk(tmp_path):
    path = tmp_path / "killed.mcap"
    script = textwrap.dedent(
        f"""
        import sys, time
        sys.path.insert(0, {str(Path(__file__).parent)!r})
        from robot_agent.wire import Recorder, EpisodeMetadata, TOPICS, imu_message
        from wire_helpers import imu
        rec = Recorder({str(path)!r}, metadata=EpisodeMetadata(mode="collect"), flush_interval=0.5)
        i = 0
        while True:
            t = i * 0.01
            rec.write(TOPICS.IMU, imu_message(imu(t)), log_time=t)
            i += 1
            if i == 300:
                print("written", flush=True)
            time.sleep(0.0005)
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "written"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    r = LogReader(path)
    assert r.truncated
    msgs = list(r.messages())
    assert len(msgs) >= 200  # at least the chunks closed every 0.5 s of log time
    assert all(m.decode().linear_acceleration.z == 9.81 for m in msgs)
    assert r.metadata.mode == "collect"


def test_truncated_copy_reads_up_to_the_damage(tmp_path):
    path = _episode(tmp_path / "ep.mcap")
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    full = LogReader(path).message_count
    r = LogReader(cut)
    assert r.truncated and r.damage
    n = sum(1 for _ in r.messages())
    assert 0 < n < full


@pytest.mark.parametrize("content", [b"", b"not an mcap file at all", b"\x89MCAP0\r\n" + b"\x00" * 10])
def test_corrupt_file_is_a_clear_error(tmp_path, content):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(content)
    with pytest.raises(LogError, match="bad.mcap"):
        LogReader(bad)


def test_bus_recorder_records_live_topics(tmp_path):
    endpoint = free_endpoint()
    path = tmp_path / "live.mcap"
    with Bus(listen=[endpoint]) as agent, Bus(connect=[endpoint]) as tool:
        time.sleep(0.3)
        rec = BusRecorder(tool, path, topics=[TOPICS.IMU, TOPICS.CMD_APPLIED], metadata=EpisodeMetadata(mode="teleop"))
        time.sleep(0.3)
        imu_pub, cmd_pub = agent.publisher(TOPICS.IMU), agent.publisher(TOPICS.CMD_APPLIED)
        for i in range(50):
            imu_pub.put(imu_message(imu(i * 0.01)))
            if i % 10 == 0:
                cmd_pub.put(drive_message(Command(speed=0.5, steering=-0.1), i * 0.01))
        assert wait_for(lambda: rec.recorder.messages == 55)
        rec.close(ended_by="operator")
    r = LogReader(path)
    assert r.message_count == 55 and r.end_metadata["ended_by"] == "operator"
    cmds = [m.decode() for m in r.messages(topics=["/raicart/cmd/applied"])]
    assert len(cmds) == 5 and cmds[0].drive.speed == 0.5


# --- rosbag2-ready logs (issue 16 item 4) -------------------------------------------------


def _recorded_folder(tmp_path, *, epoch=1_700_000_000.0, seconds=2.0):
    """A lockstep agent on the fake car recording one episode, stamps from ``epoch``."""
    from fake_driver import FakeDriver

    from cropnav.robot_agent.agent import Agent, AgentConfig
    from cropnav.robot_agent.wire import teleop_message

    driver = FakeDriver()
    agent = Agent(driver, config=AgentConfig(record_dir=tmp_path, stamp_epoch=epoch, write_index=True))
    assert agent.set_mode("teleop", client="op").ok and agent.start_recording("bag").ok
    for seq in range(1, int(seconds / agent.config.dt) + 1):  # driven, so that the VIO pose moves
        agent.offer_teleop(teleop_message(seq=seq, client="op", speed=1.0, steering=0.2, t=driver.time))
        agent.step()
    assert agent.stop_recording().ok
    agent.close()
    return Path(agent.episodes[0].file)


def test_channels_carry_rosbag2_qos_and_type_hashes(tmp_path):
    from rosbags.interfaces import QosDurability, QosReliability
    from rosbags.rosbag2.metadata import parse_qos
    from rosbags.typesys import Stores, get_typestore

    path = tmp_path / "ep.mcap"
    with Recorder(path, metadata=EpisodeMetadata(mode="teleop")) as rec:
        for topic, msg in reading_messages([frame(), imu(), vio()], camera()):
            rec.write(topic, msg, log_time=1.5)
    jazzy = get_typestore(Stores.ROS2_JAZZY)  # an independent typestore: the released definitions
    with open(path, "rb") as fh:
        channels = {ch.topic: ch for ch in make_reader(fh).get_summary().channels.values()}
    assert set(channels) == {"/raicart/" + t.name for t in TOPICS.sensors()}
    for topic in TOPICS.sensors():
        ch = channels["/raicart/" + topic.name]
        (qos,) = parse_qos(ch.metadata["offered_qos_profiles"])  # rosbags' own parser of rosbag2's YAML
        assert qos.reliability == QosReliability.RELIABLE
        want = QosDurability.TRANSIENT_LOCAL if topic is TOPICS.TF_STATIC else QosDurability.VOLATILE
        assert qos.durability == want and qos.depth == (1 if topic is TOPICS.TF_STATIC else 10)
        assert ch.metadata["topic_type_hash"] == jazzy.hash_rihs01(topic.typename)
        assert ch.metadata["topic_type_hash"].startswith("RIHS01_")


def test_agent_log_has_tf_from_the_vio_and_stamps_from_the_runs_start(tmp_path):
    epoch = 1_700_000_000.0
    path = _recorded_folder(tmp_path, epoch=epoch)
    r = LogReader(path)
    assert r.topics["/raicart/tf"] == "tf2_msgs/msg/TFMessage"
    odom = [m.decode() for m in r.messages(topics=["/raicart/odom"])]
    tf = [m.decode() for m in r.messages(topics=["/raicart/tf"])]
    assert len(tf) == len(odom) > 30  # one transform per VIO pose (30 Hz)
    for o, t in zip(odom, tf, strict=True):
        (tr,) = t.transforms
        assert (tr.header.frame_id, tr.child_frame_id) == ("odom", "base_link")
        assert (tr.header.stamp.sec, tr.header.stamp.nanosec) == (o.header.stamp.sec, o.header.stamp.nanosec)
        p = o.pose.pose.position
        assert (tr.transform.translation.x, tr.transform.translation.y) == (p.x, p.y)
        assert tr.transform.rotation.w == o.pose.pose.orientation.w
    assert odom[-1].pose.pose.position.x > 0  # the car moved: a real pose, not the identity
    # header stamps and log times start at the run's start, not in 1970, and the file says the offset
    assert epoch <= odom[0].header.stamp.sec <= epoch + 5 and epoch <= r.start_time <= epoch + 5
    assert float(r.end_metadata["stamp_epoch_s"]) == epoch


def test_recording_folder_is_a_rosbag2_bag_rosbags_opens(tmp_path):
    from rosbags.interfaces import QosDurability
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    from cropnav.robot_agent.wire import typestore

    path = _recorded_folder(tmp_path)
    import yaml

    info = yaml.safe_load((tmp_path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["relative_file_paths"] == [path.name] and info["version"] == 9
    ours = LogReader(path)
    with Reader(tmp_path) as bag:
        assert bag.duration == ours._end_ns - ours._start_ns + 1  # rosbags' end is exclusive
        assert bag.message_count == ours.message_count
        assert bag.start_time == ours._start_ns and bag.end_time == ours._end_ns + 1  # rosbags' end is exclusive
        by_topic = {c.topic: c for c in bag.connections}
        assert set(by_topic) == set(ours.topics)
        for name, c in by_topic.items():
            assert c.msgtype == ours.topics[name] and c.msgcount == len(ours.index[name])
        (static_qos,) = by_topic["/raicart/tf_static"].ext.offered_qos_profiles
        assert static_qos.durability == QosDurability.TRANSIENT_LOCAL and static_qos.depth == 1
        jazzy = get_typestore(Stores.ROS2_JAZZY)
        assert by_topic["/raicart/imu"].digest == jazzy.hash_rihs01("sensor_msgs/msg/Imu")
        # every message decodes with rosbags (our .msg types registered for the cropnav ones)
        store = typestore()
        counts: dict[str, int] = {}
        for conn, _, raw in bag.messages():
            msg = store.deserialize_cdr(raw, conn.msgtype)
            if hasattr(msg, "header") and not conn.topic.endswith("/cmd/teleop"):  # teleop: the sender's stamp
                assert msg.header.stamp.sec >= 1_700_000_000
            counts[conn.topic] = counts.get(conn.topic, 0) + 1
        assert counts == {name: len(ti) for name, ti in ours.index.items()}
