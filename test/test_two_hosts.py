"""The suite split over two computers (``bsr-launch host`` / ``bsr-launch robot``).

The two computers are two network namespaces made by the test on this machine, joined by a
veth pair (the optical-fibre Ethernet link of the pool) with private addresses that exist only
inside those namespaces; every packet stays on that pair. The host namespace runs the
localization and the trajectory publisher, the robot namespace the simulator standing in for
the robot, the controller and the thruster driver (sim backend), in lockstep on the
simulator's ``/clock``. The reference for the tracking figures is ``bsr-launch sim``, the same
case on one machine; the link must not change them by more than 1.5x (lockstep makes them
equal in practice). The veth byte counters show that the traffic really crossed the link.

Also here: the deployment parameter file ``config/pool_robot.yaml`` against the parameters the
nodes declare, and the robot launcher on the serial backend against the MCU emulator.
"""

from __future__ import annotations

import contextlib
import importlib.util
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rclpy")

from bsr_ros.launch_hw import check_pool_robot_config, pool_robot_config  # noqa: E402
from bsr_ros.procs import DomainLease, ProcessGroup, ros_env  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
CASE = ("--trajectory", "pool_square", "--speed", "0.2")
#: Address pair of the test's veth link (inside the test's own namespaces only).
HOST_ADDR, ROBOT_ADDR = "10.213.0.1", "10.213.0.2"

pytestmark = pytest.mark.timeout(180)
HAVE_CAMERA_NODE = importlib.util.find_spec("bsr_localization.camera_node") is not None


# ----------------------------------------------------------------------------- namespaces
def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=10,
                          check=check)


def _netns_unavailable() -> str | None:
    """Why network namespaces cannot be made here, or None if they can."""
    if shutil.which("ip") is None:
        return "the 'ip' command (iproute2) is not installed"
    if os.geteuid() != 0:
        return "making network namespaces needs root"
    probe = f"bsr-probe-{uuid.uuid4().hex[:8]}"
    res = _ip("netns", "add", probe, check=False)
    if res.returncode != 0:
        return f"'ip netns add' is not permitted here: {res.stderr.strip()}"
    _ip("netns", "del", probe, check=False)
    return None


@dataclass
class Link:
    """Two namespaces joined by a veth pair."""

    host_ns: str
    robot_ns: str
    host_if: str
    robot_if: str

    def prefix(self, ns: str) -> list[str]:
        return ["ip", "netns", "exec", ns]

    def bytes_crossed(self) -> int:
        """Bytes the host end has sent plus received."""
        out = _ip("-n", self.host_ns, "-s", "-j", "link", "show", self.host_if).stdout
        st = json.loads(out)[0]["stats64"]
        return int(st["rx"]["bytes"]) + int(st["tx"]["bytes"])


@contextlib.contextmanager
def two_hosts() -> Iterator[Link]:
    """Make the two namespaces and the link; always delete them again."""
    reason = _netns_unavailable()
    if reason:
        pytest.skip(reason)
    tag = uuid.uuid4().hex[:6]
    link = Link(f"bsr-host-{tag}", f"bsr-robot-{tag}", f"bh{tag}", f"br{tag}")
    try:
        _ip("netns", "add", link.host_ns)
        _ip("netns", "add", link.robot_ns)
        _ip("link", "add", link.host_if, "netns", link.host_ns, "type", "veth",
            "peer", "name", link.robot_if, "netns", link.robot_ns)
        for ns, ifc, addr in ((link.host_ns, link.host_if, HOST_ADDR),
                              (link.robot_ns, link.robot_if, ROBOT_ADDR)):
            _ip("-n", ns, "addr", "add", f"{addr}/24", "dev", ifc)
            _ip("-n", ns, "link", "set", ifc, "up")
            _ip("-n", ns, "link", "set", "lo", "up")
            # DDS discovery sends to 239.255.0.1: without a route for it the sends fail, and
            # then even unicast static peers are not discovered (measured with Fast DDS 2.14)
            _ip("-n", ns, "route", "add", "224.0.0.0/4", "dev", ifc)
        yield link
    finally:
        for ns in (link.host_ns, link.robot_ns):
            _ip("netns", "del", ns, check=False)  # deleting a namespace deletes its veth end


# ----------------------------------------------------------------------------- helpers
def _launcher(what: str, *args: str) -> list[str]:
    return [sys.executable, "-m", "bsr_ros.launch_hw", what, *args]


def _last_json(text: str) -> dict:
    return json.loads(text.strip().splitlines()[-1])["runs"][0]


@pytest.fixture(scope="module")
def single_machine_run(tmp_path_factory) -> dict:
    """``bsr-launch sim`` on the same case, on one machine (the reference figures)."""
    logs = tmp_path_factory.mktemp("sim-logs")
    with DomainLease() as domain_id:
        res = subprocess.run(
            [sys.executable, "-m", "bsr_ros.launcher", "sim", *CASE, "--json",
             "--log-dir", str(logs)], env=ros_env(domain_id), capture_output=True, text=True,
            timeout=240, cwd=REPO)
    assert res.returncode == 0, res.stderr[-3000:]
    return _last_json(res.stdout)


def _split_run(link: Link, tmp_path: Path, discovery: str) -> tuple[dict, int, str]:
    """Host and robot launchers in their namespaces; returns the robot's run, the host
    launcher's exit status and the host launcher's output."""
    with DomainLease() as domain_id:
        env = ros_env(domain_id)
        env.pop("ROS_AUTOMATIC_DISCOVERY_RANGE")  # the launchers decide, as on the robot
        # UDP only, as between two computers (measured: Fast DDS 2.14 does not use its
        # shared-memory transport across the namespaces anyway, the bytes cross the veth)
        env["FASTDDS_BUILTIN_TRANSPORTS"] = "UDPv4"
        host_args = ["--sim-robot", *CASE, "--log-dir", str(tmp_path / "host")]
        robot_args = ["--sim-robot", *CASE, "--json", "--wait-host", "60",
                      "--log-dir", str(tmp_path / "robot")]
        if discovery == "static_peers":
            host_args += ["--peer", ROBOT_ADDR]
            robot_args += ["--peer", HOST_ADDR]
        else:
            env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SUBNET"
        group = ProcessGroup(tmp_path / "launchers", env=env, cwd=REPO)
        try:
            host = group.start("host", link.prefix(link.host_ns) + _launcher("host", *host_args))
            host.wait_for_line(r"host: .* up", timeout=60)
            robot = group.start("robot",
                                link.prefix(link.robot_ns) + _launcher("robot", *robot_args))
            rc = robot.wait(timeout=150)
            assert rc == 0, robot.tail(40)
            assert host.returncode is None, host.tail(40)  # still supervising its nodes
            host_rc = host.stop(sigint_timeout=15)
        finally:
            codes = group.stop_all()
            print(f"launchers: {codes}")
        return _last_json(group["robot"].output()), host_rc, host.output()


# ----------------------------------------------------------------------------- tests
@pytest.mark.parametrize("discovery", ["static_peers", "subnet"])
def test_closed_loop_split_over_two_hosts_tracks_like_one_machine(single_machine_run,
                                                                  tmp_path, discovery):
    with two_hosts() as link:
        t0 = time.monotonic()
        before = link.bytes_crossed()
        run, host_rc, host_out = _split_run(link, tmp_path, discovery)
        crossed = link.bytes_crossed() - before
        wall = time.monotonic() - t0
    ref = single_machine_run
    mse, mse_1 = np.array(run["mse"]), np.array(ref["mse"])
    print(f"{discovery}: two hosts mse {mse.tolist()} vs one machine {mse_1.tolist()}; "
          f"{crossed / 1e6:.1f} MB over the link in {wall:.1f} s wall; "
          f"sim/wall {run['timing']['sim_per_wall']:.2f} (one machine "
          f"{ref['timing']['sim_per_wall']:.2f})")
    assert np.all(mse <= 1.5 * mse_1), (mse, mse_1)
    assert run["duration_s"] == pytest.approx(40.0, abs=0.06)
    assert run["solver_status"].get("solved", 0) >= 0.99 * 800
    assert run["limit_violations"] == 0 and run["inside_pool"]
    assert run["camera_fix"]["rate"] >= 0.99
    # every camera image (740 x 500 mono8, 20 per sim second) went from the simulator to the
    # localization over the link
    assert crossed >= 800 * 740 * 500, crossed
    assert host_rc == 0, host_out[-2000:]
    expect = f"static peers: {ROBOT_ADDR}" if discovery == "static_peers" else "discovery SUBNET"
    assert expect in host_out


def test_localhost_discovery_without_peers_does_not_cross_the_link(tmp_path):
    """The single-machine default (LOCALHOST) keeps a robot from finding a host on another
    computer: the robot launcher gives up naming the missing host topics."""
    with two_hosts() as link, DomainLease() as domain_id:
        env = ros_env(domain_id)  # ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST, no peers
        group = ProcessGroup(tmp_path / "launchers", env=env, cwd=REPO)
        try:
            host = group.start("host", link.prefix(link.host_ns) + _launcher(
                "host", "--sim-robot", *CASE, "--log-dir", str(tmp_path / "host")))
            host.wait_for_line(r"host: .* up", timeout=60)
            robot = group.start("robot", link.prefix(link.robot_ns) + _launcher(
                "robot", "--sim-robot", *CASE, "--wait-host", "5",
                "--log-dir", str(tmp_path / "robot")))
            assert robot.wait(timeout=90) == 1
        finally:
            group.stop_all()
    out = group["robot"].output()
    assert "the host's nodes were not found" in out and "reference/trajectory" in out, out
    assert "discovery is LOCALHOST with no ROS_STATIC_PEERS" in out


def test_pool_robot_config_declares_exactly_the_nodes_parameters(tmp_path):
    path = REPO / "config" / "pool_robot.yaml"
    assert check_pool_robot_config(path) == []
    # and the generator's own output passes the same check
    gen = tmp_path / "generated.yaml"
    gen.write_text(pool_robot_config())
    assert check_pool_robot_config(gen) == []
    text = path.read_text()
    assert re.search(r"^\s+backend: serial$", text, re.M)
    assert re.search(r"^\s+pool_walls: true$", text, re.M)
    assert '"/**/simulator"' not in text
    assert ('"/**/camera"' in text) == HAVE_CAMERA_NODE


def test_pool_robot_config_check_names_what_is_wrong(tmp_path):
    bad = pool_robot_config().replace("      fu_max: 3.0", "      fu_maxx: 3.0").replace(
        "backend: serial", "backend: can")
    path = tmp_path / "bad.yaml"
    path.write_text(bad)
    problems = check_pool_robot_config(path)
    text = "\n".join(problems)
    assert "'limits.fu_max' is missing" in text
    assert "'limits.fu_maxx' is not declared" in text
    assert "driver.backend" in text


def test_robot_launcher_on_the_serial_backend_feeds_the_mcu_and_stops_on_sigint(tmp_path):
    from bsr_thrusters.emulator import McuEmulator

    emu = McuEmulator(link_path=tmp_path / "ttyBSR")
    emu.start()
    try:
        with DomainLease() as domain_id:
            group = ProcessGroup(tmp_path / "launchers", env=ros_env(domain_id), cwd=REPO)
            try:
                robot = group.start("robot", _launcher(
                    "robot", "--serial-port", str(tmp_path / "ttyBSR"),
                    "--log-dir", str(tmp_path / "robot")))
                robot.wait_for_line(r"robot: thruster_driver, controller up \(serial", 60)
                # no odometry: the driver keeps the firmware fed with neutral, disarmed
                assert emu.wait_for(lambda e: e.counters.good >= 10, timeout=10)
                good = emu.counters.good
                assert emu.pulses_us == (1500,) * 4 and not emu.watchdog_tripped
                # fed every 20 ms (driver.watchdog_period_s), so the firmware's 150 ms
                # watchdog never trips
                assert not emu.wait_for(lambda e: e.watchdog_trips > 0, timeout=0.5)
                assert emu.counters.good - good >= 15
                os.kill(robot.pid, signal.SIGINT)
                assert robot.wait(timeout=20) == 0
            finally:
                group.stop_all()
    finally:
        emu.stop()
    out = group["robot"].output()
    assert "robot: stopping" in out
    logs = (tmp_path / "robot" / "thruster_driver.log").read_text()
    assert "backend serial" in logs


def test_host_launcher_names_the_node_that_died(tmp_path):
    """The camera of config/pool_robot.yaml (/dev/video0) is not on a test machine: the camera
    node exits, the launcher stops the others and says which one died."""
    if not HAVE_CAMERA_NODE:
        pytest.skip("bsr_localization.camera_node is not in this build")
    if Path("/dev/video0").exists():
        pytest.skip("this machine has a /dev/video0")
    with DomainLease() as domain_id:
        res = subprocess.run(_launcher("host", "--log-dir", str(tmp_path / "host")),
                             env=ros_env(domain_id), capture_output=True, text=True,
                             timeout=90, cwd=REPO)
    assert res.returncode == 1, res.stderr
    assert "process 'camera' exited with status 2" in res.stderr, res.stderr
    assert "camera.device" in res.stderr


def test_launchers_refuse_bad_input_with_one_line(tmp_path):
    cases = [
        (("robot", "--duration", "5"), "--duration needs --sim-robot"),
        (("robot", "--sim-robot", "--serial-port", "/dev/null"), "--serial-port does not go"),
        (("host", "--peer", "a;b"), "--peer must be one address"),
        (("host", "--config", str(tmp_path / "missing.yaml")), "does not exist"),
        (("robot", "--sim-robot", "--trajectory", "paper_line", "--drag", "fossen"),
         "infeasible"),
    ]
    for args, text in cases:
        res = subprocess.run(_launcher(*args), capture_output=True, text=True, timeout=60,
                             cwd=REPO)
        assert res.returncode == 2, (args, res.stderr)
        assert text in res.stderr, (args, res.stderr)
