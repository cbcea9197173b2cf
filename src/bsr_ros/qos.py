"""QoS profiles of the topic contract (see ``DESIGN.md``).

``latched``
    reference trajectory and path: reliable, transient-local, keep-last 1, so a controller
    started after the trajectory publisher still receives the whole reference.
``sensor``
    ``imu/data``, ``camera/*``, ``odom``, ``sim/ground_truth``: reliable, volatile, keep-last
    a few. Lockstep sim time needs *reliable* delivery: a lost measurement or command would
    stall the loop until the simulator's bounded wait expires.
``command``
    ``cmd/wrench``, ``thrusters/command``: reliable, volatile, keep-last a few.
``clock``
    the simulator's ``/clock`` publisher: reliable keep-last 1 (rclpy's time source
    subscribes best-effort, which a reliable publisher serves).
``diagnostics``
    ``/diagnostics``: reliable, volatile, keep-last 10 (the ROS default).

Functions, not module constants, so this module imports without rclpy.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:  # pragma: no cover
    from rclpy.qos import QoSProfile

__all__ = ["clock_qos", "command_qos", "diagnostics_qos", "latched_qos", "sensor_qos"]


def _profile(depth: int, transient_local: bool) -> QoSProfile:
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    if isinstance(depth, bool) or not isinstance(depth, int) or depth < 1:
        raise ValueError(f"QoS depth must be a positive integer, got {depth!r}")
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=(DurabilityPolicy.TRANSIENT_LOCAL if transient_local
                    else DurabilityPolicy.VOLATILE),
    )


def latched_qos() -> QoSProfile:
    """Reliable, transient-local, keep-last 1: late joiners get the last message."""
    return _profile(1, transient_local=True)


def sensor_qos(depth: int = 5) -> QoSProfile:
    """Reliable, volatile, keep-last ``depth``: measurements and odometry."""
    return _profile(depth, transient_local=False)


def command_qos(depth: int = 5) -> QoSProfile:
    """Reliable, volatile, keep-last ``depth``: wrench and thruster commands."""
    return _profile(depth, transient_local=False)


def clock_qos() -> QoSProfile:
    """Reliable, volatile, keep-last 1: the ``/clock`` publisher."""
    return _profile(1, transient_local=False)


def diagnostics_qos(depth: int = 10) -> QoSProfile:
    """Reliable, volatile, keep-last ``depth`` (default 10): ``/diagnostics``."""
    return _profile(depth, transient_local=False)
