"""Thrust <-> PWM pulse width of the water-jet thrusters' ESCs (ROS-free).

Each thruster has a calibration table: thrust [N] at a common grid of pulse widths [us],
non-decreasing in the pulse width, zero inside the ESC deadband
``[neutral - deadband, neutral + deadband]``. Between grid points the curve is piecewise
linear and monotone. Where the thrusts rise strictly and the deadband edges are grid points
(as in the default table; the validation requires neither), it is invertible on each side
of the deadband, so pulse -> thrust -> pulse round-trips to the microsecond.

``thrust -> pulse``: ``|T| < zero_thrust_n`` gives the neutral pulse exactly. A positive
thrust maps onto the forward branch (pulse >= neutral + deadband, the deadband jumped
over), a negative one onto the reverse branch; the result is rounded to whole
microseconds and clipped to the hard limits ``[min_us, max_us]`` (thrust beyond what the
table reaches at a limit saturates there). ``pulse -> thrust`` is the table itself, zero
inside the deadband.

The default table is a **placeholder until bench-calibrated** (see ``docs/thrusters.md``
and ``bsr-thruster-calibrate``): a symmetric curve ``T = +-3.8 N * s^1.5`` with ``s`` the
pulse offset beyond the 25 us deadband over the 375 us that remain to 1100/1900 us
(3.8 N: the paper's maximum thrust, Table 1).
"""

from __future__ import annotations

import math
from bisect import bisect_right
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from bsr_model.config import ConfigError, Param, validate

__all__ = [
    "N_THRUSTERS",
    "PWM_PARAMS",
    "PwmMap",
    "PwmSettings",
    "default_table",
    "settings_with_tables",
]

N_THRUSTERS = 4
_NEUTRAL, _DEADBAND, _MIN, _MAX = 1500, 25, 1100, 1900
_DEFAULT_T_PEAK_N = 3.8  # paper Table 1, "Max thrust"
_DEFAULT_EXPONENT = 1.5


def default_table() -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Placeholder table: pulse grid [us] and thrust [N] (module docstring).

    Grid: 1100-1900 us every 50 us plus the deadband edges 1475 and 1525 us.
    """
    grid = sorted(set(range(_MIN, _MAX + 1, 50)) | {_NEUTRAL - _DEADBAND, _NEUTRAL + _DEADBAND})
    span = (_MAX - _NEUTRAL) - _DEADBAND
    thrust = []
    for p in grid:
        off = abs(p - _NEUTRAL) - _DEADBAND
        t = 0.0 if off <= 0 else _DEFAULT_T_PEAK_N * (off / span) ** _DEFAULT_EXPONENT
        thrust.append(round(float(np.sign(p - _NEUTRAL) * t), 6) + 0.0)
    return tuple(float(p) for p in grid), tuple(thrust)


_GRID, _THRUST = default_table()

#: Declared PWM parameters; ``pwm.thrust_<k>_n`` belongs to the k-th name of ``thrusters.names``.
PWM_PARAMS: tuple[Param, ...] = (
    Param("pwm.neutral_us", _NEUTRAL, "ESC neutral (zero thrust) pulse width [us]",
          kind="int", lo=500, hi=2500),
    Param("pwm.deadband_us", _DEADBAND, "half-width of the ESC deadband around neutral, "
          "pulses within it give zero thrust [us]", kind="int", lo=0, hi=500),
    Param("pwm.min_us", _MIN, "hard lower pulse-width limit, never sent below [us]",
          kind="int", lo=500, hi=2500),
    Param("pwm.max_us", _MAX, "hard upper pulse-width limit, never sent above [us]",
          kind="int", lo=500, hi=2500),
    Param("pwm.zero_thrust_n", 0.005, "thrust magnitude below which the neutral pulse is "
          "sent (no chatter across the deadband) [N]", lo=0.0, hi=1.0),
    Param("pwm.table_us", list(_GRID), "calibration grid: pulse widths, strictly "
          "increasing, common to all thrusters [us]", kind="float_list", lo=500.0, hi=2500.0),
    *(
        Param(f"pwm.thrust_{k}_n", list(_THRUST), f"calibration: thrust of thruster {k} "
              "(thrusters.names order) at each pwm.table_us pulse, non-decreasing, zero "
              "inside the deadband [N]", kind="float_list", lo=-100.0, hi=100.0)
        for k in range(1, N_THRUSTERS + 1)
    ),
)


@dataclass(frozen=True)
class PwmSettings:
    """Frozen, validated PWM settings (field meanings: :data:`PWM_PARAMS`).

    Attributes
    ----------
    neutral_us, deadband_us, min_us, max_us : int
        Neutral pulse, deadband half-width, hard limits [us].
    zero_thrust_n : float
        Thrust magnitude sent as neutral [N].
    table_us : tuple of float
        Calibration pulse grid [us], strictly increasing.
    thrust_n : tuple of tuple of float
        Per thruster, thrust [N] at each grid pulse.
    """

    neutral_us: int = _NEUTRAL
    deadband_us: int = _DEADBAND
    min_us: int = _MIN
    max_us: int = _MAX
    zero_thrust_n: float = 0.005
    table_us: tuple[float, ...] = _GRID
    thrust_n: tuple[tuple[float, ...], ...] = (_THRUST,) * N_THRUSTERS

    def __post_init__(self) -> None:
        object.__setattr__(self, "table_us", tuple(float(v) for v in self.table_us))
        object.__setattr__(self, "thrust_n", tuple(tuple(float(v) for v in row)
                                                   for row in self.thrust_n))
        validate(PWM_PARAMS, self.to_flat(), where="PwmSettings")
        _check_consistency(self)

    @classmethod
    def from_flat(cls, values: Mapping[str, Any], where: str = "") -> PwmSettings:
        """Build from dotted ROS names (``pwm.*``); other keys are ignored."""
        mine = {k: v for k, v in values.items() if k.startswith("pwm.")}
        c = validate(PWM_PARAMS, mine, where=where)
        try:
            return cls(
                neutral_us=c["pwm.neutral_us"], deadband_us=c["pwm.deadband_us"],
                min_us=c["pwm.min_us"], max_us=c["pwm.max_us"],
                zero_thrust_n=c["pwm.zero_thrust_n"], table_us=c["pwm.table_us"],
                thrust_n=tuple(c[f"pwm.thrust_{k}_n"] for k in range(1, N_THRUSTERS + 1)),
            )
        except ConfigError as exc:
            raise ConfigError(f"{where}: {exc}" if where else str(exc)) from exc

    def to_flat(self) -> dict[str, Any]:
        """The ``pwm.*`` parameters (lists as lists) that rebuild these settings."""
        if len(self.thrust_n) != N_THRUSTERS:
            raise ConfigError(f"PwmSettings: need {N_THRUSTERS} thrust tables, "
                              f"got {len(self.thrust_n)}")
        out: dict[str, Any] = {
            "pwm.neutral_us": self.neutral_us, "pwm.deadband_us": self.deadband_us,
            "pwm.min_us": self.min_us, "pwm.max_us": self.max_us,
            "pwm.zero_thrust_n": self.zero_thrust_n, "pwm.table_us": list(self.table_us),
        }
        for k, row in enumerate(self.thrust_n, start=1):
            out[f"pwm.thrust_{k}_n"] = list(row)
        return out


def _check_consistency(s: PwmSettings) -> None:
    tag = "PwmSettings"
    lo_db, hi_db = s.neutral_us - s.deadband_us, s.neutral_us + s.deadband_us
    if not s.min_us < lo_db <= s.neutral_us <= hi_db < s.max_us:
        raise ConfigError(
            f"{tag}: need pwm.min_us < neutral - deadband and neutral + deadband < pwm.max_us, "
            f"got min {s.min_us}, neutral {s.neutral_us} +- {s.deadband_us}, max {s.max_us}")
    g = np.asarray(s.table_us)
    if len(g) < 2 or np.any(np.diff(g) <= 0):
        raise ConfigError(f"{tag}: 'pwm.table_us' must be strictly increasing, got {g.tolist()}")
    if g[0] > lo_db or g[-1] < hi_db:
        raise ConfigError(f"{tag}: 'pwm.table_us' must span the deadband "
                          f"[{lo_db}, {hi_db}] us, got [{g[0]}, {g[-1]}]")
    for k, row in enumerate(s.thrust_n, start=1):
        name = f"pwm.thrust_{k}_n"
        t = np.asarray(row)
        if t.shape != g.shape:
            raise ConfigError(f"{tag}: '{name}' must have one value per pwm.table_us entry "
                              f"({len(g)}), got {len(t)}")
        if np.any(np.diff(t) < 0):
            i = int(np.argmax(np.diff(t) < 0))
            raise ConfigError(f"{tag}: '{name}' must be non-decreasing in the pulse width, "
                              f"but falls from {t[i]} N at {g[i]} us to {t[i + 1]} N at "
                              f"{g[i + 1]} us")
        inside = (g >= lo_db) & (g <= hi_db)
        if np.any(t[inside] != 0.0):
            raise ConfigError(f"{tag}: '{name}' must be 0 inside the deadband "
                              f"[{lo_db}, {hi_db}] us")
        # beyond the deadband the curve must rise strictly, or thrust -> pulse is ambiguous
        for side, sel in (("forward", g > hi_db), ("reverse", g < lo_db)):
            ts = t[sel]
            if ts.size and (np.any(np.diff(ts) <= 0) or (side == "forward" and ts[0] <= 0)
                            or (side == "reverse" and ts[-1] >= 0)):
                raise ConfigError(f"{tag}: '{name}' must be strictly monotone with the right "
                                  f"sign on the {side} side of the deadband")


class PwmMap:
    """Per-thruster thrust <-> pulse-width conversion (module docstring).

    Parameters
    ----------
    settings : PwmSettings, optional
        Tables and limits (default: the placeholder table for every thruster).
    """

    def __init__(self, settings: PwmSettings | None = None) -> None:
        self.settings = s = settings or PwmSettings()
        g = np.asarray(s.table_us)
        lo_db, hi_db = s.neutral_us - s.deadband_us, s.neutral_us + s.deadband_us
        self._grid = g
        self._tables = [np.asarray(row) for row in s.thrust_n]
        # per thruster, the inverse branches as plain-float breakpoints for to_pulse (the
        # thrusts strictly increasing, the pulses, the slopes between them), or None when a
        # branch is the single deadband edge and the thrust saturates at the hard limit
        self._fwd: list[_Branch | None] = []
        self._rev: list[_Branch | None] = []
        lo_lim, hi_lim = [], []
        for t in self._tables:
            # forward branch: (hi_db, 0) then the strictly rising table points beyond it
            sel = g > hi_db
            self._fwd.append(_branch(np.r_[0.0, t[sel]], np.r_[float(hi_db), g[sel]]))
            sel = g < lo_db
            self._rev.append(_branch(np.r_[t[sel], 0.0], np.r_[g[sel], float(lo_db)]))
            lo_lim.append(self._table_thrust(t, float(s.min_us)))
            hi_lim.append(self._table_thrust(t, float(s.max_us)))
        self._t_lo = np.array(lo_lim)
        self._t_hi = np.array(hi_lim)

    @property
    def n(self) -> int:
        """Number of thrusters."""
        return len(self._tables)

    @property
    def thrust_limits(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Per thruster, the thrust [N] at the hard pulse limits ``(at min_us, at max_us)``."""
        return self._t_lo.copy(), self._t_hi.copy()

    def covers(self, t_min: ArrayLike, t_max: ArrayLike) -> bool:
        """Whether every thruster reaches ``[t_min, t_max]`` [N] within the pulse limits."""
        return bool(np.all(self._t_lo <= np.asarray(t_min, float) + 1e-12)
                    and np.all(self._t_hi >= np.asarray(t_max, float) - 1e-12))

    def neutral(self) -> NDArray[np.int64]:
        """The neutral pulse width [us] on every channel."""
        return np.full(self.n, self.settings.neutral_us, dtype=np.int64)

    def _table_thrust(self, t: NDArray, p: float) -> float:
        s = self.settings
        if abs(p - s.neutral_us) <= s.deadband_us:
            return 0.0
        return float(np.interp(p, self._grid, t))

    def to_pulse(self, thrusts: ArrayLike) -> NDArray[np.int64]:
        """Pulse widths [us], whole microseconds within ``[min_us, max_us]``, for ``thrusts``
        [N] (shape (n,), thruster order).

        Raises
        ------
        ValueError
            If ``thrusts`` has the wrong shape or is not finite.
        """
        s = self.settings
        zero, neutral, lo, hi = s.zero_thrust_n, s.neutral_us, s.min_us, s.max_us
        out = []
        # plain floats and bisect (np.interp's arithmetic, see _interp): a numpy call per
        # thruster cost more than the interpolation itself
        for ti, fwd, rev in zip(_floats(thrusts, self.n, "thrusts"), self._fwd, self._rev,
                                strict=True):
            if abs(ti) < zero or ti == 0.0:
                out.append(neutral)
                continue
            if ti > 0:
                p = _interp(ti, fwd) if fwd is not None else float(hi)
            else:
                p = _interp(ti, rev) if rev is not None else float(lo)
            out.append(min(max(round(p), lo), hi))
        return np.array(out, dtype=np.int64)

    def to_thrust(self, pulses: ArrayLike) -> NDArray[np.float64]:
        """Thrust [N] per thruster for ``pulses`` [us] (shape (n,)); pulses beyond the hard
        limits are read at the limit, pulses inside the deadband give 0."""
        p = _vector(pulses, self.n, "pulses")
        s = self.settings
        p = np.clip(p, s.min_us, s.max_us)
        return np.array([self._table_thrust(t, float(pi))
                         for t, pi in zip(self._tables, p, strict=True)]) + 0.0


#: An inverse branch: breakpoint thrusts [N] (strictly increasing), their pulses [us], and
#: the slope [us/N] of each segment.
_Branch = tuple[list[float], list[float], list[float]]


def _branch(thrust: NDArray, pulse: NDArray) -> _Branch | None:
    if thrust.size < 2:
        return None
    xs, ys = thrust.tolist(), pulse.tolist()
    slopes = [(ys[j + 1] - ys[j]) / (xs[j + 1] - xs[j]) for j in range(len(xs) - 1)]
    return xs, ys, slopes


def _interp(x: float, branch: _Branch) -> float:
    """``np.interp(x, xs, ys)`` for a finite ``x`` with the same arithmetic (numpy's
    ``arr_interp``: the end values beyond the ends, the table value at a breakpoint, else
    ``slope * (x - xs[j]) + ys[j]`` with ``slope = (ys[j+1] - ys[j]) / (xs[j+1] - xs[j])``)."""
    xs, ys, slopes = branch
    if x < xs[0]:
        return ys[0]
    if x >= xs[-1]:
        return ys[-1]
    j = bisect_right(xs, x) - 1  # xs[j] <= x < xs[j + 1]
    if xs[j] == x:
        return ys[j]
    return slopes[j] * (x - xs[j]) + ys[j]


def _floats(v: ArrayLike, n: int, what: str) -> list[float]:
    """``v`` as ``n`` finite Python floats (the checks of :func:`_vector`, without its
    array reductions for the common case, a float array of the right shape)."""
    if isinstance(v, np.ndarray) and v.dtype == np.float64 and v.shape == (n,):
        out = v.tolist()
    else:
        out = _vector(v, n, what).tolist()
    if not all(map(math.isfinite, out)):
        raise ValueError(f"{what} must be finite, got {out}")
    return out


def _vector(v: ArrayLike, n: int, what: str) -> NDArray[np.float64]:
    try:
        a = np.array(v, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{what} must be {n} numbers, got {v!r}") from exc
    if a.shape != (n,):
        raise ValueError(f"{what} must have shape ({n},), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{what} must be finite, got {a.tolist()}")
    return a


def settings_with_tables(base: PwmSettings, table_us: Sequence[float],
                         thrust_n: Sequence[Sequence[float]]) -> PwmSettings:
    """A copy of ``base`` with a new calibration grid and tables (validated)."""
    return PwmSettings(neutral_us=base.neutral_us, deadband_us=base.deadband_us,
                       min_us=base.min_us, max_us=base.max_us,
                       zero_thrust_n=base.zero_thrust_n, table_us=tuple(table_us),
                       thrust_n=tuple(tuple(r) for r in thrust_n))
