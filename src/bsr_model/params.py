"""The BSR's identified model parameters and actuator limits (Hou et al. 2020, Sec. 2.3, 4).

Surge: ``b1 du/dt + b2 u + b3 u|u| = Fu``  (Eq. 11), yaw: ``a1 dr/dt + a2 r + a3 r|r| = Fr``
(Eq. 10). The identified values are the paper's. ``Cl`` (the Stokes-flow linear damping of
Eq. 7) is kept for reference only: the identified ``b2`` and ``a2`` are the *total* linear
damping that the RLS fit saw, so ``Cl`` is not added again.

Drag reading (``drag``):

``literal``
    drag = b2 u + b3 u|u| exactly as Eq. (10)-(11) print it. With b3 < 0 the surge drag peaks
    at ``u_peak = b2 / (2|b3|)`` (1.20 N near 0.50 m/s) and falls to zero at
    ``u_zero = b2 / |b3|`` (about 1.0 m/s): beyond the peak a thrust above 1.2 N accelerates
    the robot without bound (finite-time runaway). :meth:`ModelParams.envelope` reports this.
``fossen``
    The quadratic term always damps: drag = b2 u + |b3| u|u| (b3 read as the negative
    hydrodynamic derivative X_u|u| of Eq. 6).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

from .config import ConfigError, Param, load_ros_params, validate

__all__ = ["MODEL_PARAMS", "Envelope", "ModelParams"]

#: Declared model parameters (under ``/**`` in the ROS parameter files, prefix ``model.``).
MODEL_PARAMS: tuple[Param, ...] = (
    Param("model.a1", 0.0021, "yaw inertia term a1 of Eq. (10) [N*m*s^2/rad]", lo=1e-9, hi=10.0),
    Param("model.a2", 0.1225, "yaw linear damping a2 of Eq. (10) [N*m*s/rad]", lo=0.0, hi=100.0),
    Param("model.a3", -3.2702e-4, "yaw quadratic term a3 of Eq. (10) [N*m*s^2/rad^2]",
          lo=-100.0, hi=100.0),
    Param("model.b1", 0.4212, "surge inertia term b1 of Eq. (11) [kg]", lo=1e-9, hi=1000.0),
    Param("model.b2", 4.8180, "surge linear damping b2 of Eq. (11) [N*s/m]", lo=0.0, hi=1000.0),
    Param("model.b3", -4.8276, "surge quadratic term b3 of Eq. (11) [N*s^2/m^2]",
          lo=-1000.0, hi=1000.0),
    Param("model.cl", 1e-4, "Stokes linear damping Cl of Eq. (7) (reference only, contained in "
          "the identified a2, b2) [N*s/m]", lo=0.0, hi=1.0),
    Param("model.drag", "literal", "drag sign reading: literal (Eq. 10-11 as printed) or fossen "
          "(quadratic term always damps)", kind="str", choices=("literal", "fossen")),
    Param("model.sample_time", 0.05, "control and sensor sample time T [s]", lo=1e-3, hi=1.0),
    Param("limits.fu_max", 3.0, "surge force limit |Fu| [N]", lo=1e-6, hi=100.0),
    Param("limits.fr_max", 0.086, "yaw moment limit |Fr| [N*m]", lo=1e-6, hi=10.0),
    Param("limits.dfu_max", 0.08, "surge force increment limit |dFu| per sample [N]",
          lo=1e-9, hi=100.0),
    Param("limits.dfr_max", 0.02, "yaw moment increment limit |dFr| per sample [N*m]",
          lo=1e-9, hi=10.0),
)

_KEYMAP = {
    "model.a1": "a1", "model.a2": "a2", "model.a3": "a3",
    "model.b1": "b1", "model.b2": "b2", "model.b3": "b3",
    "model.cl": "cl", "model.drag": "drag", "model.sample_time": "T",
    "limits.fu_max": "fu_max", "limits.fr_max": "fr_max",
    "limits.dfu_max": "dfu_max", "limits.dfr_max": "dfr_max",
}


@dataclass(frozen=True)
class Envelope:
    """Where the surge model is physically meaningful.

    Attributes
    ----------
    u_peak : float
        Speed of maximum surge drag [m/s] (``inf`` for ``fossen``).
    drag_peak : float
        The surge drag there [N] (``inf`` for ``fossen``).
    u_zero : float
        Speed where the literal drag vanishes [m/s]; beyond it the model accelerates the
        robot by itself (``inf`` for ``fossen``).
    u_terminal : float
        Steady speed at full thrust ``fu_max`` [m/s] (``inf`` when thrust beats the peak).
    u_valid : float
        Largest |u| the simulator accepts before declaring divergence [m/s].
    """

    u_peak: float
    drag_peak: float
    u_zero: float
    u_terminal: float
    u_valid: float


@dataclass(frozen=True)
class ModelParams:
    """Frozen, validated BSR model: identified coefficients, sample time and limits.

    All forces in N, moments in N*m, speeds in m/s and rad/s, time in s.
    """

    a1: float = 0.0021
    a2: float = 0.1225
    a3: float = -3.2702e-4
    b1: float = 0.4212
    b2: float = 4.8180
    b3: float = -4.8276
    cl: float = 1e-4
    drag: str = "literal"
    T: float = 0.05
    fu_max: float = 3.0
    fr_max: float = 0.086
    dfu_max: float = 0.08
    dfr_max: float = 0.02

    def __post_init__(self) -> None:
        inv = {v: k for k, v in _KEYMAP.items()}
        flat = {inv[f.name]: getattr(self, f.name) for f in fields(self)}
        validate(MODEL_PARAMS, flat, where="ModelParams")

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_flat(cls, values: Mapping[str, Any], where: str = "") -> ModelParams:
        """Build from dotted ROS names (``model.b2``, ``limits.fu_max``); others are ignored."""
        mine = {k: v for k, v in values.items() if k.startswith(("model.", "limits."))}
        checked = validate(MODEL_PARAMS, mine, where=where)
        return cls(**{_KEYMAP[k]: v for k, v in checked.items()})

    @classmethod
    def from_yaml(cls, path: str | Path) -> ModelParams:
        """Load from the ``/**`` section of a ROS 2 parameter file."""
        return cls.from_flat(load_ros_params(path, None), where=str(path))

    def replace(self, **changes: Any) -> ModelParams:
        """A copy with some fields changed (validated again)."""
        d = asdict(self)
        unknown = set(changes) - set(d)
        if unknown:
            raise ConfigError(f"unknown model field(s) {sorted(unknown)}")
        d.update(changes)
        return ModelParams(**d)

    # ------------------------------------------------------------------ derived
    @property
    def tau_max(self) -> tuple[float, float]:
        """Input limits ``(|Fu|, |Fr|)`` [N, N*m]."""
        return (self.fu_max, self.fr_max)

    @property
    def dtau_max(self) -> tuple[float, float]:
        """Increment limits per sample ``(|dFu|, |dFr|)`` [N, N*m]."""
        return (self.dfu_max, self.dfr_max)

    @property
    def b3_eff(self) -> float:
        """Quadratic surge coefficient as used by the dynamics (sign per ``drag``)."""
        return self.b3 if self.drag == "literal" else abs(self.b3)

    @property
    def a3_eff(self) -> float:
        """Quadratic yaw coefficient as used by the dynamics (sign per ``drag``)."""
        return self.a3 if self.drag == "literal" else abs(self.a3)

    def envelope(self) -> Envelope:
        """The surge validity envelope (see module docstring)."""
        inf = float("inf")
        b3 = self.b3_eff
        if b3 >= 0.0:
            # drag monotone: terminal speed solves b2 u + b3 u^2 = fu_max
            if b3 == 0.0:
                ut = self.fu_max / self.b2 if self.b2 > 0 else inf
            else:
                ut = (-self.b2 + (self.b2**2 + 4 * b3 * self.fu_max) ** 0.5) / (2 * b3)
            return Envelope(inf, inf, inf, ut, max(3.0 * ut, 1.0) if ut < inf else 5.0)
        c = -b3
        u_peak = self.b2 / (2 * c)
        drag_peak = self.b2 * u_peak - c * u_peak**2
        u_zero = self.b2 / c
        if self.fu_max < drag_peak:
            ut = (self.b2 - (self.b2**2 - 4 * c * self.fu_max) ** 0.5) / (2 * c)
        else:
            ut = inf
        return Envelope(u_peak, drag_peak, u_zero, ut, u_zero)
