"""The thruster driver node (``thruster_driver``): wrench -> four thrusts -> PWM, with a watchdog.

Subscribes
    ``cmd/wrench`` (``geometry_msgs/WrenchStamped``: ``force.x`` = Fu [N], ``torque.z`` = Fr
    [N*m], ``base_link``).
Publishes (every output stamped with the wrench's ``header.stamp``)
    ``thrusters/command`` (``sensor_msgs/JointState``: names ``thrusters.names``, ``effort`` =
    thrust [N] after allocation within the thruster limits, :mod:`bsr_thrusters.allocation`),
    ``thrusters/pwm`` (``std_msgs/UInt16MultiArray``: pulse width [us] per thruster,
    :mod:`bsr_thrusters.pwm`), ``thrusters/wrench_applied`` (``geometry_msgs/WrenchStamped``:
    ``E @ thrusts``, the wrench those thrusts really give) and ``/diagnostics``.

Neutral (every thrust 0, every pulse neutral)
    * at start, until the first valid wrench (nothing is published before it: in lockstep sim
      time a command is an answer to the simulator);
    * when a wrench has a non-finite component (any of the six): a neutral command is published
      at once, stamped with that wrench's stamp;
    * when the last valid wrench is older than ``driver.cmd_timeout_s`` on the **steady** clock
      (checked every ``driver.watchdog_period_s`` by a steady-clock timer, so a frozen
      ``/clock`` cannot keep a thruster running): a neutral command is published once, stamped
      with the last wrench's stamp. That stamp has been answered already, so in lockstep the
      simulator cannot take the neutral command for the answer to newer measurements (a wall
      hiccup must not change a deterministic run); in real time every command applies at once.

    * while more than one publisher is on ``cmd/wrench`` (two controllers, a stray test tool):
      every wrench is refused and answered with a neutral command carrying its stamp, and the
      diagnostics are at level ERROR naming the topic and the publisher count. The count is
      the larger of the graph's publisher count (``count_publishers``, a graph query of about
      25 us through rclpy) and the number of publishers matched with the driver's
      subscription (about 5 us). Every wrench reads the matched count: DDS delivers data only
      from a matched publisher, so a second controller's first wrench finds itself counted
      and is refused. The graph count, which also sees a publisher that is not matched (an
      incompatible QoS, matching still under way), is queried on every steady-clock watchdog
      tick (``driver.watchdog_period_s``) and, while refusing, on every wrench. When the count
      is back to one the driver resumes with the next wrench (never with one received while
      refusing). A publisher whose process was killed stays in the graph until DDS declares
      its participant lost (its lease duration), so refusal may outlast a killed second
      controller by that long.

    The reason is the diagnostics' message (level WARN while neutral after a fault, ERROR while
    refusing a second publisher).

Backends (``driver.backend``)
    ``sim``: the topics above are the whole output (the simulator consumes
    ``thrusters/command``). ``serial``: the pulses also go to the STM32 through
    :class:`bsr_thrusters.serial_link.SerialLink` (parameters ``serial.*``), armed while any
    thrust is non-zero. Every watchdog tick repeats the fresh command (or neutral, disarmed),
    so ``driver.cmd_timeout_s`` decides when the thrusters stop and the firmware's own
    watchdog only acts when this process or the link dies. The link's I/O thread also holds
    each command until that timeout (``SerialLink.send``'s ``valid_until``): while this
    node's thread is held up it writes the command again every ``serial.repeat_s``, and
    disarmed once the wrench's ``cmd_timeout_s`` has passed on the steady clock, so a stalled
    callback neither trips the firmware watchdog nor extends the thrust. If the serial module
    is not part of the build the node refuses ``serial`` saying so.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import WrenchStamped
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import MultiArrayDimension, UInt16MultiArray

from bsr_model.config import ConfigError, Param, validate
from bsr_ros.cdr import check_stamp_ns, joint_state_cdr, wrench_from_cdr
from bsr_ros.convert import make_diagnostic_array, make_diagnostic_status, to_stamp
from bsr_ros.node_main import run
from bsr_ros.params import declare_and_validate
from bsr_ros.qos import command_qos, diagnostics_qos

from .allocation import ALLOCATION_PARAMS, AllocationSettings, Allocator
from .geometry import THRUSTER_PARAMS, ThrusterGeometry
from .pwm import PWM_PARAMS, PwmMap, PwmSettings

try:  # the serial backend is optional in a build
    from . import serial_link as _serial_link
except ImportError:  # pragma: no cover - depends on the build
    _serial_link = None  # type: ignore[assignment]

__all__ = ["DRIVER_PARAMS", "NODE_NAME", "DriverNode", "DriverSettings", "main"]

NODE_NAME = "thruster_driver"

#: While neutral after a fault, the neutral command is published again this often [s].
_NEUTRAL_REPEAT_S = 0.2

#: Declared driver parameters.
DRIVER_PARAMS: tuple[Param, ...] = (
    Param("driver.backend", "sim", "where the thrusts go: sim (topics only) or serial (STM32 "
          "over the serial link)", kind="str", choices=("sim", "serial")),
    Param("driver.cmd_timeout_s", 0.25, "a wrench older than this on the steady clock brings "
          "every thruster to neutral [s]", lo=0.01, hi=10.0),
    Param("driver.watchdog_period_s", 0.02, "period of the steady-clock watchdog check [s]",
          lo=0.001, hi=1.0),
    Param("driver.diagnostics_period_s", 1.0, "period of the /diagnostics status [s]",
          lo=0.05, hi=60.0),
)


@dataclass(frozen=True)
class DriverSettings:
    """Frozen driver settings (meanings: :data:`DRIVER_PARAMS`).

    Attributes
    ----------
    backend : {"sim", "serial"}
    cmd_timeout_s : float
        Command age [s] (steady clock) beyond which the thrusters go neutral.
    watchdog_period_s : float
        Watchdog check period [s]; must be below ``cmd_timeout_s``.
    diagnostics_period_s : float
        Diagnostics period [s].
    """

    backend: str = "sim"
    cmd_timeout_s: float = 0.25
    watchdog_period_s: float = 0.02
    diagnostics_period_s: float = 1.0

    def __post_init__(self) -> None:
        flat = {f"driver.{k}": getattr(self, k) for k in (
            "backend", "cmd_timeout_s", "watchdog_period_s", "diagnostics_period_s")}
        validate(DRIVER_PARAMS, flat, where="DriverSettings")
        if self.watchdog_period_s >= self.cmd_timeout_s:
            raise ConfigError(
                f"parameter 'driver.watchdog_period_s' = {self.watchdog_period_s} must be "
                f"below 'driver.cmd_timeout_s' = {self.cmd_timeout_s}")

    @classmethod
    def from_flat(cls, values: Mapping[str, Any], where: str = "") -> DriverSettings:
        """Build from dotted names (``driver.*``); other keys are ignored."""
        mine = {k: v for k, v in values.items() if k.startswith("driver.")}
        c = validate(DRIVER_PARAMS, mine, where=where)
        return cls(**{k.split(".", 1)[1]: v for k, v in c.items()})


class DriverNode(Node):
    """The ``thruster_driver`` node (see the module docstring)."""

    NODE_NAME = NODE_NAME

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        specs = DRIVER_PARAMS + THRUSTER_PARAMS + ALLOCATION_PARAMS + PWM_PARAMS
        if _serial_link is not None:
            specs = specs + tuple(_serial_link.SERIAL_PARAMS)
        values = declare_and_validate(self, specs)
        self.settings = s = DriverSettings.from_flat(values)
        self.geometry = ThrusterGeometry.from_flat(values)
        self.allocator = Allocator(self.geometry, AllocationSettings.from_flat(values))
        self.pwm = PwmMap(PwmSettings.from_flat(values))
        if self.pwm.n != self.geometry.n:
            raise ConfigError(f"the PWM tables are for {self.pwm.n} thrusters but "
                              f"'thrusters.names' has {self.geometry.n}")
        if not self.pwm.covers(self.geometry.t_min, self.geometry.t_max):
            lo, hi = self.pwm.thrust_limits
            raise ConfigError(
                f"the PWM tables reach only [{lo.tolist()}, {hi.tolist()}] N within "
                f"pwm.min_us..pwm.max_us, less than 'thrusters.t_min_n'..'thrusters.t_max_n' "
                f"= [{self.geometry.t_min.tolist()}, {self.geometry.t_max.tolist()}] N")
        self._link = None
        if s.backend == "serial":
            if _serial_link is None:
                raise ConfigError("parameter 'driver.backend' = 'serial': the serial backend "
                                  "is not available in this build (use 'sim')")
            self._link = _serial_link.SerialLink(_serial_link.SerialSettings.from_flat(values))
            self._link.start()

        # a deep history, as cmd/wrench's: an observer's reader that falls behind a lockstep
        # loop for a moment still gets every command re-sent (with 5 a recorder lost some)
        self._pub_cmd = self.create_publisher(JointState, "thrusters/command", command_qos(50))
        self._pub_pwm = self.create_publisher(UInt16MultiArray, "thrusters/pwm", command_qos())
        self._pub_applied = self.create_publisher(WrenchStamped, "thrusters/wrench_applied",
                                                  command_qos())
        self._pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics",
                                               diagnostics_qos())
        # serialized (bsr_ros.cdr reads stamp and components): rclpy's deserialization into
        # message objects took ~0.07 ms of the loop's critical path
        self._sub_wrench = self.create_subscription(WrenchStamped, "cmd/wrench",
                                                    self._on_wrench, command_qos(), raw=True)
        self._wrench_topic = self._sub_wrench.topic_name  # resolved, e.g. /bsr/cmd/wrench

        # state
        self._active = False            # a valid, fresh wrench is being applied
        self._cmd_at: float | None = None  # time.monotonic() of the last valid wrench
        self._last_stamp_ns: int | None = None
        self._thrusts = np.zeros(self.geometry.n)
        self._pulses = self.pwm.neutral()
        self._reason = "no command yet"
        self._neutral_repeat_at = 0.0  # time.monotonic() of the last neutral repeat
        self._cmd_publisher_count = 0   # publishers on cmd/wrench at the last check
        self._graph_publisher_count = 0  # of them, the graph's count at its last query
        self._refusing = False          # more than one publisher: every wrench refused
        self._conflict_count = 0        # publisher count named in the refusal reason
        self._cmd_publisher_nodes = ""  # their nodes, looked up when the count changes
        # counters (diagnostics)
        self.commands = 0
        self.rejected = 0
        self.timeouts = 0
        self.not_exact = 0
        self.link_refused = 0
        self.publisher_conflicts = 0    # times a second publisher appeared
        self.refused_conflict = 0       # wrenches refused because of it

        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(s.watchdog_period_s, self._on_watchdog, clock=steady)
        self.create_timer(s.diagnostics_period_s, self._publish_diagnostics, clock=steady)
        self.get_logger().info(
            f"backend {s.backend}, cmd timeout {s.cmd_timeout_s} s, priority "
            f"'{self.allocator.settings.priority}', thrusters {list(self.geometry.names)}")

    # ------------------------------------------------------------------ output
    def _emit(self, stamp_ns: int, thrusts: np.ndarray, pulses: np.ndarray,
              wrench: np.ndarray) -> None:
        # serialized here (bsr_ros.cdr): the message object and rclpy's conversion of it
        # took ~0.04 ms of the loop's critical path. The stamp stays integer ns: a Time
        # message (~17 us) is built only for the applied wrench, when it has a listener
        cmd = joint_state_cdr(stamp_ns, self.geometry.names, thrusts)
        self._send_link(pulses, thrusts)
        self._pub_cmd.publish(cmd)
        # pwm and the applied wrench only to a listener (recorders, the localization's
        # dynamic process model): a publish to nobody still costs the loop a tenth of a ms
        if self._pub_pwm.get_subscription_count():
            pwm = UInt16MultiArray()
            pwm.layout.dim = [MultiArrayDimension(label="thruster", size=len(pulses),
                                                  stride=len(pulses))]
            pwm.data = [int(p) for p in pulses]
            self._pub_pwm.publish(pwm)
        if self._pub_applied.get_subscription_count():
            applied = WrenchStamped()
            applied.header.stamp = to_stamp(stamp_ns)
            applied.header.frame_id = "base_link"
            applied.wrench.force.x = float(wrench[0])
            applied.wrench.torque.z = float(wrench[1])
            self._pub_applied.publish(applied)

    def _send_link(self, pulses: np.ndarray, thrusts: np.ndarray) -> None:
        """Hand the pulses to the serial link (if any), armed while a thrust is non-zero.

        The link holds them (writes them again while this thread is held up) until the
        wrench's ``cmd_timeout_s`` runs out on the steady clock, then disarmed; neutral is
        held until the next command."""
        if self._link is None:
            return
        armed = bool(np.any(thrusts != 0.0))
        until = math.inf
        if armed and self._active and self._cmd_at is not None:
            until = self._cmd_at + self.settings.cmd_timeout_s
        try:
            self._link.send([int(p) for p in pulses], armed=armed, valid_until=until)
        except ValueError as exc:  # ProtocolError: pulses outside the protocol's range
            self.link_refused += 1
            self.get_logger().error(f"serial link refused pulses {pulses.tolist()}: {exc}",
                                    throttle_duration_sec=2.0)

    def _go_neutral(self, stamp_ns: int, reason: str) -> None:
        self._neutral_repeat_at = time.monotonic()
        self._active = False
        self._reason = reason
        self._thrusts = np.zeros(self.geometry.n)
        self._pulses = self.pwm.neutral()
        self._emit(stamp_ns, self._thrusts, self._pulses, np.zeros(2))
        self._publish_diagnostics()

    def _latest_stamp_ns(self) -> int:
        """The last wrench's stamp [ns] (the node clock's time if there was none)."""
        if self._last_stamp_ns is not None:
            return int(self._last_stamp_ns)
        return int(self.get_clock().now().nanoseconds)

    def _check_publishers(self, graph: bool = True) -> bool:
        """Count the publishers on ``cmd/wrench``; enter or leave the refusing state.

        Parameters
        ----------
        graph : bool
            Query the graph's count too (else its last value is used with the fresh matched
            count; module docstring). Always queried while refusing.

        Returns
        -------
        bool
            True while refusing (more than one publisher).
        """
        n = self._sub_wrench.get_publisher_count()  # matched with this subscription
        if graph or self._refusing or n > 1:
            self._graph_publisher_count = self.count_publishers(self._wrench_topic)
        n = max(n, self._graph_publisher_count)
        self._cmd_publisher_count = n
        if n > 1:
            if not self._refusing:
                self._refusing = True
                self.publisher_conflicts += 1
                self._cmd_publisher_nodes = self._publisher_nodes()
                self.get_logger().error(
                    f"{n} publishers on '{self._wrench_topic}' (nodes: "
                    f"{self._cmd_publisher_nodes}): refusing every command, thrusters neutral, "
                    f"until only one controller publishes there")
                if self._last_stamp_ns is None:  # nothing was ever commanded: nothing to undo
                    self._reason = self._conflict_reason(n)
                    self._publish_diagnostics()
                else:
                    self._go_neutral(self._latest_stamp_ns(), self._conflict_reason(n))
            elif n != self._conflict_count:
                self._cmd_publisher_nodes = self._publisher_nodes()
                self._reason = self._conflict_reason(n)
        elif self._refusing:
            self._refusing = False
            self.get_logger().info(
                f"{n} publisher(s) on '{self._wrench_topic}' again: accepting the next command")
            self._reason = (f"neutral: the extra publisher on '{self._wrench_topic}' is gone; "
                            f"waiting for the next wrench")
            self._publish_diagnostics()
        return self._refusing

    def _publisher_nodes(self) -> str:
        """The nodes publishing on ``cmd/wrench``, as ``/ns/name`` (``?`` while discovery has
        not named a node yet)."""
        names = []
        for info in self.get_publishers_info_by_topic(self._wrench_topic):
            if info.node_name.startswith("_NODE_NAME_UNKNOWN"):
                names.append("?")
            else:
                names.append(f"{info.node_namespace.rstrip('/')}/{info.node_name}")
        return ", ".join(sorted(names))

    def _conflict_reason(self, n: int) -> str:
        self._conflict_count = n
        return (f"refusing commands: {n} publishers on '{self._wrench_topic}' (only one "
                f"controller may command the thrusters); thrusters neutral")

    # ------------------------------------------------------------------ callbacks
    def _on_wrench(self, raw: bytes) -> None:
        try:
            stamp_ns, comps = wrench_from_cdr(raw)
            check_stamp_ns(stamp_ns)  # the command will carry it
        except ValueError as exc:  # unreadable: as a corrupt command, but with no stamp
            self.rejected += 1
            self._cmd_at = None
            self.get_logger().warning(f"unreadable wrench ({exc}): thrusters neutral",
                                      throttle_duration_sec=2.0)
            self._go_neutral(self._latest_stamp_ns(), "neutral: unreadable wrench")
            return
        self._last_stamp_ns = max(self._last_stamp_ns or 0, stamp_ns)
        if self._check_publishers(graph=False):
            # answered with neutral, stamped like the refused wrench (lockstep still steps)
            self.refused_conflict += 1
            self._cmd_at = None
            self._active = False
            self._thrusts = np.zeros(self.geometry.n)
            self._pulses = self.pwm.neutral()
            self._emit(stamp_ns, self._thrusts, self._pulses, np.zeros(2))
            return
        if not all(map(math.isfinite, comps)):
            self.rejected += 1
            self._cmd_at = None
            fx, fy, fz, tx, ty, tz = comps
            self.get_logger().warning(
                f"non-finite wrench (force {fx}, {fy}, {fz}; torque {tx}, {ty}, {tz}): "
                f"thrusters neutral", throttle_duration_sec=2.0)
            self._go_neutral(stamp_ns, "neutral: non-finite wrench")
            return
        alloc = self.allocator.allocate((comps[0], comps[5]))
        self.commands += 1
        if not alloc.exact:
            self.not_exact += 1
        self._cmd_at = time.monotonic()
        self._active = True
        self._reason = "active" if alloc.exact else "active (wrench beyond the thrusters' reach)"
        self._thrusts = alloc.thrusts
        self._pulses = self.pwm.to_pulse(alloc.thrusts)
        self._emit(stamp_ns, alloc.thrusts, self._pulses, alloc.wrench)

    def _on_watchdog(self) -> None:
        self._check_publishers()
        if not self._active or self._cmd_at is None:
            # keep the firmware fed with neutral
            self._send_link(self.pwm.neutral(), np.zeros(self.geometry.n))
            # and, after a fault, repeat the neutral command now and then for whoever missed
            # it (a late subscriber, a lossy link); its stamp is the answered one, so a
            # lockstep simulator ignores the repeats
            now = time.monotonic()
            if (self._reason.startswith("neutral:") and self._last_stamp_ns is not None
                    and now - self._neutral_repeat_at >= _NEUTRAL_REPEAT_S):
                self._neutral_repeat_at = now
                self._emit(self._latest_stamp_ns(), self._thrusts, self._pulses, np.zeros(2))
            return
        age = time.monotonic() - self._cmd_at
        if age <= self.settings.cmd_timeout_s:
            self._send_link(self._pulses, self._thrusts)  # repeat: driver.cmd_timeout_s rules
            return
        self.timeouts += 1
        self.get_logger().warning(
            f"no wrench for {age:.3f} s (timeout {self.settings.cmd_timeout_s} s): "
            f"thrusters neutral", throttle_duration_sec=2.0)
        self._go_neutral(self._latest_stamp_ns(),
                         f"neutral: command timeout (age {age:.3f} s > "
                         f"{self.settings.cmd_timeout_s} s)")

    def _status(self) -> Any:
        level = "OK"
        if self._refusing:
            level = "ERROR"
        elif self._reason.startswith("neutral:"):
            level = "WARN"
        values: dict[str, Any] = {
            "backend": self.settings.backend, "state": "active" if self._active else "neutral",
            "commands": self.commands, "rejected_non_finite": self.rejected,
            "timeouts": self.timeouts, "not_achievable": self.not_exact,
            "cmd_publishers": self._cmd_publisher_count,
            "cmd_publisher_nodes": self._cmd_publisher_nodes if self._refusing else "",
            "publisher_conflicts": self.publisher_conflicts,
            "refused_second_publisher": self.refused_conflict,
            "cmd_timeout_s": self.settings.cmd_timeout_s,
            "thrusts_n": " ".join(f"{t:.4g}" for t in self._thrusts),
        }
        if self._cmd_at is not None:
            values["cmd_age_s"] = time.monotonic() - self._cmd_at
        if self._link is not None:
            st = self._link.stats()
            values.update({"link_state": st.state.value, "frames_sent": st.frames_sent,
                           "link_errors": st.write_errors, "link_last_error": st.last_error,
                           "link_refused": self.link_refused,
                           # frames the link wrote on its own while this node's thread was
                           # held up, and held commands it had to disarm at their deadline
                           "link_repeated": st.repeated, "link_expired": st.expired})
            if st.state.value != "up" and level == "OK":
                level = "WARN"
        return make_diagnostic_status(self.get_fully_qualified_name(), level, self._reason,
                                      values, hardware_id=f"bsr_thrusters/{self.settings.backend}")

    def _publish_diagnostics(self) -> None:
        self._pub_diag.publish(make_diagnostic_array(self.get_clock().now(), [self._status()]))

    def destroy_node(self) -> None:
        """Close the serial link (if any), then the node."""
        if self._link is not None:
            self._link.close()
            self._link = None
        super().destroy_node()


def main(args: list[str] | None = None) -> None:
    """Console entry point: ``bsr-thruster-driver --ros-args --params-file FILE -r __ns:=/bsr``."""
    run(DriverNode, args)


if __name__ == "__main__":
    main()
