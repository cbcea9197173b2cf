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

:func:`apply_dds_profile` points Fast DDS at the suite's writer profile
(``fastdds_profiles.xml`` beside this module) before a process creates its first node.
"""

from __future__ import annotations

import os
from collections.abc import MutableMapping
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # pragma: no cover
    from rclpy.qos import QoSProfile

__all__ = ["DDS_PROFILE", "DDS_PROFILE_ENV", "apply_dds_profile", "clock_qos", "command_qos",
           "diagnostics_qos", "latched_qos", "sensor_qos"]

#: The suite's Fast DDS profile (a default data-writer profile: see the file's comment).
DDS_PROFILE = Path(__file__).with_name("fastdds_profiles.xml")
#: The environment variable through which Fast DDS (and rmw_fastrtps) read XML profiles.
DDS_PROFILE_ENV = "FASTRTPS_DEFAULT_PROFILES_FILE"


def apply_dds_profile(environ: MutableMapping[str, str] | None = None) -> str | None:
    """Point Fast DDS at :data:`DDS_PROFILE` unless the environment already chose.

    Call before the process's first ``rclpy.init`` (Fast DDS reads the variable when it
    creates the first participant). Nothing changes when ``FASTRTPS_DEFAULT_PROFILES_FILE``
    is set (even empty: the caller's own profile, or none), when ``RMW_IMPLEMENTATION`` names
    another middleware than ``rmw_fastrtps_cpp``, or when ``BSR_DDS_PROFILE=0``.

    Parameters
    ----------
    environ : mutable mapping, optional
        The environment to update (default ``os.environ``).

    Returns
    -------
    str or None
        The profile path now set, or None when nothing was changed.
    """
    env = os.environ if environ is None else environ
    if DDS_PROFILE_ENV in env or env.get("BSR_DDS_PROFILE", "1").strip() == "0":
        return None
    if env.get("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp").strip() not in ("", "rmw_fastrtps_cpp"):
        return None
    env[DDS_PROFILE_ENV] = str(DDS_PROFILE)
    return env[DDS_PROFILE_ENV]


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
