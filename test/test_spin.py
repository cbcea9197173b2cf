"""The lean spin every node process runs (:mod:`bsr_ros.spin`), over real DDS.

References: the messages and requests the test itself sends (order, count, contents), the
steady clock for a timer's period, the rcl parameter services' contract for a node that is
spun by the lean loop in another process, and the exit status and time of a node process
sent SIGINT.
"""

from __future__ import annotations

import signal
import threading
import time
from pathlib import Path

import pytest

pytest.importorskip("rclpy")

import rclpy  # noqa: E402
import rosproc  # noqa: E402
from rcl_interfaces.srv import GetParameters  # noqa: E402
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402
from std_msgs.msg import Int32  # noqa: E402

from bsr_ros.spin import LeanSpinner  # noqa: E402

pytestmark = pytest.mark.timeout(60)
ros_domain = rosproc.ros_domain  # fixtures
node_procs = rosproc.node_procs

QOS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)


class _Pair:
    """A node spun by a LeanSpinner on a thread, and a test node on rclpy's executor."""

    def __init__(self) -> None:
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node("lean_under_test", context=self.context)
        self.peer = rclpy.create_node("lean_peer", context=self.context)
        self.exe = SingleThreadedExecutor(context=self.context)
        self.exe.add_node(self.peer)
        self.spinner = LeanSpinner(self.node, sigint=False)
        self.error: BaseException | None = None
        self.ended = threading.Event()
        self._thread = threading.Thread(target=self._spin, daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _spin(self) -> None:
        try:
            self.spinner.spin(0.05)
        except ExternalShutdownException:
            pass
        except BaseException as exc:  # noqa: BLE001 - reported by the test
            self.error = exc
        finally:
            self.ended.set()

    def wait_for(self, predicate, timeout: float, what: str) -> None:  # noqa: ANN001
        deadline = time.monotonic() + timeout
        while not predicate():
            if self.error is not None:
                raise AssertionError(f"spinner failed: {self.error!r}")
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out after {timeout} s waiting for {what}")
            self.exe.spin_once(timeout_sec=0.02)

    def close(self) -> None:
        self.context.try_shutdown()
        self.ended.wait(5.0)
        self.spinner.destroy()


@pytest.fixture
def pair(ros_domain):  # noqa: ANN001, ANN201
    p = _Pair()
    yield p
    p.close()


def test_messages_timer_service_and_entity_changes(pair: _Pair) -> None:
    got_a: list[int] = []
    got_b: list[int] = []
    ticks: list[float] = []
    node = pair.node

    def on_b(msg: Int32) -> None:
        got_b.append(msg.data)

    def on_a(msg: Int32) -> None:
        got_a.append(msg.data)
        if msg.data == 9:  # a callback changes the node's entities: the loop must follow
            node.destroy_subscription(sub_a[0])
            node.create_subscription(Int32, "lean_b", on_b, QOS)

    sub_a = [node.create_subscription(Int32, "lean_a", on_a, QOS)]
    steady = rclpy.clock.Clock(clock_type=rclpy.clock.ClockType.STEADY_TIME)
    node.create_timer(0.05, lambda: ticks.append(time.monotonic()), clock=steady)
    node.declare_parameter("answer", 42)
    pair.start()

    pub_a = pair.peer.create_publisher(Int32, "lean_a", QOS)
    pub_b = pair.peer.create_publisher(Int32, "lean_b", QOS)
    pair.wait_for(lambda: pub_a.get_subscription_count() >= 1, 10.0, "the subscription")
    for i in range(10):
        pub_a.publish(Int32(data=i))
    pair.wait_for(lambda: len(got_a) >= 10, 10.0, "ten messages on lean_a")
    assert got_a == list(range(10))  # all of them, in order, once each
    pair.wait_for(lambda: pub_b.get_subscription_count() >= 1, 10.0, "the new subscription")
    pair.wait_for(lambda: pub_a.get_subscription_count() == 0, 10.0, "the destroyed one gone")
    for i in range(5):
        pub_b.publish(Int32(data=100 + i))
    pub_a.publish(Int32(data=-1))  # nobody listens any more
    pair.wait_for(lambda: len(got_b) >= 5, 10.0, "five messages on lean_b")
    assert got_b == [100, 101, 102, 103, 104]
    assert got_a == list(range(10))

    # the node's parameter service, served by the lean loop
    cli = pair.peer.create_client(GetParameters, "/lean_under_test/get_parameters")
    pair.wait_for(cli.service_is_ready, 10.0, "the parameter service")
    fut = cli.call_async(GetParameters.Request(names=["answer"]))
    pair.wait_for(fut.done, 10.0, "the parameter reply")
    assert fut.result().values[0].integer_value == 42

    # the steady-clock timer: about 20 Hz over the test
    n0 = len(ticks)
    t0 = time.monotonic()
    pair.wait_for(lambda: len(ticks) >= n0 + 10, 10.0, "ten timer ticks")
    period = (time.monotonic() - t0) / 10
    assert 0.04 <= period <= 0.2, period
    assert pair.error is None


def test_services_and_qos_events_are_served_within_the_cold_period(pair: _Pair) -> None:
    """Services and QoS event handlers are waited on only every cold_period_s (0.1 s): a
    parameter request is still answered within about that while messages keep the loop busy
    (200 Hz) and while nothing else wakes it, and an incompatible-QoS event still reaches
    its callback."""
    from rclpy.event_handler import SubscriptionEventCallbacks
    from rclpy.qos import DurabilityPolicy

    node = pair.node
    got: list[int] = []
    events: list[object] = []
    node.create_subscription(Int32, "lean_hot", lambda m: got.append(m.data), QOS)
    # a transient-local subscription cannot match a volatile publisher: an event
    node.create_subscription(
        Int32, "lean_event", lambda m: None,
        QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                   durability=DurabilityPolicy.TRANSIENT_LOCAL),
        event_callbacks=SubscriptionEventCallbacks(incompatible_qos=events.append))
    node.declare_parameter("answer", 7)
    assert pair.spinner.cold_period_s == 0.1
    pair.start()
    pub = pair.peer.create_publisher(Int32, "lean_hot", QOS)
    pair.wait_for(lambda: pub.get_subscription_count() >= 1, 10.0, "the subscription")
    cli = pair.peer.create_client(GetParameters, "/lean_under_test/get_parameters")
    pair.wait_for(cli.service_is_ready, 10.0, "the parameter service")
    for busy in (True, False):
        delays = []
        for _ in range(5):
            t0 = time.monotonic()
            fut = cli.call_async(GetParameters.Request(names=["answer"]))
            k = 0
            while not fut.done():
                assert time.monotonic() - t0 < 5.0, "no parameter reply within 5 s"
                if busy:
                    pub.publish(Int32(data=k))
                    k += 1
                pair.exe.spin_once(timeout_sec=0.005)
            delays.append(time.monotonic() - t0)
            assert fut.result().values[0].integer_value == 7
        print(f"parameter replies {'while busy' if busy else 'idle'}: "
              f"{[round(d * 1e3, 1) for d in delays]} ms")
        # one cold period, plus the peer's own polling and this machine's scheduling
        assert sorted(delays)[2] < 0.1 + 0.15, delays
    assert got  # the hot messages were served meanwhile
    pair.peer.create_publisher(Int32, "lean_event", QOS)
    pair.wait_for(lambda: events, 10.0, "the incompatible-QoS event")
    assert pair.error is None


def test_coroutine_callback_runs_to_completion(pair: _Pair) -> None:
    done: list[int] = []

    async def on_msg(msg: Int32) -> None:
        done.append(msg.data)

    pair.node.create_subscription(Int32, "lean_c", on_msg, QOS)
    pair.start()
    pub = pair.peer.create_publisher(Int32, "lean_c", QOS)
    pair.wait_for(lambda: pub.get_subscription_count() >= 1, 10.0, "the subscription")
    pub.publish(Int32(data=7))
    pair.wait_for(lambda: done == [7], 10.0, "the coroutine callback")


def test_shutdown_ends_the_spin(pair: _Pair) -> None:
    pair.start()
    time.sleep(0.2)
    t0 = time.monotonic()
    pair.context.try_shutdown()
    assert pair.ended.wait(2.0), "the spin did not end after the context shut down"
    assert time.monotonic() - t0 < 1.0
    assert pair.error is None


def test_node_process_answers_parameters_and_stops_on_sigint(ros_domain, node_procs,
                                                             tmp_path) -> None:
    """A real node process (the thruster driver) on the lean loop: its parameter service
    answers over DDS, and SIGINT ends it at once with exit status 0."""
    cfg = Path(__file__).resolve().parents[1] / "config" / "sim.yaml"
    proc = node_procs.start_node("thruster_driver", "bsr_thrusters.driver_node",
                                 params_files=[cfg])
    node_procs.wait_ready("thruster_driver", timeout=30)
    with rosproc.RosTestClient(ros_domain, node_procs) as client:
        cli = client.node.create_client(GetParameters, "/bsr/thruster_driver/get_parameters")
        client.wait_for(cli.service_is_ready, 15.0, "the driver's parameter service")
        fut = cli.call_async(GetParameters.Request(names=["driver.cmd_timeout_s"]))
        client.wait_for(fut.done, 10.0, "the parameter reply")
        assert fut.result().values[0].double_value == pytest.approx(0.25)
    t0 = time.monotonic()
    proc.popen.send_signal(signal.SIGINT)
    code = proc.popen.wait(timeout=5.0)
    assert code == 0
    assert time.monotonic() - t0 < 2.0


def test_loop_cpu_plan_alternates_and_can_be_switched_off(monkeypatch) -> None:
    from bsr_ros.procs import loop_cpu_plan

    names = ["simulator", "localization", "controller", "thruster_driver"]
    monkeypatch.delenv("BSR_PIN_CPUS", raising=False)
    assert loop_cpu_plan(names, [3, 1]) == {"simulator": "1", "localization": "3",
                                            "controller": "1", "thruster_driver": "3"}
    assert loop_cpu_plan(names, range(8)) == {n: str(i) for i, n in enumerate(names)}
    assert loop_cpu_plan(names, [0]) == {}
    monkeypatch.setenv("BSR_PIN_CPUS", "0")
    assert loop_cpu_plan(names, [0, 1]) == {}


def test_node_process_runs_on_the_cpus_it_is_given(ros_domain, node_procs) -> None:
    """BSR_CPUS pins every thread of a node process (rclpy's and DDS's included, which start
    after it is applied); a bad value is reported and the node still starts."""
    import os

    cpu = sorted(os.sched_getaffinity(0))[-1]
    cfg = Path(__file__).resolve().parents[1] / "config" / "sim.yaml"
    proc = node_procs.start_node("thruster_driver", "bsr_thrusters.driver_node",
                                 params_files=[cfg],
                                 env=dict(ros_domain, BSR_CPUS=str(cpu)))
    node_procs.wait_ready("thruster_driver", timeout=30)
    tids = os.listdir(f"/proc/{proc.pid}/task")
    assert len(tids) > 3  # rclpy and DDS threads
    for tid in tids:
        assert os.sched_getaffinity(int(tid)) == {cpu}, tid
    bad = node_procs.start_node("bad_cpus", "bsr_thrusters.driver_node", params_files=[cfg],
                                env=dict(ros_domain, BSR_CPUS="x"))
    deadline = time.monotonic() + 30
    while "not applied" not in bad.output() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert "BSR_CPUS='x' not applied" in bad.output()


def test_loop_rt_plan_rises_along_the_loop_and_refuses_bad_bases(monkeypatch) -> None:
    from bsr_ros.procs import loop_rt_plan

    names = ["simulator", "localization", "controller", "thruster_driver"]
    monkeypatch.delenv("BSR_RT_PRIORITY", raising=False)
    assert loop_rt_plan(names) == {"simulator": "10", "localization": "11",
                                   "controller": "12", "thruster_driver": "13"}
    monkeypatch.setenv("BSR_RT_PRIORITY", "95")  # 95..98, and 99 for the launcher's monitor
    assert loop_rt_plan(names)["thruster_driver"] == "98"
    monkeypatch.setenv("BSR_RT_PRIORITY", "off")
    assert loop_rt_plan(names) == {}
    monkeypatch.setenv("BSR_RT_PRIORITY", "96")
    with pytest.raises(ValueError, match=r"96\.\.100 \(the loop and the monitor's DDS"):
        loop_rt_plan(names)
    monkeypatch.setenv("BSR_RT_PRIORITY", "high")
    with pytest.raises(ValueError, match="BSR_RT_PRIORITY='high': not an integer"):
        loop_rt_plan(names)


def test_node_process_runs_under_the_fifo_priority_it_is_given(ros_domain, node_procs) -> None:
    """BSR_RT_PRIO puts every thread of a node process (rclpy's and DDS's included) under
    SCHED_FIFO at that priority, BSR_RT_PRIO_DDS its DDS threads only (Fast DDS's dds.*);
    a bad value is reported and the node still starts."""
    import os

    cfg = Path(__file__).resolve().parents[1] / "config" / "sim.yaml"
    proc = node_procs.start_node("thruster_driver", "bsr_thrusters.driver_node",
                                 params_files=[cfg], env=dict(ros_domain, BSR_RT_PRIO="12"))
    node_procs.wait_ready("thruster_driver", timeout=30)
    if "not applied" in proc.output():
        pytest.skip(f"SCHED_FIFO not permitted here: {proc.output().strip()[-200:]}")
    tids = os.listdir(f"/proc/{proc.pid}/task")
    assert len(tids) > 3  # rclpy and DDS threads
    for tid in tids:
        assert os.sched_getscheduler(int(tid)) == os.SCHED_FIFO, tid
        assert os.sched_getparam(int(tid)).sched_priority == 12, tid
    # an observer's: its DDS threads only (they take its messages as they come)
    obs = node_procs.start_node("observer_prio", "bsr_thrusters.driver_node",
                                params_files=[cfg], env=dict(ros_domain, BSR_RT_PRIO_DDS="13"))
    obs.wait_for_line(r"^thruster_driver: ready\s*$", 30)
    names = {}
    for tid in os.listdir(f"/proc/{obs.pid}/task"):
        with open(f"/proc/{obs.pid}/task/{tid}/comm") as fh:
            names[int(tid)] = fh.read().strip()
    dds = [t for t, n in names.items() if n.startswith("dds.")]
    assert len(dds) >= 3 and obs.pid not in dds, names
    for tid, name in names.items():
        want = os.SCHED_FIFO if tid in dds else os.SCHED_OTHER
        assert os.sched_getscheduler(tid) == want, (tid, name)
        if tid in dds:
            assert os.sched_getparam(tid).sched_priority == 13, (tid, name)
    bad = node_procs.start_node("bad_prio", "bsr_thrusters.driver_node", params_files=[cfg],
                                env=dict(ros_domain, BSR_RT_PRIO="0"))
    bad.wait_for_line(r"^thruster_driver: ready\s*$", 30)  # the same node, started anyway
    assert "BSR_RT_PRIO='0' (SCHED_FIFO) not applied" in bad.output()
    assert all(os.sched_getscheduler(int(t)) == os.SCHED_OTHER
               for t in os.listdir(f"/proc/{bad.pid}/task"))


def test_launcher_refuses_a_bad_rt_priority_base(ros_domain) -> None:
    import subprocess
    import sys

    res = subprocess.run([sys.executable, "-m", "bsr_ros.launcher", "sim", "--realtime",
                          "--duration", "1"], env=dict(ros_domain, BSR_RT_PRIORITY="99"),
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2
    assert "BSR_RT_PRIORITY=99" in res.stderr and "1..99" in res.stderr


def test_cpu_latency_request_is_held_and_dropped(tmp_path) -> None:
    """The PM QoS request reads back from the kernel while held (0 us) and is gone after
    close; a missing device or a bad value is refused with the reason."""
    import os
    import struct

    from bsr_ros.procs import CPU_LATENCY_DEVICE, CpuLatencyRequest

    missing = CpuLatencyRequest(0, device=str(tmp_path / "no_such_device"))
    assert not missing.active and "no_such_device" in missing.reason
    with pytest.raises(ValueError, match="latency_us"):
        CpuLatencyRequest(-5)
    if not os.access(CPU_LATENCY_DEVICE, os.R_OK | os.W_OK):
        pytest.skip(f"{CPU_LATENCY_DEVICE} not accessible here")

    def current() -> int:
        fd = os.open(CPU_LATENCY_DEVICE, os.O_RDONLY)
        try:
            return struct.unpack("i", os.read(fd, 4))[0]
        finally:
            os.close(fd)

    before = current()
    with CpuLatencyRequest(0) as req:
        assert req.active
        assert current() == 0
    assert current() == before


def test_spin_once_counts_what_it_served_so_queues_can_be_drained(ros_domain) -> None:  # noqa: ANN001
    # no thread: the test spins the lean node itself, as the launcher's batched monitor does
    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        node = rclpy.create_node("lean_counted", context=context)
        peer = rclpy.create_node("lean_counted_peer", context=context)
        got: list[tuple[str, int]] = []
        node.create_subscription(Int32, "count_a", lambda m: got.append(("a", m.data)), QOS)
        node.create_subscription(Int32, "count_b", lambda m: got.append(("b", m.data)), QOS)
        spinner = LeanSpinner(node, sigint=False)
        pub_a = peer.create_publisher(Int32, "count_a", QOS)
        pub_b = peer.create_publisher(Int32, "count_b", QOS)
        deadline = time.monotonic() + 10.0
        while pub_a.get_subscription_count() < 1 or pub_b.get_subscription_count() < 1:
            assert time.monotonic() < deadline, "the subscriptions were not matched in 10 s"
            spinner.spin_once(0.02)
        assert spinner.spin_once(0.0) == 0  # nothing queued: nothing served
        for i in range(6):
            pub_a.publish(Int32(data=i))
        for i in range(3):
            pub_b.publish(Int32(data=10 + i))
        deadline = time.monotonic() + 10.0
        first = 0
        while first == 0:  # the first delivery (one message per subscription per wake-up)
            assert time.monotonic() < deadline, "nothing arrived in 10 s"
            first = spinner.spin_once(0.05)
        assert first in (1, 2)
        served = [first]
        while len(got) < 9:
            assert time.monotonic() < deadline, f"only {got} arrived in 10 s"
            served.append(spinner.spin_once(0.05))
        while n := spinner.spin_once(0.0):  # drained: the next wake-up serves nothing
            served.append(n)
        assert sum(served) == 9
        assert [v for k, v in got if k == "a"] == list(range(6))
        assert [v for k, v in got if k == "b"] == [10, 11, 12]
        spinner.destroy()
    finally:
        context.try_shutdown()


def _sim_time_pair(cold_period_s: float) -> tuple:  # noqa: ANN001
    """A use_sim_time node on a LeanSpinner (no thread: the test spins it) and a peer that
    publishes /clock and 'lean_in'."""
    from rclpy.parameter import Parameter

    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node("lean_sim_time", context=context,
                             parameter_overrides=[Parameter("use_sim_time", value=True)])
    peer = rclpy.create_node("lean_sim_time_peer", context=context)
    spinner = LeanSpinner(node, sigint=False, cold_period_s=cold_period_s)
    return context, node, peer, spinner


def _clock_msg(seconds: int):  # noqa: ANN202
    from rosgraph_msgs.msg import Clock as ClockMsg

    msg = ClockMsg()
    msg.clock.sec = seconds
    return msg


def _matched(spinner: LeanSpinner, *pubs) -> None:  # noqa: ANN002
    deadline = time.monotonic() + 10.0
    spinner.spin_once(0.0)  # the first, full wait reads the node's entities
    while any(p.get_subscription_count() < 1 for p in pubs):
        assert time.monotonic() < deadline, "the subscriptions were not matched in 10 s"
        spinner.spin_once(0.02)


def test_clock_alone_does_not_wake_a_node_whose_timers_are_steady(ros_domain) -> None:  # noqa: ANN001
    """/clock is taken at the next wake-up, before the callbacks: a callback reads the time
    of the /clock published before its message, and /clock alone does not end a wait."""
    from rosgraph_msgs.msg import Clock as ClockMsg

    context, node, peer, spinner = _sim_time_pair(cold_period_s=60.0)  # every wait hot
    try:
        seen: list[int] = []
        steady = rclpy.clock.Clock(clock_type=rclpy.clock.ClockType.STEADY_TIME)
        node.create_timer(30.0, lambda: None, clock=steady)
        node.create_subscription(
            Int32, "lean_in", lambda m: seen.append(node.get_clock().now().nanoseconds), QOS)
        pub_clock = peer.create_publisher(ClockMsg, "/clock", QOS)
        pub_in = peer.create_publisher(Int32, "lean_in", QOS)
        _matched(spinner, pub_clock, pub_in)
        assert [s.topic_name for s in spinner.lazy_subscriptions] == ["/clock"]

        pub_clock.publish(_clock_msg(5))
        time.sleep(0.2)  # delivered by now (same host)
        t0 = time.monotonic()
        served = spinner.spin_once(0.5)
        waited = time.monotonic() - t0
        assert waited >= 0.45, f"/clock alone ended the wait after {waited:.3f} s"
        assert served == 1  # the /clock, taken after the wait
        assert node.get_clock().now().nanoseconds == 5_000_000_000

        for sec in (6, 7):  # two before the message: the newest counts
            pub_clock.publish(_clock_msg(sec))
        time.sleep(0.2)
        pub_in.publish(Int32(data=1))
        deadline = time.monotonic() + 10.0
        while not seen:
            assert time.monotonic() < deadline, "the message did not arrive in 10 s"
            spinner.spin_once(1.0)
        assert seen == [7_000_000_000]
        spinner.destroy()
    finally:
        context.try_shutdown()


def test_a_timer_on_sim_time_keeps_clock_in_the_wait(ros_domain) -> None:  # noqa: ANN001
    """With a timer on the ROS clock, /clock wakes the node and sim time fires the timer."""
    from rosgraph_msgs.msg import Clock as ClockMsg

    context, node, peer, spinner = _sim_time_pair(cold_period_s=60.0)
    try:
        fired: list[int] = []
        node.create_timer(1.0, lambda: fired.append(node.get_clock().now().nanoseconds))
        pub_clock = peer.create_publisher(ClockMsg, "/clock", QOS)
        _matched(spinner, pub_clock)
        assert spinner.lazy_subscriptions == ()
        deadline = time.monotonic() + 10.0
        sec = 1
        while not fired:  # sim time runs at ~20x: the timer fires within a few wake-ups
            assert time.monotonic() < deadline, "the sim-time timer did not fire in 10 s"
            pub_clock.publish(_clock_msg(sec))
            sec += 1
            t0 = time.monotonic()
            spinner.spin_once(2.0)
            assert time.monotonic() - t0 < 1.5, "/clock did not wake the node"
        assert fired[0] >= 1_000_000_000
        spinner.destroy()
    finally:
        context.try_shutdown()


def test_a_clock_subscription_of_the_node_itself_gets_every_message(ros_domain) -> None:  # noqa: ANN001
    """Only the time source's /clock subscription is taken lazily: one of the node's own on
    /clock (a recorder's, with a message-info callback) wakes the node for each message."""
    from rclpy.time_source import TimeSource
    from rosgraph_msgs.msg import Clock as ClockMsg

    context, node, peer, spinner = _sim_time_pair(cold_period_s=60.0)
    try:
        own: list[int] = []
        node.create_subscription(ClockMsg, "/clock", lambda m, info: own.append(m.clock.sec),
                                 QOS)
        pub_clock = peer.create_publisher(ClockMsg, "/clock", QOS)
        _matched(spinner, pub_clock)
        lazy = spinner.lazy_subscriptions
        assert len(lazy) == 1 and isinstance(lazy[0].callback.__self__, TimeSource)
        for sec in (5, 6, 7):
            pub_clock.publish(_clock_msg(sec))
        deadline = time.monotonic() + 10.0
        while len(own) < 3:
            assert time.monotonic() < deadline, f"only {own} arrived in 10 s"
            spinner.spin_once(1.0)
        assert own == [5, 6, 7]  # every one, in order
        assert node.get_clock().now().nanoseconds == 7_000_000_000
        spinner.destroy()
    finally:
        context.try_shutdown()
