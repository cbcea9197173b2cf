"""The camera driver node (``camera``): an OpenCV capture -> ``camera/image_raw`` + ``camera_info``.

On the robot this node replaces the simulator's synthetic camera; nothing downstream changes.

Source (``camera.device``)
    * a device index (``"0"`` -> ``/dev/video0``; an integer in a parameter file or on the
      command line is accepted too) or a device path (``/dev/video0``): a **live** camera,
      asked for ``camera.image_width`` x ``camera.image_height`` at ``camera.rate_hz``;
    * a video file (any container/codec the installed OpenCV reads, e.g. FFV1 in ``.avi``):
      a **replay**, one frame per tick at ``camera.rate_hz``, from the start again at its end
      with ``camera.loop``, else the node exits 0 after the last frame;
    * a GStreamer pipeline ending in ``appsink`` (any string containing ``!``; e.g. a Jetson
      CSI camera through ``nvarguscamerasrc``), live, if OpenCV was built with GStreamer.
Publishes
    ``camera/image_raw`` (``sensor_msgs/Image``, ``camera.encoding`` mono8 or bgr8, frame
    ``camera.frame_id``), ``camera/camera_info`` (``sensor_msgs/CameraInfo``, ``plumb_bob``,
    same stamp, from ``camera.calibration_file`` if set -- a ROS camera calibration YAML as
    ``bsr-camera-calibrate intrinsics`` writes it -- else from the ``camera.*`` intrinsics),
    both reliable keep-last 2 like the simulator's camera, and ``/diagnostics`` (frames
    captured and published, drops, read errors, measured rate).
Stamps
    The node clock (sim time with ``use_sim_time``): for a live camera the time the frame was
    read from the driver (OpenCV asks V4L2 for a one-frame buffer where the driver allows it,
    so this is the end of the transfer, not of the exposure); for a replay the tick that
    releases the frame.
Never blocks
    A background thread owns the ``cv2.VideoCapture``: for a live camera it reads as fast as
    the device delivers and keeps only the newest frame (a frame replaced before a tick took it
    counts as a drop); for a replay it decodes one frame ahead. The steady-clock timer at
    ``camera.rate_hz`` only takes the waiting frame, converts it and publishes.
Start and stop
    A source that cannot be opened ends the node before ``ready`` with one line naming
    ``camera.device`` and exit status 2 (so does a bad parameter, named); a frame size that
    differs from the camera info's ``width`` x ``height`` ends it with status 2 at the first
    frame; a live camera silent for ``camera.read_timeout_s`` ends it with status 1. With
    ``camera.wait_for_subscribers`` = n nothing is published until n subscriptions of
    ``camera/image_raw`` are matched (and then 0.5 s more, for the subscribers' side of the
    discovery), so a replay does not lose its first frames to discovery.

Parameters: :data:`CAMERA_NODE_PARAMS` (this node's own; put them in its section,
``/**/camera:``, since the other nodes refuse unknown keys) plus the shared
:data:`~bsr_localization.camera.CAMERA_PARAMS` (intrinsics and image size).
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from numpy.typing import NDArray
from rclpy.clock import Clock, ClockType
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import CameraInfo, Image

from bsr_model.config import ConfigError, Param, validate
from bsr_ros.convert import make_diagnostic_array, make_diagnostic_status, ns_to_stamp
from bsr_ros.node_main import EXIT_CONFIG, EXIT_FAILURE, NodeExit, run
from bsr_ros.params import declare_and_validate
from bsr_ros.qos import diagnostics_qos, sensor_qos

from .camera import CAMERA_PARAMS, CameraModel, CameraSettings

__all__ = [
    "CAMERA_NODE_PARAMS",
    "NODE_NAME",
    "CameraNode",
    "CameraNodeSettings",
    "CaptureThread",
    "Frame",
    "SourceError",
    "classify_source",
    "convert_frame",
    "main",
    "open_source",
]

NODE_NAME = "camera"

#: Declared parameters of the camera node (besides :data:`CAMERA_PARAMS`).
CAMERA_NODE_PARAMS: tuple[Param, ...] = (
    Param("camera.device", "0", "video source: a device index ('0' is /dev/video0), a device "
          "path, a video file to replay, or a GStreamer pipeline (contains '!')", kind="str"),
    Param("camera.rate_hz", 20.0, "publishing rate [Hz]; a video file is replayed one frame "
          "per tick", lo=0.1, hi=500.0),
    Param("camera.loop", False, "video file: start again at its end (else the node exits 0 "
          "after the last frame)", kind="bool"),
    Param("camera.encoding", "mono8", "encoding of camera/image_raw", kind="str",
          choices=("mono8", "bgr8")),
    Param("camera.calibration_file", "", "ROS camera calibration YAML with the intrinsics "
          "and image size for camera/camera_info (empty: the camera.* parameters)", kind="str"),
    Param("camera.frame_id", "camera", "header.frame_id of the image and the camera info",
          kind="str"),
    Param("camera.wait_for_subscribers", 0, "publish nothing until this many subscriptions "
          "of camera/image_raw are matched (0: start at once)", kind="int", lo=0, hi=1000),
    Param("camera.read_timeout_s", 5.0, "a live camera that delivers no frame for this long "
          "ends the node with exit status 1 [s]", lo=0.1, hi=3600.0),
    Param("camera.diagnostics_period_s", 1.0, "period of the /diagnostics status [s]",
          lo=0.05, hi=60.0),
)
_NODE_NAMES = {p.name for p in CAMERA_NODE_PARAMS}
_RATE_WINDOW_S = 2.0  #: the measured publishing rate averages over this wall time [s]
#: After ``camera.wait_for_subscribers`` are matched on this side, wait this long [s] before the
#: first frame: the subscriber's side of the discovery may still be under way, and a reliable
#: volatile reader that has not yet matched the writer misses what was sent before.
_SETTLE_S = 0.5


class SourceError(ConfigError):
    """The video source named by ``camera.device`` cannot be opened or read."""


@dataclass(frozen=True)
class CameraNodeSettings:
    """Frozen camera node settings (meanings: :data:`CAMERA_NODE_PARAMS`)."""

    device: str = "0"
    rate_hz: float = 20.0
    loop: bool = False
    encoding: str = "mono8"
    calibration_file: str = ""
    frame_id: str = "camera"
    wait_for_subscribers: int = 0
    read_timeout_s: float = 5.0
    diagnostics_period_s: float = 1.0

    def __post_init__(self) -> None:
        flat = {f"camera.{f.name}": getattr(self, f.name) for f in fields(self)}
        for name, value in validate(CAMERA_NODE_PARAMS, flat,
                                    where="CameraNodeSettings").items():
            object.__setattr__(self, name.split(".", 1)[1], value)
        if not self.device.strip():
            raise ConfigError("parameter 'camera.device' must not be empty")

    @classmethod
    def from_flat(cls, values: Mapping[str, Any], where: str = "") -> CameraNodeSettings:
        """Build from dotted names; only this node's own ``camera.*`` keys are read."""
        c = validate(CAMERA_NODE_PARAMS, {k: v for k, v in values.items() if k in _NODE_NAMES},
                     where=where)
        return cls(**{k.split(".", 1)[1]: v for k, v in c.items()})


# ============================================================================ source
def classify_source(device: str) -> tuple[str, int | str]:
    """Which kind of source ``camera.device`` names.

    Returns
    -------
    (kind, target)
        ``("index", n)`` for a string of digits, ``("gstreamer", pipeline)`` for a string
        containing ``!``, ``("device", path)`` for a character device (or any path under
        ``/dev/``), ``("file", path)`` otherwise (a video file to replay).
    """
    text = str(device).strip()
    if text.isdigit():
        return "index", int(text)
    if "!" in text:
        return "gstreamer", text
    path = Path(text).expanduser()
    if text.startswith("/dev/") or path.is_char_device():
        return "device", str(path)
    return "file", str(path)


@contextlib.contextmanager
def _quiet_opencv() -> Iterator[None]:
    """Silence OpenCV's own log lines (a failed open prints several) for the block."""
    log = getattr(getattr(cv2, "utils", None), "logging", None)
    if log is None:
        yield
        return
    old = log.getLogLevel()
    log.setLogLevel(log.LOG_LEVEL_SILENT)
    try:
        yield
    finally:
        log.setLogLevel(old)


def open_source(device: str, width: int | None = None, height: int | None = None,
                rate_hz: float | None = None) -> tuple[cv2.VideoCapture, str]:
    """Open ``camera.device`` with OpenCV.

    Parameters
    ----------
    device : str
        See :func:`classify_source`.
    width, height : int, optional
        Frame size [px] to request from a live camera (a driver may ignore it).
    rate_hz : float, optional
        Frame rate [Hz] to request from a live camera.

    Returns
    -------
    (capture, kind)
        The opened ``cv2.VideoCapture`` and the kind of :func:`classify_source`.

    Raises
    ------
    SourceError
        The source does not exist or OpenCV cannot open it (one line, naming the key).
    """
    kind, target = classify_source(device)
    what = f"camera.device '{device}'"
    if kind == "file" and not Path(str(target)).is_file():
        raise SourceError(f"cannot open {what}: no such video file or camera device")
    if kind == "device" and not Path(str(target)).exists():
        raise SourceError(f"cannot open {what}: no such camera device")
    if kind == "gstreamer" and not _has_backend(cv2.CAP_GSTREAMER):
        raise SourceError(f"cannot open {what}: this OpenCV has no GStreamer support")
    api = {"index": cv2.CAP_ANY, "device": cv2.CAP_ANY, "file": cv2.CAP_ANY,
           "gstreamer": cv2.CAP_GSTREAMER}[kind]
    with _quiet_opencv():
        cap = cv2.VideoCapture(target, api)
        opened = cap.isOpened()
        if opened and kind in ("index", "device"):
            if width:
                cap.set(cv2.CAP_PROP_FRAME_WIDTH, float(width))
            if height:
                cap.set(cv2.CAP_PROP_FRAME_HEIGHT, float(height))
            if rate_hz:
                cap.set(cv2.CAP_PROP_FPS, float(rate_hz))
            cap.set(cv2.CAP_PROP_BUFFERSIZE, 1.0)  # newest frame, not a queued old one
    if not opened:
        cap.release()
        hint = {"index": f"no camera with index {target} (is /dev/video{target} present and "
                         "free?)",
                "device": "the device exists but does not deliver video (busy, or not a "
                          "capture node?)",
                "file": "OpenCV cannot decode this file",
                "gstreamer": "the pipeline does not start"}[kind]
        raise SourceError(f"cannot open {what}: {hint}")
    return cap, kind


def _has_backend(api: int) -> bool:
    reg = getattr(cv2, "videoio_registry", None)
    if reg is None:  # pragma: no cover - very old OpenCV
        return True
    try:
        return bool(reg.hasBackend(api))
    except (AttributeError, cv2.error):  # pragma: no cover
        return True


def convert_frame(frame: NDArray, encoding: str) -> NDArray[np.uint8]:
    """A captured frame as a mono8 ``(H, W)`` or bgr8 ``(H, W, 3)`` C-contiguous array.

    Parameters
    ----------
    frame : ndarray, uint8
        ``(H, W)`` grey, ``(H, W, 3)`` BGR or ``(H, W, 4)`` BGRA, as OpenCV delivers.
    encoding : {"mono8", "bgr8"}

    Raises
    ------
    ValueError
        Another dtype, shape or encoding.
    """
    a = np.asarray(frame)
    if a.dtype != np.uint8:
        raise ValueError(f"frame must be 8 bit, got {a.dtype}")
    channels = 1 if a.ndim == 2 else (a.shape[2] if a.ndim == 3 else 0)
    if channels not in (1, 3, 4):
        raise ValueError(f"frame must be (H, W), (H, W, 3) or (H, W, 4), got shape {a.shape}")
    if a.ndim == 3 and channels == 1:
        a = a[:, :, 0]
    if encoding == "mono8":
        out = a if channels == 1 else cv2.cvtColor(
            a, cv2.COLOR_BGR2GRAY if channels == 3 else cv2.COLOR_BGRA2GRAY)
    elif encoding == "bgr8":
        out = a if channels == 3 else cv2.cvtColor(
            a, cv2.COLOR_GRAY2BGR if channels == 1 else cv2.COLOR_BGRA2BGR)
    else:
        raise ValueError(f"encoding must be 'mono8' or 'bgr8', got {encoding!r}")
    return np.ascontiguousarray(out)


@dataclass(frozen=True)
class Frame:
    """One captured frame.

    Attributes
    ----------
    image : ndarray
        As OpenCV returned it.
    seq : int
        Number of the frame since the start (0, 1, ...).
    stamp_ns : int or None
        Capture time on the node clock [ns] (live sources); ``None`` for a replay, stamped
        when it is released.
    """

    image: NDArray
    seq: int
    stamp_ns: int | None


class CaptureThread:
    """Read a ``cv2.VideoCapture`` in a background thread; :meth:`take` never blocks.

    Parameters
    ----------
    capture : cv2.VideoCapture
        An opened capture (the thread owns it and releases it in :meth:`stop`).
    live : bool
        Live camera: read continuously, keep the newest frame, count replaced ones as
        drops, stamp each frame with ``clock_ns()`` when it is read. Replay (``False``):
        decode one frame ahead and wait until it is taken; no drops.
    loop : bool
        Replay: seek to the first frame at the end of the file (else :attr:`eof` is set).
    clock_ns : callable, optional
        Time source for live stamps [ns] (default ``time.monotonic_ns``).
    read_timeout_s : float
        Live: no frame for this long sets :attr:`error`.
    name : str
        Source name for messages.
    """

    def __init__(self, capture: cv2.VideoCapture, live: bool, loop: bool = False,
                 clock_ns: Callable[[], int] | None = None, read_timeout_s: float = 5.0,
                 name: str = "camera") -> None:
        self._cap = capture
        self.live = bool(live)
        self.loop = bool(loop)
        self._clock_ns = clock_ns or time.monotonic_ns
        self.read_timeout_s = float(read_timeout_s)
        self.name = name
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._slot: Frame | None = None
        #: frames read from the source
        self.frames_read = 0
        #: live frames replaced before they were taken
        self.drops = 0
        #: failed reads of a live source
        self.read_errors = 0
        #: times a replay started again from the first frame
        self.loops = 0
        #: the replay has delivered its last frame (and it was taken or is waiting)
        self.eof = False
        #: why the thread stopped reading (``None`` while it is fine)
        self.error: str | None = None
        self._thread = threading.Thread(target=self._run, name=f"capture {name}", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ consumer side
    def take(self) -> Frame | None:
        """The frame waiting to be published (``None`` if none is new); never blocks."""
        with self._cond:
            f, self._slot = self._slot, None
            if f is not None:
                self._cond.notify_all()
            return f

    @property
    def finished(self) -> bool:
        """A replay without loop has delivered its last frame and it has been taken."""
        with self._cond:
            return self.eof and self._slot is None

    def stop(self, timeout: float = 2.0) -> None:
        """Stop reading, join the thread (at most ``timeout`` [s]) and release the capture."""
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        self._thread.join(timeout)
        if not self._thread.is_alive():
            self._cap.release()

    # ------------------------------------------------------------------ thread
    def _run(self) -> None:
        try:
            if self.live:
                self._run_live()
            else:
                self._run_replay()
        except cv2.error as exc:  # a driver or decoder failure: report, do not crash
            text = " ".join(str(exc).split())
            with self._cond:
                self.error = f"{self.name}: OpenCV error while reading: {text}"

    def _run_live(self) -> None:
        last_ok = time.monotonic()
        while not self._stop.is_set():
            ok, img = self._cap.read()
            now = time.monotonic()
            if not ok or img is None:
                self.read_errors += 1
                if now - last_ok > self.read_timeout_s:
                    with self._cond:
                        self.error = (f"{self.name}: no frame for {now - last_ok:.1f} s "
                                      f"(camera.read_timeout_s = {self.read_timeout_s})")
                    return
                self._stop.wait(0.01)  # back off before retrying the driver
                continue
            last_ok = now
            stamp = self._clock_ns()
            with self._cond:
                if self._slot is not None:
                    self.drops += 1
                self._slot = Frame(img, self.frames_read, stamp)
                self.frames_read += 1

    def _run_replay(self) -> None:
        while not self._stop.is_set():
            ok, img = self._cap.read()
            if not ok or img is None:
                if self.frames_read == 0:
                    with self._cond:
                        self.error = f"{self.name}: the video file has no readable frame"
                    return
                if not self.loop:
                    with self._cond:
                        self.eof = True
                    return
                self._cap.set(cv2.CAP_PROP_POS_FRAMES, 0.0)
                ok, img = self._cap.read()
                if not ok or img is None:
                    with self._cond:
                        self.error = f"{self.name}: cannot rewind the video file"
                    return
                self.loops += 1
            with self._cond:
                while self._slot is not None and not self._stop.is_set():
                    self._cond.wait(0.5)
                if self._stop.is_set():
                    return
                self._slot = Frame(img, self.frames_read, None)
                self.frames_read += 1


# ============================================================================ node
class CameraNode(Node):
    """The ``camera`` node (see the module docstring)."""

    NODE_NAME = NODE_NAME

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        self._device_as_string()
        values = declare_and_validate(self, CAMERA_NODE_PARAMS + CAMERA_PARAMS)
        self.settings = s = CameraNodeSettings.from_flat(values)
        cam = CameraSettings.from_flat({k: v for k, v in values.items() if k not in _NODE_NAMES})
        if s.calibration_file:
            try:
                cam = CameraSettings.from_calibration_yaml(s.calibration_file, base=cam)
            except ConfigError as exc:
                raise ConfigError(f"parameter 'camera.calibration_file': {exc}") from exc
        self.camera_settings = cam
        self._info = CameraInfo(**CameraModel(cam).to_camera_info())
        self._info.header.frame_id = s.frame_id

        cap, self.source_kind = open_source(s.device, cam.image_width, cam.image_height,
                                            s.rate_hz)
        self._live = self.source_kind != "file"
        self._capture = CaptureThread(cap, live=self._live, loop=s.loop,
                                      clock_ns=lambda: self.get_clock().now().nanoseconds,
                                      read_timeout_s=s.read_timeout_s, name=s.device)

        self._pub_image = self.create_publisher(Image, "camera/image_raw", sensor_qos(2))
        self._pub_info = self.create_publisher(CameraInfo, "camera/camera_info", sensor_qos(2))
        self._pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics",
                                               diagnostics_qos())
        self.published = 0
        self.idle_ticks = 0  # ticks without a new frame, after the first
        self._drops_at_start: int | None = None
        self._size_checked = False
        self._publish_times: deque[float] = deque()
        self._last_problem = ""
        self._waiting_logged = False
        self._matched_at: float | None = None
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._tick_timer = self.create_timer(1.0 / s.rate_hz, self._on_tick, clock=steady)
        self.create_timer(s.diagnostics_period_s, self._publish_diagnostics, clock=steady)
        src = {"index": "camera index", "device": "camera device", "file": "video file",
               "gstreamer": "GStreamer pipeline"}[self.source_kind]
        self.get_logger().info(
            f"{src} '{s.device}' at {s.rate_hz} Hz, {s.encoding}, camera info "
            f"{cam.image_width}x{cam.image_height} from "
            f"{s.calibration_file or 'the camera.* parameters'}"
            f"{', looping' if s.loop and not self._live else ''}")

    def _device_as_string(self) -> None:
        """Accept ``camera.device: 0`` (an integer) as the device index ``"0"``."""
        # rclpy keeps the overrides in this mapping (see bsr_ros.params._overrides)
        overrides = getattr(self, "_parameter_overrides", None)
        p = overrides.get("camera.device") if isinstance(overrides, dict) else None
        if p is not None and p.type_ == Parameter.Type.INTEGER:
            overrides["camera.device"] = Parameter("camera.device", Parameter.Type.STRING,
                                                   str(p.value))

    # ------------------------------------------------------------------ publishing
    def _on_tick(self) -> None:
        cap = self._capture
        if cap.error is not None:
            self._fail(EXIT_FAILURE, cap.error)
        if self.published == 0 and not self._subscribers_ready():
            return
        if self._drops_at_start is None:
            self._drops_at_start = cap.drops
        frame = cap.take()
        if frame is None:
            if cap.finished:
                self._finish()
            if self.published:
                self.idle_ticks += 1
            return
        if not self._size_checked:
            self._size_checked = True
            h, w = frame.image.shape[:2]
            if (w, h) != (self._info.width, self._info.height):
                self._fail(EXIT_CONFIG, (
                    f"camera.device '{self.settings.device}' delivers {w}x{h} frames but the "
                    f"camera info is {self._info.width}x{self._info.height} (camera.image_width/"
                    f"camera.image_height or camera.calibration_file)"))
        try:
            img = convert_frame(frame.image, self.settings.encoding)
        except ValueError as exc:
            self._fail(EXIT_FAILURE, f"camera.device '{self.settings.device}': {exc}")
        ns = frame.stamp_ns if frame.stamp_ns is not None else self.get_clock().now().nanoseconds
        stamp = ns_to_stamp(ns)
        msg = Image()
        msg.header.stamp = stamp
        msg.header.frame_id = self.settings.frame_id
        msg.height, msg.width = int(img.shape[0]), int(img.shape[1])
        msg.encoding = self.settings.encoding
        msg.is_bigendian = 0
        msg.step = int(img.strides[0])
        msg.data = img.tobytes()
        self._info.header.stamp = stamp
        self._pub_info.publish(self._info)
        self._pub_image.publish(msg)
        self.published += 1
        now = time.monotonic()
        self._publish_times.append(now)
        while self._publish_times and now - self._publish_times[0] > _RATE_WINDOW_S:
            self._publish_times.popleft()

    def _subscribers_ready(self) -> bool:
        """``camera.wait_for_subscribers`` are matched, and have been for the settle time."""
        n = self.settings.wait_for_subscribers
        if n == 0:
            return True
        now = time.monotonic()
        if self._pub_image.get_subscription_count() < n:
            self._matched_at = None
            if not self._waiting_logged:
                self._waiting_logged = True
                self.get_logger().info(f"waiting for {n} subscriber(s) of camera/image_raw")
            return False
        if self._matched_at is None:
            self._matched_at = now
        return now - self._matched_at >= _SETTLE_S

    def measured_rate_hz(self) -> float:
        """Publishing rate over the last :data:`_RATE_WINDOW_S` seconds [Hz] (0 if idle)."""
        t = self._publish_times
        if len(t) < 2 or time.monotonic() - t[-1] > _RATE_WINDOW_S:
            return 0.0
        return (len(t) - 1) / max(t[-1] - t[0], 1e-9)

    def _finish(self) -> None:
        self._tick_timer.cancel()
        self._publish_diagnostics()
        self._flush()
        raise NodeExit(0, f"end of video file '{self.settings.device}' after "
                          f"{self.published} frames")

    def _fail(self, code: int, message: str) -> None:
        self._tick_timer.cancel()
        self._last_problem = message
        self._publish_diagnostics(error=message)
        self._flush()
        raise NodeExit(code, message)

    def _flush(self) -> None:
        for pub in (self._pub_image, self._pub_info, self._pub_diag):
            if not pub.wait_for_all_acked(Duration(seconds=2.0)):
                self.get_logger().warning(f"'{pub.topic_name}': not every subscriber "
                                          "acknowledged the last messages within 2 s")

    # ------------------------------------------------------------------ diagnostics
    def counters(self) -> dict[str, Any]:
        """Frames read and published, drops, read errors, loops, idle ticks."""
        cap = self._capture
        start = self._drops_at_start
        return {
            "frames_captured": cap.frames_read,
            "frames_published": self.published,
            "drops": 0 if start is None else cap.drops - start,
            "read_errors": cap.read_errors,
            "loops": cap.loops,
            "idle_ticks": self.idle_ticks,
        }

    def _status(self, error: str | None = None) -> Any:
        s = self.settings
        rate = self.measured_rate_hz()
        values: dict[str, Any] = {"source": s.device, "source_kind": self.source_kind,
                                  **self.counters(), "rate_hz": rate,
                                  "configured_rate_hz": s.rate_hz, "encoding": s.encoding,
                                  "width": self._info.width, "height": self._info.height}
        level, message = "OK", "streaming"
        if error is not None:
            level, message = "ERROR", error
        elif self.published == 0:
            level, message = "WARN", ("waiting for subscribers"
                                      if self._drops_at_start is None else "no frame yet")
        elif self._capture.finished:
            message = "end of video file"
        elif rate < 0.8 * s.rate_hz:
            level, message = "WARN", f"publishing at {rate:.1f} Hz of {s.rate_hz:g} Hz"
        if self._last_problem:
            values["last_problem"] = self._last_problem
        return make_diagnostic_status(self.get_fully_qualified_name(), level, message, values,
                                      hardware_id=f"camera {s.device}")

    def _publish_diagnostics(self, error: str | None = None) -> None:
        self._pub_diag.publish(make_diagnostic_array(self.get_clock().now(),
                                                     [self._status(error)]))

    def destroy_node(self) -> None:
        """Stop the capture thread and release the source, then destroy the node."""
        capture = getattr(self, "_capture", None)
        if capture is not None:
            capture.stop()
        super().destroy_node()


def main(args: list[str] | None = None) -> None:
    """Console entry point: ``bsr-camera-node --ros-args -r __ns:=/bsr --params-file FILE``."""
    run(CameraNode, args)


if __name__ == "__main__":
    main()
