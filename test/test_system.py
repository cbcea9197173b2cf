"""The whole suite as separate node processes over DDS (topic level).

The launcher (``bsr-launch sim``) runs the five nodes in lockstep; the realtime tests start the
graph themselves so that they can kill the controller or cut the camera stream between the
simulator and the localization.
"""

from __future__ import annotations

import csv
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rclpy")

import rosproc  # noqa: E402

from bsr_model import ModelParams  # noqa: E402
from bsr_mpc.mpc import MpcSettings  # noqa: E402
from bsr_mpc.trajectories import make_trajectory  # noqa: E402
from bsr_ros.config_gen import node_specs, render  # noqa: E402
from bsr_sim.runner import make_controller, metrics, run_closed_loop  # noqa: E402

ros_domain = rosproc.ros_domain
node_procs = rosproc.node_procs
RosTestClient = rosproc.RosTestClient

REPO = Path(__file__).resolve().parents[1]


def _config(tmp_path: Path, name: str, values: dict[str, dict[str, object]]) -> Path:
    path = tmp_path / name
    path.write_text(render(node_specs(), values=values))
    return path


def _launch(env: dict[str, str], *args: str, timeout: float = 240.0) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "bsr_ros.launcher", "sim", *args]
    return subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout,
                          cwd=REPO)


def _offline_mse(name: str, speed: float) -> np.ndarray:
    p = ModelParams()
    tr = make_trajectory(name, speed=speed)
    run = run_closed_loop(tr, make_controller("improved", p, MpcSettings(pool_walls=True)), p)
    return np.array(metrics(run)["mse"])


@pytest.mark.parametrize("noisy", [False, True], ids=["noise-free camera", "configured noise"])
def test_lockstep_graph_tracks_the_pool_square_like_the_offline_runner(ros_domain, tmp_path,
                                                                       noisy):
    values = {} if noisy else {"simulator": {"render.noise_std": 0.0,
                                             "render.blur_sigma_px": 0.0}}
    cfg = _config(tmp_path, "cfg.yaml", values)
    res = _launch(ros_domain, "--trajectory", "pool_square", "--speed", "0.2", "--json",
                  "--config", str(cfg), "--log-dir", str(tmp_path / "logs"))
    assert res.returncode == 0, res.stderr[-3000:]
    run = json.loads(res.stdout.strip().splitlines()[-1])["runs"][0]
    offline = _offline_mse("pool_square", 0.2)
    mse = np.array(run["mse"])
    assert np.all(mse <= 1.5 * offline), (mse, offline)
    assert run["duration_s"] == pytest.approx(40.0, abs=0.06)
    p = ModelParams()
    assert run["max_abs_tau"][0] <= p.fu_max + 1e-9 and run["max_abs_tau"][1] <= p.fr_max + 1e-9
    assert run["limit_violations"] == 0
    assert run["solver_status"].get("solved", 0) >= 0.99 * 800
    assert run["inside_pool"]
    fix = run["camera_fix"]
    assert fix["rate"] >= 0.99
    assert fix["rms_m"] <= (0.03 if noisy else 0.01), fix


def _ground_truth(out: Path) -> np.ndarray:
    (csv_path,) = out.glob("*.csv")
    with csv_path.open() as fh:
        rows = list(csv.DictReader(fh))
    return np.array([[float(r[k]) for k in ("t", "x", "y", "theta", "u", "r")] for r in rows])


def test_lockstep_runs_are_deterministic_for_a_seed(ros_domain, tmp_path):
    cfg = _config(tmp_path, "cfg.yaml", {"simulator": {"sim.disturbance.enabled": True}})
    outs = []
    # the second run with the loop under SCHED_FIFO (BSR_LOCKSTEP_FIFO=1): scheduling changes
    # when things run, never what they compute
    for k, env in enumerate((ros_domain, dict(ros_domain, BSR_LOCKSTEP_FIFO="1"))):
        out = tmp_path / f"out{k}"
        res = _launch(env, "--trajectory", "pool_line", "--duration", "6", "--seed", "7",
                      "--config", str(cfg), "--out", str(out), "--json",
                      "--log-dir", str(tmp_path / f"logs{k}"))
        assert res.returncode == 0, res.stderr[-3000:]
        outs.append(_ground_truth(out))
    assert outs[0].shape == outs[1].shape and outs[0].shape[0] == 120
    np.testing.assert_array_equal(outs[0], outs[1])
    # and the seed matters: the disturbance is really there
    res = _launch(ros_domain, "--trajectory", "pool_line", "--duration", "6", "--seed", "8",
                  "--config", str(cfg), "--out", str(tmp_path / "out2"), "--json",
                  "--log-dir", str(tmp_path / "logs2"))
    assert res.returncode == 0, res.stderr[-3000:]
    assert not np.array_equal(_ground_truth(tmp_path / "out2"), outs[0])


def test_launcher_refuses_bad_input_with_one_line(ros_domain, tmp_path):
    res = _launch(ros_domain, "--trajectory", "paper_line", "--drag", "fossen")
    assert res.returncode == 2
    assert "infeasible" in res.stderr and "surge force" in res.stderr
    bad = tmp_path / "bad.yaml"
    bad.write_text('"/**/controller":\n  ros__parameters:\n    mpc.npp: 3\n')
    res = _launch(ros_domain, "--trajectory", "pool_line", "--config", str(bad),
                  "--log-dir", str(tmp_path / "logs"))
    assert res.returncode != 0
    assert "mpc.npp" in res.stderr


def test_realtime_launch_runs_the_reference_and_counts_its_cycles(ros_domain, tmp_path):
    """``bsr-launch sim --realtime`` end to end (loop nodes under SCHED_FIFO where permitted,
    the CPU wake-up latency request held): the run is the reference's ``--duration`` at
    20 Hz, every cycle of it answered or counted missed, the robot tracking inside the pool.
    No timing is asserted (bench/graph.py measures it)."""
    logs = tmp_path / "logs"
    res = _launch(ros_domain, "--trajectory", "pool_line", "--speed", "0.1", "--realtime",
                  "--duration", "4", "--json", "--log-dir", str(logs), timeout=180.0)
    assert res.returncode == 0, res.stderr[-2000:]
    row = json.loads(res.stdout.strip().splitlines()[-1])["runs"][0]
    t = row["timing"]
    assert 75 <= t["cycles"] <= 81, t  # 4 s at 20 Hz, both ends in
    assert t["latency_ms"] is not None and 0 <= t["missed_cycles"] <= t["cycles"]
    # a command reaches the monitor's DDS reader before its callback runs
    assert t["callback_latency_ms"]["median"] >= t["latency_ms"]["median"] > 0
    assert "monitor: SCHED_FIFO" not in res.stderr or "not applied" in res.stderr
    assert all(0.0 <= s <= 4.05 for s in t["missed_at_s"]), t
    assert row["inside_pool"]
    for name in ("simulator", "localization", "controller", "thruster_driver"):
        log = (logs / f"{name}.log").read_text()
        assert "crashed" not in log, log[-1000:]
    # the reference starts DISCOVERY_SETTLE_S after the controller's first answer (the
    # config's 1 s is shorter): published at that answer, it says its start time
    from bsr_ros.launcher import DISCOVERY_SETTLE_S

    pub = re.search(r"\[(\d+\.\d+)\] \[bsr\.trajectory_publisher\]: published .* start at "
                    r"(\d+\.\d+) s", (logs / "trajectory_publisher.log").read_text())
    assert pub, (logs / "trajectory_publisher.log").read_text()[-1000:]
    ahead = float(pub.group(2)) - float(pub.group(1))
    assert DISCOVERY_SETTLE_S - 0.5 <= ahead <= DISCOVERY_SETTLE_S + 0.01, ahead


# ----------------------------------------------------------------------------- realtime
def _start_realtime_graph(procs, tmp_path: Path, trajectory: str = "pool_line") -> Path:
    tr = make_trajectory(trajectory)
    cfg = _config(tmp_path, "rt.yaml", {
        "simulator": {"sim.mode": "realtime", "sim.initial_state": [float(v) for v in tr.x0]},
        "trajectory_publisher": {"trajectory.name": trajectory},
        "controller": {"mpc.pool_walls": True},
    })
    remap = {"camera/image_raw": "camera/image_sim"}
    procs.start_node("thruster_driver", "bsr_thrusters.driver_node", params_files=[cfg])
    procs.start_node("controller", "bsr_mpc.controller_node", params_files=[cfg])
    procs.start_node("localization", "bsr_localization.localization_node", params_files=[cfg])
    procs.start_node("trajectory_publisher", "bsr_mpc.trajectory_node", params_files=[cfg])
    procs.start_node("simulator", "bsr_sim.sim_node", params_files=[cfg], remaps=remap)
    for name in ("thruster_driver", "controller", "localization", "trajectory_publisher",
                 "simulator"):
        procs.wait_ready(name, timeout=60)
    return cfg


class _Relay:
    """Forwards the simulator's images to the localization while ``on``."""

    def __init__(self, client) -> None:
        from sensor_msgs.msg import Image

        from bsr_ros.qos import sensor_qos

        self.on = True
        self.pub = client.publisher("camera/image_raw", Image, qos=sensor_qos())
        self.last_forward = time.monotonic()

        def fwd(msg):
            if self.on:
                self.pub.publish(msg)
                self.last_forward = time.monotonic()

        client.node.create_subscription(Image, "camera/image_sim", fwd, sensor_qos())


def test_stale_camera_stops_thrust_and_tracking_resumes(ros_domain, node_procs, tmp_path):
    from geometry_msgs.msg import WrenchStamped

    _start_realtime_graph(node_procs, tmp_path)
    with RosTestClient(ros_domain, procs=node_procs) as client:
        relay = _Relay(client)
        wrenches: list[tuple[float, float, float]] = []

        def on_wrench(msg):
            wrenches.append((time.monotonic(), msg.wrench.force.x, msg.wrench.torque.z))

        client.node.create_subscription(WrenchStamped, "cmd/wrench", on_wrench, 50)
        client.wait_for(lambda: any(abs(w[1]) > 1e-3 for w in wrenches), timeout=30,
                        what="the controller commanding thrust")
        client.spin_for(1.0)
        relay.on = False
        t_cut = relay.last_forward
        n_before = len(wrenches)
        client.wait_for(lambda: any(w[1] == 0.0 and w[2] == 0.0 for w in wrenches[n_before:]),
                        timeout=2.0, what="a zero wrench after the images stopped")
        t_zero = next(w[0] for w in wrenches[n_before:] if w[1] == 0.0 and w[2] == 0.0)
        assert t_zero - t_cut <= 0.25 + 0.1, t_zero - t_cut  # stale limit + one check period
        client.spin_for(1.0)
        assert all(w[1] == 0.0 and w[2] == 0.0 for w in wrenches if w[0] >= t_zero)
        relay.on = True
        t_back = time.monotonic()
        client.wait_for(lambda: any(w[0] > t_back and abs(w[1]) > 1e-3 for w in wrenches),
                        timeout=10, what="thrust after the images resumed")


def test_killing_the_controller_brings_the_thrusters_to_neutral(ros_domain, node_procs,
                                                                tmp_path):
    """Neutral within cmd_timeout + 50 ms of the SIGKILL. The bound is tight against this
    machine's occasional whole-machine stalls (0.3-1 s, every process at once): a measurement
    during which the test's own stall watch saw the machine stop is repeated (at most twice,
    on a fresh graph) and reported; a slow neutral on a running machine fails at once."""
    watch = rosproc.StallWatch()
    try:
        for attempt in range(3):
            if attempt:
                node_procs.stop_all()
                node_procs.procs.clear()
            t_kill, t_neutral = _kill_controller_and_wait_for_neutral(ros_domain, node_procs,
                                                                      tmp_path)
            delay = t_neutral - t_kill
            stall = watch.spoiled(t_kill, t_neutral)
            if delay <= 0.25 + 0.05 or not stall:
                break
            print(f"attempt {attempt + 1}: neutral after {delay:.3f} s, but the machine stalled "
                  f"for {stall:.3f} s meanwhile; measuring again")
        assert delay <= 0.25 + 0.05, (delay, f"machine stall {stall:.3f} s")
    finally:
        watch.close()


def _kill_controller_and_wait_for_neutral(ros_domain, node_procs, tmp_path
                                          ) -> tuple[float, float]:
    from sensor_msgs.msg import JointState

    _start_realtime_graph(node_procs, tmp_path)
    with RosTestClient(ros_domain, procs=node_procs) as client:
        _Relay(client)
        cmds: list[tuple[float, list[float]]] = []
        client.node.create_subscription(
            JointState, "thrusters/command",
            lambda m: cmds.append((time.monotonic(), list(m.effort))), 50)
        client.wait_for(lambda: any(max(abs(e) for e in c[1]) > 1e-3 for c in cmds),
                        timeout=30, what="non-zero thrust")
        client.spin_for(0.5)
        os.kill(node_procs["controller"].pid, signal.SIGKILL)
        t_kill = time.monotonic()
        client.wait_for(lambda: any(c[0] > t_kill and all(e == 0.0 for e in c[1])
                                    for c in cmds), timeout=5, what="neutral thrust",
                        check_procs=False)
        t_neutral = next(c[0] for c in cmds if c[0] > t_kill and all(e == 0.0 for e in c[1]))
        client.spin_for(0.5, check_procs=False)
        assert all(all(e == 0.0 for e in c[1]) for c in cmds if c[0] > t_neutral)
    return t_kill, t_neutral


def test_recorded_run_reports_the_same_metrics_as_the_launcher(ros_domain, tmp_path):
    rec = tmp_path / "rec"
    res = _launch(ros_domain, "--trajectory", "pool_line", "--duration", "5", "--json",
                  "--record", str(rec), "--log-dir", str(tmp_path / "logs"))
    assert res.returncode == 0, res.stderr[-3000:]
    launched = json.loads(res.stdout.strip().splitlines()[-1])["runs"][0]
    rep = subprocess.run([sys.executable, "-m", "bsr_ros.report", str(rec), "--json"],
                         capture_output=True, text=True, timeout=120)
    assert rep.returncode == 0, rep.stderr
    reported = json.loads(rep.stdout)["runs"][0]
    np.testing.assert_allclose(reported["mse"], launched["mse"], rtol=0, atol=1e-9)
    assert reported["max_abs_tau"] == pytest.approx(launched["max_abs_tau"], abs=1e-12)
    # and a recording into a non-empty directory is refused up front, in one line
    res = _launch(ros_domain, "--trajectory", "pool_line", "--record", str(rec))
    assert res.returncode == 2 and "not an empty directory" in res.stderr
