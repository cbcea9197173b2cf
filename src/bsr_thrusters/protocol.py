"""Binary serial protocol between the host (Jetson) and the STM32F407 (ROS-free).

Specification: ``docs/protocol.md`` (this module is its reference implementation).

Frame, all multi-byte fields little-endian::

    offset  size  field
    0       2     SOF        0xA5 0x5A
    2       1     LEN        payload length in bytes (fixed per TYPE)
    3       1     TYPE       0x01 command (host -> MCU), 0x81 status (MCU -> host)
    4       2     SEQ        uint16 sequence number of the sender, +1 per frame, wraps
    6       LEN   PAYLOAD
    6+LEN   2     CRC        CRC-16/CCITT-FALSE over LEN, TYPE, SEQ, PAYLOAD

CRC-16/CCITT-FALSE: polynomial 0x1021, init 0xFFFF, no reflection, no final XOR
(check value: ``crc16(b"123456789") == 0x29B1``).

:class:`FrameDecoder` is incremental (``feed(bytes) -> list of frames``), resynchronises
after any garbage by rescanning from the byte after a rejected start-of-frame, and counts
every rejection by kind (:class:`DecoderCounters`).
"""

from __future__ import annotations

import binascii
import math
import struct
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field
from enum import IntEnum, IntFlag

__all__ = [
    "COMMAND_PAYLOAD_LEN",
    "FRAME_OVERHEAD",
    "N_SERVOS",
    "N_THRUSTERS",
    "PULSE_US_MAX",
    "PULSE_US_MIN",
    "SERVO_CDEG_LIMIT",
    "SOF",
    "STATUS_PAYLOAD_LEN",
    "CommandFrame",
    "DecoderCounters",
    "Fault",
    "FrameDecoder",
    "MsgType",
    "ProtocolError",
    "StatusFrame",
    "crc16_ccitt_false",
    "encode",
]

SOF = b"\xa5\x5a"
N_THRUSTERS = 4
N_SERVOS = 12  # three per propulsion unit
#: Pulse widths outside this range are malformed (the firmware's own, narrower, limits clamp).
PULSE_US_MIN, PULSE_US_MAX = 500, 2500
#: Servo angle range [0.01 deg].
SERVO_CDEG_LIMIT = 18000

_HEADER = struct.Struct("<2sBBH")          # SOF, LEN, TYPE, SEQ
_CRC = struct.Struct("<H")
_COMMAND = struct.Struct(f"<{N_THRUSTERS}H{N_SERVOS}hBB")   # pulses, servos, armed, flags
_STATUS = struct.Struct(f"<HHBB{N_THRUSTERS}H11I")
COMMAND_PAYLOAD_LEN = _COMMAND.size        # 34
STATUS_PAYLOAD_LEN = _STATUS.size          # 58
FRAME_OVERHEAD = _HEADER.size + _CRC.size  # 8
_STALE_LIMIT = 3


class ProtocolError(ValueError):
    """A frame to encode has an out-of-range field (the message names it)."""


class MsgType(IntEnum):
    """Frame types."""

    COMMAND = 0x01
    STATUS = 0x81


_PAYLOAD_LEN = {MsgType.COMMAND: COMMAND_PAYLOAD_LEN, MsgType.STATUS: STATUS_PAYLOAD_LEN}


class Fault(IntFlag):
    """Status fault flags (bit set = condition present at the time of the status)."""

    NONE = 0
    WATCHDOG = 0x0001        #: no valid command within the watchdog timeout: outputs neutral
    DISARMED = 0x0002        #: last command disarmed (or none yet): thrusters neutral
    PULSE_CLAMPED = 0x0004   #: last command had a pulse outside the firmware limits: clamped
    RX_ERRORS = 0x0008       #: a frame was rejected since the previous status


def crc16_ccitt_false(data: bytes | bytearray | memoryview, init: int = 0xFFFF) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, MSB first, no final XOR)."""
    return binascii.crc_hqx(bytes(data), init)


# ---------------------------------------------------------------------- frames
@dataclass(frozen=True)
class CommandFrame:
    """Host -> MCU command.

    Attributes
    ----------
    seq : int
        Host sequence number, uint16.
    pulses_us : tuple of 4 int
        Thruster ESC pulse widths [us], thruster order (``thrusters.names``).
    servo_cdeg : tuple of 12 int
        Servo angles [0.01 deg], unit-major: ``3 * (unit - 1) + (servo - 1)``.
    armed : bool
        ``False``: the firmware drives every ESC at neutral whatever ``pulses_us`` says.
    flags : int
        Reserved, must be 0.
    """

    seq: int
    pulses_us: tuple[int, ...]
    servo_cdeg: tuple[int, ...] = (0,) * N_SERVOS
    armed: bool = False
    flags: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "pulses_us", _ints(self.pulses_us, N_THRUSTERS, "pulses_us"))
        object.__setattr__(self, "servo_cdeg", _ints(self.servo_cdeg, N_SERVOS, "servo_cdeg"))
        _range(self.seq, 0, 0xFFFF, "seq")
        for v in self.pulses_us:
            _range(v, PULSE_US_MIN, PULSE_US_MAX, "pulses_us")
        for v in self.servo_cdeg:
            _range(v, -SERVO_CDEG_LIMIT, SERVO_CDEG_LIMIT, "servo_cdeg")
        if not isinstance(self.armed, bool):
            raise ProtocolError(f"armed must be a bool, got {self.armed!r}")
        _range(self.flags, 0, 0, "flags")

    @property
    def servo_deg(self) -> tuple[float, ...]:
        """Servo angles [deg]."""
        return tuple(v / 100.0 for v in self.servo_cdeg)

    @staticmethod
    def servo_from_deg(deg: Iterable[float]) -> tuple[int, ...]:
        """Angles [deg] -> wire units [0.01 deg] (rounded)."""
        out = []
        for d in deg:
            if not math.isfinite(d):
                raise ProtocolError(f"servo angle must be finite, got {d!r}")
            out.append(round(d * 100.0))
        return tuple(out)

    def payload(self) -> bytes:
        return _COMMAND.pack(*self.pulses_us, *self.servo_cdeg, int(self.armed), self.flags)


@dataclass(frozen=True)
class StatusFrame:
    """MCU -> host status (sent after every accepted command and at least every 100 ms).

    Attributes
    ----------
    seq : int
        MCU's own sequence number, uint16.
    last_seq : int
        Sequence number of the last accepted command (0 before the first).
    faults : Fault
        Fault flags.
    armed : bool
        Arming state in force.
    pulses_us : tuple of 4 int
        Pulse widths being output now [us] (neutral when disarmed or after the watchdog).
    rx_good, rx_bad_crc, rx_bad_length, rx_bad_type, rx_bad_value, rx_duplicate,
    rx_stale, rx_lost, rx_discarded_bytes : int
        The MCU decoder's :class:`DecoderCounters` (uint32, wrap).
    watchdog_trips : int
        How many times the watchdog forced neutral (uint32).
    uptime_ms : int
        Milliseconds since MCU boot (uint32, wraps).
    """

    seq: int
    last_seq: int
    faults: Fault
    armed: bool
    pulses_us: tuple[int, ...]
    rx_good: int = 0
    rx_bad_crc: int = 0
    rx_bad_length: int = 0
    rx_bad_type: int = 0
    rx_bad_value: int = 0
    rx_duplicate: int = 0
    rx_stale: int = 0
    rx_lost: int = 0
    rx_discarded_bytes: int = 0
    watchdog_trips: int = 0
    uptime_ms: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "pulses_us", _ints(self.pulses_us, N_THRUSTERS, "pulses_us"))
        _range(self.seq, 0, 0xFFFF, "seq")
        _range(self.last_seq, 0, 0xFFFF, "last_seq")
        _range(int(self.faults), 0, 0xFFFF, "faults")
        object.__setattr__(self, "faults", Fault(int(self.faults)))
        for v in self.pulses_us:
            _range(v, 0, 0xFFFF, "pulses_us")
        for name in self._counter_names():
            _range(getattr(self, name), 0, 0xFFFFFFFF, name)
        if not isinstance(self.armed, bool):
            raise ProtocolError(f"armed must be a bool, got {self.armed!r}")

    @staticmethod
    def _counter_names() -> tuple[str, ...]:
        return ("rx_good", "rx_bad_crc", "rx_bad_length", "rx_bad_type", "rx_bad_value",
                "rx_duplicate", "rx_stale", "rx_lost", "rx_discarded_bytes",
                "watchdog_trips", "uptime_ms")

    def payload(self) -> bytes:
        return _STATUS.pack(self.last_seq, int(self.faults), int(self.armed), 0,
                            *self.pulses_us, *(getattr(self, n) for n in self._counter_names()))


Frame = CommandFrame | StatusFrame


def _ints(v: Sequence[int], n: int, what: str) -> tuple[int, ...]:
    try:
        t = tuple(v)
    except TypeError as exc:
        raise ProtocolError(f"{what} must be a sequence of {n} integers, got {v!r}") from exc
    if len(t) != n:
        raise ProtocolError(f"{what} must have {n} elements, got {len(t)}")
    out = []
    for x in t:
        if isinstance(x, bool) or not hasattr(x, "__index__"):
            raise ProtocolError(f"{what} must hold integers, got {x!r}")
        out.append(int(x))
    return tuple(out)


def _range(v: int, lo: int, hi: int, what: str) -> None:
    if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
        raise ProtocolError(f"{what} = {v!r} is outside [{lo}, {hi}]")


def encode(frame: Frame) -> bytes:
    """The wire bytes of ``frame`` (SOF .. CRC)."""
    typ = MsgType.COMMAND if isinstance(frame, CommandFrame) else MsgType.STATUS
    payload = frame.payload()
    body = _HEADER.pack(SOF, len(payload), typ, frame.seq)[2:] + payload
    return SOF + body + _CRC.pack(crc16_ccitt_false(body))


def _decode_payload(typ: MsgType, seq: int, payload: bytes) -> Frame | None:
    """Parse a CRC-valid payload; ``None`` if a field is out of range."""
    if typ == MsgType.COMMAND:
        v = _COMMAND.unpack(payload)
        armed, flags = v[N_THRUSTERS + N_SERVOS:]
        if armed not in (0, 1) or flags != 0:
            return None
        pulses = v[:N_THRUSTERS]
        servos = v[N_THRUSTERS:N_THRUSTERS + N_SERVOS]
        if any(not PULSE_US_MIN <= p <= PULSE_US_MAX for p in pulses):
            return None
        if any(abs(s) > SERVO_CDEG_LIMIT for s in servos):
            return None
        return CommandFrame(seq, pulses, servos, bool(armed), flags)
    v = _STATUS.unpack(payload)
    last_seq, faults, armed, reserved = v[:4]
    if armed not in (0, 1) or reserved != 0:
        return None
    return StatusFrame(seq, last_seq, Fault(faults), bool(armed), v[4:4 + N_THRUSTERS],
                       *v[4 + N_THRUSTERS:])


# ---------------------------------------------------------------------- decoder
@dataclass
class DecoderCounters:
    """What a :class:`FrameDecoder` has seen (cumulative).

    Attributes
    ----------
    good : int
        Frames delivered.
    bad_type : int
        Start-of-frame candidates with a TYPE this decoder does not accept.
    bad_length : int
        Candidates whose LEN differs from the fixed payload length of their TYPE.
    bad_crc : int
        Candidates whose CRC does not match.
    bad_value : int
        CRC-valid frames with an out-of-range field (pulse, servo angle, arming byte,
        non-zero reserved byte); dropped.
    duplicate : int
        CRC-valid frames repeating the last accepted sequence number; dropped.
    stale : int
        CRC-valid frames older than the last accepted one (sequence behind it, modulo
        2^16); dropped, unless :data:`_STALE_LIMIT` (3) arrive in a row, which is taken as
        a sender restart (``resync``) and the third is accepted.
    resync : int
        Sender restarts detected that way.
    lost : int
        Sequence numbers skipped between accepted frames (frames the link lost).
    discarded_bytes : int
        Bytes dropped outside any CRC-valid frame (garbage, rejected candidates).
    """

    good: int = 0
    bad_type: int = 0
    bad_length: int = 0
    bad_crc: int = 0
    bad_value: int = 0
    duplicate: int = 0
    stale: int = 0
    resync: int = 0
    lost: int = 0
    discarded_bytes: int = 0

    @property
    def rejected(self) -> int:
        """Total frame candidates rejected (type, length, CRC, value, duplicate, stale)."""
        return (self.bad_type + self.bad_length + self.bad_crc + self.bad_value
                + self.duplicate + self.stale)

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


@dataclass
class FrameDecoder:
    """Incremental frame decoder with resynchronisation and sequence tracking.

    Parameters
    ----------
    accept : tuple of MsgType
        Frame types this side accepts (the MCU: ``COMMAND``; the host: ``STATUS``).
    track_sequence : bool
        Drop duplicate and stale frames and count lost ones (default ``True``).

    Behaviour per malformed case: ``docs/protocol.md``. After any rejection of a
    candidate starting at offset ``i`` the search resumes at ``i + 1``, so a real frame
    hidden inside a corrupted one's claimed span is still found.
    """

    accept: tuple[MsgType, ...] = (MsgType.COMMAND,)
    track_sequence: bool = True
    counters: DecoderCounters = field(default_factory=DecoderCounters)

    def __post_init__(self) -> None:
        self.accept = tuple(MsgType(t) for t in self.accept)
        self._buf = bytearray()
        self._last_seq: int | None = None
        self._stale_run = 0

    @classmethod
    def for_mcu(cls) -> FrameDecoder:
        """The firmware's decoder: accepts command frames."""
        return cls(accept=(MsgType.COMMAND,))

    @classmethod
    def for_host(cls) -> FrameDecoder:
        """The host's decoder: accepts status frames."""
        return cls(accept=(MsgType.STATUS,))

    @property
    def last_seq(self) -> int | None:
        """Sequence number of the last delivered frame (``None`` before the first)."""
        return self._last_seq

    @property
    def buffered(self) -> int:
        """Bytes held waiting for the rest of a frame."""
        return len(self._buf)

    def reset_sequence(self) -> None:
        """Forget the last sequence number (the next valid frame is accepted)."""
        self._last_seq = None
        self._stale_run = 0

    def feed(self, data: bytes | bytearray | memoryview) -> list[Frame]:
        """Append ``data`` and return every frame completed by it, in order."""
        buf = self._buf
        buf += data
        c = self.counters
        out: list[Frame] = []
        i = 0
        n = len(buf)
        while True:
            j = buf.find(SOF, i)
            if j < 0:
                keep = 1 if n > i and buf[n - 1] == SOF[0] else 0
                c.discarded_bytes += n - i - keep
                i = n - keep
                break
            c.discarded_bytes += j - i
            i = j
            if n - i < _HEADER.size:
                break
            ln, typ = buf[i + 2], buf[i + 3]
            if typ not in self.accept:
                c.bad_type += 1
                c.discarded_bytes += 1
                i += 1
                continue
            if ln != _PAYLOAD_LEN[MsgType(typ)]:
                c.bad_length += 1
                c.discarded_bytes += 1
                i += 1
                continue
            total = ln + FRAME_OVERHEAD
            if n - i < total:
                break
            body = bytes(buf[i + 2:i + total - 2])
            (crc,) = _CRC.unpack_from(buf, i + total - 2)
            if crc != crc16_ccitt_false(body):
                c.bad_crc += 1
                c.discarded_bytes += 1
                i += 1
                continue
            i += total
            seq = body[2] | (body[3] << 8)
            frame = _decode_payload(MsgType(typ), seq, body[4:])
            if frame is None:
                c.bad_value += 1
                continue
            if self.track_sequence and not self._sequence_ok(seq):
                continue
            c.good += 1
            out.append(frame)
        del buf[:i]
        return out

    def _sequence_ok(self, seq: int) -> bool:
        c = self.counters
        if self._last_seq is None:
            self._last_seq = seq
            self._stale_run = 0
            return True
        delta = (seq - self._last_seq) & 0xFFFF
        if delta == 0:
            c.duplicate += 1
            return False
        if delta >= 0x8000:
            self._stale_run += 1
            if self._stale_run < _STALE_LIMIT:
                c.stale += 1
                return False
            c.resync += 1
            self._last_seq = seq
            self._stale_run = 0
            return True
        c.lost += delta - 1
        self._last_seq = seq
        self._stale_run = 0
        return True
