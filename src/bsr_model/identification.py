"""Online recursive-least-squares identification of the surge and yaw equations (Sec. 2.3).

The model (Eq. 10-11) is linear in its unknowns::

    a1 dr/dt + a2 r + a3 r|r| = Fr        (yaw,   Theta = [a1, a2, a3])
    b1 du/dt + b2 u + b3 u|u| = Fu        (surge, Theta = [b1, b2, b3])

so each equation is a regression ``y = phi^T Theta`` with the force as output and
``phi = [dv/dt, v, v|v|]`` (``v`` = u or r). As in the paper, :class:`RecursiveLeastSquares`
starts from ``Theta0 = 0``, ``P0 = 1e5 I`` (optionally with a forgetting factor), and the
speeds come from differencing the camera positions and the headings, because the robot has
no velocity sensor. :func:`identify` runs the whole chain on a logged record. How it turns
positions into regressors, and why, is what decides the accuracy:

1. **Velocities by differencing** (:func:`differenced_rates`). Between samples ``k`` and
   ``k+1`` the heading-signed displacement ``dp . [cos, sin](theta_mid)`` (``theta_mid`` the
   mean of the two unwrapped headings) is the distance travelled, with the sign of the
   heading. It is used instead of ``|dp|``: for a robot without sway they agree, but under
   camera noise ``E|dp|`` exceeds ``|E dp|`` (+11 % at 0.3 m/s, 5 mm noise and 20 Hz; in
   the tests it makes b2 22 % too small), while the projection is unbiased. The chord is
   scaled to the arc of a constant turn (``(dtheta/2) / sin(dtheta/2)``). Divided by the
   sample interval this is the exact *mean* speed over the interval, so it belongs to the
   interval's midpoint, not to either sample.
   The yaw rate is the unwrapped heading difference over the interval, likewise a mean.
   Accelerations are differences of consecutive interval means and belong to the sample in
   between.

2. **Filtered equations instead of pointwise ones.** Pointwise regression of the differenced
   signals fails twice at the paper's 20 Hz: (a) the thrust is held over each sample (ZOH)
   and the yaw transient ``a1/a2 = 17 ms`` is shorter than the 50 ms sample, so the rate
   inside an interval is far from linear and no alignment of samples makes the pointwise
   equation hold; (b) the second difference of positions amplifies camera noise by
   ``1/dt^2`` (5 mm gives about 5 m/s^2 of noise on du/dt). Instead each regression row is
   the equation averaged over a window ``[c, c+W]`` with a smooth weight ``g`` (``sin^4``,
   normalised to unit area; ``g``, ``g'``, ``g''``, ``g'''`` vanish at both ends)::

       a1 <r'>_g + a2 <r>_g + a3 <r|r|>_g = <Fr>_g,   <z>_g = int g z dt.

   Integrating by parts moves the derivatives onto the known kernel:
   ``<r>_g = -int g' theta dt`` and ``<r'>_g = int g'' theta dt`` (the same for surge with
   the travelled distance ``S = sum of the signed distances of step 1``). This is the
   differencing of step 1 followed by a low-pass filter, rearranged by summation by parts so
   that the filter's derivatives are exact instead of differenced. The integrals are
   trapezoid sums over the samples; since ``theta`` and ``S`` are C^1 (the ZOH steps make
   only dr/dt jump) and the integrand's first derivative vanishes at the window ends, the
   O(dt^2) term of the trapezoid error cancels -- no sub-sample alignment is needed. The force side
   is exact for ZOH thrust: ``<F>_g = sum_k F_k (G(t_k+1) - G(t_k))`` with ``G`` the kernel's
   antiderivative, so each thrust sample goes with exactly the time it was applied. With W
   a few tens of samples the window also averages the noise.

3. **The quadratic term** cannot be integrated by parts. ``<v|v|>_g`` is a midpoint sum of
   ``v_s|v_s|`` where ``v_s`` is the speed over a span of about ``rate_smoothing_s``
   (positions that many intervals apart; one interval for clean data). Noise of variance
   ``s^2`` on ``v_s`` biases ``v_s|v_s|`` by about ``sign(v) s^2``; that known bias
   (``s^2 erf(v_s / (sqrt(2) s))``) is subtracted, with ``s`` from the measurement noise.

4. **Errors in the regressors.** The force is known exactly, the regressors carry the
   camera noise, so plain least squares shrinks the estimates (b1 by -12 % at 20 Hz, 5 mm,
   W = 1 s; -1 % with the compensation below). The noise part of every row is linear in
   the position (heading) noise, so its covariance ``Sigma_j`` is known from the kernel
   weights and the noise variance. The bias-compensated estimate (BCLS, Sagara & Wada 1977) is
   ``Theta = (P^-1 - sum Sigma_j)^-1 P^-1 Theta_RLS = (I - P sum Sigma_j)^-1 Theta_RLS``,
   applied after every RLS update (the online estimate) and at the end. The noise standard
   deviation is estimated from the data (robust MAD of third divided differences, which
   cancel the smooth motion), or given, or compensation is off.

5. **RLS over the rows.** Rows arrive in time order (one per window advance) and feed
   :class:`RecursiveLeastSquares` with the paper's ``Theta0 = 0``, ``P0 = 1e5 I``. Each row
   is weighted by the number of samples it advances over (``sqrt(hop)`` on ``phi`` and
   ``y``), so that the prior ``P0`` weighs against the data as in a pointwise regression
   of all samples (unweighted, the 1e5 prior alone shifts a3 by 0.2 % at 1 kHz), and the
   forgetting factor is per sample (``lambda^hop`` per row).

6. **Uncertainty and diagnostics.** The standard uncertainty is ``sqrt(diag(sigma^2 P))``
   with ``sigma^2`` the residual variance of the rows, inflated by the residual
   autocorrelation of overlapping windows (Bartlett), and ``P`` the (compensated) RLS
   covariance. Each equation reports R^2 and the normalised RMS residual of the filtered
   equation, and the condition number of the information matrix ``P^-1`` scaled to unit
   diagonal: above ``condition_limit`` the regressors are nearly collinear (the input did
   not vary enough) and a warning names the parameters of the weak direction. An estimate
   is flagged poorly determined when its relative uncertainty exceeds ``rel_std_limit``,
   when its equation is not excited well enough (all three then: ``sigma^2 P`` measures
   noise, not collinearity, so a near-perfect fit along a collinear family looks
   confident), or when the noise was too large to compensate.

At 20 Hz the yaw terms a1 and a3 are hard to see: the a1 r' term is a few percent of the
moment for slow excitation (the transient is over within one sample) and a3 r|r| is about
0.2 % of the drag at 0.7 rad/s. With 2-5 mm and 0.2-0.5 deg of noise a1 comes out with a
5-10 % uncertainty and a3 flagged (uncertainty beyond 100 %), both with honest error bars.
b1, b2, b3 and a2 are identifiable from slow, rich excitation: surge thrust changing over
seconds (|Fu| below the literal drag peak of 1.2 N in steady state, so |u| < 0.5 m/s) and
yaw-rate levels that vary slowly. Sampling the yaw transient itself (about 1 kHz) makes all
six parameters identifiable.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.special import erf

from .config import ConfigError, Param, validate
from .params import ModelParams

__all__ = [
    "IDENTIFICATION_PARAMS",
    "DifferencedRates",
    "EquationFit",
    "IdentificationError",
    "IdentificationResult",
    "IdentificationSettings",
    "RecursiveLeastSquares",
    "differenced_rates",
    "identify",
]


class IdentificationError(ValueError):
    """The identification input is unusable (shapes, sampling, length); the message says why."""


#: Declared identification parameters (prefix ``identification.``).
IDENTIFICATION_PARAMS: tuple[Param, ...] = (
    Param("identification.window_s", 2.0, "length W of the averaging window of one regression "
          "row [s] (rounded to whole samples, at least 4)", lo=1e-4, hi=3600.0),
    Param("identification.hop_fraction", 0.5, "window advance between rows as a fraction of "
          "W [-]", lo=0.01, hi=1.0),
    Param("identification.rate_smoothing_s", 0.25, "time span of the speed used in the "
          "quadratic drag regressor [s] (0: one sample interval; use 0 for noise-free data)",
          lo=0.0, hi=60.0),
    Param("identification.p0", 1e5, "initial RLS covariance P0 = p0 I (paper: 1e5)",
          lo=1e-12, hi=1e15),
    Param("identification.forgetting", 1.0, "RLS forgetting factor lambda per sample in "
          "(0, 1] (1: no forgetting; memory about 1/(1-lambda) samples)", lo=1e-3, hi=1.0),
    Param("identification.surge_speed", "projection", "surge distance per sample: "
          "projection (displacement along the heading, unbiased under noise) or distance "
          "(|displacement| signed by the heading, as the paper)", kind="str",
          choices=("projection", "distance")),
    Param("identification.noise_compensation", "estimate", "errors-in-variables bias "
          "compensation: estimate the measurement noise from the data, use the given "
          "position_noise_m/heading_noise_rad, or off", kind="str",
          choices=("estimate", "given", "off")),
    Param("identification.position_noise_m", 0.0, "camera position noise 1-sigma per axis "
          "[m] (noise_compensation: given)", lo=0.0, hi=1.0),
    Param("identification.heading_noise_rad", 0.0, "heading noise 1-sigma [rad] "
          "(noise_compensation: given)", lo=0.0, hi=1.0),
    Param("identification.rel_std_limit", 0.2, "flag an estimate as poorly determined when "
          "its standard uncertainty exceeds this fraction of its magnitude [-]",
          lo=1e-9, hi=1e9),
    Param("identification.condition_limit", 1e3, "warn of missing excitation when the "
          "condition number of the scaled information matrix exceeds this [-]",
          lo=1.0, hi=1e16),
)


@dataclass(frozen=True)
class IdentificationSettings:
    """Frozen identification settings (``identification.*``; see :data:`IDENTIFICATION_PARAMS`)."""

    window_s: float = 2.0
    hop_fraction: float = 0.5
    rate_smoothing_s: float = 0.25
    p0: float = 1e5
    forgetting: float = 1.0
    surge_speed: str = "projection"
    noise_compensation: str = "estimate"
    position_noise_m: float = 0.0
    heading_noise_rad: float = 0.0
    rel_std_limit: float = 0.2
    condition_limit: float = 1e3

    def __post_init__(self) -> None:
        flat = {"identification." + f.name: getattr(self, f.name) for f in fields(self)}
        checked = validate(IDENTIFICATION_PARAMS, flat, where="IdentificationSettings")
        for name, value in checked.items():
            object.__setattr__(self, name.split(".", 1)[1], value)

    @classmethod
    def from_flat(cls, values: Mapping[str, Any], where: str = "") -> IdentificationSettings:
        """Build from dotted names (``identification.*``); other keys are ignored."""
        mine = {k: v for k, v in values.items() if k.startswith("identification.")}
        checked = validate(IDENTIFICATION_PARAMS, mine, where=where)
        return cls(**{k.split(".", 1)[1]: v for k, v in checked.items()})

    def replace(self, **changes: Any) -> IdentificationSettings:
        """A copy with some fields changed (validated again)."""
        d = asdict(self)
        unknown = set(changes) - set(d)
        if unknown:
            raise ConfigError(f"unknown identification setting(s) {sorted(unknown)}")
        d.update(changes)
        return IdentificationSettings(**d)


# ---------------------------------------------------------------------------------- RLS
class RecursiveLeastSquares:
    """Recursive least squares with exponential forgetting.

    Minimises ``sum_i lambda^(k-i) (y_i - phi_i^T theta)^2 + lambda^k (theta - theta0)^T
    P0^-1 (theta - theta0)`` sample by sample::

        K     = P phi / (lambda + phi^T P phi)
        theta = theta + K (y - phi^T theta)
        P     = (P - K phi^T P) / lambda

    Parameters
    ----------
    n : int
        Number of parameters.
    p0 : float or array_like
        Initial covariance: a scalar (``p0 I``), a diagonal (n,) or a full SPD (n, n) matrix.
    forgetting : float
        Forgetting factor ``lambda`` in (0, 1]; 1 weighs all samples equally, ``lambda < 1``
        has a memory of about ``1/(1-lambda)`` samples.
    theta0 : array_like, optional
        Initial estimate (default zeros, as the paper).
    """

    def __init__(self, n: int, p0: float | ArrayLike = 1e5, forgetting: float = 1.0,
                 theta0: ArrayLike | None = None) -> None:
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise ValueError(f"RLS: the number of parameters n must be a positive int, got {n!r}")
        lam = float(forgetting)
        if not (math.isfinite(lam) and 0.0 < lam <= 1.0):
            raise ValueError(f"RLS: forgetting factor must lie in (0, 1], got {forgetting!r}")
        P = np.asarray(p0, dtype=float)
        if P.ndim == 0:
            P = float(P) * np.eye(n)
        elif P.shape == (n,):
            P = np.diag(P)
        elif P.shape != (n, n):
            raise ValueError(f"RLS: p0 must be a scalar, ({n},) or ({n}, {n}), got shape "
                             f"{P.shape}")
        if not np.all(np.isfinite(P)) or not np.allclose(P, P.T):
            raise ValueError("RLS: p0 must be finite and symmetric")
        if np.linalg.eigvalsh(P).min() <= 0.0:
            raise ValueError("RLS: p0 must be positive definite")
        th = np.zeros(n) if theta0 is None else np.array(theta0, dtype=float).reshape(-1)
        if th.shape != (n,) or not np.all(np.isfinite(th)):
            raise ValueError(f"RLS: theta0 must be {n} finite numbers")
        self._n = int(n)
        self._lam = lam
        self._P = P.copy()
        self._theta = th
        self._cost = 0.0
        self._count = 0
        self._weight = 0.0

    @property
    def n(self) -> int:
        """Number of parameters."""
        return self._n

    @property
    def forgetting(self) -> float:
        """Forgetting factor ``lambda``."""
        return self._lam

    @property
    def theta(self) -> NDArray:
        """Current estimate, shape (n,) (a copy)."""
        return self._theta.copy()

    @property
    def covariance(self) -> NDArray:
        """Current matrix ``P``, shape (n, n) (a copy); ``sigma^2 P`` is the estimate's
        covariance for residuals of variance ``sigma^2``."""
        return self._P.copy()

    @property
    def n_updates(self) -> int:
        """Number of samples processed."""
        return self._count

    @property
    def effective_samples(self) -> float:
        """``sum_i lambda^(k-i)``: the number of samples the estimate remembers."""
        return self._weight

    @property
    def cost(self) -> float:
        """Minimum of the weighted cost so far (weighted residual sum of squares; the prior
        term included)."""
        return self._cost

    @property
    def residual_variance(self) -> float:
        """``cost / (effective_samples - n)`` (``nan`` until there are more samples than
        parameters)."""
        dof = self._weight - self._n
        return self._cost / dof if dof > 0 else float("nan")

    def update(self, phi: ArrayLike, y: float) -> float:
        """Process one sample; returns the a-priori prediction error ``y - phi^T theta``.

        Parameters
        ----------
        phi : array_like, shape (n,)
            Regressor.
        y : float
            Measured output.
        """
        ph = np.asarray(phi, dtype=float).reshape(-1)
        if ph.shape != (self._n,):
            raise ValueError(f"RLS: phi must have {self._n} elements, got shape "
                             f"{np.shape(phi)}")
        yv = float(y)
        if not (np.all(np.isfinite(ph)) and math.isfinite(yv)):
            raise ValueError(f"RLS: phi and y must be finite, got phi={ph}, y={yv}")
        lam = self._lam
        Pphi = self._P @ ph
        denom = lam + float(ph @ Pphi)
        K = Pphi / denom
        err = yv - float(ph @ self._theta)
        self._theta = self._theta + K * err
        P = (self._P - np.outer(K, Pphi)) / lam
        self._P = 0.5 * (P + P.T)
        self._cost = lam * self._cost + lam * err * err / denom
        self._count += 1
        self._weight = lam * self._weight + 1.0
        return err


# ------------------------------------------------------------------------ differencing
@dataclass(frozen=True)
class DifferencedRates:
    """Speeds and accelerations by differencing, as in the paper.

    Attributes
    ----------
    t_mid : ndarray, shape (N-1,)
        Interval midpoints [s]; ``u`` and ``r`` are the mean speeds over each interval.
    u : ndarray, shape (N-1,)
        Surge speed [m/s] (``base_link`` x), heading-signed.
    r : ndarray, shape (N-1,)
        Yaw rate [rad/s] from unwrapped heading differences.
    t_acc : ndarray, shape (N-2,)
        Interior sample times [s] where the accelerations belong.
    du_dt : ndarray, shape (N-2,)
        Surge acceleration [m/s^2]: difference of consecutive ``u`` over the midpoint spacing.
    dr_dt : ndarray, shape (N-2,)
        Yaw acceleration [rad/s^2].
    """

    t_mid: NDArray
    u: NDArray
    r: NDArray
    t_acc: NDArray
    du_dt: NDArray
    dr_dt: NDArray


def _as_record(t: ArrayLike, x_pos: ArrayLike, y_pos: ArrayLike, theta: ArrayLike
               ) -> tuple[NDArray, NDArray, NDArray, NDArray]:
    arrs = []
    for name, a in (("t", t), ("x_pos", x_pos), ("y_pos", y_pos), ("theta", theta)):
        v = np.asarray(a, dtype=float)
        if v.ndim != 1:
            raise IdentificationError(f"{name} must be one-dimensional, got shape {v.shape}")
        if not np.all(np.isfinite(v)):
            raise IdentificationError(f"{name} contains non-finite values")
        arrs.append(v)
    n = arrs[0].size
    for name, v in zip(("x_pos", "y_pos", "theta"), arrs[1:], strict=True):
        if v.size != n:
            raise IdentificationError(f"{name} has {v.size} samples but t has {n}")
    if n < 3:
        raise IdentificationError(f"need at least 3 samples, got {n}")
    if np.any(np.diff(arrs[0]) <= 0.0):
        k = int(np.argmax(np.diff(arrs[0]) <= 0.0))
        raise IdentificationError(f"t must be strictly increasing (t[{k + 1}] = "
                                  f"{arrs[0][k + 1]} after t[{k}] = {arrs[0][k]})")
    return arrs[0], arrs[1], arrs[2], arrs[3]


def differenced_rates(t: ArrayLike, x_pos: ArrayLike, y_pos: ArrayLike, theta: ArrayLike,
                      surge_speed: str = "projection") -> DifferencedRates:
    """Surge speed, yaw rate and their derivatives by differencing positions and headings.

    Parameters
    ----------
    t : array_like, shape (N,)
        Sample times [s], strictly increasing.
    x_pos, y_pos : array_like, shape (N,)
        Position in the ``pool`` frame [m].
    theta : array_like, shape (N,)
        Heading [rad] (wrapped or not; it is unwrapped here).
    surge_speed : {"projection", "distance"}
        ``projection``: displacement along the mean heading of the interval; ``distance``:
        ``|displacement|`` with the sign of that projection. Both are scaled from chord to
        arc for a constant turn over the interval.

    Returns
    -------
    DifferencedRates
    """
    t, x, y, th = _as_record(t, x_pos, y_pos, theta)
    if surge_speed not in ("projection", "distance"):
        raise IdentificationError(f"surge_speed must be 'projection' or 'distance', got "
                                  f"{surge_speed!r}")
    thu = np.unwrap(th)
    dt = np.diff(t)
    dth = np.diff(thu)
    thm = 0.5 * (thu[1:] + thu[:-1])
    dx, dy = np.diff(x), np.diff(y)
    proj = dx * np.cos(thm) + dy * np.sin(thm)
    if surge_speed == "distance":
        proj = np.hypot(dx, dy) * np.sign(proj)
    ds = proj / np.sinc(dth / (2.0 * np.pi))  # chord -> arc: (dth/2)/sin(dth/2)
    u = ds / dt
    r = dth / dt
    half = 0.5 * (t[2:] - t[:-2])
    return DifferencedRates(
        t_mid=0.5 * (t[1:] + t[:-1]), u=u, r=r, t_acc=t[1:-1].copy(),
        du_dt=np.diff(u) / half, dr_dt=np.diff(r) / half,
    )


# ------------------------------------------------------------------ filtered regression
_KNORM = 8.0 / 3.0  # int_0^W sin^4(pi s/W) ds = 3W/8


def _kernel(s: NDArray, W: float) -> tuple[NDArray, NDArray, NDArray, NDArray]:
    """Unit-area ``g = sin^4(pi s/W)`` on [0, W]: ``g, g', g''`` and the antiderivative ``G``."""
    inside = (s >= 0.0) & (s <= W)
    x = np.pi * np.clip(s, 0.0, W) / W
    c = np.pi / W
    sn, cs = np.sin(x), np.cos(x)
    a = _KNORM / W
    g = np.where(inside, a * sn**4, 0.0)
    g1 = np.where(inside, a * 4.0 * sn**3 * cs * c, 0.0)
    g2 = np.where(inside, a * (12.0 * sn**2 * cs**2 - 4.0 * sn**4) * c * c, 0.0)
    G = (x - (2.0 / 3.0) * np.sin(2.0 * x) + np.sin(4.0 * x) / 12.0) / np.pi
    return g, g1, g2, G


def _noise_std(t: NDArray, z: NDArray) -> float:
    """Robust white-noise 1-sigma of samples ``z(t)`` from third divided differences."""
    if z.size < 8:
        return 0.0
    wsq = np.zeros(z.size - 3)
    dd = np.zeros(z.size - 3)
    for j in range(4):
        w = np.ones(z.size - 3)
        for i in range(4):
            if i != j:
                w = w / (t[j:j + z.size - 3] - t[i:i + z.size - 3])
        dd += w * z[j:j + z.size - 3]
        wsq += w * w
    zn = dd / np.sqrt(wsq)
    return float(1.4826 * np.median(np.abs(zn - np.median(zn))))


@dataclass(frozen=True)
class _Rows:
    phi: NDArray        # (m, 3)
    y: NDArray          # (m,)
    t_row: NDArray      # (m,) time each row becomes available (window end) [s]
    sigma: NDArray      # (m, 3, 3) noise covariance of each row's regressor


def _rows(t: NDArray, coord: NDArray, force: NDArray, n_win: int, n_hop: int, h: int,
          noise_std: float) -> _Rows:
    """Filtered regression rows of one equation (see the module docstring)."""
    N = t.size
    dt = np.diff(t)
    tm = 0.5 * (t[1:] + t[:-1])
    # trapezoid weights over all samples
    wtr = np.empty(N)
    wtr[1:-1] = 0.5 * (t[2:] - t[:-2])
    wtr[0], wtr[-1] = 0.5 * dt[0], 0.5 * dt[-1]
    # speed over a symmetric span of 2 hi + 1 intervals for the quadratic term
    idx = np.arange(N - 1)
    hi_ = np.minimum(np.minimum(h, idx), N - 2 - idx)
    lo, up = idx - hi_, idx + hi_ + 1
    span = t[up] - t[lo]
    vs = (coord[up] - coord[lo]) / span
    s2v = 2.0 * noise_std**2 / span**2
    q = vs * np.abs(vs)
    dq = 2.0 * np.abs(vs)
    if noise_std > 0.0:
        sv = np.sqrt(s2v)
        q = q - s2v * erf(vs / (math.sqrt(2.0) * sv))
        dq = dq - sv * math.sqrt(2.0 / math.pi) * np.exp(-0.5 * (vs / sv) ** 2)
    starts = range(0, N - 1 - n_win + 1, n_hop)
    m = len(starts)
    phi = np.empty((m, 3))
    y = np.empty(m)
    t_row = np.empty(m)
    sigma = np.zeros((m, 3, 3))
    for j, k0 in enumerate(starts):
        k1 = k0 + n_win
        c0 = t[k0]
        W = t[k1] - c0
        ks = slice(k0, k1 + 1)
        _, g1, g2, G = _kernel(t[ks] - c0, W)
        gm = _kernel(tm[k0:k1] - c0, W)[0]
        wa = wtr[ks] * g2
        wb = -wtr[ks] * g1
        wc = gm * dt[k0:k1]
        phi[j, 0] = wa @ coord[ks]
        phi[j, 1] = wb @ coord[ks]
        phi[j, 2] = wc @ q[k0:k1]
        y[j] = force[k0:k1] @ np.diff(G)
        t_row[j] = t[k1]
        if noise_std > 0.0:
            base = max(0, k0 - h - 1)
            M = np.zeros((3, min(N, k1 + h + 2) - base))
            M[0, k0 - base:k1 + 1 - base] = wa
            M[1, k0 - base:k1 + 1 - base] = wb
            om = wc * dq[k0:k1] / span[k0:k1]
            np.add.at(M[2], up[k0:k1] - base, om)
            np.add.at(M[2], lo[k0:k1] - base, -om)
            sigma[j] = noise_std**2 * (M @ M.T)
    return _Rows(phi, y, t_row, sigma)


# -------------------------------------------------------------------------- results
@dataclass(frozen=True)
class EquationFit:
    """Identification result of one equation (surge Eq. 11 or yaw Eq. 10).

    Attributes
    ----------
    names : tuple of str
        Parameter names, e.g. ``("b1", "b2", "b3")``.
    theta : ndarray, shape (3,)
        Final estimate (bias-compensated when compensation was applied).
    std : ndarray, shape (3,)
        Standard uncertainty ``sqrt(diag(sigma^2 kappa P))``.
    covariance : ndarray, shape (3, 3)
        ``sigma^2 kappa P`` (P compensated like ``theta``).
    theta_rls : ndarray, shape (3,)
        The plain RLS estimate, before the noise compensation.
    sigma2 : float
        Residual variance of the filtered rows [N^2 or (N*m)^2].
    inflation : float
        ``kappa >= 1``: variance factor for the autocorrelation of overlapping rows.
    r2 : float
        Coefficient of determination of the filtered equation.
    nrmse : float
        RMS residual over RMS of the filtered force.
    condition : float
        Condition number of the information matrix ``P^-1`` scaled to unit diagonal.
    excitation_ok : bool
        ``condition <= condition_limit``.
    rel_std : ndarray, shape (3,)
        ``std / |theta|``.
    poorly_determined : tuple of str
        Names whose ``rel_std`` exceeds ``rel_std_limit``; all three when ``excitation_ok``
        is false or the noise could not be compensated.
    noise_std : float
        Measurement noise 1-sigma used for compensation [m or rad] (0: none).
    noise_ratio : float
        Largest eigenvalue of ``P sum Sigma_j``: the share of the regressor information that
        is noise (0 clean, near 1 the noise dominates; compensation skipped at >= 1).
    n_rows : int
        Number of regression rows (windows).
    row_times : ndarray, shape (n_rows,)
        Time each row became available (end of its window) [s].
    theta_history : ndarray, shape (n_rows, 3)
        The online estimate after each row.
    warnings : tuple of str
        Human-readable problems found.
    """

    names: tuple[str, str, str]
    theta: NDArray
    std: NDArray
    covariance: NDArray
    theta_rls: NDArray
    sigma2: float
    inflation: float
    r2: float
    nrmse: float
    condition: float
    excitation_ok: bool
    rel_std: NDArray
    poorly_determined: tuple[str, ...]
    noise_std: float
    noise_ratio: float
    n_rows: int
    row_times: NDArray
    theta_history: NDArray
    warnings: tuple[str, ...]

    def value(self, name: str) -> float:
        """Estimate of one parameter by name."""
        return float(self.theta[self.names.index(name)])


@dataclass(frozen=True)
class IdentificationResult:
    """Both equations' fits; see :class:`EquationFit`.

    Attributes
    ----------
    surge : EquationFit
        ``b1`` [kg], ``b2`` [N*s/m], ``b3`` [N*s^2/m^2].
    yaw : EquationFit
        ``a1`` [N*m*s^2/rad], ``a2`` [N*m*s/rad], ``a3`` [N*m*s^2/rad^2].
    settings : IdentificationSettings
        The settings used.
    """

    surge: EquationFit
    yaw: EquationFit
    settings: IdentificationSettings

    @property
    def values(self) -> dict[str, float]:
        """``{"a1": ..., ..., "b3": ...}`` (b3, a3 as the signed coefficients of u|u|, r|r|)."""
        out = {n: float(v) for n, v in zip(self.yaw.names, self.yaw.theta, strict=True)}
        out.update({n: float(v) for n, v in zip(self.surge.names, self.surge.theta, strict=True)})
        return out

    @property
    def std(self) -> dict[str, float]:
        """Standard uncertainties by name."""
        out = {n: float(v) for n, v in zip(self.yaw.names, self.yaw.std, strict=True)}
        out.update({n: float(v) for n, v in zip(self.surge.names, self.surge.std, strict=True)})
        return out

    @property
    def poorly_determined(self) -> tuple[str, ...]:
        """Names of the estimates flagged as poorly determined."""
        return self.yaw.poorly_determined + self.surge.poorly_determined

    @property
    def excitation_ok(self) -> bool:
        """Both equations were excited well enough (condition numbers within the limit)."""
        return self.surge.excitation_ok and self.yaw.excitation_ok

    @property
    def warnings(self) -> tuple[str, ...]:
        """All warnings, yaw first."""
        return self.yaw.warnings + self.surge.warnings

    def _mapped(self, drag: str, skip: tuple[str, ...]) -> dict[str, float]:
        vals = {k: v for k, v in self.values.items() if k not in skip}
        if drag == "fossen":
            # the fossen reading damps with |b3|, |a3| and stores them as negative derivatives
            for k in ("a3", "b3"):
                if k in vals:
                    if vals[k] < 0.0:
                        raise IdentificationError(
                            f"identified {k} = {vals[k]:.4g} < 0 means the drag falls with "
                            "speed, which the 'fossen' drag reading cannot represent; use "
                            "drag 'literal'")
                    vals[k] = -vals[k]
        elif drag != "literal":
            raise IdentificationError(f"drag must be 'literal' or 'fossen', got {drag!r}")
        return vals

    def to_model_params(self, base: ModelParams,
                        skip_poorly_determined: bool = False) -> ModelParams:
        """``base`` with the identified a1..a3, b1..b3 (validated by :class:`ModelParams`).

        Parameters
        ----------
        base : ModelParams
            Supplies everything else (limits, sample time, drag reading). With
            ``drag='fossen'`` the quadratic coefficients are stored as ``-|estimate|``.
        skip_poorly_determined : bool
            Keep ``base``'s value for estimates flagged as poorly determined.

        Raises
        ------
        IdentificationError
            A quadratic coefficient the drag reading cannot represent.
        bsr_model.config.ConfigError
            An estimate outside the model parameter's declared range (e.g. a1 <= 0).
        """
        skip = self.poorly_determined if skip_poorly_determined else ()
        return base.replace(**self._mapped(base.drag, skip))

    def to_flat(self, drag: str = "literal") -> dict[str, Any]:
        """The estimates as ``model.*`` parameters (for a ROS parameter file), with
        ``model.drag`` naming the reading the quadratic coefficients are written for."""
        out: dict[str, Any] = {f"model.{k}": v for k, v in self._mapped(drag, ()).items()}
        out["model.drag"] = drag
        return out


# ------------------------------------------------------------------------- pipeline
def _fit_equation(names: tuple[str, str, str], t: NDArray, coord: NDArray, force: NDArray,
                  n_win: int, n_hop: int, h: int, noise_std: float,
                  st: IdentificationSettings) -> EquationFit:
    rows = _rows(t, coord, force, n_win, n_hop, h, noise_std)
    m = rows.y.size
    # each row stands for the n_hop samples it advances over: weigh it so, so that P0 and
    # the per-sample forgetting factor mean what they mean for a pointwise regression
    sw = math.sqrt(n_hop)
    phi_w, y_w, sig_w = rows.phi * sw, rows.y * sw, rows.sigma * n_hop
    lam = st.forgetting**n_hop
    rls = RecursiveLeastSquares(3, st.p0, lam)
    sig_acc = np.zeros((3, 3))
    hist = np.empty((m, 3))
    eye = np.eye(3)
    theta = rls.theta
    P_used = rls.covariance
    ratio = 0.0
    for j in range(m):
        rls.update(phi_w[j], y_w[j])
        sig_acc = lam * sig_acc + sig_w[j]
        P = rls.covariance
        theta, P_used, ratio = rls.theta, P, 0.0
        if noise_std > 0.0:
            PS = P @ sig_acc
            ratio = float(np.max(np.real(np.linalg.eigvals(PS))))
            if ratio < 1.0 - 1e-9:
                theta = np.linalg.solve(eye - PS, rls.theta)
                P_used = np.linalg.solve(eye - PS, P)
                P_used = 0.5 * (P_used + P_used.T)
        hist[j] = theta
    warnings: list[str] = []
    tag = "yaw" if names[0] == "a1" else "surge"
    e = rows.y - rows.phi @ theta
    wts = lam ** np.arange(m - 1, -1, -1, dtype=float)
    dof = max(float(wts.sum()) - 3.0, 1.0)
    sigma2 = float(wts @ (e * e)) / dof          # of the filtered equation rows
    n_lag = max(0, math.ceil(n_win / n_hop) - 1)
    kappa = 1.0
    ee = float(e @ e)
    if n_lag and ee > 0.0 and m > n_lag + 3:
        acc = sum((1.0 - lag / (n_lag + 1)) * float(e[:-lag] @ e[lag:]) / ee
                  for lag in range(1, n_lag + 1))
        kappa = max(1.0, 1.0 + 2.0 * acc)
    cov = (sigma2 * n_hop) * kappa * P_used      # rows were weighted by n_hop
    std = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    yc = rows.y - rows.y.mean()
    sst = float(yc @ yc)
    r2 = 1.0 - ee / sst if sst > 0.0 else float("nan")
    rms_y = float(np.sqrt(np.mean(rows.y**2)))
    nrmse = float(np.sqrt(np.mean(e * e))) / rms_y if rms_y > 0.0 else float("nan")
    info = np.linalg.inv(rls.covariance)
    d = np.sqrt(np.diag(info))
    scaled = info / np.outer(d, d)
    evals, evecs = np.linalg.eigh(0.5 * (scaled + scaled.T))
    cond = float(evals[-1] / evals[0]) if evals[0] > 0.0 else float("inf")
    excitation_ok = cond <= st.condition_limit
    weak = tuple(names[i] for i in range(3) if abs(evecs[i, 0]) > 0.3)
    noisy = noise_std > 0.0 and ratio >= 1.0 - 1e-9
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = np.where(theta != 0.0, std / np.abs(theta), np.inf)
    # flagged: a large relative uncertainty, data that do not excite the equation (the
    # uncertainty measures noise, not collinearity, and errors along the unexcited direction
    # leak into every estimate), or noise that could not be compensated
    poor = tuple(n for i, n in enumerate(names)
                 if not rel[i] <= st.rel_std_limit or not excitation_ok or noisy)
    if not excitation_ok:
        warnings.append(
            f"{tag}: the data lack excitation: condition number {cond:.3g} of the scaled "
            f"information matrix exceeds {st.condition_limit:.3g}; the regressors of "
            f"{', '.join(weak)} are nearly collinear (vary the {tag} input's level and rate)")
    for i in range(3):
        if not rel[i] <= st.rel_std_limit:
            warnings.append(
                f"{names[i]} is poorly determined: {theta[i]:.4g} +- {std[i]:.3g} "
                f"({100.0 * rel[i]:.0f} % relative uncertainty)")
    if noisy:
        warnings.append(
            f"{tag}: measurement noise ({noise_std:.3g}) dominates the regressors; noise "
            "compensation was skipped and the estimates are biased toward zero (use longer "
            "windows or a longer record)")
    elif ratio > 0.5:
        warnings.append(
            f"{tag}: measurement noise makes up {100.0 * ratio:.0f} % of the regressor "
            "information; the compensated estimates rely on the noise model")
    return EquationFit(
        names=names, theta=theta, std=std, covariance=cov, theta_rls=rls.theta,
        sigma2=sigma2, inflation=kappa, r2=r2, nrmse=nrmse, condition=cond,
        excitation_ok=excitation_ok, rel_std=rel, poorly_determined=poor,
        noise_std=noise_std, noise_ratio=ratio, n_rows=m, row_times=rows.t_row,
        theta_history=hist, warnings=tuple(warnings),
    )


def identify(t: ArrayLike, x_pos: ArrayLike, y_pos: ArrayLike, theta: ArrayLike,
             tau: ArrayLike, settings: IdentificationSettings | None = None,
             **overrides: Any) -> IdentificationResult:
    """Identify a1..a3 (Eq. 10) and b1..b3 (Eq. 11) from a logged run.

    Parameters
    ----------
    t : array_like, shape (N,)
        Sample times [s], strictly increasing (uniform or not).
    x_pos, y_pos : array_like, shape (N,)
        Measured position in the ``pool`` frame [m] (e.g. camera fixes).
    theta : array_like, shape (N,)
        Measured heading [rad], counter-clockwise from the pool's x axis.
    tau : array_like, shape (N-1, 2) or (N, 2)
        Applied input ``[Fu, Fr]`` [N, N*m]; ``tau[k]`` is held from ``t[k]`` to ``t[k+1]``
        (a last row is ignored).
    settings : IdentificationSettings, optional
        Defaults to :class:`IdentificationSettings()`.
    **overrides
        Settings fields to change, e.g. ``window_s=0.1``.

    Returns
    -------
    IdentificationResult

    Raises
    ------
    IdentificationError
        Mismatched or non-finite input, non-increasing times, or a record shorter than
        three windows.
    """
    st = settings if settings is not None else IdentificationSettings()
    if overrides:
        st = st.replace(**overrides)
    tt, xx, yy, th = _as_record(t, x_pos, y_pos, theta)
    N = tt.size
    u_in = np.asarray(tau, dtype=float)
    if u_in.ndim != 2 or u_in.shape[1] != 2 or u_in.shape[0] not in (N - 1, N):
        raise IdentificationError(f"tau must have shape ({N - 1}, 2) or ({N}, 2) for {N} "
                                  f"samples, got {u_in.shape}")
    u_in = u_in[:N - 1]
    if not np.all(np.isfinite(u_in)):
        raise IdentificationError("tau contains non-finite values")
    dt_med = float(np.median(np.diff(tt)))
    n_win = max(4, int(round(st.window_s / dt_med)))
    n_hop = max(1, int(round(st.hop_fraction * n_win)))
    if N - 1 < n_win + 2 * n_hop:
        raise IdentificationError(
            f"record too short: {N} samples ({tt[-1] - tt[0]:.3g} s) give fewer than 3 "
            f"windows of {n_win} samples ({st.window_s} s) advancing by {n_hop}")
    h = max(0, int(round((st.rate_smoothing_s / dt_med - 1.0) / 2.0)))
    rates = differenced_rates(tt, xx, yy, th, st.surge_speed)
    dts = np.diff(tt)
    dist = np.concatenate(([0.0], np.cumsum(rates.u * dts)))   # travelled distance S [m]
    head = np.concatenate(([0.0], np.cumsum(rates.r * dts))) + np.unwrap(th)[0]
    if st.noise_compensation == "estimate":
        s_pos, s_head = _noise_std(tt, dist), _noise_std(tt, head)
    elif st.noise_compensation == "given":
        s_pos, s_head = st.position_noise_m, st.heading_noise_rad
    else:
        s_pos = s_head = 0.0
    surge = _fit_equation(("b1", "b2", "b3"), tt, dist, u_in[:, 0], n_win, n_hop, h,
                          s_pos, st)
    yaw = _fit_equation(("a1", "a2", "a3"), tt, head, u_in[:, 1], n_win, n_hop, h,
                        s_head, st)
    return IdentificationResult(surge=surge, yaw=yaw, settings=st)
