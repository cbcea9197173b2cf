"""Reference trajectories: the paper's Case I line and Case II square, pool-sized line and square
for the 3.5 m x 2.5 m pool, a circle, a figure-eight and timed waypoints.

Every trajectory gives, at any time t [s], the reference state ``x_d = [x_d, y_d, theta_d, u_d,
r_d]`` (pool frame; theta_d continuous, i.e. unwrapped) and the feed-forward input
``tau_d = [b1 du_d/dt + Du(u_d), a1 dr_d/dt + Dr(r_d)]`` that holds the model on it.

Piecewise-linear paths (lines, squares, waypoints) have a constant heading per segment; the
heading jumps at the corners (the "sudden changes in yaw" of the paper's Sec. 4.1) and r_d is
zero between them. Beyond the last sample the reference holds its final position at rest.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from bsr_model.dynamics import surge_drag, yaw_drag
from bsr_model.params import ModelParams

__all__ = [
    "POOL_LENGTH_M",
    "POOL_WIDTH_M",
    "TRAJECTORY_NAMES",
    "Feasibility",
    "PolylineTrajectory",
    "SmoothTrajectory",
    "Trajectory",
    "TrajectoryError",
    "make_trajectory",
]

POOL_LENGTH_M = 3.5  #: pool extent along x [m]
POOL_WIDTH_M = 2.5  #: pool extent along y [m]

TRAJECTORY_NAMES = (
    "paper_line", "paper_square", "pool_line", "pool_square", "circle", "figure8", "waypoints",
    "excitation",
)

#: Length of the identification run of trajectory ``excitation`` [s].
EXCITATION_DURATION_S = 120.0


def excitation_plan():
    """The identification run behind trajectory ``excitation`` (and controller ``open_loop``):
    :func:`bsr_mpc.excitation.plan_excitation` for 120 s from the pool centre, seed 0, on the
    default model and limits. Deterministic, so every process plans the same run."""
    from bsr_mpc.excitation import plan_excitation

    return plan_excitation(EXCITATION_DURATION_S, ModelParams(), seed=0)


class TrajectoryError(ValueError):
    """A trajectory request is malformed (unknown name, bad speed, bad waypoint file)."""


@dataclass(frozen=True)
class Feasibility:
    """Result of :meth:`Trajectory.check_feasible`.

    Attributes
    ----------
    ok : bool
        True when every sample respects the model and the limits.
    t_first : float or None
        First infeasible time [s].
    reason : str
        What is violated there (empty when ``ok``).
    """

    ok: bool
    t_first: float | None = None
    reason: str = ""


class Trajectory:
    """Base class: subclasses implement :meth:`_pose_speed` on an array of times."""

    name: str = "trajectory"
    duration: float = 0.0
    x0: NDArray
    in_pool: bool = False

    def _pose_speed(self, t: NDArray) -> tuple[NDArray, NDArray, NDArray, NDArray, NDArray,
                                                NDArray, NDArray]:
        """Return x, y, theta, u, r, du/dt, dr/dt at times ``t``."""
        raise NotImplementedError

    def _segment(self, t: NDArray) -> NDArray:
        """Index of the smooth piece each time falls in (one piece by default)."""
        return np.zeros(np.shape(t), dtype=int)

    def sample(self, t: ArrayLike, p: ModelParams) -> tuple[NDArray, NDArray]:
        """Reference state and feed-forward input.

        Parameters
        ----------
        t : array_like
            Times [s] since the trajectory's start (scalar or 1-D).
        p : ModelParams
            Model giving the feed-forward drag.

        Returns
        -------
        xd : ndarray, shape (..., 5)
            ``[x_d, y_d, theta_d, u_d, r_d]`` (m, m, rad, m/s, rad/s).
        tau_d : ndarray, shape (..., 2)
            ``[Fu_d, Fr_d]`` (N, N*m).
        """
        ta = np.asarray(t, dtype=float)
        scalar = ta.ndim == 0
        ta = np.atleast_1d(ta)
        x, y, th, u, r, du, dr = self._pose_speed(ta)
        xd = np.stack([x, y, th, u, r], axis=-1)
        tau = np.stack([p.b1 * du + surge_drag(u, p), p.a1 * dr + yaw_drag(r, p)], axis=-1)
        if scalar:
            return xd[0], tau[0]
        return xd, tau

    def sample_grid(self, t0: float, n: int, T: float, p: ModelParams
                    ) -> tuple[NDArray, NDArray]:
        """Like ``sample(t0 + T * arange(n))``, from a table when ``t0`` is on the ``T`` grid.

        The table covers the whole trajectory once per (T, model); controllers call this every
        step, so it saves recomputing the same samples.
        """
        kf = t0 / T
        k0 = int(round(kf))
        if abs(kf - k0) > 1e-9 or k0 < 0:
            return self.sample(t0 + T * np.arange(n), p)
        key = (T, p)
        cache = getattr(self, "_grid_cache", None)
        need = k0 + n
        if cache is None or cache[0] != key or cache[1].shape[0] < need:
            size = max(need, int(np.ceil(self.duration / T)) + n + 1)
            xd, tau = self.sample(T * np.arange(size), p)
            cache = (key, xd, tau)
            self._grid_cache = cache
        return cache[1][k0:need], cache[2][k0:need]

    def horizon(self, t0: float, n: int, T: float, p: ModelParams) -> tuple[NDArray, NDArray]:
        """Reference over ``n`` samples ``t0 + T, ..., t0 + n T`` (shapes (n, 5), (n, 2))."""
        return self.sample(t0 + T * np.arange(1, n + 1), p)

    def check_feasible(self, p: ModelParams, u_cap: float | None = None,
                       wall_margin: float | None = None) -> Feasibility:
        """Check the reference against the model and the limits at the sample time ``p.T``.

        Checks, in time order: |Fu_d| <= fu_max, |Fr_d| <= fr_max, the per-sample change of
        the feed-forward within the increment limits (away from the heading jumps of
        polylines, which no input can follow), |u_d| inside the model's validity envelope
        (and below ``u_cap`` if given), and for pool trajectories the path inside the walls
        (with ``wall_margin``).
        """
        ts = np.arange(0.0, self.duration - 1e-9, p.T)  # the final stop is not tracked
        xd, tau = self.sample(ts, p)
        env = p.envelope()
        bad: list[tuple[int, str]] = []

        def first(mask: NDArray, msg: Callable[[int], str]) -> None:
            idx = np.flatnonzero(mask)
            if idx.size:
                bad.append((int(idx[0]), msg(int(idx[0]))))

        tol = 1e-9
        first(np.abs(tau[:, 0]) > p.fu_max + tol,
              lambda i: f"surge force {tau[i, 0]:.3f} N exceeds the limit {p.fu_max} N "
                        f"(u_d = {xd[i, 3]:.3f} m/s)")
        first(np.abs(tau[:, 1]) > p.fr_max + tol,
              lambda i: f"yaw moment {tau[i, 1]:.4f} N*m exceeds the limit {p.fr_max} N*m "
                        f"(r_d = {xd[i, 4]:.3f} rad/s)")
        if len(ts) > 1:
            dtau = np.abs(np.diff(tau, axis=0))
            # a polyline's vertices are discontinuities (heading, speed) no input can follow;
            # the increment limits apply within its segments
            seg = self._segment(ts)
            dtau[np.diff(seg) != 0] = 0.0
            first(np.concatenate([[False], dtau[:, 0] > p.dfu_max + tol]),
                  lambda i: f"surge force changes by {dtau[i - 1, 0]:.3f} N in one sample, more "
                            f"than the increment limit {p.dfu_max} N")
            first(np.concatenate([[False], dtau[:, 1] > p.dfr_max + tol]),
                  lambda i: f"yaw moment changes by {dtau[i - 1, 1]:.4f} N*m in one sample, more "
                            f"than the increment limit {p.dfr_max} N*m")
        first(np.abs(xd[:, 3]) >= env.u_zero,
              lambda i: f"speed {xd[i, 3]:.3f} m/s is outside the model's envelope "
                        f"(|u| < {env.u_zero:.3f} m/s, drag '{p.drag}')")
        if u_cap is not None:
            first(np.abs(xd[:, 3]) > u_cap + tol,
                  lambda i: f"speed {xd[i, 3]:.3f} m/s exceeds the surge-speed cap {u_cap} m/s")
        if self.in_pool and wall_margin is not None:
            m = wall_margin
            out = ((xd[:, 0] < m) | (xd[:, 0] > POOL_LENGTH_M - m) | (xd[:, 1] < m)
                   | (xd[:, 1] > POOL_WIDTH_M - m))
            first(out, lambda i: f"path point ({xd[i, 0]:.2f}, {xd[i, 1]:.2f}) m is closer than "
                                 f"{m} m to the pool walls")
        if not bad:
            return Feasibility(True)
        i, msg = min(bad, key=lambda b: b[0])
        return Feasibility(False, float(ts[i]), f"t = {ts[i]:.2f} s: {msg}")


class PolylineTrajectory(Trajectory):
    """Straight segments between timed points, at constant speed per segment.

    Parameters
    ----------
    times : array_like, shape (N,)
        Strictly increasing times [s], the first 0.
    points : array_like, shape (N, 2)
        Positions [m] in ``pool``.
    x0 : array_like, shape (5,), optional
        Initial robot state; default: at the first point, heading along the first segment, at rest.
    """

    def __init__(self, name: str, times: ArrayLike, points: ArrayLike,
                 x0: ArrayLike | None = None, in_pool: bool = False) -> None:
        ts = np.asarray(times, dtype=float)
        pts = np.asarray(points, dtype=float)
        if ts.ndim != 1 or pts.shape != (ts.size, 2) or ts.size < 2:
            raise TrajectoryError(f"{name}: need N >= 2 times and N x 2 points")
        if not (np.all(np.isfinite(ts)) and np.all(np.isfinite(pts))):
            raise TrajectoryError(f"{name}: times and points must be finite")
        if abs(ts[0]) > 1e-12 or np.any(np.diff(ts) <= 0):
            raise TrajectoryError(f"{name}: times must start at 0 and strictly increase")
        seg = np.diff(pts, axis=0)
        lengths = np.hypot(seg[:, 0], seg[:, 1])
        if np.any(lengths <= 1e-9):
            raise TrajectoryError(f"{name}: consecutive points must differ")
        head = np.unwrap(np.arctan2(seg[:, 1], seg[:, 0]))
        self.name = name
        self.times, self.points = ts, pts
        self._speed = lengths / np.diff(ts)
        self._head = head
        self.duration = float(ts[-1])
        self.in_pool = in_pool
        self.x0 = (np.array([pts[0, 0], pts[0, 1], head[0], 0.0, 0.0]) if x0 is None
                   else np.asarray(x0, dtype=float))

    def _segment(self, t: NDArray) -> NDArray:
        return np.clip(np.searchsorted(self.times, t, side="right") - 1, 0, len(self.times) - 2)

    def _pose_speed(self, t: NDArray):
        ts, pts = self.times, self.points
        i = np.clip(np.searchsorted(ts, t, side="right") - 1, 0, len(ts) - 2)
        tc = np.clip(t, 0.0, self.duration)
        w = (tc - ts[i]) / (ts[i + 1] - ts[i])
        x = pts[i, 0] + w * (pts[i + 1, 0] - pts[i, 0])
        y = pts[i, 1] + w * (pts[i + 1, 1] - pts[i, 1])
        th = self._head[i]
        moving = (t >= 0.0) & (t < self.duration)
        u = np.where(moving, self._speed[i], 0.0)
        z = np.zeros_like(t)
        return x, y, th, u, z, z, z


class SmoothTrajectory(Trajectory):
    """A twice-differentiable path ``p(t)`` given with its first three derivatives.

    ``pos(t) -> (x, y, dx, dy, ddx, ddy, dddx, dddy)`` on arrays. Heading, speed, yaw rate and
    their derivatives follow from the path (the robot cannot sway, so it faces along it).
    """

    def __init__(self, name: str, duration: float, pos: Callable[[NDArray], tuple[NDArray, ...]],
                 x0: ArrayLike | None = None, in_pool: bool = False) -> None:
        self.name = name
        self.duration = float(duration)
        self._pos = pos
        self.in_pool = in_pool
        grid = np.linspace(0.0, self.duration, max(2, int(self.duration / 0.01) + 1))
        g = pos(grid)
        self._grid, self._gth = grid, np.unwrap(np.arctan2(g[3], g[2]))
        x, y, th, u, r, _, _ = self._pose_speed(np.array([0.0]))
        self.x0 = (np.array([x[0], y[0], th[0], 0.0, 0.0]) if x0 is None
                   else np.asarray(x0, dtype=float))

    def _pose_speed(self, t: NDArray):
        tc = np.clip(t, 0.0, self.duration)
        x, y, dx, dy, ddx, ddy, d3x, d3y = self._pos(tc)
        v2 = dx * dx + dy * dy
        u = np.sqrt(v2)
        us = np.maximum(u, 1e-9)
        # heading continuous: unwrap along a dense grid through t to keep branch consistent
        th_raw = np.arctan2(dy, dx)
        base = np.interp(tc, self._grid, self._gth)
        th = th_raw + 2 * np.pi * np.round((base - th_raw) / (2 * np.pi))
        cross = dx * ddy - dy * ddx
        r = cross / np.maximum(v2, 1e-12)
        du = (dx * ddx + dy * ddy) / us
        dcross = dx * d3y - dy * d3x
        dv2 = 2.0 * (dx * ddx + dy * ddy)
        dr = (dcross * v2 - cross * dv2) / np.maximum(v2 * v2, 1e-18)
        moving = (t >= 0.0) & (t < self.duration)
        z = np.zeros_like(t)
        return (x, y, th, np.where(moving, u, 0.0), np.where(moving, r, 0.0),
                np.where(moving, du, z), np.where(moving, dr, z))


# ---------------------------------------------------------------------------------------
def _square(name: str, corner: tuple[float, float], side: float, speed: float,
            x0: ArrayLike, ccw: bool = True, in_pool: bool = False) -> PolylineTrajectory:
    cx, cy = corner
    if ccw:
        pts = [(cx, cy), (cx + side, cy), (cx + side, cy + side), (cx, cy + side), (cx, cy)]
    else:
        pts = [(cx, cy), (cx + side, cy), (cx + side, cy - side), (cx, cy - side), (cx, cy)]
    times = np.arange(5) * side / speed
    return PolylineTrajectory(name, times, pts, x0=x0, in_pool=in_pool)


def _circle(speed: float, radius: float = 0.8, center: tuple[float, float] = (1.75, 1.25),
            laps: float = 1.0) -> SmoothTrajectory:
    w = speed / radius
    cx, cy = center

    def pos(t: NDArray):
        a = w * t - np.pi / 2  # start at the bottom of the circle heading +x
        c, s = np.cos(a), np.sin(a)
        R = radius
        return (cx + R * c, cy + R * s, -R * w * s, R * w * c, -R * w * w * c, -R * w * w * s,
                R * w**3 * s, -R * w**3 * c)

    return SmoothTrajectory("circle", laps * 2 * np.pi / w, pos, in_pool=True)


def _figure8(speed: float, ax: float = 1.2, ay: float = 0.8,
             center: tuple[float, float] = (1.75, 1.25)) -> SmoothTrajectory:
    # Lemniscate of Gerono: x = ax sin(w t), y = ay sin(2 w t) / 2 ... mean speed ~ speed.
    # Path length of one period, computed numerically, sets w.
    s = np.linspace(0, 2 * np.pi, 4001)
    L = np.sum(np.hypot(np.diff(ax * np.sin(s)), np.diff(ay * np.sin(2 * s) / 2)))
    period = L / speed
    w = 2 * np.pi / period
    cx, cy = center

    def pos(t: NDArray):
        a = w * t
        return (cx + ax * np.sin(a), cy + 0.5 * ay * np.sin(2 * a),
                ax * w * np.cos(a), ay * w * np.cos(2 * a),
                -ax * w * w * np.sin(a), -2 * ay * w * w * np.sin(2 * a),
                -ax * w**3 * np.cos(a), -4 * ay * w**3 * np.cos(2 * a))

    return SmoothTrajectory("figure8", period, pos, in_pool=True)


def read_waypoints(path: str | Path) -> tuple[NDArray, NDArray]:
    """Read a waypoint CSV with header ``t,x,y`` (seconds; metres in ``pool``)."""
    path = Path(path)
    if not path.is_file():
        raise TrajectoryError(f"waypoint file '{path}' does not exist")
    with path.open(newline="") as fh:
        rows = list(csv.reader(fh))
    if not rows or [c.strip() for c in rows[0]] != ["t", "x", "y"]:
        raise TrajectoryError(f"waypoint file '{path}': the header must be 't,x,y'")
    data = []
    for n, row in enumerate(rows[1:], start=2):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != 3:
            raise TrajectoryError(f"waypoint file '{path}' line {n}: expected 3 columns")
        try:
            vals = [float(c) for c in row]
        except ValueError as exc:
            raise TrajectoryError(f"waypoint file '{path}' line {n}: not a number") from exc
        if not all(math.isfinite(v) for v in vals):
            raise TrajectoryError(f"waypoint file '{path}' line {n}: not finite")
        data.append(vals)
    if len(data) < 2:
        raise TrajectoryError(f"waypoint file '{path}': need at least two waypoints")
    arr = np.array(data)
    return arr[:, 0] - arr[0, 0], arr[:, 1:]


def make_trajectory(name: str, speed: float | None = None,
                    waypoints: str | Path | None = None) -> Trajectory:
    """Build a trajectory by its command-line name.

    Parameters
    ----------
    name : str
        One of :data:`TRAJECTORY_NAMES`.
    speed : float, optional
        Path speed [m/s] for the pool trajectories (default 0.2 m/s); the paper's cases run at
        their published 0.5 m/s per axis and ignore it.
    waypoints : path, optional
        CSV file for ``waypoints``.

    Notes
    -----
    - ``paper_line`` (Eq. 30): x_d = y_d = 0.5 t, 0 <= t <= 15 s, x0 = [0, 0, 0, 0, 0].
    - ``paper_square`` (Eq. 31): 17.5 m square from (0, 3) clockwise at 0.5 m/s, 140 s,
      x0 = [0, 4, pi/4, 0, 0].
    - ``pool_line``: (0.5, 1.0) -> (3.0, 1.0) m, x0 = [0.45, 1.0, 35 deg, 0, 0] (paper Sec. 5.2).
    - ``pool_square``: 2.0 m square counter-clockwise from (1.0, 0.25) m, x0 = [1.0, 0.25,
      -140 deg, 0, 0] (paper Sec. 5.2); three heading changes, as in the experiment.
    - ``circle``: radius 0.8 m about the pool centre; ``figure8``: 2.4 m x 0.8 m lemniscate.
    - ``excitation``: the planned path of the identification run (surge steps, yaw chirps,
      inside the pool), to be flown with controller ``open_loop`` (see :func:`excitation_plan`).
    """
    if speed is not None and not (math.isfinite(speed) and 0.0 < speed <= 1.0):
        raise TrajectoryError(f"--speed must be in (0, 1] m/s, got {speed}")
    v = 0.2 if speed is None else float(speed)
    if name == "paper_line":
        return PolylineTrajectory("paper_line", [0.0, 15.0], [(0.0, 0.0), (7.5, 7.5)],
                                  x0=[0.0, 0.0, 0.0, 0.0, 0.0])
    if name == "paper_square":
        return _square("paper_square", (0.0, 3.0), 17.5, 0.5, x0=[0.0, 4.0, np.pi / 4, 0, 0],
                       ccw=False)
    if name == "pool_line":
        L = 2.5
        return PolylineTrajectory("pool_line", [0.0, L / v], [(0.5, 1.0), (3.0, 1.0)],
                                  x0=[0.45, 1.0, math.radians(35.0), 0.0, 0.0], in_pool=True)
    if name == "pool_square":
        return _square("pool_square", (1.0, 0.25), 2.0, v,
                       x0=[1.0, 0.25, math.radians(-140.0), 0.0, 0.0], in_pool=True)
    if name == "circle":
        return _circle(v)
    if name == "figure8":
        return _figure8(v)
    if name == "excitation":
        return excitation_plan().reference()
    if name == "waypoints":
        if waypoints is None:
            raise TrajectoryError("trajectory 'waypoints' needs --waypoints FILE")
        ts, pts = read_waypoints(waypoints)
        return PolylineTrajectory("waypoints", ts, pts, in_pool=True)
    raise TrajectoryError(f"unknown trajectory '{name}'; choose from {', '.join(TRAJECTORY_NAMES)}")
