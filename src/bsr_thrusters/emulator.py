"""STM32F407 firmware stand-in on a pseudo-terminal (``bsr-mcu-emulator``; ROS-free).

It behaves as ``docs/protocol.md`` specifies for the firmware:

- decodes command frames (:class:`~bsr_thrusters.protocol.FrameDecoder`), applies each
  accepted one (pulses clamped to ``[min_us, max_us]``, neutral on every ESC while
  disarmed) and answers it with a status frame; sends a status at least every
  ``status_period_ms`` otherwise;
- **watchdog**: ``watchdog_ms`` after the last accepted command (steady clock) it drives
  every ESC to neutral, sets :attr:`Fault.WATCHDOG` and counts a trip; the next accepted
  command ends it. The default 150 ms keeps the 200 ms requirement with margin for
  scheduling jitter.

The emulator owns the pty master; the host opens the slave path (printed on stdout as
the first line when run as a program). :meth:`McuEmulator.unplug` / :meth:`replug`
imitate a USB adapter pulled and plugged back: the pty disappears and a new one appears,
under a stable symlink (``link_path``) the way udev keeps ``/dev/serial/by-id`` names.
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import json
import os
import select
import signal
import sys
import threading
import time
import tty
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from bsr_model.config import ConfigError, Param, validate

from .protocol import (
    N_THRUSTERS,
    CommandFrame,
    DecoderCounters,
    Fault,
    FrameDecoder,
    StatusFrame,
    encode,
)

__all__ = ["EMULATOR_PARAMS", "EmulatorSettings", "McuEmulator", "OutputEvent", "main"]

EMULATOR_PARAMS: tuple[Param, ...] = (
    Param("emulator.watchdog_ms", 150, "neutral on every ESC this long after the last "
          "accepted command [ms]", kind="int", lo=10, hi=10000),
    Param("emulator.status_period_ms", 100, "status heartbeat period when no command "
          "arrives [ms]", kind="int", lo=5, hi=10000),
    Param("emulator.neutral_us", 1500, "ESC neutral pulse [us]", kind="int", lo=500, hi=2500),
    Param("emulator.min_us", 1100, "firmware hard lower pulse limit [us]", kind="int",
          lo=500, hi=2500),
    Param("emulator.max_us", 1900, "firmware hard upper pulse limit [us]", kind="int",
          lo=500, hi=2500),
)


@dataclass(frozen=True)
class EmulatorSettings:
    """Frozen firmware settings (meanings: :data:`EMULATOR_PARAMS`)."""

    watchdog_ms: int = 150
    status_period_ms: int = 100
    neutral_us: int = 1500
    min_us: int = 1100
    max_us: int = 1900

    def __post_init__(self) -> None:
        validate(EMULATOR_PARAMS, {f"emulator.{k}": getattr(self, k) for k in (
            "watchdog_ms", "status_period_ms", "neutral_us", "min_us", "max_us")},
            where="EmulatorSettings")
        if not self.min_us <= self.neutral_us <= self.max_us:
            raise ConfigError(f"EmulatorSettings: need min_us <= neutral_us <= max_us, got "
                              f"{self.min_us}, {self.neutral_us}, {self.max_us}")


@dataclass(frozen=True)
class OutputEvent:
    """A change of the ESC outputs.

    Attributes
    ----------
    t : float
        Steady-clock time (``time.monotonic``) [s].
    pulses_us : tuple of int
        Pulse widths now output [us].
    reason : str
        ``"command"``, ``"watchdog"`` or ``"boot"``.
    """

    t: float
    pulses_us: tuple[int, ...]
    reason: str


class McuEmulator:
    """The firmware on a pty, served by a background thread.

    Parameters
    ----------
    settings : EmulatorSettings, optional
    link_path : str or Path, optional
        Keep a symlink here pointing at the current pty slave.
    history : int
        How many accepted commands and output events to keep (for tests).
    """

    def __init__(self, settings: EmulatorSettings | None = None,
                 link_path: str | Path | None = None, history: int = 100_000) -> None:
        self.settings = settings or EmulatorSettings()
        self.link_path = Path(link_path) if link_path is not None else None
        self._lock = threading.Lock()
        self._decoder = FrameDecoder.for_mcu()
        self._neutral = (self.settings.neutral_us,) * N_THRUSTERS
        self._pulses = self._neutral
        self._servo: tuple[int, ...] = (0,) * 12
        self._armed = False
        self._clamped = False
        self._watchdog = True      # no command yet: outputs neutral
        self._trips = 0
        self._last_cmd_t: float | None = None
        self._last_seq = 0
        self._tx_seq = 0
        self._rx_errors_seen = 0
        self._tx_dropped = 0
        self._boot = time.monotonic()
        self.accepted: deque[tuple[float, CommandFrame]] = deque(maxlen=history)
        self.events: deque[OutputEvent] = deque(maxlen=history)
        self.events.append(OutputEvent(self._boot, self._pulses, "boot"))
        self._master: int | None = None
        self._slave: int | None = None
        self._slave_path: str | None = None
        self._stop = threading.Event()
        self._wake_r, self._wake_w = os.pipe()
        self._thread: threading.Thread | None = None
        self._changed = threading.Condition(self._lock)
        self._requests: deque[tuple[str, threading.Event]] = deque()

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> str:
        """Open the pty, start serving; return the slave path the host should open."""
        if self._thread is not None:
            raise RuntimeError("emulator already started")
        self._open_pty()
        self._thread = threading.Thread(target=self._run, name="mcu-emulator", daemon=True)
        self._thread.start()
        return self.port

    def stop(self) -> None:
        """Stop serving and close the pty."""
        self._stop.set()
        os.write(self._wake_w, b"x")
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        self._close_pty()
        for fd in (self._wake_r, self._wake_w):
            with contextlib.suppress(OSError):
                os.close(fd)

    def __enter__(self) -> McuEmulator:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def unplug(self, timeout: float = 2.0) -> None:
        """Make the port disappear (pty closed, symlink removed); firmware keeps running."""
        self._request("unplug", timeout)

    def replug(self, timeout: float = 2.0) -> str:
        """A new pty appears (under ``link_path`` if set); return the port path."""
        self._request("replug", timeout)
        return self.port

    def _request(self, what: str, timeout: float) -> None:
        # pty fds are opened and closed on the emulator thread only, so it never reads a
        # closed (or reused) descriptor
        if self._thread is None:
            raise RuntimeError("emulator not started")
        done = threading.Event()
        self._requests.append((what, done))
        os.write(self._wake_w, b"x")
        if not done.wait(timeout):
            raise TimeoutError(f"emulator did not {what} within {timeout} s")

    @property
    def port(self) -> str:
        """Path for the host: ``link_path`` if set, else the current slave path."""
        if self.link_path is not None:
            return str(self.link_path)
        if self._slave_path is None:
            raise RuntimeError("emulator has no pty (unplugged or not started)")
        return self._slave_path

    @property
    def slave_path(self) -> str | None:
        """The current pty slave device (``None`` while unplugged)."""
        return self._slave_path

    def _open_pty(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no line discipline before the host configures it
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        self._slave_path = os.ttyname(slave)
        if self.link_path is not None:
            tmp = self.link_path.with_name(self.link_path.name + ".tmp")
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
            tmp.symlink_to(self._slave_path)
            tmp.replace(self.link_path)

    def _close_pty(self) -> None:
        if self.link_path is not None:
            with contextlib.suppress(FileNotFoundError):
                self.link_path.unlink()
        for fd in (self._master, self._slave):
            if fd is not None:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._master = self._slave = None
        self._slave_path = None

    # ------------------------------------------------------------------ observation
    @property
    def pulses_us(self) -> tuple[int, ...]:
        """Pulse widths output now [us]."""
        with self._lock:
            return self._pulses

    @property
    def watchdog_tripped(self) -> bool:
        with self._lock:
            return self._watchdog

    @property
    def watchdog_trips(self) -> int:
        with self._lock:
            return self._trips

    @property
    def counters(self) -> DecoderCounters:
        """A copy of the firmware decoder's counters."""
        with self._lock:
            return DecoderCounters(**self._decoder.counters.as_dict())

    @property
    def tx_dropped(self) -> int:
        """Status frames dropped because nobody was reading the pty."""
        with self._lock:
            return self._tx_dropped

    def wait_for(self, predicate: Callable[[McuEmulator], bool], timeout: float) -> bool:
        """Wait until ``predicate(self)`` holds (re-checked on every change), at most
        ``timeout`` seconds; return whether it held."""
        deadline = time.monotonic() + timeout
        while True:
            if predicate(self):
                return True
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            with self._changed:
                self._changed.wait(min(left, 0.05))

    # ------------------------------------------------------------------ firmware loop
    def _run(self) -> None:
        s = self.settings
        period = s.status_period_ms / 1000.0
        wd = s.watchdog_ms / 1000.0
        next_status = time.monotonic() + period
        while not self._stop.is_set():
            now = time.monotonic()
            with self._lock:
                master = self._master
                deadline = next_status
                if not self._watchdog and self._last_cmd_t is not None:
                    deadline = min(deadline, self._last_cmd_t + wd)
            fds = [self._wake_r] + ([master] if master is not None else [])
            ready, _, _ = select.select(fds, [], [], max(0.0, deadline - now))
            if self._wake_r in ready:
                with contextlib.suppress(BlockingIOError):
                    os.read(self._wake_r, 64)
                while self._requests:
                    what, done = self._requests.popleft()
                    with self._lock:
                        if what == "unplug":
                            self._close_pty()
                        elif self._master is None:
                            self._open_pty()
                    done.set()
                continue
            now = time.monotonic()
            if master is not None and master in ready:
                try:
                    data = os.read(master, 4096)
                except BlockingIOError:
                    data = b""
                except OSError:  # EIO cannot happen while we hold the slave open
                    data = b""
                if data:
                    for frame in self._decoder_feed(data):
                        self._apply(frame, now)
                        self._send_status(now)
                        next_status = now + period
            now = time.monotonic()
            with self._lock:
                if (not self._watchdog and self._last_cmd_t is not None
                        and now - self._last_cmd_t >= wd):
                    self._watchdog = True
                    self._trips += 1
                    self._set_output(self._neutral, "watchdog", now)
            if now >= next_status:
                self._send_status(now)
                next_status = now + period

    def _decoder_feed(self, data: bytes) -> list:
        with self._lock:
            return self._decoder.feed(data)

    def _apply(self, cmd: CommandFrame, now: float) -> None:
        s = self.settings
        with self._lock:
            self.accepted.append((now, cmd))
            self._last_cmd_t = now
            self._last_seq = cmd.seq
            self._watchdog = False
            self._armed = cmd.armed
            self._servo = cmd.servo_cdeg
            clamped = tuple(min(max(p, s.min_us), s.max_us) for p in cmd.pulses_us)
            self._clamped = clamped != cmd.pulses_us
            out = clamped if cmd.armed else self._neutral
            self._set_output(out, "command", now)

    def _set_output(self, pulses: tuple[int, ...], reason: str, now: float) -> None:
        # caller holds the lock
        if pulses != self._pulses or reason == "watchdog":
            self._pulses = pulses
            self.events.append(OutputEvent(now, pulses, reason))
        self._changed.notify_all()

    def _send_status(self, now: float) -> None:
        with self._lock:
            c = self._decoder.counters
            faults = Fault.NONE
            if self._watchdog:
                faults |= Fault.WATCHDOG
            if not self._armed:
                faults |= Fault.DISARMED
            if self._clamped:
                faults |= Fault.PULSE_CLAMPED
            if c.rejected != self._rx_errors_seen:
                faults |= Fault.RX_ERRORS
                self._rx_errors_seen = c.rejected
            m32 = 0xFFFFFFFF
            st = StatusFrame(
                seq=self._tx_seq, last_seq=self._last_seq, faults=faults, armed=self._armed,
                pulses_us=self._pulses, rx_good=c.good & m32, rx_bad_crc=c.bad_crc & m32,
                rx_bad_length=c.bad_length & m32, rx_bad_type=c.bad_type & m32,
                rx_bad_value=c.bad_value & m32, rx_duplicate=c.duplicate & m32,
                rx_stale=c.stale & m32, rx_lost=c.lost & m32,
                rx_discarded_bytes=c.discarded_bytes & m32, watchdog_trips=self._trips & m32,
                uptime_ms=int((now - self._boot) * 1000) & m32)
            self._tx_seq = (self._tx_seq + 1) & 0xFFFF
            master = self._master
            if master is None:
                return
            try:
                os.write(master, encode(st))
            except OSError as exc:  # buffer full (host not reading) or pty gone
                if exc.errno not in (errno.EAGAIN, errno.EIO, errno.EBADF):
                    raise
                self._tx_dropped += 1


def _parser() -> argparse.ArgumentParser:
    d = EmulatorSettings()
    ap = argparse.ArgumentParser(
        prog="bsr-mcu-emulator",
        description="Emulate the BSR's STM32F407 thruster/servo firmware on a pseudo-terminal. "
                    "Prints the serial port path on the first stdout line.")
    ap.add_argument("--link", help="also keep a symlink to the pty at this path")
    ap.add_argument("--watchdog-ms", type=int, default=d.watchdog_ms)
    ap.add_argument("--status-period-ms", type=int, default=d.status_period_ms)
    ap.add_argument("--neutral-us", type=int, default=d.neutral_us)
    ap.add_argument("--min-us", type=int, default=d.min_us)
    ap.add_argument("--max-us", type=int, default=d.max_us)
    ap.add_argument("--duration", type=float, default=0.0,
                    help="exit after this many seconds (0: run until SIGINT/SIGTERM)")
    ap.add_argument("--log-outputs", action="store_true",
                    help="print one JSON line per output change on stdout")
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``bsr-mcu-emulator``; returns the exit status."""
    args = _parser().parse_args(argv)
    try:
        settings = EmulatorSettings(args.watchdog_ms, args.status_period_ms, args.neutral_us,
                                    args.min_us, args.max_us)
    except ConfigError as exc:
        print(f"bsr-mcu-emulator: {exc}", file=sys.stderr)
        return 2
    if args.duration < 0:
        print("bsr-mcu-emulator: --duration must be >= 0", file=sys.stderr)
        return 2
    done = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: done.set())
    emu = McuEmulator(settings, link_path=args.link)
    port = emu.start()
    print(port, flush=True)
    if args.link:
        print(f"bsr-mcu-emulator: {emu.slave_path} linked at {args.link}", file=sys.stderr)
    deadline = time.monotonic() + args.duration if args.duration > 0 else None
    seen = 0
    try:
        while not done.is_set():
            if deadline is not None and time.monotonic() >= deadline:
                break
            done.wait(0.05)
            if args.log_outputs:
                events = list(emu.events)
                for ev in events[seen:]:
                    print(json.dumps({"t": ev.t, "pulses_us": ev.pulses_us,
                                      "reason": ev.reason}), flush=True)
                seen = len(events)
    finally:
        emu.stop()
        c = emu.counters
        print(f"bsr-mcu-emulator: rx {c.as_dict()}, watchdog trips {emu.watchdog_trips}",
              file=sys.stderr)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
