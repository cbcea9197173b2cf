"""The trajectory publisher node (``trajectory_publisher``): one timed reference, latched.

Builds the reference of :func:`bsr_mpc.trajectories.make_trajectory` from its parameters,
refuses it (one line on stderr, exit status 2) when
:meth:`~bsr_mpc.trajectories.Trajectory.check_feasible` rejects it for the configured model
and limits, and otherwise publishes it once on latched topics (reliable, transient-local, so
a controller started later still receives it) and keeps serving it until shut down.

Publishes
    ``reference/trajectory`` (``trajectory_msgs/MultiDOFJointTrajectory``):
    ``header.stamp`` = start time = the node clock at startup + ``trajectory.start_delay_s``
    (sim time under ``use_sim_time``), or with ``trajectory.start_on = controller_ready`` the
    stamp of the first odometry the controller answers (published only then) + the delay;
    ``header.frame_id = "pool"``, ``joint_names =
    ["base_link"]``. One point per sample time ``t_k = k T`` (``T = model.sample_time``) from
    0 to the trajectory's duration (the last point exactly at the duration):

    * ``time_from_start`` = t_k,
    * ``transforms[0]``: ``translation.x, .y`` = x_d, y_d [m] in ``pool``, ``rotation`` =
      planar quaternion of theta_d [rad] (receivers unwrap the sequence),
    * ``velocities[0]``: ``linear.x`` = u_d [m/s], ``angular.z`` = r_d [rad/s] (``base_link``),
    * ``accelerations[0]``: ``linear.x`` = du_d/dt [m/s^2], ``angular.z`` = dr_d/dt
      [rad/s^2] -- true accelerations (not forces), recovered from the feed-forward
      ``tau_d = [b1 du_d/dt + Du(u_d), a1 dr_d/dt + Dr(r_d)]``, so a receiver rebuilds
      ``tau_d`` with its own model.

    ``reference/path`` (``nav_msgs/Path``, frame ``pool``): the same poses, each stamped with
    its absolute time (start + t_k).

:class:`SampledTrajectory` and :func:`reference_from_msg` are the receiving side (used by the
controller node): a piecewise-linear :class:`~bsr_mpc.trajectories.Trajectory` through the
points, with continuous heading.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from rclpy.node import Node
from rclpy.parameter import Parameter

from bsr_model.config import ConfigError, Param, validate
from bsr_model.dynamics import surge_drag, yaw_drag
from bsr_model.params import MODEL_PARAMS, ModelParams
from bsr_mpc.mpc import MPC_PARAMS
from bsr_mpc.trajectories import (
    TRAJECTORY_NAMES,
    Trajectory,
    TrajectoryError,
    make_trajectory,
)
from bsr_ros.cdr import CdrReader
from bsr_ros.convert import (
    controller_step,
    make_path,
    ns_to_stamp,
    quaternion_to_yaw,
    stamp_to_ns,
    to_stamp,
)
from bsr_ros.node_main import run
from bsr_ros.params import declare_and_validate
from bsr_ros.qos import diagnostics_qos, latched_qos

__all__ = [
    "NODE_NAME",
    "TRAJECTORY_NODE_PARAMS",
    "SampledTrajectory",
    "TrajectoryNode",
    "TrajectoryNodeSettings",
    "main",
    "reference_from_cdr",
    "reference_from_msg",
    "reference_to_msg",
    "sample_times",
]

NODE_NAME = "trajectory_publisher"
_NS = 1_000_000_000
_U_CAP_DEFAULT = next(p.default for p in MPC_PARAMS if p.name == "mpc.u_cap")

#: Parameters of the trajectory publisher (besides the shared model.* and limits.*).
TRAJECTORY_NODE_PARAMS: tuple[Param, ...] = (
    Param("trajectory.name", "pool_square", "reference trajectory", kind="str",
          choices=TRAJECTORY_NAMES),
    Param("trajectory.speed", 0.2, "path speed of the pool trajectories [m/s] (the paper's "
          "cases ignore it)", lo=1e-3, hi=1.0),
    Param("trajectory.waypoints", "", "waypoint CSV (header t,x,y; s, m in pool) for "
          "trajectory 'waypoints'; '' = none", kind="str"),
    Param("trajectory.start_delay_s", 1.0, "start time = the start_on moment + this delay [s]",
          lo=0.0, hi=3600.0),
    Param("trajectory.start_on", "startup", "start_on moment: startup (node clock at startup; "
          "published at once) or controller_ready (stamp of the first odometry the controller "
          "answers, from its /diagnostics; published then)", kind="str",
          choices=("startup", "controller_ready")),
    Param("trajectory.u_cap", _U_CAP_DEFAULT, "surge-speed cap the reference must respect "
          "[m/s] (keep equal to the controller's mpc.u_cap)", lo=0.01, hi=5.0),
    Param("trajectory.wall_margin", 0.0, "pool trajectories must keep this distance from the "
          "pool walls [m]", lo=0.0, hi=1.0),
)


@dataclass(frozen=True)
class TrajectoryNodeSettings:
    """Frozen, validated settings of the trajectory publisher.

    Attributes
    ----------
    name : str
        Trajectory name (:data:`bsr_mpc.trajectories.TRAJECTORY_NAMES`).
    speed : float
        Pool trajectory speed [m/s].
    waypoints : str
        Waypoint CSV path ('' = none).
    start_delay_s : float
        Delay of the start time after the ``start_on`` moment [s].
    start_on : {"startup", "controller_ready"}
        ``startup``: the node clock at startup. ``controller_ready``: the stamp of the first
        odometry the controller answers (its per-step diagnostics), so that a publisher
        started before the rest of the graph starts the reference once the loop runs.
    u_cap : float
        Surge-speed cap for the feasibility check [m/s].
    wall_margin : float
        Wall distance for the feasibility check of pool trajectories [m].
    """

    name: str = "pool_square"
    speed: float = 0.2
    waypoints: str = ""
    start_delay_s: float = 1.0
    start_on: str = "startup"
    u_cap: float = _U_CAP_DEFAULT
    wall_margin: float = 0.0

    def __post_init__(self) -> None:
        validate(TRAJECTORY_NODE_PARAMS,
                 {f"trajectory.{k}": v for k, v in self.__dict__.items()},
                 where="TrajectoryNodeSettings")
        if self.name == "waypoints" and not self.waypoints:
            raise ConfigError("parameter 'trajectory.waypoints' must name a CSV file for "
                              "trajectory 'waypoints'")

    @classmethod
    def from_flat(cls, values: Mapping[str, Any], where: str = "") -> TrajectoryNodeSettings:
        """Build from dotted names (``trajectory.*``); other prefixes are ignored."""
        mine = {k: v for k, v in values.items() if k.startswith("trajectory.")}
        checked = validate(TRAJECTORY_NODE_PARAMS, mine, where=where)
        return cls(**{k[len("trajectory."):]: v for k, v in checked.items()})


# ---------------------------------------------------------------------------- sending side
def sample_times(duration: float, T: float) -> NDArray:
    """Times ``0, T, 2T, ...`` below ``duration`` plus ``duration`` itself [s]."""
    ts = T * np.arange(int(math.floor(duration / T + 1e-9)) + 1)
    if duration - ts[-1] > 1e-9 * max(1.0, duration):
        ts = np.append(ts, duration)
    else:
        ts[-1] = duration
    return ts


def reference_to_msg(traj: Trajectory, model: ModelParams, start: Any) -> tuple[Any, Any]:
    """``(MultiDOFJointTrajectory, Path)`` of ``traj`` sampled at ``model.T`` (see module doc).

    Parameters
    ----------
    traj : Trajectory
        The reference.
    model : ModelParams
        Sample time and the model whose feed-forward is inverted into accelerations.
    start : Time, rclpy Time or int
        Absolute start time (``header.stamp``).
    """
    from builtin_interfaces.msg import Duration
    from geometry_msgs.msg import Transform, Twist
    from trajectory_msgs.msg import MultiDOFJointTrajectory, MultiDOFJointTrajectoryPoint

    from bsr_ros.convert import quaternion_msg

    ts = sample_times(traj.duration, model.T)
    xd, tau = traj.sample(ts, model)
    du = (tau[:, 0] - surge_drag(xd[:, 3], model)) / model.b1
    dr = (tau[:, 1] - yaw_drag(xd[:, 4], model)) / model.a1
    start_msg = to_stamp(start)
    start_ns = stamp_to_ns(start_msg)
    msg = MultiDOFJointTrajectory()
    msg.header.stamp = start_msg
    msg.header.frame_id = "pool"
    msg.joint_names = ["base_link"]
    points = []
    stamps = []
    last = len(ts) - 1
    for k, t in enumerate(ts):
        # the final stop rounds up, so that its time is not before the end of the motion
        ns = math.ceil(float(t) * _NS) if k == last else round(float(t) * _NS)
        tr = Transform()
        tr.translation.x, tr.translation.y = float(xd[k, 0]), float(xd[k, 1])
        tr.rotation = quaternion_msg(float(xd[k, 2]))
        vel = Twist()
        vel.linear.x, vel.angular.z = float(xd[k, 3]), float(xd[k, 4])
        acc = Twist()
        acc.linear.x, acc.angular.z = float(du[k]), float(dr[k])
        sec, nsec = divmod(ns, _NS)
        points.append(MultiDOFJointTrajectoryPoint(
            transforms=[tr], velocities=[vel], accelerations=[acc],
            time_from_start=Duration(sec=sec, nanosec=nsec)))
        stamps.append(ns_to_stamp(start_ns + ns))
    msg.points = points
    path = make_path(start_msg, xd[:, :3], frame_id="pool", stamps=stamps)
    return msg, path


# ---------------------------------------------------------------------------- receiving side
class SampledTrajectory(Trajectory):
    """Piecewise-linear reference through timed samples (what the controller rebuilds).

    Between samples every component (x, y, theta, u, r and the accelerations du/dt, dr/dt) is
    interpolated linearly; outside ``[0, duration)`` the reference is at rest (u = r = 0),
    holding its first / last pose, as the analytic trajectories do. The feed-forward of
    :meth:`sample` follows from the interpolated accelerations with the caller's model.

    Parameters
    ----------
    times : array_like, shape (N,)
        Strictly increasing times since the start [s], the first 0.
    states : array_like, shape (N, 5)
        ``[x, y, theta, u, r]`` per sample (pool frame; theta is unwrapped here).
    accelerations : array_like, shape (N, 2), optional
        ``[du/dt, dr/dt]`` per sample [m/s^2, rad/s^2] (default zero).
    name : str
        Name reported in logs.
    """

    def __init__(self, times: ArrayLike, states: ArrayLike,
                 accelerations: ArrayLike | None = None, name: str = "sampled") -> None:
        ts = np.asarray(times, dtype=float)
        xs = np.array(states, dtype=float)
        acc = (np.zeros((ts.size, 2)) if accelerations is None
               else np.asarray(accelerations, dtype=float))
        if ts.ndim != 1 or ts.size < 2 or xs.shape != (ts.size, 5) or acc.shape != (ts.size, 2):
            raise ValueError(f"need N >= 2 times with (N, 5) states and (N, 2) accelerations, "
                             f"got {ts.shape}, {xs.shape}, {acc.shape}")
        if not (np.all(np.isfinite(ts)) and np.all(np.isfinite(xs)) and np.all(np.isfinite(acc))):
            raise ValueError("reference samples must be finite")
        if abs(ts[0]) > 1e-9 or np.any(np.diff(ts) <= 0.0):
            raise ValueError("reference times must start at 0 and strictly increase")
        xs[:, 2] = np.unwrap(xs[:, 2])
        self.name = name
        self.times, self.states, self.accelerations = ts, xs, acc
        self.duration = float(ts[-1])
        self.in_pool = False
        self.x0 = np.array([xs[0, 0], xs[0, 1], xs[0, 2], 0.0, 0.0])

    def _pose_speed(self, t: NDArray):
        ts, xs, acc = self.times, self.states, self.accelerations
        tc = np.clip(t, 0.0, self.duration)
        cols = [np.interp(tc, ts, xs[:, i]) for i in range(5)]
        du, dr = np.interp(tc, ts, acc[:, 0]), np.interp(tc, ts, acc[:, 1])
        moving = (t >= 0.0) & (t < self.duration)
        z = np.zeros_like(tc)
        return (cols[0], cols[1], cols[2], np.where(moving, cols[3], z),
                np.where(moving, cols[4], z), np.where(moving, du, z), np.where(moving, dr, z))


def reference_from_msg(msg: Any) -> tuple[int, SampledTrajectory]:
    """Start time [ns] and the reference of a ``MultiDOFJointTrajectory`` (see module doc).

    Points without ``accelerations`` get zero accelerations.

    Raises
    ------
    ValueError
        Fewer than two points, a point without transform or velocity, non-finite values,
        times not starting at 0 or not increasing.
    """
    pts = list(msg.points)
    if len(pts) < 2:
        raise ValueError(f"reference has {len(pts)} points, need at least 2")
    n = len(pts)
    ts = np.empty(n)
    xs = np.empty((n, 5))
    acc = np.zeros((n, 2))
    for k, p in enumerate(pts):
        if not p.transforms or not p.velocities:
            raise ValueError(f"reference point {k} lacks transforms[0] or velocities[0]")
        ts[k] = (int(p.time_from_start.sec) * _NS + int(p.time_from_start.nanosec)) / _NS
        tr, vel = p.transforms[0], p.velocities[0]
        xs[k] = (tr.translation.x, tr.translation.y, quaternion_to_yaw(tr.rotation),
                 vel.linear.x, vel.angular.z)
        if p.accelerations:
            acc[k] = (p.accelerations[0].linear.x, p.accelerations[0].angular.z)
    return stamp_to_ns(msg.header.stamp), SampledTrajectory(ts, xs, acc, name="reference")


def reference_from_cdr(raw: bytes) -> tuple[int, SampledTrajectory]:
    """:func:`reference_from_msg` of a *serialized* ``MultiDOFJointTrajectory``.

    The controller takes its reference serialized and reads it here: rclpy's deserialization
    builds some 20 000 Python message objects for a 1600-point reference (about 35 ms on
    the robot's class of machine, a stall of the loop), this reads the numbers it needs
    straight off the bytes (a few ms). Same result, same checks as :func:`reference_from_msg`.

    Raises
    ------
    ValueError
        A malformed or truncated serialization, and whatever :func:`reference_from_msg`
        refuses.
    """
    r = CdrReader(raw, "serialized reference")
    start_ns = r.header()
    for _ in range(r.count(4)):  # joint_names
        r.skip_string()
    n = r.count(8)
    if n < 2:
        raise ValueError(f"reference has {n} points, need at least 2")
    ts = np.empty(n)
    xs = np.empty((n, 5))
    acc = np.zeros((n, 2))
    for k in range(n):
        n_tf = r.count(56)
        tf = r.doubles(7 * n_tf)
        n_vel = r.count(48)
        vel = r.doubles(6 * n_vel)
        n_acc = r.count(48)
        ac = r.doubles(6 * n_acc)
        t_ns = r.stamp_ns()
        if not n_tf or not n_vel:
            raise ValueError(f"reference point {k} lacks transforms[0] or velocities[0]")
        ts[k] = t_ns / _NS
        xs[k] = (tf[0], tf[1], quaternion_to_yaw(tf[3:7]), vel[0], vel[5])
        if n_acc:
            acc[k] = (ac[0], ac[5])
    return start_ns, SampledTrajectory(ts, xs, acc, name="reference")


# ---------------------------------------------------------------------------- node
class TrajectoryNode(Node):
    """The ``trajectory_publisher`` node (see the module docstring)."""

    NODE_NAME = NODE_NAME

    def __init__(self, **kwargs: Any) -> None:
        from nav_msgs.msg import Path
        from trajectory_msgs.msg import MultiDOFJointTrajectory

        super().__init__(NODE_NAME, **kwargs)
        values = declare_and_validate(self, TRAJECTORY_NODE_PARAMS + MODEL_PARAMS)
        self.model = ModelParams.from_flat(values)
        self.settings = s = TrajectoryNodeSettings.from_flat(values)
        if s.waypoints and s.name != "waypoints":
            self.get_logger().warning(
                f"trajectory.waypoints '{s.waypoints}' ignored for trajectory '{s.name}'")
        try:
            self.trajectory = make_trajectory(
                s.name, speed=s.speed, waypoints=s.waypoints if s.name == "waypoints" else None)
        except TrajectoryError as exc:
            key = "trajectory.waypoints" if s.name == "waypoints" else "trajectory.name"
            raise ConfigError(f"parameter '{key}': {exc}") from exc
        feas = self.trajectory.check_feasible(self.model, u_cap=s.u_cap,
                                              wall_margin=s.wall_margin)
        if not feas.ok:
            raise ConfigError(f"trajectory '{s.name}' is infeasible with drag "
                              f"'{self.model.drag}': {feas.reason}")
        self._pub_traj = self.create_publisher(MultiDOFJointTrajectory, "reference/trajectory",
                                               latched_qos())
        self._pub_path = self.create_publisher(Path, "reference/path", latched_qos())
        self.start_ns: int | None = None
        self._diag_sub: Any = None
        if s.start_on == "controller_ready":
            from diagnostic_msgs.msg import DiagnosticArray

            self._diag_sub = self.create_subscription(DiagnosticArray, "/diagnostics",
                                                      self._on_diagnostics, diagnostics_qos())
            self.get_logger().info(f"'{s.name}' waits for the controller's first answer")
        else:
            self._publish(self.get_clock().now().nanoseconds)

    def _on_diagnostics(self, msg: Any) -> None:
        if self.start_ns is not None:
            return
        for st in msg.status:
            step = controller_step(st)
            if step is not None:  # the controller answered an odometry stamped step.stamp_ns
                self.destroy_subscription(self._diag_sub)
                self._diag_sub = None
                self._publish(step.stamp_ns)
                return

    def _publish(self, moment_ns: int) -> None:
        """Publish the reference starting ``start_delay_s`` after ``moment_ns``."""
        s = self.settings
        start = moment_ns + round(s.start_delay_s * _NS)
        self.start_ns = start
        traj_msg, path_msg = reference_to_msg(self.trajectory, self.model, start)
        self._pub_traj.publish(traj_msg)
        self._pub_path.publish(path_msg)
        self.get_logger().info(
            f"published '{s.name}' ({len(traj_msg.points)} points, {self.trajectory.duration:.2f}"
            f" s, drag '{self.model.drag}'), start at {start / _NS:.3f} s")
        if self.get_parameter("use_sim_time").value:
            # nothing here reads the clock any more: stop taking /clock, which would wake
            # this process at every simulator step (only log lines carry its time now)
            self.set_parameters([Parameter("use_sim_time", Parameter.Type.BOOL, False)])


def main(args: list[str] | None = None) -> None:
    """Console entry point: ``bsr-trajectory --ros-args --params-file FILE -r __ns:=/bsr``."""
    run(TrajectoryNode, args)


if __name__ == "__main__":
    main()
