"""Constrained thrust allocation: thrusts within their limits that give a wrench (ROS-free).

Problem, for the requested wrench ``w = [Fu, Fr]`` (N, N*m, ``base_link``)::

    minimise ||T||^2  subject to  E T = w,  t_min <= T <= t_max          (1)

with ``E`` the (2, n) effectiveness matrix of :class:`~bsr_thrusters.geometry.ThrusterGeometry`.

Exact method. (1) is a strictly convex QP, so its solution ``T*`` is unique. Call a
thruster *free* when ``T*_i`` lies strictly inside its limits. The free thrusts minimise
``||T_F||`` over ``E_F T_F = w - E_X T*_X`` (X: the saturated ones), so they are the
minimum-norm (pseudo-inverse) solution of that linear system. :class:`Allocator`
therefore enumerates all ``3^n`` patterns (each thruster at its lower limit, its upper
limit, or free; 81 for four thrusters) with their pseudo-inverses precomputed once, solves
all of them in one batched product, keeps the candidates that respect every limit and
reproduce ``w``, and returns the one of least norm. When the all-free candidate (the plain
pseudo-inverse) lies strictly inside every limit it is that solution, and it is returned
without the batch. No iteration, no tolerance-driven
termination: the same input gives the same bits.

When ``w`` is not achievable the request is first replaced by an achievable target, by the
configured priority (``allocation.priority``):

``yaw_first`` (default)
    The yaw moment is achieved exactly if it can be (else it is clipped to the achievable
    range ``[Fr_min, Fr_max]``); then the surge force closest to the request that is
    achievable together with that moment. Heading errors are what the controller corrects
    first, and the MPC's own box ``|Fu| <= 3 N, |Fr| <= 0.086 N*m`` is well inside the
    default achievable set, so this only acts on out-of-contract requests.
``scale``
    Direction preserved: ``w`` is scaled down uniformly by the largest ``s`` in ``[0, 1]``
    with ``s w`` achievable.

Non-finite or mis-shaped input raises :class:`ValueError`; the output is always finite.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from bsr_model.config import Param, validate

from .geometry import ThrusterGeometry

__all__ = ["ALLOCATION_PARAMS", "Allocation", "AllocationSettings", "Allocator"]

#: Declared allocation parameters.
ALLOCATION_PARAMS: tuple[Param, ...] = (
    Param("allocation.priority", "yaw_first",
          "what to keep when the requested wrench is not achievable: yaw_first (exact Fr if "
          "possible, then the closest Fu) or scale (shrink [Fu, Fr] uniformly)",
          kind="str", choices=("yaw_first", "scale")),
)

_MAX_THRUSTERS = 8  # 3^8 = 6561 patterns; beyond that enumeration is the wrong tool


@dataclass(frozen=True)
class AllocationSettings:
    """Frozen allocation settings.

    Attributes
    ----------
    priority : {"yaw_first", "scale"}
        Behaviour for unachievable wrenches (module docstring).
    """

    priority: str = "yaw_first"

    def __post_init__(self) -> None:
        validate(ALLOCATION_PARAMS, {"allocation.priority": self.priority},
                 where="AllocationSettings")

    @classmethod
    def from_flat(cls, values: Mapping[str, Any], where: str = "") -> AllocationSettings:
        """Build from dotted ROS names (``allocation.*``); other keys are ignored."""
        mine = {k: v for k, v in values.items() if k.startswith("allocation.")}
        c = validate(ALLOCATION_PARAMS, mine, where=where)
        return cls(priority=c["allocation.priority"])


@dataclass(frozen=True)
class Allocation:
    """Result of one allocation.

    Attributes
    ----------
    thrusts : ndarray, shape (n,)
        Thrust per thruster [N], within ``[t_min, t_max]``.
    wrench : ndarray, shape (2,)
        Wrench those thrusts give, ``[Fu N, Fr N*m]`` (``E @ thrusts``).
    requested : ndarray, shape (2,)
        The wrench that was asked for.
    exact : bool
        ``True`` when the request was achievable (then ``wrench == requested`` to rounding).
    """

    thrusts: NDArray[np.float64]
    wrench: NDArray[np.float64]
    requested: NDArray[np.float64]
    exact: bool


def _as_wrench(wrench: ArrayLike) -> NDArray[np.float64]:
    if type(wrench) is tuple and len(wrench) == 2:  # the driver's (Fu, Fr) of Python floats
        fu, fr = wrench
        if type(fu) is float and type(fr) is float and math.isfinite(fu) and math.isfinite(fr):
            return np.array(wrench)  # what the general path gives, without its reductions
    try:
        w = np.array(wrench, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"wrench must be two numbers [Fu N, Fr N*m], got {wrench!r}") from exc
    if w.shape != (2,) or not np.all(np.isfinite(w)):
        raise ValueError(f"wrench must be two finite numbers [Fu N, Fr N*m], got {wrench!r}")
    return w


class Allocator:
    """Exact minimum-norm constrained allocation for one geometry.

    Parameters
    ----------
    geometry : ThrusterGeometry
        Layout and limits.
    settings : AllocationSettings, optional
        Priority for unachievable wrenches (default ``yaw_first``).
    """

    def __init__(self, geometry: ThrusterGeometry,
                 settings: AllocationSettings | None = None) -> None:
        if geometry.n > _MAX_THRUSTERS:
            raise ValueError(f"Allocator handles at most {_MAX_THRUSTERS} thrusters, "
                             f"got {geometry.n}")
        self.geometry = geometry
        self.settings = settings or AllocationSettings()
        E = geometry.effectiveness()
        n = geometry.n
        self._E = E
        lo, hi = geometry.t_min, geometry.t_max
        # pattern code per thruster: 0 free, 1 at t_min, 2 at t_max
        pats = np.array(list(itertools.product((0, 1, 2), repeat=n)), dtype=int)
        m = len(pats)
        M = np.zeros((m, n, 2))      # free part: T_F = pinv(E_F) @ (w - c)
        b = np.zeros((m, n))         # fixed thrusts
        for k, p in enumerate(pats):
            b[k] = np.where(p == 1, lo, np.where(p == 2, hi, 0.0))
            free = p == 0
            if free.any():
                M[k][free] = np.linalg.pinv(E[:, free], rcond=1e-12)
        self._M = M
        self._M0 = M[0]              # the all-free pattern: the plain pseudo-inverse
        self._b = b
        self._c = b @ E.T            # (m, 2) wrench of the fixed thrusts
        self._lo = lo
        self._hi = hi
        self._bounds = list(zip(lo.tolist(), hi.tolist(), strict=True))  # plain floats
        # half-plane description of the achievable zonotope W = {E T}: normals . w <= h
        normals = []
        cols = [E[:, i] / np.hypot(*E[:, i]) for i in range(n) if np.hypot(*E[:, i]) > 1e-12]
        for e in cols:
            nrm = np.array([-e[1], e[0]])
            normals += [nrm, -nrm]
        if cols and np.linalg.matrix_rank(np.column_stack(cols), tol=1e-12) < 2:
            normals += [cols[0], -cols[0]]
        if not cols:  # no thruster does anything: W = {0}
            normals = [np.array([1.0, 0.0]), np.array([-1.0, 0.0]),
                       np.array([0.0, 1.0]), np.array([0.0, -1.0])]
        self._normals = np.array(normals)
        self._h = np.array([geometry.support(v) for v in self._normals])
        self._fr_range = (-geometry.support((0.0, -1.0)), geometry.support((0.0, 1.0)))

    # ------------------------------------------------------------------ public
    def allocate(self, wrench: ArrayLike) -> Allocation:
        """Thrusts [N] that best give ``wrench = [Fu N, Fr N*m]`` (module docstring).

        Raises
        ------
        ValueError
            If ``wrench`` is not two finite numbers.
        """
        w = _as_wrench(wrench)
        fast = self._unsaturated(w)
        if fast is not None:  # the common case (the MPC's box never saturates a thruster)
            return fast
        exact = self.achievable(w)
        target = w if exact else self._target(w)
        t = self._solve(target)
        return Allocation(thrusts=t, wrench=self._E @ t, requested=w, exact=exact)

    def achievable(self, wrench: ArrayLike, tol: float = 1e-9) -> bool:
        """Whether ``wrench`` [Fu N, Fr N*m] lies in the achievable set (within ``tol``)."""
        w = _as_wrench(wrench)
        return bool(np.all(self._normals @ w <= self._h + tol * (1.0 + np.abs(w).max())))

    @property
    def fr_range(self) -> tuple[float, float]:
        """Achievable yaw moment range ``(Fr_min, Fr_max)`` [N*m] (any Fu)."""
        return self._fr_range

    def fu_range(self, fr: float) -> tuple[float, float]:
        """Achievable surge force range [N] together with the yaw moment ``fr`` [N*m].

        ``fr`` is clipped to :attr:`fr_range` first.
        """
        fr = min(max(float(fr), self._fr_range[0]), self._fr_range[1])
        lo, hi = -math.inf, math.inf
        for (nu, nr), h in zip(self._normals, self._h, strict=True):
            if abs(nu) < 1e-12:
                continue
            bound = (h - nr * fr) / nu
            if nu > 0:
                hi = min(hi, bound)
            else:
                lo = max(lo, bound)
        if lo > hi:  # rounding at a vertex
            lo = hi = 0.5 * (lo + hi)
        return lo, hi

    # ------------------------------------------------------------------ internals
    def _target(self, w: NDArray[np.float64]) -> NDArray[np.float64]:
        if self.settings.priority == "scale":
            d = self._normals @ w
            with np.errstate(divide="ignore", invalid="ignore"):
                ratios = np.where(d > 0.0, self._h / np.where(d > 0, d, 1.0), np.inf)
            s = float(min(1.0, max(0.0, ratios.min())))
            return s * w
        fr = min(max(float(w[1]), self._fr_range[0]), self._fr_range[1])
        lo, hi = self.fu_range(fr)
        fu = min(max(float(w[0]), lo), hi)
        return np.array([fu, fr])

    def _unsaturated(self, w: NDArray[np.float64]) -> Allocation | None:
        """The allocation by the minimum-norm solution of ``E T = w`` when that lies strictly
        inside every limit (else None). It is then the solution of (1): no feasible ``T`` has
        a smaller norm, and the enumeration would pick it too (pattern 0, every thruster
        free)."""
        # The two products stay numpy's (its matmul may round differently from a plain-float
        # dot product, e.g. by fused multiply-adds, and the thrusts must not change); the
        # checks on their 4 and 2 values are plain floats, as numpy's reductions cost more on
        # arrays this small than the products themselves.
        t = self._M0 @ w
        for ti, (lo, hi) in zip(t.tolist(), self._bounds, strict=True):
            if not lo < ti < hi:
                return None
        applied = self._E @ t
        (a0, a1), (w0, w1) = applied.tolist(), w.tolist()
        if max(abs(a0 - w0), abs(a1 - w1)) > 1e-9 * (1.0 + max(abs(w0), abs(w1))):
            return None
        return Allocation(thrusts=t + 0.0, wrench=applied, requested=w, exact=True)  # no -0.0

    def _solve(self, w: NDArray[np.float64]) -> NDArray[np.float64]:
        T = np.einsum("kij,kj->ki", self._M, w - self._c) + self._b      # (m, n)
        scale = 1.0 + float(np.abs(w).max())
        slack = 1e-9 * (1.0 + np.abs(self._lo).max() + np.abs(self._hi).max())
        in_bounds = np.all((T >= self._lo - slack) & (T <= self._hi + slack), axis=1)
        resid = np.abs(T @ self._E.T - w).max(axis=1)
        ok = in_bounds & (resid <= 1e-9 * scale)
        if ok.any():
            norms = np.where(ok, np.einsum("ki,ki->k", T, T), np.inf)
            k = int(np.argmin(norms))
        else:  # rounding left no exact candidate: closest bound-feasible one
            k = int(np.argmin(np.where(in_bounds, resid, np.inf)))
        return np.clip(T[k], self._lo, self._hi) + 0.0  # no -0.0
