"""The recorder: schemas, the writer thread and its chunk flushing, and a real lockstep run.

The run: ``bsr-launch sim`` (five node processes) with two recorder processes and a live test
client on one leased domain. The independent reader is ``rosbags`` (its own MCAP reader, its
own parser of the stored ``ros2msg`` schemas and its own CDR decoder), checked against the
messages the client received over DDS; one recorder is SIGKILLed mid-run.
"""

from __future__ import annotations

import array
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("rclpy")
pytest.importorskip("mcap_ros2")
pytest.importorskip("rosbags")

import rosproc  # noqa: E402
from rclpy.serialization import deserialize_message, serialize_message  # noqa: E402

from bsr_model.config import ConfigError  # noqa: E402
from bsr_ros.procs import DomainLease, ProcessGroup, ros_env  # noqa: E402
from bsr_ros.recorder import (  # noqa: E402
    SUITE_TOPICS,
    McapBagWriter,
    RecorderSettings,
    RecordingError,
    message_definition,
    read_recording,
    repair_recording,
    type_name_of,
)

ros_domain = rosproc.ros_domain
node_procs = rosproc.node_procs
RosTestClient = rosproc.RosTestClient

REPO = Path(__file__).resolve().parents[1]
NS = "/bsr"

#: ``bsr-launch sim`` with ``sim.start_observers`` raised to argv[1]: the lockstep simulator
#: steps only once that many ``sim/ground_truth`` subscribers (the launcher's monitor plus this
#: test's recorders and client) are matched, so none of them misses the start. This stands in
#: for the launcher's ``--record`` wiring, which counts its recorder the same way.
LAUNCH_SHIM = """
import sys
import bsr_ros.launcher as launcher
observers = int(sys.argv[1])
plain = launcher._overrides_yaml
def with_observers(per_node):
    per_node = dict(per_node)
    per_node["simulator"] = {**per_node["simulator"], "sim.start_observers": observers}
    return plain(per_node)
launcher._overrides_yaml = with_observers
sys.exit(launcher.main(sys.argv[2:]))
"""


# ----------------------------------------------------------------------------- helpers
def _as_array(v: Any) -> np.ndarray:
    if isinstance(v, (bytes, bytearray)):
        return np.frombuffer(v, dtype=np.uint8)
    return np.asarray(v)


def _assert_same(live: Any, other: Any, path: str = "msg") -> None:
    """Field-by-field equality of an rclpy message and a decoded one (rosbags / mcap_ros2)."""
    if hasattr(live, "get_fields_and_field_types"):
        for name in live.get_fields_and_field_types():
            _assert_same(getattr(live, name), getattr(other, name), f"{path}.{name}")
    elif isinstance(live, bytes) and len(live) == 1:  # a 'byte' field
        got = other[0] if isinstance(other, (bytes, bytearray)) else int(other)
        assert live[0] == got, path
    elif isinstance(live, (array.array, np.ndarray, bytes)):
        np.testing.assert_array_equal(_as_array(live), _as_array(other), err_msg=path)
    elif isinstance(live, list):
        assert len(live) == len(other), path
        for i, (a, b) in enumerate(zip(live, other, strict=True)):
            _assert_same(a, b, f"{path}[{i}]")
    else:
        assert live == other, f"{path}: {live!r} != {other!r}"


def _same(live: Any, other: Any) -> bool:
    try:
        _assert_same(live, other)
    except AssertionError:
        return False
    return True


def _msg_class(type_name: str) -> type:
    import importlib

    pkg, _, name = type_name.split("/")
    return getattr(importlib.import_module(f"{pkg}.msg"), name)


def _sample_messages() -> list[Any]:
    """One message per recorded type with non-default values in most fields."""
    from builtin_interfaces.msg import Duration, Time
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from geometry_msgs.msg import (
        PoseStamped,
        PoseWithCovarianceStamped,
        Transform,
        Twist,
        WrenchStamped,
    )
    from nav_msgs.msg import Odometry, Path
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import CameraInfo, Image, Imu, JointState
    from std_msgs.msg import MultiArrayDimension, UInt16MultiArray
    from trajectory_msgs.msg import MultiDOFJointTrajectory, MultiDOFJointTrajectoryPoint

    t = Time(sec=12, nanosec=345)
    odom = Odometry(child_frame_id="base_link")
    odom.header.stamp, odom.header.frame_id = t, "pool"
    odom.pose.pose.position.x, odom.pose.pose.orientation.z = 1.25, 0.5
    odom.pose.covariance = [float(i) for i in range(36)]
    odom.twist.twist.angular.z = -0.3
    path = Path()
    path.header.frame_id = "pool"
    path.poses = [PoseStamped(), PoseStamped()]
    path.poses[1].pose.position.y = 2.0
    w = WrenchStamped()
    w.header.stamp = t
    w.wrench.force.x, w.wrench.torque.z = 0.75, -0.0125
    js = JointState(name=["thruster_1", "thruster_2"], effort=[0.5, -1.5])
    js.header.stamp = t
    pwm = UInt16MultiArray(data=[1500, 1620, 1380, 1500])
    pwm.layout.dim = [MultiArrayDimension(label="thrusters", size=4, stride=4)]
    imu = Imu()
    imu.orientation.w, imu.angular_velocity.z = 1.0, 0.1
    imu.orientation_covariance = [0.1] * 9
    img = Image(height=2, width=3, encoding="mono8", step=3, data=bytes(range(6)))
    info = CameraInfo(height=500, width=740, distortion_model="plumb_bob",
                      d=[0.1, -0.2, 0.0, 0.0, 0.01])
    info.k = [float(v) for v in range(9)]
    fix = PoseWithCovarianceStamped()
    fix.pose.pose.position.x = 3.0
    st = DiagnosticStatus(name="/bsr/controller", message="tracking", hardware_id="x",
                          values=[KeyValue(key="stamp_ns", value="5")])
    st.level = bytes([1])
    diag = DiagnosticArray(status=[st])
    traj = MultiDOFJointTrajectory(joint_names=["base_link"])
    for k in range(2):
        tr = Transform()
        tr.translation.x = 0.1 * k
        traj.points.append(MultiDOFJointTrajectoryPoint(
            transforms=[tr], velocities=[Twist()], accelerations=[Twist()],
            time_from_start=Duration(sec=k, nanosec=7)))
    clock = Clock(clock=t)
    return [traj, path, odom, w, js, pwm, imu, img, info, fix, diag, clock]


# ----------------------------------------------------------------------------- schemas
@pytest.mark.parametrize("use_files", [True, False], ids=["msg files", "from field lists"])
def test_schema_text_decodes_what_rclpy_serializes(use_files):
    from mcap.records import Schema
    from mcap_ros2.decoder import DecoderFactory

    msgs = _sample_messages()
    assert {type_name_of(type(m)) for m in msgs} == {t.type_name for t in SUITE_TOPICS}
    for i, msg in enumerate(msgs):
        name = type_name_of(type(msg))
        text = message_definition(type(msg), use_files=use_files)
        # the installed .msg files carry their comments; the field-list texts have none
        assert ("#" in text) == use_files, name
        dec = DecoderFactory().decoder_for("cdr", Schema(id=i + 1, name=name, encoding="ros2msg",
                                                          data=text.encode()))
        _assert_same(msg, dec(serialize_message(msg)), name)


def test_dependencies_follow_the_rosbag2_layout():
    from nav_msgs.msg import Odometry

    text = message_definition(Odometry)
    blocks = text.split("=" * 80 + "\n")
    heads = [b.splitlines()[0] for b in blocks[1:]]
    # every nested type once, each block headed "MSG: pkg/Type"
    assert len(heads) == len(set(heads))
    assert {"MSG: std_msgs/Header", "MSG: builtin_interfaces/Time",
            "MSG: geometry_msgs/PoseWithCovariance", "MSG: geometry_msgs/Quaternion",
            "MSG: geometry_msgs/Vector3"} <= set(heads)


# ----------------------------------------------------------------------------- writer
def _writer(tmp_path: Path, **kw: Any) -> tuple[McapBagWriter, dict[str, int]]:
    from nav_msgs.msg import Odometry
    from std_msgs.msg import String

    s = RecorderSettings(path=str(tmp_path / "bag"), fsync=False, **kw)
    w = McapBagWriter(tmp_path / "bag", s, metadata={"label": "unit"})
    ids = {"/bsr/odom": w.add_topic("/bsr/odom", "nav_msgs/msg/Odometry",
                                    message_definition(Odometry)),
           "/chatter": w.add_topic("/chatter", "std_msgs/msg/String",
                                   message_definition(String))}
    return w, ids


def test_chunks_reach_the_file_within_the_flush_period_without_closing(tmp_path):
    from std_msgs.msg import String

    w, ids = _writer(tmp_path, flush_period_s=0.1)
    w.start()
    sent = [String(data=f"m{i}") for i in range(10)]
    t0 = time.monotonic()
    for i, m in enumerate(sent):
        assert w.put(ids["/chatter"], 1000 + i, 2000 + i, serialize_message(m))
    snap = tmp_path / "snap.mcap"
    deadline = t0 + 2.0
    while True:  # what a SIGKILL now would leave: the file as it is on disk
        shutil.copy(w.file, snap)
        got = read_recording(snap, decode=None)
        if len(got.messages) == 10 or time.monotonic() > deadline:
            break
        time.sleep(0.01)
    visible_after = time.monotonic() - t0
    assert not got.complete and len(got.messages) == 10
    assert visible_after < 0.1 + 0.3, visible_after
    assert [m.message.data for m in got.messages] == [m.data for m in sent]
    assert [m.log_time_ns for m in got.messages] == list(range(1000, 1010))
    assert [m.publish_time_ns for m in got.messages] == list(range(2000, 2010))
    assert got.metadata["bsr_run"] == {"label": "unit"}
    w.close()
    done = read_recording(w.file)
    assert done.complete and len(done.messages) == 10
    # metadata.yaml matches, and rosbags reads the directory
    from rosbags.highlevel import AnyReader

    with AnyReader([tmp_path / "bag"]) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
        data = [reader.deserialize(raw, c.msgtype).data for c, _, raw in reader.messages()]
    assert counts == {"/bsr/odom": 0, "/chatter": 10}
    assert data == [m.data for m in sent]


def test_a_full_queue_drops_and_counts_instead_of_blocking(tmp_path):
    w, ids = _writer(tmp_path, max_queue_mb=1.0)
    w.start()
    t0 = time.monotonic()
    assert not w.put(ids["/chatter"], 1, 1, b"\0" * 1_100_000)
    assert time.monotonic() - t0 < 0.05
    assert w.dropped == 1
    w.close()
    assert read_recording(w.file).messages == []


def test_bad_settings_and_outputs_are_refused(tmp_path):
    with pytest.raises(ConfigError, match="record.compression"):
        RecorderSettings(path="x", compression="gzip")
    with pytest.raises(ConfigError, match="record.flush_period_s"):
        RecorderSettings(path="x", flush_period_s=0.0)
    with pytest.raises(ConfigError, match="record.path"):
        RecorderSettings(path=" ")
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "other.txt").write_text("x")
    with pytest.raises(RecordingError, match="not an empty directory"):
        McapBagWriter(tmp_path / "full", RecorderSettings(path="full"))
    with pytest.raises(RecordingError, match="does not exist"):
        read_recording(tmp_path / "nothing")
    (tmp_path / "fake.mcap").write_bytes(b"not mcap at all")
    with pytest.raises(RecordingError, match="bad magic"):
        read_recording(tmp_path / "fake.mcap")


def test_node_refuses_to_start_without_a_path_or_on_a_used_one(node_procs, tmp_path):
    node_procs.start_node("recorder", "bsr_ros.recorder")
    assert node_procs["recorder"].wait(30) == 2
    assert "missing parameter 'record.path'" in node_procs["recorder"].output()
    (tmp_path / "used").mkdir()
    (tmp_path / "used" / "x").write_text("x")
    node_procs.start_node("recorder2", "bsr_ros.recorder", remaps={"__node": "recorder2"},
                          params={"record.path": str(tmp_path / "used")})
    assert node_procs["recorder2"].wait(30) == 2
    assert "record.path" in node_procs["recorder2"].output()


# ----------------------------------------------------------------------------- a real run
def _config(tmp: Path) -> Path:
    """The suite's parameters with the t_0 republish period shortened to 50 ms: the simulator
    counts its observers when the first answer comes, so one matched after the last t_0
    republication misses t_0; a short period makes that window small."""
    from bsr_ros.config_gen import node_specs, render

    path = tmp / "cfg.yaml"
    path.write_text(render(node_specs(), values={"simulator": {"sim.start_republish_s": 0.05}}))
    return path


@dataclass
class LiveRun:
    full: Path
    killed: Path
    launcher: dict[str, Any]
    live: dict[str, list[tuple[float, Any]]] = field(default_factory=dict)
    kill_mono: float = 0.0
    recorder_log: str = ""
    stall_s: float = 0.0  # longest stall of this machine in the 2 s before the kill


@pytest.fixture(scope="module")
def live_run(tmp_path_factory):
    """pool_line for 30 s in lockstep, recorded twice; recorder 'killed' gets SIGKILL once
    20 states lie before the kill test's allowance and the simulator has been stepping for
    2 s of wall time or reached 24 s of sim time (at the latest at 28 s, before the end)."""
    from geometry_msgs.msg import WrenchStamped
    from nav_msgs.msg import Odometry
    from sensor_msgs.msg import JointState
    from trajectory_msgs.msg import MultiDOFJointTrajectory

    from bsr_ros.qos import latched_qos

    tmp = tmp_path_factory.mktemp("live")
    with DomainLease() as did, pytest.MonkeyPatch.context() as mp:
        env = ros_env(did)
        for key in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE"):
            mp.setenv(key, env[key])
        for key in ("ROS_LOCALHOST_ONLY", "ROS_STATIC_PEERS"):
            mp.delenv(key, raising=False)
        group = ProcessGroup(tmp / "logs", env=env)
        run = LiveRun(tmp / "full", tmp / "killed", {})
        watch = rosproc.StallWatch()
        try:
            common = {"use_sim_time": True, "record.trajectory": "pool_line"}
            group.start_node("recorder", "bsr_ros.recorder",
                             params={**common, "record.path": str(run.full)})
            group.start_node("killed", "bsr_ros.recorder", remaps={"__node": "killed"},
                             params={**common, "record.path": str(run.killed)})
            group.wait_ready("recorder", 60)
            group.wait_ready("killed", 60)
            with RosTestClient(env) as client:
                for topic, cls, qos in (("sim/ground_truth", Odometry, 1000),
                                        ("cmd/wrench", WrenchStamped, 1000),
                                        ("thrusters/command", JointState, 1000),
                                        ("reference/trajectory", MultiDOFJointTrajectory,
                                         latched_qos())):
                    box = run.live.setdefault(topic, [])
                    client.node.create_subscription(
                        cls, topic, lambda m, box=box: box.append((time.monotonic(), m)), qos)
                out = open(tmp / "launcher.out", "w")  # noqa: SIM115
                launcher = subprocess.Popen(
                    [sys.executable, "-c", LAUNCH_SHIM, "4", "sim", "--trajectory",
                     "pool_line", "--duration", "30", "--json", "--config", str(_config(tmp)),
                     "--log-dir", str(tmp / "launch")], env=env, cwd=REPO, stdout=out,
                    stderr=subprocess.STDOUT)
                try:
                    gt = run.live["sim/ground_truth"]

                    def time_to_kill() -> bool:
                        # 2 s of wall time stepping, with at least 20 states older than the
                        # test's allowance (1 s + the machine's worst stall in the last 2 s:
                        # a stall just before the kill would otherwise leave too few); or
                        # sim 8 s
                        moving = [(t, _stamp(m)) for t, m in gt if _stamp(m) > 0]
                        if not moving:
                            return False
                        if moving[-1][1] >= 28_000_000_000:  # before the run ends, anyway
                            return True
                        now = time.monotonic()
                        allow = 1.0 + watch.worst_in(now - 2.0, now)
                        enough = sum(1 for t, _ in moving if t <= now - allow) >= 20
                        return enough and (moving[-1][0] - moving[0][0] >= 2.0
                                           or moving[-1][1] >= 24_000_000_000)

                    client.wait_for(time_to_kill, timeout=120, what="2 s (wall) of stepping",
                                    check_procs=False)
                    os.kill(group["killed"].pid, signal.SIGKILL)
                    run.kill_mono = time.monotonic()
                    run.stall_s = watch.worst_in(run.kill_mono - 2.0, run.kill_mono)
                    client.wait_for(lambda: launcher.poll() is not None, timeout=180,
                                    what="the launcher to finish", check_procs=False)
                    client.spin_for(0.3, check_procs=False)
                finally:
                    if launcher.poll() is None:
                        launcher.kill()
                    launcher.wait()
                    out.close()
            text = (tmp / "launcher.out").read_text()
            assert launcher.returncode == 0, text[-3000:]
            run.launcher = json.loads(text.strip().splitlines()[-1])["runs"][0]
            assert group["recorder"].stop() == 0
            run.recorder_log = group["recorder"].output()
        finally:
            watch.close()
            group.stop_all()
    return run


def _stamp(msg: Any) -> int:
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


def test_rosbags_reads_every_topic_with_the_counts(live_run):
    from rosbags.highlevel import AnyReader

    expected = {t.name if t.name.startswith("/") else f"{NS}/{t.name}" for t in SUITE_TOPICS
                if not t.optional}
    with AnyReader([live_run.full]) as reader:
        conns = {c.topic: c for c in reader.connections}
        counted = {t: 0 for t in conns}
        stamps: dict[str, set[int]] = {}
        for c, _, raw in reader.messages():
            counted[c.topic] += 1
            if c.topic in (f"{NS}/sim/ground_truth", f"{NS}/cmd/wrench",
                           f"{NS}/thrusters/command"):
                stamps.setdefault(c.topic, set()).add(_stamp(reader.deserialize(raw,
                                                                               c.msgtype)))
    assert set(conns) == expected
    assert {c.msgtype for c in conns.values()} == {t.type_name for t in SUITE_TOPICS
                                                   if not t.optional}
    assert all(n > 0 for n in counted.values()), counted
    # rosbags' counts come from metadata.yaml: they are the messages really in the file
    assert {t: c.msgcount for t, c in conns.items()} == counted
    assert read_recording(live_run.full).counts() == counted
    # the same stamps as the client received over DDS: nothing lost. Only t_0 may be missing
    # for one observer (recorder or client): see _config
    for topic in ("sim/ground_truth", "cmd/wrench", "thrusters/command"):
        got = stamps[f"{NS}/{topic}"] - {0}
        assert got == {_stamp(m) for _, m in live_run.live[topic]} - {0}, topic
    # 30 s at T = 0.05 after a 1 s start delay: states 0 .. 31 s
    assert len(stamps[f"{NS}/sim/ground_truth"] - {0}) == 620
    assert "wrote" in live_run.recorder_log and "0 dropped" in live_run.recorder_log


def test_recorded_messages_equal_the_published_ones_field_by_field(live_run):
    from rosbags.highlevel import AnyReader

    wanted = {"sim/ground_truth", "cmd/wrench", "thrusters/command", "reference/trajectory"}
    recorded: dict[tuple[str, int], list[tuple[Any, bytes]]] = {}
    with AnyReader([live_run.full]) as reader:
        for c, _, raw in reader.messages():
            rel = c.topic[len(NS) + 1:]
            if rel in wanted:
                msg = reader.deserialize(raw, c.msgtype)
                recorded.setdefault((rel, _stamp(msg)), []).append((msg, bytes(raw)))
    compared = 0
    for topic in sorted(wanted):
        live = [m for m in live_run.live[topic] if _stamp(m[1]) > 0]  # t_0: see _config
        assert live, topic
        for _, msg in (live[0], live[len(live) // 2], live[-1]):
            # a stamp can carry several messages (a repeated answer, a stale-odometry zero
            # wrench); one of them equals the published message, decoded by rosbags and by
            # rclpy's own type support. (Bytes are not compared: CDR padding is unspecified,
            # and rclpy leaves whatever was in memory there.)
            same = [rec for rec, raw in recorded[(topic, _stamp(msg))]
                    if _same(msg, rec) and _same(msg, deserialize_message(raw, type(msg)))]
            assert same, (topic, _stamp(msg))
            compared += 1
    assert compared == 12
    ref = recorded[("reference/trajectory",
                    _stamp(live_run.live["reference/trajectory"][0][1]))][0][0]
    assert len(ref.points) > 100 and ref.header.frame_id == "pool"


def test_log_times_follow_the_sim_clock_and_publish_times_the_wall(live_run):
    rec = read_recording(live_run.full)
    log = np.array([m.log_time_ns for m in rec.messages])
    assert np.all(np.diff(log) >= 0)  # file order is receipt order on a monotonic clock
    assert log.max() <= 31_000_000_000 + 1_000_000_000  # sim time (31 s), not epoch time
    pub = np.array([m.publish_time_ns for m in rec.messages])
    meta_wall = int(rec.metadata["bsr_run"]["started_wall_ns"])
    assert np.all(pub > meta_wall - 60_000_000_000) and np.all(pub < time.time_ns())


def test_a_sigkilled_recorder_leaves_all_but_the_last_second(live_run, tmp_path):
    rec = read_recording(live_run.killed)
    assert not rec.complete
    gt = f"{NS}/sim/ground_truth"
    in_file = {_stamp(m.message) for m in read_recording(live_run.killed, decode=[gt]).on(gt)}
    received = live_run.live["sim/ground_truth"]
    # a stall of the whole machine just before the kill also stops the recorder's flush timer:
    # the allowance grows by it (rosproc.StallWatch; 0 on a running machine)
    allow = 1.0 + live_run.stall_s
    old = {_stamp(m) for t, m in received if t <= live_run.kill_mono - allow}
    late = {_stamp(m) for t, m in received if t > live_run.kill_mono + 0.2}
    assert len(old) >= 15, len(old)  # a real second of data before the cut
    assert old <= in_file, sorted(old - in_file)[:5]
    assert not (late & in_file)
    # the lost tail is at most about one flush period of the run
    all_before = {_stamp(m) for t, m in received if t <= live_run.kill_mono}
    lost = len(all_before - in_file)
    rate = len(received) / (received[-1][0] - received[0][0])
    print(f"SIGKILL: {len(in_file)} ground-truth states kept, {lost} lost "
          f"({lost / rate:.2f} s of the run at {rate:.1f} states/s wall; machine stall "
          f"{live_run.stall_s:.2f} s)")
    assert lost / rate <= allow
    # rosbags needs a footer; the repaired copy has one and the same content
    from rosbags.highlevel import AnyReader

    repaired = repair_recording(live_run.killed, tmp_path / "repaired")
    with AnyReader([repaired.parent]) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
    assert counts == rec.counts()
    assert read_recording(repaired).complete


# ----------------------------------------------------------------------------- Foxglove
def test_foxglove_layout_shows_only_recorded_topics():
    import re

    doc = json.loads((REPO / "docs" / "foxglove_layout.json").read_text())
    recorded = {t.name if t.name.startswith("/") else f"{NS}/{t.name}" for t in SUITE_TOPICS}

    def leaves(node: Any) -> list[str]:
        if isinstance(node, str):
            return [node]
        return leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(doc["layout"])) == sorted(doc["configById"])
    scripts = {}
    for node in doc["userNodes"].values():
        src = node["sourceCode"]
        out = re.search(r'export const output = "([^"]+)"', src).group(1)
        inputs = json.loads(re.search(r"export const inputs = (\[[^\]]*\])", src).group(1))
        assert out.startswith("/studio_script/") and set(inputs) <= recorded, node["name"]
        scripts[out] = src
    used: set[str] = set()
    for cfg in doc["configById"].values():
        used |= set(cfg.get("topics", {}))
        for p in cfg.get("paths", []) + ([cfg["xAxisPath"]] if "xAxisPath" in cfg else []):
            used.add(re.match(r"^(/[\w/]+?)(\.|$)", p["value"]).group(1))
        if "topicToRender" in cfg:
            used.add(cfg["topicToRender"])
    script_topics = {u for u in used if u.startswith("/studio_script/")}
    assert script_topics == set(scripts)
    assert used - script_topics <= recorded
    # the fields the plots read exist in the scripts' outputs
    for cfg in doc["configById"].values():
        for p in cfg.get("paths", []):
            topic, _, fld = p["value"].partition(".")
            if topic in scripts:
                assert re.search(rf"\b{fld}\b", scripts[topic].split("type Output")[1]
                                 .split(";\n")[0]), p["value"]
