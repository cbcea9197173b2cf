"""Conversions between the numeric core and ROS messages.

Angles: yaw [rad] counter-clockwise about +z (REP-103); planar quaternions carry only yaw.
Time: ``builtin_interfaces/Time`` stamps <-> integer nanoseconds (exact, used for lockstep
stamp matching) or float seconds. States are ``[x, y, theta, u, r]``: pose in ``pool``,
twist ``(u, r)`` in ``base_link``.

The pure functions (:func:`wrap_angle`, :func:`yaw_to_quaternion`,
:func:`quaternion_to_yaw`, :func:`stamp_to_ns`, ...) work on plain numbers or on any
message-like object; the ``make_*`` builders import the message packages when called, so
this module imports without ROS.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

__all__ = [
    "DIAG_LEVELS",
    "ControllerStep",
    "ControllerSteps",
    "controller_step",
    "make_diagnostic_array",
    "make_diagnostic_status",
    "make_odometry",
    "make_path",
    "ns_to_stamp",
    "odometry_to_state",
    "quaternion_msg",
    "quaternion_to_yaw",
    "sec_to_stamp",
    "stamp_to_ns",
    "stamp_to_sec",
    "to_stamp",
    "wrap_angle",
    "yaw_to_quaternion",
]

_NS = 1_000_000_000

#: Diagnostic level names -> ``diagnostic_msgs/DiagnosticStatus.level`` values.
DIAG_LEVELS = {"OK": 0, "WARN": 1, "ERROR": 2, "STALE": 3}


# ---------------------------------------------------------------------------- angles
def wrap_angle(a: float) -> float:
    """Wrap an angle [rad] into ``(-pi, pi]``."""
    a = float(a)
    if not math.isfinite(a):
        raise ValueError(f"cannot wrap non-finite angle {a!r}")
    w = a - 2.0 * math.pi * math.ceil((a - math.pi) / (2.0 * math.pi))
    # guard the open end against rounding
    return math.pi if w <= -math.pi else w


def yaw_to_quaternion(yaw: float) -> tuple[float, float, float, float]:
    """Planar quaternion ``(x, y, z, w)`` of a rotation by ``yaw`` [rad] about +z."""
    h = 0.5 * float(yaw)
    return (0.0, 0.0, math.sin(h), math.cos(h))


def quaternion_to_yaw(q: Any) -> float:
    """Yaw [rad] in ``(-pi, pi]`` of a quaternion (Z-Y-X Euler; exact for planar ones).

    Parameters
    ----------
    q : geometry_msgs/Quaternion or sequence
        An object with ``x, y, z, w`` attributes, or ``(x, y, z, w)``.
    """
    if hasattr(q, "w"):
        x, y, z, w = float(q.x), float(q.y), float(q.z), float(q.w)
    else:
        x, y, z, w = (float(v) for v in q)
    n2 = x * x + y * y + z * z + w * w
    if not math.isfinite(n2) or n2 < 1e-12:
        raise ValueError(f"quaternion {(x, y, z, w)} is not a rotation (norm {math.sqrt(n2)})")
    return wrap_angle(math.atan2(2.0 * (w * z + x * y), w * w + x * x - y * y - z * z))


def quaternion_msg(yaw: float) -> Any:
    """``geometry_msgs/Quaternion`` of a rotation by ``yaw`` [rad] about +z."""
    from geometry_msgs.msg import Quaternion

    x, y, z, w = yaw_to_quaternion(yaw)
    return Quaternion(x=x, y=y, z=z, w=w)


# ---------------------------------------------------------------------------- time
def stamp_to_ns(stamp: Any) -> int:
    """Integer nanoseconds of a ``builtin_interfaces/Time`` (or anything with sec, nanosec)."""
    return int(stamp.sec) * _NS + int(stamp.nanosec)


def stamp_to_sec(stamp: Any) -> float:
    """Float seconds of a ``builtin_interfaces/Time``."""
    return stamp_to_ns(stamp) / _NS


def ns_to_stamp(ns: int) -> Any:
    """``builtin_interfaces/Time`` of integer nanoseconds (floor division for negatives)."""
    from builtin_interfaces.msg import Time

    if isinstance(ns, bool) or not isinstance(ns, (int, np.integer)):
        raise TypeError(f"nanoseconds must be an integer, got {ns!r}")
    sec, nsec = divmod(int(ns), _NS)
    return Time(sec=sec, nanosec=nsec)


def sec_to_stamp(t: float) -> Any:
    """``builtin_interfaces/Time`` of float seconds (rounded to the nearest nanosecond)."""
    if not math.isfinite(float(t)):
        raise ValueError(f"cannot stamp non-finite time {t!r}")
    return ns_to_stamp(round(float(t) * _NS))


def to_stamp(stamp: Any) -> Any:
    """Normalise a stamp: ``builtin_interfaces/Time`` as is, ``rclpy.time.Time`` via
    ``to_msg()``, an integer as nanoseconds."""
    if hasattr(stamp, "to_msg"):
        return stamp.to_msg()
    if hasattr(stamp, "nanosec"):
        return stamp
    if isinstance(stamp, (int, np.integer)) and not isinstance(stamp, bool):
        return ns_to_stamp(int(stamp))
    raise TypeError(
        f"stamp must be a builtin_interfaces/Time, rclpy Time or integer nanoseconds, "
        f"got {stamp!r}"
    )


# ---------------------------------------------------------------------------- odometry
_PLANAR_FLAT: dict[tuple[int, ...], np.ndarray] = {}  # flat (6x6) indices of a planar block


def _cov6(cov: ArrayLike | None, planar_idx: tuple[int, ...], what: str) -> np.ndarray:
    """A 6x6 row-major covariance, flat float64 (36,), from ``None`` (zeros), a full
    (6, 6)/(36,) matrix or a planar block over ``planar_idx`` of the 6 axes (x, y, z, rot x,
    rot y, rot z). An ndarray, not a list: the message's setter then skips its per-element
    checks (the finiteness is checked here)."""
    out = np.zeros(36)
    if cov is None:
        return out
    c = np.asarray(cov, dtype=float)
    k = len(planar_idx)
    if c.shape in ((6, 6), (36,)):
        out[:] = c.ravel()
    elif c.shape == (k, k):
        flat = _PLANAR_FLAT.get(planar_idx)
        if flat is None:
            idx = np.asarray(planar_idx)
            flat = _PLANAR_FLAT[planar_idx] = (6 * idx[:, None] + idx).ravel()
        out[flat] = c.ravel()
    else:
        raise ValueError(f"{what} covariance must have shape (6, 6), (36,) or ({k}, {k}), "
                         f"got {c.shape}")
    if not np.isfinite(out).all():
        raise ValueError(f"{what} covariance must be finite")
    return out


def _finite_state(state: ArrayLike) -> list[float]:
    """``state`` as five finite floats ``[x, y, theta, u, r]``, or ValueError."""
    s = np.asarray(state, dtype=float)
    values = s.tolist() if s.shape == (5,) else []
    if len(values) != 5 or not all(math.isfinite(v) for v in values):
        raise ValueError(f"state must be 5 finite numbers [x, y, theta, u, r], got {state!r}")
    return values


def make_odometry(
    stamp: Any,
    state: ArrayLike,
    frame_id: str = "pool",
    child_frame_id: str = "base_link",
    pose_covariance: ArrayLike | None = None,
    twist_covariance: ArrayLike | None = None,
) -> Any:
    """``nav_msgs/Odometry`` of a state ``[x, y, theta, u, r]``.

    Parameters
    ----------
    stamp : Time, rclpy Time or int
        Header stamp (see :func:`to_stamp`).
    state : array_like, shape (5,)
        Pose in ``frame_id`` [m, m, rad] and twist in ``child_frame_id`` (u [m/s], r [rad/s]).
    pose_covariance : array_like, optional
        Full (6, 6) / (36,) or planar (3, 3) over ``(x, y, yaw)`` [m^2, rad^2].
    twist_covariance : array_like, optional
        Full (6, 6) / (36,) or planar (2, 2) over ``(u, r)``.
    """
    from nav_msgs.msg import Odometry

    x, y, theta, u, r = _finite_state(state)
    msg = Odometry()
    msg.header.stamp = to_stamp(stamp)
    msg.header.frame_id = frame_id
    msg.child_frame_id = child_frame_id
    msg.pose.pose.position.x = x
    msg.pose.pose.position.y = y
    msg.pose.pose.orientation = quaternion_msg(theta)
    msg.pose.covariance = _cov6(pose_covariance, (0, 1, 5), "pose")
    msg.twist.twist.linear.x = u
    msg.twist.twist.angular.z = r
    msg.twist.covariance = _cov6(twist_covariance, (0, 5), "twist")
    return msg


def odometry_to_state(msg: Any) -> np.ndarray:
    """State ``[x, y, theta, u, r]`` of a ``nav_msgs/Odometry`` (theta in ``(-pi, pi]``)."""
    p, t = msg.pose.pose, msg.twist.twist
    return np.array([p.position.x, p.position.y, quaternion_to_yaw(p.orientation),
                     t.linear.x, t.angular.z], dtype=float)


def make_path(stamp: Any, poses: ArrayLike, frame_id: str = "pool",
              stamps: Sequence[Any] | None = None) -> Any:
    """``nav_msgs/Path`` through planar poses.

    Parameters
    ----------
    stamp : Time, rclpy Time or int
        Path header stamp.
    poses : array_like, shape (N, 3)
        ``(x, y, yaw)`` per pose in ``frame_id`` [m, m, rad].
    stamps : sequence, optional
        One stamp per pose (default: ``stamp`` for all).
    """
    from geometry_msgs.msg import PoseStamped
    from nav_msgs.msg import Path

    arr = np.asarray(poses, dtype=float)
    if arr.ndim != 2 or arr.shape[1] != 3 or not np.all(np.isfinite(arr)):
        raise ValueError(f"poses must be finite with shape (N, 3), got shape {arr.shape}")
    if stamps is not None and len(stamps) != len(arr):
        raise ValueError(f"got {len(stamps)} stamps for {len(arr)} poses")
    msg = Path()
    msg.header.stamp = to_stamp(stamp)
    msg.header.frame_id = frame_id
    for i, (x, y, yaw) in enumerate(arr):
        ps = PoseStamped()
        ps.header.stamp = to_stamp(stamps[i]) if stamps is not None else msg.header.stamp
        ps.header.frame_id = frame_id
        ps.pose.position.x, ps.pose.position.y = float(x), float(y)
        ps.pose.orientation = quaternion_msg(yaw)
        msg.poses.append(ps)
    return msg


# ---------------------------------------------------------------------------- diagnostics
def _fmt(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (float, np.floating)):
        return f"{float(v):.6g}"
    return str(v)


def _diag_level(level: int | str) -> int:
    """The ``DiagnosticStatus`` level byte of ``"OK"`` ... ``"STALE"`` or 0..3, or ValueError."""
    lv = DIAG_LEVELS.get(level) if isinstance(level, str) else level
    if lv not in DIAG_LEVELS.values():
        raise ValueError(f"diagnostic level must be one of {list(DIAG_LEVELS)} or 0..3, "
                         f"got {level!r}")
    return lv


def make_diagnostic_status(name: str, level: int | str, message: str,
                           values: Mapping[str, Any] | None = None,
                           hardware_id: str = "") -> Any:
    """``diagnostic_msgs/DiagnosticStatus``.

    Parameters
    ----------
    name : str
        Status name, e.g. ``"bsr/simulator"``.
    level : int or {"OK", "WARN", "ERROR", "STALE"}
        Severity.
    message : str
        One-line summary.
    values : mapping, optional
        Key/value pairs; floats are formatted with 6 significant digits.
    """
    from diagnostic_msgs.msg import DiagnosticStatus, KeyValue

    st = DiagnosticStatus(name=name, message=message, hardware_id=hardware_id)
    st.level = bytes([_diag_level(level)])
    st.values = [KeyValue(key=str(k), value=_fmt(v)) for k, v in (values or {}).items()]
    return st


def make_diagnostic_array(stamp: Any, statuses: Sequence[Any]) -> Any:
    """``diagnostic_msgs/DiagnosticArray`` of ``statuses``, stamped ``stamp``."""
    from diagnostic_msgs.msg import DiagnosticArray

    arr = DiagnosticArray()
    arr.header.stamp = to_stamp(stamp)
    arr.status = list(statuses)
    return arr


@dataclass(frozen=True)
class ControllerStep:
    """What the controller's per-odometry diagnostic says about one step.

    Attributes
    ----------
    stamp_ns : int
        Stamp of the odometry the step answered [ns].
    solver_status : str or None
        OSQP status (``"solved"`` ...), ``"analytic"`` / ``"open_loop"``, or None (zero wrench).
    compute_ms : float or None
        Wall time of the controller step [ms].
    slack : float or None
        The MPC's slack.
    values : dict
        All key/value pairs of the status.
    """

    stamp_ns: int
    solver_status: str | None
    compute_ms: float | None
    slack: float | None
    values: dict[str, str]


def controller_step(status: Any) -> ControllerStep | None:
    """Parse a ``diagnostic_msgs/DiagnosticStatus`` of the controller's per-step kind.

    Returns None for any other status (another node's, or the controller's periodic summary,
    which carries no ``stamp_ns``) and for malformed values.
    """
    if "controller" not in status.name:
        return None
    vals = {kv.key: kv.value for kv in status.values}
    try:
        k = int(vals["stamp_ns"])
        cm = float(vals["compute_ms"]) if "compute_ms" in vals else None
        sl = float(vals["slack"]) if "slack" in vals else None
    except (KeyError, ValueError):
        return None
    return ControllerStep(k, vals.get("solver_status"), cm, sl, vals)


@dataclass
class ControllerSteps:
    """The controller's per-step diagnostics gathered by odometry stamp [ns] (what the
    launcher's monitor and ``bsr-report`` hand to :func:`bsr_sim.runner.run_from_stamps`).
    A later status for a stamp replaces an earlier one."""

    status: dict[int, str] = field(default_factory=dict)
    step_ms: dict[int, float] = field(default_factory=dict)
    slack: dict[int, float] = field(default_factory=dict)
    #: the wrench ``[Fu, Fr]`` the controller published for the stamp (first status wins:
    #: a later one for the same stamp answers a repeated measurement with the same wrench)
    wrench: dict[int, np.ndarray] = field(default_factory=dict)

    def add(self, step: ControllerStep) -> None:
        """Record what ``step`` says (the fields it carries)."""
        k = step.stamp_ns
        if k not in self.wrench and "fu_n" in step.values and "fr_nm" in step.values:
            try:
                self.wrench[k] = np.array([float(step.values["fu_n"]),
                                           float(step.values["fr_nm"])])
            except ValueError:
                pass
        if step.solver_status is not None:
            self.status[k] = step.solver_status
        if step.compute_ms is not None:
            self.step_ms[k] = step.compute_ms
        if step.slack is not None:
            self.slack[k] = step.slack
