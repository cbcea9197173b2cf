"""Extended Kalman filter for the BSR's planar state from camera fixes and the IMU.

State ``x = [x, y, theta, u, r]`` (``pool`` position [m], heading [rad], surge speed [m/s] and
yaw rate [rad/s] in ``base_link``), the order used everywhere in the suite.

Process models (``localization.process_model``):

``kinematic`` (default)
    Unicycle kinematics ``x' = u cos(theta)``, ``y' = u sin(theta)``, ``theta' = r`` with ``u``
    and ``r`` random walks. Over a step ``dt`` at constant ``u, r`` the mean moves along the
    exact arc::

        theta+ = theta + r dt
        x+     = x + u (sin(theta+) - sin(theta)) / r      (x + u dt cos(theta) for r -> 0)
        y+     = y - u (cos(theta+) - cos(theta)) / r      (y + u dt sin(theta) for r -> 0)

    and the transition matrix ``F = d(x+)/dx`` is that map's exact Jacobian (see
    :func:`arc_step`).
``dynamic``
    ``u`` and ``r`` follow the identified surge/yaw model ``bsr_model.dynamics.f`` driven by
    the applied wrench (:meth:`PoseEKF.set_input`); the mean is integrated with
    ``rk4_step``, ``F = expm(A_c dt)`` with ``A_c`` the model's continuous Jacobian.

Process noise: continuous white noise of spectral densities ``diag(q_p, q_p, q_theta, q_u,
q_r)`` on ``(x, y, theta, u, r)``, discretized exactly for the linearized model with Van Loan's
method (``Q_d = int_0^dt e^{A s} Q_c e^{A^T s} ds``).

Measurements:

* camera fix ``(x, y[, yaw])`` with the fix's covariance (or the configured one);
* IMU ``yaw`` and/or ``yaw_rate`` (``angular_velocity.z``).

Every update is gated: the normalized innovation squared ``nu^T S^-1 nu`` is compared with the
chi-square quantile of ``localization.gate_probability`` for the measurement's dimension, and
a measurement beyond it is rejected (counted in :attr:`PoseEKF.counts`). After
``localization.reinit_after_rejections`` camera rejections in a row the filter re-initializes
its position from the next fix (the robot was moved, or the filter diverged). A measurement
stamped earlier than the last processed one is dropped (counted); the filter never goes back
in time. ``theta`` is kept continuous (unwrapped): yaw innovations are wrapped to (-pi, pi], the
state is not, so a turning robot's heading keeps growing past +-pi.

:meth:`PoseEKF.predict` is a forecast: it returns the estimate at a later time without moving
the filter, so a late measurement (stamped after the last processed one but before the last
forecast) is still used. A missed camera detection therefore simply means no update: the next
forecast or update propagates across the gap.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from typing import Any, Protocol

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike, NDArray
from scipy.stats import chi2

from bsr_model.config import ConfigError, Param, validate
from bsr_model.dynamics import rk4_step
from bsr_model.linearization import continuous_jacobians
from bsr_model.params import ModelParams

__all__ = [
    "LOCALIZATION_PARAMS",
    "Estimate",
    "FixLike",
    "LocalizationSettings",
    "PoseEKF",
    "arc_step",
    "kinematic_process_noise",
    "wrap_angle",
]

#: Declared filter parameters.
LOCALIZATION_PARAMS: tuple[Param, ...] = (
    Param("localization.process_model", "kinematic", "process model: kinematic (unicycle, u "
          "and r random walks) or dynamic (u, r driven by the applied wrench through the "
          "identified model)", kind="str", choices=("kinematic", "dynamic")),
    Param("localization.position_noise", 1e-5, "position random-walk spectral density q_p "
          "(waves, side slip) [m^2/s]", lo=0.0, hi=10.0),
    Param("localization.yaw_noise", 1e-5, "heading random-walk spectral density q_theta "
          "[rad^2/s]", lo=0.0, hi=10.0),
    Param("localization.accel_noise", 0.02, "surge acceleration white-noise spectral density "
          "q_u [m^2/s^3]", lo=1e-12, hi=100.0),
    Param("localization.yaw_accel_noise", 0.2, "yaw acceleration white-noise spectral density "
          "q_r [rad^2/s^3]", lo=1e-12, hi=1000.0),
    Param("localization.camera_position_std_m", 0.005, "camera fix position 1-sigma, used when "
          "a fix carries no covariance [m]", lo=1e-6, hi=10.0),
    Param("localization.camera_yaw_std_rad", 0.05, "camera fix yaw 1-sigma, used when a fix "
          "carries no covariance [rad]", lo=1e-6, hi=10.0),
    Param("localization.use_camera_yaw", True, "fuse the camera fix's yaw when it has one",
          kind="bool"),
    Param("localization.imu_yaw_std_rad", 0.01, "IMU yaw 1-sigma [rad]", lo=1e-6, hi=10.0),
    Param("localization.imu_yaw_rate_std", 0.02, "IMU yaw-rate 1-sigma [rad/s]", lo=1e-6,
          hi=10.0),
    Param("localization.gate_probability", 0.9995, "chi-square gate: probability mass of "
          "the innovation accepted [-]", lo=0.5, hi=1.0 - 1e-12),
    Param("localization.reinit_after_rejections", 40, "re-initialize the position from the "
          "camera after this many camera rejections in a row (0: never)", kind="int", lo=0,
          hi=100000),
    Param("localization.initial_speed_std", 0.2, "1-sigma of the surge speed at "
          "initialization [m/s]", lo=1e-6, hi=10.0),
    Param("localization.initial_yaw_rate_std", 0.3, "1-sigma of the yaw rate at "
          "initialization [rad/s]", lo=1e-6, hi=100.0),
)

_COUNTERS = ("camera_accepted", "camera_rejected", "camera_dropped", "imu_accepted",
             "imu_rejected", "imu_dropped", "reinitialized")


def wrap_angle(a: float) -> float:
    """Wrap an angle [rad] to (-pi, pi]."""
    w = math.remainder(a, 2.0 * math.pi)
    return math.pi if w == -math.pi else w


@dataclass(frozen=True)
class LocalizationSettings:
    """Frozen filter settings (``localization.*``; see :data:`LOCALIZATION_PARAMS`)."""

    process_model: str = "kinematic"
    position_noise: float = 1e-5
    yaw_noise: float = 1e-5
    accel_noise: float = 0.02
    yaw_accel_noise: float = 0.2
    camera_position_std_m: float = 0.005
    camera_yaw_std_rad: float = 0.05
    use_camera_yaw: bool = True
    imu_yaw_std_rad: float = 0.01
    imu_yaw_rate_std: float = 0.02
    gate_probability: float = 0.9995
    reinit_after_rejections: int = 40
    initial_speed_std: float = 0.2
    initial_yaw_rate_std: float = 0.3

    def __post_init__(self) -> None:
        flat = {"localization." + f.name: getattr(self, f.name) for f in fields(self)}
        checked = validate(LOCALIZATION_PARAMS, flat, where="LocalizationSettings")
        for name, value in checked.items():
            object.__setattr__(self, name.split(".", 1)[1], value)

    @classmethod
    def from_flat(cls, values: Mapping[str, Any], where: str = "") -> LocalizationSettings:
        """Build from dotted names (``localization.*``); other keys are ignored."""
        mine = {k: v for k, v in values.items() if k.startswith("localization.")}
        checked = validate(LOCALIZATION_PARAMS, mine, where=where)
        return cls(**{k.split(".", 1)[1]: v for k, v in checked.items()})

    def replace(self, **changes: Any) -> LocalizationSettings:
        """A copy with some fields changed (validated again)."""
        d = asdict(self)
        unknown = set(changes) - set(d)
        if unknown:
            raise ConfigError(f"unknown localization setting(s) {sorted(unknown)}")
        d.update(changes)
        return LocalizationSettings(**d)


class FixLike(Protocol):
    """What :meth:`PoseEKF.update_camera` reads from a fix (e.g. a ``CameraFix``)."""

    x: float
    y: float
    yaw: float | None
    covariance: Any


@dataclass(frozen=True)
class Estimate:
    """The filter's estimate at one time.

    Attributes
    ----------
    t : float
        Time [s] the estimate refers to.
    state : ndarray, shape (5,)
        ``[x, y, theta, u, r]`` (theta unwrapped).
    covariance : ndarray, shape (5, 5)
        Its covariance.
    status : str
        ``"initialized"``, ``"accepted"``, ``"rejected"``, ``"dropped"`` or ``"predicted"``.
    nis : float or None
        Normalized innovation squared of the update, if one was tried.
    """

    t: float
    state: NDArray
    covariance: NDArray
    status: str
    nis: float | None = None


def kinematic_process_noise(theta: float, u: float, qc: tuple[float, ...], dt: float
                            ) -> NDArray:
    """Discrete process noise of the kinematic model linearized at heading ``theta``, speed
    ``u``, in closed form.

    ``Qd = int_0^dt exp(A s) Qc exp(A s)^T ds`` for the unicycle's continuous Jacobian ``A``
    (``dx/dtheta = -u sin theta``, ``dx/du = cos theta``, ``dy/dtheta = u cos theta``,
    ``dy/du = sin theta``, ``dtheta/dr = 1``) and a diagonal white-noise intensity ``Qc``.
    ``A^3 = 0``, so ``exp(A s) = I + A s + A^2 s^2 / 2`` exactly and every entry is a
    polynomial in ``dt``: the same matrix as Van Loan's block exponential (the tests compare
    them), without a 10 x 10 matrix exponential per time update.

    Parameters
    ----------
    theta : float
        Heading of the linearization point [rad].
    u : float
        Surge speed of the linearization point [m/s].
    qc : tuple of 5 floats
        Diagonal of ``Qc`` over ``(x, y, theta, u, r)``: [m^2/s, m^2/s, rad^2/s, m^2/s^3,
        rad^2/s^3].
    dt : float
        Step [s].

    Returns
    -------
    ndarray, shape (5, 5)
        ``Qd``, symmetric, in the units of the state covariance.
    """
    q0, q1, q2, q3, q4 = qc
    a02, a03 = -u * math.sin(theta), math.cos(theta)
    a12, a13 = u * math.cos(theta), math.sin(theta)
    d2, d3, d4, d5 = dt * dt / 2.0, dt**3 / 3.0, dt**4 / 8.0, dt**5 / 20.0
    d3_6 = dt**3 / 6.0
    q00 = q0 * dt + (q2 * a02 * a02 + q3 * a03 * a03) * d3 + q4 * a02 * a02 * d5
    q01 = (q2 * a02 * a12 + q3 * a03 * a13) * d3 + q4 * a02 * a12 * d5
    q11 = q1 * dt + (q2 * a12 * a12 + q3 * a13 * a13) * d3 + q4 * a12 * a12 * d5
    q02, q12 = (q2 * d2 + q4 * d4) * a02, (q2 * d2 + q4 * d4) * a12
    q03, q13 = q3 * a03 * d2, q3 * a13 * d2
    q04, q14 = q4 * a02 * d3_6, q4 * a12 * d3_6
    q22, q24 = q2 * dt + q4 * d3, q4 * d2
    return np.array([[q00, q01, q02, q03, q04],
                     [q01, q11, q12, q13, q14],
                     [q02, q12, q22, 0.0, q24],
                     [q03, q13, 0.0, q3 * dt, 0.0],
                     [q04, q14, q24, 0.0, q4 * dt]])


def arc_step(x: NDArray, dt: float) -> tuple[NDArray, NDArray]:
    """Exact unicycle motion over ``dt`` [s] at constant ``u, r``, and its Jacobian.

    Parameters
    ----------
    x : ndarray, shape (5,)
        ``[x, y, theta, u, r]``.
    dt : float
        Step [s], >= 0.

    Returns
    -------
    x_next : ndarray, shape (5,)
    F : ndarray, shape (5, 5)
        ``d x_next / d x``. With ``theta+ = theta + r dt``, ``S = sin theta+ - sin theta``,
        ``C = cos theta+ - cos theta``: ``dx+/dtheta = u C / r``, ``dx+/du = S / r``,
        ``dx+/dr = u (dt cos theta+ r - S) / r^2`` and likewise for y with
        ``y+ = y - u C / r``; the r -> 0 limits use the second-order series.
    """
    X, Y, th, u, r = (float(v) for v in x)
    th1 = th + r * dt
    F = np.eye(5)
    F[2, 4] = dt
    if abs(r * dt) > 1e-4:
        S = math.sin(th1) - math.sin(th)
        C = math.cos(th1) - math.cos(th)
        X1 = X + u * S / r
        Y1 = Y - u * C / r
        F[0, 2] = u * C / r
        F[1, 2] = u * S / r
        F[0, 3] = S / r
        F[1, 3] = -C / r
        F[0, 4] = u * (dt * math.cos(th1) * r - S) / (r * r)
        F[1, 4] = u * (dt * math.sin(th1) * r + C) / (r * r)
    else:
        # series in r about the straight line (error O(r^2 dt^3))
        c, s = math.cos(th), math.sin(th)
        X1 = X + u * dt * (c - 0.5 * r * dt * s)
        Y1 = Y + u * dt * (s + 0.5 * r * dt * c)
        F[0, 2] = -u * dt * (s + 0.5 * r * dt * c)
        F[1, 2] = u * dt * (c - 0.5 * r * dt * s)
        F[0, 3] = dt * (c - 0.5 * r * dt * s)
        F[1, 3] = dt * (s + 0.5 * r * dt * c)
        F[0, 4] = -0.5 * u * dt * dt * s
        F[1, 4] = 0.5 * u * dt * dt * c
    return np.array([X1, Y1, th1, u, r]), F


_EYE5 = np.eye(5)
_EYE5.setflags(write=False)
_LEADING = {1: [0], 2: [0, 1], 3: [0, 1, 2]}


class PoseEKF:
    """EKF over ``[x, y, theta, u, r]`` fusing camera fixes and IMU yaw / yaw rate.

    Parameters
    ----------
    settings : LocalizationSettings, optional
        Noise, gate and model choice.
    model : ModelParams, optional
        Needed (and only used) for ``process_model = "dynamic"``; default ``ModelParams()``.

    Notes
    -----
    Not initialized until the first camera fix (an IMU reading before it is remembered for the
    initial heading and yaw rate); until then every method returns ``None``.
    """

    def __init__(self, settings: LocalizationSettings | None = None,
                 model: ModelParams | None = None) -> None:
        self.settings = settings or LocalizationSettings()
        self.model = model or ModelParams()
        s = self.settings
        self._qc_diag = (s.position_noise, s.position_noise, s.yaw_noise, s.accel_noise,
                         s.yaw_accel_noise)
        self._qc = np.diag(self._qc_diag)
        self._ready = False
        self._x = np.zeros(5)
        self._P = np.eye(5)
        self._t = -math.inf
        self._tau = np.zeros(2)
        self._ahead: tuple[tuple, tuple[NDArray, NDArray]] | None = None  # see prefetch()
        self._imu_yaw: float | None = None
        self._imu_rate: float | None = None
        self._reject_run = 0
        self._gate = {m: float(chi2.ppf(s.gate_probability, m)) for m in (1, 2, 3)}
        #: Event counters: camera/imu accepted, rejected (gate), dropped (out of order), and
        #: re-initializations.
        self.counts: dict[str, int] = dict.fromkeys(_COUNTERS, 0)

    # ------------------------------------------------------------------ state access
    @property
    def initialized(self) -> bool:
        """Whether the first camera fix has arrived."""
        return self._ready

    @property
    def time(self) -> float:
        """Time [s] of the last processed measurement (``-inf`` before any)."""
        return self._t

    def estimate(self, status: str = "predicted", nis: float | None = None) -> Estimate | None:
        """The estimate at :attr:`time` (``None`` before initialization)."""
        if not self._ready:
            return None
        return Estimate(self._t, self._x.copy(), self._P.copy(), status, nis)

    def reset(self, t: float, state: ArrayLike, covariance: ArrayLike) -> Estimate:
        """Set the state and covariance at time ``t`` [s] explicitly."""
        x = np.asarray(state, dtype=float).reshape(-1)
        P = np.asarray(covariance, dtype=float)
        if x.shape != (5,) or not np.all(np.isfinite(x)):
            raise ValueError(f"state must be 5 finite numbers, got {state!r}")
        if P.shape != (5, 5) or not np.all(np.isfinite(P)):
            raise ValueError("covariance must be a finite 5x5 matrix")
        self._x, self._P = x.copy(), 0.5 * (P + P.T)
        self._t = self._time(t)
        self._reject_run = 0
        self._ready = True
        return Estimate(self._t, self._x.copy(), self._P.copy(), "initialized")

    # ------------------------------------------------------------------ propagation
    def _key(self, t: float) -> tuple:
        return (t, self._t, self._x.tobytes(), self._P.tobytes(), self._tau.tobytes())

    def prefetch(self, t: float) -> None:
        """Compute the time update from :attr:`time` to ``t`` [s] now, for later.

        The next update or prediction at ``t`` from the same filter state, time and input
        uses it instead of recomputing it (the same numbers), so the propagation (RK4 and the
        covariance integral, the bulk of an update) can be done when a measurement's stamp is
        known before the measurement is fused, e.g. an IMU reading held for its image.
        Anything that changes the filter in between makes the next update compute afresh.
        """
        t = self._time(t)
        if not self._ready or t <= self._t:
            return
        key = self._key(t)
        if self._ahead is None or self._ahead[0] != key:
            self._ahead = (key, self._propagate(self._x, self._P, t - self._t))

    def _step_to(self, t: float) -> tuple[NDArray, NDArray]:
        """``(x, P)`` propagated from :attr:`time` to ``t`` (a prefetched one if it fits)."""
        ahead, self._ahead = self._ahead, None
        if ahead is not None and ahead[0] == self._key(t):
            return ahead[1]
        return self._propagate(self._x, self._P, t - self._t)

    def _propagate(self, x: NDArray, P: NDArray, dt: float) -> tuple[NDArray, NDArray]:
        if dt <= 0.0:
            return x, P
        if self.settings.process_model == "kinematic":
            xn, F = arc_step(x, dt)
            Pn = F @ P @ F.T + kinematic_process_noise(float(x[2]), float(x[3]), self._qc_diag,
                                                       dt)
            return xn, 0.5 * (Pn + Pn.T)
        substeps = max(1, math.ceil(dt / 0.005))
        xn = rk4_step(x, self._tau, dt, self.model, substeps)
        A, _ = continuous_jacobians(x, self.model)
        M = np.zeros((10, 10))
        M[:5, :5] = -A
        M[:5, 5:] = self._qc
        M[5:, 5:] = A.T
        E = scipy.linalg.expm(M * dt)
        Phi = E[5:, 5:].T
        Qd = Phi @ E[:5, 5:]
        Pn = Phi @ P @ Phi.T + 0.5 * (Qd + Qd.T)
        return xn, 0.5 * (Pn + Pn.T)

    @staticmethod
    def _time(t: float) -> float:
        t = float(t)
        if not math.isfinite(t):
            raise ValueError(f"time must be finite, got {t!r}")
        return t

    def predict(self, t: float) -> Estimate | None:
        """Forecast the estimate at time ``t`` [s] without moving the filter.

        A ``t`` at or before :attr:`time` returns the current estimate (time :attr:`time`).
        """
        t = self._time(t)
        if not self._ready:
            return None
        if t <= self._t:
            return self.estimate()
        ahead = self._ahead
        x, P = self._step_to(t)
        self._ahead = ahead  # a forecast does not move the filter: keep it for the update
        return Estimate(t, x, P, "predicted")

    def set_input(self, t: float, tau: ArrayLike) -> Estimate | None:
        """Hold the applied wrench ``tau = [Fu, Fr]`` [N, N*m] from time ``t`` [s] on.

        Moves the filter to ``t`` with the previous input first (``dynamic`` model; with the
        ``kinematic`` model the input is only stored). An input stamped before :attr:`time`
        takes effect from :attr:`time`.
        """
        t = self._time(t)
        tau_arr = np.asarray(tau, dtype=float).reshape(-1)
        if tau_arr.shape != (2,) or not np.all(np.isfinite(tau_arr)):
            raise ValueError(f"tau must be two finite numbers [Fu, Fr], got {tau!r}")
        if self._ready and t > self._t and self.settings.process_model == "dynamic":
            self._x, self._P = self._step_to(t)
            self._t = t
        self._tau = tau_arr
        return self.estimate()

    # ------------------------------------------------------------------ updates
    def _advance(self, t: float) -> None:
        if t > self._t:
            self._x, self._P = self._step_to(t)
            self._t = t

    def _update(self, z: NDArray, rows: list[int], R: NDArray, angle: list[bool]
                ) -> tuple[bool, float]:
        # H selects the state rows ``rows``: H P H^T and P H^T by indexing (a slice for
        # leading rows, the camera's, which numpy takes without a fancy-index copy)
        idx: list[int] | slice = rows
        if rows == _LEADING.get(len(rows)):
            idx = slice(0, len(rows))
        nu = z - self._x[idx]
        for i, is_angle in enumerate(angle):
            if is_angle:
                nu[i] = wrap_angle(nu[i])
        PHt = self._P[:, idx]
        S = PHt[idx] + R
        try:
            Sinv = np.linalg.inv(S)
        except np.linalg.LinAlgError:
            return False, math.inf
        nis = float(nu @ Sinv @ nu)
        if not nis <= self._gate[len(rows)]:
            return False, nis
        K = PHt @ Sinv
        self._x = self._x + K @ nu
        IKH = _EYE5.copy()
        IKH[:, idx] -= K
        P = IKH @ self._P @ IKH.T + K @ R @ K.T
        self._P = 0.5 * (P + P.T)
        return True, nis

    def update_camera(self, t: float, fix: FixLike) -> Estimate | None:
        """Fuse a camera fix taken at time ``t`` [s].

        Parameters
        ----------
        t : float
            Image time [s].
        fix : FixLike
            ``x, y`` [m] in ``pool``, ``yaw`` [rad] or ``None``, ``covariance`` (3x3 over
            x, y, yaw, or ``None`` for the configured noise).

        Returns
        -------
        Estimate or None
            With ``status`` ``"initialized"``, ``"accepted"``, ``"rejected"`` or ``"dropped"``.
        """
        t = self._time(t)
        s = self.settings
        zx, zy = float(fix.x), float(fix.y)
        if not (math.isfinite(zx) and math.isfinite(zy)):
            raise ValueError(f"camera fix position must be finite, got ({fix.x}, {fix.y})")
        if fix.covariance is None:
            R3 = np.diag([s.camera_position_std_m**2, s.camera_position_std_m**2,
                          s.camera_yaw_std_rad**2])
        else:
            R3 = np.asarray(fix.covariance, dtype=float)
            if R3.shape != (3, 3) or not np.all(np.isfinite(R3)):
                raise ValueError("camera fix covariance must be a finite 3x3 matrix")
        use_yaw = (s.use_camera_yaw and fix.yaw is not None and math.isfinite(float(fix.yaw))
                   and R3[2, 2] < 1e3)
        yaw = float(fix.yaw) if use_yaw and fix.yaw is not None else None
        if not self._ready:
            return self._initialize(t, zx, zy, yaw, R3)
        if t < self._t:
            self.counts["camera_dropped"] += 1
            return self.estimate("dropped")
        self._advance(t)
        if yaw is not None:
            z = np.array([zx, zy, yaw])
            ok, nis = self._update(z, [0, 1, 2], R3, [False, False, True])
        else:
            ok, nis = self._update(np.array([zx, zy]), [0, 1], R3[:2, :2], [False, False])
        if ok:
            self.counts["camera_accepted"] += 1
            self._reject_run = 0
            return self.estimate("accepted", nis)
        self.counts["camera_rejected"] += 1
        self._reject_run += 1
        n = s.reinit_after_rejections
        if n > 0 and self._reject_run >= n:
            self.counts["reinitialized"] += 1
            return self._initialize(t, zx, zy, yaw, R3)
        return self.estimate("rejected", nis)

    def update_imu(self, t: float, yaw: float | None = None,
                   yaw_rate: float | None = None) -> Estimate | None:
        """Fuse an IMU reading at time ``t`` [s]: ``yaw`` [rad] (any branch) and/or ``yaw_rate``
        [rad/s] (``angular_velocity.z``).

        Returns ``None`` before initialization (the reading is kept for it).
        """
        t = self._time(t)
        if yaw is None and yaw_rate is None:
            raise ValueError("update_imu needs yaw, yaw_rate or both")
        for name, v in (("yaw", yaw), ("yaw_rate", yaw_rate)):
            if v is not None and not math.isfinite(float(v)):
                raise ValueError(f"IMU {name} must be finite, got {v!r}")
        s = self.settings
        if not self._ready:
            if yaw is not None:
                self._imu_yaw = float(yaw)
            if yaw_rate is not None:
                self._imu_rate = float(yaw_rate)
            return None
        if t < self._t:
            self.counts["imu_dropped"] += 1
            return self.estimate("dropped")
        self._advance(t)
        z, rows, var, angle = [], [], [], []
        if yaw is not None:
            z.append(float(yaw))
            rows.append(2)
            var.append(s.imu_yaw_std_rad**2)
            angle.append(True)
        if yaw_rate is not None:
            z.append(float(yaw_rate))
            rows.append(4)
            var.append(s.imu_yaw_rate_std**2)
            angle.append(False)
        ok, nis = self._update(np.array(z), rows, np.diag(var), angle)
        self.counts["imu_accepted" if ok else "imu_rejected"] += 1
        return self.estimate("accepted" if ok else "rejected", nis)

    def _initialize(self, t: float, x: float, y: float, yaw: float | None,
                    R3: NDArray) -> Estimate:
        s = self.settings
        if yaw is not None:
            th, var_th = yaw, float(R3[2, 2])
        elif self._ready:
            th, var_th = float(self._x[2]), float(self._P[2, 2])
        elif self._imu_yaw is not None:
            th, var_th = self._imu_yaw, s.imu_yaw_std_rad**2
        else:
            th, var_th = 0.0, math.pi**2
        if self._ready:
            # keep the unwrapped branch of the heading
            th = float(self._x[2]) + wrap_angle(th - float(self._x[2]))
        r = self._imu_rate if (not self._ready and self._imu_rate is not None) else 0.0
        P = np.zeros((5, 5))
        P[:2, :2] = R3[:2, :2]
        P[2, 2] = var_th
        P[3, 3] = s.initial_speed_std**2
        P[4, 4] = s.initial_yaw_rate_std**2
        return self.reset(t, [x, y, th, 0.0, r], P)
