"""Benchmark: the floor of a ring of rclpy processes on this machine (no robot code at all).

The lockstep graph is a ring of five node processes (simulator -> localization -> controller
-> driver -> simulator) plus the launcher's monitor. This script measures what the same ring
costs with callbacks that do nothing but republish: process 0 publishes a stamped message,
each relay republishes it to the next, and process 0 sends the next one as soon as the previous
one is back (as the lockstep simulator does). Optionally the first hop carries a payload of the
camera image's size (740 x 500 mono8).

Two ways of spinning: ``--spinner lean`` (the default) is how the suite's nodes run, a
:class:`bsr_ros.spin.LeanSpinner` on serialized messages (no message objects, no conversion);
``--spinner executor`` is plain ``rclpy.spin_once`` on message objects, as a node written
without those measures would run.

It prints rounds per second, the per-hop latency, and the lockstep speed-up the ring alone
would allow at the controller's 50 ms step: an upper bound for ``bench/graph.py``, whose nodes
also render, detect, filter, solve the MPC and allocate.

Usage: python bench/rclpy_floor.py [--hops 5] [--rounds 600] [--image] [--spinner lean|executor]
"""

from __future__ import annotations

import argparse
import os
import platform
import signal
import subprocess
import sys
import time

import numpy as np

from bsr_ros.procs import DomainLease, ros_env, single_thread_math_env

IMAGE_BYTES = 740 * 500
STEP_S = 0.05


def _qos():  # noqa: ANN202 - rclpy type, imported lazily
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    return QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE)


class _Spin:
    """``spin_once(node, timeout)`` of the chosen kind, for one node."""

    def __init__(self, node, lean: bool) -> None:  # noqa: ANN001 - rclpy type
        import rclpy

        from bsr_ros.spin import LeanSpinner

        self._spinner = LeanSpinner(node) if lean else None
        self._node = node
        self._rclpy = rclpy

    def __call__(self, timeout_sec: float) -> None:
        if self._spinner is not None:
            self._spinner.spin_once(timeout_sec)
        else:
            self._rclpy.spin_once(self._node, timeout_sec=timeout_sec)


def _relay(i: int, hops: int, image: bool, seconds: float, lean: bool) -> None:
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import Image

    rclpy.init()
    node = rclpy.create_node(f"relay_{i}")
    pub = node.create_publisher(Image, f"ring_{(i + 1) % hops}", _qos())
    small = serialize_message(Image())

    def forward(msg) -> None:  # noqa: ANN001 - an Image, or its serialized bytes (lean)
        if i == 1 and image:  # only the first hop carries the payload
            if lean:
                msg = small
            else:
                msg.data = []
        pub.publish(msg)

    node.create_subscription(Image, f"ring_{i}", forward, _qos(), raw=lean)
    spin = _Spin(node, lean)
    deadline = time.monotonic() + seconds
    try:
        while time.monotonic() < deadline and rclpy.ok():
            spin(0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        return
    rclpy.try_shutdown()


def _origin(hops: int, rounds: int, image: bool, seconds: float, lean: bool) -> np.ndarray:
    import rclpy
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import Image

    rclpy.init()
    node = rclpy.create_node("relay_origin")
    pub = node.create_publisher(Image, "ring_1" if hops > 1 else "ring_0", _qos())
    back: list[int] = []
    node.create_subscription(Image, "ring_0", lambda m: back.append(time.perf_counter_ns()),
                             _qos(), raw=lean)
    spin = _Spin(node, lean)
    deadline = time.monotonic() + 30.0
    while pub.get_subscription_count() < 1 or node.count_publishers("ring_0") < 1:
        if time.monotonic() > deadline:
            raise SystemExit("bench/rclpy_floor.py: the ring did not connect within 30 s")
        spin(0.05)
    payload = bytes(IMAGE_BYTES) if image else b""
    # the origin's own links are matched, the relays' links to each other may not be yet (a
    # message sent before is lost: volatile QoS): probe until one comes all the way round,
    # then let stragglers drain
    probe = Image()
    while not back:
        if time.monotonic() > deadline:
            raise SystemExit("bench/rclpy_floor.py: no message came round the ring within 30 s")
        pub.publish(probe)
        for _ in range(4):
            spin(0.05)
    drain = time.monotonic() + 0.5
    while time.monotonic() < drain:
        spin(0.05)
    back.clear()
    rtt = []
    end = time.monotonic() + seconds
    for k in range(rounds + 20):
        msg = Image()
        msg.header.stamp.sec = k
        msg.height, msg.width, msg.step, msg.encoding = 1, len(payload), len(payload), "mono8"
        msg.data = payload
        if lean:  # serialized before the clock starts, as the nodes publish
            msg = serialize_message(msg)
        n0 = len(back)
        t0 = time.perf_counter_ns()
        pub.publish(msg)
        lost_at = time.monotonic() + 2.0
        while len(back) == n0:
            if time.monotonic() > min(lost_at, end):
                raise SystemExit(f"bench/rclpy_floor.py: round {k} did not come back")
            spin(0.01)
        if k >= 20:  # warm-up rounds
            rtt.append((back[-1] - t0) * 1e-6)
    rclpy.shutdown()
    return np.array(rtt)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hops", type=int, default=5, help="processes in the ring (default 5)")
    ap.add_argument("--rounds", type=int, default=600)
    ap.add_argument("--image", action="store_true", help="first hop carries 370 kB")
    ap.add_argument("--spinner", choices=("lean", "executor"), default="lean",
                    help="LeanSpinner on serialized messages (the nodes' way, default) or "
                         "rclpy.spin_once on message objects")
    ap.add_argument("--role", type=int, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    seconds = 120.0
    if args.role is not None:
        _relay(args.role, args.hops, args.image, seconds, args.spinner == "lean")
        return
    with DomainLease() as domain:
        env = dict(ros_env(domain), **single_thread_math_env())
        os.environ.update(env)
        extra = (["--image"] if args.image else []) + ["--spinner", args.spinner]
        relays = [subprocess.Popen([sys.executable, __file__, "--role", str(i), "--hops",
                                    str(args.hops), *extra], env=env)
                  for i in range(1, args.hops)]
        try:
            rtt = _origin(args.hops, args.rounds, args.image, seconds, args.spinner == "lean")
        finally:
            for p in relays:
                p.send_signal(signal.SIGINT)
            for p in relays:
                try:
                    p.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    p.kill()
    per_s = 1e3 / np.mean(rtt)
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python "
          f"{platform.python_version()}; ring of {args.hops} rclpy processes, "
          f"first hop {'370 kB' if args.image else 'empty'}, {rtt.size} rounds, "
          f"spinner {args.spinner}")
    print(f"{'quantity':<40}{'value':>10}")
    print(f"{'round trip median [ms]':<40}{np.median(rtt):>10.3f}")
    print(f"{'round trip p99 [ms]':<40}{np.percentile(rtt, 99):>10.3f}")
    print(f"{'per hop, median [ms]':<40}{np.median(rtt) / args.hops:>10.3f}")
    print(f"{'rounds per second':<40}{per_s:>10.1f}")
    print(f"{'lockstep bound at a 50 ms step [x]':<40}{per_s * STEP_S:>10.2f}")


if __name__ == "__main__":
    main()
