"""Host side of the serial link to the STM32F407 (pyserial; ROS-free).

:class:`SerialLink` runs one background I/O thread that owns the port: it opens it,
writes command frames, reads and decodes status frames, and when the port fails or
disappears closes it and retries every ``reconnect_s`` until it is back.

The caller's :meth:`SerialLink.send` never blocks: it validates the command, stores it as
the *latest* command and wakes the I/O thread, which writes it. If a newer command
arrives before the older one was written the older one is dropped (counted as
``superseded``); commands are never queued, and nothing given to ``send`` while the link is
down is sent later (``dropped_link_down``), so a reconnect never replays stale thrust.

A command sent with ``valid_until`` (a ``time.monotonic()`` deadline) is *held*: when no
frame has been written for ``serial.repeat_s``, the I/O thread writes it again, until the
deadline; from then on it writes the same frame disarmed (every ESC neutral), again every
``repeat_s``, until the caller sends anew. The firmware stays fed while the caller's thread
is held up (a callback or a DDS call that takes longer than the firmware watchdog), and the
thrust still ends at the caller's deadline on the steady clock, whether or not the caller
runs then. A command sent without ``valid_until`` is written once, and when the caller
stops sending the firmware watchdog brings the thrusters to neutral; so it does when the
whole process dies. A reconnect forgets the held command too.

Link states (:class:`LinkState`): ``DOWN`` (port closed), ``OPEN`` (port open, no status
within ``status_timeout_s``), ``UP`` (port open and a fresh status).
"""

from __future__ import annotations

import contextlib
import dataclasses
import enum
import math
import os
import select
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import serial

from bsr_model.config import Param, validate

from .protocol import (
    N_SERVOS,
    N_THRUSTERS,
    CommandFrame,
    DecoderCounters,
    FrameDecoder,
    ProtocolError,
    StatusFrame,
    encode,
)

__all__ = ["SERIAL_PARAMS", "LinkState", "LinkStats", "SerialLink", "SerialSettings"]

#: Declared serial-backend parameters.
SERIAL_PARAMS: tuple[Param, ...] = (
    Param("serial.port", "/dev/ttyACM0", "serial device of the STM32 (a stable symlink such "
          "as /dev/serial/by-id/... survives re-plugging)", kind="str"),
    Param("serial.baud", 115200, "baud rate [bit/s] (ignored by USB CDC and ptys)",
          kind="int", lo=1200, hi=4_000_000),
    Param("serial.reconnect_s", 0.2, "retry period for opening a missing port [s]",
          lo=0.01, hi=60.0),
    Param("serial.status_timeout_s", 0.5, "the link counts as UP only with a status frame "
          "younger than this [s]", lo=0.05, hi=60.0),
    Param("serial.write_timeout_s", 0.05, "longest a frame write may take before the port is "
          "declared failed [s]", lo=0.001, hi=5.0),
    Param("serial.repeat_s", 0.05, "a held command (sent with a validity deadline) is "
          "written again after this long without a frame, disarmed once its deadline passed; "
          "below the firmware watchdog (150 ms) [s]", lo=0.005, hi=1.0),
)


@dataclass(frozen=True)
class SerialSettings:
    """Frozen serial-link settings (meanings: :data:`SERIAL_PARAMS`)."""

    port: str = "/dev/ttyACM0"
    baud: int = 115200
    reconnect_s: float = 0.2
    status_timeout_s: float = 0.5
    write_timeout_s: float = 0.05
    repeat_s: float = 0.05

    def __post_init__(self) -> None:
        validate(SERIAL_PARAMS, {f"serial.{k}": getattr(self, k) for k in (
            "port", "baud", "reconnect_s", "status_timeout_s", "write_timeout_s",
            "repeat_s")}, where="SerialSettings")

    @classmethod
    def from_flat(cls, values: Mapping[str, Any], where: str = "") -> SerialSettings:
        """Build from dotted ROS names (``serial.*``); other keys are ignored."""
        mine = {k: v for k, v in values.items() if k.startswith("serial.")}
        c = validate(SERIAL_PARAMS, mine, where=where)
        return cls(**{k.split(".", 1)[1]: v for k, v in c.items()})


class LinkState(enum.Enum):
    """Serial link state."""

    DOWN = "down"
    OPEN = "open"
    UP = "up"


@dataclass
class LinkStats:
    """Diagnostics of a :class:`SerialLink` (a snapshot).

    Attributes
    ----------
    state : LinkState
    frames_sent : int
        Command frames written.
    superseded : int
        Commands replaced by a newer one before they were written.
    dropped_link_down : int
        ``send`` calls while the port was closed (nothing sent).
    connects : int
        Successful port openings (the first one included).
    disconnects : int
        Port failures (read/write error, disappearance).
    write_errors : int
        Writes that failed or timed out.
    repeated : int
        Held commands written again by the link (``frames_sent`` counts them too).
    expired : int
        Held commands whose deadline passed before the caller sent another: from then on
        the link wrote them disarmed.
    status_received : int
        Status frames decoded.
    last_status : StatusFrame or None
    status_age_s : float
        Age of ``last_status`` [s] (``inf`` if none).
    last_error : str
        The last port error, for humans.
    rx : DecoderCounters
        Host decoder counters.
    """

    state: LinkState
    frames_sent: int = 0
    superseded: int = 0
    dropped_link_down: int = 0
    connects: int = 0
    disconnects: int = 0
    write_errors: int = 0
    repeated: int = 0
    expired: int = 0
    status_received: int = 0
    last_status: StatusFrame | None = None
    status_age_s: float = float("inf")
    last_error: str = ""
    rx: DecoderCounters = field(default_factory=DecoderCounters)


class SerialLink:
    """Non-blocking command link to the thruster/servo MCU.

    Parameters
    ----------
    settings : SerialSettings
        Port, baud rate and timing.
    """

    def __init__(self, settings: SerialSettings) -> None:
        self.settings = settings
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)
        self._pending: CommandFrame | None = None
        # the held command and its deadline [time.monotonic() s] (inf: until the next send)
        self._held: tuple[CommandFrame, float] | None = None
        self._written_at = -math.inf  # time.monotonic() of the last frame written
        self._seq = 0
        self._open = False
        self._stats = LinkStats(state=LinkState.DOWN)
        self._status_t: float | None = None
        self._decoder = FrameDecoder.for_host()
        self._stop = threading.Event()
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_w, False)
        self._thread: threading.Thread | None = None

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        """Start the I/O thread (it opens the port, now or when it appears)."""
        if self._thread is not None:
            raise RuntimeError("serial link already started")
        self._thread = threading.Thread(target=self._run, name="bsr-serial-link", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop the I/O thread and close the port."""
        self._stop.set()
        self._wake()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        for fd in (self._wake_r, self._wake_w):
            with contextlib.suppress(OSError):
                os.close(fd)

    def __enter__(self) -> SerialLink:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ caller API
    def send(self, pulses_us: Sequence[int], servo_deg: Sequence[float] | None = None,
             armed: bool = False, valid_until: float | None = None) -> bool:
        """Hand the latest command to the I/O thread; never blocks.

        Parameters
        ----------
        pulses_us : sequence of 4 int
            ESC pulse widths [us], thruster order.
        servo_deg : sequence of 12 float, optional
            Servo angles [deg], unit-major (default all 0).
        armed : bool
            ``False`` makes the firmware hold every ESC at neutral.
        valid_until : float, optional
            Hold the command until this ``time.monotonic()`` time [s] (``math.inf``: until
            the next ``send``): the link writes it again whenever ``serial.repeat_s`` passed
            without a frame, and disarmed once the time has passed. Default: write it once,
            and stop holding what an earlier ``send`` held.

        Returns
        -------
        bool
            ``True`` if the port is open and the command will be written; ``False`` if the
            link is down (the command is discarded, never sent later).

        Raises
        ------
        ProtocolError
            On out-of-range pulses or angles (see :class:`CommandFrame`).
        """
        servo = (CommandFrame.servo_from_deg(servo_deg) if servo_deg is not None
                 else (0,) * N_SERVOS)
        if len(tuple(pulses_us)) != N_THRUSTERS:
            raise ProtocolError(f"pulses_us must have {N_THRUSTERS} elements")
        cmd = CommandFrame(0, tuple(pulses_us), servo, bool(armed))  # validates; seq at write
        if valid_until is not None and not (isinstance(valid_until, (int, float))
                                            and not math.isnan(valid_until)):
            raise ValueError(f"valid_until must be a time [s] or inf, got {valid_until!r}")
        with self._lock:
            if not self._open:
                self._stats.dropped_link_down += 1
                return False
            if self._pending is not None:
                self._stats.superseded += 1
            self._pending = cmd
            self._held = None if valid_until is None else (cmd, float(valid_until))
        self._wake()
        return True

    @property
    def state(self) -> LinkState:
        """Current link state."""
        with self._lock:
            return self._state_locked(time.monotonic())

    def stats(self) -> LinkStats:
        """A snapshot of the diagnostics."""
        now = time.monotonic()
        with self._lock:
            s = self._stats
            return LinkStats(
                state=self._state_locked(now), frames_sent=s.frames_sent,
                superseded=s.superseded, dropped_link_down=s.dropped_link_down,
                connects=s.connects, disconnects=s.disconnects, write_errors=s.write_errors,
                repeated=s.repeated, expired=s.expired, status_received=s.status_received,
                last_status=s.last_status,
                status_age_s=(now - self._status_t) if self._status_t is not None
                else float("inf"),
                last_error=s.last_error, rx=DecoderCounters(**self._decoder.counters.as_dict()))

    def wait_for_state(self, state: LinkState, timeout: float) -> bool:
        """Wait up to ``timeout`` s for ``state``; return whether it was reached."""
        deadline = time.monotonic() + timeout
        with self._changed:
            while True:
                if self._state_locked(time.monotonic()) == state:
                    return True
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._changed.wait(min(left, 0.05))

    def _state_locked(self, now: float) -> LinkState:
        if not self._open:
            return LinkState.DOWN
        if self._status_t is not None and now - self._status_t <= self.settings.status_timeout_s:
            return LinkState.UP
        return LinkState.OPEN

    def _wake(self) -> None:
        with contextlib.suppress(BlockingIOError, OSError):
            os.write(self._wake_w, b"x")

    # ------------------------------------------------------------------ I/O thread
    def _run(self) -> None:
        port: serial.Serial | None = None
        while not self._stop.is_set():
            if port is None:
                port = self._try_open()
                if port is None:
                    self._wait_wake(self.settings.reconnect_s)
                    continue
            try:
                self._serve(port)
            except (serial.SerialException, OSError) as exc:
                self._port_failed(port, exc)
                port = None
        if port is not None:
            with contextlib.suppress(serial.SerialException, OSError):
                port.close()
            with self._lock:
                self._open = False
                self._pending = None

    def _wait_wake(self, timeout: float) -> None:
        ready, _, _ = select.select([self._wake_r], [], [], timeout)
        if ready:
            with contextlib.suppress(BlockingIOError):
                os.read(self._wake_r, 4096)

    def _try_open(self) -> serial.Serial | None:
        s = self.settings
        try:
            port = serial.Serial(s.port, s.baud, timeout=0, write_timeout=s.write_timeout_s)
            port.reset_input_buffer()  # status frames from before are stale
        except (serial.SerialException, OSError, ValueError) as exc:
            with self._lock:
                self._stats.last_error = f"open {s.port}: {exc}"
            return None
        with self._changed:
            self._open = True
            self._pending = None
            self._held = None
            self._status_t = None
            self._decoder.reset_sequence()
            self._stats.connects += 1
            self._changed.notify_all()
        return port

    def _port_failed(self, port: serial.Serial, exc: BaseException) -> None:
        with contextlib.suppress(serial.SerialException, OSError):
            port.close()
        with self._changed:
            self._open = False
            self._pending = None
            self._held = None
            self._status_t = None
            self._stats.disconnects += 1
            self._stats.last_error = str(exc)
            self._changed.notify_all()

    def _next_frame_locked(self, now: float) -> CommandFrame | None:
        """What to write now: the held command disarmed if its deadline passed (written at
        once, in place of a pending copy of it), else the pending command, else the held one
        again if ``repeat_s`` passed without a frame; None for nothing."""
        cmd, self._pending = self._pending, None
        held = self._held
        if held is not None and held[0].armed and now >= held[1]:
            self._stats.expired += 1
            if cmd is None:
                self._stats.repeated += 1
            cmd = dataclasses.replace(held[0], armed=False)
            self._held = (cmd, math.inf)
            return cmd
        if cmd is None and held is not None and now - self._written_at >= self.settings.repeat_s:
            self._stats.repeated += 1
            cmd = held[0]
        return cmd

    def _serve(self, port: serial.Serial) -> None:
        """One select round: write the pending (or a held) command, read what arrived."""
        fd = port.fileno()
        timeout = 0.05
        with self._lock:
            if self._held is not None:  # wake up when the next repeat or the deadline is due
                due = self._written_at + self.settings.repeat_s
                if self._held[0].armed:
                    due = min(due, self._held[1])
                timeout = min(timeout, max(due - time.monotonic(), 0.0))
        ready, _, _ = select.select([fd, self._wake_r], [], [], timeout)
        if self._wake_r in ready:
            with contextlib.suppress(BlockingIOError):
                os.read(self._wake_r, 4096)
        with self._lock:
            cmd = self._next_frame_locked(time.monotonic())
            if cmd is not None:
                cmd = dataclasses.replace(cmd, seq=self._seq)
                self._seq = (self._seq + 1) & 0xFFFF
        if cmd is not None:
            data = encode(cmd)
            try:
                n = port.write(data)
            except serial.SerialTimeoutException as exc:
                with self._lock:
                    self._stats.write_errors += 1
                raise serial.SerialException(f"write timed out: {exc}") from exc
            if n != len(data):
                with self._lock:
                    self._stats.write_errors += 1
                raise serial.SerialException(f"short write ({n} of {len(data)} bytes)")
            with self._lock:
                self._stats.frames_sent += 1
                self._written_at = time.monotonic()
        if fd in ready:
            data = port.read(4096)  # raises SerialException when the device vanished
            if data:
                now = time.monotonic()
                with self._changed:
                    frames = self._decoder.feed(data)
                    for f in frames:
                        if isinstance(f, StatusFrame):
                            self._stats.status_received += 1
                            self._stats.last_status = f
                            self._status_t = now
                    if frames:
                        self._changed.notify_all()
        # a pty whose other side vanished may stay silent: check the device still exists
        if not ready and not os.path.exists(self.settings.port):
            raise serial.SerialException(f"{self.settings.port} disappeared")
