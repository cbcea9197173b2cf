"""Topic-level tests of the trajectory publisher and the controller node (real processes).

References: the analytic trajectories of :func:`bsr_mpc.trajectories.make_trajectory` at the
published times (and finite differences of their speeds for the accelerations), the wall
clock around the publisher's start for the start stamp, the limits of the model (improved
MPC from rest: |Fu| <= dFu_max, |Fr| <= dFr_max), and the contract's stamp rules.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

pytest.importorskip("rclpy")

import rosproc  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from geometry_msgs.msg import WrenchStamped  # noqa: E402
from nav_msgs.msg import Odometry, Path  # noqa: E402
from trajectory_msgs.msg import MultiDOFJointTrajectory  # noqa: E402

from bsr_model.params import ModelParams  # noqa: E402
from bsr_mpc.trajectories import make_trajectory  # noqa: E402
from bsr_mpc.trajectory_node import SampledTrajectory  # noqa: E402
from bsr_ros.convert import (  # noqa: E402
    make_odometry,
    ns_to_stamp,
    quaternion_to_yaw,
    stamp_to_ns,
    wrap_angle,
)
from bsr_ros.qos import diagnostics_qos, latched_qos  # noqa: E402

pytestmark = pytest.mark.timeout(60)
RosTestClient = rosproc.RosTestClient
ros_domain = rosproc.ros_domain  # fixtures
node_procs = rosproc.node_procs

NS = 1_000_000_000
TRAJ_MOD = "bsr_mpc.trajectory_node"
CTRL_MOD = "bsr_mpc.controller_node"


def _points(msg: MultiDOFJointTrajectory) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """times [s], [x, y, yaw, u, r], [du/dt, dr/dt] of a reference message."""
    ts, xs, acc = [], [], []
    for p in msg.points:
        ts.append(p.time_from_start.sec + p.time_from_start.nanosec * 1e-9)
        tr, v, a = p.transforms[0], p.velocities[0], p.accelerations[0]
        xs.append([tr.translation.x, tr.translation.y, quaternion_to_yaw(tr.rotation),
                   v.linear.x, v.angular.z])
        acc.append([a.linear.x, a.angular.z])
    return np.array(ts), np.array(xs), np.array(acc)


def _dspeed(ref, ts: np.ndarray, model: ModelParams, h: float = 1e-6) -> np.ndarray:
    """[du_d/dt, dr_d/dt] by finite differences of the analytic speeds, inside [0, duration)."""
    lo, hi = np.maximum(ts - h, 0.0), ts + h
    return (ref.sample(hi, model)[0][:, 3:] - ref.sample(lo, model)[0][:, 3:]) / (hi - lo)[:, None]


def test_sampled_trajectory_interpolates_the_analytic_one() -> None:
    """The controller's rebuilt reference is within the O(T^2) interpolation error of the
    analytic figure-eight between samples, exact at them, and its heading is continuous."""
    model = ModelParams()
    ref = make_trajectory("figure8", speed=0.2)
    ts = np.append(np.arange(0.0, ref.duration, model.T), ref.duration)
    xd, _ = ref.sample(ts, model)
    wrapped = xd.copy()
    wrapped[:, 2] = [wrap_angle(a) for a in xd[:, 2]]
    acc = _dspeed(ref, ts, model)
    sampled = SampledTrajectory(ts, wrapped, acc)
    got, _ = sampled.sample(ts[:-1], model)
    np.testing.assert_allclose(got[:, :2], xd[:-1, :2], atol=1e-12)
    offset = got[:, 2] - xd[:-1, 2]  # unwrapped from the wrapped samples: a constant 2 pi n
    np.testing.assert_allclose(offset, offset[0], atol=1e-9)
    assert abs(offset[0] / (2 * np.pi) - round(offset[0] / (2 * np.pi))) < 1e-9
    mid = ts[:-1] + 0.5 * model.T
    got_m, tau_m = sampled.sample(mid, model)
    ref_m, tau_ref = ref.sample(mid, model)
    assert np.max(np.abs(got_m[:, :2] - ref_m[:, :2])) < 1e-3  # |p''| T^2 / 8 ~ 1e-4 m
    assert np.max(np.abs(got_m[:, 3] - ref_m[:, 3])) < 1e-3
    np.testing.assert_allclose(tau_m, tau_ref, atol=2e-3)
    assert np.max(np.abs(np.diff(sampled.sample(np.linspace(0, ref.duration, 5000),
                                                model)[0][:, 2]))) < 0.1
    # beyond the end: final pose at rest
    end, tau_end = sampled.sample(ref.duration + 1.0, model)
    np.testing.assert_allclose(end[:2], xd[-1, :2], atol=1e-12)
    assert end[3] == 0.0 and end[4] == 0.0 and np.all(tau_end == 0.0)


def test_reference_read_off_the_bytes_equals_rclpy_deserialization() -> None:
    """reference_from_cdr (the controller's fast path) against rclpy's deserialization
    followed by reference_from_msg, on the pool square, on points with extra and missing
    entries, and on truncated bytes."""
    from builtin_interfaces.msg import Duration
    from geometry_msgs.msg import Transform, Twist
    from rclpy.serialization import deserialize_message, serialize_message
    from trajectory_msgs.msg import MultiDOFJointTrajectoryPoint

    from bsr_mpc.trajectory_node import reference_from_cdr, reference_from_msg, reference_to_msg

    model = ModelParams()
    msg, _ = reference_to_msg(make_trajectory("pool_square", speed=0.1), model,
                              1_700_000_000_123_456_789)
    odd = MultiDOFJointTrajectory()
    odd.header.stamp.sec, odd.header.stamp.nanosec = 12, 34
    odd.header.frame_id = "a frame name of odd length"
    odd.joint_names = ["base_link", "x", "another"]
    for k in range(5):
        tr = Transform()
        tr.translation.x, tr.translation.y = 0.1 * k, -0.2 * k
        tr.rotation.z, tr.rotation.w = math.sin(0.1 * k), math.cos(0.1 * k)
        v = Twist()
        v.linear.x, v.angular.z = 0.05 * k, -0.01 * k
        a = Twist()
        a.linear.x, a.angular.z = 0.3, -0.4
        odd.points.append(MultiDOFJointTrajectoryPoint(
            transforms=[tr, Transform()] if k == 2 else [tr], velocities=[v],
            accelerations=[] if k % 2 else [a],
            time_from_start=Duration(sec=k, nanosec=250_000_000 * (k % 3))))
    for m in (msg, odd):
        raw = serialize_message(m)
        s0, ref0 = reference_from_msg(deserialize_message(raw, MultiDOFJointTrajectory))
        s1, ref1 = reference_from_cdr(raw)
        assert s1 == s0
        for name in ("times", "states", "accelerations"):
            np.testing.assert_array_equal(getattr(ref1, name), getattr(ref0, name))
        with pytest.raises(ValueError):
            reference_from_cdr(raw[: len(raw) // 2])
    with pytest.raises(ValueError, match="lacks"):
        odd.points[3].velocities = []
        reference_from_cdr(serialize_message(odd))
    with pytest.raises(ValueError):
        reference_from_cdr(b"\x01\x02")


def test_trajectory_publisher_latches_the_analytic_reference(node_procs, ros_domain) -> None:
    speed, delay = 0.25, 2.0
    model = ModelParams()
    t_launch = time.time_ns()
    node_procs.start_node("trajectory_publisher", TRAJ_MOD, params={
        "trajectory.name": "figure8", "trajectory.speed": speed,
        "trajectory.start_delay_s": delay})
    node_procs.wait_ready("trajectory_publisher", timeout=20)
    t_ready = time.time_ns()
    # a late joiner still gets both (latched)
    with RosTestClient(ros_domain, procs=node_procs) as client:
        trajs = client.subscribe("reference/trajectory", MultiDOFJointTrajectory, latched_qos())
        paths = client.subscribe("reference/path", Path, latched_qos())
        client.wait_for(lambda: trajs and paths, timeout=10, what="the latched reference")
    msg, path = trajs[0], paths[0]
    start = stamp_to_ns(msg.header.stamp)
    assert t_launch + delay * NS <= start <= t_ready + delay * NS
    assert msg.header.frame_id == "pool"

    ts, xs, acc = _points(msg)
    ref = make_trajectory("figure8", speed=speed)
    np.testing.assert_allclose(ts[:-1], model.T * np.arange(len(ts) - 1), atol=1e-9)
    assert ts[-1] == pytest.approx(ref.duration, abs=1e-9)
    assert ts[-1] - ts[-2] <= model.T + 1e-9
    xd, _ = ref.sample(ts, model)
    np.testing.assert_allclose(xs[:, [0, 1, 3, 4]], xd[:, [0, 1, 3, 4]], atol=1e-12)
    dyaw = np.array([wrap_angle(a - b) for a, b in zip(xs[:, 2], xd[:, 2], strict=True)])
    np.testing.assert_allclose(dyaw, 0.0, atol=1e-12)
    # accelerations = d/dt of the analytic speeds (central differences)
    dv = _dspeed(ref, ts[:-1], model)  # the final stop has none
    np.testing.assert_allclose(acc[:-1], dv, atol=1e-5)

    assert path.header.frame_id == "pool" and len(path.poses) == len(ts)
    pxy = np.array([[p.pose.position.x, p.pose.position.y] for p in path.poses])
    np.testing.assert_allclose(pxy, xd[:, :2], atol=1e-12)
    pst = np.array([stamp_to_ns(p.header.stamp) for p in path.poses])
    np.testing.assert_array_equal(pst - start, np.round(ts * NS).astype(np.int64))


def test_trajectory_publisher_starts_on_the_controllers_first_answer(node_procs,
                                                                     ros_domain) -> None:
    """start_on = controller_ready: nothing is published until a controller's per-step
    diagnostics say it answered an odometry (other nodes' statuses do not count); then the
    reference starts start_delay_s after that odometry's stamp."""
    from diagnostic_msgs.msg import DiagnosticStatus, KeyValue

    delay = 1.5
    node_procs.start_node("trajectory_publisher", TRAJ_MOD, params={
        "trajectory.name": "pool_line", "trajectory.speed": 0.1,
        "trajectory.start_delay_s": delay, "trajectory.start_on": "controller_ready"})
    node_procs.wait_ready("trajectory_publisher", timeout=20)
    answered_ns = 1_234 * NS + 500_000_000
    with RosTestClient(ros_domain, procs=node_procs) as client:
        trajs = client.subscribe("reference/trajectory", MultiDOFJointTrajectory, latched_qos())
        pub = client.publisher("/diagnostics", DiagnosticArray, qos=diagnostics_qos())
        client.wait_for_subscribers(pub)

        def status(name: str, **values: str) -> DiagnosticArray:
            arr = DiagnosticArray()
            arr.status = [DiagnosticStatus(name=name, message="x", values=[
                KeyValue(key=k, value=v) for k, v in values.items()])]
            return arr

        # the controller's periodic summary (no stamp_ns) and another node's status: no start
        pub.publish(status("/bsr/controller", controller="improved"))
        pub.publish(status("/bsr/localization", stamp_ns="5"))
        client.spin_for(1.0)
        assert not trajs, "published before the controller answered"
        pub.publish(status("/bsr/controller", stamp_ns=str(answered_ns), controller="improved"))
        client.wait_for(lambda: trajs, timeout=10, what="the reference")
        # a later answer does not move the start
        pub.publish(status("/bsr/controller", stamp_ns=str(answered_ns + NS)))
        client.spin_for(0.5)
    assert len(trajs) == 1
    assert stamp_to_ns(trajs[0].header.stamp) == answered_ns + round(delay * NS)


def test_trajectory_publisher_refuses_an_infeasible_reference(node_procs) -> None:
    # Case I at 0.71 m/s needs 5.8 N of surge force with the always-damping drag (limit 3 N)
    proc = node_procs.start_node("trajectory_publisher", TRAJ_MOD, params={
        "trajectory.name": "paper_line", "model.drag": "fossen"})
    rc = proc.wait(timeout=20)
    out = proc.output()
    assert rc != 0
    line = [ln for ln in out.splitlines() if ln.startswith("trajectory_publisher:")]
    assert line, out
    assert "infeasible" in line[-1] and "paper_line" in line[-1] and "surge force" in line[-1]
    assert "ready" not in out


def _odom(stamp_ns: int, state) -> Odometry:
    return make_odometry(ns_to_stamp(stamp_ns), state)


def _wrench_for(box: list[WrenchStamped], stamp_ns: int) -> list[WrenchStamped]:
    return [w for w in box if stamp_to_ns(w.header.stamp) == stamp_ns]


def _diag_says(box: list[DiagnosticArray], word: str) -> bool:
    return any(word in st.message and st.name.endswith("controller")
               for arr in box for st in arr.status)


def _step_diag(box: list[DiagnosticArray], stamp_ns: int):
    """A getter of the controller's per-step diagnostic values for the odometry ``stamp_ns``."""
    def get() -> dict[str, str] | None:
        for arr in box:
            for st in arr.status:
                vals = {kv.key: kv.value for kv in st.values}
                if st.name.endswith("controller") and vals.get("stamp_ns") == str(stamp_ns):
                    return vals
        return None
    return get


def test_controller_answers_odometry_and_zeroes_on_stale(node_procs, ros_domain) -> None:
    model = ModelParams()
    stale_s = 0.25
    node_procs.start_node("trajectory_publisher", TRAJ_MOD, params={
        "trajectory.name": "pool_line", "trajectory.speed": 0.2,
        "trajectory.start_delay_s": 0.0})
    node_procs.start_node("controller", CTRL_MOD, params={
        "controller.type": "improved", "controller.stale_odom_s": stale_s})
    node_procs.wait_ready("trajectory_publisher", timeout=20)
    node_procs.wait_ready("controller", timeout=20)
    with RosTestClient(ros_domain, procs=node_procs) as client:
        trajs = client.subscribe("reference/trajectory", MultiDOFJointTrajectory, latched_qos())
        wrenches = client.subscribe("cmd/wrench", WrenchStamped)
        preds = client.subscribe("controller/predicted_path", Path)
        diags = client.subscribe("/diagnostics", DiagnosticArray, diagnostics_qos())
        odom = client.publisher("odom", Odometry)
        client.wait_for(lambda: trajs, timeout=10, what="the reference")
        client.wait_for_subscribers(odom, 1, timeout=10)
        client.wait_for_publishers("cmd/wrench", 1, timeout=10)
        start = stamp_to_ns(trajs[0].header.stamp)
        ref = make_trajectory("pool_line", speed=0.2)

        # stamped before the epoch: no wrench can carry the stamp, so it is dropped (and
        # counted); the controller stays up for what follows
        neg = _odom(0, ref.x0)
        neg.header.stamp.sec = -3
        odom.publish(neg)

        # before the start: zero wrench carrying the odometry's stamp; repeated (later stamps,
        # still before the start) until the controller's diagnostics show it has the
        # reference too: this client receiving the latched reference does not mean it has
        s0 = start - NS
        for k in range(200):
            s0 = start - NS + k * 1_000_000
            odom.publish(_odom(s0, ref.x0))
            client.wait_for(lambda s0=s0: _wrench_for(wrenches, s0), timeout=10,
                            what="the answer before the start")
            w = _wrench_for(wrenches, s0)[0]
            assert w.wrench.force.x == 0.0 and w.wrench.torque.z == 0.0
            step0 = _step_diag(diags, s0)
            client.wait_for(lambda step0=step0: step0(), timeout=5,
                            what="the diagnostics of the answer before the start")
            if "t_ref_s" in step0():
                break
        assert "t_ref_s" in step0(), "the controller never received the reference"

        # on the reference, at rest, 5 cm to its left: one answer per odometry, same stamp
        stamps = [start + NS + k * round(model.T * NS) for k in range(4)]
        taus = []
        for s in stamps:
            xd, _ = ref.sample((s - start) / NS, model)
            odom.publish(_odom(s, [xd[0], xd[1] + 0.05, xd[2], 0.0, 0.0]))
            client.wait_for(lambda s=s: _wrench_for(wrenches, s), timeout=10,
                            what=f"the wrench stamped {s}")
            wr = _wrench_for(wrenches, s)[0].wrench
            taus.append([wr.force.x, wr.torque.z])
        taus = np.array(taus)
        assert np.all(np.isfinite(taus))
        assert np.all(np.abs(taus) <= np.array(model.tau_max) + 1e-9)
        # from rest (zero command before) the increments bound every step
        dtau = np.diff(np.vstack([np.zeros(2), taus]), axis=0)
        assert np.all(np.abs(dtau) <= np.array(model.dtau_max) + 1e-9), taus
        assert taus[-1, 0] > 0.0  # at rest behind a reference moving at 0.2 m/s: push forward
        client.wait_for(lambda: preds, timeout=5, what="a predicted path")
        step = _step_diag(diags, stamps[-1])
        client.wait_for(lambda: step(), timeout=5, what="the step's diagnostics")
        vals = step()
        assert vals["solver_status"] == "solved" and vals["applied"] == "solution"
        assert float(vals["compute_ms"]) > 0.0 and int(vals["iterations"]) > 0
        assert len(preds[-1].poses) == 25 and preds[-1].header.frame_id == "pool"

        # the same measurement again gets the same answer (no second controller step) ...
        odom.publish(_odom(stamps[-1], ref.x0))
        client.wait_for(lambda: len(_wrench_for(wrenches, stamps[-1])) == 2, timeout=10,
                        what="the repeated answer")
        again = _wrench_for(wrenches, stamps[-1])[1].wrench
        assert [again.force.x, again.torque.z] == taus[-1].tolist()
        # ... and an older one is ignored
        n_before = len(wrenches)
        odom.publish(_odom(stamps[1], ref.x0))
        # a non-finite one is answered with zero and reported
        bad = _odom(stamps[-1] + NS // 10, ref.x0)
        bad.pose.pose.position.x = math.nan
        odom.publish(bad)
        sb = stamp_to_ns(bad.header.stamp)
        client.wait_for(lambda: _wrench_for(wrenches, sb), timeout=10,
                        what="the answer to the non-finite odometry")
        wb = _wrench_for(wrenches, sb)[0].wrench
        assert wb.force.x == 0.0 and wb.torque.z == 0.0
        assert len(wrenches) == n_before + 1  # nothing for the repeated stamp
        assert len(_wrench_for(wrenches, stamps[1])) == 1
        client.wait_for(lambda: _diag_says(diags, "invalid odometry"), timeout=5,
                        what="diagnostics reporting the invalid odometry")

        # fresh odometry, then silence: one zero wrench after stale_odom_s, diagnostics say so
        s_last = sb + NS // 10
        xd, _ = ref.sample((s_last - start) / NS, model)
        odom.publish(_odom(s_last, [xd[0], xd[1] + 0.05, xd[2], 0.0, 0.0]))
        t_sent = time.monotonic()
        client.wait_for(lambda: _wrench_for(wrenches, s_last), timeout=10,
                        what="the last answer")
        n_last = len(wrenches)
        client.wait_for(lambda: len(wrenches) > n_last, timeout=5, what="the stale zero wrench")
        t_zero = time.monotonic()
        wz = wrenches[n_last].wrench
        assert wz.force.x == 0.0 and wz.torque.z == 0.0
        assert stamp_to_ns(wrenches[n_last].header.stamp) == s_last  # the last answered stamp
        assert stale_s <= t_zero - t_sent < stale_s + 1.5
        client.wait_for(lambda: _diag_says(diags, "stale odometry"), timeout=5,
                        what="diagnostics saying the odometry is stale")


@pytest.mark.parametrize(("module", "node", "yaml_body", "key"), [
    (CTRL_MOD, "controller", "controller.stale_odm_s: 0.3", "controller.stale_odm_s"),
    (CTRL_MOD, "controller", "mpc.np: 2.5", "mpc.np"),
    (CTRL_MOD, "controller", "controller.stale_odom_s: -1.0", "controller.stale_odom_s"),
    (CTRL_MOD, "controller", "controller.type: fuzzy", "controller.type"),
    (TRAJ_MOD, "trajectory_publisher", "trajectory.speed: 2.0", "trajectory.speed"),
    (TRAJ_MOD, "trajectory_publisher",
     "trajectory.name: waypoints\n    trajectory.waypoints: no_such_file.csv",
     "trajectory.waypoints"),
])
def test_bad_parameter_file_refused_naming_the_key(node_procs, tmp_path, module, node,
                                                   yaml_body, key) -> None:
    cfg = tmp_path / "bad.yaml"
    cfg.write_text(f"/**/{node}:\n  ros__parameters:\n    {yaml_body}\n")
    proc = node_procs.start_node(node, module, params_files=[cfg])
    rc = proc.wait(timeout=20)
    out = proc.output()
    assert rc != 0, out
    errs = [ln for ln in out.splitlines() if ln.startswith(f"{node}:")]
    assert errs and f"'{key}'" in errs[-1], out
