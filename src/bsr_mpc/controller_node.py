"""The controller node (``controller``): answers each new odometry with a wrench.

Subscribes
    ``reference/trajectory`` (``trajectory_msgs/MultiDOFJointTrajectory``, latched QoS): the
    whole timed reference, rebuilt with :func:`bsr_mpc.trajectory_node.reference_from_cdr`
    (piecewise-linear through the samples, heading unwrapped). A new message replaces the
    reference and resets the controller.
    ``odom`` (``nav_msgs/Odometry``): pose in ``pool``, twist (u, r) in ``base_link``.
Publishes
    ``cmd/wrench`` (``geometry_msgs/WrenchStamped``): ``force.x`` = Fu [N], ``torque.z`` = Fr
    [N*m], ``header.stamp`` copied from the odometry it answers, ``frame_id = "base_link"``.
    ``controller/predicted_path`` (``nav_msgs/Path``, frame ``pool``): the MPC's predicted
    states over the horizon, pose k stamped odometry stamp + k T (not for backstepping).
    ``/diagnostics`` (status name = the node's full name, e.g. ``/bsr/controller``):

    * one status per answered odometry, message = what was done ("tracking", "waiting for
      the start ...", "invalid odometry ...", "solver status ... neutral fallback ..."),
      values ``stamp_ns`` (the odometry stamp, integer ns), ``t_ref_s``, ``fu_n`` and
      ``fr_nm`` (the wrench published on ``cmd/wrench`` for it, exact: Python ``repr`` of
      the doubles), and when the controller ran ``solver_status``, ``applied``,
      ``iterations``, ``slack``, ``compute_ms``, ``qp_ms``, ``clipped`` (``applied = zero``
      when it did not);
    * a summary every ``controller.diagnostics_period_s`` (steady clock) and at once when the
      odometry goes stale: counters (answered, repeated_stamp, ignored_old_stamp,
      invalid_odometry, stale_events, fallback_plan, fallback_neutral, before_start,
      no_reference, bad_reference), odometry age, last solver values, ``max_compute_ms``,
      ``last_fault``; level WARN while stale.

Per odometry (in arrival order):

* stamp older than the last answered one: ignored (counted);
* stamp equal to it (the same measurement again, as the lockstep simulator republishes its
  first one until it is answered): the same wrench again, no new controller step (counted);
* otherwise it is answered. ``t`` = odometry stamp - reference ``header.stamp`` [s];
* zero wrench while there is no reference or ``t < 0`` (before the start);
* zero wrench for a non-finite odometry (reported in the diagnostics);
* else ``tau = ctrl.step(t, x, reference)`` (``controller.type``: improved | traditional |
  backstepping, see :func:`bsr_sim.runner.make_controller`). A failed solve's shifted-plan
  fallback is applied as the core returns it; its *neutral* fallback is replaced by a zero
  wrench. Both are reported.

Watchdog: a steady-clock timer checks the age of the last answered odometry (receipt time on
the steady clock, so a frozen ``/clock`` cannot hide it). Older than
``controller.stale_odom_s``: one zero wrench and a WARN diagnostic saying the odometry is
stale; normal answers resume with the next new odometry. The zero wrench carries the stamp of
the last answered odometry: a thruster driver applies it at once, while the lockstep
simulator, which already has its answer for that stamp, does not mistake it for the answer to
a later measurement (a wall-clock stall of the lockstep loop is then harmless).

Whenever a zero wrench replaces the controller's output, the controller is reset with zero
previous input, so its increment limits start again from what was really commanded. After a
stale zero wrench this is done only on the wall clock (``use_sim_time`` false): in lockstep
that wrench is never applied, and the plant still has the previous command.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import WrenchStamped
from nav_msgs.msg import Odometry, Path
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from trajectory_msgs.msg import MultiDOFJointTrajectory

from bsr_model.config import ConfigError, Param, validate
from bsr_model.params import MODEL_PARAMS, ModelParams
from bsr_mpc.backstepping import BACKSTEPPING_PARAMS, BacksteppingSettings
from bsr_mpc.mpc import MPC_PARAMS, MpcSettings
from bsr_mpc.trajectories import Trajectory
from bsr_mpc.trajectory_node import reference_from_cdr
from bsr_ros.cdr import (
    OdometryView,
    check_stamp_ns,
    diagnostic_array_cdr,
    odometry_from_cdr,
    wrench_stamped_cdr,
)
from bsr_ros.convert import (
    make_diagnostic_array,
    make_diagnostic_status,
    make_path,
    ns_to_stamp,
)
from bsr_ros.node_main import run
from bsr_ros.params import declare_and_validate
from bsr_ros.qos import command_qos, diagnostics_qos, latched_qos, sensor_qos
from bsr_sim.runner import make_controller

__all__ = ["CONTROLLER_NODE_PARAMS", "NODE_NAME", "ControllerNode", "ControllerNodeSettings",
           "main"]

NODE_NAME = "controller"
_NS = 1_000_000_000
CONTROLLER_TYPES = ("improved", "traditional", "backstepping", "open_loop")

#: Parameters of the controller node (besides mpc.*, backstepping.*, model.* and limits.*).
CONTROLLER_NODE_PARAMS: tuple[Param, ...] = (
    Param("controller.type", "improved", "controller: improved MPC, traditional MPC, "
          "backstepping, or open_loop (replays the identification excitation of trajectory "
          "'excitation')", kind="str", choices=CONTROLLER_TYPES),
    Param("controller.stale_odom_s", 0.25, "odometry older than this (steady clock) is stale: "
          "zero wrench [s]", lo=1e-3, hi=60.0),
    Param("controller.diagnostics_period_s", 0.5, "period of the /diagnostics status "
          "(steady clock) [s]", lo=0.01, hi=60.0),
)


@dataclass(frozen=True)
class ControllerNodeSettings:
    """Frozen, validated settings of the controller node.

    Attributes
    ----------
    type : str
        ``improved``, ``traditional`` or ``backstepping``.
    stale_odom_s : float
        Odometry age (steady clock) beyond which the wrench is zeroed [s].
    diagnostics_period_s : float
        Diagnostics period (steady clock) [s].
    """

    type: str = "improved"
    stale_odom_s: float = 0.25
    diagnostics_period_s: float = 0.5

    def __post_init__(self) -> None:
        validate(CONTROLLER_NODE_PARAMS,
                 {f"controller.{k}": v for k, v in self.__dict__.items()},
                 where="ControllerNodeSettings")

    @classmethod
    def from_flat(cls, values: Mapping[str, Any], where: str = "") -> ControllerNodeSettings:
        """Build from dotted names (``controller.*``); other prefixes are ignored."""
        mine = {k: v for k, v in values.items() if k.startswith("controller.")}
        checked = validate(CONTROLLER_NODE_PARAMS, mine, where=where)
        return cls(**{k[len("controller."):]: v for k, v in checked.items()})


class ControllerNode(Node):
    """The ``controller`` node (see the module docstring)."""

    NODE_NAME = NODE_NAME

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        specs = CONTROLLER_NODE_PARAMS + MPC_PARAMS + BACKSTEPPING_PARAMS + MODEL_PARAMS
        values = declare_and_validate(self, specs)
        self.model = ModelParams.from_flat(values)
        self.settings = s = ControllerNodeSettings.from_flat(values)
        try:
            self.mpc_settings = MpcSettings.from_flat(values)
        except ConfigError:
            raise
        except ValueError as exc:  # cross-field checks (nc <= np, wall margin)
            raise ConfigError(str(exc)) from exc
        self.bs_settings = BacksteppingSettings.from_flat(values)
        self.ctrl = make_controller(s.type, self.model, self.mpc_settings, self.bs_settings)

        self.reference: Trajectory | None = None
        self.ref_start_ns = 0
        self._last_stamp_ns: int | None = None
        self._last_wrench: tuple[float, float] | None = None  # answer to _last_stamp_ns
        self._last_rx: float | None = None  # steady clock [s] of the last answered odometry
        self._stale = False
        self._zeroed = True  # the last command sent was a replacement zero wrench
        # diagnostics state
        self.state = "waiting for odometry"
        self.last_info: Any = None
        self.counts = {"answered": 0, "repeated_stamp": 0, "ignored_old_stamp": 0,
                       "invalid_odometry": 0, "stale_events": 0, "fallback_plan": 0,
                       "fallback_neutral": 0, "before_start": 0, "no_reference": 0,
                       "bad_reference": 0}
        self._max_compute_s = 0.0
        self._last_fault = ""

        self._pub_wrench = self.create_publisher(WrenchStamped, "cmd/wrench", command_qos(50))
        self._pub_pred = self.create_publisher(Path, "controller/predicted_path", sensor_qos(1))
        self._pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics",
                                               diagnostics_qos(200))
        # serialized: reference_from_cdr reads it in a few ms where rclpy's deserialization
        # took tens (a loop stall when the reference arrives mid-run)
        self.create_subscription(MultiDOFJointTrajectory, "reference/trajectory",
                                 self._on_reference, latched_qos(), raw=True)
        # serialized too: odometry_from_cdr reads the five numbers where rclpy built ~40
        # Python objects (0.13 ms of the loop's critical path)
        self.create_subscription(Odometry, "odom", self._on_odom, sensor_qos(), raw=True)
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._sim_time = bool(self.get_parameter("use_sim_time").value)
        watch = min(0.05, s.stale_odom_s / 4.0)
        self.create_timer(watch, self._on_watchdog, clock=self._steady)
        self.create_timer(s.diagnostics_period_s, self._publish_diagnostics, clock=self._steady)
        self.get_logger().info(
            f"controller '{s.type}', T = {self.model.T} s, drag '{self.model.drag}', stale "
            f"odometry after {s.stale_odom_s} s")

    # ------------------------------------------------------------------ inputs
    def _on_reference(self, raw: bytes) -> None:
        try:
            start_ns, ref = reference_from_cdr(raw)
        except ValueError as exc:
            self.counts["bad_reference"] += 1
            self._last_fault = f"rejected reference: {exc}"
            self.get_logger().error(self._last_fault)
            return
        self.reference, self.ref_start_ns = ref, start_ns
        self.ctrl.reset()
        self._zeroed = True
        self.get_logger().info(
            f"reference: {len(ref.times)} points, {ref.duration:.2f} s, start at "
            f"{start_ns / _NS:.3f} s")

    def _on_odom(self, raw: bytes) -> None:
        try:
            odom = odometry_from_cdr(raw)
            check_stamp_ns(odom.stamp_ns)  # the wrench will carry it
        except ValueError as exc:  # not even a stamp to answer with
            self.counts["invalid_odometry"] += 1
            self.get_logger().warning(f"unreadable odometry dropped: {exc}",
                                      throttle_duration_sec=1.0)
            return
        stamp_ns = odom.stamp_ns
        if self._last_stamp_ns is not None and stamp_ns <= self._last_stamp_ns:
            if stamp_ns == self._last_stamp_ns and self._last_wrench is not None:
                # the same measurement again (the lockstep simulator republishes its first
                # one until answered): repeat the answer, do not step the controller again
                self.counts["repeated_stamp"] += 1
                self._publish_wrench(stamp_ns, *self._last_wrench)
            else:
                self.counts["ignored_old_stamp"] += 1
            return
        self._last_stamp_ns = stamp_ns
        self._last_rx = time.monotonic()
        if self._stale:
            self._stale = False
            self.get_logger().info("odometry resumed")
        self.counts["answered"] += 1
        tau, info, level, message = self._decide(stamp_ns, odom)
        if tau is None:
            self._zero_command()
            tau = np.zeros(2)
        else:
            self._zeroed = False
        self._last_wrench = (float(tau[0]), float(tau[1]))
        self._publish_wrench(stamp_ns, *self._last_wrench)
        self.state = message
        if level != "OK":
            self._last_fault = message
            self.get_logger().warning(message, throttle_duration_sec=1.0)
        if info is not None:
            self.last_info = info
            self._max_compute_s = max(self._max_compute_s, info.compute_s)
            pred = np.asarray(info.predicted)
            # built only for a listener (25 stamped poses cost a few tenths of a millisecond)
            if pred.ndim == 2 and pred.shape[0] > 0 and self._pub_pred.get_subscription_count():
                T_ns = round(self.model.T * _NS)
                stamps = [ns_to_stamp(stamp_ns + (k + 1) * T_ns) for k in range(pred.shape[0])]
                self._pub_pred.publish(make_path(ns_to_stamp(stamp_ns), pred[:, :3],
                                                 frame_id="pool", stamps=stamps))
        self._publish_step_diagnostics(stamp_ns, info, level, message)

    def _decide(self, stamp_ns: int, odom: OdometryView) -> tuple[Any, Any, str, str]:
        """``(tau or None for zero, step info or None, level, message)`` for one odometry."""
        try:
            x = odom.state()
        except ValueError as exc:
            x, why = None, str(exc)
        else:
            why = f"non-finite state {x.tolist()}"
        if x is None or not np.all(np.isfinite(x)):
            self.counts["invalid_odometry"] += 1
            return None, None, "WARN", f"invalid odometry, zero wrench: {why}"
        if self.reference is None:
            self.counts["no_reference"] += 1
            return None, None, "OK", "waiting for the reference, zero wrench"
        t = (stamp_ns - self.ref_start_ns) / _NS
        if t < 0.0:
            self.counts["before_start"] += 1
            return None, None, "OK", f"waiting for the start in {-t:.3f} s, zero wrench"
        tau, info = self.ctrl.step(t, x, self.reference)
        if info.applied in ("fallback_plan", "fallback_neutral"):
            self.counts[info.applied] += 1
            if info.applied == "fallback_neutral":
                return None, info, "WARN", (f"solver status '{info.status}' at t = {t:.2f} s: "
                                            f"neutral fallback, zero wrench")
            return tau, info, "WARN", (f"solver status '{info.status}' at t = {t:.2f} s: "
                                       f"applying the shifted previous plan")
        if not np.all(np.isfinite(tau)):  # the core promises finite output; never pass NaN on
            return None, info, "ERROR", f"controller returned {tau.tolist()}, zero wrench"
        return tau, info, "OK", "tracking"

    # ------------------------------------------------------------------ outputs
    def _publish_wrench(self, stamp_ns: int, fu: float, fr: float) -> None:
        # serialized here (bsr_ros.cdr): the message object and rclpy's conversion of it
        # took ~0.05 ms of the loop's critical path
        self._pub_wrench.publish(wrench_stamped_cdr(stamp_ns, fu, fr))

    def _zero_command(self) -> None:
        """A zero wrench replaces the controller's output: restart it from zero input."""
        if not self._zeroed:
            self.ctrl.reset()
            self._zeroed = True

    def _on_watchdog(self) -> None:
        if self._last_rx is None or self._stale:
            return
        age = time.monotonic() - self._last_rx
        if age > self.settings.stale_odom_s:
            self._stale = True
            self.counts["stale_events"] += 1
            reason = (f"stale odometry: last received {age:.2f} s ago (limit "
                      f"{self.settings.stale_odom_s} s), zero wrench")
            self.get_logger().warning(reason)
            if not self._sim_time:
                self._zero_command()
                self._last_wrench = (0.0, 0.0)
            self._publish_wrench(self._last_stamp_ns, 0.0, 0.0)
            self.state = self._last_fault = reason
            self._publish_diagnostics()

    def _publish_step_diagnostics(self, stamp_ns: int, info: Any, level: str,
                                  message: str) -> None:
        """One status per answered odometry: what was done for the odometry ``stamp_ns``."""
        values: dict[str, Any] = {"stamp_ns": stamp_ns, "controller": self.settings.type}
        if self._last_wrench is not None:  # as strings: the 6-digit float format would round
            values["fu_n"], values["fr_nm"] = (repr(v) for v in self._last_wrench)
        if self.reference is not None:
            values["t_ref_s"] = (stamp_ns - self.ref_start_ns) / _NS
        if info is not None:
            values.update({
                "solver_status": info.status, "applied": info.applied,
                "iterations": info.iterations, "slack": info.slack,
                "compute_ms": info.compute_s * 1e3, "qp_ms": info.qp_s * 1e3,
                "clipped": info.clipped,
            })
        else:
            values["applied"] = "zero"
        # serialized (bsr_ros.cdr): one a step, the message objects cost ~0.14 ms a step
        self._pub_diag.publish(diagnostic_array_cdr(
            self.get_clock().now().nanoseconds,
            [(self.get_fully_qualified_name(), level, message, "bsr_mpc", values)]))

    def _publish_diagnostics(self) -> None:
        """Periodic summary (and at once on a stale odometry)."""
        level = "WARN" if self._stale else "OK"
        values: dict[str, Any] = {
            "controller": self.settings.type,
            "reference": "none" if self.reference is None
            else f"{self.reference.duration:.3f} s from {self.ref_start_ns / _NS:.3f} s",
        }
        if self._last_rx is not None:
            values["odom_age_s"] = time.monotonic() - self._last_rx
        info = self.last_info
        if info is not None:
            values.update({
                "last_solver_status": info.status, "last_applied": info.applied,
                "last_iterations": info.iterations, "last_slack": info.slack,
                "last_compute_ms": info.compute_s * 1e3,
                "max_compute_ms": self._max_compute_s * 1e3,
            })
        values.update(self.counts)
        if self._last_fault:
            values["last_fault"] = self._last_fault
        status = make_diagnostic_status(self.get_fully_qualified_name(), level, self.state,
                                        values, hardware_id="bsr_mpc")
        self._pub_diag.publish(make_diagnostic_array(self.get_clock().now(), [status]))


def main(args: list[str] | None = None) -> None:
    """Console entry point: ``bsr-controller --ros-args --params-file FILE -r __ns:=/bsr``."""
    run(ControllerNode, args)


if __name__ == "__main__":
    main()
