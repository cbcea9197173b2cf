"""The localization node (``localization``): camera fixes + IMU -> EKF -> ``odom``.

Subscribes
    ``camera/image_raw`` (``sensor_msgs/Image``: mono8, bgr8 or rgb8), ``camera/camera_info``
    (``sensor_msgs/CameraInfo``, ``plumb_bob``: intrinsics and image size, the placement comes
    from the ``camera.*`` parameters), ``imu/data`` (``sensor_msgs/Imu``: yaw from
    ``orientation`` -- any full quaternion, e.g. a 3DM-GX5 driver's, its Z-Y-X yaw is used --
    and ``angular_velocity.z``), ``thrusters/wrench_applied`` (only with
    ``localization.process_model = dynamic``).
Publishes
    ``localization/camera_fix`` (``geometry_msgs/PoseWithCovarianceStamped`` in ``pool``: the raw
    fix of one frame, stamp = image stamp; unmeasured axes carry variance
    :data:`~bsr_localization.detection.UNKNOWN_VARIANCE`), ``odom`` (``nav_msgs/Odometry``: pose
    in ``pool``, twist ``(u, r)`` in ``base_link``, planar covariances of the filter, stamp =
    image stamp) and ``/diagnostics``.

Per image (stamp ``t``)
    1. an image stamped before the last processed one is dropped (no output); one stamped
       exactly like it (a republished frame, e.g. the simulator's t_0 while it waits for its
       observers) gets the same ``camera_fix`` and ``odom`` again, so a late subscriber
       gets them too;
    2. the IMU readings stamped up to ``t`` are fused in time order, each stamp once (readings
       stamped later wait for the next image). If IMU readings are arriving (one within the
       last 0.5 s) but none is stamped ``>= t`` yet, the image waits up to
       ``localization.imu_wait_s`` of wall time for it, so a lockstep run fuses the same
       readings whatever the delivery order;
    3. :func:`~bsr_localization.detection.fix_from_image` -> ``camera_fix`` -> gated EKF
       update (:class:`~bsr_localization.kalman.PoseEKF`); a missed detection (or an
       unreadable image) only predicts;
    4. exactly one ``odom`` for ``t``, as soon as the filter is initialized (the first fix).
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseWithCovarianceStamped, WrenchStamped
from nav_msgs.msg import Odometry
from numpy.typing import NDArray
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import CameraInfo, Image, Imu

from bsr_model.config import ConfigError, Param, validate
from bsr_model.params import MODEL_PARAMS, ModelParams
from bsr_ros.cdr import (
    ImageView,
    ImuView,
    check_stamp_ns,
    image_from_cdr,
    imu_from_cdr,
    odometry_cdr,
    pose_with_covariance_stamped_cdr,
)
from bsr_ros.convert import (
    make_diagnostic_array,
    make_diagnostic_status,
    quaternion_to_yaw,
    stamp_to_ns,
    wrap_angle,
)
from bsr_ros.node_main import run
from bsr_ros.params import declare_and_validate
from bsr_ros.qos import command_qos, diagnostics_qos, sensor_qos

from .camera import CAMERA_PARAMS, CameraModel, CameraSettings
from .detection import (
    DETECTION_PARAMS,
    MARKER_PARAMS,
    UNKNOWN_VARIANCE,
    CameraFix,
    DetectionSettings,
    MarkerGeometry,
    fix_from_image,
)
from .kalman import LOCALIZATION_PARAMS, Estimate, LocalizationSettings, PoseEKF

__all__ = ["LOCALIZATION_NODE_PARAMS", "NODE_NAME", "LocalizationNode",
           "LocalizationNodeSettings", "image_to_array", "imu_reading", "main"]

NODE_NAME = "localization"
_IMU_BUFFER = 2000
#: In sim-time (lockstep) mode an image waits at least this long for its IMU reading [s]
#: (as long as the simulator's default lockstep wait: graph stalls of over 1 s were seen here).
_LOCKSTEP_IMU_WAIT_S = 5.0
#: An image waits for its IMU reading only if a reading arrived within this wall time [s].
_IMU_ALIVE_S = 0.5

#: Declared node parameters (the filter's: :data:`bsr_localization.kalman.LOCALIZATION_PARAMS`).
LOCALIZATION_NODE_PARAMS: tuple[Param, ...] = (
    Param("localization.use_camera_info", True, "take intrinsics and image size from "
          "camera/camera_info when it arrives (else only the camera.* parameters)", kind="bool"),
    Param("localization.imu_wait_s", 0.05, "longest wall time an image waits for the IMU "
          "reading of its stamp while IMU readings are arriving (0: never wait) [s]",
          lo=0.0, hi=1.0),
    Param("localization.imu_yaw_offset_rad", 0.0, "added to the IMU's yaw to give the heading "
          "in pool (0 when the IMU's reference is pool +x, as in the sim) [rad]",
          lo=-2.0 * math.pi, hi=2.0 * math.pi),
    Param("localization.diagnostics_period_s", 1.0, "period of the /diagnostics status [s]",
          lo=0.05, hi=60.0),
    Param("localization.search_half_px", 48, "half size of the window around the predicted "
          "marker searched first; the whole image when it gives no fix (0: always the whole "
          "image) [px]", kind="int", lo=0, hi=10000),
)
_NODE_NAMES = {p.name for p in LOCALIZATION_NODE_PARAMS}
_FILTER_NAMES = {p.name for p in LOCALIZATION_PARAMS}


@dataclass(frozen=True)
class LocalizationNodeSettings:
    """Frozen node settings (meanings: :data:`LOCALIZATION_NODE_PARAMS`)."""

    use_camera_info: bool = True
    imu_wait_s: float = 0.05
    imu_yaw_offset_rad: float = 0.0
    diagnostics_period_s: float = 1.0
    search_half_px: int = 48

    def __post_init__(self) -> None:
        validate(LOCALIZATION_NODE_PARAMS, {f"localization.{k}": getattr(self, k) for k in (
            "use_camera_info", "imu_wait_s", "imu_yaw_offset_rad", "diagnostics_period_s",
            "search_half_px")}, where="LocalizationNodeSettings")

    @classmethod
    def from_flat(cls, values: Mapping[str, Any], where: str = "") -> LocalizationNodeSettings:
        """Build from dotted names; only this node's ``localization.*`` keys are read."""
        c = validate(LOCALIZATION_NODE_PARAMS,
                     {k: v for k, v in values.items() if k in _NODE_NAMES}, where=where)
        return cls(**{k.split(".", 1)[1]: v for k, v in c.items()})


def image_to_array(msg: Any) -> NDArray[np.uint8]:
    """A ``sensor_msgs/Image`` (or a :class:`bsr_ros.cdr.ImageView` of one) as mono8 ``(H, W)``
    or bgr8 ``(H, W, 3)`` uint8 array.

    Raises
    ------
    ValueError
        Unsupported encoding, or a data length that does not match ``height * step``.
    """
    enc = str(msg.encoding).lower()
    channels = {"mono8": 1, "8uc1": 1, "bgr8": 3, "rgb8": 3, "8uc3": 3}.get(enc)
    if channels is None:
        raise ValueError(f"unsupported image encoding '{msg.encoding}' (mono8, bgr8, rgb8)")
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    if step < w * channels:
        raise ValueError(f"image step {step} is below width {w} x {channels} channel(s)")
    try:  # bytes, array.array('B') (rclpy's uint8[]), memoryview: no copy
        buf = np.frombuffer(msg.data, dtype=np.uint8)
    except TypeError:  # a plain list
        buf = np.asarray(msg.data, dtype=np.uint8)
    if buf.size != h * step:
        raise ValueError(f"image data has {buf.size} bytes, expected height {h} x step {step}")
    rows = buf.reshape(h, step)[:, : w * channels]
    if channels == 1:
        return rows
    img = rows.reshape(h, w, 3)
    return img[:, :, ::-1] if enc == "rgb8" else img


def imu_reading(msg: Any, yaw_offset_rad: float = 0.0) -> tuple[float | None, float | None]:
    """``(yaw [rad] in pool, yaw rate [rad/s])`` of a ``sensor_msgs/Imu`` (or its
    :class:`bsr_ros.cdr.ImuView`, which has the same field names); either is ``None``
    when the message marks it as absent (covariance[0] = -1), invalid or non-finite.

    The yaw is the Z-Y-X Euler yaw of the full orientation quaternion plus ``yaw_offset_rad``.
    """
    yaw: float | None = None
    if float(msg.orientation_covariance[0]) != -1.0:
        try:
            yaw = wrap_angle(quaternion_to_yaw(msg.orientation) + yaw_offset_rad)
        except ValueError:
            yaw = None
    rate: float | None = None
    if float(msg.angular_velocity_covariance[0]) != -1.0:
        rate = float(msg.angular_velocity.z)
        if not math.isfinite(rate):
            rate = None
    return yaw, rate


def _cov6(diag3: NDArray) -> NDArray:
    """6x6 row-major pose covariance, flat float64 (36,): ``diag3`` (3x3 over x, y, yaw) on
    axes (0, 1, 5), the unmeasured z, roll, pitch at :data:`UNKNOWN_VARIANCE`."""
    out = np.diag([0.0, 0.0, UNKNOWN_VARIANCE, UNKNOWN_VARIANCE, UNKNOWN_VARIANCE, 0.0])
    idx = np.array([0, 1, 5])
    out[np.ix_(idx, idx)] = diag3
    return out.ravel()


class LocalizationNode(Node):
    """The ``localization`` node (see the module docstring)."""

    NODE_NAME = NODE_NAME

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        specs = (LOCALIZATION_NODE_PARAMS + LOCALIZATION_PARAMS + CAMERA_PARAMS
                 + DETECTION_PARAMS + MARKER_PARAMS + MODEL_PARAMS)
        values = declare_and_validate(self, specs)
        self.settings = s = LocalizationNodeSettings.from_flat(values)
        self.filter_settings = LocalizationSettings.from_flat(
            {k: v for k, v in values.items() if k in _FILTER_NAMES})
        self.base_camera = CameraSettings.from_flat(values)
        self.camera = CameraModel(self.base_camera)
        self.camera.tabulate_pixels()  # contour vertices are looked up (0.5 s)
        self.detection = DetectionSettings.from_flat(values)
        self.marker = MarkerGeometry.from_flat(values)
        self.ekf = PoseEKF(self.filter_settings, ModelParams.from_flat(values))

        self._pub_fix = self.create_publisher(PoseWithCovarianceStamped,
                                              "localization/camera_fix", sensor_qos(200))
        self._pub_odom = self.create_publisher(Odometry, "odom", sensor_qos())
        self._pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics",
                                               diagnostics_qos())
        # IMU first: when both are ready in one wait, the reading is taken before the image;
        # camera_info after the image (the odometry waits for the image, not for the info,
        # which repeats the same intrinsics; a change takes effect from the next image)
        # serialized too (bsr_ros.cdr.imu_from_cdr: rclpy's deserialization of a reading took
        # ~0.1 ms, and the image waits behind it when both are ready)
        self.create_subscription(Imu, "imu/data", self._on_imu_raw, sensor_qos(50), raw=True)
        # serialized (bsr_ros.cdr.image_from_cdr reads the pixels in place: rclpy's typed
        # take deserialized each frame into a C message and copied it into a Python array)
        self.create_subscription(Image, "camera/image_raw", self._on_image_raw, sensor_qos(2),
                                 raw=True)
        # serialized: a repetition of the last one (the same bytes after the header's stamp)
        # is recognised without deserializing it
        self.create_subscription(CameraInfo, "camera/camera_info", self._on_camera_info,
                                 sensor_qos(), raw=True)
        self._info_raw: bytes | None = None
        if self.filter_settings.process_model == "dynamic":
            self.create_subscription(WrenchStamped, "thrusters/wrench_applied",
                                     self._on_wrench, command_qos())

        self._t0_ns: int | None = None      # filter time origin (first stamp seen)
        self._imu: list[tuple[int, float | None, float | None]] = []
        self._imu_latest_ns: int | None = None
        self._imu_fused_ns: int | None = None  # stamp of the last fused IMU reading
        self._input_ns: int | None = None  # stamp of the last applied wrench (dynamic model)
        self._imu_wall = -math.inf  # time.monotonic() of the last IMU reading
        self._last_image_ns: int | None = None
        self._last_odom: bytes | None = None  # serialized
        self._last_fix: bytes | None = None  # serialized, of the last frame, or None
        self._pending: tuple[ImageView, float] | None = None  # image waiting for its IMU
        self._info_key: tuple | None = None
        self.counts: dict[str, int] = dict.fromkeys(
            ("images", "fixes", "missed", "bad_images", "old_frames", "repeated_frames",
             "odom", "imu", "imu_bad", "imu_repeated_or_old", "camera_info_rejected",
             "imu_waits_expired"), 0)
        self._last_problem = ""

        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._wait_timer = None
        self._lockstep = bool(self.get_parameter("use_sim_time").value)
        if s.imu_wait_s > 0:
            # in lockstep (sim time) the IMU reading of an image's stamp is certain to come and
            # the simulator waits for the answer anyway, so wait long enough that the fusion
            # never depends on the machine's load: runs stay deterministic
            wait = max(s.imu_wait_s, _LOCKSTEP_IMU_WAIT_S) if self._lockstep else s.imu_wait_s
            self._wait_timer = self.create_timer(wait, self._on_wait_expired,
                                                 clock=steady, autostart=False)
        self.create_timer(s.diagnostics_period_s, self._publish_diagnostics, clock=steady)
        self.get_logger().info(
            f"process model '{self.filter_settings.process_model}', camera "
            f"{self.camera.width}x{self.camera.height}, marker plane "
            f"{self.base_camera.marker_height_m} m, camera_info "
            f"{'used' if s.use_camera_info else 'ignored'}")

    # ------------------------------------------------------------------ time
    def _t(self, ns: int) -> float:
        """Filter time [s] of a stamp [ns] (relative to the first stamp, for precision)."""
        if self._t0_ns is None:
            self._t0_ns = ns
        return (ns - self._t0_ns) * 1e-9

    # ------------------------------------------------------------------ inputs
    def _on_camera_info(self, raw: bytes) -> None:
        if not self.settings.use_camera_info:
            return
        # CDR: 4 bytes of encapsulation, the stamp (8), then frame_id and the intrinsics
        if self._info_raw is not None and raw[12:] == self._info_raw:
            return
        self._info_raw = raw[12:]
        try:
            msg = deserialize_message(raw, CameraInfo)
        except Exception as exc:  # noqa: BLE001 - a malformed message is counted, not fatal
            self.counts["camera_info_rejected"] += 1
            self._last_problem = f"camera_info rejected: {exc}"
            return
        key = (tuple(msg.k), tuple(msg.d), msg.width, msg.height, msg.distortion_model)
        if key == self._info_key:
            return
        self._info_key = key
        try:
            cam = CameraSettings.from_camera_info(msg, base=self.base_camera)
        except (ConfigError, ValueError) as exc:
            self.counts["camera_info_rejected"] += 1
            self._last_problem = f"camera_info rejected: {exc}"
            self.get_logger().error(self._last_problem, throttle_duration_sec=5.0)
            return
        if cam != self.camera.settings:
            self.camera = CameraModel(cam)
            self.camera.tabulate_pixels()  # contour vertices are looked up (0.5 s)
            self.get_logger().info(f"camera intrinsics from camera_info: fx {cam.fx}, fy "
                                   f"{cam.fy}, cx {cam.cx}, cy {cam.cy}, "
                                   f"{cam.image_width}x{cam.image_height}")

    def _on_imu_raw(self, raw: bytes) -> None:
        try:
            view = imu_from_cdr(raw)
        except ValueError as exc:
            self._reject("imu_bad", f"IMU reading rejected: {exc}")
            return
        self._on_imu(view)

    def _on_imu(self, msg: Any) -> None:
        """An IMU reading: a ``sensor_msgs/Imu`` or its :class:`bsr_ros.cdr.ImuView`."""
        yaw, rate = imu_reading(msg, self.settings.imu_yaw_offset_rad)
        if yaw is None and rate is None:
            self.counts["imu_bad"] += 1
            return
        ns = msg.stamp_ns if isinstance(msg, ImuView) else stamp_to_ns(msg.header.stamp)
        self.counts["imu"] += 1
        if (self._imu_fused_ns is not None and ns <= self._imu_fused_ns) or any(
                r[0] == ns for r in self._imu[-8:]):
            self.counts["imu_repeated_or_old"] += 1  # e.g. the sim republishing t_0
        else:
            self._imu.append((ns, yaw, rate))
        if len(self._imu) > _IMU_BUFFER:
            del self._imu[: len(self._imu) - _IMU_BUFFER]
        self._imu_wall = time.monotonic()
        self._imu_latest_ns = ns if self._imu_latest_ns is None else max(self._imu_latest_ns, ns)
        self._after_input()

    def _after_input(self) -> None:
        """After a new IMU reading or applied wrench: process the held image if it can be
        now, else fuse ahead (lockstep) and prefetch the next time update."""
        if self._pending is not None and self._ready_for(self._pending[0]):
            self._process_pending()
        else:
            self._fuse_ahead()
            self._prefetch()

    def _prefetch(self) -> None:
        """Time-update the filter to the next held IMU reading now, while its image is still
        on the way (PoseEKF.prefetch: the fusion then reuses it, the same numbers)."""
        if self._imu and self._t0_ns is not None:
            self.ekf.prefetch(self._t(min(r[0] for r in self._imu)))

    def _on_wrench(self, msg: WrenchStamped) -> None:
        tau = (float(msg.wrench.force.x), float(msg.wrench.torque.z))
        if all(math.isfinite(v) for v in tau):
            ns = stamp_to_ns(msg.header.stamp)
            self.ekf.set_input(self._t(ns), tau)
            self._input_ns = ns if self._input_ns is None else max(self._input_ns, ns)
            self._after_input()

    def _input_missing(self, ns: int) -> bool:
        """Lockstep, dynamic model: the applied wrench that holds over the last interval up
        to the image stamp ``ns`` has not come yet (once any wrench has come: before that the
        filter runs with zero input, as without a driver)."""
        if self.filter_settings.process_model != "dynamic" or self._input_ns is None:
            return False
        # the start of the last interval the filter still has to cross to reach ns
        starts = [r[0] for r in self._imu if r[0] < ns]
        starts += [v for v in (self._last_image_ns, self._imu_fused_ns)
                   if v is not None and v < ns]
        return bool(starts) and self._input_ns < max(starts)

    def _ready_for(self, img: ImageView) -> bool:
        """The held image can be processed: its IMU reading (and in lockstep with the dynamic
        model its interval's applied wrench) came."""
        ns = img.stamp_ns
        if self._imu_latest_ns is None or self._imu_latest_ns < ns:
            return False
        return not (self._lockstep and self._input_missing(ns))

    def _fuse_ahead(self) -> None:
        """Lockstep: fuse buffered IMU readings now, before their image arrives.

        In lockstep the image of a stamp comes after its IMU reading and after every earlier
        image was processed, so fusing a reading at once is the same sequence of filter
        operations as fusing it when its image arrives (readings in stamp order, then the
        camera at the same stamp): the same numbers, but done while the simulator renders,
        off the loop's critical path. With the dynamic process model a reading waits for
        the applied wrench that holds from the filter's time on, as the camera path would
        have had it (it comes right after the command the simulator steps on).
        """
        if not self._lockstep or self._pending is not None or not self._imu \
                or self._last_image_ns is None:
            return
        dynamic = self.filter_settings.process_model == "dynamic"
        for r in sorted(self._imu, key=lambda r: r[0]):
            now_ns = max(self._last_image_ns, self._imu_fused_ns or self._last_image_ns)
            if dynamic and (self._input_ns is None or self._input_ns < now_ns):
                return
            self._fuse_imu_until(r[0])

    def _on_image_raw(self, raw: bytes) -> None:
        try:
            view = image_from_cdr(raw)
            check_stamp_ns(view.stamp_ns)  # the odometry will carry it
        except ValueError as exc:
            self._reject("bad_images", f"image rejected: {exc}")
            return
        self._on_image(view)

    def _reject(self, counter: str, problem: str) -> None:
        """Count an input that cannot be used and say why (log, throttled; diagnostics)."""
        self.counts[counter] += 1
        self._last_problem = problem
        self.get_logger().warning(problem, throttle_duration_sec=5.0)

    def _on_image(self, msg: ImageView) -> None:
        if self._pending is not None:  # a newer frame: do not hold the older one any longer
            self._process_pending()
        # its IMU reading (in lockstep also its interval's applied wrench) has not come yet
        not_ready = not self._ready_for(msg)
        if self._wait_timer is not None and not_ready and (
                self._lockstep or (self._imu_latest_ns is not None
                                   and time.monotonic() - self._imu_wall < _IMU_ALIVE_S)):
            self._pending = (msg, time.monotonic())
            self._wait_timer.reset()
            return
        self._process(msg)

    def _on_wait_expired(self) -> None:
        if self._pending is not None:
            self.counts["imu_waits_expired"] += 1
            self._process_pending()
        elif self._wait_timer is not None:
            self._wait_timer.cancel()

    def _process_pending(self) -> None:
        if self._wait_timer is not None:
            self._wait_timer.cancel()
        msg, _ = self._pending  # type: ignore[misc]
        self._pending = None
        self._process(msg)

    # ------------------------------------------------------------------ per image
    def _process(self, msg: ImageView) -> None:
        ns = msg.stamp_ns
        self.counts["images"] += 1
        if self._last_image_ns is not None and ns < self._last_image_ns:
            self.counts["old_frames"] += 1
            return
        if self._last_image_ns is not None and ns == self._last_image_ns:
            self.counts["repeated_frames"] += 1
            if self._last_odom is not None:  # odom first, as below
                self._pub_odom.publish(self._last_odom)
            if self._last_fix is not None:
                self._pub_fix.publish(self._last_fix)
            return
        self._last_image_ns = ns
        self._last_fix = None
        t = self._t(ns)
        self._fuse_imu_until(ns)
        fix = self._detect(msg, self._search_window(t))
        if fix is not None:
            self.counts["fixes"] += 1
            est = self.ekf.update_camera(t, fix)
        else:
            self.counts["missed"] += 1
            est = self.ekf.predict(t)
        if est is not None:  # odom first: the controller waits for it, not for the fix
            self._publish_odom(msg, est)
        if fix is not None:
            self._publish_fix(msg, fix)

    def _fuse_imu_until(self, ns: int) -> None:
        due = sorted((r for r in self._imu if r[0] <= ns), key=lambda r: r[0])
        self._imu = [r for r in self._imu if r[0] > ns]
        for r_ns, yaw, rate in due:
            self.ekf.update_imu(self._t(r_ns), yaw=yaw, yaw_rate=rate)
            self._imu_fused_ns = r_ns

    def _search_window(self, t: float) -> tuple[int, int, int, int] | None:
        """Pixel window around the filter's predicted marker position at ``t`` (None: whole
        image, while the filter is not tracking or the prediction is out of view)."""
        half = self.settings.search_half_px
        if half <= 0 or not self.ekf.initialized:
            return None
        est = self.ekf.predict(t)
        if est is None:
            return None
        z = self.camera.settings.marker_height_m
        u, v = self.camera.project_point(float(est.state[0]), float(est.state[1]), z)
        if not (math.isfinite(u) and math.isfinite(v)):
            return None
        u0, v0 = int(math.floor(u)) - half, int(math.floor(v)) - half
        u1, v1 = u0 + 2 * half + 1, v0 + 2 * half + 1
        if u1 <= 3 or v1 <= 3 or u0 >= self.camera.width - 3 or v0 >= self.camera.height - 3:
            return None
        return u0, v0, u1, v1

    def _detect(self, msg: ImageView, window: tuple[int, int, int, int] | None = None
                ) -> CameraFix | None:
        try:
            img = image_to_array(msg)
            return fix_from_image(img, self.camera, self.detection, self.marker, roi=window)
        except ValueError as exc:
            self._reject("bad_images", f"image rejected: {exc}")
            return None

    # ------------------------------------------------------------------ output
    def _publish_fix(self, img: ImageView, fix: CameraFix) -> None:
        # serialized (bsr_ros.cdr), as the odometry
        m = pose_with_covariance_stamped_cdr(
            img.stamp_ns, fix.x, fix.y, self.camera.settings.marker_height_m,
            fix.yaw if fix.yaw is not None else 0.0,
            _cov6(np.asarray(fix.covariance, dtype=float)))
        self._last_fix = m
        self._pub_fix.publish(m)

    def _publish_odom(self, img: ImageView, est: Estimate) -> None:
        # serialized here (bsr_ros.cdr): building the message in Python and rclpy's
        # conversion of it took ~0.2 ms of the loop's critical path
        P = np.asarray(est.covariance)
        odom = odometry_cdr(img.stamp_ns, est.state,
                            pose_covariance=P[:3, :3], twist_covariance=P[3:, 3:])
        self._last_odom = odom
        self.counts["odom"] += 1
        self._pub_odom.publish(odom)

    def _status(self) -> Any:
        c = self.counts
        level, message = "OK", "tracking"
        if not self.ekf.initialized:
            level, message = "WARN", "waiting for the first marker detection"
        elif c["images"] and c["missed"] > 0.5 * c["images"]:
            level, message = "WARN", f"marker missed in {c['missed']} of {c['images']} images"
        values: dict[str, Any] = dict(c)
        values.update({f"filter_{k}": v for k, v in self.ekf.counts.items()})
        if self._last_problem:
            values["last_problem"] = self._last_problem
        return make_diagnostic_status(self.get_fully_qualified_name(), level, message, values,
                                      hardware_id="bsr_localization")

    def _publish_diagnostics(self) -> None:
        self._pub_diag.publish(make_diagnostic_array(self.get_clock().now(), [self._status()]))


def main(args: list[str] | None = None) -> None:
    """Console entry point: ``bsr-localization --ros-args --params-file FILE -r __ns:=/bsr``."""
    run(LocalizationNode, args)


if __name__ == "__main__":
    main()
