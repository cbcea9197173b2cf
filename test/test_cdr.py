"""bsr_ros.cdr against rclpy's own serialization and a frame encoded by hand.

* odometry_cdr's bytes deserialize (rclpy) to exactly the message make_odometry builds, for
  planar, full and no covariances, and equal rclpy's serialization except in its padding
  bytes (which rclpy leaves unset).
* odometry_from_cdr reads rclpy's serialization to exactly odometry_to_state's numbers, and a
  big-endian frame written field by field here to the numbers put in.
* Truncated or foreign bytes, non-finite input and a non-rotation are refused.
* wrench_stamped_cdr / wrench_from_cdr and the joint-state pair likewise against rclpy (NaN
  passes through: the driver and the simulator refuse it).
"""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest

pytest.importorskip("rclpy")

from nav_msgs.msg import Odometry  # noqa: E402
from rclpy.serialization import deserialize_message, serialize_message  # noqa: E402

from bsr_ros.cdr import odometry_cdr, odometry_from_cdr  # noqa: E402
from bsr_ros.convert import make_odometry, odometry_to_state  # noqa: E402

RNG = np.random.default_rng(7)


def _cases():
    for k in range(20):
        state = RNG.normal(size=5) * [1.0, 1.0, 3.0, 0.2, 0.1]
        a, b = RNG.normal(size=(3, 3)), RNG.normal(size=(2, 2))
        yield (k * 987_654_321 + 3, state, a @ a.T, b @ b.T)
    yield (0, np.zeros(5), None, None)
    full = RNG.normal(size=(6, 6))
    yield (5 * 10**9, np.array([3.5, 2.5, -math.pi, 0.0, 0.0]), full, full.ravel())


@pytest.mark.parametrize("frame, child", [("pool", "base_link"), ("odom_frame_x", "b")])
def test_odometry_cdr_is_what_rclpy_serializes(frame, child):
    for stamp, state, pc, tc in _cases():
        want = make_odometry(stamp, state, frame_id=frame, child_frame_id=child,
                             pose_covariance=pc, twist_covariance=tc)
        raw = odometry_cdr(stamp, state, pc, tc, frame_id=frame, child_frame_id=child)
        assert deserialize_message(raw, Odometry) == want
        ref = serialize_message(want)
        assert len(raw) == len(ref)
        # the same bytes but for the padding after the strings (zero here, unset by rclpy)
        head = 4 + 8 + 4 + len(frame) + 1
        pad1 = (-(head - 4)) % 4
        pad2_at = head + pad1 + 4 + len(child) + 1
        pad2 = (-(pad2_at - 4)) % 8
        for lo, hi in ((0, head), (head + pad1, pad2_at), (pad2_at + pad2, len(ref))):
            assert raw[lo:hi] == ref[lo:hi]
        assert raw[head:head + pad1] == b"\x00" * pad1
        assert raw[pad2_at:pad2_at + pad2] == b"\x00" * pad2


def test_odometry_from_cdr_reads_rclpys_serialization():
    for stamp, state, pc, tc in _cases():
        msg = make_odometry(stamp, state, pose_covariance=pc, twist_covariance=tc)
        view = odometry_from_cdr(serialize_message(msg))
        assert view.stamp_ns == stamp
        assert np.array_equal(view.state(), odometry_to_state(msg))


def test_odometry_from_cdr_reads_a_big_endian_frame_encoded_by_hand():
    # header.stamp 12 s 345 ns, frame_id "pool", child_frame_id "base_link", pose
    # (1.5, -0.25, 0) with the quaternion of yaw 0.5, twist (0.125, 0, 0 | 0, 0, -0.0625)
    body = struct.pack(">iI", 12, 345)
    body += struct.pack(">I", 5) + b"pool\x00" + b"\x00" * 3
    body += struct.pack(">I", 10) + b"base_link\x00"
    body += b"\x00" * ((-len(body)) % 8)
    q = (0.0, 0.0, math.sin(0.25), math.cos(0.25))
    body += struct.pack(">7d", 1.5, -0.25, 0.0, *q) + struct.pack(">36d", *range(36))
    body += struct.pack(">6d", 0.125, 0.0, 0.0, 0.0, 0.0, -0.0625) + struct.pack(">36d",
                                                                                  *[0.0] * 36)
    view = odometry_from_cdr(b"\x00\x00\x00\x00" + body)
    assert view.stamp_ns == 12 * 10**9 + 345
    np.testing.assert_allclose(view.state(), [1.5, -0.25, 0.5, 0.125, -0.0625], rtol=0,
                               atol=1e-15)


def test_bad_input_is_refused():
    raw = odometry_cdr(10**9, np.zeros(5))
    for bad in (raw[:-8], raw[:20], b"\x01\x01\x00\x00" + raw[4:], b""):
        with pytest.raises(ValueError):
            odometry_from_cdr(bad)
    with pytest.raises(ValueError, match="state"):
        odometry_cdr(0, [0.0, math.nan, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="state"):
        odometry_cdr(0, np.zeros(4))
    with pytest.raises(ValueError, match="pose covariance must be finite"):
        odometry_cdr(0, np.zeros(5), pose_covariance=np.diag([1.0, math.inf, 1.0]))
    with pytest.raises(ValueError, match="stamp"):
        odometry_cdr(-1, np.zeros(5))
    # a zero quaternion is not a rotation: the reader gives the fields, the state refuses
    msg = make_odometry(0, np.zeros(5))
    msg.pose.pose.orientation.w = 0.0
    view = odometry_from_cdr(serialize_message(msg))
    with pytest.raises(ValueError, match="not a rotation"):
        view.state()


def test_wrench_stamped_cdr_against_rclpy():
    from geometry_msgs.msg import WrenchStamped

    from bsr_ros.cdr import wrench_from_cdr, wrench_stamped_cdr

    for stamp, fu, fr in ((0, 0.0, 0.0), (1_234_567_890_123, -2.75, 0.0859), (7, math.nan, 1.0)):
        msg = deserialize_message(wrench_stamped_cdr(stamp, fu, fr), WrenchStamped)
        assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == divmod(stamp, 10**9)
        assert msg.header.frame_id == "base_link"
        f, t = msg.wrench.force, msg.wrench.torque
        got = (f.x, f.y, f.z, t.x, t.y, t.z)
        want = (fu, 0.0, 0.0, 0.0, 0.0, fr)
        assert all(a == b or (math.isnan(a) and math.isnan(b))
                   for a, b in zip(got, want, strict=True))
        # rclpy's serialization reads back to the six components and the stamp
        ref = WrenchStamped()
        ref.header.stamp.sec, ref.header.stamp.nanosec = divmod(stamp, 10**9)
        ref.header.frame_id = "a_longer_frame"
        ref.wrench.force.x, ref.wrench.force.y, ref.wrench.force.z = 1.0, 2.0, 3.0
        ref.wrench.torque.x, ref.wrench.torque.y, ref.wrench.torque.z = 4.0, 5.0, fr
        assert wrench_from_cdr(serialize_message(ref)) == (stamp, (1.0, 2.0, 3.0, 4.0, 5.0, fr))
    with pytest.raises(ValueError):
        wrench_from_cdr(wrench_stamped_cdr(5, 1.0, 0.0)[:-1])
    with pytest.raises(ValueError, match="stamp"):
        wrench_stamped_cdr(-5, 1.0, 0.0)


def test_joint_state_cdr_against_rclpy():
    from sensor_msgs.msg import JointState

    from bsr_ros.cdr import joint_state_cdr, joint_state_from_cdr

    names = ("thruster_1", "thruster_2", "thruster_3", "t4")
    for stamp, effort in ((0, [0.0] * 4), (98_765_432_101, [1.5, -3.0, 0.25, math.inf])):
        msg = deserialize_message(joint_state_cdr(stamp, names, effort), JointState)
        assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == divmod(stamp, 10**9)
        assert msg.header.frame_id == "base_link" and tuple(msg.name) == names
        assert list(msg.position) == [] and list(msg.velocity) == []
        assert list(msg.effort) == effort
    # rclpy's serialization with positions and velocities reads back to names and efforts
    ref = JointState()
    ref.header.stamp.sec, ref.header.stamp.nanosec = 3, 4
    ref.header.frame_id = "x"
    ref.name = ["a", "bb", "ccc"]
    ref.position = [1.0, 2.0, 3.0]
    ref.velocity = [4.0]
    ref.effort = [0.5, -0.5, 7.0]
    assert joint_state_from_cdr(serialize_message(ref)) == (3 * 10**9 + 4, ["a", "bb", "ccc"],
                                                            [0.5, -0.5, 7.0])
    with pytest.raises(ValueError):
        joint_state_from_cdr(serialize_message(ref)[:-3])
    with pytest.raises(ValueError, match="3 names but 2 efforts"):
        joint_state_cdr(0, ["a", "b", "c"], [1.0, 2.0])


def _imu_reference(stamp: int, yaw: float, rate: float, frame: str, covs):
    """The Imu the simulator built field by field before it wrote CDR itself."""
    from sensor_msgs.msg import Imu

    msg = Imu()
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp, 10**9)
    msg.header.frame_id = frame
    msg.orientation.z, msg.orientation.w = math.sin(0.5 * yaw), math.cos(0.5 * yaw)
    msg.angular_velocity.z = rate
    for name, cov in zip(("orientation_covariance", "angular_velocity_covariance",
                          "linear_acceleration_covariance"), covs, strict=True):
        if cov is not None:
            setattr(msg, name, np.asarray(cov, dtype=float).ravel())
    return msg


@pytest.mark.parametrize("frame", ["base_link", "imu", "imu_frame_x"])
def test_imu_cdr_writer_is_what_rclpy_serializes(frame):
    from sensor_msgs.msg import Imu

    from bsr_ros.cdr import ImuCdrWriter

    not_measured = np.zeros(9)
    not_measured[0] = -1.0
    for covs in ((np.diag([1e-9, 1e-9, 2.5e-5]), np.diag([1e-9, 1e-9, 1e-4]).ravel(),
                  not_measured), (None, None, None), tuple(RNG.normal(size=(3, 9)))):
        write = ImuCdrWriter(frame, *covs)
        for stamp, yaw, rate in ((0, 0.0, 0.0), (98_765_432_101, -3.1, 0.25),
                                 (5 * 10**9, math.pi, -1e-300), (7, -0.0, -0.0),
                                 (2**31 * 10**9 - 1, 1.5, 12.0)):
            want = _imu_reference(stamp, yaw, rate, frame, covs)
            raw = write(stamp, yaw, rate)
            assert deserialize_message(raw, Imu) == want
            ref = serialize_message(want)
            assert len(raw) == len(ref)
            # the same bytes (signs of zero included) but for the padding after the frame id
            head = 4 + 8 + 4 + len(frame) + 1
            pad = (-(head - 4)) % 8
            assert raw[:head] == ref[:head] and raw[head + pad:] == ref[head + pad:]
            assert raw[head:head + pad] == b"\x00" * pad
    with pytest.raises(ValueError, match="9 entries"):
        ImuCdrWriter("imu", np.eye(2))
    with pytest.raises(ValueError, match="finite"):
        ImuCdrWriter("imu", None, np.full(9, math.nan))


def test_imu_from_cdr_reads_rclpys_serialization_and_a_big_endian_frame_by_hand():
    from sensor_msgs.msg import Imu

    from bsr_ros.cdr import imu_from_cdr

    for frame in ("", "imu", "imu_link_with_a_long_name"):
        msg = Imu()
        msg.header.stamp.sec, msg.header.stamp.nanosec = 1234, 567_890_123
        msg.header.frame_id = frame
        q = RNG.normal(size=4)
        msg.orientation.x, msg.orientation.y, msg.orientation.z, msg.orientation.w = q
        w, a = RNG.normal(size=3), RNG.normal(size=3)
        msg.angular_velocity.x, msg.angular_velocity.y, msg.angular_velocity.z = w
        msg.linear_acceleration.x, msg.linear_acceleration.y, msg.linear_acceleration.z = a
        covs = RNG.normal(size=(3, 9))
        covs[2, 0] = -1.0
        msg.orientation_covariance, msg.angular_velocity_covariance = covs[0], covs[1]
        msg.linear_acceleration_covariance = covs[2]
        v = imu_from_cdr(serialize_message(msg))
        assert (v.stamp_ns, v.frame_id) == (1234 * 10**9 + 567_890_123, frame)
        assert v.orientation == tuple(q)
        assert tuple(v.angular_velocity) == tuple(w) and v.angular_velocity.z == w[2]
        assert tuple(v.linear_acceleration) == tuple(a)
        assert (v.orientation_covariance, v.angular_velocity_covariance,
                v.linear_acceleration_covariance) == tuple(tuple(c) for c in covs)
    # big endian, field by field: stamp 7 s 8 ns, frame "imu", yaw 0.5 about z, rate -0.25
    body = struct.pack(">iI", 7, 8) + struct.pack(">I", 4) + b"imu\x00"
    body += b"\x00" * ((-len(body)) % 8)
    body += struct.pack(">4d", 0.0, 0.0, math.sin(0.25), math.cos(0.25))
    body += struct.pack(">9d", *range(9)) + struct.pack(">3d", 0.0, 0.0, -0.25)
    body += struct.pack(">9d", *[-1.0] + [0.0] * 8) + struct.pack(">12d", *[0.0] * 12)
    v = imu_from_cdr(b"\x00\x00\x00\x00" + body)
    assert v.stamp_ns == 7 * 10**9 + 8 and v.frame_id == "imu"
    assert v.orientation[2:] == (math.sin(0.25), math.cos(0.25))
    assert v.angular_velocity == (0.0, 0.0, -0.25) and v.angular_velocity_covariance[0] == -1.0
    assert v.orientation_covariance == tuple(float(i) for i in range(9))
    raw = serialize_message(Imu())
    for bad in (raw[:-8], raw[:12], b"\x01\x01\x00\x00" + raw[4:], b""):
        with pytest.raises(ValueError):
            imu_from_cdr(bad)


def test_joint_state_from_cdr_rereads_a_stream_and_notices_any_change():
    """Frames of one stream (the bytes but for stamp and efforts unchanged) are read at the
    offsets learnt from the first; a frame that differs anywhere else is parsed anew."""
    from sensor_msgs.msg import JointState

    from bsr_ros.cdr import joint_state_cdr, joint_state_from_cdr

    names = ("thruster_1", "thruster_2", "thruster_3", "thruster_4")
    for k in range(3):
        effort = [0.1 * k, -0.5, 2.0**-k, math.nan]
        stamp, got, eff = joint_state_from_cdr(joint_state_cdr(k * 50_000_000, names, effort))
        assert (stamp, got) == (k * 50_000_000, list(names))
        np.testing.assert_array_equal(eff, effort)
    got.append("changed by the caller")
    assert joint_state_from_cdr(joint_state_cdr(1, names, [0.0] * 4))[1] == list(names)
    # other names of the same length, another frame id, positions, fewer joints, big endian
    renamed = ("thruster_1", "thruster_2", "thruster_3", "thruster_X")
    assert joint_state_from_cdr(joint_state_cdr(2, renamed, [1.0] * 4))[1] == list(renamed)
    assert joint_state_from_cdr(joint_state_cdr(3, names, [1.0] * 4, frame_id="base_lynx")) \
        == (3, list(names), [1.0] * 4)
    ref = JointState()
    ref.header.stamp.sec = 4
    ref.name = list(names)
    ref.position = [9.0] * 4
    ref.effort = [1.0, 2.0, 3.0, 4.0]
    for _ in range(2):
        assert joint_state_from_cdr(serialize_message(ref)) == (4 * 10**9, list(names),
                                                                [1.0, 2.0, 3.0, 4.0])
    ref.position = [9.0, 9.0, 9.0, 8.0]
    assert joint_state_from_cdr(serialize_message(ref))[2] == [1.0, 2.0, 3.0, 4.0]
    assert joint_state_from_cdr(joint_state_cdr(5, names[:3], [1.0] * 3)) == (
        5, list(names[:3]), [1.0] * 3)
    body = struct.pack(">iI", 6, 7) + struct.pack(">I", 2) + b"b\x00\x00\x00"
    body += struct.pack(">I", 1) + struct.pack(">I", 3) + b"t1\x00\x00"
    body += struct.pack(">II", 0, 0) + struct.pack(">I", 1) + struct.pack(">d", -2.5)  # at 40
    for _ in range(2):
        assert joint_state_from_cdr(b"\x00\x00\x00\x00" + body) == (6 * 10**9 + 7, ["t1"],
                                                                     [-2.5])
    with pytest.raises(ValueError):  # a learnt layout does not let a truncated frame through
        joint_state_from_cdr((b"\x00\x00\x00\x00" + body)[:-1])


def test_pose_with_covariance_stamped_cdr_against_rclpy():
    from geometry_msgs.msg import PoseWithCovarianceStamped

    from bsr_ros.cdr import pose_with_covariance_stamped_cdr
    from bsr_ros.convert import quaternion_msg

    for k in range(12):
        stamp = k * 123_456_789_011 + 7
        x, y, yaw = RNG.normal(size=3) * [2.0, 1.0, 3.0]
        a = RNG.normal(size=(3, 3))
        cov = a @ a.T if k % 3 else None
        want = PoseWithCovarianceStamped()
        want.header.stamp.sec, want.header.stamp.nanosec = divmod(stamp, 10**9)
        want.header.frame_id = "pool"
        want.pose.pose.position.x, want.pose.pose.position.y = float(x), float(y)
        want.pose.pose.position.z = 0.4
        want.pose.pose.orientation = quaternion_msg(yaw)
        full = np.zeros((6, 6))
        if cov is not None:
            full[np.ix_((0, 1, 5), (0, 1, 5))] = cov
        want.pose.covariance = full.ravel()
        raw = pose_with_covariance_stamped_cdr(stamp, x, y, 0.4, yaw, cov)
        assert deserialize_message(raw, PoseWithCovarianceStamped) == want
        assert len(raw) == len(serialize_message(want))
    with pytest.raises(ValueError, match="finite"):
        pose_with_covariance_stamped_cdr(0, float("nan"), 0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="stamp"):
        pose_with_covariance_stamped_cdr(-1, 0.0, 0.0, 0.0, 0.0)


def test_diagnostic_array_cdr_against_rclpy():
    from diagnostic_msgs.msg import DiagnosticArray

    from bsr_ros.cdr import diagnostic_array_cdr
    from bsr_ros.convert import make_diagnostic_array, make_diagnostic_status

    # strings of every length mod 4 (the alignment before each length field), a non-ASCII
    # one, floats, ints, booleans, an empty status list and a status without values
    values = {"stamp_ns": 123_456_789, "controller": "improved", "fu_n": repr(0.1 + 0.2),
              "slack": 1.0 / 3.0, "iterations": 25, "clipped": False, "ok": True, "e": "",
              "abc": "x" * 3, "täst": "µ", "compute_ms": 1.234567891}
    cases = [
        [("/bsr/controller", "OK", "tracking", "bsr_mpc", values)],
        [("/bsr/a", "WARN", "", "", {}), ("b", 2, "msg of seven", "hw", {"k": 1.5})],
        [],
    ]
    for i, statuses in enumerate(cases):
        stamp = 10**9 * i + 999
        want = make_diagnostic_array(stamp, [make_diagnostic_status(n, lv, m, v, hardware_id=h)
                                             for n, lv, m, h, v in statuses])
        raw = diagnostic_array_cdr(stamp, statuses)
        assert deserialize_message(raw, DiagnosticArray) == want
        ref = serialize_message(want)
        assert len(raw) == len(ref)
    # a frame encoded by hand: one status, level WARN, name "n", message "", hardware "h",
    # one value "k" = "v"
    body = (struct.pack("<iI", 1, 2) + struct.pack("<I", 1) + b"\x00" + b"\x00" * 3  # frame ""
            + struct.pack("<I", 1)                                                 # 1 status
            + b"\x01" + b"\x00" * 3 + struct.pack("<I", 2) + b"n\x00"              # level, name
            + b"\x00" * 2 + struct.pack("<I", 1) + b"\x00"                          # message ""
            + b"\x00" * 3 + struct.pack("<I", 2) + b"h\x00"                         # hardware_id
            + b"\x00" * 2 + struct.pack("<I", 1)                                    # 1 value
            + struct.pack("<I", 2) + b"k\x00" + b"\x00" * 2 + struct.pack("<I", 2) + b"v\x00")
    assert diagnostic_array_cdr(10**9 + 2, [("n", "WARN", "", "h", {"k": "v"})]) == (
        b"\x00\x01\x00\x00" + body)
    with pytest.raises(ValueError, match="level"):
        diagnostic_array_cdr(0, [("n", "BAD", "", "", {})])


def test_image_from_cdr_reads_rclpys_serialization_without_copying():
    from sensor_msgs.msg import Image

    from bsr_ros.cdr import image_from_cdr

    for frame, enc, (h, w, ch) in (("camera", "mono8", (5, 7, 1)), ("cam_x", "bgr8", (3, 4, 3)),
                                   ("", "rgb8", (1, 1, 3))):
        msg = Image()
        msg.header.stamp.sec, msg.header.stamp.nanosec = 42, 123
        msg.header.frame_id = frame
        msg.height, msg.width, msg.encoding, msg.is_bigendian = h, w, enc, 0
        msg.step = w * ch + 2  # row padding
        pixels = RNG.integers(0, 256, size=h * msg.step, dtype=np.uint8)
        msg.data = pixels.tobytes()
        raw = serialize_message(msg)
        v = image_from_cdr(raw)
        assert (v.stamp_ns, v.frame_id, v.height, v.width, v.encoding, v.is_bigendian,
                v.step) == (42 * 10**9 + 123, frame, h, w, enc, 0, msg.step)
        assert bytes(v.data) == pixels.tobytes()
        arr = np.frombuffer(v.data, dtype=np.uint8)
        assert not arr.flags.owndata and arr.base is not None  # a view of the bytes
    with pytest.raises(ValueError, match="ends early|does not fit"):
        image_from_cdr(raw[:-2])
    with pytest.raises(ValueError, match="CDR"):
        image_from_cdr(b"\x12\x34\x00\x00" + raw[4:])


def test_restamp_cdr_is_the_message_with_the_new_stamp():
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import CameraInfo

    from bsr_ros.cdr import restamp_cdr

    info = CameraInfo()
    info.header.frame_id = "camera"
    info.height, info.width, info.distortion_model = 500, 740, "plumb_bob"
    info.d = [0.1, -0.2, 0.001, 0.002, 0.03]
    info.k = [float(v) for v in range(9)]
    template = serialize_message(info)
    for stamp in (0, 1, 123_456_789_012, (2**31 - 1) * 10**9 + 999_999_999):
        info.header.stamp.sec, info.header.stamp.nanosec = divmod(stamp, 10**9)
        raw = restamp_cdr(template, stamp)
        assert deserialize_message(raw, CameraInfo) == info
        # only the stamp changed (rclpy leaves padding bytes unset, so a fresh serialization
        # may differ from the template there)
        assert len(raw) == len(template) and raw[12:] == template[12:]
        assert raw[4:12] == struct.pack("<iI", *divmod(stamp, 10**9))
        clk = Clock()
        clk.clock.sec, clk.clock.nanosec = divmod(stamp, 10**9)
        assert restamp_cdr(serialize_message(Clock()), stamp) == serialize_message(clk)
    for bad in (-1, 2**31 * 10**9):
        with pytest.raises(ValueError, match="stamp"):
            restamp_cdr(template, bad)
    with pytest.raises(ValueError, match="little-endian"):
        restamp_cdr(b"\x00\x00\x00\x00" + template[4:], 0)


def test_every_writer_refuses_a_stamp_its_message_cannot_carry():
    """builtin_interfaces/Time seconds are an int32: a stamp past 2^31 s (formerly a
    struct.error out of the writers) or before 0 is a ValueError, the same check the nodes
    apply to the stamps they answer (check_stamp_ns)."""
    from bsr_ros.cdr import (
        STAMP_LIMIT_NS,
        ImuCdrWriter,
        check_stamp_ns,
        diagnostic_array_cdr,
        joint_state_cdr,
        pose_with_covariance_stamped_cdr,
        wrench_stamped_cdr,
    )

    assert check_stamp_ns(0) == 0 and check_stamp_ns(STAMP_LIMIT_NS - 1) == STAMP_LIMIT_NS - 1
    writers = [lambda s: odometry_cdr(s, np.zeros(5)),
               lambda s: wrench_stamped_cdr(s, 0.0, 0.0),
               lambda s: joint_state_cdr(s, ["a"], [0.0]),
               lambda s: pose_with_covariance_stamped_cdr(s, 0.0, 0.0, 0.0, 0.0),
               lambda s: diagnostic_array_cdr(s, []),
               lambda s: ImuCdrWriter()(s, 0.0, 0.0)]
    for bad in (-1, STAMP_LIMIT_NS):
        with pytest.raises(ValueError, match=r"outside \[0, 2\^31\) s"):
            check_stamp_ns(bad)
        for write in writers:
            with pytest.raises(ValueError, match="stamp"):
                write(bad)
    for write in writers:
        write(STAMP_LIMIT_NS - 1)
