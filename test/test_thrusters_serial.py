"""Serial link over a real pseudo-terminal against the firmware emulator."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from bsr_model.config import ConfigError
from bsr_thrusters.emulator import EmulatorSettings, McuEmulator
from bsr_thrusters.protocol import Fault
from bsr_thrusters.serial_link import LinkState, SerialLink, SerialSettings

NEUTRAL = (1500,) * 4


def paced(period: float, n: int):
    """Yield ``k`` at ``t0 + k * period`` on the steady clock (rate pacing, not sync)."""
    t0 = time.monotonic()
    for k in range(n):
        delay = t0 + k * period - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        yield k


def wait_until(pred, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.005)


@pytest.fixture
def emulator(tmp_path):
    emu = McuEmulator(link_path=tmp_path / "ttyBSR")
    emu.start()
    yield emu
    emu.stop()


def test_20hz_stream_is_exact(emulator, tmp_path):
    link = SerialLink(SerialSettings(port=str(tmp_path / "ttyBSR")))
    with link:
        assert link.wait_for_state(LinkState.UP, 3.0), link.stats()
        sent, send_t, send_dt = [], [], []
        n = 60  # 3 s at 20 Hz
        for k in paced(0.05, n):
            pulses = (1100 + (13 * k) % 801, 1900 - (7 * k) % 801, 1500 + k, 1499 - k)
            t0 = time.monotonic()
            assert link.send(pulses, servo_deg=[k * 0.5] * 12, armed=True)
            send_dt.append(time.monotonic() - t0)
            sent.append(pulses)
            send_t.append(t0)
        assert emulator.wait_for(lambda e: len(e.accepted) >= n, 2.0)
        wait_until(lambda: (link.stats().last_status or 0) and
                   link.stats().last_status.last_seq == n - 1, 2.0, "status echo")
        got = list(emulator.accepted)
        st = link.stats()
    assert [f.pulses_us for _, f in got] == sent          # equal to the microsecond
    assert [f.seq for _, f in got] == list(range(n))
    assert all(f.armed and f.servo_cdeg == (50 * k,) * 12 for k, (_, f) in enumerate(got))
    c = emulator.counters
    assert (c.good, c.rejected, c.lost, c.discarded_bytes) == (n, 0, 0, 0)
    assert (st.frames_sent, st.superseded, st.dropped_link_down) == (n, 0, 0)
    assert st.rx.rejected == 0 and st.rx.lost == 0 and st.status_received >= n
    assert st.last_status.pulses_us == sent[-1] and st.last_status.faults == Fault.NONE
    assert emulator.watchdog_trips == 0
    latency = np.array([t - s for (t, _), s in zip(got, send_t, strict=True)])
    print(f"\nsend() max {max(send_dt) * 1e6:.0f} us; send->MCU latency median "
          f"{np.median(latency) * 1e3:.2f} ms, max {latency.max() * 1e3:.2f} ms")
    assert max(send_dt) < 0.02
    assert latency.max() < 0.05


SENDER = textwrap.dedent("""
    import sys, time
    from bsr_thrusters.serial_link import LinkState, SerialLink, SerialSettings
    link = SerialLink(SerialSettings(port=sys.argv[1]))
    link.start()
    if not link.wait_for_state(LinkState.UP, 10.0):
        sys.exit("link not up")
    print("up", flush=True)
    t0 = time.monotonic()
    k = 0
    while True:
        link.send([1700, 1300, 1650, 1350], armed=True)
        k += 1
        time.sleep(max(0.0, t0 + 0.05 * k - time.monotonic()))
""")


def test_killed_sender_gives_neutral_within_200ms(emulator, tmp_path):
    proc = subprocess.Popen([sys.executable, "-c", SENDER, str(tmp_path / "ttyBSR")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        ok = emulator.wait_for(lambda e: len(e.accepted) >= 10, 20.0)
        assert ok, proc.stderr.read() if proc.poll() is not None else "sender silent"
        assert emulator.pulses_us == (1700, 1300, 1650, 1350)
        trips0 = emulator.watchdog_trips
        assert trips0 == 0
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=5)
        assert emulator.wait_for(lambda e: e.watchdog_tripped, 2.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=5)
    last_cmd_t = emulator.accepted[-1][0]
    wd = [ev for ev in emulator.events if ev.reason == "watchdog"]
    assert len(wd) == 1 and wd[0].pulses_us == NEUTRAL
    age = wd[0].t - last_cmd_t
    print(f"\nneutral {age * 1e3:.1f} ms after the last valid frame")
    assert 0.0 < age <= 0.200
    assert emulator.pulses_us == NEUTRAL and emulator.watchdog_trips == 1


def test_held_command_is_fed_until_its_deadline_then_disarmed(emulator, tmp_path):
    """A command sent with ``valid_until`` while the caller then stays silent (as a stalled
    node thread): the firmware receives it every ``repeat_s`` until the deadline, never trips
    its watchdog, and outputs neutral from the deadline on (a disarmed copy, fed on)."""
    repeat = 0.03
    link = SerialLink(SerialSettings(port=str(tmp_path / "ttyBSR"), repeat_s=repeat))
    pulses = (1720, 1280, 1600, 1400)
    with link:
        assert link.wait_for_state(LinkState.UP, 3.0), link.stats()
        t_send = time.monotonic()
        deadline = t_send + 0.40
        assert link.send(pulses, armed=True, valid_until=deadline)
        time.sleep(0.80)  # the caller is silent from here on
        st = link.stats()
    frames = list(emulator.accepted)
    armed = [t for t, f in frames if f.armed]
    disarmed = [t for t, f in frames if not f.armed]
    assert all(f.pulses_us == pulses for _, f in frames)
    assert [f.seq for _, f in frames] == list(range(len(frames)))
    assert armed and disarmed and max(armed) < min(disarmed)
    # armed frames only before the deadline (and the first at once), disarmed from it on
    assert armed[0] - t_send < 0.02 and armed[-1] < deadline
    assert deadline <= disarmed[0] < deadline + 0.03
    times = np.array([t for t, _ in frames])
    gaps = np.diff(times)
    print(f"\n{len(armed)} armed and {len(disarmed)} disarmed frames, longest gap "
          f"{gaps.max() * 1e3:.1f} ms, disarmed {1e3 * (disarmed[0] - deadline):.1f} ms after "
          f"the deadline")
    assert gaps.max() < 0.10  # well inside the firmware's 150 ms watchdog
    assert len(armed) >= int(0.40 / repeat) - 2
    assert emulator.watchdog_trips == 0
    out = [(ev.t, ev.pulses_us) for ev in emulator.events if ev.reason == "command"]
    assert out[-1][1] == NEUTRAL and deadline <= out[-1][0] < deadline + 0.03
    assert emulator.pulses_us == NEUTRAL
    assert st.expired == 1 and st.repeated == len(frames) - 1 and st.frames_sent == len(frames)


def test_a_new_send_replaces_the_held_command(emulator, tmp_path):
    """Each send starts over: a later plain send ends the holding (the firmware watchdog is
    then the only guard again, as for a sender that dies), and a held deadline that has
    already passed writes the command disarmed."""
    link = SerialLink(SerialSettings(port=str(tmp_path / "ttyBSR"), repeat_s=0.02))
    with link:
        assert link.wait_for_state(LinkState.UP, 3.0), link.stats()
        assert link.send((1700,) * 4, armed=True, valid_until=math.inf)
        time.sleep(0.2)
        n_held = len(emulator.accepted)
        assert link.send((1650,) * 4, armed=True)  # plain: written once
        assert emulator.wait_for(lambda e: e.watchdog_tripped, 1.0)
        after = [f for _, f in list(emulator.accepted)[n_held:]]
        assert [f.pulses_us for f in after] == [(1650,) * 4]
        assert link.send((1800,) * 4, armed=True, valid_until=time.monotonic() - 1.0)
        assert emulator.wait_for(lambda e: len(e.accepted) > n_held + 1, 1.0)
        time.sleep(0.1)
        late = [f for _, f in list(emulator.accepted)[n_held + 1:]]
        with pytest.raises(ValueError, match="valid_until"):
            link.send(NEUTRAL, valid_until=float("nan"))
    assert n_held >= 5
    assert late and all(not f.armed and f.pulses_us == (1800,) * 4 for f in late)
    assert emulator.pulses_us == NEUTRAL


def test_unplug_and_replug_reconnects_by_itself(emulator, tmp_path):
    link = SerialLink(SerialSettings(port=str(tmp_path / "ttyBSR"), reconnect_s=0.05))
    with link:
        assert link.wait_for_state(LinkState.UP, 3.0)
        for k in paced(0.05, 5):
            assert link.send((1600 + k, 1500, 1500, 1500), armed=True)
        assert emulator.wait_for(lambda e: len(e.accepted) == 5, 2.0)
        emulator.unplug()
        assert link.wait_for_state(LinkState.DOWN, 2.0), link.stats()
        # while down: nothing is sent, ever (not even after the reconnect)
        for _ in range(3):
            assert link.send((1800, 1800, 1800, 1800), armed=True) is False
        assert emulator.wait_for(lambda e: e.watchdog_tripped, 1.0)
        t_plug = time.monotonic()
        emulator.replug()
        assert link.wait_for_state(LinkState.UP, 3.0), link.stats()
        reconnect = time.monotonic() - t_plug
        for k in paced(0.05, 5):
            assert link.send((1400 - k, 1500, 1500, 1500), armed=True)
        assert emulator.wait_for(lambda e: len(e.accepted) == 10, 2.0)
        st = link.stats()
    pulses = [f.pulses_us[0] for _, f in emulator.accepted]
    assert pulses == [1600, 1601, 1602, 1603, 1604, 1400, 1399, 1398, 1397, 1396]
    assert (st.connects, st.disconnects, st.dropped_link_down) == (2, 1, 3)
    assert emulator.counters.rejected == 0
    print(f"\nreconnected {reconnect * 1e3:.0f} ms after the port came back")


def test_port_absent_at_start_then_appears(tmp_path):
    port = tmp_path / "later"
    link = SerialLink(SerialSettings(port=str(port), reconnect_s=0.05))
    with link:
        assert link.state == LinkState.DOWN
        t0 = time.monotonic()
        assert link.send(NEUTRAL) is False
        assert time.monotonic() - t0 < 0.01
        wait_until(lambda: f"open {port}" in link.stats().last_error, 2.0, "open error")
        with McuEmulator(link_path=port) as emu:
            assert link.wait_for_state(LinkState.UP, 3.0)
            assert link.send((1550, 1450, 1500, 1500), armed=False)
            assert emu.wait_for(lambda e: len(e.accepted) == 1, 2.0)
            # disarmed: the firmware keeps every ESC at neutral and says so
            assert emu.pulses_us == NEUTRAL
            wait_until(lambda: link.stats().last_status is not None
                       and link.stats().last_status.last_seq == 0
                       and Fault.DISARMED in link.stats().last_status.faults, 2.0, "status")
            # pulses beyond the firmware limits are clamped and flagged
            assert link.send((2000, 1000, 1500, 1500), armed=True)
            assert emu.wait_for(lambda e: e.pulses_us == (1900, 1100, 1500, 1500), 2.0)
            wait_until(lambda: Fault.PULSE_CLAMPED in link.stats().last_status.faults, 2.0,
                       "clamp flag")


def test_emulator_runs_as_a_program():
    proc = subprocess.Popen([sys.executable, "-m", "bsr_thrusters.emulator", "--duration", "20"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        port = proc.stdout.readline().strip()
        assert port.startswith("/dev/"), proc.stderr.read()
        with SerialLink(SerialSettings(port=port, reconnect_s=0.05)) as link:
            assert link.wait_for_state(LinkState.UP, 5.0)
            st = link.stats().last_status
            assert Fault.WATCHDOG in st.faults and st.pulses_us == NEUTRAL  # boot state
            proc.send_signal(signal.SIGTERM)
            assert proc.wait(timeout=5) == 0
            assert link.wait_for_state(LinkState.DOWN, 2.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=5)


def test_settings_are_validated():
    with pytest.raises(ConfigError, match="serial.baud"):
        SerialSettings.from_flat({"serial.baud": 12})
    with pytest.raises(ConfigError, match="unknown parameter 'serial.parity'"):
        SerialSettings.from_flat({"serial.parity": "N"})
    assert SerialSettings.from_flat({"serial.port": "/dev/ttyUSB1"}).port == "/dev/ttyUSB1"
    with pytest.raises(ConfigError, match="min_us <= neutral_us"):
        EmulatorSettings(neutral_us=1000)
