"""Planar thruster geometry of the BSR: where each water jet pushes and how hard (ROS-free).

The BSR's vector propulsion mechanism has four propulsion units, each a water-jet thruster
steered by three servos (Hou et al. 2020, Sec. 2.1). For surge/yaw tracking on the level
plane only the surge force ``Fu`` and the yaw moment ``Fr`` matter (Eq. 7). A thruster
``i`` at ``(x_i, y_i)`` in ``base_link`` (x forward, y left, z up) pushing with thrust
``T_i`` along the direction ``d_i`` (angle from +x, counter-clockwise) contributes

    Fu_i = cos(d_i) T_i
    Fr_i = (x_i sin(d_i) - y_i cos(d_i)) T_i        (moment about +z, r x F)

so ``[Fu; Fr] = E @ T`` with the (2, 4) effectiveness matrix ``E``. The sway force
``sin(d_i) T_i`` is outside the model (the paper neglects sway) and is reported separately
by :meth:`ThrusterGeometry.sway`.

Default geometry (see ``docs/thrusters.md``): every thruster reversible within +-3 N (the
paper's "limit of each thruster is 3 N"), pointing along +x, at ``y = +-0.086 / 3 m``
(the paper's "torque limit based on each thruster is 0.086 N*m" is one thruster's moment
at full thrust, so the lever arm is 0.086 / 3 = 0.02867 m) and ``x = +-0.05 m``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from bsr_model.config import ConfigError, Param, validate

__all__ = ["DEFAULT_LEVER_ARM_M", "THRUSTER_PARAMS", "ThrusterGeometry"]

#: Paper: limit of each thruster [N] and the yaw moment one thruster gives at that limit [N*m].
_PAPER_T_MAX_N = 3.0
_PAPER_TORQUE_PER_THRUSTER_NM = 0.086
#: Lever arm of each thruster about the vertical axis [m] (0.086 N*m / 3 N).
DEFAULT_LEVER_ARM_M = _PAPER_TORQUE_PER_THRUSTER_NM / _PAPER_T_MAX_N
_DEFAULT_X_M = 0.05

_N = 4
_DEFAULT_NAMES = ("thruster_1", "thruster_2", "thruster_3", "thruster_4")
# thruster_1 front-left, thruster_2 rear-left, thruster_3 rear-right, thruster_4 front-right
_DEFAULT_X = (_DEFAULT_X_M, -_DEFAULT_X_M, -_DEFAULT_X_M, _DEFAULT_X_M)
_DEFAULT_Y = (DEFAULT_LEVER_ARM_M, DEFAULT_LEVER_ARM_M, -DEFAULT_LEVER_ARM_M, -DEFAULT_LEVER_ARM_M)

#: Declared thruster-geometry parameters (lists in thruster order, one entry per thruster).
THRUSTER_PARAMS: tuple[Param, ...] = (
    Param("thrusters.names", list(_DEFAULT_NAMES),
          "thruster names, in the order of every other thrusters.* list and of the "
          "thrusters/command JointState", kind="str_list", length=_N),
    Param("thrusters.x_m", list(_DEFAULT_X),
          "thrust application point x in base_link (forward) per thruster [m]",
          kind="float_list", length=_N, lo=-2.0, hi=2.0),
    Param("thrusters.y_m", list(_DEFAULT_Y),
          "thrust application point y in base_link (left) per thruster [m]",
          kind="float_list", length=_N, lo=-2.0, hi=2.0),
    Param("thrusters.direction_rad", [0.0] * _N,
          "thrust direction in base_link per thruster, angle from +x counter-clockwise [rad]",
          kind="float_list", length=_N, lo=-2.0 * math.pi, hi=2.0 * math.pi),
    Param("thrusters.t_min_n", [-_PAPER_T_MAX_N] * _N,
          "lowest thrust per thruster [N] (negative if reversible, 0 for a one-way jet)",
          kind="float_list", length=_N, lo=-100.0, hi=0.0),
    Param("thrusters.t_max_n", [_PAPER_T_MAX_N] * _N,
          "highest thrust per thruster [N]", kind="float_list", length=_N, lo=0.0, hi=100.0),
)


def _frozen(a: ArrayLike, shape: tuple[int, ...], what: str) -> NDArray[np.float64]:
    try:
        arr = np.array(a, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"ThrusterGeometry: {what} must be numeric, got {a!r}") from exc
    if arr.shape != shape:
        raise ConfigError(f"ThrusterGeometry: {what} must have shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ConfigError(f"ThrusterGeometry: {what} must be finite, got {arr.tolist()}")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class ThrusterGeometry:
    """Frozen, validated planar thruster layout.

    Attributes
    ----------
    names : tuple of str
        Thruster names, e.g. ``("thruster_1", ..., "thruster_4")``; unique.
    positions : ndarray, shape (n, 2)
        Thrust application points ``(x, y)`` in ``base_link`` [m] (x forward, y left).
    directions : ndarray, shape (n,)
        Thrust directions in ``base_link`` [rad] (0 = +x, counter-clockwise positive).
    t_min : ndarray, shape (n,)
        Lowest thrust per thruster [N]; negative if reversible, 0 for a one-way jet. <= 0.
    t_max : ndarray, shape (n,)
        Highest thrust per thruster [N]; >= 0 and > ``t_min``.

    Zero thrust must lie within every thruster's range (that is neutral). Arrays are
    read-only copies.
    """

    names: tuple[str, ...]
    positions: np.ndarray
    directions: np.ndarray
    t_min: np.ndarray
    t_max: np.ndarray

    def __post_init__(self) -> None:
        names = tuple(self.names)
        n = len(names)
        if n < 1:
            raise ConfigError("ThrusterGeometry: at least one thruster is needed")
        if not all(isinstance(s, str) and s for s in names):
            raise ConfigError(f"ThrusterGeometry: names must be non-empty strings, got {names!r}")
        if len(set(names)) != n:
            raise ConfigError(f"ThrusterGeometry: names must be unique, got {names!r}")
        object.__setattr__(self, "names", names)
        object.__setattr__(self, "positions", _frozen(self.positions, (n, 2), "positions"))
        object.__setattr__(self, "directions", _frozen(self.directions, (n,), "directions"))
        t_min = _frozen(self.t_min, (n,), "t_min")
        t_max = _frozen(self.t_max, (n,), "t_max")
        for i, name in enumerate(names):
            if t_min[i] > 0.0 or t_max[i] < 0.0 or t_max[i] <= t_min[i]:
                raise ConfigError(
                    f"ThrusterGeometry: thruster '{name}' needs t_min <= 0 <= t_max and "
                    f"t_min < t_max, got t_min={t_min[i]}, t_max={t_max[i]}"
                )
        object.__setattr__(self, "t_min", t_min)
        object.__setattr__(self, "t_max", t_max)
        object.__setattr__(self, "_E", self._compute_effectiveness())

    # ------------------------------------------------------------------ equality
    def _key(self) -> tuple:
        return (self.names, self.positions.tobytes(), self.directions.tobytes(),
                self.t_min.tobytes(), self.t_max.tobytes())

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, ThrusterGeometry):
            return NotImplemented
        return self._key() == other._key()

    def __hash__(self) -> int:
        return hash(self._key())

    # ------------------------------------------------------------------ constructors
    @classmethod
    def default(cls) -> ThrusterGeometry:
        """The paper-derived layout (module docstring, ``docs/thrusters.md``)."""
        return cls.from_flat({})

    @classmethod
    def from_flat(cls, values: Mapping[str, Any], where: str = "") -> ThrusterGeometry:
        """Build from dotted ROS names (``thrusters.x_m`` ...); keys outside ``thrusters.``
        are ignored, unknown ``thrusters.*`` keys are refused (:class:`ConfigError`).

        Parameters
        ----------
        values : mapping
            Flat parameters, e.g. from :func:`bsr_model.config.load_ros_params`.
        where : str
            Context for error messages (file or node name).
        """
        mine = {k: v for k, v in values.items() if k.startswith("thrusters.")}
        c = validate(THRUSTER_PARAMS, mine, where=where)
        try:
            return cls(
                names=c["thrusters.names"],
                positions=np.column_stack([c["thrusters.x_m"], c["thrusters.y_m"]]),
                directions=c["thrusters.direction_rad"],
                t_min=c["thrusters.t_min_n"],
                t_max=c["thrusters.t_max_n"],
            )
        except ConfigError as exc:
            raise ConfigError(f"{where}: {exc}" if where else str(exc)) from exc

    def to_flat(self) -> dict[str, Any]:
        """The ``thrusters.*`` parameters that rebuild this geometry with :meth:`from_flat`."""
        return {
            "thrusters.names": list(self.names),
            "thrusters.x_m": self.positions[:, 0].tolist(),
            "thrusters.y_m": self.positions[:, 1].tolist(),
            "thrusters.direction_rad": self.directions.tolist(),
            "thrusters.t_min_n": self.t_min.tolist(),
            "thrusters.t_max_n": self.t_max.tolist(),
        }

    # ------------------------------------------------------------------ mapping
    @property
    def n(self) -> int:
        """Number of thrusters."""
        return len(self.names)

    def _compute_effectiveness(self) -> NDArray[np.float64]:
        c, s = np.cos(self.directions), np.sin(self.directions)
        x, y = self.positions[:, 0], self.positions[:, 1]
        E = np.vstack([c, x * s - y * c])
        # exact zeros for axis-aligned jets (cos(pi/2) is 6e-17, not 0)
        E[np.abs(E) < 1e-15] = 0.0
        E.setflags(write=False)
        return E

    def effectiveness(self) -> NDArray[np.float64]:
        """Effectiveness matrix ``E``, shape (2, n): ``[Fu; Fr] = E @ thrusts``.

        Row 0: surge force per newton of thrust [N/N]; row 1: yaw moment about +z of
        ``base_link`` per newton [N*m/N].
        """
        return self._E  # type: ignore[attr-defined]

    def wrench(self, thrusts: ArrayLike) -> NDArray[np.float64]:
        """Wrench ``[Fu N, Fr N*m]`` in ``base_link`` produced by ``thrusts`` [N], shape (n,)."""
        t = np.asarray(thrusts, dtype=float)
        if t.shape != (self.n,):
            raise ValueError(f"thrusts must have shape ({self.n},), got {t.shape}")
        return self._E @ t  # type: ignore[attr-defined]

    def sway(self, thrusts: ArrayLike) -> float:
        """Sway force ``sum sin(d_i) T_i`` [N] along +y of ``base_link`` (outside the model)."""
        t = np.asarray(thrusts, dtype=float)
        if t.shape != (self.n,):
            raise ValueError(f"thrusts must have shape ({self.n},), got {t.shape}")
        return float(np.sin(self.directions) @ t)

    # ------------------------------------------------------------------ achievable set
    def support(self, direction: ArrayLike) -> float:
        """Support function of the achievable wrench set ``W = {E t : t_min <= t <= t_max}``.

        Returns ``max_{w in W} c . w`` for ``c = direction`` (shape (2,), in [Fu, Fr]
        units). ``W`` is a zonotope, so each thruster picks its own best bound.
        """
        c = np.asarray(direction, dtype=float)
        g = c @ self._E  # type: ignore[attr-defined]
        return float(np.sum(np.maximum(g * self.t_min, g * self.t_max)))

    def achievable(self, wrench: ArrayLike, tol: float = 1e-9) -> bool:
        """Whether ``wrench = [Fu, Fr]`` lies in the achievable set (within ``tol``).

        Exact test: a planar zonotope is the intersection of the half-planes whose normals
        are perpendicular to its generators (the columns of ``E``).
        """
        w = np.asarray(wrench, dtype=float)
        if w.shape != (2,) or not np.all(np.isfinite(w)):
            raise ValueError(f"wrench must be 2 finite numbers [Fu, Fr], got {wrench!r}")
        E = self._E  # type: ignore[attr-defined]
        normals = []
        cols = [E[:, i] for i in range(self.n) if np.hypot(*E[:, i]) > 1e-12]
        if not cols:
            return bool(np.all(np.abs(w) <= tol))
        rank = np.linalg.matrix_rank(np.column_stack(cols), tol=1e-12)
        for e in cols:
            nrm = np.array([-e[1], e[0]]) / np.hypot(*e)
            normals += [nrm, -nrm]
        if rank < 2:
            d = cols[0] / np.hypot(*cols[0])
            normals += [d, -d]
        return all(float(nrm @ w) <= self.support(nrm) + tol for nrm in normals)

    def contains_box(self, fu_max: float, fr_max: float, tol: float = 1e-9) -> bool:
        """Whether every wrench with ``|Fu| <= fu_max`` [N], ``|Fr| <= fr_max`` [N*m] is
        achievable. The achievable set is convex, so checking the four corners suffices."""
        if not (math.isfinite(fu_max) and math.isfinite(fr_max)) or fu_max < 0 or fr_max < 0:
            raise ValueError(f"box limits must be finite and >= 0, got {fu_max!r}, {fr_max!r}")
        return all(
            self.achievable((su * fu_max, sr * fr_max), tol)
            for su in (-1.0, 1.0) for sr in (-1.0, 1.0)
        )
