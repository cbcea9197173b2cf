"""Topic-level tests of the localization node (real process over DDS).

The test is the camera and the IMU: it renders noise-free frames of a robot on a known arc
(unicycle at u = 0.15 m/s, r = 0.2 rad/s, 10 frames/s) with :mod:`bsr_sim.camera_render`, and
publishes before each frame an IMU reading with a full quaternion (small roll and pitch, as a
3DM-GX5 driver reports it). Each frame is answered by exactly one ``odom`` before the next is
sent. One frame has no marker (odom must still come, from the prediction), one shows the marker
0.4 m off (the raw fix shows it, the odometry must not follow), a frame older than the last
is dropped, and the last frame republished gets the same odom and fix again.
"""

from __future__ import annotations

import array
import math
import subprocess
from typing import Any

import numpy as np
import pytest

pytest.importorskip("rclpy")

import rosproc  # noqa: E402
from builtin_interfaces.msg import Time  # noqa: E402
from geometry_msgs.msg import PoseWithCovarianceStamped  # noqa: E402
from nav_msgs.msg import Odometry  # noqa: E402
from sensor_msgs.msg import CameraInfo, Image, Imu  # noqa: E402

from bsr_localization.camera import CameraModel  # noqa: E402
from bsr_ros.procs import node_command  # noqa: E402
from bsr_ros.qos import sensor_qos  # noqa: E402
from bsr_sim.camera_render import RenderSettings, TopDownRenderer  # noqa: E402

pytestmark = pytest.mark.timeout(120)
RosTestClient = rosproc.RosTestClient
ros_domain = rosproc.ros_domain  # fixtures
node_procs = rosproc.node_procs

U, R, DT, N = 0.15, 0.2, 0.1, 40
MISS, OUTLIER = 20, 30
ROLL, PITCH = 0.05, -0.03


def _pose(k: int) -> np.ndarray:
    """Exact unicycle arc from (1.0, 1.0, 0.3) [m, m, rad]."""
    th0, t = 0.3, k * DT
    th = th0 + R * t
    x = 1.0 + U / R * (math.sin(th) - math.sin(th0))
    y = 1.0 - U / R * (math.cos(th) - math.cos(th0))
    return np.array([x, y, th])


def _stamp(k: int) -> Time:
    ns = 100_000_000_000 + k * round(DT * 1e9)
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def _quat_zyx(yaw: float, pitch: float, roll: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of R = Rz(yaw) Ry(pitch) Rx(roll)."""
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    return (sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy, cr * cp * cy + sr * sp * sy)


def _image(k: int, gray: np.ndarray) -> Image:
    m = Image()
    m.header.stamp = _stamp(k)
    m.header.frame_id = "camera"
    m.height, m.width = gray.shape
    m.encoding = "mono8"
    m.step = gray.shape[1]
    m.data = array.array("B", gray.tobytes())
    return m


def _imu(k: int) -> Imu:
    m = Imu()
    m.header.stamp = _stamp(k)
    m.header.frame_id = "imu_link"
    qx, qy, qz, qw = _quat_zyx(_pose(k)[2], PITCH, ROLL)
    m.orientation.x, m.orientation.y, m.orientation.z, m.orientation.w = qx, qy, qz, qw
    m.orientation_covariance = [1e-4, 0.0, 0.0, 0.0, 1e-4, 0.0, 0.0, 0.0, 1e-4]
    m.angular_velocity.z = R
    m.angular_velocity_covariance = [4e-4, 0.0, 0.0, 0.0, 4e-4, 0.0, 0.0, 0.0, 4e-4]
    return m


def _camera_info(cam: CameraModel) -> CameraInfo:
    info = CameraInfo()
    info.header.frame_id = "camera"
    for key, value in cam.to_camera_info().items():
        setattr(info, key, value)
    return info


def _yaw(q) -> float:
    return math.atan2(2 * (q.w * q.z + q.x * q.y), 1 - 2 * (q.y * q.y + q.z * q.z))


def _wrap(a: float) -> float:
    return math.remainder(a, 2 * math.pi)


def _camera_publishers(client: Any) -> tuple[Any, Any, Any]:
    """Image, camera_info and IMU publishers of ``client``, each matched with the node."""
    pubs = (client.publisher("camera/image_raw", Image, qos=sensor_qos(2)),
            client.publisher("camera/camera_info", CameraInfo, qos=sensor_qos()),
            client.publisher("imu/data", Imu, qos=sensor_qos()))
    for pub in pubs:
        client.wait_for_subscribers(pub)
    return pubs


def test_imu_reading_of_the_serialized_view_equals_that_of_the_message():
    """The node reads its IMU readings serialized (bsr_ros.cdr.imu_from_cdr): the same yaw and
    rate as from rclpy's message, with absent quantities (covariance[0] = -1), a
    non-rotation and a non-finite rate."""
    from rclpy.serialization import serialize_message

    from bsr_localization.localization_node import imu_reading
    from bsr_ros.cdr import imu_from_cdr

    cases = []
    for yaw, rate in ((0.3, -0.02), (-3.0, 0.5), (math.pi, 0.0)):
        m = Imu()
        m.orientation.z, m.orientation.w = math.sin(yaw / 2), math.cos(yaw / 2)
        m.angular_velocity.z = rate
        cases.append(m)
    absent = Imu()
    absent.orientation.w = 1.0
    absent.orientation_covariance[0] = -1.0
    absent.angular_velocity_covariance[0] = -1.0
    zero_q = Imu()  # orientation (0, 0, 0, 0): no rotation
    zero_q.orientation.w = 0.0
    nan_rate = Imu()
    nan_rate.angular_velocity.z = math.nan
    for m in cases + [absent, zero_q, nan_rate]:
        for offset in (0.0, 0.25):
            assert imu_reading(imu_from_cdr(serialize_message(m)), offset) == \
                imu_reading(m, offset)
    assert imu_reading(absent) == (None, None)
    assert imu_reading(zero_q)[0] is None and imu_reading(nan_rate)[1] is None


def test_fixes_and_odometry_follow_a_rendered_pose_sequence(ros_domain, node_procs):
    node_procs.start_node("localization", "bsr_localization.localization_node")
    node_procs.wait_ready("localization", timeout=30)
    cam = CameraModel()
    renderer = TopDownRenderer(cam, settings=RenderSettings(noise_std=0.0), seed=0)
    blank = np.full((cam.height, cam.width), 65, np.uint8)
    with RosTestClient(ros_domain, procs=node_procs) as client:
        odoms = client.subscribe("odom", Odometry)
        fixes = client.subscribe("localization/camera_fix", PoseWithCovarianceStamped)
        pub_img, pub_info, pub_imu = _camera_publishers(client)
        client.wait_for_publishers("odom")
        info = _camera_info(cam)
        # a first frame stamped before the epoch is refused (no odometry could carry its
        # stamp): no odometry for it, and the node goes on
        neg = _image(0, renderer.render(_pose(0), noise=False))
        neg.header.stamp.sec = -7
        pub_img.publish(neg)
        client.spin_for(0.3)

        for k in range(N):
            pose = _pose(k)
            if k == MISS:
                gray = blank
            elif k == OUTLIER:
                gray = renderer.render(pose + np.array([0.4, 0.0, 0.0]), noise=False)
            else:
                gray = renderer.render(pose, noise=False)
            info.header.stamp = _stamp(k)
            pub_info.publish(info)
            pub_imu.publish(_imu(k))
            pub_img.publish(_image(k, gray))
            client.wait_for(lambda n=k + 1: len(odoms) >= n, timeout=10,
                            what=f"odom for frame {k}")

        # a frame older than the last one is dropped: no odometry for it
        pub_img.publish(_image(5, renderer.render(_pose(5), noise=False)))
        client.spin_for(0.5)
        # the last frame republished (as the simulator republishes t_0 for late joiners):
        # the same odom and the same fix once more
        pub_img.publish(_image(N - 1, renderer.render(_pose(N - 1), noise=False)))
        client.wait_for(lambda: len(odoms) > N and len(fixes) > N - 1, timeout=10,
                        what="odom and fix for the republished frame")
        client.spin_for(0.3)

    assert len(odoms) == N + 1 and len(fixes) == N
    for again in (odoms, fixes):
        assert again.pop(-1) == again[-1]  # every field equal
    stamps = [(m.header.stamp.sec, m.header.stamp.nanosec) for m in odoms]
    expected = [(_stamp(k).sec, _stamp(k).nanosec) for k in range(N)]
    assert stamps == expected  # exactly one odom per frame, in order, none for the old frame
    assert all(m.header.frame_id == "pool" and m.child_frame_id == "base_link" for m in odoms)

    fix_k = [round((m.header.stamp.sec * 10**9 + m.header.stamp.nanosec - 100 * 10**9) / 1e8)
             for m in fixes]
    assert fix_k == [k for k in range(N) if k != MISS]
    good = [(k, m) for k, m in zip(fix_k, fixes, strict=True) if k != OUTLIER]
    err = np.array([[m.pose.pose.position.x - _pose(k)[0], m.pose.pose.position.y - _pose(k)[1]]
                    for k, m in good])
    rms = float(np.sqrt(np.mean(np.sum(err**2, axis=1))))
    yaw_err = max(abs(_wrap(_yaw(m.pose.pose.orientation) - _pose(k)[2])) for k, m in good)
    print(f"camera_fix position RMS {rms * 1e3:.2f} mm, max yaw error {yaw_err:.4f} rad")
    assert rms <= 0.01
    out = fixes[fix_k.index(OUTLIER)].pose.pose.position
    assert out.x - _pose(OUTLIER)[0] == pytest.approx(0.4, abs=0.01)  # the raw fix shows it

    pos_err, yaw_errs = [], []
    for k, m in enumerate(odoms):
        p = m.pose.pose
        pos_err.append(math.hypot(p.position.x - _pose(k)[0], p.position.y - _pose(k)[1]))
        yaw_errs.append(abs(_wrap(_yaw(p.orientation) - _pose(k)[2])))
        cov = np.array(m.pose.covariance).reshape(6, 6)
        assert cov[0, 0] > 0 and cov[1, 1] > 0 and cov[5, 5] > 0
        assert np.array(m.twist.covariance).reshape(6, 6)[0, 0] > 0
    late = slice(10, N)
    u_err = max(abs(m.twist.twist.linear.x - U) for m in odoms[late])
    r_err = max(abs(m.twist.twist.angular.z - R) for m in odoms[late])
    print(f"odom from frame 10: max position error {max(pos_err[late]) * 1e3:.2f} mm, max yaw "
          f"error {max(yaw_errs[late]):.4f} rad, max |u - U| {u_err:.4f} m/s, max |r - R| "
          f"{r_err:.4f} rad/s; at the missed frame {pos_err[MISS] * 1e3:.2f} mm, at the "
          f"outlier {pos_err[OUTLIER] * 1e3:.2f} mm")
    assert max(pos_err[late]) <= 0.01
    assert max(yaw_errs[late]) <= 0.02
    assert u_err <= 0.03 and r_err <= 0.03
    assert pos_err[MISS] <= 0.01 and pos_err[OUTLIER] <= 0.01


@pytest.mark.parametrize("text, key", [
    ("camera.fx: -5.0", "camera.fx"),
    ("localization.gate_probability: 2.0", "localization.gate_probability"),
    ("localization.imu_wait: 0.1", "localization.imu_wait"),
])
def test_bad_params_file_exits_nonzero_naming_the_key(ros_domain, tmp_path, text, key):
    cfg = tmp_path / "bad.yaml"
    cfg.write_text(f"/**:\n  ros__parameters:\n    {text}\n")
    argv = node_command("bsr_localization.localization_node", params_files=[cfg])
    res = subprocess.run(argv, env=ros_domain, capture_output=True, text=True, timeout=30)
    assert res.returncode != 0
    assert key in res.stderr


@pytest.mark.parametrize("model", ["kinematic", "dynamic"])
def test_lockstep_odometry_equals_the_filter_fed_in_contract_order(ros_domain, node_procs,
                                                                   model):
    """In lockstep (use_sim_time) the node fuses an IMU reading as soon as it may, before its
    image. Reference: the filter core fed in the contract's order (applied wrench of the
    previous stamp, IMU reading, camera fix of the image), which every odometry must match to
    rounding. With the dynamic model some IMU readings are sent *before* the wrench that
    holds from the previous stamp: the node must wait for that input before fusing them."""
    from geometry_msgs.msg import WrenchStamped

    from bsr_localization.detection import fix_from_image
    from bsr_localization.kalman import LocalizationSettings, PoseEKF
    from bsr_localization.localization_node import imu_reading
    from bsr_ros.qos import command_qos

    node_procs.start_node("localization", "bsr_localization.localization_node",
                          params={"use_sim_time": True, "localization.process_model": model})
    node_procs.wait_ready("localization", timeout=30)
    cam = CameraModel()
    renderer = TopDownRenderer(cam, settings=RenderSettings(noise_std=0.0), seed=0)
    ref = PoseEKF(LocalizationSettings(process_model=model))
    t0_ns = _stamp(0).sec * 10**9 + _stamp(0).nanosec
    n, late = 24, {5, 11, 17}

    def t_of(k: int) -> float:
        s = _stamp(k)
        return (s.sec * 10**9 + s.nanosec - t0_ns) * 1e-9

    def tau(k: int) -> tuple[float, float]:
        return (0.6 * math.sin(k / 4.0), 0.02 * math.cos(k / 3.0))

    with RosTestClient(ros_domain, procs=node_procs) as client:
        odoms = client.subscribe("odom", Odometry)
        pub_img = client.publisher("camera/image_raw", Image, qos=sensor_qos(2))
        pub_imu = client.publisher("imu/data", Imu, qos=sensor_qos())
        pub_w = client.publisher("thrusters/wrench_applied", WrenchStamped, qos=command_qos())
        for pub in (pub_img, pub_imu) + ((pub_w,) if model == "dynamic" else ()):
            client.wait_for_subscribers(pub)
        client.wait_for_publishers("odom")
        expected = []
        for k in range(n):
            gray = renderer.render(_pose(k), noise=False)
            imu = _imu(k)
            w = WrenchStamped()
            w.header.stamp = _stamp(k - 1)
            w.wrench.force.x, w.wrench.torque.z = tau(k - 1)
            if k > 0 and model == "dynamic" and k in late:
                pub_imu.publish(imu)
                client.spin_for(1.0)  # taken (and held back) before the wrench comes
                pub_w.publish(w)
                client.spin_for(1.0)
            else:
                if k > 0 and model == "dynamic":
                    pub_w.publish(w)
                    if k == 1:
                        # the first wrench: until one has come the node runs with zero input
                        # (no driver known), so a frame that overtook it (seen under load)
                        # would be fused without it; let it land first
                        client.spin_for(1.0)
                pub_imu.publish(imu)
            pub_img.publish(_image(k, gray))
            client.wait_for(lambda m=k + 1: len(odoms) >= m, timeout=10,
                            what=f"odom for frame {k}")
            # the reference, in the contract's order
            if k > 0 and model == "dynamic":
                ref.set_input(t_of(k - 1), tau(k - 1))
            yaw, rate = imu_reading(imu)
            ref.update_imu(t_of(k), yaw=yaw, yaw_rate=rate)
            est = ref.update_camera(t_of(k), fix_from_image(gray, cam))
            expected.append(est.state)

    got = np.array([[m.pose.pose.position.x, m.pose.pose.position.y,
                     _yaw(m.pose.pose.orientation), m.twist.twist.linear.x,
                     m.twist.twist.angular.z] for m in odoms])
    want = np.array(expected)
    want[:, 2] = [_wrap(a) for a in want[:, 2]]
    print(f"{model}: max |odom - reference| {np.max(np.abs(got - want)):.2e}")
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)


def test_new_intrinsics_on_camera_info_are_used_from_the_next_image(ros_domain, node_procs):
    """A camera_info with other intrinsics (principal point 40 px off) replaces the node's
    camera model from the next image on; repeats of it change nothing. Reference: the poses
    the frames were rendered at through that other camera (fixes within 1 cm), and the error
    the default intrinsics would have (over 10 cm)."""
    import dataclasses

    from bsr_localization.camera import CameraSettings
    from bsr_localization.detection import fix_from_image

    node_procs.start_node("localization", "bsr_localization.localization_node")
    node_procs.wait_ready("localization", timeout=30)
    other = CameraModel(dataclasses.replace(CameraSettings(), cx=CameraSettings().cx + 40.0))
    renderer = TopDownRenderer(other, settings=RenderSettings(noise_std=0.0), seed=0)
    frames = [renderer.render(_pose(k), noise=False) for k in range(6)]
    wrong = fix_from_image(frames[3], CameraModel())
    assert math.hypot(wrong.x - _pose(3)[0], wrong.y - _pose(3)[1]) > 0.1
    with RosTestClient(ros_domain, procs=node_procs) as client:
        fixes = client.subscribe("localization/camera_fix", PoseWithCovarianceStamped)
        pub_img, pub_info, pub_imu = _camera_publishers(client)
        info = _camera_info(other)
        for k in range(6):
            info.header.stamp = _stamp(k)
            pub_info.publish(info)
            client.spin_for(0.2)  # the info before the image (it applies from the next one)
            pub_imu.publish(_imu(k))
            pub_img.publish(_image(k, frames[k]))
            client.wait_for(lambda n=k + 1: len(fixes) >= n, timeout=10,
                            what=f"camera fix for frame {k}")
    err = [math.hypot(m.pose.pose.position.x - _pose(k)[0],
                      m.pose.pose.position.y - _pose(k)[1]) for k, m in enumerate(fixes)]
    print(f"fix errors with the new intrinsics [mm]: {[round(e * 1e3, 2) for e in err]}")
    assert max(err) <= 0.01
