"""The thruster driver refuses commands while two publishers are on ``cmd/wrench`` (topic level).

Real processes over DDS: the driver, a first "controller" process publishing a constant wrench
at 50 Hz, then a second one publishing a different wrench. Independent references: with the
default symmetric layout (all four jets along +x) a pure surge force ``Fu`` gives four equal
thrusts ``Fu / 4``, so the first controller's 1.2 N is ``0.3 N`` per jet and the second one's
-2.0 N would be ``-0.5 N``; neutral is four zeros.
"""

from __future__ import annotations

import sys
import textwrap
import time

import pytest

pytest.importorskip("rclpy")

import rosproc  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402

from bsr_ros.qos import diagnostics_qos  # noqa: E402

pytestmark = pytest.mark.timeout(90)
RosTestClient = rosproc.RosTestClient
ros_domain = rosproc.ros_domain  # fixtures
node_procs = rosproc.node_procs

# A "controller": publishes cmd/wrench (force.x = argv[2]) at 50 Hz as node argv[1].
SOURCE = textwrap.dedent("""
    import sys
    import rclpy
    from geometry_msgs.msg import WrenchStamped
    from rclpy.executors import ExternalShutdownException
    from bsr_ros.qos import command_qos
    rclpy.init()
    node = rclpy.create_node(sys.argv[1], namespace="/bsr")
    pub = node.create_publisher(WrenchStamped, "cmd/wrench", command_qos())
    fu = float(sys.argv[2])
    def tick():
        m = WrenchStamped()
        m.header.stamp = node.get_clock().now().to_msg()
        m.wrench.force.x = fu
        pub.publish(m)
    node.create_timer(0.02, tick)
    import time
    print(f"publisher created at {time.time():.3f}", flush=True)
    print(f"{sys.argv[1]}: ready", flush=True)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
""")


def _driver_status(diags: list, since: int = 0) -> list:
    return [s for d in diags[since:] for s in d.status if "thruster_driver" in s.name]


def _level(status) -> int:
    """0 OK, 1 WARN, 2 ERROR (``diagnostic_msgs`` declares the level a byte)."""
    lv = status.level
    return lv[0] if isinstance(lv, (bytes, bytearray)) else int(lv)


def _stamp_s(stamp) -> float:
    return stamp.sec + 1e-9 * stamp.nanosec


def _first_error_stamp(diags: list) -> float | None:
    """Stamp [s] of the driver's first ERROR status (its clock when it began refusing)."""
    for d in diags:
        if any(_level(s) == 2 for s in d.status if "thruster_driver" in s.name):
            return _stamp_s(d.header.stamp)
    return None


# Every message is judged by its stamp (the sources' and the driver's clocks are this
# machine's system clock), not by when the test's executor took it: a command published before
# the refusal began may still be waiting in the test's queue when the ERROR is taken.


def test_second_publisher_makes_the_driver_refuse_until_it_is_gone(ros_domain, node_procs):
    node_procs.start_node("thruster_driver", "bsr_thrusters.driver_node",
                          params={"driver.cmd_timeout_s": 0.25})
    node_procs.wait_ready("thruster_driver", timeout=30)
    with RosTestClient(ros_domain, procs=node_procs) as client:
        cmds: list[tuple[float, list[float]]] = []  # (stamp [s], thrusts [N])
        client.subscribe("thrusters/command", JointState, callback=lambda m: cmds.append(
            (_stamp_s(m.header.stamp), list(m.effort))))
        diags = client.subscribe("/diagnostics", DiagnosticArray, qos=diagnostics_qos())

        node_procs.start("controller_a", [sys.executable, "-c", SOURCE, "controller_a", "1.2"])
        node_procs.wait_ready("controller_a", timeout=30)
        client.wait_for(lambda: sum(e == pytest.approx([0.3] * 4) for _, e in cmds) >= 10,
                        timeout=15, what="10 commands of the first controller (0.3 N per jet)")
        assert _first_error_stamp(diags) is None  # one publisher: no refusal

        # a second controller appears: neutral, ERROR diagnostic naming the topic and count
        t_start = time.time()
        node_procs.start("controller_b", [sys.executable, "-c", SOURCE, "controller_b", "-2.0"])
        node_procs.wait_ready("controller_b", timeout=30)
        t_det = client.wait_for(lambda: _first_error_stamp(diags), timeout=10,
                                what="an ERROR diagnostic from the driver")
        err = next(s for d in diags for s in d.status if _level(s) == 2)
        assert "2 publishers" in err.message and "/bsr/cmd/wrench" in err.message, err.message
        values = {kv.key: kv.value for kv in err.values}
        assert values["cmd_publishers"] == "2" and values["state"] == "neutral"
        assert "/bsr/controller_a" in values["cmd_publisher_nodes"]
        print(f"second publisher: process start -> refusal {t_det - t_start:.2f} s "
              f"(interpreter start + discovery)")

        client.spin_for(1.0)  # both controllers keep publishing at 50 Hz
        t_end = time.time()
        during = [e for t, e in cmds if t_det < t <= t_end]
        assert len(during) >= 25, len(during)  # each refused wrench is answered with neutral
        assert all(e == [0.0] * 4 for e in during), [e for e in during if any(e)][:3]
        # the second controller's wrench never reached the thrusters, not even while discovery
        # was still under way
        assert not any(e == pytest.approx([-0.5] * 4) for _, e in cmds)

        # the second controller stops cleanly: the driver takes commands again
        t_stop = time.time()
        node_procs["controller_b"].stop()  # SIGINT: its publisher leaves the graph at once
        t_back = client.wait_for(
            lambda: next((t for t, e in cmds if t > t_stop and e == pytest.approx([0.3] * 4)),
                         None), timeout=10, what="the first controller's thrust again",
            check_procs=False)
        print(f"second publisher SIGINT -> first thrust command stamped {t_back - t_stop:.3f} s "
              f"later")
        assert all(e == [0.0] * 4 for t, e in cmds if t_det < t < t_stop)
        n_diag = len(diags)
        ok = client.wait_for(
            lambda: next((s for s in _driver_status(diags, n_diag) if _level(s) == 0), None),
            timeout=5, what="an OK diagnostic after the conflict", check_procs=False)
        values = {kv.key: kv.value for kv in ok.values}
        assert ok.message == "active"
        assert values["cmd_publishers"] == "1" and values["publisher_conflicts"] == "1"
        assert int(values["refused_second_publisher"]) >= 25


@pytest.mark.parametrize("qos", ["command", "best_effort"])
def test_a_silent_second_publisher_is_enough_to_refuse(ros_domain, node_procs, qos):
    """A second publisher that sends nothing (a stray tool left open) still makes the driver
    refuse the one controller's commands: the count decides, not the traffic. A best-effort
    one never matches the driver's reliable subscription; the graph's count still sees it."""
    node_procs.start_node("thruster_driver", "bsr_thrusters.driver_node",
                          params={"driver.cmd_timeout_s": 0.25})
    node_procs.wait_ready("thruster_driver", timeout=30)
    with RosTestClient(ros_domain, procs=node_procs) as client:
        from geometry_msgs.msg import WrenchStamped

        cmds: list[tuple[float, list[float]]] = []
        client.subscribe("thrusters/command", JointState, callback=lambda m: cmds.append(
            (_stamp_s(m.header.stamp), list(m.effort))))
        diags = client.subscribe("/diagnostics", DiagnosticArray, qos=diagnostics_qos())
        node_procs.start("controller_a", [sys.executable, "-c", SOURCE, "controller_a", "1.2"])
        node_procs.wait_ready("controller_a", timeout=30)
        client.wait_for(lambda: any(e == pytest.approx([0.3] * 4) for _, e in cmds),
                        timeout=15, what="the first controller's thrust")
        profile = None
        if qos == "best_effort":
            from rclpy.qos import QoSProfile, ReliabilityPolicy
            profile = QoSProfile(depth=5, reliability=ReliabilityPolicy.BEST_EFFORT)
        stray = client.publisher("cmd/wrench", WrenchStamped, qos=profile)  # never publishes
        t_det = client.wait_for(lambda: _first_error_stamp(diags), timeout=10,
                                what="an ERROR diagnostic for the silent second publisher")
        client.spin_for(0.5)
        t_end = time.time()
        during = [e for t, e in cmds if t_det < t <= t_end]
        assert len(during) >= 10 and all(e == [0.0] * 4 for e in during)
        t_gone = time.time()
        client.node.destroy_publisher(stray)
        client.wait_for(lambda: any(t > t_gone and e == pytest.approx([0.3] * 4)
                                    for t, e in cmds), timeout=10,
                        what="thrust after the stray publisher was destroyed")
