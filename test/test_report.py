"""bsr-report: metrics from recordings against independent references.

* Recordings written here from offline closed-loop runs (:func:`bsr_sim.runner.run_closed_loop`)
  must give exactly that run's :func:`bsr_sim.runner.metrics`, and the camera-fix, latency and
  thrust figures that were put into them.
* A recording of a real lockstep launcher run must give the MSE the launcher printed (1e-9).
"""

from __future__ import annotations

import base64
import json
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("rclpy")
pytest.importorskip("mcap_ros2")

from bsr_model import ModelParams  # noqa: E402
from bsr_mpc.mpc import MpcSettings  # noqa: E402
from bsr_mpc.trajectories import make_trajectory  # noqa: E402
from bsr_ros.procs import DomainLease, ProcessGroup, ros_env  # noqa: E402
from bsr_ros.recorder import (  # noqa: E402
    McapBagWriter,
    RecorderSettings,
    message_definition,
    read_recording,
)
from bsr_ros.report import analyze, main  # noqa: E402
from bsr_sim.runner import make_controller, metrics, run_closed_loop  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
NS = "/bsr"
T_NS = 50_000_000
START_NS = 1_000_000_000
CMD_LOG_DELAY_NS = 12_000_000  # command logged 12 ms after its stamp
CMD_WALL_DELAY_NS = 7_000_000  # command published 7 ms after the camera frame
FIX_OFFSET_M = (0.003, 0.004)  # every camera fix 5 mm off the truth


# ----------------------------------------------------------------------------- recordings
def _offline(controller: str, trajectory: str, duration: float):
    p = ModelParams()
    tr = make_trajectory(trajectory)
    ctrl = make_controller(controller, p, MpcSettings(pool_walls=True))
    return tr, p, run_closed_loop(tr, ctrl, p, name=controller, duration=duration)


def _thrusts(tau: np.ndarray) -> list[float]:
    """Any four numbers that depend on the wrench (the report only passes them through)."""
    fu, fr = float(tau[0]), float(tau[1])
    return [fu / 4 + fr, fu / 4 + fr, fu / 4 - fr, fu / 4 - fr]


def _write_bag(directory: Path, run, traj, model: ModelParams, *, states: str = "sim/ground_truth",
               duration_meta: float | None = None, reference: bool = True,
               chunk_size: int = 1 << 20) -> Path:
    """A recording of ``run`` as the suite would publish it (stamps start + k T)."""
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseWithCovarianceStamped, WrenchStamped
    from nav_msgs.msg import Odometry
    from nav_msgs.msg import Path as PathMsg
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import CameraInfo, JointState
    from trajectory_msgs.msg import MultiDOFJointTrajectory

    from bsr_mpc.trajectory_node import reference_to_msg
    from bsr_ros.convert import (
        make_diagnostic_array,
        make_diagnostic_status,
        make_odometry,
        ns_to_stamp,
    )

    params = {"model.drag": model.drag, "model.sample_time": model.T,
              "limits.fu_max": model.fu_max, "limits.fr_max": model.fr_max,
              "limits.dfu_max": model.dfu_max, "limits.dfr_max": model.dfr_max,
              "thrusters.t_min_n": [-3.0] * 4, "thrusters.t_max_n": [3.0] * 4}
    meta = {"label": directory.name, "trajectory": traj.name, "namespace": NS,
            "duration_s": repr(duration_meta or 0.0), "params": json.dumps(params)}
    w = McapBagWriter(directory, RecorderSettings(path=str(directory), fsync=False,
                                                  chunk_size_bytes=chunk_size), metadata=meta)
    types = {"reference/trajectory": MultiDOFJointTrajectory, "reference/path": PathMsg,
             states: Odometry, "cmd/wrench": WrenchStamped, "thrusters/command": JointState,
             "camera/camera_info": CameraInfo,
             "localization/camera_fix": PoseWithCovarianceStamped,
             "/diagnostics": DiagnosticArray}
    ids = {}
    for rel, cls in types.items():
        full = rel if rel.startswith("/") else f"{NS}/{rel}"
        ids[rel] = w.add_topic(full, f"{cls.__module__.split('.')[0]}/msg/{cls.__name__}",
                               message_definition(cls))
    w.start(threaded=False)

    def put(rel: str, msg: Any, log_ns: int, pub_ns: int = 0) -> None:
        w.put(ids[rel], log_ns, pub_ns, serialize_message(msg))

    if reference:
        traj_msg, path_msg = reference_to_msg(traj, model, START_NS)
        put("reference/trajectory", traj_msg, 0)
        put("reference/path", path_msg, 0)
    wall0 = 1_700_000_000_000_000_000
    n = len(run.t)
    for k in range(n + 1):  # the state after the last input too, as the simulator sends it
        stamp = START_NS + k * T_NS
        x = run.x[min(k, n - 1)]
        put(states, make_odometry(stamp, x), stamp)
        if k == n:
            break
        info = CameraInfo()
        info.header.stamp = ns_to_stamp(stamp)
        put("camera/camera_info", info, stamp, wall0 + k * T_NS)
        fix = PoseWithCovarianceStamped()
        fix.header.stamp = ns_to_stamp(stamp)
        fix.pose.pose.position.x = float(x[0] + FIX_OFFSET_M[0])
        fix.pose.pose.position.y = float(x[1] + FIX_OFFSET_M[1])
        put("localization/camera_fix", fix, stamp)
        wr = WrenchStamped()
        wr.header.stamp = ns_to_stamp(stamp)
        wr.wrench.force.x, wr.wrench.torque.z = float(run.tau[k, 0]), float(run.tau[k, 1])
        put("cmd/wrench", wr, stamp)
        diag = make_diagnostic_array(stamp, [make_diagnostic_status(
            f"{NS}/controller", "OK", "tracking",
            {"stamp_ns": stamp, "controller": run.controller, "solver_status": run.status[k],
             "compute_ms": repr(float(run.step_s[k] * 1e3)), "slack": repr(float(run.slack[k]))})])
        put("/diagnostics", diag, stamp)
        cmd = JointState(name=[f"thruster_{i}" for i in range(1, 5)],
                         effort=_thrusts(run.tau[k]))
        cmd.header.stamp = ns_to_stamp(stamp)
        put("thrusters/command", cmd, stamp + CMD_LOG_DELAY_NS,
            wall0 + k * T_NS + CMD_WALL_DELAY_NS)
        if k == 0:  # a repeated answer with other numbers: the first one per stamp counts
            wr.wrench.force.x = 99.0
            put("cmd/wrench", wr, stamp)
    loc = make_diagnostic_array(START_NS + n * T_NS, [make_diagnostic_status(
        f"{NS}/localization", "OK", "tracking",
        {"images": n, "fixes": n, "missed": 2, "filter_camera_rejected": 3})])
    put("/diagnostics", loc, START_NS + n * T_NS)
    w.close()
    return w.file


@pytest.fixture(scope="module")
def line_run():
    return _offline("improved", "pool_line", 6.0)


# ----------------------------------------------------------------------------- offline
@pytest.mark.parametrize("duration_meta", [6.0, None], ids=["recorded duration",
                                                            "duration from the data"])
def test_metrics_equal_the_offline_runners(tmp_path, line_run, duration_meta):
    traj, model, run = line_run
    _write_bag(tmp_path / "rec", run, traj, model, duration_meta=duration_meta)
    a = analyze(tmp_path / "rec")
    ref = metrics(run)
    row = a.row
    np.testing.assert_allclose(row["mse"], ref["mse"], rtol=1e-12, atol=1e-15)
    for key in ("max_abs_tau", "max_abs_dtau"):
        np.testing.assert_allclose(row[key], ref[key], rtol=1e-12)
    for key in ("controller", "trajectory", "drag", "duration_s", "limit_violations",
                "solver_status", "inside_pool", "diverged"):
        assert row[key] == ref[key], key
    for key in ("median", "p99", "max"):
        assert row["step_ms"][key] == pytest.approx(ref["step_ms"][key], rel=1e-12)
    assert row["max_slack"] == pytest.approx(ref["max_slack"], abs=1e-15)
    n = len(run.t)
    assert row["duration_s"] == pytest.approx(6.0) and n == 120
    # what was put in: fixes 5 mm off, n fixes for the n + 1 recorded states
    fix = row["camera_fix"]
    assert fix["count"] == n and fix["rate"] == pytest.approx(n / (n + 1))
    assert fix["rms_m"] == pytest.approx(0.005, abs=1e-12)
    assert fix["max_m"] == pytest.approx(0.005, abs=1e-12)
    assert row["localization"] == {"images": n, "fixes": n, "missed": 2,
                                   "filter_camera_rejected": 3}
    for kind, delay in (("log_time", CMD_LOG_DELAY_NS), ("wall", CMD_WALL_DELAY_NS)):
        lat = row["latency"][kind]
        assert lat["count"] == n
        for q in ("median_ms", "p99_ms", "max_ms"):
            assert lat[q] == pytest.approx(delay * 1e-6, abs=1e-9), (kind, q)
    np.testing.assert_allclose(a.thrusts, [_thrusts(tau) for tau in run.tau], rtol=1e-15)
    np.testing.assert_allclose(a.thrust_t, run.t, atol=1e-12)
    assert a.thruster_names == [f"thruster_{i}" for i in range(1, 5)]
    assert row["state_source"] == "sim/ground_truth" and row["complete"]


def test_odometry_stands_in_for_a_missing_ground_truth(tmp_path, line_run):
    traj, model, run = line_run
    _write_bag(tmp_path / "robot", run, traj, model, states="odom", duration_meta=6.0)
    row = analyze(tmp_path / "robot").row
    assert row["state_source"] == "odom"
    np.testing.assert_allclose(row["mse"], metrics(run)["mse"], rtol=1e-12, atol=1e-15)
    assert row["camera_fix"]["rms_m"] is None  # no truth to compare the fixes with


def test_a_cut_file_reports_what_it_holds(tmp_path, line_run):
    traj, model, run = line_run
    file = _write_bag(tmp_path / "full", run, traj, model, duration_meta=6.0, chunk_size=4096)
    cut = tmp_path / "cut.mcap"
    data = file.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.6)])
    a = analyze(cut, label="cut")
    assert not a.row["complete"]
    k = len(a.run.t)
    assert 30 < k < len(run.t)
    # the samples it holds are the run's first k, with their errors
    np.testing.assert_allclose(a.run.x[:, :2], run.x[:k, :2], rtol=1e-15)
    prefix = run.__class__(**{**run.__dict__, "t": run.t[:k], "x": run.x[:k],
                              "xd": run.xd[:k], "tau": run.tau[:k], "status": run.status[:k],
                              "step_s": run.step_s[:k], "slack": run.slack[:k]})
    np.testing.assert_allclose(a.row["mse"], metrics(prefix)["mse"], rtol=1e-12, atol=1e-15)
    # --repair: the same content as a complete recording
    assert main([str(cut), "--repair", str(tmp_path / "repaired")]) == 0
    fixed = analyze(tmp_path / "repaired")
    assert fixed.row["complete"] and fixed.row["mse"] == a.row["mse"]
    assert read_recording(tmp_path / "repaired").counts() == read_recording(cut).counts()


def test_several_recordings_give_table_4_figure_24_and_one_html_page(tmp_path, capsys):
    dirs, refs = [], {}
    for name in ("traditional", "backstepping", "improved"):
        traj, model, run = _offline(name, "pool_square", 12.0)
        d = tmp_path / f"rec_{name}"
        _write_bag(d, run, traj, model, duration_meta=12.0)
        dirs.append(str(d))
        refs[name] = metrics(run)["mse"]
    labels = ["traditional MPC", "backstepping", "proposed MPC"]
    out = tmp_path / "out"
    assert main([*dirs, "--out", str(out), "--labels", *labels]) == 0
    text = capsys.readouterr().out
    # Table 4: one column per run, rows x, y, theta
    lines = {ln.split()[0]: ln for ln in text.splitlines() if re.match(r"^(x|y|θ) \[", ln)}
    for i, row in enumerate(("x", "y", "θ")):
        values = [float(v) for v in lines[row].split()[2:]]
        assert values == pytest.approx([round(refs[n][i], 4) for n in
                                        ("traditional", "backstepping", "improved")], abs=1e-9)
    assert (out / "comparison_paths.png").is_file()
    page = (out / "report.html").read_text()
    pngs = sorted(out.rglob("*.png"))
    images = re.findall(r'src="data:image/png;base64,([^"]+)"', page)
    # every figure once: per run path, errors, inputs, increments, thrusts, solver; + overlay
    assert len(pngs) == 3 * 6 + 1 and len(images) == len(pngs)
    assert {base64.b64decode(s) for s in images} == {p.read_bytes() for p in pngs}
    for label in labels:
        assert label in page
    assert "Table 4" in page and "Figure 24" in page
    # self-contained: no script, every image inline, no link out
    assert "<script" not in page and "href=" not in page
    assert re.findall(r'src="([a-z]+):', page) == ["data"] * len(images)
    assert main([*dirs, "--json", "--labels", *labels]) == 0
    runs = json.loads(capsys.readouterr().out)["runs"]
    assert [r["label"] for r in runs] == labels
    assert [r["controller"] for r in runs] == ["traditional", "backstepping", "improved"]


def test_bad_input_is_refused_with_one_line(tmp_path, line_run, capsys):
    traj, model, run = line_run
    _write_bag(tmp_path / "noref", run, traj, model, reference=False)
    cases = (
        ([str(tmp_path / "missing")], "does not exist"),
        ([str(tmp_path / "noref")], "no /bsr/reference/trajectory"),
        ([str(tmp_path / "noref"), "--labels", "a", "b"], "--labels gives 2 names for 1"),
        ([str(tmp_path / "noref"), "--duration", "-1"], "--duration must be positive"),
    )
    for argv, message in cases:
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert message in err and len(err.splitlines()) == 1, err


# ----------------------------------------------------------------------------- a real run
#: ``bsr-launch sim`` with ``sim.start_observers`` = argv[1] (monitor + recorders), standing in
#: for the launcher's ``--record`` wiring; see test_recorder.py.
LAUNCH_SHIM = """
import sys
import bsr_ros.launcher as launcher
observers = int(sys.argv[1])
plain = launcher._overrides_yaml
def with_observers(per_node):
    per_node = dict(per_node)
    per_node["simulator"] = {**per_node["simulator"], "sim.start_observers": observers}
    return plain(per_node)
launcher._overrides_yaml = with_observers
sys.exit(launcher.main(sys.argv[2:]))
"""


def _record_launch(tmp: Path) -> tuple[dict[str, Any], Path, Path]:
    from bsr_ros.config_gen import node_specs, render

    cfg = tmp / "cfg.yaml"  # short t_0 republish period: see test_recorder._config
    cfg.write_text(render(node_specs(), values={"simulator": {"sim.start_republish_s": 0.05}}))
    with DomainLease() as did:
        env = ros_env(did)
        group = ProcessGroup(tmp / "logs", env=env)
        try:
            plain, timed = tmp / "plain", tmp / "timed"
            group.start_node("recorder", "bsr_ros.recorder",
                             params={"use_sim_time": True, "record.path": str(plain)})
            group.start_node("timed", "bsr_ros.recorder", remaps={"__node": "timed"},
                             params={"use_sim_time": True, "record.path": str(timed),
                                     "record.duration_s": 5.0, "record.trajectory": "pool_line",
                                     "record.label": "lockstep pool_line"})
            group.wait_ready("recorder", 60)
            group.wait_ready("timed", 60)
            res = subprocess.run(
                [sys.executable, "-c", LAUNCH_SHIM, "3", "sim", "--trajectory", "pool_line",
                 "--duration", "5", "--json", "--config", str(cfg), "--log-dir",
                 str(tmp / "launch")], env=env, cwd=REPO, capture_output=True, text=True,
                timeout=240)
            assert res.returncode == 0, res.stderr[-3000:]
            for name in ("recorder", "timed"):
                assert group[name].stop() == 0, group[name].tail()
        finally:
            group.stop_all()
    return json.loads(res.stdout.strip().splitlines()[-1])["runs"][0], plain, timed


def _has_t0(path: Path) -> bool:
    """The recording has the t_0 ground truth and the t_0 camera fix."""
    topics = [f"{NS}/sim/ground_truth", f"{NS}/localization/camera_fix"]
    rec = read_recording(path, decode=topics)
    return all(any(m.message.header.stamp.sec == 0 and m.message.header.stamp.nanosec == 0
                   for m in rec.on(topic)) for topic in topics)


@pytest.fixture(scope="module")
def launched(tmp_path_factory):
    """A recorded ``bsr-launch sim --trajectory pool_line --duration 5`` run. The simulator's
    start gate can let one observer miss the t_0 state (see test_recorder._config); such a
    run is repeated once, saying so."""
    for attempt in range(2):
        tmp = tmp_path_factory.mktemp(f"launch{attempt}")
        t0 = time.monotonic()
        row, plain, timed = _record_launch(tmp)
        complete = row["duration_s"] == pytest.approx(5.0) and _has_t0(plain) and _has_t0(timed)
        print(f"lockstep run {attempt}: {time.monotonic() - t0:.1f} s wall, every observer "
              f"got t_0: {complete}")
        if complete:
            return row, plain, timed
    pytest.fail("twice an observer missed the t_0 state of the lockstep run")


def test_report_of_a_lockstep_run_equals_the_launchers_metrics(launched):
    row, plain, timed = launched
    for path in (plain, timed):  # duration inferred / recorded by the recorder
        rep = analyze(path).row
        np.testing.assert_allclose(rep["mse"], row["mse"], rtol=0, atol=1e-9)
        for key in ("max_abs_tau", "max_abs_dtau"):
            np.testing.assert_allclose(rep[key], row[key], rtol=0, atol=1e-12)
        for key in ("duration_s", "limit_violations", "solver_status", "controller",
                    "inside_pool", "step_ms", "max_slack"):
            assert rep[key] == row[key], key
        assert rep["camera_fix"] == pytest.approx(row["camera_fix"], abs=1e-12)
    rep = analyze(timed).row
    assert rep["trajectory"] == "pool_line" and rep["label"] == "lockstep pool_line"
    print(f"launcher MSE {row['mse']}, report MSE {rep['mse']}, latency {rep['latency']}")
    # lockstep: the camera frame to thruster command chain on the wall clock
    assert rep["latency"]["wall"]["count"] == 100
    assert 0 < rep["latency"]["wall"]["median_ms"] < 1000


def test_bsr_report_command_line_on_the_run(launched, tmp_path):
    row, plain, _ = launched
    res = subprocess.run([sys.executable, "-m", "bsr_ros.report", str(plain), "--json",
                          "--out", str(tmp_path / "out")], capture_output=True, text=True,
                         timeout=120, cwd=REPO)
    assert res.returncode == 0, res.stderr
    rep = json.loads(res.stdout)["runs"][0]
    np.testing.assert_allclose(rep["mse"], row["mse"], rtol=0, atol=1e-9)
    assert (tmp_path / "out" / "report.html").is_file()
    assert len(list((tmp_path / "out").rglob("*.png"))) == 6
    shutil.rmtree(tmp_path / "out")
