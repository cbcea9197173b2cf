"""The BSR plant simulator: thrusters -> wrench -> nonlinear surge/yaw model, disturbances,
IMU (ROS-free).

One step call, as in do-mpc::

    sim = Simulator(ModelParams(), SimSettings.from_flat(values))
    for k in range(n):
        yaw, r = sim.imu()                # measurement at t_k
        sim.make_step(thrusts_n)          # hold the thrusts over [t_k, t_k + T]

Plant
    ``x = [x, y, theta, u, r]`` (pool frame position [m] and yaw [rad], surge [m/s] and yaw
    rate [rad/s] in ``base_link``). The four thrusts [N] are clipped to each thruster's range
    (a physical jet cannot give more) and mapped to ``tau = [Fu, Fr]`` by
    :meth:`bsr_thrusters.geometry.ThrusterGeometry.wrench`; the model of Eq. (12) is
    integrated over ``T`` with :func:`bsr_model.dynamics.rk4_step` (``substeps`` RK4 steps).
Disturbances (``sim.disturbance.enabled``), both seeded
    *Water current* ``c = (c_x, c_y)`` [m/s] in ``pool``, added to the kinematics
    ``dx/dt = u cos(theta) + c_x``, ``dy/dt = u sin(theta) + c_y``. It is a mean plus a
    first-order Gauss-Markov (Ornstein-Uhlenbeck) variation per axis with stationary standard
    deviation ``current_std_mps`` and correlation time ``current_tau_s``, held over each step
    and advanced with its exact discretisation ``c' = m + (c - m) e^{-T/tau} +
    std sqrt(1 - e^{-2T/tau}) w``. Since ``x, y`` feed back into nothing, adding ``c T``
    after the RK4 step is exactly RK4 of the augmented kinematics.
    *Wave-like wrench* ``[Fu_w, Fr_w]`` added to ``tau``: ``wave_components`` sinusoids per
    axis at frequencies spread evenly over ``[0.7, 1.3] / wave_period_s`` (exactly
    ``1 / wave_period_s`` for one component), random phases, amplitudes
    ``rms sqrt(2 / n)`` so that the long-run RMS is ``wave_force_rms_n`` /
    ``wave_moment_rms_nm``. Evaluated at the middle of each step and held over it.
IMU
    Yaw ``wrap(theta + bias + n_yaw)`` in ``(-pi, pi]`` and yaw rate ``r + bias_r + n_r``
    with white Gaussian ``n``, drawn once per sample (``imu()`` returns the same pair until the
    next step).

Random streams: one ``SeedSequence(seed)`` spawns independent generators for the current,
the wave phases and the IMU noise, so switching the disturbances on or off leaves the IMU
noise sequence unchanged. Same seed and same thrust sequence give the same run, bit for bit.

Divergence: a state that becomes non-finite or leaves the model's validity envelope
(:func:`bsr_model.dynamics.check_state`) stops the simulator with
:class:`bsr_model.dynamics.ModelDivergence`; the last valid state is kept, never NaN, and
every later step raises again.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from bsr_model.config import ConfigError, Param, validate
from bsr_model.dynamics import ModelDivergence, check_state, rk4_floats, rk4_step
from bsr_model.params import ModelParams
from bsr_thrusters.geometry import ThrusterGeometry

__all__ = [
    "SIM_NODE_PARAMS",
    "SIM_PARAMS",
    "GroundTruth",
    "SimNodeSettings",
    "SimSettings",
    "Simulator",
    "wrap_angle",
]

#: Frequency spread of the wave components around ``1 / wave_period_s``.
_WAVE_SPREAD = 0.3

#: Plant, disturbance and IMU parameters (section ``simulator``, prefix ``sim.``).
SIM_PARAMS: tuple[Param, ...] = (
    Param("sim.initial_state", [0.0, 0.0, 0.0, 0.0, 0.0],
          "initial state [x m, y m, theta rad] in pool, [u m/s, r rad/s] in base_link",
          kind="float_list", length=5, lo=-1000.0, hi=1000.0),
    Param("sim.seed", 0, "seed of the disturbance and sensor-noise generators",
          kind="int", lo=0, hi=2**31 - 1),
    Param("sim.substeps", 10, "RK4 substeps per sample time T (yaw time constant a1/a2 is "
          "about 17 ms: keep T/substeps well below it)", kind="int", lo=1, hi=10000),
    Param("sim.disturbance.enabled", False, "apply the water current and the wave-like wrench",
          kind="bool"),
    Param("sim.disturbance.current_mean_mps", [0.0, 0.0],
          "mean water current (c_x, c_y) in pool [m/s]", kind="float_list", length=2,
          lo=-2.0, hi=2.0),
    Param("sim.disturbance.current_std_mps", 0.02,
          "stationary standard deviation of each current component's slow variation [m/s]",
          lo=0.0, hi=1.0),
    Param("sim.disturbance.current_tau_s", 30.0,
          "correlation time of the current variation (Gauss-Markov) [s]", lo=0.01, hi=1e6),
    Param("sim.disturbance.wave_force_rms_n", 0.05,
          "RMS of the wave-like surge force added to Fu [N]", lo=0.0, hi=10.0),
    Param("sim.disturbance.wave_moment_rms_nm", 0.002,
          "RMS of the wave-like yaw moment added to Fr [N*m]", lo=0.0, hi=1.0),
    Param("sim.disturbance.wave_period_s", 2.0,
          "central period of the wave components [s]", lo=0.1, hi=1000.0),
    Param("sim.disturbance.wave_components", 3,
          "number of sinusoids per axis (frequencies spread over [0.7, 1.3] / period)",
          kind="int", lo=1, hi=100),
    Param("sim.imu.yaw_noise_std_rad", 0.005, "IMU yaw white-noise standard deviation [rad]",
          lo=0.0, hi=1.0),
    Param("sim.imu.yaw_bias_rad", 0.0, "IMU yaw constant bias [rad]", lo=-math.pi, hi=math.pi),
    Param("sim.imu.yaw_rate_noise_std_radps", 0.01,
          "IMU yaw-rate white-noise standard deviation [rad/s]", lo=0.0, hi=10.0),
    Param("sim.imu.yaw_rate_bias_radps", 0.0, "IMU yaw-rate constant bias [rad/s]",
          lo=-10.0, hi=10.0),
)

_SIM_KEYS = {
    "sim.initial_state": "initial_state",
    "sim.seed": "seed",
    "sim.substeps": "substeps",
    "sim.disturbance.enabled": "disturbance",
    "sim.disturbance.current_mean_mps": "current_mean_mps",
    "sim.disturbance.current_std_mps": "current_std_mps",
    "sim.disturbance.current_tau_s": "current_tau_s",
    "sim.disturbance.wave_force_rms_n": "wave_force_rms_n",
    "sim.disturbance.wave_moment_rms_nm": "wave_moment_rms_nm",
    "sim.disturbance.wave_period_s": "wave_period_s",
    "sim.disturbance.wave_components": "wave_components",
    "sim.imu.yaw_noise_std_rad": "yaw_noise_std_rad",
    "sim.imu.yaw_bias_rad": "yaw_bias_rad",
    "sim.imu.yaw_rate_noise_std_radps": "yaw_rate_noise_std_radps",
    "sim.imu.yaw_rate_bias_radps": "yaw_rate_bias_radps",
}

#: Run settings of the simulator node (mode, waits, duration); ROS-free so launchers can read
#: them from a config file too.
SIM_NODE_PARAMS: tuple[Param, ...] = (
    Param("sim.mode", "lockstep", "lockstep: publish /clock, step only when the command "
          "answering the last measurements arrives; realtime: step on a wall timer at 1/T",
          kind="str", choices=("lockstep", "realtime")),
    Param("sim.lockstep_timeout_s", 5.0, "lockstep: wall-clock wait for the answering thruster "
          "command; when it expires the step is taken with the last command and counted as a "
          "miss, and the run is no longer reproducible (5 s: this machine was seen to stall the "
          "graph for over 1 s) [s]", lo=0.001, hi=3600.0),
    Param("sim.start_timeout_s", 60.0, "lockstep: wall-clock wait at start for the first "
          "answered command (the rest of the graph); the node fails if none comes [s]",
          lo=0.1, hi=86400.0),
    Param("sim.start_republish_s", 0.5, "lockstep: while waiting at start, republish the t_0 "
          "measurements this often (wall clock) so late subscribers get them [s]",
          lo=0.01, hi=60.0),
    Param("sim.start_observers", 0, "lockstep: do not start stepping before sim/ground_truth "
          "has this many subscribers (a launcher's monitor, a recorder), so they miss nothing",
          kind="int", lo=0, hi=100),
    Param("sim.start_settle_s", 0.0, "lockstep: do not start stepping before this long "
          "(wall clock) after the node started, so that the graph's DDS discovery is over "
          "(Fast DDS matches the pairs its first announcements missed 3 s after a "
          "participant's creation, and a publish can then block for up to 0.33 s) [s]",
          lo=0.0, hi=600.0),
    Param("sim.duration_s", 0.0, "sim time after which the node publishes a final diagnostic "
          "and exits 0 [s]; 0 runs until stopped", lo=0.0, hi=1e7),
    Param("sim.command_timeout_s", 0.25, "realtime: a thruster command older than this "
          "(steady clock) is replaced by zero thrust [s]", lo=0.001, hi=3600.0),
    Param("sim.diagnostics_period_s", 1.0, "wall-clock period of /diagnostics [s]",
          lo=0.05, hi=3600.0),
    Param("sim.camera.enabled", True, "publish the synthetic overhead camera "
          "(camera/image_raw, camera/camera_info)", kind="bool"),
    Param("sim.camera.every_n_steps", 1, "publish a camera frame every n-th sample",
          kind="int", lo=1, hi=100000),
)

_NODE_KEYS = {
    "sim.mode": "mode",
    "sim.lockstep_timeout_s": "lockstep_timeout_s",
    "sim.start_timeout_s": "start_timeout_s",
    "sim.start_republish_s": "start_republish_s",
    "sim.start_observers": "start_observers",
    "sim.start_settle_s": "start_settle_s",
    "sim.duration_s": "duration_s",
    "sim.command_timeout_s": "command_timeout_s",
    "sim.diagnostics_period_s": "diagnostics_period_s",
    "sim.camera.enabled": "camera_enabled",
    "sim.camera.every_n_steps": "camera_every_n_steps",
}


def wrap_angle(a: float) -> float:
    """Wrap an angle [rad] into ``(-pi, pi]``."""
    w = a - 2.0 * math.pi * math.ceil((a - math.pi) / (2.0 * math.pi))
    return math.pi if w <= -math.pi else w


def _from_flat(cls: type, specs: tuple[Param, ...], keys: Mapping[str, str],
               values: Mapping[str, Any], where: str) -> Any:
    prefixes = tuple({k.split(".", 1)[0] + "." for k in keys})
    mine = {k: v for k, v in values.items() if k in keys}
    # a key of our family that is no spec (e.g. a typo) is refused, not ignored
    strays = {k: v for k, v in values.items() if k.startswith(prefixes) and k not in keys}
    other = {p.name for p in SIM_PARAMS + SIM_NODE_PARAMS}
    strays = {k: v for k, v in strays.items() if k not in other}
    checked = validate(specs, {**mine, **strays}, where=where)
    return cls(**{keys[k]: v for k, v in checked.items()})


@dataclass(frozen=True)
class SimSettings:
    """Frozen, validated plant/disturbance/IMU settings (specs :data:`SIM_PARAMS`).

    Attributes
    ----------
    initial_state : tuple of 5 float
        ``[x m, y m, theta rad, u m/s, r rad/s]`` at ``t = 0``.
    seed : int
        Seed of all random streams.
    substeps : int
        RK4 substeps per sample.
    disturbance : bool
        Whether the current and the wave-like wrench act.
    current_mean_mps : tuple of 2 float
        Mean current ``(c_x, c_y)`` in ``pool`` [m/s].
    current_std_mps, current_tau_s : float
        Stationary std [m/s] and correlation time [s] of the current variation.
    wave_force_rms_n, wave_moment_rms_nm : float
        RMS of the wave surge force [N] and yaw moment [N*m].
    wave_period_s : float
        Central wave period [s].
    wave_components : int
        Sinusoids per axis.
    yaw_noise_std_rad, yaw_bias_rad : float
        IMU yaw noise std and bias [rad].
    yaw_rate_noise_std_radps, yaw_rate_bias_radps : float
        IMU yaw-rate noise std and bias [rad/s].
    """

    initial_state: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)
    seed: int = 0
    substeps: int = 10
    disturbance: bool = False
    current_mean_mps: tuple[float, ...] = (0.0, 0.0)
    current_std_mps: float = 0.02
    current_tau_s: float = 30.0
    wave_force_rms_n: float = 0.05
    wave_moment_rms_nm: float = 0.002
    wave_period_s: float = 2.0
    wave_components: int = 3
    yaw_noise_std_rad: float = 0.005
    yaw_bias_rad: float = 0.0
    yaw_rate_noise_std_radps: float = 0.01
    yaw_rate_bias_radps: float = 0.0

    def __post_init__(self) -> None:
        inv = {v: k for k, v in _SIM_KEYS.items()}
        flat = {inv[f.name]: getattr(self, f.name) for f in fields(self)}
        # numpy inputs are welcome in code (vectors as arrays, numpy scalars)
        flat = {k: (v.tolist() if isinstance(v, (np.ndarray, np.generic)) else v)
                for k, v in flat.items()}
        checked = validate(SIM_PARAMS, flat, where="SimSettings")
        for f in fields(self):
            object.__setattr__(self, f.name, checked[inv[f.name]])

    @classmethod
    def from_flat(cls, values: Mapping[str, Any], where: str = "") -> SimSettings:
        """Build from dotted names (``sim.seed`` ...). Keys of :data:`SIM_NODE_PARAMS` and
        outside ``sim.`` are ignored; other unknown ``sim.*`` keys are refused."""
        return _from_flat(cls, SIM_PARAMS, _SIM_KEYS, values, where)

    def to_flat(self) -> dict[str, Any]:
        """The ``sim.*`` parameters that rebuild these settings."""
        inv = {v: k for k, v in _SIM_KEYS.items()}
        return {inv[k]: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}

    def replace(self, **changes: Any) -> SimSettings:
        """A copy with some fields changed (validated again)."""
        d = asdict(self)
        unknown = set(changes) - set(d)
        if unknown:
            raise ConfigError(f"unknown SimSettings field(s) {sorted(unknown)}")
        d.update(changes)
        return SimSettings(**d)


@dataclass(frozen=True)
class SimNodeSettings:
    """Frozen, validated run settings of the simulator node (specs :data:`SIM_NODE_PARAMS`).

    Attributes
    ----------
    mode : {"lockstep", "realtime"}
        Time mode (see ``DESIGN.md``, Time).
    lockstep_timeout_s : float
        Wall wait for the answering command before a miss [s].
    start_timeout_s : float
        Wall wait at start for the first answered command [s].
    start_republish_s : float
        Wall period of republishing the t_0 measurements while waiting at start [s].
    start_observers : int
        Subscribers of ``sim/ground_truth`` needed before the first step.
    start_settle_s : float
        Wall time after the node's start before the first step [s].
    duration_s : float
        Sim time to run [s]; 0 = until stopped.
    command_timeout_s : float
        Realtime: age (steady clock) after which the command is replaced by zero thrust [s].
    diagnostics_period_s : float
        Wall period of ``/diagnostics`` [s].
    camera_enabled : bool
        Publish the synthetic camera.
    camera_every_n_steps : int
        Camera frame every n-th sample.
    """

    mode: str = "lockstep"
    lockstep_timeout_s: float = 5.0
    start_timeout_s: float = 60.0
    start_republish_s: float = 0.5
    start_observers: int = 0
    start_settle_s: float = 0.0
    duration_s: float = 0.0
    command_timeout_s: float = 0.25
    diagnostics_period_s: float = 1.0
    camera_enabled: bool = True
    camera_every_n_steps: int = 1

    def __post_init__(self) -> None:
        inv = {v: k for k, v in _NODE_KEYS.items()}
        flat = {inv[f.name]: getattr(self, f.name) for f in fields(self)}
        checked = validate(SIM_NODE_PARAMS, flat, where="SimNodeSettings")
        for f in fields(self):
            object.__setattr__(self, f.name, checked[inv[f.name]])

    @classmethod
    def from_flat(cls, values: Mapping[str, Any], where: str = "") -> SimNodeSettings:
        """Build from dotted names (``sim.mode`` ...); keys of :data:`SIM_PARAMS` and
        outside ``sim.`` are ignored; other unknown ``sim.*`` keys are refused."""
        return _from_flat(cls, SIM_NODE_PARAMS, _NODE_KEYS, values, where)

    def steps(self, T: float) -> int | None:
        """Number of samples of ``duration_s`` at sample time ``T`` [s] (``None``: endless)."""
        if self.duration_s <= 0.0:
            return None
        return max(1, round(self.duration_s / T))


@dataclass(frozen=True)
class GroundTruth:
    """The simulator's true state and what acted on it during the last step.

    Attributes
    ----------
    k : int
        Steps taken; the state is at ``t = k T``.
    t : float
        Sim time [s].
    state : ndarray, shape (5,)
        ``[x, y, theta, u, r]``; theta is continuous (not wrapped), u is the speed through
        the water (the current comes on top in ``pool``).
    thrusts_n : ndarray, shape (n,)
        Thrusts applied over the last step after clipping to each thruster's range [N].
    tau : ndarray, shape (2,)
        Thruster wrench ``[Fu N, Fr N*m]`` over the last step (without the wave).
    current_mps : ndarray, shape (2,)
        Water current in ``pool`` over the last step [m/s].
    wave : ndarray, shape (2,)
        Wave-like wrench ``[Fu N, Fr N*m]`` over the last step.
    """

    k: int
    t: float
    state: NDArray[np.float64]
    thrusts_n: NDArray[np.float64]
    tau: NDArray[np.float64]
    current_mps: NDArray[np.float64]
    wave: NDArray[np.float64]


def _ro(a: ArrayLike) -> NDArray[np.float64]:
    arr = np.array(a, dtype=float)
    arr.setflags(write=False)
    return arr


class Simulator:
    """The BSR plant with thrusters, disturbances and IMU, stepped at the sample time T.

    Parameters
    ----------
    model : ModelParams
        Plant model and sample time ``T``.
    settings : SimSettings, optional
        Initial state, seed, substeps, disturbances, IMU (default :class:`SimSettings`).
    geometry : ThrusterGeometry, optional
        Thruster layout (default :meth:`ThrusterGeometry.default`).
    """

    def __init__(self, model: ModelParams, settings: SimSettings | None = None,
                 geometry: ThrusterGeometry | None = None) -> None:
        self.model = model
        self.settings = settings if settings is not None else SimSettings()
        self.geometry = geometry if geometry is not None else ThrusterGeometry.default()
        s = self.settings
        self.T = float(model.T)
        self._k = 0
        self._x = np.array(s.initial_state, dtype=float)
        check_state(self._x, model, 0.0)
        # the step's fast path: the envelope bound that check_state tests, the thruster
        # ranges and the effectiveness matrix (model and geometry are frozen)
        self._u_valid = model.envelope().u_valid
        g = self.geometry
        self._t_lo, self._t_hi = g.t_min.tolist(), g.t_max.tolist()
        self._E = g.effectiveness()
        self._diverged: str | None = None
        self.saturations = 0  # thrust values clipped to a thruster's range

        rng_cur, rng_wave, rng_imu = (np.random.default_rng(c)
                                      for c in np.random.SeedSequence(s.seed).spawn(3))
        self._rng_cur, self._rng_imu = rng_cur, rng_imu
        self._cur_mean = np.array(s.current_mean_mps, dtype=float)
        self._rho = math.exp(-self.T / s.current_tau_s)
        if s.disturbance:
            self._current = self._cur_mean + s.current_std_mps * rng_cur.standard_normal(2)
            n = s.wave_components
            f0 = 1.0 / s.wave_period_s
            spread = np.linspace(1 - _WAVE_SPREAD, 1 + _WAVE_SPREAD, n) if n > 1 else np.ones(1)
            self._wave_w = 2.0 * math.pi * f0 * spread  # rad/s
            self._wave_phase = rng_wave.uniform(0.0, 2.0 * math.pi, size=(2, n))
            self._wave_amp = np.sqrt(2.0 / n) * np.array([s.wave_force_rms_n,
                                                          s.wave_moment_rms_nm])
        else:
            self._current = np.zeros(2)
        self._last: GroundTruth | None = None  # built from _last_parts when asked for
        self._last_parts: tuple[Any, ...] = (0, 0.0, self._x, np.zeros(self.geometry.n),
                                             np.zeros(2), np.zeros(2), np.zeros(2))
        # drawn ahead by prepare() (None: not yet): the next IMU noise pair, and the wave of
        # the next whole step as (k, wave)
        self._imu_noise: list[float] | None = None
        self._wave_ahead: tuple[int, NDArray[np.float64]] | None = None
        self._draw_imu(float(self._x[2]), float(self._x[4]))

    # ------------------------------------------------------------------ read-outs
    @property
    def k(self) -> int:
        """Steps taken so far."""
        return self._k

    @property
    def t(self) -> float:
        """Sim time ``k T`` [s]."""
        return self._k * self.T

    @property
    def state(self) -> NDArray[np.float64]:
        """Copy of the true state ``[x, y, theta, u, r]`` (theta continuous)."""
        return self._x.copy()

    @property
    def diverged(self) -> str | None:
        """Why the simulator stopped, or ``None`` while it runs."""
        return self._diverged

    def imu(self) -> tuple[float, float]:
        """IMU measurement at ``t``: (yaw [rad] in ``(-pi, pi]``, yaw rate [rad/s])."""
        return self._imu

    def ground_truth(self) -> GroundTruth:
        """True state at ``t`` and the inputs of the step that led there."""
        if self._last is None:  # (built on demand: a step need not copy five arrays)
            k, t, *arrays = self._last_parts
            self._last = GroundTruth(k, t, *(_ro(a) for a in arrays))
        return self._last

    def wave(self, t: float) -> NDArray[np.float64]:
        """Wave-like wrench ``[Fu N, Fr N*m]`` at sim time ``t`` [s] (zero when disabled)."""
        if not self.settings.disturbance:
            return np.zeros(2)
        return self._wave_amp * np.sin(self._wave_w * t + self._wave_phase).sum(axis=1)

    def current(self) -> NDArray[np.float64]:
        """Water current in ``pool`` [m/s] that acts over the next step."""
        return self._current.copy()

    # ------------------------------------------------------------------ stepping
    def make_step(self, thrusts_n: ArrayLike) -> None:
        """Hold ``thrusts_n`` (shape (n,), [N], in thruster order) over one sample.

        Thrusts outside a thruster's ``[t_min, t_max]`` are clipped (counted in
        :attr:`saturations`).

        Raises
        ------
        ValueError
            If the thrusts have the wrong shape or are not finite.
        ModelDivergence
            If the state leaves the validity envelope (the simulator then stays stopped).
        """
        t = np.asarray(thrusts_n, dtype=float)
        g = self.geometry
        if t.shape != (g.n,):
            raise ValueError(f"thrusts must have shape ({g.n},), got {t.shape}")
        values = t.tolist()
        if not all(map(math.isfinite, values)):
            raise ValueError(f"thrusts must be finite, got {values}")
        # np.clip(t, t_min, t_max) in plain floats (its C comparisons, so -0.0 clipped at a
        # bound of 0.0 gives 0.0 as there); a few numpy calls less per step
        clipped_f = []
        n_sat = 0
        for v, lo, hi in zip(values, self._t_lo, self._t_hi, strict=True):
            v_lo = v if v > lo else lo
            c = v_lo if v_lo < hi else hi
            if c != v:
                n_sat += 1
            clipped_f.append(c)
        self.saturations += n_sat
        clipped = np.array(clipped_f)
        self._step_whole(self._E @ clipped, clipped)  # (ThrusterGeometry.wrench)

    def make_step_segments(self, segments: Sequence[tuple[float, ArrayLike]]) -> None:
        """One sample in which the thrusts change: ``segments`` = ``[(fraction, thrusts_n),
        ...]``, fractions of T in time order summing to 1 (a command that arrives within the
        sample acts from its arrival on, as on the real robot). Raises as :meth:`make_step`.
        """
        g = self.geometry
        pieces = []
        total = 0.0
        for frac, th in segments:
            t = np.asarray(th, dtype=float)
            if t.shape != (g.n,) or not np.all(np.isfinite(t)):
                raise ValueError(f"thrusts must be {g.n} finite numbers, got {th!r}")
            if not (math.isfinite(frac) and frac >= 0.0):
                raise ValueError(f"segment fractions must be >= 0, got {frac!r}")
            clipped = np.clip(t, g.t_min, g.t_max)
            self.saturations += int(np.count_nonzero(clipped != t))
            total += frac
            if frac > 0.0:
                pieces.append((frac, g.wrench(clipped), clipped))
        if not pieces or abs(total - 1.0) > 1e-9:
            raise ValueError(f"segment fractions must sum to 1, got {total}")
        self._step_pieces(pieces)

    def make_step_wrench(self, tau: ArrayLike) -> None:
        """Hold the wrench ``tau = [Fu N, Fr N*m]`` over one sample, bypassing the thrusters
        (for offline runs without allocation; ``ground_truth().thrusts_n`` is then NaN).
        Raises as :meth:`make_step`."""
        w = np.array(tau, dtype=float)  # (a copy: ground_truth() may refer to it later)
        if w.shape != (2,) or not np.all(np.isfinite(w)):
            raise ValueError(f"tau must be 2 finite numbers [Fu, Fr], got {tau!r}")
        self._step(w, np.full(self.geometry.n, np.nan))

    def prepare(self) -> None:
        """Draw ahead what the next step takes that does not depend on its thrusts: the IMU
        noise of the next sample and the wave over the next step.

        Optional (a step draws them itself otherwise) and without effect on the run: the
        same numbers in the same order. A caller in a loop can so take them off the time
        between a command's arrival and the measurements it leads to.
        """
        if self._diverged is not None:
            return
        if self._imu_noise is None:
            self._imu_noise = self._rng_imu.standard_normal(2).tolist()
        if self._wave_ahead is None or self._wave_ahead[0] != self._k:
            T = self.T
            self._wave_ahead = (self._k, self.wave(self._k * T + 0.5 * T))

    def _step(self, tau: NDArray, thrusts: NDArray) -> None:
        self._step_whole(tau, thrusts)

    def _step_whole(self, tau: NDArray, thrusts: NDArray) -> None:
        """:meth:`_step_pieces` of one piece held over the whole step (the same numbers, in
        plain floats: the simulator node's step)."""
        if self._diverged is not None:
            raise ModelDivergence(f"simulator stopped: {self._diverged}")
        T, k = self.T, self._k
        ahead = self._wave_ahead
        if ahead is not None and ahead[0] == k:
            wave = ahead[1]
        else:
            wave = self.wave(k * T + 0.5 * T)
        self._wave_ahead = None
        current = self._current
        try:
            fu, fr = tau.tolist()
            wu, wr = wave.tolist()
            cx, cy = current.tolist()
            X, Y, th, u, r = rk4_floats(*self._x.tolist(), fu + wu, fr + wr, T, self.model,
                                        self.settings.substeps)
            x = [X + cx * T, Y + cy * T, th, u, r]
            if not (all(map(math.isfinite, x)) and abs(u) <= self._u_valid):
                check_state(np.array(x), self.model, (k + 1) * T)  # raises, saying why
        except (ModelDivergence, ValueError, OverflowError, ZeroDivisionError) as exc:
            self._fail(exc, (k + 1) * T)
        self._advance_to(x, thrusts, tau, current, wave)

    def _fail(self, exc: Exception, t_next: float) -> None:
        msg = str(exc) if isinstance(exc, ModelDivergence) else (
            f"integration failed at t = {t_next:.2f} s ({type(exc).__name__}: {exc})")
        self._diverged = msg
        raise ModelDivergence(msg) from exc

    def _advance_to(self, x: list[float], thrusts: NDArray, tau: NDArray, current: NDArray,
                    wave: NDArray) -> None:
        """Take the checked state ``x`` at ``t + T`` and what led there; advance the
        current and draw the IMU."""
        s = self.settings
        self._x = x1 = np.array(x)
        self._k += 1
        self._last = None
        self._last_parts = (self._k, self.t, x1, thrusts, tau, current, wave)
        if s.disturbance:
            sd = s.current_std_mps * math.sqrt(1.0 - self._rho**2)
            self._current = (self._cur_mean + (current - self._cur_mean) * self._rho
                             + sd * self._rng_cur.standard_normal(2))
        self._draw_imu(x[2], x[4])

    def _step_pieces(self, pieces: list[tuple[float, NDArray, NDArray]]) -> None:
        if self._diverged is not None:
            raise ModelDivergence(f"simulator stopped: {self._diverged}")
        T, s = self.T, self.settings
        t_next = (self._k + 1) * T
        current = self._current
        tau, thrusts = pieces[-1][1], pieces[-1][2]
        try:
            if len(pieces) == 1:
                wave = self.wave(self._k * T + 0.5 * T)
                x1 = rk4_step(self._x, tau + wave, T, self.model, s.substeps)
            else:
                x1 = np.array(self._x, dtype=float)
                t0 = self._k * T
                for frac, tau_i, _ in pieces:
                    dt = frac * T
                    wave = self.wave(t0 + 0.5 * dt)
                    x1 = rk4_step(x1, tau_i + wave, dt, self.model,
                                  max(1, math.ceil(s.substeps * frac)))
                    t0 += dt
            x = x1.tolist()
            x[0] += float(current[0]) * T
            x[1] += float(current[1]) * T
            if not (all(map(math.isfinite, x)) and abs(x[3]) <= self._u_valid):
                check_state(np.array(x), self.model, t_next)  # raises, saying why
        except (ModelDivergence, ValueError, OverflowError, ZeroDivisionError) as exc:
            self._fail(exc, t_next)
        self._wave_ahead = None
        self._advance_to(x, thrusts, tau, current, wave)

    def _draw_imu(self, theta: float, r: float) -> None:
        s = self.settings
        noise, self._imu_noise = self._imu_noise, None
        n0, n1 = noise if noise is not None else self._rng_imu.standard_normal(2).tolist()
        yaw = wrap_angle(theta + s.yaw_bias_rad + s.yaw_noise_std_rad * n0)
        rate = r + s.yaw_rate_bias_radps + s.yaw_rate_noise_std_radps * n1
        self._imu = (yaw, rate)
