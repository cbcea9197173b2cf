"""Plain-CDR (XCDR1) reading and writing of the loop's hot messages, without rclpy objects.

A ROS 2 message serialized by rmw_fastrtps is a 4-byte encapsulation header (``00 01`` little
endian, ``00 00`` big endian, then two option bytes) followed by the fields in order, each
aligned to its own size counted from the end of that header; a string is a ``uint32`` length
(with the terminating NUL) and its bytes.

Building a ``nav_msgs/Odometry`` in Python and letting rclpy convert it cost about 0.2 ms
on this project's 2-core machine, and deserializing one into Python objects another 0.13 ms
(a ``WrenchStamped``: 0.05 and 0.07 ms); both sit on the loop's critical path (the
localization's ``odom`` to the controller, its ``cmd/wrench`` to the thruster driver). The
functions here do the same in a few microseconds. :func:`odometry_cdr` writes what
``rclpy.serialization.serialize_message`` would (padding bytes zero), :func:`odometry_from_cdr`
reads the stamp and the planar state back; the tests check both against rclpy's own
serialization.
"""

from __future__ import annotations

import functools
import math
import struct
from collections.abc import Mapping
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .convert import _cov6, _diag_level, _finite_state, _fmt, quaternion_to_yaw, yaw_to_quaternion

__all__ = ["STAMP_LIMIT_NS", "CdrReader", "ImageView", "ImuCdrWriter", "ImuView", "OdometryView",
           "Vector3View", "check_stamp_ns", "diagnostic_array_cdr", "image_from_cdr",
           "imu_from_cdr", "joint_state_cdr", "joint_state_from_cdr", "odometry_cdr",
           "odometry_from_cdr", "pose_with_covariance_stamped_cdr", "restamp_cdr",
           "wrench_from_cdr", "wrench_stamped_cdr"]

_NS = 1_000_000_000
_LE_HEADER = b"\x00\x01\x00\x00"
_STAMP = struct.Struct("<iI")
_ODOM_DOUBLES = struct.Struct("<85d")  # pose (7), its covariance (36), twist (6), covariance


class CdrReader:
    """Sequential reader of a plain-CDR serialized message.

    Parameters
    ----------
    raw : bytes
        The serialized message, encapsulation header included.
    what : str
        What it is, for the error messages (``"serialized reference"``, ...).

    Raises
    ------
    ValueError
        Not plain CDR (encapsulation header), or (from the readers) a field past the end.
    """

    def __init__(self, raw: bytes, what: str = "serialized message") -> None:
        if len(raw) < 4 or raw[0] != 0 or raw[1] not in (0, 1):
            raise ValueError(f"{what}: not a plain CDR message (encapsulation header)")
        self.e = "<" if raw[1] == 1 else ">"
        self.b = raw
        self.o = 4
        self.what = what

    def take(self, fmt: str, size: int, align: int) -> tuple:
        """Unpack ``fmt`` (``size`` bytes) at the next offset aligned to ``align``."""
        self.o += (-(self.o - 4)) % align
        if self.o + size > len(self.b):
            raise ValueError(f"{self.what} ends early (at byte {self.o})")
        out = struct.unpack_from(self.e + fmt, self.b, self.o)
        self.o += size
        return out

    def u32(self) -> int:
        """One ``uint32``."""
        return self.take("I", 4, 4)[0]

    def count(self, item_bytes: int) -> int:
        """A sequence length, checked against the bytes left (``item_bytes`` per item)."""
        n = self.u32()
        if n * item_bytes > len(self.b) - self.o:
            raise ValueError(f"sequence of {n} items does not fit in the {self.what}")
        return n

    def doubles(self, n: int) -> tuple:
        """``n`` float64 values."""
        return self.take(f"{n}d", 8 * n, 8) if n else ()

    def stamp_ns(self) -> int:
        """A ``builtin_interfaces/Time`` as integer nanoseconds."""
        sec, nsec = self.take("iI", 8, 4)
        return sec * _NS + nsec

    def string(self) -> str:
        """A string (UTF-8, without its NUL)."""
        n = self.count(1)
        if n < 1:
            raise ValueError(f"{self.what}: string without its terminating NUL")
        data = self.b[self.o:self.o + n - 1]
        self.o += n
        try:
            return data.decode()
        except UnicodeDecodeError as exc:
            raise ValueError(f"{self.what}: string is not UTF-8 ({exc})") from None

    def header(self) -> int:
        """A ``std_msgs/Header``: its stamp [ns] (the frame id is stepped over)."""
        stamp = self.stamp_ns()
        self.skip_string()
        return stamp

    def skip_string(self) -> None:
        """Step over a string."""
        n = self.count(1)
        self.o += n


def _string(s: str, offset: int) -> bytes:
    """A CDR string at body ``offset`` (4-aligned), padded to the next multiple of 4."""
    data = s.encode() + b"\x00"
    out = struct.pack("<I", len(data)) + data
    return out + b"\x00" * ((-(offset + len(out))) % 4)


#: Stamps a message can carry [ns]: ``builtin_interfaces/Time`` seconds are an int32 (>= 0
#: here: the loop's stamps are sim time from 0 or wall time).
STAMP_LIMIT_NS = 2**31 * _NS


def check_stamp_ns(stamp_ns: int) -> int:
    """``stamp_ns`` as an int if a written message can carry it, else ValueError.

    The readers return whatever stamp a frame holds (negative seconds included); a node that
    answers a message with its stamp checks it with this first, as the writers do.
    """
    stamp_ns = int(stamp_ns)
    if not 0 <= stamp_ns < STAMP_LIMIT_NS:
        raise ValueError(f"stamp {stamp_ns} ns is outside [0, 2^31) s")
    return stamp_ns


def _stamp(stamp_ns: int) -> bytes:
    """A ``builtin_interfaces/Time`` (checked, little endian)."""
    return _STAMP.pack(*divmod(check_stamp_ns(stamp_ns), _NS))


def _header(stamp_ns: int, frame_id: str) -> bytes:
    """A ``std_msgs/Header`` at the start of the body (stamp, frame id, padded to 4)."""
    return _stamp(stamp_ns) + _string(frame_id, 8)


def odometry_cdr(stamp_ns: int, state: ArrayLike, pose_covariance: ArrayLike | None = None,
                 twist_covariance: ArrayLike | None = None, frame_id: str = "pool",
                 child_frame_id: str = "base_link") -> bytes:
    """A serialized (little-endian plain CDR) ``nav_msgs/Odometry``.

    The same message as :func:`bsr_ros.convert.make_odometry` with full covariances.

    Parameters
    ----------
    stamp_ns : int
        ``header.stamp`` [ns], in ``[0, 2^31)`` s.
    state : array_like, shape (5,)
        ``[x, y, theta, u, r]``: pose in ``frame_id`` [m, m, rad], twist in
        ``child_frame_id`` (u [m/s] along x, r [rad/s] about z).
    pose_covariance, twist_covariance : array_like
        Full (6, 6) / (36,) row-major covariances, or the planar blocks: (3, 3) over
        ``(x, y, yaw)`` [m^2, rad^2] and (2, 2) over ``(u, r)`` [(m/s)^2, (rad/s)^2], as
        :func:`~bsr_ros.convert.make_odometry` takes them; None: zeros.

    Raises
    ------
    ValueError
        Non-finite state or covariance, wrong shapes, a stamp outside [0, 2^31) s.
    """
    x, y, th, u, r = _finite_state(state)
    pc = _cov6(pose_covariance, (0, 1, 5), "pose")
    tc = _cov6(twist_covariance, (0, 5), "twist")
    head = _header(stamp_ns, frame_id)
    head += _string(child_frame_id, len(head))
    head += b"\x00" * ((-len(head)) % 8)
    h = 0.5 * th
    values = [x, y, 0.0, 0.0, 0.0, math.sin(h), math.cos(h), *pc.tolist(),
              u, 0.0, 0.0, 0.0, 0.0, r, *tc.tolist()]
    return _LE_HEADER + head + _ODOM_DOUBLES.pack(*values)


class OdometryView(NamedTuple):
    """The fields of a serialized ``nav_msgs/Odometry`` the loop uses (see
    :func:`odometry_from_cdr`): stamp [ns], position ``x, y`` [m], orientation quaternion
    ``(x, y, z, w)``, ``u = twist.linear.x`` [m/s], ``r = twist.angular.z`` [rad/s]."""

    stamp_ns: int
    x: float
    y: float
    orientation: tuple[float, float, float, float]
    u: float
    r: float

    def state(self) -> NDArray[np.float64]:
        """``[x, y, theta, u, r]``, the same numbers as
        :func:`bsr_ros.convert.odometry_to_state` of the deserialized message (``theta`` by
        :func:`~bsr_ros.convert.quaternion_to_yaw`, which raises ValueError for an
        orientation that is not a rotation)."""
        return np.array([self.x, self.y, quaternion_to_yaw(self.orientation), self.u, self.r],
                        dtype=float)


def odometry_from_cdr(raw: bytes) -> OdometryView:
    """Read a serialized ``nav_msgs/Odometry`` (plain CDR, either byte order).

    Raises
    ------
    ValueError
        Not plain CDR, or truncated.
    """
    rd = CdrReader(raw, "serialized odometry")
    stamp = rd.header()
    rd.skip_string()  # child_frame_id
    px, py, _pz, qx, qy, qz, qw = rd.doubles(7)
    rd.doubles(36)
    lin_x, _, _, _, _, ang_z = rd.doubles(6)
    rd.doubles(36)  # twist.covariance: only that the message is whole
    return OdometryView(stamp, px, py, (qx, qy, qz, qw), lin_x, ang_z)


_WRENCH_DOUBLES = struct.Struct("<6d")


def wrench_stamped_cdr(stamp_ns: int, fu: float, fr: float,
                       frame_id: str = "base_link") -> bytes:
    """A serialized (little-endian plain CDR) ``geometry_msgs/WrenchStamped`` of the planar
    wrench: ``force = (fu, 0, 0)`` [N], ``torque = (0, 0, fr)`` [N*m] in ``frame_id``.

    Raises
    ------
    ValueError
        A stamp outside [0, 2^31) s (the values are written as given, NaN included: the
        driver is the one that refuses a non-finite wrench).
    """
    head = _header(stamp_ns, frame_id)
    head += b"\x00" * ((-len(head)) % 8)
    return _LE_HEADER + head + _WRENCH_DOUBLES.pack(float(fu), 0.0, 0.0, 0.0, 0.0, float(fr))


def wrench_from_cdr(raw: bytes) -> tuple[int, tuple[float, ...]]:
    """Stamp [ns] and the six components ``(fx, fy, fz, tx, ty, tz)`` of a serialized
    ``geometry_msgs/WrenchStamped`` (plain CDR, either byte order).

    Raises
    ------
    ValueError
        Not plain CDR, or truncated.
    """
    rd = CdrReader(raw, "serialized wrench")
    stamp = rd.header()
    return stamp, rd.doubles(6)


def joint_state_cdr(stamp_ns: int, names: tuple[str, ...] | list[str], effort: ArrayLike,
                    frame_id: str = "base_link") -> bytes:
    """A serialized (little-endian plain CDR) ``sensor_msgs/JointState`` with ``name`` and
    ``effort`` only (``position`` and ``velocity`` empty), as the thruster driver publishes
    ``thrusters/command`` (effort = thrust [N] per thruster).

    Raises
    ------
    ValueError
        A stamp outside [0, 2^31) s, or as many efforts as names not given.
    """
    eff = np.asarray(effort, dtype=float).reshape(-1).tolist()
    if len(eff) != len(names):
        raise ValueError(f"{len(names)} names but {len(eff)} efforts")
    return (_LE_HEADER + _stamp(stamp_ns) + _joint_state_middle(frame_id, tuple(names))
            + struct.pack(f"<{len(eff)}d", *eff))


@functools.lru_cache(maxsize=32)
def _joint_state_middle(frame_id: str, names: tuple[str, ...]) -> bytes:
    """What a :func:`joint_state_cdr` frame has between the stamp and the efforts (the same
    for every command of one driver): frame id, names, empty position and velocity, the
    effort count and the padding to the doubles."""
    out = _string(frame_id, 8)
    out += struct.pack("<I", len(names))
    for n in names:
        out += _string(n, 8 + len(out))
    out += struct.pack("<II", 0, 0)  # position, velocity: empty
    out += struct.pack("<I", len(names))
    return out + b"\x00" * ((-(8 + len(out))) % 8)


class _JointStateLayout(NamedTuple):
    """What :func:`joint_state_from_cdr` learnt from a frame: its length, encapsulation
    header, the bytes from the frame id to the efforts (``middle``, at byte 12), the names
    and the efforts' format and offset."""

    size: int
    head: bytes
    middle: bytes
    names: tuple[str, ...]
    stamp: struct.Struct
    effort: struct.Struct
    effort_at: int


_js_layout: _JointStateLayout | None = None  # of the last frame read (a command stream's)


def joint_state_from_cdr(raw: bytes) -> tuple[int, list[str], list[float]]:
    """Stamp [ns], ``name`` and ``effort`` of a serialized ``sensor_msgs/JointState`` (plain
    CDR, either byte order; ``position`` and ``velocity`` are stepped over).

    A frame whose length and bytes but for the stamp and the efforts are those of the last
    frame read (one publisher's stream: the same frame id, names and empty or equal
    positions and velocities) is read at its known offsets, without parsing it again.

    Raises
    ------
    ValueError
        Not plain CDR, truncated, or a name that is not UTF-8.
    """
    global _js_layout
    lay = _js_layout
    if (lay is not None and type(raw) is bytes and len(raw) == lay.size
            and raw.startswith(lay.head)
            and raw.startswith(lay.middle, 12)):
        sec, nsec = lay.stamp.unpack_from(raw, 4)
        return sec * _NS + nsec, list(lay.names), list(lay.effort.unpack_from(raw, lay.effort_at))
    rd = CdrReader(raw, "serialized joint state")
    stamp = rd.header()
    names = [rd.string() for _ in range(rd.count(4))]
    for _ in range(2):  # position, velocity
        rd.doubles(rd.count(8))
    n = rd.count(8)
    rd.o += (-(rd.o - 4)) % 8 if n else 0
    effort_at = rd.o
    effort = list(rd.doubles(n))
    if type(raw) is bytes:
        _js_layout = _JointStateLayout(len(raw), raw[:4], raw[12:effort_at], tuple(names),
                                       struct.Struct(rd.e + "iI"),
                                       struct.Struct(f"{rd.e}{n}d"), effort_at)
    return stamp, names, effort


def _cov9(cov: ArrayLike | None, what: str) -> list[float]:
    """A (3, 3) / (9,) row-major covariance as 9 floats (None: zeros)."""
    if cov is None:
        return [0.0] * 9
    c = np.asarray(cov, dtype=float).reshape(-1)
    if c.shape != (9,):
        raise ValueError(f"{what} covariance must have 9 entries, got {np.shape(cov)}")
    return c.tolist()


class ImuCdrWriter:
    """Serialized (little-endian plain CDR) ``sensor_msgs/Imu`` of a planar IMU, the fields
    that do not change from one sample to the next (frame id, covariances) written once.

    Each call gives the bytes of the message with ``header.stamp``, ``orientation`` = the
    quaternion of a yaw (:func:`bsr_ros.convert.yaw_to_quaternion`), ``angular_velocity``
    ``(0, 0, yaw rate)`` and ``linear_acceleration`` zero: what
    ``rclpy.serialization.serialize_message`` of that message gives (padding bytes zero),
    without building the message (setting an ``Imu``'s fields and rclpy's conversion of it
    took ~0.1 ms of the simulator's step on this project's machine, the writer a few us).

    Parameters
    ----------
    frame_id : str
        ``header.frame_id``.
    orientation_covariance, angular_velocity_covariance, linear_acceleration_covariance :
        array_like, shape (3, 3) or (9,), optional
        Row-major covariances (None: zeros; ``-1`` first marks a quantity not measured).

    Raises
    ------
    ValueError
        A covariance without 9 entries or not finite.
    """

    def __init__(self, frame_id: str = "base_link",
                 orientation_covariance: ArrayLike | None = None,
                 angular_velocity_covariance: ArrayLike | None = None,
                 linear_acceleration_covariance: ArrayLike | None = None) -> None:
        covs = [_cov9(c, what) for c, what in (
            (orientation_covariance, "orientation"),
            (angular_velocity_covariance, "angular velocity"),
            (linear_acceleration_covariance, "linear acceleration"))]
        if not all(math.isfinite(v) for c in covs for v in c):
            raise ValueError("IMU covariances must be finite")
        head = _string(frame_id, 8)  # after the stamp
        head += b"\x00" * ((-(8 + len(head))) % 8)
        zero2 = struct.pack("<2d", 0.0, 0.0)
        # ... header.frame_id | orientation x, y | z, w | covariance, angular_velocity x, y |
        # angular_velocity z | its covariance, linear_acceleration, its covariance
        before_q = head + zero2
        after_q = struct.pack("<9d", *covs[0]) + zero2
        tail = struct.pack("<9d3d9d", *covs[1], 0.0, 0.0, 0.0, *covs[2])
        self._struct = struct.Struct(f"<4siI{len(before_q)}s2d{len(after_q)}sd{len(tail)}s")
        self._parts = (before_q, after_q, tail)

    def __call__(self, stamp_ns: int, yaw: float, yaw_rate: float) -> bytes:
        """The serialized message stamped ``stamp_ns`` [ns] (in ``[0, 2^31)`` s) with the
        orientation of ``yaw`` [rad] and the yaw rate ``yaw_rate`` [rad/s] (written as
        given, non-finite values included).

        Raises
        ------
        ValueError
            A stamp outside [0, 2^31) s.
        """
        sec, nsec = divmod(check_stamp_ns(stamp_ns), _NS)
        _, _, qz, qw = yaw_to_quaternion(yaw)
        before_q, after_q, tail = self._parts
        return self._struct.pack(_LE_HEADER, sec, nsec, before_q, qz, qw, after_q,
                                 float(yaw_rate), tail)


class Vector3View(NamedTuple):
    """A ``geometry_msgs/Vector3`` read from CDR."""

    x: float
    y: float
    z: float


class ImuView(NamedTuple):
    """The fields of a serialized ``sensor_msgs/Imu`` (see :func:`imu_from_cdr`), named as
    the message's: stamp [ns], orientation quaternion ``(x, y, z, w)``, angular velocity
    [rad/s], linear acceleration [m/s^2] (body axes) and their row-major covariances (9
    each; ``-1`` first marks a quantity the IMU does not give)."""

    stamp_ns: int
    frame_id: str
    orientation: tuple[float, float, float, float]
    orientation_covariance: tuple[float, ...]
    angular_velocity: Vector3View
    angular_velocity_covariance: tuple[float, ...]
    linear_acceleration: Vector3View
    linear_acceleration_covariance: tuple[float, ...]


def imu_from_cdr(raw: bytes) -> ImuView:
    """Read a serialized ``sensor_msgs/Imu`` (plain CDR, either byte order) without rclpy's
    deserialization (which builds the message and three covariance arrays: ~0.1 ms a reading
    of the loop's localization, this ~10 us).

    Raises
    ------
    ValueError
        Not plain CDR, truncated, or a frame id that is not UTF-8.
    """
    rd = CdrReader(raw, "serialized IMU reading")
    stamp = rd.stamp_ns()
    frame = rd.string()
    vals = rd.doubles(4 + 9 + 3 + 9 + 3 + 9)
    return ImuView(stamp, frame, vals[0:4], vals[4:13], Vector3View(*vals[13:16]), vals[16:25],
                   Vector3View(*vals[25:28]), vals[28:37])


_POSE_COV_DOUBLES = struct.Struct("<43d")  # pose (7), its covariance (36)


def pose_with_covariance_stamped_cdr(stamp_ns: int, x: float, y: float, z: float, yaw: float,
                                     covariance: ArrayLike | None = None,
                                     frame_id: str = "pool") -> bytes:
    """A serialized (little-endian plain CDR) ``geometry_msgs/PoseWithCovarianceStamped`` of a
    planar pose, as the localization publishes ``localization/camera_fix``.

    Parameters
    ----------
    stamp_ns : int
        ``header.stamp`` [ns], in ``[0, 2^31)`` s.
    x, y, z : float
        Position in ``frame_id`` [m].
    yaw : float
        Heading [rad] about +z (the orientation quaternion ``(0, 0, sin(yaw/2), cos(yaw/2))``).
    covariance : array_like, optional
        Full (6, 6) / (36,) row-major covariance or the planar (3, 3) block over
        ``(x, y, yaw)`` [m^2, rad^2]; None: zeros.

    Raises
    ------
    ValueError
        Non-finite pose or covariance, wrong shapes, a stamp outside [0, 2^31) s.
    """
    pose = [float(x), float(y), float(z), float(yaw)]
    if not all(math.isfinite(v) for v in pose):
        raise ValueError(f"pose must be finite, got x {x}, y {y}, z {z}, yaw {yaw}")
    cov = _cov6(covariance, (0, 1, 5), "pose")
    head = _header(stamp_ns, frame_id)
    head += b"\x00" * ((-len(head)) % 8)
    qx, qy, qz, qw = yaw_to_quaternion(pose[3])
    return _LE_HEADER + head + _POSE_COV_DOUBLES.pack(*pose[:3], qx, qy, qz, qw, *cov.tolist())


def _string_at(s: str, offset: int) -> bytes:
    """A CDR string whose length field starts at body ``offset`` (any), alignment padding
    before it included, none after it."""
    data = str(s).encode() + b"\x00"
    return b"\x00" * ((-offset) % 4) + struct.pack("<I", len(data)) + data


def diagnostic_array_cdr(stamp_ns: int,
                         statuses: list[tuple[str, int | str, str, str, Mapping[str, Any]]]
                         ) -> bytes:
    """A serialized (little-endian plain CDR) ``diagnostic_msgs/DiagnosticArray``.

    The same message as :func:`bsr_ros.convert.make_diagnostic_array` of
    :func:`~bsr_ros.convert.make_diagnostic_status` (values formatted alike: floats with 6
    significant digits, booleans as ``true`` / ``false``).

    Parameters
    ----------
    stamp_ns : int
        ``header.stamp`` [ns], in ``[0, 2^31)`` s (frame id empty).
    statuses : list of (name, level, message, hardware_id, values)
        One ``DiagnosticStatus`` each; ``level`` one of ``"OK"``, ``"WARN"``, ``"ERROR"``,
        ``"STALE"`` or 0..3; ``values`` a mapping of key to value.

    Raises
    ------
    ValueError
        An unknown level, a stamp outside [0, 2^31) s.
    """
    out = bytearray(_header(stamp_ns, ""))
    out += struct.pack("<I", len(statuses))
    for name, level, message, hardware_id, values in statuses:
        out.append(_diag_level(level))
        for text in (name, message, hardware_id):
            out += _string_at(text, len(out))
        out += b"\x00" * ((-len(out)) % 4) + struct.pack("<I", len(values))
        for k, v in values.items():
            out += _string_at(str(k), len(out))
            out += _string_at(_fmt(v), len(out))
    return _LE_HEADER + bytes(out)


class ImageView(NamedTuple):
    """A serialized ``sensor_msgs/Image`` read in place (see :func:`image_from_cdr`): the
    fields of the message, ``stamp_ns`` [ns] for its ``header.stamp`` and ``data`` a
    memoryview into the serialized bytes (no copy of the pixels)."""

    stamp_ns: int
    frame_id: str
    height: int
    width: int
    encoding: str
    is_bigendian: int
    step: int
    data: memoryview


def image_from_cdr(raw: bytes) -> ImageView:
    """Read a serialized ``sensor_msgs/Image`` (plain CDR, either byte order) without copying
    its pixels.

    rclpy's typed take of a 740 x 500 mono8 image deserializes it into a C message and then
    copies the pixels into a Python array; reading the serialized bytes skips both.

    Raises
    ------
    ValueError
        Not plain CDR, truncated, or a string that is not UTF-8.
    """
    rd = CdrReader(raw, "serialized image")
    stamp = rd.stamp_ns()
    frame_id = rd.string()
    height, width = rd.take("II", 8, 4)
    encoding = rd.string()
    (big,) = rd.take("B", 1, 1)
    step = rd.u32()
    n = rd.count(1)
    data = memoryview(raw)[rd.o:rd.o + n]
    return ImageView(stamp, frame_id, height, width, encoding, big, step, data)


def restamp_cdr(template: bytes, stamp_ns: int) -> bytes:
    """A copy of a serialized message with a new leading stamp.

    For a little-endian plain-CDR message whose first field is a ``builtin_interfaces/Time``
    (a ``std_msgs/Header``'s stamp, or a ``rosgraph_msgs/Clock``): the bytes of
    ``rclpy.serialization.serialize_message`` of the same message with that stamp. Used for
    messages that differ only by their stamp from one publication to the next (the
    simulator's ``camera/camera_info`` and ``/clock``).

    Parameters
    ----------
    template : bytes
        The serialized message (any stamp).
    stamp_ns : int
        The new stamp [ns], in ``[0, 2^31)`` s.

    Raises
    ------
    ValueError
        Not little-endian plain CDR, too short, or a stamp out of range.
    """
    if len(template) < 12 or template[:2] != _LE_HEADER[:2]:
        raise ValueError("template must be a little-endian plain CDR message with a stamp")
    return template[:4] + _stamp(stamp_ns) + template[12:]
