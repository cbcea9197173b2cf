"""pytest helpers for topic-level tests: nodes as real processes, a test client over DDS.

Usage in a test module (``test/`` is on ``sys.path`` under pytest's default import mode)::

    import rosproc

    RosTestClient = rosproc.RosTestClient
    ros_domain = rosproc.ros_domain  # fixtures, found by pytest in the module namespace
    node_procs = rosproc.node_procs

    def test_something(ros_domain, node_procs, tmp_path):
        node_procs.start_node("simulator", "bsr_sim.sim_node", params_files=[cfg])
        node_procs.wait_ready("simulator", timeout=20)
        with RosTestClient(ros_domain, procs=node_procs) as client:
            imu = client.subscribe("imu/data", Imu)
            client.wait_for(lambda: len(imu) >= 5, timeout=10, what="5 IMU messages")

``ros_domain`` leases a ``ROS_DOMAIN_ID`` nobody else on the machine uses (a file lock, see
:class:`bsr_ros.procs.DomainLease`), sets it and ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` in
this process's environment (for the client) and returns the environment for the node
processes. ``node_procs`` is a :class:`bsr_ros.procs.ProcessGroup` whose processes are stopped
after the test, with their logs printed (pytest shows them when the test fails).
:class:`RosTestClient` runs a node in its own rclpy ``Context``; every wait has a deadline and
fails the test loudly, naming what it waited for and the state of the node processes.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator, Mapping
from typing import Any

import pytest

from bsr_ros.procs import DomainLease, ProcessDiedError, ProcessGroup, ros_env

__all__ = ["RosTestClient", "StallWatch", "node_procs", "ros_domain"]


@pytest.fixture
def ros_domain(monkeypatch: pytest.MonkeyPatch) -> Iterator[dict[str, str]]:
    """A leased, isolated ROS domain: returns the environment for node processes."""
    with DomainLease() as domain_id:
        env = ros_env(domain_id)
        for key in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE"):
            monkeypatch.setenv(key, env[key])
        for key in ("ROS_LOCALHOST_ONLY", "ROS_STATIC_PEERS"):
            monkeypatch.delenv(key, raising=False)
        yield env


@pytest.fixture
def node_procs(ros_domain: dict[str, str], tmp_path: Any) -> Iterator[ProcessGroup]:
    """Node processes on the test's domain, stopped (SIGINT, then harder) after the test."""
    group = ProcessGroup(tmp_path / "logs", env=ros_domain)
    try:
        yield group
    finally:
        codes = group.stop_all()
        print(f"node processes (domain {ros_domain['ROS_DOMAIN_ID']}): {codes}")
        print(group.report())
        for name, proc in group.procs.items():
            print(f"----- {name} log -----\n{proc.tail(60)}")


class StallWatch:
    """Detects the machine not running this process: a thread that sleeps ``tick_s`` in a loop
    and records every wake-up that came more than ``gap_s`` late.

    A test with a tight wall-clock bound (tens of milliseconds) uses it to tell a failure of
    the nodes from the machine freezing while it measured (seen here: whole-machine stalls of
    0.3 to 1 s, every process at once); it may then repeat the measurement, and says so.
    """

    def __init__(self, tick_s: float = 0.005, gap_s: float = 0.08) -> None:
        self.tick_s, self.gap_s = tick_s, gap_s
        self.gaps: list[tuple[float, float]] = []  # (monotonic before, after)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        last = time.monotonic()
        while not self._stop.wait(self.tick_s):
            now = time.monotonic()
            if now - last > self.tick_s + self.gap_s:
                self.gaps.append((last, now))
            last = now

    #: A stall this long [s] spoils a measurement ...
    SPOILS_S = 0.1
    #: ... when it overlaps the measured interval or this long [s] before it.
    LEAD_S = 0.3

    def worst_in(self, t0: float, t1: float) -> float:
        """Longest recorded stall overlapping ``[t0, t1]`` (monotonic) [s]; 0 if none."""
        return max((b - a for a, b in self.gaps if a <= t1 and b >= t0), default=0.0)

    def spoiled(self, t0: float, t1: float) -> float:
        """The stall [s] that spoils a measurement of ``[t0, t1]`` (monotonic): the longest one
        of at least ``SPOILS_S`` overlapping it or the ``LEAD_S`` before it; 0 if none."""
        worst = self.worst_in(t0 - self.LEAD_S, t1)
        return worst if worst >= self.SPOILS_S else 0.0

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)


class RosTestClient:
    """A test-side ROS node in its own ``Context``, spun only inside bounded waits.

    Parameters
    ----------
    env : mapping
        Environment with ``ROS_DOMAIN_ID`` (the ``ros_domain`` fixture).
    procs : ProcessGroup, optional
        Node processes to watch: a wait fails at once, with the log, if one of them dies.
    name, namespace : str
        Client node name and namespace (default ``/bsr``, so relative topics match the nodes).
    """

    def __init__(self, env: Mapping[str, str], procs: ProcessGroup | None = None,
                 name: str = "bsr_test_client", namespace: str = "/bsr") -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node

        self.procs = procs
        self.context = Context()
        rclpy.init(context=self.context, domain_id=int(env["ROS_DOMAIN_ID"]))
        self.node = Node(name, namespace=namespace, context=self.context,
                         start_parameter_services=False)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._closed = False

    # ------------------------------------------------------------------ lifecycle
    def close(self) -> None:
        """Destroy the node and shut the context down (idempotent)."""
        import rclpy

        if self._closed:
            return
        self._closed = True
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)

    def __enter__(self) -> RosTestClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ endpoints
    def subscribe(self, topic: str, msg_type: type, qos: Any = None,
                  callback: Callable[[Any], None] | None = None) -> list[Any]:
        """Subscribe ``topic``; returns the list that collects every received message.

        ``callback`` (optional) is called with each message after it is appended.
        ``qos`` defaults to :func:`bsr_ros.qos.sensor_qos`.
        """
        from bsr_ros.qos import sensor_qos

        box: list[Any] = []

        def on_msg(msg: Any) -> None:
            box.append(msg)
            if callback is not None:
                callback(msg)

        self.node.create_subscription(msg_type, topic, on_msg,
                                      qos if qos is not None else sensor_qos())
        return box

    def publisher(self, topic: str, msg_type: type, qos: Any = None) -> Any:
        """A publisher on ``topic`` (``qos`` default :func:`bsr_ros.qos.command_qos`)."""
        from bsr_ros.qos import command_qos

        return self.node.create_publisher(msg_type, topic,
                                          qos if qos is not None else command_qos())

    # ------------------------------------------------------------------ waiting
    def _fail(self, text: str) -> None:
        extra = ""
        if self.procs is not None:
            extra = "\n" + self.procs.report()
            for name, proc in self.procs.procs.items():
                extra += f"\n----- {name} (last lines) -----\n{proc.tail(15)}"
        pytest.fail(text + extra, pytrace=False)

    def _check_procs(self, what: str) -> None:
        if self.procs is None:
            return
        try:
            self.procs.check_alive()
        except ProcessDiedError as exc:
            self._fail(f"while waiting for {what}: {exc}")

    def wait_for(self, predicate: Callable[[], Any], timeout: float, what: str = "condition",
                 check_procs: bool = True) -> Any:
        """Spin until ``predicate()`` is truthy; return its value.

        Fails the test (``pytest.fail``) after ``timeout`` [s] of wall time, or as soon as a
        watched node process has died (unless ``check_procs`` is false).
        """
        deadline = time.monotonic() + timeout
        while True:
            value = predicate()
            if value:
                return value
            if check_procs:
                self._check_procs(what)
            now = time.monotonic()
            if now >= deadline:
                self._fail(f"timed out after {timeout:.1f} s waiting for {what}")
            self.executor.spin_once(timeout_sec=min(0.05, max(0.0, deadline - now)))

    def spin_for(self, duration: float, check_procs: bool = True) -> None:
        """Process callbacks for ``duration`` [s] of wall time (a bounded observation window,
        e.g. to count messages or to see that none arrive)."""
        deadline = time.monotonic() + duration
        while (now := time.monotonic()) < deadline:
            if check_procs:
                self._check_procs(f"the end of a {duration:.1f} s observation window")
            self.executor.spin_once(timeout_sec=min(0.05, deadline - now))

    def wait_for_subscribers(self, publisher: Any, count: int = 1, timeout: float = 10.0) -> None:
        """Wait until ``publisher`` is matched with ``count`` subscriptions."""
        self.wait_for(lambda: publisher.get_subscription_count() >= count, timeout,
                      what=f"{count} subscriber(s) on '{publisher.topic_name}'")

    def wait_for_publishers(self, topic: str, count: int = 1, timeout: float = 10.0) -> None:
        """Wait until ``topic`` (relative to the client's namespace) has ``count`` publishers."""
        ns = self.node.get_namespace().rstrip("/")
        full = topic if topic.startswith("/") else f"{ns}/{topic}"
        self.wait_for(lambda: self.node.count_publishers(full) >= count, timeout,
                      what=f"{count} publisher(s) on '{full}'")
