"""``bsr-identify`` (bsr_sim.identify_cli) on simulated identification runs.

The reference is the plant the data came from: the paper's literal model, driven open loop by
the pool excitation (bsr_mpc.excitation) through ``bsr_sim.sim_core.Simulator`` with its IMU
yaw noise (0.005 rad) and 3 mm camera-like position noise at 20 Hz, logged in the CSV format
of ``bsr-simulate --out``. The re-identified model is then judged by what it is for: an
improved MPC built on it must track the pool square as well as one built on the true model.
"""

from __future__ import annotations

import csv
import json
import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from bsr_model.dynamics import rk4_step
from bsr_model.params import ModelParams
from bsr_mpc.excitation import plan_excitation
from bsr_mpc.mpc import MpcSettings
from bsr_mpc.trajectories import make_trajectory
from bsr_sim.identify_cli import _yaml_float, main
from bsr_sim.runner import make_controller, metrics, run_closed_loop, write_outputs
from bsr_sim.sim_core import SimSettings, Simulator

TRUE = ModelParams()
NAMES = ("a1", "a2", "a3", "b1", "b2", "b3")
HEADER = ["t", "x", "y", "theta", "u", "r", "x_d", "y_d", "theta_d", "u_d", "r_d", "Fu", "Fr",
          "status", "step_ms"]
POS_STD = 0.003


def _write_csv(path: Path, t, x, y, theta, u, r, ref, tau) -> None:
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(HEADER)
        for k in range(len(t)):
            w.writerow([f"{t[k]:.4f}", f"{x[k]:.6f}", f"{y[k]:.6f}", f"{theta[k]:.6f}",
                        f"{u[k]:.6g}", f"{r[k]:.6g}", *(f"{v:.6g}" for v in ref[k]),
                        f"{tau[k, 0]:.9g}", f"{tau[k, 1]:.9g}", "open_loop", "0.0"])


def _cli(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "bsr_sim.identify_cli", *args],
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def noisy_run(tmp_path_factory) -> Path:
    """120 s excitation, simulated with IMU noise; camera-like noise on the positions."""
    plan = plan_excitation(120.0, TRUE, seed=0)
    sim = Simulator(TRUE, SimSettings(initial_state=tuple(plan.x0), seed=3))
    rng = np.random.default_rng(11)
    n = plan.tau.shape[0]
    rows = np.empty((n, 6))
    for k in range(n):
        yaw, rate = sim.imu()               # yaw in (-pi, pi], 0.005 rad noise
        s = sim.state
        rows[k] = (sim.t, s[0] + rng.normal(0.0, POS_STD), s[1] + rng.normal(0.0, POS_STD),
                   yaw, s[3], rate)
        sim.make_step_wrench(plan.tau[k])
    path = tmp_path_factory.mktemp("ident") / "excitation.csv"
    _write_csv(path, *rows.T, plan.states[:n], plan.tau)
    return path


@pytest.fixture(scope="module")
def identified(noisy_run, tmp_path_factory):
    out = tmp_path_factory.mktemp("model") / "model.yaml"
    proc = _cli(str(noisy_run), "--out", str(out), "--json", "--skip-poorly-determined")
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout), out, proc.stderr


def test_recovers_the_model_from_a_noisy_excitation_run(identified):
    summary, out, stderr = identified
    est = summary["estimates"]
    err = {k: (est[k]["value"] - getattr(TRUE, k)) / abs(getattr(TRUE, k)) for k in NAMES}
    z = {k: (est[k]["value"] - getattr(TRUE, k)) / est[k]["std"] for k in NAMES}
    print("error [%]", {k: round(100 * v, 2) for k, v in err.items()})
    print("z", {k: round(v, 2) for k, v in z.items()}, "flagged", summary["poorly_determined"])
    for k in ("b1", "b2", "b3", "a2"):
        assert abs(err[k]) < 0.05, (k, err[k])
        assert not est[k]["poorly_determined"]
    for k in ("a1", "a3"):  # honest: true value within 3 reported sigma, or flagged
        assert abs(z[k]) <= 3.0 or est[k]["poorly_determined"], (k, err[k], z[k])
    assert summary["excitation_ok"]
    assert summary["samples"] == 2400 and summary["sample_time_s"] == pytest.approx(0.05)
    # the measurement noise was found in the data
    assert summary["equations"]["surge"]["noise_std"] == pytest.approx(POS_STD, rel=0.2)
    assert summary["equations"]["yaw"]["noise_std"] == pytest.approx(0.005, rel=0.2)
    for q in summary["equations"].values():
        assert q["r2"] > 0.999
    # every flagged parameter is warned about
    for k in summary["poorly_determined"]:
        assert f"{k} is poorly determined" in stderr


def test_written_model_loads_and_keeps_base_values_for_flagged(identified):
    summary, out, _ = identified
    m = ModelParams.from_yaml(out)
    doc = yaml.safe_load(out.read_text())
    assert set(doc) == {"/**"} and set(doc["/**"]["ros__parameters"]) == {"model"}
    assert m.drag == "literal"
    for k in NAMES:
        if summary["estimates"][k]["poorly_determined"]:
            assert getattr(m, k) == getattr(TRUE, k)
        else:
            assert getattr(m, k) == pytest.approx(summary["estimates"][k]["value"], rel=1e-6)
    assert summary["kept_base"] == sorted(summary["poorly_determined"])


def test_reidentified_model_tracks_the_pool_square_like_the_true_model(identified):
    _, out, _ = identified
    model = ModelParams.from_yaml(out)
    ref = make_trajectory("pool_square")
    mse = {}
    for tag, p in (("true", TRUE), ("identified", model)):
        ctrl = make_controller("improved", p, MpcSettings(pool_walls=True))
        run = run_closed_loop(ref, ctrl, p, plant=TRUE)
        m = metrics(run)
        assert not run.diverged and m["inside_pool"]
        mse[tag] = np.array(m["mse"])
    print("pool_square MSE true", mse["true"].round(5), "identified",
          mse["identified"].round(5))
    assert np.all(mse["identified"] <= 1.10 * mse["true"])


def test_human_readable_report(noisy_run):
    proc = _cli(str(noisy_run))
    assert proc.returncode == 0, proc.stderr
    text = proc.stdout
    assert "2400 samples, 120.0 s, T = 0.050 s (20.0 Hz)" in text
    for k in NAMES:
        assert f"\n{k} " in text
    assert "yaw   (a1, a2, a3): R^2" in text and "surge (b1, b2, b3): R^2" in text


def test_reads_the_runner_csv_and_ignores_the_logged_speeds(tmp_path):
    """A noise-free open-loop run through the offline runner's own CSV writer: all six
    parameters come back; corrupting the logged u, r columns changes nothing."""
    plan = plan_excitation(60.0, TRUE, seed=5)
    run = run_closed_loop(plan.reference(), plan.controller(), TRUE, name="open_loop")
    csv_path = next(p for p in write_outputs(run, tmp_path) if p.suffix == ".csv")
    proc = _cli(str(csv_path), "--json")
    assert proc.returncode == 0, proc.stderr
    a = json.loads(proc.stdout)["estimates"]
    for k in ("a1", "a2", "b1", "b2", "b3"):
        assert a[k]["value"] == pytest.approx(getattr(TRUE, k), rel=0.01), k
    rows = list(csv.reader(csv_path.open()))
    for row in rows[1:]:
        row[4], row[5] = "9.0", "-9.0"
    bad = tmp_path / "corrupted_speeds.csv"
    with bad.open("w", newline="") as fh:
        csv.writer(fh).writerows(rows)
    proc = _cli(str(bad), "--json")
    b = json.loads(proc.stdout)["estimates"]
    for k in NAMES:
        assert b[k]["value"] == a[k]["value"]


def test_warns_when_the_data_lack_excitation(tmp_path, capsys):
    """Constant thrust: the robot circles at one speed and one yaw rate."""
    n = 1200
    tau = np.c_[np.full(n, 0.5), np.full(n, 0.03)]
    p = TRUE
    X = np.empty((n, 5))
    x = np.array([1.75, 1.25, 0.0, 0.0, 0.0])
    for k in range(n):
        X[k] = x
        x = rk4_step(x, tau[k], p.T, p)
    t = p.T * np.arange(n)
    path = tmp_path / "constant.csv"
    _write_csv(path, t, X[:, 0], X[:, 1], X[:, 2], X[:, 3], X[:, 4], X, tau)
    assert main([str(path), "--json"]) == 0
    cap = capsys.readouterr()
    summary = json.loads(cap.out)
    assert not summary["excitation_ok"]
    assert "lack excitation" in cap.err
    assert set(summary["poorly_determined"]) == set(NAMES)


def test_fossen_export_refuses_a_falling_drag(noisy_run, tmp_path, capsys):
    out = tmp_path / "m.yaml"
    assert main([str(noisy_run), "--out", str(out), "--drag", "fossen", "--json"]) == 1
    err = capsys.readouterr().err
    assert "cannot write the model" in err and "b3" in err and "fossen" in err
    assert not out.exists()


@pytest.mark.parametrize("content, match", [
    (None, "does not exist"),
    ("t,x,y,theta,Fu\n0,0,0,0,0\n", "lacks the column.*Fr"),
    ("t,x,y,theta,Fu,Fr\n0,0,0,0,0,0\n0.05,0,zero,0,0,0\n", "line 3: column y"),
    ("t,x,y,theta,Fu,Fr\n0,0,0,0,0,0\n0.05,0,0,0,0,0\n", "has 2 data rows"),
    ("t,x,y,theta,Fu,Fr\n" + "".join(f"{0.05 * k},0,0,0,0,0\n" for k in range(50)),
     "record too short"),
    ("t,x,y,theta,Fu,Fr\n" + "".join(f"{0.05 * (k % 30)},0,0,0,0,0\n" for k in range(200)),
     "strictly increasing"),
])
def test_bad_sources_are_refused(tmp_path, capsys, content, match):
    path = tmp_path / "run.csv"
    if content is not None:
        path.write_text(content)
    assert main([str(path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("bsr-identify: ") and len(err.strip().splitlines()) == 1
    assert re.search(match, err), err


def test_unsupported_kinds_are_refused(tmp_path, capsys):
    path = tmp_path / "run.bag"
    path.write_bytes(b"\x00")
    assert main([str(path)]) == 2
    assert "unknown source kind '.bag'" in capsys.readouterr().err
    path = tmp_path / "run.mcap"
    path.write_bytes(b"not an mcap file")
    assert main([str(path)]) == 2
    assert "MCAP" in capsys.readouterr().err


def test_yaml_floats_stay_floats():
    for v in (1e-5, -3.2702e-4, 4.818, 1e20, -2.5e-12, 100.0):
        s = _yaml_float(v)
        assert isinstance(yaml.safe_load(s), float), s
        assert math.isclose(yaml.safe_load(s), v, rel_tol=1e-6)


def _write_recording(directory: Path, duration_s: float = 120.0, seed: int = 0) -> None:
    """A recording as the recorder writes it (real CDR, real MCAP writer) of a lockstep
    excitation run: camera fixes with 3 mm noise (2 % of the frames missed), IMU yaw with the
    simulator's noise, the applied wrench, and a cmd/wrench that is deliberately wrong (twice
    the applied one) to show which one is used. The t_0 messages are republished three
    times, as the lockstep start does."""
    from geometry_msgs.msg import PoseWithCovarianceStamped, WrenchStamped
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import Imu

    from bsr_ros.recorder import McapBagWriter, RecorderSettings, message_definition

    plan = plan_excitation(duration_s, TRUE, seed=seed)
    sim = Simulator(TRUE, SimSettings(initial_state=tuple(plan.x0), seed=seed + 7))
    rng = np.random.default_rng(seed + 70)
    w = McapBagWriter(directory, RecorderSettings(path=str(directory), fsync=False))
    cid = {
        "fix": w.add_topic("/bsr/localization/camera_fix",
                           "geometry_msgs/msg/PoseWithCovarianceStamped",
                           message_definition(PoseWithCovarianceStamped)),
        "imu": w.add_topic("/bsr/imu/data", "sensor_msgs/msg/Imu", message_definition(Imu)),
        "applied": w.add_topic("/bsr/thrusters/wrench_applied", "geometry_msgs/msg/WrenchStamped",
                               message_definition(WrenchStamped)),
        "cmd": w.add_topic("/bsr/cmd/wrench", "geometry_msgs/msg/WrenchStamped",
                           message_definition(WrenchStamped)),
    }
    w.start(threaded=False)

    def stamp(msg, ns):
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(ns, 1_000_000_000)
        msg.header.frame_id = "pool"
        return msg

    base_ns = 1_000_000_000  # sim time starts at 1 s
    for k in range(plan.tau.shape[0]):
        ns = base_ns + k * 50_000_000
        yaw, _ = sim.imu()
        s = sim.state
        fix = PoseWithCovarianceStamped()
        fix.pose.pose.position.x = float(s[0] + rng.normal(0.0, POS_STD))
        fix.pose.pose.position.y = float(s[1] + rng.normal(0.0, POS_STD))
        fix.pose.pose.orientation.z, fix.pose.pose.orientation.w = 0.0, 1.0  # unused
        imu = Imu()
        imu.orientation.z, imu.orientation.w = math.sin(yaw / 2.0), math.cos(yaw / 2.0)
        out = []
        for key, tau in (("applied", plan.tau[k]), ("cmd", 2.0 * plan.tau[k])):
            msg = WrenchStamped()
            msg.wrench.force.x, msg.wrench.torque.z = float(tau[0]), float(tau[1])
            out.append((key, msg))
        msgs = [("imu", imu)] + ([] if (k > 0 and rng.random() < 0.02) else [("fix", fix)])
        for _ in range(3 if k == 0 else 1):
            for key, msg in msgs + out:
                w.put(cid[key], ns, ns, serialize_message(stamp(msg, ns)))
        sim.make_step_wrench(plan.tau[k])
    w.close()


def test_identifies_from_an_mcap_recording(tmp_path):
    pytest.importorskip("rclpy")
    pytest.importorskip("mcap_ros2")
    rec_dir = tmp_path / "excitation_run"
    _write_recording(rec_dir)
    out = tmp_path / "model.yaml"
    proc = _cli(str(rec_dir), "--json", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    est = summary["estimates"]
    err = {k: (est[k]["value"] - getattr(TRUE, k)) / abs(getattr(TRUE, k)) for k in NAMES}
    print("MCAP: error [%]", {k: round(100 * v, 2) for k, v in err.items()},
          "samples", summary["samples"])
    assert "camera_fix" in summary["source"] and "wrench_applied" in summary["source"]
    assert 2300 < summary["samples"] < 2400      # the missed frames are gone, t_0 once
    for k in ("b1", "b2", "b3", "a2"):
        assert abs(err[k]) < 0.05, (k, err[k])
    for k in ("a1", "a3"):
        z = (est[k]["value"] - getattr(TRUE, k)) / est[k]["std"]
        assert abs(z) <= 3.0 or est[k]["poorly_determined"], (k, z)
    ModelParams.from_yaml(out)
    # the same through the .mcap file itself
    mcap_file = next(rec_dir.glob("*.mcap"))
    proc = _cli(str(mcap_file), "--json")
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["estimates"]["b2"] == est["b2"]


def test_mcap_without_positions_is_refused(tmp_path, capsys):
    pytest.importorskip("rclpy")
    pytest.importorskip("mcap_ros2")
    from geometry_msgs.msg import WrenchStamped
    from rclpy.serialization import serialize_message

    from bsr_ros.recorder import McapBagWriter, RecorderSettings, message_definition

    d = tmp_path / "no_fixes"
    w = McapBagWriter(d, RecorderSettings(path=str(d), fsync=False))
    cid = w.add_topic("/bsr/cmd/wrench", "geometry_msgs/msg/WrenchStamped",
                      message_definition(WrenchStamped))
    w.start(threaded=False)
    w.put(cid, 1, 1, serialize_message(WrenchStamped()))
    w.close()
    assert main([str(d)]) == 2
    assert "no localization/camera_fix or odom messages" in capsys.readouterr().err
