"""``bsr-report``: the paper's metrics and figures from recordings of the suite.

::

    bsr-report RECORDING [RECORDING ...] [--out DIR] [--json] [--labels A B ...]
               [--duration S] [--namespace /bsr]
    bsr-report RECORDING --repair DIR     # a killed recording as a complete one

A RECORDING is what :mod:`bsr_ros.recorder` writes (a rosbag2 directory with one ``.mcap``)
or an ``.mcap`` file (also one without footer, from a killed recorder). Nothing here needs
ROS: messages are decoded from the schemas stored in the file.

Per recording (computed as ``bsr-launch sim`` computes them, with
:func:`bsr_sim.runner.metrics` on a :class:`~bsr_sim.runner.RunResult` built the same way)
    * MSE of x, y, theta of ``sim/ground_truth`` -- or of ``odom`` when there is no ground
      truth (a run on the robot) -- against the reference of ``reference/trajectory``, over
      the samples whose stamp minus the reference start lies in ``[0, duration)``; the
      duration is ``--duration``, else the recorder's ``record.duration_s``, else the
      reference's duration cut to the last recorded sample;
    * max |tau| and |dtau| of the first ``cmd/wrench`` per stamp, limit violations;
    * solver statistics from the controller's per-step ``/diagnostics`` statuses (values
      ``stamp_ns``, ``solver_status``, ``compute_ms``, ``slack``);
    * camera fixes (``localization/camera_fix``) against the ground truth at the same stamps
      (count, RMS, max, rate) and the localization's rejection counters (its last
      ``/diagnostics`` status: ``filter_camera_rejected``, ``missed``, ``bad_images``, ...);
    * latency from the image stamp to the thruster command carrying it:
      ``log_time - header.stamp`` of ``thrusters/command`` (node clock of the recorder: real
      latency in a real-time run, sim time in lockstep) and, on the publishers' system clocks,
      the command's DDS publish time minus that of the ``camera/camera_info`` of the same
      stamp (``wall``; meaningful in both modes).

``--out DIR`` writes per run (``DIR/<label>/``) the CSV and paper-style figures of
:func:`bsr_sim.runner.write_outputs` plus thrusts per thruster and the solver's compute time
and slack, and ``DIR/report.html``: one self-contained page (images inlined as base64) with
every table and figure. With several recordings it adds the Table 4 style comparison (MSE of
x, y, theta per run) and the overlaid paths of Figure 24 (``DIR/comparison_paths.png``).

Exit status: 0 on success; 2 on bad input (no recording, no reference in it, labels that do
not match) with one line on stderr.
"""

from __future__ import annotations

import argparse
import base64
import html
import json
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from bsr_model.config import ConfigError
from bsr_model.params import ModelParams
from bsr_sim.runner import (
    RunResult,
    format_table,
    metrics,
    run_from_stamps,
    window_stamps,
    write_outputs,
)

from .convert import (
    ControllerSteps,
    controller_step,
    odometry_to_state,
    quaternion_to_yaw,
    stamp_to_ns,
)
from .recorder import (
    METADATA_NAME,
    Recording,
    RecordingError,
    read_recording,
    repair_recording,
)

__all__ = [
    "ReportError",
    "RunAnalysis",
    "analyze",
    "analyze_recording",
    "comparison_table",
    "main",
    "write_report",
]

_NS = 1_000_000_000
#: Topics (relative to the namespace, or absolute) the report decodes.
_DECODED = ("reference/trajectory", "sim/ground_truth", "odom", "cmd/wrench",
            "thrusters/command", "localization/camera_fix", "camera/camera_info",
            "/diagnostics")


class ReportError(ValueError):
    """A recording cannot be reported on (the message names the file and what is missing)."""


@dataclass
class RunAnalysis:
    """Everything reported for one recording.

    Attributes
    ----------
    label : str
        Name of the run in tables and figures.
    recording : Path
        The MCAP file.
    run : RunResult
        Time series on the reference's clock (t = stamp - reference start [s]).
    row : dict
        :func:`bsr_sim.runner.metrics` of ``run`` plus ``camera_fix``, ``localization``,
        ``latency``, ``label``, ``recording``, ``complete``, ``state_source``, ``messages``.
    thrust_t : ndarray, shape (M,)
        Stamps of the first ``thrusters/command`` per stamp in the window [s].
    thrusts : ndarray, shape (M, n)
        Thrust per thruster [N].
    thruster_names : list of str
    thrust_limits : tuple of ndarray or None
        ``(t_min_n, t_max_n)`` per thruster when the recording carries them [N].
    """

    label: str
    recording: Path
    run: RunResult
    row: dict[str, Any]
    thrust_t: NDArray = field(default_factory=lambda: np.zeros(0))
    thrusts: NDArray = field(default_factory=lambda: np.zeros((0, 0)))
    thruster_names: list[str] = field(default_factory=list)
    thrust_limits: tuple[NDArray, NDArray] | None = None


# ---------------------------------------------------------------------------- helpers
def _topic(ns: str, name: str) -> str:
    return name if name.startswith("/") else f"{ns.rstrip('/')}/{name}"


def _run_params(rec: Recording) -> dict[str, Any]:
    meta = rec.metadata.get(METADATA_NAME, {})
    try:
        params = json.loads(meta.get("params", "{}"))
    except ValueError as exc:
        raise ReportError(f"'{rec.file}': metadata '{METADATA_NAME}' has unreadable params: "
                          f"{exc}") from exc
    return params if isinstance(params, dict) else {}


def _reference(msg: Any) -> tuple[int, NDArray, NDArray]:
    """Start [ns], times [s] and states ``[x, y, theta, u, r]`` (heading unwrapped) of a
    ``MultiDOFJointTrajectory`` (see :mod:`bsr_mpc.trajectory_node`)."""
    pts = list(msg.points)
    if len(pts) < 2:
        raise ValueError(f"reference has {len(pts)} points, need at least 2")
    ts = np.empty(len(pts))
    xs = np.empty((len(pts), 5))
    for k, p in enumerate(pts):
        if not p.transforms or not p.velocities:
            raise ValueError(f"reference point {k} lacks transforms[0] or velocities[0]")
        ts[k] = (int(p.time_from_start.sec) * _NS + int(p.time_from_start.nanosec)) / _NS
        tr, vel = p.transforms[0], p.velocities[0]
        xs[k] = (tr.translation.x, tr.translation.y, quaternion_to_yaw(tr.rotation),
                 vel.linear.x, vel.angular.z)
    if abs(ts[0]) > 1e-9 or np.any(np.diff(ts) <= 0.0):
        raise ValueError("reference times must start at 0 and strictly increase")
    xs[:, 2] = np.unwrap(xs[:, 2])
    return stamp_to_ns(msg.header.stamp), ts, xs


def _sample_reference(ts: NDArray, xs: NDArray, t: NDArray) -> NDArray:
    """Piecewise-linear reference at ``t`` [s]; at rest (u = r = 0) outside [0, duration),
    as the controller's :class:`~bsr_mpc.trajectory_node.SampledTrajectory` does."""
    tc = np.clip(t, 0.0, ts[-1])
    out = np.stack([np.interp(tc, ts, xs[:, i]) for i in range(5)], axis=-1)
    moving = (t >= 0.0) & (t < ts[-1])
    out[~moving, 3:] = 0.0
    return out


def _stats_ms(values_s: Sequence[float]) -> dict[str, Any]:
    v = np.asarray(values_s, dtype=float) * 1e3
    if not len(v):
        return {"count": 0, "median_ms": None, "p99_ms": None, "max_ms": None}
    return {"count": int(len(v)), "median_ms": float(np.median(v)),
            "p99_ms": float(np.percentile(v, 99)), "max_ms": float(v.max())}


# ---------------------------------------------------------------------------- analysis
def analyze_recording(rec: Recording, *, label: str | None = None,
                      namespace: str | None = None,
                      duration: float | None = None) -> RunAnalysis:
    """Metrics and time series of one read recording (see the module docstring).

    Parameters
    ----------
    rec : Recording
        From :func:`bsr_ros.recorder.read_recording` (the topics of the report decoded).
    label : str, optional
        Run name (default: the recorder's ``record.label``, else the file's directory name).
    namespace : str, optional
        Namespace of the suite's topics (default: the recorder's, else ``/bsr``).
    duration : float, optional
        Tracked length after the reference start [s] (see the module docstring).

    Raises
    ------
    ReportError
        No reference, no ground truth nor odometry, a bad duration.
    """
    meta = rec.metadata.get(METADATA_NAME, {})
    ns = namespace or meta.get("namespace") or "/bsr"
    where = str(rec.file)
    params = _run_params(rec)
    try:
        model = ModelParams.from_flat(params, where=where)
    except ConfigError as exc:
        raise ReportError(str(exc)) from exc

    refs = [m for m in rec.on(_topic(ns, "reference/trajectory")) if m.message is not None]
    if not refs:
        raise ReportError(f"'{where}': no {_topic(ns, 'reference/trajectory')} message")
    try:
        start, ref_t, ref_x = _reference(refs[-1].message)
    except ValueError as exc:
        raise ReportError(f"'{where}': {exc}") from exc

    source = "sim/ground_truth"
    states = rec.on(_topic(ns, source))
    if not states:
        source = "odom"
        states = rec.on(_topic(ns, source))
    if not states:
        raise ReportError(f"'{where}': neither {_topic(ns, 'sim/ground_truth')} nor "
                          f"{_topic(ns, 'odom')} was recorded")
    gt: dict[int, NDArray] = {}
    for m in states:
        gt[stamp_to_ns(m.message.header.stamp)] = odometry_to_state(m.message)
    wrench: dict[int, NDArray] = {}
    for m in rec.on(_topic(ns, "cmd/wrench")):
        w = m.message.wrench
        wrench.setdefault(stamp_to_ns(m.message.header.stamp),
                          np.array([w.force.x, w.torque.z]))
    steps = ControllerSteps()
    controller = ""
    loc_values: dict[str, str] = {}
    for m in rec.on("/diagnostics"):
        for st in m.message.status:
            if "localization" in st.name:
                loc_values = {kv.key: kv.value for kv in st.values}
            step = controller_step(st)
            if step is None:
                continue
            controller = controller or step.values.get("controller", "")
            steps.add(step)

    # the tracked window [start, start + duration)
    if duration is None:
        try:
            duration = float(meta.get("duration_s", "0") or 0.0) or None
        except ValueError:
            duration = None
    if duration is None:
        duration = min(float(ref_t[-1]), (max(gt) - start) / _NS)
    if not (math.isfinite(duration) and duration > 0):
        raise ReportError(f"'{where}': no sample after the reference start (duration "
                          f"{duration} s)")
    trajectory = meta.get("trajectory") or "reference"
    run = run_from_stamps(gt, wrench, steps.status, steps.step_ms, steps.slack, start,
                          duration, lambda t: _sample_reference(ref_t, ref_x, t), model,
                          controller or "unknown", trajectory)
    row = metrics(run)

    # camera fixes against the ground truth at the same stamps (as bsr-launch does)
    fixes: dict[int, NDArray] = {}
    for m in rec.on(_topic(ns, "localization/camera_fix")):
        p = m.message.pose.pose.position
        fixes[stamp_to_ns(m.message.header.stamp)] = np.array([p.x, p.y])
    fk = [k for k in fixes if k in gt] if source == "sim/ground_truth" else []
    if fk:
        err = np.array([np.hypot(*(fixes[k] - gt[k][:2])) for k in fk])
        row["camera_fix"] = {"count": len(fk), "rms_m": float(np.sqrt(np.mean(err**2))),
                             "max_m": float(err.max()), "rate": len(fk) / max(len(gt), 1)}
    else:
        row["camera_fix"] = {"count": len(fixes), "rms_m": None, "max_m": None,
                             "rate": (len(fixes) / max(len(gt), 1)) if fixes else 0.0}
    loc: dict[str, Any] = {}
    for key, value in loc_values.items():
        try:
            loc[key] = int(value)
        except ValueError:
            continue
    row["localization"] = loc

    # latency image stamp -> thruster command carrying it
    info_pub: dict[int, int] = {}
    for m in rec.on(_topic(ns, "camera/camera_info")):
        info_pub.setdefault(stamp_to_ns(m.message.header.stamp), m.publish_time_ns)
    window = set(window_stamps(gt, start, duration))
    first_cmd: dict[int, Any] = {}
    for m in rec.on(_topic(ns, "thrusters/command")):
        first_cmd.setdefault(stamp_to_ns(m.message.header.stamp), m)
    lat_log, lat_wall = [], []
    for k, m in first_cmd.items():
        if k not in window:
            continue
        lat_log.append((m.log_time_ns - k) / _NS)
        if m.publish_time_ns > 0 and info_pub.get(k, 0) > 0:
            lat_wall.append((m.publish_time_ns - info_pub[k]) / _NS)
    row["latency"] = {"log_time": _stats_ms(lat_log), "wall": _stats_ms(lat_wall)}

    ck = sorted(k for k in first_cmd if k in window)
    names = list(first_cmd[ck[0]].message.name) if ck else []
    thrust_t = np.array([(k - start) * 1e-9 for k in ck])
    n = max((len(first_cmd[k].message.effort) for k in ck), default=0)
    thrusts = np.full((len(ck), n), np.nan)
    for i, k in enumerate(ck):
        e = list(first_cmd[k].message.effort)
        thrusts[i, :len(e)] = e
    limits = None
    if "thrusters.t_min_n" in params and "thrusters.t_max_n" in params:
        lo, hi = np.asarray(params["thrusters.t_min_n"]), np.asarray(params["thrusters.t_max_n"])
        if lo.shape == hi.shape == (n,):
            limits = (lo, hi)

    name = label or meta.get("label") or rec.file.parent.name or rec.file.stem
    row.update({"label": name, "recording": str(rec.file), "complete": rec.complete,
                "state_source": source, "reference_start_ns": start,
                "messages": rec.counts()})
    return RunAnalysis(name, rec.file, run, row, thrust_t, thrusts, names, limits)


def analyze(path: str | Path, *, label: str | None = None, namespace: str | None = None,
            duration: float | None = None) -> RunAnalysis:
    """Read the recording at ``path`` and analyse it (:func:`analyze_recording`).

    Raises
    ------
    ReportError
        Unreadable recording or missing topics (the message names the file).
    """
    try:
        probe = read_recording(path, decode=[])
        ns = namespace or probe.metadata.get(METADATA_NAME, {}).get("namespace") or "/bsr"
        rec = read_recording(path, decode=[_topic(ns, t) for t in _DECODED])
    except RecordingError as exc:
        raise ReportError(str(exc)) from exc
    return analyze_recording(rec, label=label, namespace=ns, duration=duration)


# ---------------------------------------------------------------------------- outputs
def comparison_table(analyses: Sequence[RunAnalysis]) -> str:
    """Table 4 of the paper: MSE of x [m^2], y [m^2], theta [rad^2] per run (columns)."""
    labels = [a.label for a in analyses]
    w = max([12, *(len(s) + 2 for s in labels)])
    lines = [f"{'':<10}" + "".join(f"{s:>{w}}" for s in labels)]
    for i, name in enumerate(("x [m2]", "y [m2]", "θ [rad2]")):
        lines.append(f"{name:<10}" + "".join(f"{a.row['mse'][i]:>{w}.4f}" for a in analyses))
    return "\n".join(lines)


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _thrust_figure(a: RunAnalysis, path: Path) -> Path | None:
    if not len(a.thrust_t):
        return None
    plt = _plt()
    n = a.thrusts.shape[1]
    fig, axes = plt.subplots(n, 1, figsize=(7, 1.8 * n + 0.6), sharex=True, squeeze=False)
    for i in range(n):
        ax = axes[i, 0]
        ax.plot(a.thrust_t, a.thrusts[:, i])
        if a.thrust_limits is not None:
            for lim in (a.thrust_limits[0][i], a.thrust_limits[1][i]):
                ax.axhline(lim, color="k", ls="--", lw=0.8)
        ax.set_ylabel(f"{a.thruster_names[i] if i < len(a.thruster_names) else i} [N]")
    axes[-1, 0].set_xlabel("t [s]")
    fig.suptitle(f"{a.label}: thrusts")
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _solver_figure(a: RunAnalysis, path: Path) -> Path | None:
    run = a.run
    if not len(run.t):
        return None
    plt = _plt()
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(7, 4.4), sharex=True)
    ax1.plot(run.t, run.step_s * 1e3)
    bad = np.array([s != "solved" for s in run.status])
    if bad.any():
        ax1.plot(run.t[bad], run.step_s[bad] * 1e3, "rx", label="not solved")
        ax1.legend()
    ax1.set_ylabel("compute [ms]")
    ax2.plot(run.t, run.slack)
    ax2.set_ylabel("slack")
    ax2.set_xlabel("t [s]")
    fig.suptitle(f"{a.label}: solver")
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _paths_figure(analyses: Sequence[RunAnalysis], path: Path) -> Path:
    from bsr_mpc.trajectories import POOL_LENGTH_M, POOL_WIDTH_M

    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 5.4))
    ax.plot([0, POOL_LENGTH_M, POOL_LENGTH_M, 0, 0], [0, 0, POOL_WIDTH_M, POOL_WIDTH_M, 0],
            color="0.6", lw=1, label="pool")
    ref = analyses[0].run
    if len(ref.t):
        ax.plot(ref.xd[:, 0], ref.xd[:, 1], "k--", lw=1.2, label="reference")
        ax.plot(ref.xd[0, 0], ref.xd[0, 1], "k*", ms=12)
    for a in analyses:
        if len(a.run.t):
            ax.plot(a.run.x[:, 0], a.run.x[:, 1], lw=1.2, label=a.label)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.axis("equal")
    ax.legend()
    ax.set_title("paths (* = start of the reference)")
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _unique_labels(analyses: Sequence[RunAnalysis]) -> list[str]:
    out: list[str] = []
    for a in analyses:
        base = "".join(c if c.isalnum() or c in "-_." else "_" for c in a.label) or "run"
        name, i = base, 2
        while name in out:
            name, i = f"{base}_{i}", i + 1
        out.append(name)
    return out


def _fmt(v: Any, digits: int = 4) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{digits}g}"
    return html.escape(str(v))


def _html(analyses: Sequence[RunAnalysis], figures: dict[str, list[Path]],
          comparison: Path | None) -> str:
    def img(p: Path) -> str:
        data = base64.b64encode(p.read_bytes()).decode()
        return (f'<figure><img alt="{html.escape(p.stem)}" src="data:image/png;base64,{data}">'
                f"<figcaption>{html.escape(p.stem)}</figcaption></figure>")

    rows = []
    for a in analyses:
        m = a.row
        lat = m["latency"]
        cf = m["camera_fix"]
        st = ", ".join(f"{k}: {v}" for k, v in sorted(m["solver_status"].items()))
        rows.append(
            "<tr>" + "".join(f"<td>{c}</td>" for c in (
                html.escape(a.label), html.escape(m["controller"]), html.escape(m["trajectory"]),
                _fmt(m["duration_s"]), *(_fmt(v) for v in m["mse"]),
                *(_fmt(v) for v in m["max_abs_tau"]), *(_fmt(v) for v in m["max_abs_dtau"]),
                m["limit_violations"], html.escape(st), _fmt(m["step_ms"]["median"]),
                _fmt(m["step_ms"]["p99"]), _fmt(cf["rate"]), _fmt(cf["rms_m"]),
                _fmt(m["localization"].get("filter_camera_rejected")),
                _fmt(lat["log_time"]["median_ms"]), _fmt(lat["wall"]["median_ms"]),
                "yes" if m["complete"] else "no (no footer)")) + "</tr>")
    head = ("run", "controller", "trajectory", "duration [s]", "MSE x [m²]", "MSE y [m²]",
            "MSE θ [rad²]", "|Fu| max [N]", "|Fr| max [N·m]", "|dFu| max [N]",
            "|dFr| max [N·m]", "limit violations", "solver status", "step median [ms]",
            "step p99 [ms]", "camera fix rate", "camera fix RMS [m]", "rejected fixes",
            "latency (log time) median [ms]", "latency (wall) median [ms]", "complete file")
    parts = [
        "<!DOCTYPE html><html><head><meta charset='utf-8'><title>BSR run report</title>",
        "<style>body{font-family:sans-serif;margin:1.5em}table{border-collapse:collapse}"
        "td,th{border:1px solid #bbb;padding:3px 6px;text-align:right}th{background:#eee}"
        "figure{display:inline-block;margin:0.5em}img{max-width:640px}</style></head><body>",
        "<h1>BSR run report</h1>",
        "<h2>Metrics</h2><table><tr>" + "".join(f"<th>{h}</th>" for h in head) + "</tr>",
        *rows, "</table>",
    ]
    if len(analyses) > 1:
        cols = "".join(f"<th>{html.escape(a.label)}</th>" for a in analyses)
        trs = "".join(
            f"<tr><th>{name}</th>" + "".join(f"<td>{a.row['mse'][i]:.4f}</td>" for a in analyses)
            + "</tr>" for i, name in enumerate(("x [m²]", "y [m²]", "θ [rad²]")))
        parts += ["<h2>Comparison (MSE, as Table 4 of the paper)</h2>",
                  f"<table><tr><th></th>{cols}</tr>{trs}</table>"]
        if comparison is not None:
            parts += ["<h2>Paths (as Figure 24 of the paper)</h2>", img(comparison)]
    for a in analyses:
        parts.append(f"<h2>{html.escape(a.label)}</h2><p>{html.escape(str(a.recording))}</p>")
        parts += [img(p) for p in figures.get(a.label, [])]
    parts.append("</body></html>")
    return "\n".join(parts)


def write_report(analyses: Sequence[RunAnalysis], out: str | Path) -> list[Path]:
    """Write figures, CSVs and ``report.html`` for ``analyses`` into ``out``.

    Returns
    -------
    list of Path
        Every file written (``report.html`` last).
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files: list[Path] = []
    figures: dict[str, list[Path]] = {}
    for a, sub in zip(analyses, _unique_labels(analyses), strict=True):
        d = out / sub
        written = write_outputs(a.run, d) if len(a.run.t) else []
        extra = [_thrust_figure(a, d / f"{sub}_thrusts.png"),
                 _solver_figure(a, d / f"{sub}_solver.png")]
        written += [p for p in extra if p is not None]
        files += written
        figures[a.label] = [p for p in written if p.suffix == ".png"]
    comparison = None
    if len(analyses) > 1:
        comparison = _paths_figure(analyses, out / "comparison_paths.png")
        files.append(comparison)
    page = out / "report.html"
    page.write_text(_html(analyses, figures, comparison))
    files.append(page)
    return files


# ---------------------------------------------------------------------------- CLI
def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="bsr-report", description=__doc__.splitlines()[0])
    ap.add_argument("recordings", nargs="+", metavar="RECORDING",
                    help="recording directory or .mcap file")
    ap.add_argument("--out", default=None, help="directory for figures, CSV and report.html")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--labels", nargs="+", default=None, help="one name per recording")
    ap.add_argument("--duration", type=float, default=None,
                    help="tracked length after the reference start [s]")
    ap.add_argument("--namespace", default=None, help="namespace of the topics (default: the "
                    "recorder's, else /bsr)")
    ap.add_argument("--repair", default=None, metavar="DIR",
                    help="write the readable part of one (killed) recording as a complete "
                    "rosbag2 directory DIR and exit")
    return ap


def _extra_lines(a: RunAnalysis) -> str:
    m = a.row
    cf, lat, loc = m["camera_fix"], m["latency"], m["localization"]
    rms = f"{cf['rms_m']:.4f} m" if cf["rms_m"] is not None else "-"
    lt = lat["log_time"]["median_ms"]
    lw = lat["wall"]["median_ms"]
    return (f"{a.label}: states from {m['state_source']}, camera fixes {cf['count']} (rate "
            f"{cf['rate']:.3f}, RMS {rms}), rejected {loc.get('filter_camera_rejected', '-')}, "
            f"missed {loc.get('missed', '-')}; latency median "
            f"{'-' if lt is None else f'{lt:.2f} ms'} (log time), "
            f"{'-' if lw is None else f'{lw:.2f} ms'} (wall)"
            + ("" if m["complete"] else "; file without footer (recorder killed)"))


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point; returns the exit status."""
    args = _parser().parse_args(argv)
    if args.repair:
        if len(args.recordings) != 1:
            print("bsr-report: --repair takes exactly one recording", file=sys.stderr)
            return 2
        try:
            file = repair_recording(args.recordings[0], args.repair)
        except RecordingError as exc:
            print(f"bsr-report: {' '.join(str(exc).split())}", file=sys.stderr)
            return 2
        print(file)
        return 0
    try:
        if args.labels is not None and len(args.labels) != len(args.recordings):
            raise ReportError(f"--labels gives {len(args.labels)} names for "
                              f"{len(args.recordings)} recordings")
        if args.duration is not None and not (math.isfinite(args.duration)
                                              and args.duration > 0):
            raise ReportError(f"--duration must be positive, got {args.duration}")
        labels = args.labels or [None] * len(args.recordings)
        analyses = [analyze(p, label=lab, namespace=args.namespace, duration=args.duration)
                    for p, lab in zip(args.recordings, labels, strict=True)]
    except ReportError as exc:
        print(f"bsr-report: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    files = write_report(analyses, Path(args.out)) if args.out else []
    if args.json:
        print(json.dumps({"runs": [a.row for a in analyses]}))
    else:
        print(format_table([a.row for a in analyses]))
        for a in analyses:
            print(_extra_lines(a))
        if len(analyses) > 1:
            print()
            print(comparison_table(analyses))
    if files:
        print(f"bsr-report: wrote {len(files)} files, {files[-1]}", file=sys.stderr)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
