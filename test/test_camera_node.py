"""Topic-level tests of the camera driver node (real processes over DDS, real OpenCV video).

The test writes a lossless video (FFV1 in AVI, which the installed OpenCV writes and reads back
bit for bit) of frames rendered by :class:`bsr_sim.camera_render.TopDownRenderer` for a known
pose sequence, replays it through the camera node into a localization node, and compares the
localization's camera fixes with the poses. The node stamps the replayed frames itself, so
frames are matched by order (and checked by content against the written ones).
"""

from __future__ import annotations

import math
import subprocess
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

pytest.importorskip("rclpy")

import rosproc  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from geometry_msgs.msg import PoseWithCovarianceStamped  # noqa: E402
from sensor_msgs.msg import CameraInfo, Image  # noqa: E402

from bsr_localization.calibrate import write_calibration_yaml  # noqa: E402
from bsr_localization.camera import CameraModel  # noqa: E402
from bsr_localization.camera_node import CaptureThread, convert_frame, open_source  # noqa: E402
from bsr_ros.procs import node_command  # noqa: E402
from bsr_ros.qos import diagnostics_qos, sensor_qos  # noqa: E402
from bsr_sim.camera_render import RenderSettings, TopDownRenderer  # noqa: E402

pytestmark = pytest.mark.timeout(60)
RosTestClient = rosproc.RosTestClient
ros_domain = rosproc.ros_domain  # fixtures
node_procs = rosproc.node_procs

N = 40
RATE_HZ = 20.0


def _pose(k: int) -> np.ndarray:
    """A lap through the reachable pool: ellipse around the centre, 9 deg per frame."""
    a = 2.0 * math.pi * k / N
    x = 1.75 + 1.3 * math.cos(a)
    y = 1.25 + 0.85 * math.sin(a)
    return np.array([x, y, a + math.pi / 2])


def _write_video(path: Path, frames: list[np.ndarray], fps: float = RATE_HZ) -> None:
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"FFV1"), fps, (w, h),
                             isColor=frames[0].ndim == 3)
    if not writer.isOpened():
        pytest.skip("this OpenCV cannot write FFV1 video")
    for f in frames:
        writer.write(f)
    writer.release()


def _gray(msg: Image) -> np.ndarray:
    return np.frombuffer(bytes(msg.data), np.uint8).reshape(msg.height, msg.step)[:, :msg.width]


def _frame_index(img: np.ndarray, frames: list[np.ndarray]) -> int:
    """Index of the one written frame equal to ``img`` (fails if none or several)."""
    same = [j for j, f in enumerate(frames) if np.array_equal(img, f)]
    assert len(same) == 1, f"received image equals written frame(s) {same}"
    return same[0]


def _status(diags: list, name: str = "/bsr/camera") -> dict[str, str] | None:
    for arr in reversed(diags):
        for st in arr.status:
            if st.name == name:
                return {kv.key: kv.value for kv in st.values} | {"_message": st.message}
    return None


def _params(tmp_path: Path, name: str, lines: dict[str, object]) -> Path:
    """A parameter file with a ``/**/camera`` section."""
    path = tmp_path / name
    body = "".join(f"    {k}: {v!r}\n" if isinstance(v, str) else
                   f"    {k}: {str(v).lower() if isinstance(v, bool) else v}\n"
                   for k, v in lines.items())
    path.write_text(f"/**/camera:\n  ros__parameters:\n{body}")
    return path


def test_replay_into_localization_gives_the_known_poses(ros_domain, node_procs, tmp_path):
    cam = CameraModel()
    renderer = TopDownRenderer(cam, settings=RenderSettings(noise_std=0.0), seed=0)
    frames = [renderer.render(_pose(k), noise=False) for k in range(N)]
    video = tmp_path / "replay.avi"
    _write_video(video, frames)
    calib = tmp_path / "camera.yaml"
    write_calibration_yaml(calib, cam.settings)  # the renderer's intrinsics, read back exactly
    params = _params(tmp_path, "camera.yaml.params", {
        "camera.device": str(video), "camera.rate_hz": RATE_HZ,
        "camera.calibration_file": str(calib), "camera.wait_for_subscribers": 2})

    node_procs.start_node("localization", "bsr_localization.localization_node")
    node_procs.wait_ready("localization", timeout=30)
    with RosTestClient(ros_domain, procs=node_procs) as client:
        images = client.subscribe("camera/image_raw", Image, qos=sensor_qos(50))
        infos = client.subscribe("camera/camera_info", CameraInfo, qos=sensor_qos(50))
        fixes = client.subscribe("localization/camera_fix", PoseWithCovarianceStamped,
                                 qos=sensor_qos(200))
        diags = client.subscribe("/diagnostics", DiagnosticArray, qos=diagnostics_qos())
        client.wait_for_publishers("localization/camera_fix")
        camera = node_procs.start_node("camera", "bsr_localization.camera_node",
                                       params_files=[params])
        node_procs.wait_ready("camera", timeout=30)
        client.wait_for(lambda: camera.returncode is not None, timeout=30,
                        what="the camera node to finish the replay", check_procs=False)
        assert camera.returncode == 0, camera.tail()
        # the camera node has exited (status 0): only the localization is watched from here
        client.procs = None
        node_procs["localization"].popen.poll()
        client.wait_for(lambda: len(images) >= N - 2 and len(fixes) >= N - 3, timeout=10,
                        what=f"{N} images and {N} camera fixes")
        client.wait_for(lambda: (s := _status(diags)) is not None
                        and s["frames_published"] == str(N), timeout=5,
                        what="the camera node's final diagnostics")
        client.spin_for(0.3)
        assert node_procs["localization"].returncode is None

    assert "end of video file" in camera.output()
    # every frame once, in order, bit for bit, mono8 at the calibration's size; a reliable
    # volatile reader can miss the very first frames while discovery completes (the node
    # waits 0.5 s after the match), so a missed leading frame is tolerated and reported
    assert all(m.encoding == "mono8" and (m.width, m.height) == (740, 500) for m in images)
    idx = [_frame_index(_gray(m), frames) for m in images]
    assert idx == list(range(idx[0], N)) and idx[0] <= 2, idx
    # stamps: the node clock, increasing at about the configured rate
    ns = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in images]
    dt = np.diff(ns) * 1e-9
    assert np.all(dt > 0)
    assert abs(float(np.median(dt)) - 1.0 / RATE_HZ) < 0.2 / RATE_HZ
    # camera info: the calibration file's intrinsics, with each image's stamp
    info_ns = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in infos]
    assert set(ns) <= set(info_ns) | set(ns[:2]) and set(info_ns) <= set(ns) | {min(info_ns)}
    assert list(infos[-1].k) == cam.K.ravel().tolist()
    assert list(infos[-1].d) == list(cam.settings.distortion)
    assert infos[-1].distortion_model == "plumb_bob" and infos[-1].header.frame_id == "camera"
    assert (infos[-1].width, infos[-1].height) == (740, 500)

    # one fix per image the localization received, matched to its frame by the image stamp
    frame_of = {t: k for t, k in zip(ns, idx, strict=True)}
    fix_k = [frame_of.get(m.header.stamp.sec * 10**9 + m.header.stamp.nanosec)
             for m in fixes]
    assert None not in fix_k and fix_k == sorted(set(fix_k)), fix_k
    assert len(fix_k) >= N - 3
    xy = np.array([[m.pose.pose.position.x, m.pose.pose.position.y] for m in fixes])
    truth = np.array([_pose(k)[:2] for k in fix_k])
    every = np.array([_pose(k)[:2] for k in range(N)])
    nearest = np.argmin(np.linalg.norm(xy[:, None, :] - every[None, :, :], axis=2), axis=1)
    assert nearest.tolist() == fix_k  # the position sequence agrees with the frame order
    err = np.linalg.norm(xy - truth, axis=1)
    rms = float(np.sqrt(np.mean(err**2)))
    yaw = np.array([2 * math.atan2(m.pose.pose.orientation.z, m.pose.pose.orientation.w)
                    for m in fixes])
    yaw_err = np.abs(np.remainder(yaw - np.array([_pose(k)[2] for k in fix_k]) + math.pi,
                                  2 * math.pi) - math.pi)
    status = _status(diags)
    print(f"replay -> localization: {len(images)} of {N} frames at the test client, "
          f"{len(fixes)} camera fixes; position RMS {rms * 1e3:.2f} mm, max "
          f"{err.max() * 1e3:.2f} mm, max yaw error {yaw_err.max():.4f} rad; published "
          f"at {status['rate_hz']} Hz (median period {np.median(dt) * 1e3:.1f} ms), "
          f"drops {status['drops']}")
    assert rms <= 0.01
    assert yaw_err.max() <= 0.1
    assert status["frames_captured"] == str(N) and status["drops"] == "0"
    assert status["read_errors"] == "0"


def test_looped_bgr8_replay(ros_domain, node_procs, tmp_path):
    cam = CameraModel()
    renderer = TopDownRenderer(cam, settings=RenderSettings(noise_std=0.0), seed=0)
    n = 6
    grays = [renderer.render(_pose(7 * k), noise=False) for k in range(n)]
    colour = [cv2.merge([g, cv2.add(g, 20), g // 2]) for g in grays]  # distinct channels
    video = tmp_path / "loop.avi"
    _write_video(video, colour)
    params = _params(tmp_path, "loop.params", {
        "camera.device": str(video), "camera.rate_hz": 40.0, "camera.loop": True,
        "camera.encoding": "bgr8", "camera.wait_for_subscribers": 1,
        "camera.diagnostics_period_s": 0.2})
    with RosTestClient(ros_domain, procs=node_procs) as client:
        images = client.subscribe("camera/image_raw", Image, qos=sensor_qos(50))
        diags = client.subscribe("/diagnostics", DiagnosticArray, qos=diagnostics_qos())
        node_procs.start_node("camera", "bsr_localization.camera_node", params_files=[params])
        node_procs.wait_ready("camera", timeout=30)
        client.wait_for(lambda: len(images) >= 3 * n, timeout=15, what=f"{3 * n} images")
        client.spin_for(0.2)
        client.wait_for(lambda: (s := _status(diags)) is not None and int(s["loops"]) >= 2,
                        timeout=5, what="diagnostics with 2 loops")
    idx = []
    for m in images:
        assert m.encoding == "bgr8" and m.step == 3 * m.width
        idx.append(_frame_index(np.frombuffer(bytes(m.data), np.uint8).reshape(
            m.height, m.width, 3), colour))
    assert idx[0] <= 2, idx  # see the replay test: a missed leading frame is tolerated
    assert all(b == (a + 1) % n for a, b in zip(idx, idx[1:], strict=False)), idx
    s = _status(diags)
    print(f"looped bgr8 replay: {s['frames_published']} frames, {s['loops']} loops, "
          f"{s['rate_hz']} Hz, drops {s['drops']}")
    assert s["drops"] == "0"


def test_frame_conversion() -> None:
    g = np.arange(12, dtype=np.uint8).reshape(3, 4)
    bgr = convert_frame(g, "bgr8")
    assert bgr.shape == (3, 4, 3) and all(np.array_equal(bgr[:, :, c], g) for c in range(3))
    assert np.array_equal(convert_frame(bgr, "mono8"), g)  # equal channels: grey back exactly
    px = np.zeros((1, 1, 3), np.uint8)
    px[0, 0] = (255, 0, 0)  # pure blue: 0.114 * 255
    assert convert_frame(px, "mono8")[0, 0] == 29
    with pytest.raises(ValueError, match="8 bit"):
        convert_frame(g.astype(np.uint16), "mono8")
    with pytest.raises(ValueError, match="encoding"):
        convert_frame(g, "rgb16")


def _run_node(ros_domain, params: Path) -> subprocess.CompletedProcess:
    argv = node_command("bsr_localization.camera_node", params_files=[params])
    return subprocess.run(argv, env=ros_domain, capture_output=True, text=True, timeout=30)


@pytest.mark.parametrize("device, expect", [
    ("/nonexistent/pool.avi", "no such video file"),
    ("/dev/video97", "no such camera device"),
    (97, "no camera with index 97"),  # an integer in the file: a device index
])
def test_bad_device_exits_nonzero_with_one_line(ros_domain, tmp_path, device, expect):
    res = _run_node(ros_domain, _params(tmp_path, "p.yaml", {"camera.device": device}))
    print(res.stderr)
    assert res.returncode == 2
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, res.stderr
    assert lines[0].startswith("camera: cannot open camera.device") and expect in lines[0]
    assert "ready" not in res.stdout


def test_frame_size_differing_from_the_calibration_exits(ros_domain, tmp_path):
    video = tmp_path / "small.avi"
    _write_video(video, [np.full((240, 320), 90, np.uint8)] * 3)
    res = _run_node(ros_domain, _params(tmp_path, "p.yaml", {"camera.device": str(video)}))
    assert res.returncode == 2
    assert "delivers 320x240 frames but the camera info is 740x500" in res.stderr


@pytest.mark.parametrize("key, value", [
    ("camera.rate_hz", -1.0),
    ("camera.encoding", "rgb16"),
    ("camera.devise", "0"),
    ("camera.calibration_file", "/nonexistent/camera.yaml"),
    ("camera.fx", "fast"),
])
def test_bad_params_file_exits_nonzero_naming_the_key(ros_domain, tmp_path, key, value):
    res = _run_node(ros_domain, _params(tmp_path, "bad.yaml", {key: value}))
    assert res.returncode != 0
    assert key in res.stderr, res.stderr


def test_capture_thread_live_keeps_the_newest_frame_and_times_out(tmp_path):
    """A live source read faster than it is taken: the newest frame wins, the rest are drops;
    a source that stops delivering ends with an error after the read timeout (a video file
    read as a live source stands in for the device: after its last frame reads fail)."""
    frames = [np.full((48, 64), 10 * k, np.uint8) for k in range(12)]
    video = tmp_path / "live.avi"
    _write_video(video, frames)
    cap, kind = open_source(str(video))
    assert kind == "file"
    ticks = iter(range(1000, 10**6))
    thread = CaptureThread(cap, live=True, clock_ns=lambda: next(ticks), read_timeout_s=0.3,
                           name="test source")
    try:
        deadline = time.monotonic() + 10.0
        while thread.error is None and time.monotonic() < deadline:
            time.sleep(0.01)  # bounded poll (deadline above)
        assert thread.error is not None and "no frame for" in thread.error
        frame = thread.take()
        assert frame is not None and frame.seq == 11 and frame.stamp_ns is not None
        assert np.array_equal(cv2.cvtColor(frame.image, cv2.COLOR_BGR2GRAY), frames[11])
        assert thread.frames_read == 12 and thread.drops == 11 and thread.read_errors > 0
        assert thread.take() is None  # taken once
    finally:
        thread.stop()


def test_replay_thread_hands_over_every_frame_and_loops(tmp_path):
    frames = [np.full((48, 64), 20 * k, np.uint8) for k in range(5)]
    video = tmp_path / "replay.avi"
    _write_video(video, frames)
    cap, _ = open_source(str(video))
    thread = CaptureThread(cap, live=False, loop=True, name="test replay")
    got = []
    try:
        deadline = time.monotonic() + 10.0
        while len(got) < 12 and time.monotonic() < deadline:
            f = thread.take()
            if f is None:
                time.sleep(0.002)  # bounded poll (deadline above)
                continue
            assert f.stamp_ns is None  # a replay is stamped when it is published
            got.append(int(f.image[0, 0, 0]) // 20)
    finally:
        thread.stop()
    assert got == [k % 5 for k in range(12)]
    assert thread.drops == 0 and thread.loops == 2
