"""Topic-level tests of the thruster driver node (real processes over DDS).

References are independent of the allocator: for the default symmetric layout (all jets
along +x, at y = +-a with a = 0.086/3 m) the effectiveness is ``Fu = sum T``,
``Fr = a (-T1 - T2 + T3 + T4)``, and the minimum-norm thrusts of an achievable wrench are
``T1 = T2 = Fu/4 - Fr/(4a)``, ``T3 = T4 = Fu/4 + Fr/(4a)``. The PWM table is given in the
test's parameter file as a straight line (1 N per 100 us beyond the deadband), so the expected
pulse is ``1525 + 100 T`` (``1475 + 100 T`` in reverse).
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

pytest.importorskip("rclpy")

import rosproc  # noqa: E402
from builtin_interfaces.msg import Time  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from geometry_msgs.msg import WrenchStamped  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import UInt16MultiArray  # noqa: E402

from bsr_ros.procs import node_command  # noqa: E402
from bsr_ros.qos import diagnostics_qos  # noqa: E402

pytestmark = pytest.mark.timeout(90)
RosTestClient = rosproc.RosTestClient
ros_domain = rosproc.ros_domain  # fixtures
node_procs = rosproc.node_procs

A = 0.086 / 3.0  # lever arm [m]
PARAMS = """\
/**:
  ros__parameters:
    pwm.table_us: [1100.0, 1475.0, 1525.0, 1900.0]
    pwm.thrust_1_n: [-3.75, 0.0, 0.0, 3.75]
    pwm.thrust_2_n: [-3.75, 0.0, 0.0, 3.75]
    pwm.thrust_3_n: [-3.75, 0.0, 0.0, 3.75]
    pwm.thrust_4_n: [-3.75, 0.0, 0.0, 3.75]
    pwm.zero_thrust_n: 0.001
"""

# A separate process publishing cmd/wrench at 50 Hz (the "controller" the test kills).
SOURCE = textwrap.dedent("""
    import rclpy
    from geometry_msgs.msg import WrenchStamped
    from rclpy.node import Node
    from bsr_ros.qos import command_qos
    rclpy.init()
    node = Node("wrench_source", namespace="/bsr")
    pub = node.create_publisher(WrenchStamped, "cmd/wrench", command_qos())
    def tick():
        m = WrenchStamped()
        m.header.stamp = node.get_clock().now().to_msg()
        m.wrench.force.x = 1.2
        m.wrench.torque.z = 0.03
        pub.publish(m)
    node.create_timer(0.02, tick)
    print("wrench_source: ready", flush=True)
    rclpy.spin(node)
""")


def _wrench(sec: int, fu: float, fr: float) -> WrenchStamped:
    m = WrenchStamped()
    m.header.stamp = Time(sec=sec, nanosec=0)
    m.wrench.force.x = fu
    m.wrench.torque.z = fr
    return m


def _by_stamp(box: list, sec: int) -> object | None:
    return next((m for m in box if m.header.stamp.sec == sec), None)


def _expected_pulse(t: float) -> float:
    if abs(t) < 0.001:
        return 1500.0
    return 1525.0 + 100.0 * t if t > 0 else 1475.0 + 100.0 * t


def _start_driver(node_procs, tmp_path, **params):
    cfg = tmp_path / "driver.yaml"
    cfg.write_text(PARAMS)
    node_procs.start_node("thruster_driver", "bsr_thrusters.driver_node", params_files=[cfg],
                          params=params)
    node_procs.wait_ready("thruster_driver", timeout=30)


def test_allocation_through_node_reproduces_wrench_and_nan_is_neutral(ros_domain, node_procs,
                                                                       tmp_path):
    _start_driver(node_procs, tmp_path, **{"driver.cmd_timeout_s": 5.0})
    with RosTestClient(ros_domain, procs=node_procs) as client:
        cmds = client.subscribe("thrusters/command", JointState)
        pwms = client.subscribe("thrusters/pwm", UInt16MultiArray)
        applied = client.subscribe("thrusters/wrench_applied", WrenchStamped)
        diags = client.subscribe("/diagnostics", DiagnosticArray, qos=diagnostics_qos())
        pub = client.publisher("cmd/wrench", WrenchStamped)
        client.wait_for_subscribers(pub)
        client.wait_for_publishers("thrusters/command")
        cases = [(1, 1.0, 0.05), (2, -2.0, -0.03), (3, 0.4, 0.0), (4, 0.0, 0.0)]
        for sec, fu, fr in cases:
            pub.publish(_wrench(sec, fu, fr))
            client.wait_for(lambda s=sec: _by_stamp(cmds, s) and _by_stamp(applied, s),
                            timeout=10, what=f"command for stamp {sec}")
        client.wait_for(lambda: len(pwms) >= len(cases), timeout=5, what="pwm messages")
        for k, (sec, fu, fr) in enumerate(cases):
            cmd = _by_stamp(cmds, sec)
            assert list(cmd.name) == ["thruster_1", "thruster_2", "thruster_3", "thruster_4"]
            t = list(cmd.effort)
            front = fu / 4 - fr / (4 * A)
            back = fu / 4 + fr / (4 * A)
            assert t == pytest.approx([front, front, back, back], abs=1e-9)
            assert sum(t) == pytest.approx(fu, abs=1e-9)
            assert A * (-t[0] - t[1] + t[2] + t[3]) == pytest.approx(fr, abs=1e-9)
            ap = _by_stamp(applied, sec)
            assert ap.wrench.force.x == pytest.approx(fu, abs=1e-9)
            assert ap.wrench.torque.z == pytest.approx(fr, abs=1e-9)
            pulses = list(pwms[k].data)
            assert pulses == pytest.approx([_expected_pulse(x) for x in t], abs=0.5)

        # beyond reach: all four jets at +3 N, the applied wrench says what really acts
        pub.publish(_wrench(5, 20.0, 0.0))
        client.wait_for(lambda: _by_stamp(cmds, 5) and _by_stamp(applied, 5), timeout=10,
                        what="command for stamp 5")
        assert list(_by_stamp(cmds, 5).effort) == pytest.approx([3.0] * 4, abs=1e-9)
        assert _by_stamp(applied, 5).wrench.force.x == pytest.approx(12.0, abs=1e-9)

        # NaN -> neutral at once, stamped with that wrench, and diagnostics say why
        pub.publish(_wrench(6, 1.0, 0.02))
        client.wait_for(lambda: _by_stamp(cmds, 6), timeout=10, what="command for stamp 6")
        pub.publish(_wrench(7, math.nan, 0.02))
        neutral = client.wait_for(lambda: _by_stamp(cmds, 7), timeout=10,
                                  what="neutral command for the NaN wrench")
        assert list(neutral.effort) == [0.0] * 4
        client.wait_for(lambda: len(pwms) >= 7 and list(pwms[6].data) == [1500] * 4,
                        timeout=5, what="neutral pulses")
        client.wait_for(lambda: any("non-finite" in s.message for d in diags for s in d.status),
                        timeout=5, what="a diagnostic naming the non-finite wrench")

        # a stamp before the epoch (the command could not carry it): neutral, the driver
        # stays up and the next wrench acts again
        pub.publish(_wrench(8, 1.0, 0.02))
        client.wait_for(lambda: _by_stamp(cmds, 8) and any(_by_stamp(cmds, 8).effort),
                        timeout=10, what="command for stamp 8")
        n8 = len(cmds)
        pub.publish(_wrench(-5, 1.0, 0.02))
        neutral = client.wait_for(lambda: cmds[n8:] and cmds[-1], timeout=10,
                                  what="neutral command for the negative stamp")
        assert list(neutral.effort) == [0.0] * 4
        assert neutral.header.stamp.sec == 8  # stamped like the last readable wrench
        client.wait_for(lambda: any("unreadable" in s.message for d in diags for s in d.status),
                        timeout=5, what="a diagnostic naming the unreadable wrench")
        pub.publish(_wrench(9, 1.0, 0.02))
        again = client.wait_for(lambda: _by_stamp(cmds, 9), timeout=10,
                                what="command for stamp 9")
        assert sum(again.effort) == pytest.approx(1.0, abs=1e-9)


def test_killed_command_source_brings_thrusters_to_neutral(ros_domain, node_procs, tmp_path):
    """Neutral within cmd_timeout + 50 ms of the SIGKILL; a measurement during which this
    machine stalled as a whole (rosproc.StallWatch) is repeated, at most twice, and reported."""
    timeout_s = 0.25
    _start_driver(node_procs, tmp_path)
    watch = rosproc.StallWatch()
    with RosTestClient(ros_domain, procs=node_procs) as client:
        arrivals: list[tuple[float, list[float]]] = []
        client.subscribe("thrusters/command", JointState,
                         callback=lambda m: arrivals.append((time.monotonic(), list(m.effort))))
        diags = client.subscribe("/diagnostics", DiagnosticArray, qos=diagnostics_qos())
        argv = [sys.executable, "-c", SOURCE]
        try:
            for attempt in range(3):
                name = f"wrench_source_{attempt}"
                source = node_procs.start(name, argv)
                source.wait_for_line(r"^wrench_source: ready\s*$", timeout=30)
                n_live = len(arrivals)
                client.wait_for(lambda n=n_live: len(arrivals) >= n + 10 and any(arrivals[-1][1]),
                                timeout=15, what="10 commands from the live source")
                n_before = len(arrivals)
                t_kill = time.monotonic()
                os.kill(source.pid, signal.SIGKILL)
                source.popen.wait(timeout=5)

                def first_neutral(n=n_before) -> float | None:
                    for t, effort in arrivals[n:]:
                        if effort == [0.0] * 4:
                            return t
                    return None

                t_neutral = client.wait_for(first_neutral, timeout=5,
                                            what="a neutral command after the kill",
                                            check_procs=False)
                latency = t_neutral - t_kill
                stall = watch.spoiled(t_kill, t_neutral)
                print(f"kill -> neutral command received: {latency * 1e3:.1f} ms "
                      f"(timeout {timeout_s * 1e3:.0f} ms; machine stall {stall * 1e3:.0f} ms)")
                if latency <= timeout_s + 0.050 or not stall:
                    break
        finally:
            watch.close()
        assert latency <= timeout_s + 0.050
        client.wait_for(lambda: any("timeout" in s.message for d in diags for s in d.status),
                        timeout=5, what="a diagnostic naming the command timeout",
                        check_procs=False)
        client.spin_for(0.3, check_procs=False)
        assert all(e == [0.0] * 4 for t, e in arrivals[n_before:] if t >= t_neutral)


@pytest.mark.parametrize("text, key", [
    ("driver.cmd_timeout_s: -1.0", "driver.cmd_timeout_s"),
    ("driver.backend: can", "driver.backend"),
    ("driver.cmd_timout_s: 0.3", "driver.cmd_timout_s"),
])
def test_bad_params_file_exits_nonzero_naming_the_key(ros_domain, tmp_path, text, key):
    cfg = tmp_path / "bad.yaml"
    cfg.write_text(f"/**:\n  ros__parameters:\n    {text}\n")
    argv = node_command("bsr_thrusters.driver_node", params_files=[cfg])
    res = subprocess.run(argv, env=ros_domain, capture_output=True, text=True, timeout=30)
    assert res.returncode != 0
    assert key in res.stderr


def test_serial_backend_drives_the_emulated_mcu_and_keeps_it_fed(ros_domain, node_procs,
                                                                  tmp_path):
    from bsr_thrusters.emulator import McuEmulator

    emu = McuEmulator(link_path=tmp_path / "ttyBSR")  # firmware watchdog 150 ms
    emu.start()
    try:
        _start_driver(node_procs, tmp_path, **{"driver.backend": "serial",
                                               "serial.port": str(tmp_path / "ttyBSR"),
                                               "driver.cmd_timeout_s": 1.0})
        fu, fr = 1.0, 0.05
        front, back = fu / 4 - fr / (4 * A), fu / 4 + fr / (4 * A)
        want = tuple(round(_expected_pulse(t)) for t in (front, front, back, back))
        watch = rosproc.StallWatch()
        with RosTestClient(ros_domain, procs=node_procs) as client:
            pub = client.publisher("cmd/wrench", WrenchStamped)
            client.wait_for_subscribers(pub)
            # a first wrench before the measurement: the first delivery between two new DDS
            # endpoints may stall both processes for ~0.3 s (docs/deployment.md, Late
            # joiners), which is not the driver's keeping the MCU fed; one clean-clone run
            # had that first wrench delivered after 0.294 s and a firmware-watchdog trip
            warm = (0.5 / 4,) * 4
            pub.publish(_wrench(0, 0.5, 0.0))
            assert emu.wait_for(lambda e: e.pulses_us == tuple(round(_expected_pulse(t))
                                                                for t in warm),
                                timeout=10), emu.pulses_us
            try:
                # a firmware-watchdog trip while this machine stalled as a whole (its own
                # threads, the emulator's among them, not running) is repeated, at most twice
                for attempt in range(3):
                    trips0, n0 = emu.watchdog_trips, len(emu.accepted)
                    t_sent = time.monotonic()
                    pub.publish(_wrench(1 + attempt, fu, fr))
                    client.spin_for(0.05)
                    assert emu.wait_for(lambda e: e.pulses_us == want, timeout=5), emu.pulses_us
                    # from here the driver has the wrench (its delivery to the driver, which
                    # starts the driver's timeout, is not the driver's to answer for)
                    t_had = time.monotonic()
                    # one wrench, then silence: the driver repeats it past the firmware's
                    # 150 ms watchdog until its own 1 s timeout, then sends neutral, disarmed
                    assert emu.wait_for(lambda e: e.pulses_us == (1500,) * 4, timeout=5)
                    held = time.monotonic() - t_had
                    delivered = t_had - t_sent
                    client.spin_for(0.3)
                    t_end = time.monotonic()
                    # from the last frame before the publish on
                    frames = [t for t, _ in list(emu.accepted)[max(n0 - 1, 0):]]
                    gap = max((b - a for a, b in zip(frames[:-1], frames[1:], strict=True)),
                              default=0.0)
                    trips = emu.watchdog_trips - trips0
                    stall = watch.spoiled(t_sent, t_end)
                    print(f"serial: command delivered after {delivered:.3f} s, then held "
                          f"{held:.3f} s (driver timeout 1.0 s), "
                          f"{len(frames)} frames, longest gap {gap * 1e3:.0f} ms, watchdog "
                          f"trips {trips}, machine stall {stall * 1e3:.0f} ms")
                    assert 0.9 <= held <= 1.3
                    if trips == 0 or not stall:
                        break
            finally:
                watch.close()
            assert trips == 0
    finally:
        emu.stop()
