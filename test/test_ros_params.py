"""bsr_ros plumbing: parameter declaration and refusal, node main exit codes, conversions,
QoS profiles and the process helpers."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from bsr_model.config import ConfigError, Param
from bsr_model.params import MODEL_PARAMS
from bsr_ros import convert
from bsr_ros.params import check_params_files, params_files_from_args
from bsr_ros.procs import (
    DomainLease,
    ProcessDiedError,
    ProcessGroup,
    describe_exit,
    node_command,
    ros_env,
)

SPECS = (
    Param("demo.gain", 1.5, "a gain [1]", lo=0.0, hi=10.0),
    Param("demo.count", 3, "a count", kind="int", lo=1, hi=9),
    Param("demo.name", "a", "a choice", kind="str", choices=("a", "b")),
    Param("demo.vec", [0.0, 0.0], "a vector [m]", kind="float_list", length=2, lo=-1, hi=1),
    Param("demo.flag", False, "a switch", kind="bool"),
)


def write(tmp_path: Path, doc: dict, name: str = "p.yaml") -> Path:
    path = tmp_path / name
    path.write_text(yaml.safe_dump(doc))
    return path


# ---------------------------------------------------------------------------- rclpy, in-process
@pytest.fixture
def rcl_context(monkeypatch):
    rclpy = pytest.importorskip("rclpy")
    from rclpy.context import Context

    with DomainLease() as did:
        monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
        monkeypatch.delenv("ROS_LOCALHOST_ONLY", raising=False)
        ctx = Context()
        rclpy.init(context=ctx, domain_id=did)
        try:
            yield ctx
        finally:
            rclpy.try_shutdown(context=ctx)


def make_node(ctx, params_file: Path | None = None, auto: bool = False, overrides=None):
    from rclpy.node import Node

    cli = ["--ros-args", "--params-file", str(params_file)] if params_file else []
    return Node("demo_node", namespace="/bsr", context=ctx, cli_args=cli,
                automatically_declare_parameters_from_overrides=auto,
                parameter_overrides=overrides or [], start_parameter_services=False)


def declare(node, specs=SPECS, params_file: Path | None = None, **kw):
    from bsr_ros.params import declare_and_validate

    argv = ["x", "--ros-args", "--params-file", str(params_file)] if params_file else []
    return declare_and_validate(node, specs, argv=argv, **kw)


@pytest.mark.parametrize("auto", [False, True], ids=["plain", "auto_declare"])
def test_declares_validated_values_with_descriptors(rcl_context, tmp_path, auto):
    from rcl_interfaces.msg import ParameterType

    f = write(tmp_path, {
        "/**": {"ros__parameters": {"model": {"b2": 5}, "use_sim_time": False}},
        "/**/demo_node": {"ros__parameters": {"demo": {"gain": 2, "vec": [0.5, -0.5],
                                                       "name": "b"}}},
    })
    node = make_node(rcl_context, f, auto=auto)
    try:
        values = declare(node, SPECS + MODEL_PARAMS, f)
        assert values["demo.gain"] == 2.0 and isinstance(values["demo.gain"], float)
        assert values["demo.vec"] == (0.5, -0.5)
        assert values["demo.count"] == 3 and values["demo.name"] == "b"
        assert values["model.b2"] == 5.0 and values["model.b1"] == 0.4212
        # the integer written for a float parameter is declared as a double
        assert node.get_parameter("demo.gain").type_.value == ParameterType.PARAMETER_DOUBLE
        d = node.describe_parameter("demo.gain")
        assert d.read_only and "a gain" in d.description
        assert d.floating_point_range[0].from_value == 0.0
        assert d.floating_point_range[0].to_value == 10.0
        di = node.describe_parameter("demo.count")
        assert (di.integer_range[0].from_value, di.integer_range[0].to_value) == (1, 9)
        assert "a, b" in node.describe_parameter("demo.name").additional_constraints
    finally:
        node.destroy_node()


def test_shared_keys_are_tolerated_but_unknown_ones_named(rcl_context, tmp_path):
    good = write(tmp_path, {"/**": {"ros__parameters": {
        "model": {"b2": 5.0}, "thrusters": {"x_m": [0.0, 0.0, 0.0, 0.0]}}}})
    node = make_node(rcl_context, good)
    try:
        assert declare(node, SPECS, good)["demo.gain"] == 1.5  # no model specs: ignored
    finally:
        node.destroy_node()
    for doc, key in [
        ({"/**": {"ros__parameters": {"model": {"b9": 1.0}}}}, "model.b9"),
        ({"/bsr/demo_node": {"ros__parameters": {"demo": {"gian": 1.0}}}}, "demo.gian"),
    ]:
        f = write(tmp_path, doc, name=f"{key}.yaml")
        node = make_node(rcl_context, f)
        try:
            with pytest.raises(ConfigError, match=f"unknown parameter '{key}'"):
                declare(node, SPECS, f)
        finally:
            node.destroy_node()


@pytest.mark.parametrize(("value", "match"), [
    ({"demo": {"gain": "high"}}, "'demo.gain' must be a number"),
    ({"demo": {"gain": 11.0}}, "'demo.gain' = 11.0 is above its maximum"),
    ({"demo": {"count": 2.5}}, "'demo.count' must be an integer"),
    ({"demo": {"name": "c"}}, "'demo.name' must be one of"),
    ({"demo": {"vec": [0.0, 0.0, 0.0]}}, "'demo.vec' must have 2 elements"),
    ({"demo": {"vec": [0.0, 2.0]}}, "'demo.vec' = 2.0 is above"),
    ({"demo": {"flag": 1}}, "'demo.flag' must be true/false"),
])
def test_bad_values_are_refused_by_name(rcl_context, tmp_path, value, match):
    f = write(tmp_path, {"/**/demo_node": {"ros__parameters": value}})
    node = make_node(rcl_context, f)
    try:
        with pytest.raises(ConfigError, match=match):
            declare(node, SPECS, f)
    finally:
        node.destroy_node()


def test_missing_required_and_constructor_overrides(rcl_context):
    from rclpy.parameter import Parameter

    req = (Param("demo.port", None, "serial port", kind="str"),)
    node = make_node(rcl_context)
    try:
        with pytest.raises(ConfigError, match="missing parameter 'demo.port'"):
            declare(node, req)
    finally:
        node.destroy_node()
    node = make_node(rcl_context, overrides=[Parameter("demo.port", value="/dev/ttyX"),
                                             Parameter("use_sim_time", value=True)])
    try:
        assert declare(node, req)["demo.port"] == "/dev/ttyX"
        assert node.get_parameter("use_sim_time").value is True
    finally:
        node.destroy_node()


def test_bare_section_is_refused_outside_the_root_namespace(tmp_path):
    f = write(tmp_path, {"demo_node": {"ros__parameters": {"demo": {"gain": 2.0}}}})
    with pytest.raises(ConfigError, match=r"'/\*\*/demo_node:' or '/bsr/demo_node:'"):
        check_params_files([f], "demo_node", "/bsr")
    check_params_files([f], "demo_node", "/")  # root namespace: rcl applies it
    check_params_files([f], "other_node", "/bsr")
    argv = ["prog", "--ros-args", "--params-file", "a.yaml", "-r", "__ns:=/x", "--",
            "--params-file", "not_ros.yaml", "--ros-args", "--params-file", "b.yaml"]
    assert params_files_from_args(argv) == ["a.yaml", "b.yaml"]


# ---------------------------------------------------------------------------- node_main
NODE_SCRIPT = textwrap.dedent("""
    import sys
    from rclpy.node import Node
    from bsr_model.config import ConfigError
    from bsr_ros.node_main import NodeExit, run

    MODE = sys.argv[1]

    class Demo(Node):
        NODE_NAME = "demo_node"

        def __init__(self):
            super().__init__("demo_node")
            if MODE == "config":
                raise ConfigError("parameter 'demo.gain' = 11.0 is above its maximum 10.0")
            if MODE == "crash":
                raise RuntimeError("no serial port\\nsecond line")
            self.create_timer(0.05, self.tick)
            self.n = 0

        def tick(self):
            self.n += 1
            if MODE == "finish" and self.n == 3:
                raise NodeExit(0, "finished after 3 ticks")
            if MODE == "fail" and self.n == 3:
                raise NodeExit(1, "model divergence at t = 0.15 s")

    run(Demo, sys.argv)
""")


def run_script(tmp_path, mode: str, env) -> subprocess.CompletedProcess:
    script = tmp_path / "demo_node.py"
    script.write_text(NODE_SCRIPT)
    return subprocess.run([sys.executable, str(script), mode], env=env,
                          capture_output=True, text=True, timeout=60)


@pytest.fixture
def domain_env():
    pytest.importorskip("rclpy")
    with DomainLease() as did:
        yield ros_env(did)


@pytest.mark.parametrize(("mode", "code", "stream", "line"), [
    ("config", 2, "stderr", "demo_node: parameter 'demo.gain' = 11.0 is above its maximum 10.0"),
    ("crash", 2, "stderr", "demo_node: cannot start: RuntimeError: no serial port second line"),
    ("finish", 0, "stdout", "demo_node: finished after 3 ticks"),
    ("fail", 1, "stderr", "demo_node: model divergence at t = 0.15 s"),
])
def test_run_exit_status_and_one_line(tmp_path, domain_env, mode, code, stream, line):
    res = run_script(tmp_path, mode, domain_env)
    assert res.returncode == code, res.stderr
    out = getattr(res, stream).strip().splitlines()
    assert out[-1] == line
    if code == 2:
        assert res.stderr.strip().splitlines() == [line]
        assert "ready" not in res.stdout
    else:
        assert res.stdout.splitlines()[0] == "demo_node: ready"


def test_run_exits_zero_on_sigint_and_sigterm(tmp_path, domain_env):
    script = tmp_path / "demo_node.py"
    script.write_text(NODE_SCRIPT)
    for sig in (signal.SIGINT, signal.SIGTERM):
        with ProcessGroup(tmp_path / f"logs_{sig.name}", env=domain_env) as group:
            proc = group.start("demo_node", [sys.executable, str(script), "spin"])
            group.wait_ready("demo_node", timeout=30.0)
            proc.popen.send_signal(sig)
            assert proc.wait(timeout=10.0) == 0, proc.output()


def test_rcl_refusing_the_params_file_is_one_line_exit_2(tmp_path, domain_env):
    f = tmp_path / "mixed.yaml"
    f.write_text("/**:\n  ros__parameters:\n    demo:\n      vec: [0, 0.5]\n")
    script = tmp_path / "demo_node.py"
    script.write_text(NODE_SCRIPT)
    res = subprocess.run([sys.executable, str(script), "spin", "--ros-args", "--params-file",
                          str(f)], env=domain_env, capture_output=True, text=True, timeout=60)
    assert res.returncode == 2
    ours = [ln for ln in res.stderr.splitlines() if ln.startswith("demo_node: ")]
    assert len(ours) == 1 and "Sequence should be of same type" in ours[0]


# ---------------------------------------------------------------------------- convert
def test_yaw_quaternion_round_trip_and_known_values():
    assert convert.yaw_to_quaternion(math.pi / 2) == pytest.approx(
        (0.0, 0.0, math.sqrt(0.5), math.sqrt(0.5)))
    for yaw in np.linspace(-math.pi + 1e-9, math.pi, 25):
        assert convert.quaternion_to_yaw(convert.yaw_to_quaternion(yaw)) == pytest.approx(yaw)
    # yaw = 7 rad maps into (-pi, pi]; a quaternion and its negative give the same yaw
    q = convert.yaw_to_quaternion(7.0)
    assert convert.quaternion_to_yaw(q) == pytest.approx(7.0 - 2 * math.pi)
    assert convert.quaternion_to_yaw([-v for v in q]) == pytest.approx(7.0 - 2 * math.pi)
    # a non-planar rotation: 90 deg about z after 30 deg about x -> yaw 90 deg
    qz = (0.0, 0.0, math.sin(math.pi / 4), math.cos(math.pi / 4))
    qx = (math.sin(math.pi / 12), 0.0, 0.0, math.cos(math.pi / 12))
    x1, y1, z1, w1 = qz
    x2, y2, z2, w2 = qx
    q = (w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2, w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
         w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2, w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2)
    assert convert.quaternion_to_yaw(q) == pytest.approx(math.pi / 2)
    with pytest.raises(ValueError, match="not a rotation"):
        convert.quaternion_to_yaw((0.0, 0.0, 0.0, 0.0))


def test_wrap_angle_interval():
    assert convert.wrap_angle(math.pi) == math.pi
    assert convert.wrap_angle(-math.pi) == math.pi
    assert convert.wrap_angle(3 * math.pi) == pytest.approx(math.pi)
    assert convert.wrap_angle(-0.5) == -0.5
    assert convert.wrap_angle(2 * math.pi + 0.25) == pytest.approx(0.25)
    with pytest.raises(ValueError):
        convert.wrap_angle(float("inf"))


def test_stamps_are_exact_integers_of_nanoseconds():
    pytest.importorskip("builtin_interfaces")
    for ns in (0, 1, 50_000_000, 123 * 10**9 + 999_999_999, -1):
        st = convert.ns_to_stamp(ns)
        assert 0 <= st.nanosec < 10**9 and convert.stamp_to_ns(st) == ns
    st = convert.sec_to_stamp(12.05)
    assert (st.sec, st.nanosec) == (12, 50_000_000)
    assert convert.stamp_to_sec(st) == pytest.approx(12.05)
    assert convert.to_stamp(7).nanosec == 7
    with pytest.raises(TypeError):
        convert.ns_to_stamp(0.5)


def test_message_builders():
    pytest.importorskip("nav_msgs")
    odom = convert.make_odometry(50_000_000, [1.0, 2.0, 3.0, 0.2, -0.1],
                                 pose_covariance=np.diag([0.01, 0.02, 0.03]),
                                 twist_covariance=np.diag([0.04, 0.05]))
    assert odom.header.frame_id == "pool" and odom.child_frame_id == "base_link"
    assert odom.header.stamp.nanosec == 50_000_000
    np.testing.assert_allclose(convert.odometry_to_state(odom), [1.0, 2.0, 3.0, 0.2, -0.1])
    cov = np.array(odom.pose.covariance).reshape(6, 6)
    assert (cov[0, 0], cov[1, 1], cov[5, 5], cov[2, 2]) == (0.01, 0.02, 0.03, 0.0)
    tcov = np.array(odom.twist.covariance).reshape(6, 6)
    assert (tcov[0, 0], tcov[5, 5]) == (0.04, 0.05)
    with pytest.raises(ValueError, match="state"):
        convert.make_odometry(0, [0.0, float("nan"), 0.0, 0.0, 0.0])
    # a planar block with cross terms lands on (x, y, yaw) = axes (0, 1, 5), placed by hand
    block = np.array([[1.0, 2.0, 3.0], [2.0, 4.0, 5.0], [3.0, 5.0, 6.0]])
    want = np.zeros((6, 6))
    want[0, 0], want[0, 1], want[0, 5], want[1, 1], want[1, 5], want[5, 5] = 1, 2, 3, 4, 5, 6
    want = np.maximum(want, want.T)
    full = np.arange(36.0).reshape(6, 6)
    odom = convert.make_odometry(0, np.zeros(5), pose_covariance=block,
                                 twist_covariance=full)
    assert np.array_equal(np.asarray(odom.pose.covariance).reshape(6, 6), want)
    assert np.array_equal(np.asarray(odom.twist.covariance), full.ravel())
    assert np.asarray(odom.pose.covariance).dtype == np.float64
    with pytest.raises(ValueError, match="pose covariance must have shape"):
        convert.make_odometry(0, np.zeros(5), pose_covariance=np.eye(4))
    with pytest.raises(ValueError, match="twist covariance must be finite"):
        convert.make_odometry(0, np.zeros(5), twist_covariance=np.diag([1.0, math.inf]))
    with pytest.raises(ValueError, match="state"):
        convert.make_odometry(0, np.zeros(4))
    path = convert.make_path(0, [[0.0, 0.0, 0.0], [1.0, 0.5, math.pi / 2]],
                             stamps=[0, 50_000_000])
    assert len(path.poses) == 2 and path.header.frame_id == "pool"
    assert path.poses[1].pose.position.y == 0.5
    assert convert.quaternion_to_yaw(path.poses[1].pose.orientation) == pytest.approx(math.pi / 2)
    assert path.poses[1].header.stamp.nanosec == 50_000_000
    st = convert.make_diagnostic_status("bsr/x", "WARN", "2 misses", {"misses": 2, "t": 0.1})
    assert st.level == b"\x01" and {kv.key: kv.value for kv in st.values} == {
        "misses": "2", "t": "0.1"}
    arr = convert.make_diagnostic_array(0, [st])
    assert arr.status[0].name == "bsr/x"
    with pytest.raises(ValueError, match="level"):
        convert.make_diagnostic_status("x", "BAD", "")


def test_qos_profiles():
    pytest.importorskip("rclpy")
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy

    from bsr_ros import qos

    lat = qos.latched_qos()
    assert lat.durability == DurabilityPolicy.TRANSIENT_LOCAL and lat.depth == 1
    for prof in (lat, qos.sensor_qos(), qos.command_qos(), qos.clock_qos(),
                 qos.diagnostics_qos()):
        assert prof.reliability == ReliabilityPolicy.RELIABLE
    assert qos.sensor_qos().durability == DurabilityPolicy.VOLATILE
    with pytest.raises(ValueError):
        qos.sensor_qos(0)


# ---------------------------------------------------------------------------- procs (no ROS)
def test_process_group_waits_reports_and_escalates(tmp_path):
    stubborn = textwrap.dedent("""
        import signal, sys, time
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        print("stubborn: ready", flush=True)
        while True:
            time.sleep(0.1)
    """)
    quitter = "import sys; print('about to fail', flush=True); sys.exit(3)"
    with ProcessGroup(tmp_path / "logs") as group:
        s = group.start("stubborn", [sys.executable, "-c", stubborn])
        group.wait_ready("stubborn", timeout=20.0)
        q = group.start("quitter", [sys.executable, "-c", quitter])
        with pytest.raises(ProcessDiedError, match="'quitter' exited with status 3"):
            q.wait_for_line("never printed", timeout=20.0)
        assert group.dead() == [("quitter", 3)]
        with pytest.raises(ProcessDiedError, match="about to fail"):
            group.check_alive()
        t0 = time.monotonic()
        codes = group.stop_all(sigint_timeout=0.5, sigterm_timeout=2.0)
        assert codes == {"stubborn": -signal.SIGTERM, "quitter": 3}
        assert time.monotonic() - t0 < 5.0
        assert describe_exit(codes["stubborn"]) == "killed by SIGTERM"
        assert "stubborn: ready" in s.output()
    with pytest.raises(TimeoutError, match="no line matching"):
        with ProcessGroup(tmp_path / "logs2") as group:
            group.start("sleeper", [sys.executable, "-c", "import time; time.sleep(30)"])
            group["sleeper"].wait_for_line("x", timeout=0.3)


def test_domain_leases_are_exclusive_and_env_is_isolated(tmp_path):
    with DomainLease(lo=5, hi=6, lock_dir=tmp_path) as a, DomainLease(lo=5, hi=6,
                                                                      lock_dir=tmp_path) as b:
        assert {a, b} == {5, 6}
        with pytest.raises(RuntimeError, match="no free ROS domain id"):
            DomainLease(lo=5, hi=6, lock_dir=tmp_path).acquire()
    with DomainLease(lo=5, hi=5, lock_dir=tmp_path) as c:  # released again
        assert c == 5
    env = ros_env(42, base={"ROS_LOCALHOST_ONLY": "1", "PATH": os.environ.get("PATH", "")})
    assert env["ROS_DOMAIN_ID"] == "42" and env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    assert "ROS_LOCALHOST_ONLY" not in env
    with pytest.raises(ValueError):
        ros_env(300)


def test_node_command_line():
    argv = node_command("bsr_sim.sim_node", params_files=["a.yaml"],
                        params={"sim.seed": 3, "sim.disturbance.enabled": True,
                                "sim.initial_state": [0.0, 1.5, 0.0, 0.0, 0.0]},
                        python="py")
    assert argv == ["py", "-m", "bsr_sim.sim_node", "--ros-args", "-r", "__ns:=/bsr",
                    "--params-file", "a.yaml", "-p", "sim.seed:=3",
                    "-p", "sim.disturbance.enabled:=true",
                    "-p", "sim.initial_state:=[0.0, 1.5, 0.0, 0.0, 0.0]"]
