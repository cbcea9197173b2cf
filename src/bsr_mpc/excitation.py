"""Open-loop excitation input for identification runs in the pool (Sec. 2.3).

The RLS identification of Eq. (10)-(11) (:mod:`bsr_model.identification`) needs inputs that
make every regressor vary: surge thrust at several levels with acceleration and
deceleration phases (b1, b2, b3), and yaw moment that sweeps from slow to fast with a slowly
changing offset, so that several yaw-rate levels and their changes are seen (a2; a1 and a3
as far as 20 Hz data show them). This module builds such an input as a sequence held over
each sample ``T`` and plans it so that it can be run open loop in the 3.5 m x 2.5 m pool.

Input design
    *Yaw*: a logarithmic chirp ``A sin(phi(t))`` sweeping ``yaw_f_min_hz`` up to
    ``yaw_f_max_hz`` and back down every ``2 yaw_sweep_s``, plus a slow two-tone offset of
    amplitude ``yaw_offset_nm``; the chirp amplitude is lowered where ``2 pi f A`` would exceed
    the moment's increment limit per sample, a cosine taper of ``fade_s`` starts and ends it at
    zero, and a final rate limiter guarantees ``|dFr| <= limit_fraction dfr_max``.
    *Surge*: pulses ("steps" at the largest allowed slope, since a true step would break
    ``|dFu| <= dfu_max``): ramp to a level ``F1``, hold, ramp to a second level ``F2`` of the
    same sign, hold, ramp to zero, rest. Levels, holds and rests are drawn from ``seed``; the
    levels stay below the literal drag at ``speed_fraction`` of its peak speed
    (``b2 u + b3 u|u|`` peaks at 1.2 N near 0.5 m/s), so the robot never reaches the speed
    beyond which the literal model runs away.
Planning (keeping the robot in the pool)
    The robot cannot sway, so the path is bounded by choosing each pulse's *direction*:
    before each pulse both signs are simulated with the nonlinear model
    (:func:`bsr_model.dynamics.rk4_step`) from the planned state, for *both* drag readings
    (``literal`` and ``fossen`` -- they differ by up to a factor two in speed), over the pulse
    and the rest that follows it (so the coasting is included). A sign is admissible when both
    paths keep ``wall_margin_m`` from the walls; of the admissible signs the one ending nearer
    the pool centre is taken (forward and backward pulses then alternate as the heading turns).
    If neither is, the pulse is retried at half and a quarter of its levels and holds, and
    otherwise replaced by a rest (the robot drifts only a few millimetres at rest).
    :func:`check_excitation` verifies the finished sequence by simulation for both readings.

The input starts and ends at zero; increments are counted from a zero command before the
first sample (as the closed-loop metrics do).
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from bsr_model.config import ConfigError, Param, validate
from bsr_model.dynamics import rk4_step
from bsr_model.params import ModelParams

from .base import StepInfo
from .trajectories import POOL_LENGTH_M, POOL_WIDTH_M, Trajectory

__all__ = [
    "EXCITATION_PARAMS",
    "ExcitationCheck",
    "ExcitationError",
    "ExcitationPlan",
    "ExcitationSettings",
    "OpenLoopController",
    "PlannedPath",
    "check_excitation",
    "excitation_inputs",
    "plan_excitation",
]

#: Default start: the pool centre, heading along x, at rest.
POOL_CENTRE_STATE = (POOL_LENGTH_M / 2.0, POOL_WIDTH_M / 2.0, 0.0, 0.0, 0.0)


class ExcitationError(ValueError):
    """An excitation input cannot be built or is infeasible; the message says why."""


#: Declared excitation parameters (prefix ``excitation.``).
EXCITATION_PARAMS: tuple[Param, ...] = (
    Param("excitation.wall_margin_m", 0.2, "smallest distance kept between the robot centre "
          "and the pool walls, for both drag readings [m]", lo=0.0, hi=1.0),
    Param("excitation.speed_fraction", 0.8, "surge levels stay below the literal drag at this "
          "fraction of its peak speed (|u| < fraction * u_peak) [-]", lo=0.05, hi=0.98),
    Param("excitation.limit_fraction", 0.95, "fraction of the force, moment and increment "
          "limits the input may use [-]", lo=0.05, hi=1.0),
    Param("excitation.surge_min_n", 0.25, "smallest surge pulse level [N]", lo=0.0, hi=100.0),
    Param("excitation.hold_min_s", 0.6, "shortest hold of one pulse level [s]", lo=0.0,
          hi=600.0),
    Param("excitation.hold_max_s", 2.5, "longest hold of one pulse level [s]", lo=0.0,
          hi=600.0),
    Param("excitation.rest_min_s", 0.3, "shortest rest after a pulse [s]", lo=0.0, hi=600.0),
    Param("excitation.rest_max_s", 1.5, "longest rest after a pulse [s]", lo=0.0, hi=600.0),
    Param("excitation.yaw_amplitude_nm", 0.055, "yaw chirp amplitude [N*m]", lo=0.0, hi=10.0),
    Param("excitation.yaw_offset_nm", 0.025, "amplitude of the slow yaw-moment offset [N*m]",
          lo=0.0, hi=10.0),
    Param("excitation.yaw_f_min_hz", 0.02, "lowest chirp frequency [Hz]", lo=1e-4, hi=100.0),
    Param("excitation.yaw_f_max_hz", 0.8, "highest chirp frequency [Hz]", lo=1e-4, hi=100.0),
    Param("excitation.yaw_sweep_s", 40.0, "duration of one sweep from the lowest to the "
          "highest chirp frequency (then back down) [s]", lo=0.1, hi=3600.0),
    Param("excitation.fade_s", 2.0, "cosine fade-in and fade-out of the yaw input and the "
          "final surge-free time [s]", lo=0.0, hi=60.0),
)


@dataclass(frozen=True)
class ExcitationSettings:
    """Frozen excitation settings (``excitation.*``; see :data:`EXCITATION_PARAMS`)."""

    wall_margin_m: float = 0.2
    speed_fraction: float = 0.8
    limit_fraction: float = 0.95
    surge_min_n: float = 0.25
    hold_min_s: float = 0.6
    hold_max_s: float = 2.5
    rest_min_s: float = 0.3
    rest_max_s: float = 1.5
    yaw_amplitude_nm: float = 0.055
    yaw_offset_nm: float = 0.025
    yaw_f_min_hz: float = 0.02
    yaw_f_max_hz: float = 0.8
    yaw_sweep_s: float = 40.0
    fade_s: float = 2.0

    def __post_init__(self) -> None:
        flat = {"excitation." + f.name: getattr(self, f.name) for f in fields(self)}
        checked = validate(EXCITATION_PARAMS, flat, where="ExcitationSettings")
        for name, value in checked.items():
            object.__setattr__(self, name.split(".", 1)[1], value)
        for lo, hi in (("hold_min_s", "hold_max_s"), ("rest_min_s", "rest_max_s"),
                       ("yaw_f_min_hz", "yaw_f_max_hz")):
            if getattr(self, lo) > getattr(self, hi):
                raise ConfigError(f"ExcitationSettings: excitation.{lo} = {getattr(self, lo)} "
                                  f"exceeds excitation.{hi} = {getattr(self, hi)}")

    @classmethod
    def from_flat(cls, values: Mapping[str, Any], where: str = "") -> ExcitationSettings:
        """Build from dotted names (``excitation.*``); other keys are ignored."""
        mine = {k: v for k, v in values.items() if k.startswith("excitation.")}
        checked = validate(EXCITATION_PARAMS, mine, where=where)
        return cls(**{k.split(".", 1)[1]: v for k, v in checked.items()})

    def replace(self, **changes: Any) -> ExcitationSettings:
        """A copy with some fields changed (validated again)."""
        d = asdict(self)
        unknown = set(changes) - set(d)
        if unknown:
            raise ConfigError(f"unknown excitation setting(s) {sorted(unknown)}")
        d.update(changes)
        return ExcitationSettings(**d)


# ------------------------------------------------------------------------- checking
@dataclass(frozen=True)
class ExcitationCheck:
    """Result of :func:`check_excitation`.

    Attributes
    ----------
    ok : bool
        All checks passed.
    reasons : tuple of str
        What failed (empty when ``ok``).
    min_clearance_m : dict of str to float
        Smallest distance of the robot centre to a wall over the run, per drag reading [m].
    max_speed : dict of str to float
        Largest ``|u|`` per drag reading [m/s].
    u_peak : float
        Speed of the literal model's drag peak [m/s].
    max_abs_tau : ndarray, shape (2,)
        Largest ``|Fu|, |Fr|`` [N, N*m].
    max_abs_dtau : ndarray, shape (2,)
        Largest per-sample change (from a zero command before the first sample) [N, N*m].
    states : dict of str to ndarray
        The simulated states, shape (N+1, 5), per drag reading.
    """

    ok: bool
    reasons: tuple[str, ...]
    min_clearance_m: dict[str, float]
    max_speed: dict[str, float]
    u_peak: float
    max_abs_tau: NDArray
    max_abs_dtau: NDArray
    states: dict[str, NDArray]


def _clearance(X: NDArray) -> NDArray:
    """Distance of each position to the nearest pool wall [m] (negative outside)."""
    return np.minimum.reduce([X[..., 0], POOL_LENGTH_M - X[..., 0], X[..., 1],
                              POOL_WIDTH_M - X[..., 1]])


def _simulate(x0: NDArray, tau: NDArray, T: float, p: ModelParams) -> NDArray:
    out = np.empty((tau.shape[0] + 1, 5))
    out[0] = x0
    x = x0
    for k in range(tau.shape[0]):
        try:
            x = rk4_step(x, tau[k], T, p)
        except (ValueError, OverflowError):   # math.cos of a runaway state
            x = np.full(5, np.nan)
        out[k + 1] = x
    return out


def _as_state(x0: ArrayLike) -> NDArray:
    x = np.asarray(x0, dtype=float).reshape(-1)
    if x.shape != (5,) or not np.all(np.isfinite(x)):
        raise ExcitationError(f"x0 must be 5 finite numbers [x, y, theta, u, r], got {x0!r}")
    return x


def check_excitation(tau: ArrayLike, model: ModelParams, x0: ArrayLike = POOL_CENTRE_STATE,
                     wall_margin_m: float = 0.2) -> ExcitationCheck:
    """Verify an open-loop input by simulation, for both drag readings.

    Parameters
    ----------
    tau : array_like, shape (N, 2)
        ``[Fu, Fr]`` [N, N*m], ``tau[k]`` held over ``[k T, (k+1) T)``.
    model : ModelParams
        Model and limits; simulated with ``drag='literal'`` and ``drag='fossen'``.
    x0 : array_like, shape (5,)
        Start state (default: pool centre at rest, heading +x).
    wall_margin_m : float
        Required clearance of the robot centre to every wall [m].

    Returns
    -------
    ExcitationCheck
        ``ok`` when |tau| and |dtau| are within the model's limits, both simulated paths stay
        ``wall_margin_m`` from the walls, and ``|u|`` stays below the literal drag peak.
    """
    tau = np.asarray(tau, dtype=float)
    if tau.ndim != 2 or tau.shape[1] != 2 or tau.shape[0] < 1:
        raise ExcitationError(f"tau must have shape (N, 2), got {tau.shape}")
    if not np.all(np.isfinite(tau)):
        raise ExcitationError("tau contains non-finite values")
    x = _as_state(x0)
    reasons: list[str] = []
    tol = 1e-12
    max_tau = np.abs(tau).max(axis=0)
    dtau = np.diff(np.vstack([np.zeros((1, 2)), tau]), axis=0)
    max_dtau = np.abs(dtau).max(axis=0)
    for i, (name, unit) in enumerate((("Fu", "N"), ("Fr", "N*m"))):
        if max_tau[i] > model.tau_max[i] + tol:
            reasons.append(f"|{name}| reaches {max_tau[i]:.4g} {unit}, above the limit "
                           f"{model.tau_max[i]} {unit}")
        if max_dtau[i] > model.dtau_max[i] + tol:
            reasons.append(f"|d{name}| reaches {max_dtau[i]:.4g} {unit} per sample, above the "
                           f"increment limit {model.dtau_max[i]} {unit}")
    u_peak = model.replace(drag="literal").envelope().u_peak
    clear: dict[str, float] = {}
    speed: dict[str, float] = {}
    states: dict[str, NDArray] = {}
    for drag in ("literal", "fossen"):
        p = model.replace(drag=drag)
        X = _simulate(x, tau, model.T, p)
        finite = np.isfinite(X).all(axis=1)
        if not finite.all():
            k = int(np.argmin(finite))
            reasons.append(f"{drag}: the simulated state becomes non-finite at t = "
                           f"{k * model.T:.2f} s")
            X = X[:k]
        states[drag] = X
        c = _clearance(X)
        clear[drag] = float(c.min())
        speed[drag] = float(np.abs(X[:, 3]).max())
        if clear[drag] < wall_margin_m:
            k = int(np.argmin(c))
            reasons.append(f"{drag}: the robot comes {clear[drag]:.3f} m from a wall at t = "
                           f"{k * model.T:.2f} s (at ({X[k, 0]:.2f}, {X[k, 1]:.2f}) m), closer "
                           f"than {wall_margin_m} m")
        if speed[drag] >= u_peak:
            reasons.append(f"{drag}: the surge speed reaches {speed[drag]:.3f} m/s, not below "
                           f"the literal drag peak at {u_peak:.3f} m/s")
    return ExcitationCheck(not reasons, tuple(reasons), clear, speed, u_peak, max_tau, max_dtau,
                           states)


# ------------------------------------------------------------------------- design
def _rate_limit(x: NDArray, dmax: float) -> NDArray:
    """Forward rate limiter from a zero start: ``|y[k] - y[k-1]| <= dmax``."""
    y = np.empty_like(x)
    prev = 0.0
    for k, v in enumerate(x):
        prev += min(max(v - prev, -dmax), dmax)
        y[k] = prev
    return y


def _taper(n: int, n_fade: int) -> NDArray:
    w = np.ones(n)
    if n_fade > 0:
        ramp = 0.5 - 0.5 * np.cos(np.pi * np.arange(n_fade) / n_fade)
        m = min(n_fade, n)
        w[:m] = ramp[:m]
        w[n - m:] = np.minimum(w[n - m:], ramp[:m][::-1])
    return w


def _yaw_input(n: int, p: ModelParams, st: ExcitationSettings,
               rng: np.random.Generator) -> NDArray:
    T = p.T
    t = T * np.arange(n)
    f0, f1, L = st.yaw_f_min_hz, st.yaw_f_max_hz, st.yaw_sweep_s
    # triangle in log-frequency: up over L seconds, down over the next L
    s = (t / L) % 2.0
    s = np.where(s <= 1.0, s, 2.0 - s)
    freq = f0 * (f1 / f0) ** s if f1 > f0 else np.full(n, f0)
    phase = rng.uniform(0.0, 2.0 * np.pi) + 2.0 * np.pi * np.cumsum(freq) * T
    slew = st.limit_fraction * p.dfr_max / T          # N*m/s
    amp = np.minimum(st.yaw_amplitude_nm, 0.8 * slew / (2.0 * np.pi * freq))
    off_f = (0.011, 0.027)
    off_ph = rng.uniform(0.0, 2.0 * np.pi, 2)
    offset = st.yaw_offset_nm * 0.5 * (np.sin(2 * np.pi * off_f[0] * t + off_ph[0])
                                       + np.sin(2 * np.pi * off_f[1] * t + off_ph[1]))
    fr = (offset + amp * np.sin(phase)) * _taper(n, int(round(st.fade_s / T)))
    lim = st.limit_fraction * p.fr_max
    fr = np.clip(fr, -lim, lim)
    fr = _rate_limit(fr, st.limit_fraction * p.dfr_max)
    fr[-1] = 0.0 if abs(fr[-2]) <= st.limit_fraction * p.dfr_max else fr[-1]
    return fr


def _ramp(a: float, b: float, d: float) -> NDArray:
    """Samples going from ``a`` (excluded) to ``b`` (included) in steps of at most ``d``."""
    m = max(1, math.ceil(abs(b - a) / d - 1e-12))
    return a + (b - a) * np.arange(1, m + 1) / m


def _pulse(f1: float, f2: float, n1: int, n2: int, n_rest: int, d: float) -> NDArray:
    return np.concatenate([_ramp(0.0, f1, d), np.full(n1, f1), _ramp(f1, f2, d),
                           np.full(n2, f2), _ramp(f2, 0.0, d), np.zeros(n_rest)])


@dataclass(frozen=True)
class ExcitationPlan:
    """A planned excitation run.

    Attributes
    ----------
    t : ndarray, shape (N,)
        Sample times ``k T`` [s].
    tau : ndarray, shape (N, 2)
        Input ``[Fu, Fr]`` [N, N*m], held over each sample.
    x0 : ndarray, shape (5,)
        Start state.
    model : ModelParams
        The model planned with (its drag reading gives :attr:`states`).
    states : ndarray, shape (N+1, 5)
        Planned states under ``model`` (``states[k]`` at ``t[k]``, the last one at ``N T``).
    check : ExcitationCheck
        The verification by simulation for both drag readings.
    n_pulses : int
        Surge pulses placed.
    n_rests : int
        Pulses that had to be replaced by a rest.
    """

    t: NDArray
    tau: NDArray
    x0: NDArray
    model: ModelParams
    states: NDArray
    check: ExcitationCheck
    n_pulses: int
    n_rests: int

    def reference(self) -> PlannedPath:
        """The planned path as a :class:`bsr_mpc.trajectories.Trajectory` (for the runner)."""
        return PlannedPath(self)

    def controller(self) -> OpenLoopController:
        """An open-loop controller replaying :attr:`tau`."""
        return OpenLoopController(self.tau, self.model.T)


def plan_excitation(duration_s: float, model: ModelParams, seed: int = 0,
                    x0: ArrayLike = POOL_CENTRE_STATE,
                    settings: ExcitationSettings | None = None) -> ExcitationPlan:
    """Plan a surge-pulse / yaw-chirp excitation that stays in the pool (see module notes).

    Parameters
    ----------
    duration_s : float
        Length of the input [s] (rounded to whole samples of ``model.T``).
    model : ModelParams
        Model, limits and sample time ``T``; planned for both drag readings.
    seed : int
        Seed of the pulse levels, holds, rests and the chirp phases.
    x0 : array_like, shape (5,)
        Start state ``[x, y, theta, u, r]`` (default: pool centre at rest, heading +x).
    settings : ExcitationSettings, optional
        Design and margin settings (defaults: :class:`ExcitationSettings()`).

    Returns
    -------
    ExcitationPlan

    Raises
    ------
    ExcitationError
        Bad arguments, a start state closer than the margin to a wall, or a plan that fails
        :func:`check_excitation`.
    """
    st = settings if settings is not None else ExcitationSettings()
    d = float(duration_s)
    T = model.T
    if not (math.isfinite(d) and 0.0 < d <= 24 * 3600.0):
        raise ExcitationError(f"duration_s must be in (0, 86400] s, got {duration_s!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ExcitationError(f"seed must be a non-negative int, got {seed!r}")
    x = _as_state(x0)
    if _clearance(x) < st.wall_margin_m:
        raise ExcitationError(f"start position ({x[0]:.2f}, {x[1]:.2f}) m is closer than "
                              f"{st.wall_margin_m} m to a pool wall")
    n = int(round(d / T))
    if n < 4:
        raise ExcitationError(f"duration_s = {d} s gives fewer than 4 samples of T = {T} s")
    rng = np.random.default_rng(seed)
    fr = _yaw_input(n, model, st, rng)
    lit = model.replace(drag="literal")
    u_max = st.speed_fraction * lit.envelope().u_peak
    f_top = min(float(lit.b2 * u_max + lit.b3 * u_max * abs(u_max)),
                st.limit_fraction * model.fu_max)
    f_low = min(st.surge_min_n, f_top)
    du = st.limit_fraction * model.dfu_max
    models = (lit, model.replace(drag="fossen"))
    xs = [x.copy(), x.copy()]
    centre = np.array([POOL_LENGTH_M / 2.0, POOL_WIDTH_M / 2.0])
    half = centre.copy()
    fu = np.zeros(n)
    k = 0
    k_end = n - int(round(st.fade_s / T)) - 1   # surge-free tail
    n_pulses = n_rests = 0

    def steps(lo: float, hi: float) -> int:
        return int(round(rng.uniform(lo, hi) / T))

    while k < k_end:
        f1, f2 = rng.uniform(f_low, f_top, 2)
        n1, n2 = steps(st.hold_min_s, st.hold_max_s), steps(st.hold_min_s, st.hold_max_s)
        n_rest = max(1, steps(st.rest_min_s, st.rest_max_s))
        chosen: tuple[NDArray, list[NDArray]] | None = None
        for scale in (1.0, 0.5, 0.25):
            prof = _pulse(f1 * scale, f2 * scale, int(n1 * scale), int(n2 * scale), n_rest, du)
            if k + prof.size > k_end:
                break
            best = None
            for sign in (1.0, -1.0):
                seg = np.c_[sign * prof, fr[k:k + prof.size]]
                paths = [_simulate(xi, seg, T, p) for xi, p in zip(xs, models, strict=True)]
                clear = min(float(_clearance(P).min()) for P in paths)
                if clear < st.wall_margin_m:
                    continue
                end = max(float(np.max(np.abs(P[-1, :2] - centre) / half)) for P in paths)
                if best is None or end < best[0]:
                    best = (end, sign * prof, paths)
            if best is not None:
                chosen = (best[1], best[2])
                break
        if chosen is None:
            m = min(n_rest + n1, k_end - k)
            prof = np.zeros(m)
            seg = np.c_[prof, fr[k:k + m]]
            paths = [_simulate(xi, seg, T, p) for xi, p in zip(xs, models, strict=True)]
            chosen = (prof, paths)
            n_rests += 1
        else:
            n_pulses += 1
        prof, paths = chosen
        fu[k:k + prof.size] = prof
        xs = [P[-1] for P in paths]
        k += prof.size
    tau = np.c_[fu, fr]
    check = check_excitation(tau, model, x, st.wall_margin_m)
    if not check.ok:
        raise ExcitationError("the planned excitation is infeasible: " + "; ".join(check.reasons))
    states = check.states[model.drag]
    return ExcitationPlan(T * np.arange(n), tau, x, model, states, check, n_pulses, n_rests)


def excitation_inputs(duration_s: float, T: float, model: ModelParams, seed: int = 0,
                      x0: ArrayLike = POOL_CENTRE_STATE,
                      settings: ExcitationSettings | None = None) -> tuple[NDArray, NDArray]:
    """Open-loop excitation input for an identification run in the pool.

    Parameters
    ----------
    duration_s : float
        Length [s].
    T : float
        Sample time [s]; the input is held over each sample (must equal ``model.T`` or is
        used in its place).
    model : ModelParams
        Model and limits to plan with (both drag readings are checked).
    seed : int
        Seed of the random design choices.
    x0 : array_like, shape (5,)
        Start state (default: pool centre at rest, heading +x).
    settings : ExcitationSettings, optional
        Design settings.

    Returns
    -------
    t : ndarray, shape (N,)
        Sample times [s].
    tau : ndarray, shape (N, 2)
        ``[Fu, Fr]`` [N, N*m], ``tau[k]`` held over ``[t[k], t[k] + T)``.

    Raises
    ------
    ExcitationError
        As :func:`plan_excitation` (infeasible plans included).
    """
    Tf = float(T)
    if not (math.isfinite(Tf) and Tf > 0.0):
        raise ExcitationError(f"T must be a positive sample time [s], got {T!r}")
    p = model if abs(model.T - Tf) < 1e-12 else model.replace(T=Tf)
    plan = plan_excitation(duration_s, p, seed=seed, x0=x0, settings=settings)
    return plan.t, plan.tau


# ------------------------------------------------------------------------- replay
class OpenLoopController:
    """Replays a fixed input with the controllers' ``step(t, x, reference)`` interface.

    Parameters
    ----------
    tau : array_like, shape (N, 2)
        ``[Fu, Fr]`` [N, N*m]; ``tau[k]`` is returned for ``t`` in ``[k T, (k+1) T)``.
        Before 0 and after the end the output is zero.
    T : float
        Sample time [s].
    """

    def __init__(self, tau: ArrayLike, T: float) -> None:
        arr = np.array(tau, dtype=float)
        if arr.ndim != 2 or arr.shape[1] != 2 or arr.shape[0] < 1:
            raise ExcitationError(f"tau must have shape (N, 2), got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise ExcitationError("tau contains non-finite values")
        if not (math.isfinite(T) and T > 0.0):
            raise ExcitationError(f"T must be a positive sample time [s], got {T!r}")
        arr.setflags(write=False)
        self.tau = arr
        self.T = float(T)

    @property
    def duration(self) -> float:
        """Length of the input [s]."""
        return self.tau.shape[0] * self.T

    def reset(self, tau_prev: ArrayLike | None = None) -> None:
        """Nothing to reset (the replay depends on ``t`` only)."""

    def step(self, t: float, x: ArrayLike, reference: Any = None) -> tuple[NDArray, StepInfo]:
        """The input of the sample containing ``t`` [s]; ``x`` and ``reference`` are ignored.

        Returns
        -------
        tau : ndarray, shape (2,)
            ``[Fu, Fr]`` [N, N*m].
        info : StepInfo
            ``status = applied = "open_loop"``.
        """
        t0 = time.perf_counter()
        k = math.floor(float(t) / self.T + 1e-9)
        if 0 <= k < self.tau.shape[0]:
            out = self.tau[k].copy()
        else:
            out = np.zeros(2)
        return out, StepInfo("open_loop", "open_loop", compute_s=time.perf_counter() - t0)


class PlannedPath(Trajectory):
    """The planned states of an :class:`ExcitationPlan` as a reference trajectory.

    For an open-loop run the "reference" is the path the plan predicts; the runner's MSE then
    measures how far the plant strayed from it. States are interpolated linearly between the
    samples; ``du/dt`` and ``dr/dt`` are the per-sample differences.
    """

    def __init__(self, plan: ExcitationPlan) -> None:
        self.name = "excitation"
        self.in_pool = True
        self.duration = float(plan.t.size * plan.model.T)
        self.x0 = plan.x0.copy()
        self._tk = plan.model.T * np.arange(plan.states.shape[0])
        self._X = plan.states
        self._dX = np.vstack([np.diff(plan.states, axis=0) / plan.model.T, np.zeros((1, 5))])
        self._check = plan.check

    def check_feasible(self, p: ModelParams, u_cap: float | None = None,
                       wall_margin: float | None = None) -> Any:
        """The plan's own verification (its input, not a feed-forward derived from the path,
        is what an open-loop run applies): limits, increments, walls, speeds for both drags."""
        from .trajectories import Feasibility

        if self._check.ok:
            return Feasibility(True)
        return Feasibility(False, 0.0, "; ".join(self._check.reasons))

    def _pose_speed(self, t: NDArray):
        tc = np.clip(t, 0.0, self.duration)
        cols = [np.interp(tc, self._tk, self._X[:, i]) for i in range(5)]
        k = np.clip(np.floor(tc / (self._tk[1] - self._tk[0])).astype(int), 0,
                    self._tk.size - 1)
        return (cols[0], cols[1], cols[2], cols[3], cols[4], self._dX[k, 3], self._dX[k, 4])
