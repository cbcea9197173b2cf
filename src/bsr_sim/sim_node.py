"""The simulator node (``simulator``): the plant of :mod:`bsr_sim.sim_core` on the topics of
the design contract.

Subscribes
    ``thrusters/command`` (``sensor_msgs/JointState``: names ``thruster_1..4``, effort = thrust
    [N], stamp = the stamp of the measurements it answers).
Publishes
    ``imu/data`` (``sensor_msgs/Imu``: yaw in ``orientation``, ``angular_velocity.z``,
    covariances from the noise settings), ``sim/ground_truth`` (``nav_msgs/Odometry``: pose in
    ``pool``, twist ``(u, r)`` in ``base_link``), ``camera/image_raw`` + ``camera/camera_info``
    (synthetic overhead camera, see :class:`CameraSeam`), ``/clock`` (lockstep only) and
    ``/diagnostics``.

Modes (``sim.mode``)
    ``lockstep``: at step k the node publishes the measurements stamped t_k (IMU, image, ground
    truth, in that order) and then ``/clock`` = t_k = k T, then waits for the
    ``thrusters/command`` stamped t_k, applies it over ``[t_k, t_k+1]`` and repeats. If no such
    command arrives within ``sim.lockstep_timeout_s`` of wall time, the step is taken with the
    last command and counted as a *miss*. Commands with another stamp are counted as stale (or
    early) and ignored. At start the t_0 measurements are republished every
    ``sim.start_republish_s`` until the first answer (the rest of the graph may still be
    discovering) that comes ``sim.start_settle_s`` or later after the node's start; if none
    comes within ``sim.start_timeout_s`` the node fails (exit 1). Stamps
    are exact integers of nanoseconds ``k * round(T * 1e9)``.
    ``realtime``: a steady-clock timer steps at 1/T with the latest command, or zero thrust if
    there is none or it is older than ``sim.command_timeout_s`` (steady clock); stamps are the
    node's clock (``use_sim_time`` must be false).

``sim.duration_s`` > 0: after the state at t = duration has been published the node publishes
a final diagnostic, prints ``simulator: finished ...`` and exits 0. A model divergence publishes
an ERROR diagnostic and exits 1 with the reason.
"""

from __future__ import annotations

import array
import math
import time
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry
from rclpy.clock import Clock, ClockType
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.serialization import serialize_message
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import CameraInfo, Image, Imu, JointState

from bsr_model.config import ConfigError, Param
from bsr_model.dynamics import ModelDivergence
from bsr_model.params import MODEL_PARAMS, ModelParams
from bsr_ros.cdr import ImuCdrWriter, joint_state_from_cdr, odometry_cdr, restamp_cdr
from bsr_ros.convert import make_diagnostic_array, make_diagnostic_status
from bsr_ros.node_main import EXIT_FAILURE, NodeExit, run
from bsr_ros.params import declare_and_validate
from bsr_ros.qos import clock_qos, command_qos, diagnostics_qos, sensor_qos
from bsr_thrusters.geometry import THRUSTER_PARAMS, ThrusterGeometry

from .sim_core import SIM_NODE_PARAMS, SIM_PARAMS, SimNodeSettings, SimSettings, Simulator

__all__ = ["NODE_NAME", "CameraSeam", "SimNode", "main", "parse_thruster_command"]

NODE_NAME = "simulator"
#: Variance floor in the Imu covariances (a zero variance would claim a perfect sensor) [rad^2].
_VAR_FLOOR = 1e-9
_NS = 1_000_000_000


def parse_thruster_command(got: Sequence[str], effort: Sequence[float],
                           names: tuple[str, ...]) -> np.ndarray:
    """Thrusts [N] in ``names`` order from a ``sensor_msgs/JointState``'s ``name`` and
    ``effort``.

    Raises
    ------
    ValueError
        Names missing or duplicated, efforts missing or not finite.
    """
    if len(got) == len(names) == len(effort) and tuple(got) == names:
        # the usual command: the geometry's names in its order (so no duplicates)
        thrusts = np.array(effort, dtype=float)
        if all(map(math.isfinite, thrusts.tolist())):
            return thrusts
    got = list(got)
    effort = list(effort)
    if len(got) != len(effort):
        raise ValueError(f"{len(got)} names but {len(effort)} efforts")
    if len(set(got)) != len(got):
        raise ValueError(f"duplicate names {got}")
    missing = [n for n in names if n not in got]
    if missing:
        raise ValueError(f"missing thruster(s) {missing} (got {got})")
    idx = {n: i for i, n in enumerate(got)}
    thrusts = np.array([effort[idx[n]] for n in names], dtype=float)
    if not np.all(np.isfinite(thrusts)):
        raise ValueError(f"non-finite thrust {thrusts.tolist()}")
    return thrusts


class CameraSeam:
    """Synthetic overhead camera: renders the robot's pose with
    :class:`bsr_sim.camera_render.TopDownRenderer` through the camera model of
    :mod:`bsr_localization.camera` and publishes ``camera/image_raw`` (mono8, frame
    ``camera``) and ``camera/camera_info`` (``plumb_bob``) with the measurement stamp.

    Its parameters: ``camera.*`` and ``marker.*`` (shared with localization, in ``/**``) and
    ``render.*`` (the simulator's own). If the camera modules cannot be imported (e.g. no
    OpenCV), the node runs without camera topics and says why in its log and diagnostics.
    """

    def __init__(self) -> None:
        self.available = False
        self.reason = ""
        self._renderer: Any = None
        self._last: tuple[int, Any] | None = None  # (stamp ns, image message) last published
        try:
            from bsr_localization import camera as cam_mod
            from bsr_localization import detection as det_mod
            from bsr_sim import camera_render as render_mod
        except ImportError as exc:
            self.reason = f"camera modules not importable ({exc})"
            return
        self._cam, self._det, self._render = cam_mod, det_mod, render_mod
        self.available = True

    def specs(self) -> tuple[Param, ...]:
        """The parameters the camera needs (empty when unavailable)."""
        if not self.available:
            return ()
        return (tuple(self._cam.CAMERA_PARAMS) + tuple(self._det.MARKER_PARAMS)
                + tuple(self._render.RENDER_PARAMS))

    def setup(self, node: Node, values: Mapping[str, Any], seed: int) -> None:
        """Build the renderer from validated ``values`` and create the publishers."""
        camera = self._cam.CameraModel(self._cam.CameraSettings.from_flat(values))
        marker = self._det.MarkerGeometry.from_flat(values)
        render = self._render.RenderSettings.from_flat(values)
        self._renderer = self._render.TopDownRenderer(camera, marker, render, seed=seed)
        info = CameraInfo(**camera.to_camera_info())
        info.header.frame_id = "camera"
        # serialized once; each frame's copy differs only by its stamp (bsr_ros.cdr)
        self._info_cdr = serialize_message(info)
        self._pub_image = node.create_publisher(Image, "camera/image_raw", sensor_qos(2))
        # two image messages, rendered into in place and used in turn: publishing copies a
        # message, so a frame needs no new array, no tobytes() and no array.array conversion;
        # the one not just published gets the next frame's scene and noise (prepare_next)
        # while the loop waits for the command, and the pose is drawn once it is known
        h, w = int(camera.height), int(camera.width)
        self._slots: list[tuple[Any, np.ndarray]] = []
        for _ in range(2):
            msg = Image()
            msg.header.frame_id = "camera"
            msg.height, msg.width, msg.step = h, w, w
            msg.encoding = "mono8"
            msg.is_bigendian = 0
            msg.data = array.array("B", bytes(h * w))
            self._slots.append((msg, np.frombuffer(msg.data, dtype=np.uint8).reshape(h, w)))
        self._slot = 0
        self._next: Any = None  # the prepared frame of slot self._slot, or None
        self._pub_info = node.create_publisher(CameraInfo, "camera/camera_info", sensor_qos())

    def publishers(self) -> list[Any]:
        """The camera's publishers (empty before :meth:`setup`)."""
        return [self._pub_image, self._pub_info] if self._renderer is not None else []

    def publish(self, stamp_ns: int, state: np.ndarray) -> None:
        """Render ``state`` (its pose ``[x, y, theta]``) and publish image and info stamped
        ``stamp_ns`` [ns] (an int in ``[0, 2^31)`` s).

        The same stamp again (the t_0 measurements republished while the graph starts)
        republishes the same frame: rendering draws pixel noise, and drawing it a
        wall-time-dependent number of times would make lockstep runs differ.
        """
        key = stamp_ns
        if self._last is not None and self._last[0] == key:
            self._pub_image.publish(self._last[1])
            self._pub_info.publish(restamp_cdr(self._info_cdr, key))
            return
        if self._next is None:
            self.prepare_next()
        msg, _ = self._slots[self._slot]
        self._renderer.draw(state[:3], self._next)
        self._next = None
        # the slot's own Time set in place (a new Time message took ~4 us)
        st = msg.header.stamp
        st.sec, st.nanosec = divmod(stamp_ns, _NS)
        self._pub_image.publish(msg)
        self._pub_info.publish(restamp_cdr(self._info_cdr, key))
        self._last = (key, msg)
        self._slot = 1 - self._slot

    def prepare_next(self) -> None:
        """Prepare the next frame's scene and noise (:meth:`TopDownRenderer.prepare`) in the
        slot that was not published last, if not done yet; ``publish`` finishes it."""
        if self._renderer is not None and self._next is None:
            self._next = self._renderer.prepare(self._slots[self._slot][1])


class SimNode(Node):
    """The ``simulator`` node (see the module docstring)."""

    NODE_NAME = NODE_NAME

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        self._camera = CameraSeam()
        specs = SIM_PARAMS + SIM_NODE_PARAMS + MODEL_PARAMS + THRUSTER_PARAMS
        values = declare_and_validate(self, specs + self._camera.specs())
        self.model = ModelParams.from_flat(values)
        self.settings = SimSettings.from_flat(values)
        # the Imu published serialized, its constant fields (frame id, covariances) written
        # once: setting the fields of an Imu message and rclpy's conversion of it took
        # ~0.1 ms of the critical path (the IMU is what the localization needs first)
        not_measured = np.zeros(9)
        not_measured[0] = -1.0
        self._imu_cdr = ImuCdrWriter(
            "base_link",
            *(np.diag([_VAR_FLOOR, _VAR_FLOOR, max(std**2, _VAR_FLOOR)]).ravel()
              for std in (self.settings.yaw_noise_std_rad,
                          self.settings.yaw_rate_noise_std_radps)),
            not_measured)
        self.run_settings = rs = SimNodeSettings.from_flat(values)
        self.geometry = ThrusterGeometry.from_flat(values)
        use_sim_time = bool(self.get_parameter("use_sim_time").value)
        if rs.mode == "realtime" and use_sim_time:
            raise ConfigError("sim.mode 'realtime' steps on the wall clock: "
                              "use_sim_time must be false")
        self.sim = Simulator(self.model, self.settings, self.geometry)
        self._period_ns = round(self.model.T * 1e9)
        self._n_steps = rs.steps(self.model.T)
        self._lockstep = rs.mode == "lockstep"

        self._camera_on = rs.camera_enabled and self._camera.available
        if self._camera_on:
            self._camera.setup(self, values, self.settings.seed)
        elif rs.camera_enabled:
            self.get_logger().warning(f"no camera topics: {self._camera.reason}")

        self._pub_imu = self.create_publisher(Imu, "imu/data", sensor_qos())
        self._pub_gt = self.create_publisher(Odometry, "sim/ground_truth", sensor_qos(200))
        self._pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics",
                                               diagnostics_qos())
        self._clock_cdr = serialize_message(ClockMsg())  # restamped for each step
        self._pub_clock = (self.create_publisher(ClockMsg, "/clock", clock_qos())
                           if self._lockstep else None)
        # serialized (bsr_ros.cdr reads stamp, names and efforts off the bytes: rclpy's
        # deserialization into message objects took ~0.05 ms of the loop's critical path)
        self.create_subscription(JointState, "thrusters/command", self._on_command,
                                 command_qos(), raw=True)

        # counters (diagnostics)
        self.answered = 0
        self.misses = 0
        self.stale = 0
        self.early = 0
        self.rejected = 0
        self.command_timeouts = 0
        self._last_reject = ""
        self._error = ""

        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._thrusts = np.zeros(self.geometry.n)
        self._thrusts_at: float | None = None  # time.monotonic() of the last command
        # realtime: commands act from their arrival on, within the sample they arrive in
        self._rt_changes: list[tuple[float, np.ndarray]] = []
        self._observers_at_t0 = 0  # sim/ground_truth subscribers when t_0 was last published
        self._tick_wall: float | None = None
        self._started = False
        self._start_wall = time.monotonic()
        self._finished = False

        self.create_timer(rs.diagnostics_period_s, self._publish_diagnostics, clock=self._steady)
        if self._lockstep:
            self._timeout_timer = self.create_timer(rs.lockstep_timeout_s, self._on_miss,
                                                    clock=self._steady, autostart=False)
            self._start_timer = self.create_timer(rs.start_republish_s, self._on_start_tick,
                                                  clock=self._steady)
            self._publish_measurements()
        else:
            self._tick_timer = self.create_timer(self.model.T, self._on_tick, clock=self._steady)
            self._first_tick = True
        self.get_logger().info(
            f"mode {rs.mode}, T = {self.model.T} s, duration "
            f"{rs.duration_s if self._n_steps else 'unlimited'} s, drag '{self.model.drag}', "
            f"disturbance {'on' if self.settings.disturbance else 'off'}, seed "
            f"{self.settings.seed}")

    # ------------------------------------------------------------------ stamps
    def _stamp_ns(self) -> int:
        if self._lockstep:
            return self.sim.k * self._period_ns
        return self.get_clock().now().nanoseconds

    # ------------------------------------------------------------------ publishing
    def _publish_measurements(self) -> None:
        stamp_ns = self._stamp_ns()
        self._pub_imu.publish(self._imu_cdr(stamp_ns, *self.sim.imu()))  # serialized
        # the image next (the loop waits for it), the ground truth (observers only) last
        if self._camera_on and self.sim.k % self.run_settings.camera_every_n_steps == 0:
            self._camera.publish(stamp_ns, self.sim.state)
        if not self._started:
            self._observers_at_t0 = self._pub_gt.get_subscription_count()
        self._pub_gt.publish(odometry_cdr(stamp_ns, self.sim.state))  # serialized
        if self._pub_clock is not None:
            # /clock last: a node spun by rclpy's executor wakes up for it, which would
            # otherwise hold up the image (the lean spin takes it at the node's next wake-up);
            # the nodes act on the measurements' stamps, and their watchdogs run on the
            # steady clock (DESIGN.md, Time)
            self._pub_clock.publish(restamp_cdr(self._clock_cdr, stamp_ns))
        if self._camera_on and self._lockstep:
            # the next frame's pose-free part now, while the loop computes the command (in
            # real time once the command came: then it does not compete with the loop)
            self._camera.prepare_next()
        self.sim.prepare()  # the next step's IMU noise and wave, likewise

    def _status(self) -> Any:
        rs = self.run_settings
        level = "OK"
        message = "running" if self._started or not self._lockstep else "waiting for the graph"
        if self.misses or self.rejected:
            level = "WARN"
            message = f"{self.misses} lockstep misses, {self.rejected} rejected commands"
        if self._finished:
            message = "finished"
        if self._error:
            level, message = "ERROR", self._error
        values = {
            "mode": rs.mode, "t_s": self.sim.t, "steps": self.sim.k,
            "answered": self.answered, "misses": self.misses, "stale_commands": self.stale,
            "early_commands": self.early, "rejected_commands": self.rejected,
            "command_timeouts": self.command_timeouts,
            "thrust_saturations": self.sim.saturations,
            "camera": "on" if self._camera_on else f"off ({self._camera.reason or 'disabled'})",
        }
        if self._last_reject:
            values["last_rejected"] = self._last_reject
        return make_diagnostic_status(self.get_fully_qualified_name(), level, message, values,
                                      hardware_id="bsr_sim")

    def _publish_diagnostics(self) -> None:
        self._pub_diag.publish(make_diagnostic_array(self._stamp_ns(), [self._status()]))

    def _flush(self) -> None:
        for pub in [self._pub_diag, self._pub_gt, self._pub_imu, *self._camera.publishers()]:
            if not pub.wait_for_all_acked(Duration(seconds=2.0)):
                self.get_logger().warning(f"'{pub.topic_name}': not every subscriber "
                                          "acknowledged the last messages within 2 s")

    # ------------------------------------------------------------------ stepping
    def _advance(self, segments: list[tuple[float, np.ndarray]] | None = None) -> None:
        """Step once with the current thrusts (or the given within-sample segments), publish,
        finish if the duration is reached."""
        try:
            if segments is not None and len(segments) > 1:
                self.sim.make_step_segments(segments)
            else:
                self.sim.make_step(self._thrusts)
        except ModelDivergence as exc:
            self._error = f"model divergence: {exc}"
            self._stop_timers()
            self._publish_diagnostics()
            self._flush()
            raise NodeExit(EXIT_FAILURE, self._error) from exc
        self._publish_measurements()
        if self._n_steps is not None and self.sim.k >= self._n_steps:
            self._finished = True
            self._stop_timers()
            self._publish_diagnostics()
            self._flush()
            raise NodeExit(0, f"finished: t = {self.sim.t:.3f} s, {self.sim.k} steps, "
                              f"{self.answered} answered, {self.misses} misses")
        if self._lockstep:
            self._timeout_timer.reset()

    def _stop_timers(self) -> None:
        if self._lockstep:
            self._timeout_timer.cancel()
            self._start_timer.cancel()
        else:
            self._tick_timer.cancel()

    def _on_command(self, raw: bytes) -> None:
        try:
            stamp_ns, got, effort = joint_state_from_cdr(raw)
            thrusts = parse_thruster_command(got, effort, self.geometry.names)
        except ValueError as exc:
            self.rejected += 1
            self._last_reject = str(exc)
            self.get_logger().warning(f"rejected thruster command: {exc}",
                                      throttle_duration_sec=2.0)
            return
        if not self._lockstep:
            now = time.monotonic()
            self._rt_changes.append((now, thrusts))
            self._thrusts_at = now
            if self._camera_on:
                self._camera.prepare_next()  # (at most once per frame)
            return
        awaited = self.sim.k * self._period_ns
        if stamp_ns < awaited:
            self.stale += 1
            return
        if stamp_ns > awaited:
            self.early += 1
            self.get_logger().warning(
                f"thruster command stamped {stamp_ns * 1e-9:.3f} s is ahead of sim time "
                f"{awaited * 1e-9:.3f} s: ignored", throttle_duration_sec=2.0)
            return
        if self._finished or self._error:
            return
        if not self._started:
            if self._observers_at_t0 < self.run_settings.start_observers:
                # an observer was not matched yet when t_0 was last published, so it may not
                # have the run's first state: wait for a republication it does get
                return
            if time.monotonic() - self._start_wall < self.run_settings.start_settle_s:
                return  # discovery may still be matching (sim.start_settle_s): wait
            self._started = True
            self._start_timer.cancel()
            self.get_logger().info(
                f"first command after {time.monotonic() - self._start_wall:.2f} s: stepping")
        self.answered += 1
        self._thrusts = thrusts
        self._advance()

    def _on_miss(self) -> None:
        if not self._started or self._finished:
            return
        self.misses += 1
        self.get_logger().warning(
            f"no thruster command for t = {self.sim.t:.3f} s within "
            f"{self.run_settings.lockstep_timeout_s} s: stepping with the last one "
            f"({self.misses} misses)", throttle_duration_sec=2.0)
        self._advance()

    def _on_start_tick(self) -> None:
        if self._started:
            self._start_timer.cancel()
            return
        waited = time.monotonic() - self._start_wall
        if waited > self.run_settings.start_timeout_s:
            self._error = (f"no thruster command answered the first measurements within "
                           f"{self.run_settings.start_timeout_s} s (is the rest of the graph "
                           f"running on this ROS domain?)")
            self._stop_timers()
            self._publish_diagnostics()
            self._flush()
            raise NodeExit(EXIT_FAILURE, self._error)
        self._publish_measurements()  # same stamp t_0 again, for late subscribers

    def _on_tick(self) -> None:
        now = time.monotonic()
        if self._first_tick:
            self._first_tick = False
            self._started = True
            self._tick_wall = now
            self._publish_measurements()
            return
        start = self._tick_wall if self._tick_wall is not None else now - self.model.T
        span = max(now - start, 1e-6)
        changes, self._rt_changes = self._rt_changes, []
        self._tick_wall = now
        age = (None if self._thrusts_at is None else now - self._thrusts_at)
        if age is None or age > self.run_settings.command_timeout_s:
            if age is not None and np.any(self._thrusts != 0.0):
                self.command_timeouts += 1
            self._thrusts = np.zeros(self.geometry.n)
            self._advance()
            return
        # the thrusts in force at the start of the sample, then each command from its arrival
        segments: list[tuple[float, np.ndarray]] = []
        t_prev, held = 0.0, self._thrusts
        for arrival, thrusts in changes:
            f = min(max((arrival - start) / span, 0.0), 1.0)
            if f > t_prev:
                segments.append((f - t_prev, held))
                t_prev = f
            held = thrusts
        segments.append((1.0 - t_prev, held))
        self._thrusts = held
        self._advance(segments)


def main(args: list[str] | None = None) -> None:
    """Console entry point: ``bsr-sim-node --ros-args --params-file FILE -r __ns:=/bsr``."""
    run(SimNode, args)


if __name__ == "__main__":
    main()
