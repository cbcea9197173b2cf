"""Simulator node as a separate process, driven over DDS by a test client.

Lockstep: one step per answered command, ground truth equal to an offline ``Simulator`` run
with the same thrust sequence, misses step with the last command. Realtime: ~20 Hz on the
wall clock, zero thrust after the command timeout. Bad parameter files: non-zero exit with the
key named in one line on stderr.
"""

from __future__ import annotations

import math
import re
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

pytest.importorskip("rclpy")

import rosproc  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from nav_msgs.msg import Odometry  # noqa: E402
from sensor_msgs.msg import Imu, JointState  # noqa: E402

from bsr_model.params import ModelParams  # noqa: E402
from bsr_ros.convert import ns_to_stamp, odometry_to_state, stamp_to_ns  # noqa: E402
from bsr_ros.qos import diagnostics_qos  # noqa: E402
from bsr_sim.sim_core import SimSettings, Simulator, wrap_angle  # noqa: E402

pytestmark = pytest.mark.ros
RosTestClient = rosproc.RosTestClient
ros_domain = rosproc.ros_domain  # fixtures
node_procs = rosproc.node_procs

T_NS = 50_000_000
NAMES = ["thruster_1", "thruster_2", "thruster_3", "thruster_4"]


def thrusts_for(k: int) -> list[float]:
    """A deterministic thrust sequence inside the thruster ranges [N]."""
    return [0.3 + 0.2 * math.sin(0.3 * k), 0.25, 0.1 * math.cos(0.2 * k), -0.05]


def write_params(tmp_path: Path, sim: dict[str, Any], shared: dict[str, Any] | None = None,
                 section: str = "/**/simulator") -> Path:
    doc = {"/**": {"ros__parameters": shared or {"model": {"drag": "literal"}}},
           section: {"ros__parameters": {"sim": sim}}}
    path = tmp_path / "params.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


def command(stamp_ns: int, thrusts: list[float]) -> JointState:
    msg = JointState()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.name = list(NAMES)
    msg.effort = [float(v) for v in thrusts]
    return msg


def diag_values(msg: DiagnosticArray) -> dict[str, str]:
    return {kv.key: kv.value for kv in msg.status[0].values}


def by_stamp(msgs: list[Odometry]) -> dict[int, Odometry]:
    out: dict[int, Odometry] = {}
    for m in msgs:
        out.setdefault(stamp_to_ns(m.header.stamp), m)
    return out


def assert_matches(gt: Odometry, x: np.ndarray) -> None:
    got = odometry_to_state(gt)
    np.testing.assert_allclose(got[[0, 1, 3, 4]], x[[0, 1, 3, 4]], rtol=0, atol=1e-12)
    assert abs(wrap_angle(got[2] - x[2])) < 1e-12


def assert_imu_is(got: Imu, stamp_ns: int, sim: Simulator) -> None:
    """``got`` is the Imu message the simulator built field by field (before it wrote the
    CDR itself) for ``sim``'s IMU reading: default noise settings, covariance floor 1e-9."""
    want = Imu()
    want.header.stamp = ns_to_stamp(stamp_ns)
    want.header.frame_id = "base_link"
    yaw, rate = sim.imu()
    want.orientation.z, want.orientation.w = math.sin(0.5 * yaw), math.cos(0.5 * yaw)
    want.angular_velocity.z = rate
    want.orientation_covariance = [1e-9, 0.0, 0.0, 0.0, 1e-9, 0.0, 0.0, 0.0, 0.005**2]
    want.angular_velocity_covariance = [1e-9, 0.0, 0.0, 0.0, 1e-9, 0.0, 0.0, 0.0, 0.01**2]
    want.linear_acceleration_covariance[0] = -1.0
    assert got == want


BASE = {"camera": {"enabled": False}, "diagnostics_period_s": 0.2}


def start_sim(node_procs, tmp_path, sim: dict[str, Any]):
    cfg = write_params(tmp_path, {**BASE, **sim})
    proc = node_procs.start_node("simulator", "bsr_sim.sim_node", params_files=[cfg])
    node_procs.wait_ready("simulator", timeout=30.0)
    return proc


def test_lockstep_ground_truth_equals_offline_run(ros_domain, node_procs, tmp_path):
    n = 40
    sim_params = {"duration_s": n * 0.05, "lockstep_timeout_s": 20.0, "seed": 7,
                  "disturbance": {"enabled": True, "wave_force_rms_n": 0.1,
                                  "current_std_mps": 0.05}}
    proc = start_sim(node_procs, tmp_path, sim_params)
    with RosTestClient(ros_domain, procs=node_procs) as client:
        pub = client.publisher("thrusters/command", JointState)

        def answer(imu: Imu) -> None:
            k = stamp_to_ns(imu.header.stamp) // T_NS
            pub.publish(command(stamp_to_ns(imu.header.stamp), thrusts_for(k)))

        imus = client.subscribe("imu/data", Imu, callback=answer)
        gts = client.subscribe("sim/ground_truth", Odometry)
        diags = client.subscribe("/diagnostics", DiagnosticArray, qos=diagnostics_qos())
        client.wait_for(lambda: any(d.status[0].message == "finished" for d in diags),
                        timeout=60.0, what="the final 'finished' diagnostic",
                        check_procs=False)
        # the last ground truth was published before that diagnostic, but on another topic:
        # this client may take the two in either order
        client.wait_for(lambda: any(stamp_to_ns(m.header.stamp) == n * T_NS for m in gts),
                        timeout=10.0, what="the last ground truth", check_procs=False)
        assert proc.wait(timeout=10.0) == 0
    assert "simulator: finished" in proc.output()

    stamps = [stamp_to_ns(m.header.stamp) for m in gts]
    # t_0 may be republished while the graph starts; every later step exactly once, in order
    later = [s for s in stamps if s > 0]
    assert later == [k * T_NS for k in range(1, n + 1)]
    assert {stamp_to_ns(m.header.stamp) for m in imus} == {k * T_NS for k in range(n + 1)}

    final = diag_values(next(d for d in diags if d.status[0].message == "finished"))
    assert final["steps"] == str(n) and final["answered"] == str(n) and final["misses"] == "0"

    flat = {"sim.seed": 7, "sim.disturbance.enabled": True,
            "sim.disturbance.wave_force_rms_n": 0.1, "sim.disturbance.current_std_mps": 0.05}
    offline = Simulator(ModelParams(), SimSettings.from_flat(flat))
    got = by_stamp(gts)
    imu_at = {stamp_to_ns(m.header.stamp): m for m in imus}
    assert_matches(got[0], offline.state)
    assert_imu_is(imu_at[0], 0, offline)
    for k in range(n):
        offline.make_step(thrusts_for(k))
        assert_matches(got[(k + 1) * T_NS], offline.state)
        assert_imu_is(imu_at[(k + 1) * T_NS], (k + 1) * T_NS, offline)
    # the disturbance really acted: a run without it ends elsewhere
    calm = Simulator(ModelParams(), SimSettings.from_flat({**flat,
                                                           "sim.disturbance.enabled": False}))
    for k in range(n):
        calm.make_step(thrusts_for(k))
    assert np.linalg.norm(calm.state[:2] - offline.state[:2]) > 1e-3


def test_lockstep_steps_once_per_answer_and_ignores_other_stamps(ros_domain, node_procs,
                                                                  tmp_path):
    start_sim(node_procs, tmp_path, {"lockstep_timeout_s": 60.0})
    with RosTestClient(ros_domain, procs=node_procs) as client:
        pub = client.publisher("thrusters/command", JointState)
        budget = {"n": 5}

        def answer(imu: Imu) -> None:
            if budget["n"] > 0:
                budget["n"] -= 1
                pub.publish(command(stamp_to_ns(imu.header.stamp), [0.2] * 4))

        imus = client.subscribe("imu/data", Imu, callback=answer)
        gts = client.subscribe("sim/ground_truth", Odometry)
        diags = client.subscribe("/diagnostics", DiagnosticArray, qos=diagnostics_qos())

        def latest() -> int:
            return max((stamp_to_ns(m.header.stamp) for m in gts), default=-1)

        client.wait_for(lambda: latest() == 5 * T_NS, timeout=30.0, what="ground truth at t_5")
        client.spin_for(1.0)  # no answer for t_5: nothing may move
        assert latest() == 5 * T_NS
        assert max(stamp_to_ns(m.header.stamp) for m in imus) == 5 * T_NS

        pub.publish(command(3 * T_NS, [1.0] * 4))  # stale
        pub.publish(command(9 * T_NS, [1.0] * 4))  # ahead of sim time
        client.spin_for(0.5)
        assert latest() == 5 * T_NS

        pub.publish(command(5 * T_NS, [0.2] * 4))  # the answer: exactly one step
        client.wait_for(lambda: latest() == 6 * T_NS, timeout=10.0, what="ground truth at t_6")
        client.spin_for(0.5)
        assert latest() == 6 * T_NS

        def counters() -> dict[str, str] | None:
            for d in reversed(diags):
                v = diag_values(d)
                if v["steps"] == "6":
                    return v
            return None

        v = client.wait_for(counters, timeout=10.0, what="diagnostics after step 6")
        assert v["answered"] == "6" and v["misses"] == "0"
        assert v["early_commands"] == "1" and int(v["stale_commands"]) >= 1


def test_lockstep_miss_steps_with_the_last_command(ros_domain, node_procs, tmp_path):
    start_sim(node_procs, tmp_path, {"lockstep_timeout_s": 0.15})
    a = [0.4, 0.1, 0.3, 0.2]
    with RosTestClient(ros_domain, procs=node_procs) as client:
        pub = client.publisher("thrusters/command", JointState)
        answered: list[int] = []

        def answer(imu: Imu) -> None:
            s = stamp_to_ns(imu.header.stamp)
            if s == 0 and not answered:  # answer t_0 once, then fall silent
                answered.append(s)
                pub.publish(command(0, a))

        client.subscribe("imu/data", Imu, callback=answer)
        gts = client.subscribe("sim/ground_truth", Odometry)
        diags = client.subscribe("/diagnostics", DiagnosticArray, qos=diagnostics_qos())
        client.wait_for(lambda: len(by_stamp(gts)) >= 6, timeout=20.0,
                        what="5 steps taken on lockstep timeouts")
        client.wait_for(lambda: any(int(diag_values(d)["misses"]) >= 4 for d in diags),
                        timeout=10.0, what="diagnostics counting the misses")
    offline = Simulator(ModelParams(), SimSettings())
    got = by_stamp(gts)
    for k in range(1, 6):
        offline.make_step(a)
        assert_matches(got[k * T_NS], offline.state)


def test_realtime_publishes_at_20_hz_and_zeroes_stale_commands(ros_domain, node_procs,
                                                                tmp_path):
    start_sim(node_procs, tmp_path, {"mode": "realtime", "command_timeout_s": 0.2})
    with RosTestClient(ros_domain, procs=node_procs) as client:
        imus = client.subscribe("imu/data", Imu)
        gts = client.subscribe("sim/ground_truth", Odometry)
        client.wait_for(lambda: len(imus) >= 3, timeout=20.0, what="first IMU messages")
        n0, t0 = len(imus), time.monotonic()
        client.spin_for(2.0)
        rate = (len(imus) - n0) / (time.monotonic() - t0)
        assert 17.0 <= rate <= 22.0, f"{rate:.1f} Hz"
        # stamps follow the wall clock
        assert abs(stamp_to_ns(imus[-1].header.stamp) * 1e-9 - time.time()) < 1.0
        assert all(odometry_to_state(g)[3] == 0.0 for g in gts)  # no command: zero thrust

        pub = client.publisher("thrusters/command", JointState)
        client.wait_for_subscribers(pub)
        pub.publish(command(0, [0.5] * 4))  # stamp is irrelevant in realtime
        client.wait_for(lambda: odometry_to_state(gts[-1])[3] > 0.05, timeout=5.0,
                        what="surge speed from the command")
        # after the 0.2 s command timeout the thrust is zero and the robot coasts to rest
        client.wait_for(lambda: 0.0 <= odometry_to_state(gts[-1])[3] < 1e-3, timeout=5.0,
                        what="surge decaying after the command timed out")


BAD = [
    ({"bogus": 1}, None, "sim.bogus"),
    ({"seed": "abc"}, None, "sim.seed"),
    ({"substeps": 0}, None, "sim.substeps"),
    ({"mode": "fast"}, None, "sim.mode"),
    ({"initial_state": [0.0, 0.0]}, None, "sim.initial_state"),
    ({"seed": 1}, {"model": {"b1": -1.0}}, "model.b1"),
    ({"seed": 1}, {"model": {"b9": 1.0}}, "model.b9"),
    ({"seed": 1}, {"thrusters": {"x_m": [0.0, 0.0]}}, "thrusters.x_m"),
]


@pytest.mark.parametrize(("sim", "shared", "key"), BAD, ids=[b[2] for b in BAD])
def test_bad_parameters_exit_nonzero_naming_the_key(ros_domain, tmp_path, sim, shared, key):
    cfg = write_params(tmp_path, sim, shared)
    res = subprocess.run(
        [sys.executable, "-m", "bsr_sim.sim_node", "--ros-args", "-r", "__ns:=/bsr",
         "--params-file", str(cfg)],
        env=ros_domain, capture_output=True, text=True, timeout=60)
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    assert lines[0].startswith("simulator: ") and f"'{key}'" in lines[0]
    assert "ready" not in res.stdout


def test_bare_section_name_is_refused(ros_domain, tmp_path):
    cfg = write_params(tmp_path, {"seed": 3}, section="simulator")
    res = subprocess.run(
        [sys.executable, "-m", "bsr_sim.sim_node", "--ros-args", "-r", "__ns:=/bsr",
         "--params-file", str(cfg)],
        env=ros_domain, capture_output=True, text=True, timeout=60)
    assert res.returncode == 2
    assert "'/**/simulator:'" in res.stderr and len(res.stderr.strip().splitlines()) == 1


def test_realtime_with_sim_time_is_refused(ros_domain, tmp_path):
    cfg = write_params(tmp_path, {"mode": "realtime"})
    res = subprocess.run(
        [sys.executable, "-m", "bsr_sim.sim_node", "--ros-args", "-r", "__ns:=/bsr",
         "--params-file", str(cfg), "-p", "use_sim_time:=true"],
        env=ros_domain, capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and "use_sim_time" in res.stderr


def test_lockstep_camera_frames_show_the_robot_where_the_ground_truth_is(ros_domain, node_procs,
                                                                         tmp_path):
    cv2 = pytest.importorskip("cv2")  # noqa: F841 - the renderer and detector need OpenCV
    from sensor_msgs.msg import CameraInfo, Image

    from bsr_localization.camera import CameraModel, CameraSettings
    from bsr_localization.detection import fix_from_image

    cfg = write_params(tmp_path, {"camera": {"enabled": True, "every_n_steps": 2},
                                  "initial_state": [1.5, 1.0, 0.6, 0.0, 0.0],
                                  "duration_s": 0.5, "lockstep_timeout_s": 20.0})
    proc = node_procs.start_node("simulator", "bsr_sim.sim_node", params_files=[cfg])
    node_procs.wait_ready("simulator", timeout=30.0)
    with RosTestClient(ros_domain, procs=node_procs) as client:
        pub = client.publisher("thrusters/command", JointState)
        seen: dict[int, set[str]] = {}
        ready = {"go": False}

        def got(kind: str, msg: Any) -> None:
            # answer like localization would: once the IMU and, on camera steps, the frame
            # of that stamp are in, and only after every subscription is matched
            s = stamp_to_ns(msg.header.stamp)
            seen.setdefault(s, set()).add(kind)
            need = {"imu", "image"} if (s // T_NS) % 2 == 0 else {"imu"}
            if ready["go"] and seen[s] >= need:
                pub.publish(command(s, [0.3, 0.3, 0.35, 0.35]))

        client.subscribe("imu/data", Imu, callback=lambda m: got("imu", m))
        gts = client.subscribe("sim/ground_truth", Odometry)
        images = client.subscribe("camera/image_raw", Image, callback=lambda m: got("image", m))
        infos = client.subscribe("camera/camera_info", CameraInfo)
        for topic in ("imu/data", "sim/ground_truth", "camera/image_raw", "camera/camera_info"):
            client.wait_for_publishers(topic)
        client.wait_for_subscribers(pub)
        ready["go"] = True
        last = 10 * T_NS
        client.wait_for(lambda: proc.returncode is not None
                        and any(stamp_to_ns(m.header.stamp) == last for m in images)
                        and any(stamp_to_ns(m.header.stamp) == last for m in infos),
                        timeout=60.0, what="the 0.5 s run to finish with its last frame",
                        check_procs=False)
    assert proc.returncode == 0, proc.output()
    got = by_stamp(gts)
    frames = {stamp_to_ns(m.header.stamp): m for m in images}
    assert set(frames) == {k * T_NS for k in range(0, 11, 2)}  # every 2nd step, t_0..t_10
    assert {stamp_to_ns(m.header.stamp) for m in infos} == set(frames)
    info = infos[0]
    camera = CameraModel(CameraSettings())  # the defaults the node ran with
    assert info.distortion_model == "plumb_bob"
    assert (info.width, info.height) == (camera.width, camera.height)
    np.testing.assert_allclose(np.reshape(info.k, (3, 3)), camera.K)
    for stamp, msg in frames.items():
        assert msg.encoding == "mono8" and msg.step == msg.width == camera.width
        img = np.frombuffer(bytes(msg.data), np.uint8).reshape(msg.height, msg.width)
        fix = fix_from_image(img, camera)
        assert fix is not None, f"no marker found at t = {stamp * 1e-9:.2f} s"
        truth = odometry_to_state(got[stamp])
        assert math.hypot(fix.x - truth[0], fix.y - truth[1]) < 0.01
        assert fix.yaw is not None and abs(wrap_angle(fix.yaw - truth[2])) < 0.1


def test_runaway_publishes_an_error_and_exits_1(ros_domain, node_procs, tmp_path):
    # literal drag: 3 N of surge beats the 1.2 N drag peak, the speed runs away
    proc = start_sim(node_procs, tmp_path, {"lockstep_timeout_s": 20.0})
    with RosTestClient(ros_domain, procs=node_procs) as client:
        pub = client.publisher("thrusters/command", JointState)
        client.subscribe("imu/data", Imu, callback=lambda m: pub.publish(
            command(stamp_to_ns(m.header.stamp), [0.75] * 4)))
        diags = client.subscribe("/diagnostics", DiagnosticArray, qos=diagnostics_qos())
        client.wait_for(lambda: proc.returncode is not None
                        and any(d.status[0].level == b"\x02" for d in diags),
                        timeout=60.0, what="the divergence to stop the simulator",
                        check_procs=False)
    assert proc.returncode == 1
    err = next(d.status[0] for d in diags if d.status[0].level == b"\x02")
    assert "validity envelope" in err.message
    last = proc.output().strip().splitlines()[-1]
    assert last.startswith("simulator: model divergence: surge speed")


def test_lockstep_fails_when_nobody_answers_at_start(ros_domain, node_procs, tmp_path):
    proc = start_sim(node_procs, tmp_path, {"start_timeout_s": 0.5, "start_republish_s": 0.1})
    assert proc.wait(timeout=30.0) == 1
    assert "no thruster command answered the first measurements" in proc.output()


def test_lockstep_first_step_waits_for_the_settle_time(ros_domain, node_procs, tmp_path):
    """With ``sim.start_settle_s`` the answers to the republished t_0 measurements do not
    start the run before that long after the node's start; the first answer after it does.
    The settle time is longer than Fast DDS's first periodic announcement (3 s after a
    participant's creation), which matches the test's client with the simulator when their
    first announcements missed each other: t_0 then arrived 3.1 s after the ready line once,
    when 2.5 s of settle time left 1.5 s for it."""
    settle = 6.0
    proc = start_sim(node_procs, tmp_path, {"start_settle_s": settle, "start_republish_s": 0.1,
                                            "duration_s": 0.25, "lockstep_timeout_s": 20.0})
    ready = time.monotonic()  # the node printed its ready line after its start
    with RosTestClient(ros_domain, procs=node_procs) as client:
        pub = client.publisher("thrusters/command", JointState)
        answered_t0: list[float] = []

        def answer(imu: Imu) -> None:
            stamp = stamp_to_ns(imu.header.stamp)
            if stamp == 0:
                answered_t0.append(time.monotonic())
            pub.publish(command(stamp, thrusts_for(stamp // T_NS)))

        client.subscribe("imu/data", Imu, callback=answer)
        first_step: list[float] = []
        gts = client.subscribe("sim/ground_truth", Odometry, callback=lambda m: (
            first_step.append(time.monotonic()) if stamp_to_ns(m.header.stamp) == T_NS
            else None))
        # answering (spinning) until the last of the five steps
        client.wait_for(lambda: any(stamp_to_ns(m.header.stamp) == 5 * T_NS for m in gts),
                        timeout=30.0, what="the last step's ground truth", check_procs=False)
        assert proc.wait(timeout=20.0) == 0
    # t_0 was answered well before the settle time was over, and the step waited for it.
    # The settle time runs from the node's construction, which precedes the ready line this
    # test sees by the rest of its set-up and the line's polling (57 ms once here, when 50 ms
    # was allowed): 0.3 s allowed; without the settle the step would follow the first answer
    assert answered_t0 and answered_t0[0] < ready + settle - 1.0, (answered_t0[:3], ready)
    assert first_step[0] >= ready + settle - 0.3, first_step[0] - ready
    waited = float(re.search(r"first command after ([\d.]+) s", proc.output()).group(1))
    assert settle <= waited <= settle + 1.0, waited


def test_thruster_command_parsing_maps_names_and_refuses_bad_commands():
    """The simulator's reading of thrusters/command: efforts by name in the geometry's
    order, whatever order they come in; bad commands are refused naming the problem."""
    from bsr_ros.cdr import joint_state_cdr, joint_state_from_cdr
    from bsr_sim.sim_node import parse_thruster_command

    names = ("thruster_1", "thruster_2", "thruster_3", "thruster_4")
    _, got, effort = joint_state_from_cdr(joint_state_cdr(
        5, ("thruster_3", "thruster_1", "thruster_4", "thruster_2"), [3.0, 1.0, 4.0, 2.0]))
    assert parse_thruster_command(got, effort, names).tolist() == [1.0, 2.0, 3.0, 4.0]
    # (the usual command, names in the geometry's order: the short path)
    _, got, effort = joint_state_from_cdr(joint_state_cdr(5, names, [1.0, -2.0, 0.5, -0.0]))
    thrusts = parse_thruster_command(got, effort, names)
    assert thrusts.dtype == np.float64 and [v.hex() for v in thrusts.tolist()] == [
        v.hex() for v in (1.0, -2.0, 0.5, -0.0)]
    for g, e, what in ((names[:3], [0.0] * 3, "missing thruster"),
                       (names + ("thruster_1",), [0.0] * 5, "duplicate names"),
                       (names, [0.0] * 3, "4 names but 3 efforts"),
                       (names[:3], [0.0] * 4, "3 names but 4 efforts"),
                       (names, [0.0, math.nan, 0.0, 0.0], "non-finite thrust"),
                       (list(names), [0.0, 0.0, math.inf, 0.0], "non-finite thrust")):
        with pytest.raises(ValueError, match=what):
            parse_thruster_command(g, e, names)
