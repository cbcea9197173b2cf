"""Offline closed-loop runner: a controller on the nonlinear plant, no ROS (``bsr-simulate``).

``run_closed_loop`` is the five-line loop of the design (``tau = ctrl.step(t, x, ref)``,
``x = plant step``); ``main`` is the command line. Metrics follow the paper's Tables 3-4 (MSE
of x, y, theta against the reference at the same time, theta wrapped) and DESIGN.md's JSON
contract.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from bsr_model.config import ConfigError, load_ros_params
from bsr_model.dynamics import ModelDivergence, check_state, rk4_step
from bsr_model.params import ModelParams
from bsr_mpc.backstepping import Backstepping, BacksteppingSettings
from bsr_mpc.base import wrap_angle
from bsr_mpc.mpc import LtvMpc, MpcSettings
from bsr_mpc.trajectories import (
    POOL_LENGTH_M,
    POOL_WIDTH_M,
    TRAJECTORY_NAMES,
    Trajectory,
    TrajectoryError,
    make_trajectory,
)

__all__ = ["CONTROLLERS", "RunResult", "make_controller", "metrics", "run_closed_loop"]

CONTROLLERS = ("improved", "traditional", "backstepping", "open_loop")


@dataclass
class RunResult:
    """Time series of one closed-loop run (sample k: time t[k], state x[k] before tau[k])."""

    controller: str
    trajectory: str
    drag: str
    t: NDArray
    x: NDArray
    xd: NDArray
    tau: NDArray
    status: list[str]
    step_s: NDArray
    slack: NDArray
    diverged: bool = False
    reason: str = ""
    model: ModelParams = field(default_factory=ModelParams)


def make_controller(name: str, model: ModelParams, mpc: MpcSettings | None = None,
                    backstepping: BacksteppingSettings | None = None):
    """Controller by name: ``improved``, ``traditional`` or ``backstepping``."""
    if name == "improved":
        return LtvMpc(model, mpc, incremental=True)
    if name == "traditional":
        return LtvMpc(model, mpc, incremental=False)
    if name == "backstepping":
        return Backstepping(model, backstepping)
    if name == "open_loop":  # replays the excitation input of trajectory 'excitation'
        from bsr_mpc.trajectories import excitation_plan

        return excitation_plan().controller()
    raise ConfigError(f"unknown controller '{name}'; choose from {', '.join(CONTROLLERS)}")


def run_closed_loop(reference: Trajectory, controller: Any, model: ModelParams,
                    name: str = "", duration: float | None = None,
                    plant: ModelParams | None = None, progress: bool = False) -> RunResult:
    """Run ``controller`` on the nonlinear plant along ``reference``.

    Parameters
    ----------
    reference : Trajectory
        Reference; the run starts at ``reference.x0``.
    controller
        Object with ``step(t, x, reference) -> (tau, info)``.
    model : ModelParams
        Controller model and sample time.
    duration : float, optional
        Run length [s]; default the reference's duration.
    plant : ModelParams, optional
        Plant model (default: the controller's model).
    progress : bool
        Show a progress bar on stderr.

    Returns
    -------
    RunResult
        Stops early, with ``diverged = True`` and the reason, when the plant leaves its
        validity envelope.
    """
    plant = plant or model
    T = model.T
    dur = reference.duration if duration is None else duration
    n = int(round(dur / T))
    x = np.asarray(reference.x0, dtype=float).copy()
    ts, xs, xds, taus, sts, cts, sl = [], [], [], [], [], [], []
    diverged, reason = False, ""
    it = range(n)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc=f"{name or 'run'}", unit="step", leave=False, file=sys.stderr)
    for k in it:
        t = k * T
        tau, info = controller.step(t, x, reference)
        xd, _ = reference.sample(t, model)
        ts.append(t)
        xs.append(x)
        xds.append(xd)
        taus.append(tau)
        sts.append(info.status)
        cts.append(info.compute_s)
        sl.append(info.slack)
        x = rk4_step(x, tau, T, plant)
        try:
            check_state(x, plant, t + T)
        except ModelDivergence as exc:
            diverged, reason = True, str(exc)
            break
    return RunResult(name, reference.name, plant.drag, np.array(ts), np.array(xs),
                     np.array(xds), np.array(taus), sts, np.array(cts), np.array(sl),
                     diverged, reason, model)


def window_stamps(stamps: Any, start_ns: int, duration: float) -> list[int]:
    """The stamps [ns] inside the tracked window ``[start_ns, start_ns + duration)``, sorted."""
    end_ns = round(duration * 1e9)
    return sorted(k for k in stamps if 0 <= k - start_ns < end_ns)


def run_from_stamps(gt: dict[int, NDArray], wrench: dict[int, NDArray], status: dict[int, str],
                    step_ms: dict[int, float], slack: dict[int, float], start_ns: int,
                    duration: float, sample_reference: Any, model: ModelParams,
                    controller: str, trajectory: str) -> RunResult:
    """A :class:`RunResult` from logged samples keyed by stamp [ns] (a live graph or a recording).

    The tracked window is ``[start_ns, start_ns + duration)``; each ground-truth state is paired
    with the wrench, solver status, step time and slack logged for the same stamp (missing:
    zero wrench, ``"unknown"``), and with ``sample_reference(t)`` -> reference states (n, 5) at
    ``t = stamp - start`` [s]. The measured heading is unwrapped next to the reference's.
    """
    ks = window_stamps(gt, start_ns, duration)
    t = np.array([(k - start_ns) * 1e-9 for k in ks])
    x = np.array([gt[k] for k in ks]) if ks else np.zeros((0, 5))
    tau = np.array([wrench.get(k, np.full(2, np.nan)) for k in ks]) if ks else np.zeros((0, 2))
    sts = [status.get(k, "unknown") for k in ks]
    step_s = np.array([step_ms.get(k, 0.0) * 1e-3 for k in ks])
    sl = np.array([slack.get(k, 0.0) for k in ks])
    if len(t):
        xd = sample_reference(t)
        x[:, 2] = xd[:, 2] + wrap_angle(x[:, 2] - xd[:, 2])
        tau = np.where(np.isfinite(tau), tau, 0.0)
    else:
        xd = np.zeros((0, 5))
    return RunResult(controller, trajectory, model.drag, t, x, xd, tau, sts, step_s, sl,
                     False, "", model)


def metrics(run: RunResult) -> dict[str, Any]:
    """The DESIGN.md metrics of one run (MSE in m^2, m^2, rad^2)."""
    p = run.model
    if len(run.t):
        e = run.x[:, :3] - run.xd[:, :3]
        e[:, 2] = wrap_angle(e[:, 2])
        mse = (e**2).mean(axis=0)
        tau = run.tau
        dtau = np.diff(np.vstack([np.zeros((1, 2)), tau]), axis=0)
        viol = ((np.abs(tau) > np.array(p.tau_max) + 1e-9).any(axis=1)
                | (np.abs(dtau) > np.array(p.dtau_max) + 1e-9).any(axis=1))
        max_tau = np.abs(tau).max(axis=0)
        max_dtau = np.abs(dtau).max(axis=0)
        ms = run.step_s * 1e3
        step_ms = {"median": float(np.median(ms)), "p99": float(np.percentile(ms, 99)),
                   "max": float(ms.max())}
    else:
        mse = np.full(3, np.nan)
        max_tau = max_dtau = np.zeros(2)
        viol = np.zeros(0, dtype=bool)
        step_ms = {"median": 0.0, "p99": 0.0, "max": 0.0}
    counts: dict[str, int] = {}
    for s in run.status:
        counts[s] = counts.get(s, 0) + 1
    inside = bool(np.all((run.x[:, 0] >= 0) & (run.x[:, 0] <= POOL_LENGTH_M)
                         & (run.x[:, 1] >= 0) & (run.x[:, 1] <= POOL_WIDTH_M))) \
        if len(run.t) else True
    return {
        "controller": run.controller,
        "trajectory": run.trajectory,
        "drag": run.drag,
        "duration_s": float(len(run.t) * p.T),
        "diverged": run.diverged,
        "mse": [float(v) for v in mse],
        "max_abs_tau": [float(v) for v in max_tau],
        "max_abs_dtau": [float(v) for v in max_dtau],
        "limit_violations": int(viol.sum()),
        "solver_status": counts,
        "step_ms": step_ms,
        "inside_pool": inside,
        "max_slack": float(run.slack.max()) if len(run.slack) else 0.0,
    }


def format_table(rows: list[dict[str, Any]]) -> str:
    """A plain-text table of several runs' metrics."""
    head = (f"{'controller':<13}{'traj':<13}{'drag':<8}{'MSE x':>9}{'MSE y':>9}{'MSE th':>9}"
            f"{'|Fu|max':>9}{'|Fr|max':>9}{'|dFu|max':>9}{'|dFr|max':>9}{'viol':>6}"
            f"{'med ms':>8}{'p99 ms':>8}  solver")
    lines = [head, "-" * len(head)]
    for m in rows:
        st = ", ".join(f"{k}: {v}" for k, v in sorted(m["solver_status"].items()))
        lines.append(
            f"{m['controller']:<13}{m['trajectory']:<13}{m['drag']:<8}"
            f"{m['mse'][0]:>9.4f}{m['mse'][1]:>9.4f}{m['mse'][2]:>9.4f}"
            f"{m['max_abs_tau'][0]:>9.3f}{m['max_abs_tau'][1]:>9.4f}"
            f"{m['max_abs_dtau'][0]:>9.3f}{m['max_abs_dtau'][1]:>9.4f}"
            f"{m['limit_violations']:>6d}{m['step_ms']['median']:>8.2f}"
            f"{m['step_ms']['p99']:>8.2f}  {st}" + ("  DIVERGED" if m["diverged"] else ""))
    return "\n".join(lines)


def write_outputs(run: RunResult, out: Path) -> list[Path]:
    """Write the time series as CSV and the paper-style figures (Fig. 6-17) as PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    stem = f"{run.trajectory}_{run.controller}_{run.drag}"
    files = []
    csv_path = out / f"{stem}.csv"
    with csv_path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["t", "x", "y", "theta", "u", "r", "x_d", "y_d", "theta_d", "u_d", "r_d",
                    "Fu", "Fr", "status", "step_ms"])
        for k in range(len(run.t)):
            w.writerow([f"{run.t[k]:.4f}", *(f"{v:.6g}" for v in run.x[k]),
                        *(f"{v:.6g}" for v in run.xd[k]), *(f"{v:.6g}" for v in run.tau[k]),
                        run.status[k], f"{run.step_s[k] * 1e3:.4f}"])
    files.append(csv_path)
    e = run.x[:, :3] - run.xd[:, :3]
    e[:, 2] = wrap_angle(e[:, 2])
    dtau = np.diff(np.vstack([np.zeros((1, 2)), run.tau]), axis=0)
    p = run.model
    figs = {
        "path": lambda ax: (ax.plot(run.xd[:, 0], run.xd[:, 1], "b-", label="reference"),
                            ax.plot(run.x[:, 0], run.x[:, 1], "r-", label="robot"),
                            ax.set_xlabel("x [m]"), ax.set_ylabel("y [m]"), ax.axis("equal"),
                            ax.legend()),
    }
    for title, fn in figs.items():
        fig, ax = plt.subplots(figsize=(6, 5))
        fn(ax)
        ax.set_title(f"{run.trajectory}: {run.controller}")
        path = out / f"{stem}_{title}.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        files.append(path)
    for title, data, labels, lims in (
        ("errors", e, ["x - x_d [m]", "y - y_d [m]", "theta - theta_d [rad]"], None),
        ("inputs", run.tau, ["Fu [N]", "Fr [N*m]"], p.tau_max),
        ("increments", dtau, ["dFu [N]", "dFr [N*m]"], p.dtau_max),
    ):
        fig, axes = plt.subplots(data.shape[1], 1, figsize=(7, 2.2 * data.shape[1]), sharex=True)
        for i, ax in enumerate(np.atleast_1d(axes)):
            ax.plot(run.t, data[:, i])
            if lims is not None:
                ax.axhline(lims[i], color="k", ls="--", lw=0.8)
                ax.axhline(-lims[i], color="k", ls="--", lw=0.8)
            ax.set_ylabel(labels[i])
        np.atleast_1d(axes)[-1].set_xlabel("t [s]")
        fig.suptitle(f"{run.trajectory}: {run.controller} {title}")
        path = out / f"{stem}_{title}.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        files.append(path)
    return files


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="bsr-simulate", description=__doc__.splitlines()[0])
    ap.add_argument("--trajectory", default="pool_square", help=", ".join(TRAJECTORY_NAMES))
    ap.add_argument("--controller", default="improved", choices=CONTROLLERS)
    ap.add_argument("--compare", nargs="+", choices=CONTROLLERS, default=None,
                    help="run several controllers on the same case")
    ap.add_argument("--drag", choices=("literal", "fossen"), default=None)
    ap.add_argument("--speed", type=float, default=None, help="pool trajectory speed [m/s]")
    ap.add_argument("--waypoints", default=None, help="CSV with header t,x,y")
    ap.add_argument("--duration", type=float, default=None, help="run length [s]")
    ap.add_argument("--linearization", choices=("shooting", "rollout", "reference"),
                    default=None)
    ap.add_argument("--config", default=None, help="ROS parameter file (model from /**)")
    ap.add_argument("--seed", type=int, default=0, help="accepted for symmetry (no noise here)")
    ap.add_argument("--out", default=None, help="directory for CSV and PNG figures")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    return ap


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point; returns the exit status."""
    args = _parser().parse_args(argv)
    try:
        flat = load_ros_params(args.config, "controller") if args.config else {}
        model = ModelParams.from_flat(flat, where=args.config or "")
        if args.drag:
            model = model.replace(drag=args.drag)
        ref = make_trajectory(args.trajectory, speed=args.speed, waypoints=args.waypoints)
        mpc = MpcSettings.from_flat(flat, where=args.config or "")
        over = {"pool_walls": ref.in_pool}
        if args.linearization:
            over["linearization"] = args.linearization
        mpc = MpcSettings(**{**mpc.__dict__, **over})
        bs = BacksteppingSettings.from_flat(flat, where=args.config or "")
        if args.duration is not None and not (0 < args.duration <= 3600):
            raise ConfigError(f"--duration must be in (0, 3600] s, got {args.duration}")
        feas = ref.check_feasible(model, u_cap=mpc.u_cap)
        if not feas.ok:
            raise ConfigError(f"trajectory '{ref.name}' is infeasible: {feas.reason}")
    except (ConfigError, TrajectoryError, ValueError) as exc:
        print(f"bsr-simulate: {exc}", file=sys.stderr)
        return 2
    names = args.compare or [args.controller]
    runs = []
    long_run = (args.duration or ref.duration) > 20 and sys.stderr.isatty() and not args.json
    for name in names:
        ctrl = make_controller(name, model, mpc, bs)
        runs.append(run_closed_loop(ref, ctrl, model, name=name, duration=args.duration,
                                    progress=long_run))
    rows = [metrics(r) for r in runs]
    if args.out:
        for r in runs:
            write_outputs(r, Path(args.out))
    if args.json:
        print(json.dumps({"runs": rows}))
    else:
        print(format_table(rows))
    bad = [r for r in runs if r.diverged]
    if bad:
        print(f"bsr-simulate: {bad[0].controller} diverged: {bad[0].reason}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
