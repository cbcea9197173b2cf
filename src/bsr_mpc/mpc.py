"""Improved MPC (Hou et al. 2020, Eq. 18-29) and the traditional MPC (Eq. 17), solved with OSQP.

Formulation
-----------
Prediction model: the nonlinear model (Eq. 12) linearized along a nominal trajectory
``(xbar_k, taubar_k)``, ``k = 0..Np-1``, and discretized by exact zero-order hold::

    x_{k+1} = xbar_{k+1} + A_k (x_k - xbar_k) + B_k (tau_k - taubar_k)

Three choices of nominal (``linearization``):

``"shooting"`` (default)
    One real-time iteration in multiple-shooting form: the nominal states are the previous
    step's predicted states shifted by one sample, with the measured state as the first
    node, and the nominal inputs are the shifted previous plan; each node's defect
    ``F(xbar_k, taubar_k) - xbar_{k+1}`` (nonlinear exponential-Euler step) enters the
    condensed prediction, so the prediction is still the nonlinear model's to first order.
``"rollout"``
    The nominal is a single nonlinear rollout of the shifted previous plan from the measured
    state. With the literal drag the held input of the tail (k >= Nc) above the 1.2 N drag
    peak makes that rollout run away, the linearization about it is then meaningless, and on
    Case I the closed loop diverged at t = 1.9 s (measured; see the tests). The shooting
    form keeps the nominal where the previous QP, with its speed cap, planned it to be.
``"reference"``
    The reference itself, as the paper does (Eq. 13-16); with the literal drag it diverges.

The paper's forward Euler (``discretization = "euler"``) stays available for comparison.

Improved MPC (``incremental = True``): the state is augmented with the previous input (Eq. 18-22)
and the decision variables are the increments ``dtau_0..dtau_{Nc-1}`` plus one slack ``eps``;
inputs are held after Nc. Cost (Eq. 23)::

    J = sum_{k=1}^{Np} |x_k - x_d,k|_Q^2 + sum_{j=0}^{Nc-1} |dtau_j|_R^2 + rho eps^2

Hard constraints: ``|dtau_j| <= dtau_max`` (Eq. 24) and ``|tau_{-1} + sum_{i<=j} dtau_i| <=
tau_max`` (Eq. 25-27). In the paper's Eq. (28) the slack relaxes no constraint, so it is always
zero; here it softens the *state* constraints, which keeps the QP feasible from any state:

* the surge-speed cap ``|u_k| <= u_cap + s_u eps`` (inside the literal model's envelope,
  whose drag vanishes near 1.0 m/s), and
* optionally the pool walls ``m - s_w eps <= x_k <= L - m + s_w eps`` (likewise for y).
  ``m`` (``wall_margin``, 5 cm) bounds the robot's *centre*; the hull's clearance is not
  modelled (the paper's own start of the square experiment has the centre 0.25 m from a wall,
  heading towards it).

Both are imposed on every ``constraint_stride``-th predicted step and the last (default 2: 13
of the 25 steps), which takes 24 rows off the QP (with the walls: 139 rows instead of 163): a
cheaper KKT factorization and fewer ADMM iterations. The skipped steps are not bounded
themselves; the position moves at most ``T u_cap`` = 4.3 cm between neighbours, inside the 5 cm
wall margin, and the closed-loop tests check that the robot stays in the pool and under the
speed cap.

``eps`` is dimensionless: one unit is ``s_u`` = 1 cm/s of speed or ``s_w`` = 1 cm of position, so
with rho = 10 a 1 cm/s violation costs as much as a 3 m position error held for one sample, and
the caps hold (checked in the tests).

Traditional MPC (``incremental = False``): the decision variables are the inputs
``tau_0..tau_{Nc-1}`` themselves with ``|tau| <= tau_max``, cost ``|tau_j - tau_d,j|_R^2`` in
place of the increment term, and no increment limit.

Solver: the condensed QP (31 variables for Nc = 15) is set up once with a fixed sparsity
pattern; each step only ``update(q, l, u, Px, Ax)`` and a warm start. Only ``status ==
"solved"`` is acted on; otherwise the controller applies the shifted previous plan for up to
``fallback_steps`` steps, then ramps to zero thrust within the increment limits, and says so.
OSQP's solution is feasible to its tolerance only, so the applied input is projected onto the
exact limits (to 1e-12).
"""

from __future__ import annotations

import math
import os
import sys
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import osqp
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from bsr_model.config import Param, validate
from bsr_model.linearization import (
    _SMALL_Z,
    discretize_euler,
    discretize_zoh,
    exp_euler_step,
    phi_functions,
)
from bsr_model.params import ModelParams

from .base import StepInfo, wrap_angle
from .trajectories import POOL_LENGTH_M, POOL_WIDTH_M, Trajectory

__all__ = ["MPC_PARAMS", "LtvMpc", "MpcSettings", "improved_mpc", "traditional_mpc"]

MPC_PARAMS: tuple[Param, ...] = (
    Param("mpc.np", 25, "prediction horizon Np [samples]", kind="int", lo=1, hi=200),
    Param("mpc.nc", 15, "control horizon Nc [samples] (<= Np)", kind="int", lo=1, hi=200),
    Param("mpc.q", [1.0, 1.0, 1.0, 1.0, 1.0], "state error weights Q, order [x, y, theta, u, r]",
          kind="float_list", lo=0.0, hi=1e6, length=5),
    Param("mpc.r", [5.0, 5.0], "input weights R, order [Fu, Fr] (on the increment for the "
          "improved MPC, on tau - tau_d for the traditional MPC)", kind="float_list", lo=0.0,
          hi=1e6, length=2),
    Param("mpc.rho", 10.0, "slack weight rho [1/unit^2]", lo=1e-6, hi=1e9),
    Param("mpc.linearization", "shooting", "linearize about the rollout of the shifted previous "
          "plan (rollout), about the shifted previous prediction with defects (shooting), or "
          "about the reference (reference, as the paper)", kind="str",
          choices=("rollout", "shooting", "reference")),
    Param("mpc.discretization", "zoh", "exact zero-order hold (zoh) or the paper's forward "
          "Euler (euler)", kind="str", choices=("zoh", "euler")),
    Param("mpc.u_cap", 0.85, "soft surge-speed cap |u| [m/s]", lo=0.01, hi=5.0),
    Param("mpc.slack_speed_scale", 0.01, "speed violation per slack unit [m/s]", lo=1e-6, hi=1.0),
    Param("mpc.pool_walls", False, "softly keep the predicted positions inside the pool walls",
          kind="bool"),
    Param("mpc.pool_length", POOL_LENGTH_M, "pool extent along x [m]", lo=0.1, hi=1000.0),
    Param("mpc.pool_width", POOL_WIDTH_M, "pool extent along y [m]", lo=0.1, hi=1000.0),
    Param("mpc.constraint_stride", 2, "soft state constraints (speed cap, walls) on every n-th "
          "predicted step (and the last)",
          kind="int", lo=1, hi=100),
    Param("mpc.wall_margin", 0.05, "distance kept between the robot centre and the walls [m]",
          lo=0.0, hi=10.0),
    Param("mpc.slack_wall_scale", 0.01, "position violation per slack unit [m]", lo=1e-6, hi=1.0),
    Param("mpc.max_iter", 1000, "OSQP iteration limit per solve", kind="int", lo=1, hi=100000),
    Param("mpc.eps_abs", 1e-3, "OSQP absolute tolerance", lo=1e-12, hi=1.0),
    Param("mpc.eps_rel", 1e-3, "OSQP relative tolerance", lo=0.0, hi=1.0),
    Param("mpc.osqp_rho", 1.0, "OSQP initial ADMM step size rho", lo=1e-6, hi=1e6),
    Param("mpc.osqp_scaling", 5, "OSQP Ruiz scaling iterations (each P/A update re-runs them)",
          kind="int", lo=0, hi=100),
    Param("mpc.adaptive_rho", True, "OSQP adaptive ADMM step size (refactors the KKT matrix "
          "when rho changes)", kind="bool"),
    Param("mpc.polish", False, "OSQP solution polishing (exact active set after ADMM)",
          kind="bool"),
    Param("mpc.time_limit_s", 0.0, "OSQP time limit per solve [s] (0 = none)", lo=0.0, hi=10.0),
    Param("mpc.fallback_steps", 5, "steps of the shifted previous plan after a failed solve "
          "before ramping to zero thrust", kind="int", lo=0, hi=1000),
)


@dataclass(frozen=True)
class MpcSettings:
    """Frozen MPC tuning; defaults are the paper's (Sec. 4: T = 0.05 s, Np = 25, Nc = 15,
    Q = I, R = 5 I, rho = 10)."""

    np: int = 25
    nc: int = 15
    q: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0, 1.0)
    r: tuple[float, ...] = (5.0, 5.0)
    rho: float = 10.0
    linearization: str = "shooting"
    discretization: str = "zoh"
    u_cap: float = 0.85
    slack_speed_scale: float = 0.01
    pool_walls: bool = False
    pool_length: float = POOL_LENGTH_M
    pool_width: float = POOL_WIDTH_M
    constraint_stride: int = 2
    wall_margin: float = 0.05
    slack_wall_scale: float = 0.01
    max_iter: int = 1000
    eps_abs: float = 1e-3
    eps_rel: float = 1e-3
    osqp_rho: float = 1.0
    osqp_scaling: int = 5
    adaptive_rho: bool = True
    polish: bool = False
    time_limit_s: float = 0.0
    fallback_steps: int = 5

    def __post_init__(self) -> None:
        flat = {f"mpc.{k}": (list(v) if isinstance(v, tuple) else v)
                for k, v in self.__dict__.items()}
        validate(MPC_PARAMS, flat, where="MpcSettings")
        if self.nc > self.np:
            raise ValueError(f"mpc.nc = {self.nc} must not exceed mpc.np = {self.np}")
        if 2 * self.wall_margin >= min(self.pool_length, self.pool_width):
            raise ValueError("mpc.wall_margin leaves no room inside the pool")

    @classmethod
    def from_flat(cls, values: Mapping[str, Any], where: str = "") -> MpcSettings:
        """Build from dotted names (``mpc.np`` ...); other prefixes are ignored."""
        mine = {k: v for k, v in values.items() if k.startswith("mpc.")}
        checked = validate(MPC_PARAMS, mine, where=where)
        out = cls(**{k[4:]: v for k, v in checked.items()})
        return out


class _QuietStdout:
    """Silence C-level writes to fd 1 during a solve (OSQP's polish prints a notice there,
    which would corrupt machine-readable output such as ``--json``)."""

    _devnull: int | None = None

    def __enter__(self) -> None:
        if _QuietStdout._devnull is None:
            _QuietStdout._devnull = os.open(os.devnull, os.O_WRONLY)
        try:
            sys.stdout.flush()
        except (OSError, ValueError):
            pass
        self._saved = os.dup(1)
        os.dup2(_QuietStdout._devnull, 1)

    def __exit__(self, *exc: object) -> None:
        os.dup2(self._saved, 1)
        os.close(self._saved)


def _phi(lam: float, T: float) -> tuple[float, float, float, float]:
    """Scalar phi_0..phi_3 (see :func:`bsr_model.linearization.phi_functions`)."""
    z = max(lam * T, -700.0)
    lam = z / T
    if abs(z) < 0.2:
        s1 = s2 = s3 = 0.0
        t1, t2, t3 = 1.0, 0.5, 1.0 / 6.0
        for k in range(12):
            s1 += t1
            s2 += t2
            s3 += t3
            t1 *= -z / (k + 2)
            t2 *= -z / (k + 3)
            t3 *= -z / (k + 4)
        return math.exp(-z), T * s1, T * T * s2, T**3 * s3
    p0 = math.exp(-z)
    p1 = -math.expm1(-z) / lam
    p2 = (T - p1) / lam
    return p0, p1, p2, (0.5 * T * T - p2) / lam


def _propagate_loop(Ad: NDArray, V: NDArray, X0: NDArray) -> NDArray:
    """``X_{k+1} = Ad_k X_k + V_k`` for k = 0..N-1; returns X_1..X_N, shape (N, 5, c)."""
    out = np.empty_like(V)
    prev = X0
    for k in range(V.shape[0]):
        np.matmul(Ad[k], prev, out=out[k])
        out[k] += V[k]
        prev = out[k]
    return out


class _ZohCondenser:
    """Fused fast path of :func:`bsr_model.linearization.discretize_zoh`, the exponential-Euler
    nominal step and the condensing recursion, for the BSR's structure.

    Only the nine non-trivial entries of each ``Ad_k`` and the seven of each ``Bd_k`` are
    formed (closed-form ZOH, see :mod:`bsr_model.linearization`), and the increments'
    influence is propagated along the r -> theta -> (x, y) and u -> (x, y) chain with
    cumulative products and sums.

    Fast path (the MPC calls this every step, and it was the largest part of a step):

    * The per-step scalars are stacked (the surge and yaw rates, the x and y rows, the two
      columns of ``Bd``), so each arithmetic step is one numpy call over the whole horizon.
    * The states are held state-major, ``S[s, k, column]``, so each row's recursion is a
      product or cumulative sum over a (N, 2 Nc + 1) block and the per-step coefficients
      broadcast without transposes; one copy at the end gives the (N, 5, 2 Nc + 1) layout.
    * All arrays are buffers allocated once.

    (The u and r columns are propagated by one matrix product each, over all the columns as
    in the plain formulation: BLAS may round a product differently when the same column sits
    at another position of a narrower matrix, so the layout is kept.)

    Every entry is formed by the same floating-point operations in the same order as the plain
    per-row recursion (``a - b c`` as ``a + (-b) c``, and the skipped terms are exact zeros),
    so the results equal those of the straightforward implementation to the bit, bar the sign
    of some zeros.

    Parameters
    ----------
    n : int
        Prediction horizon N.
    masks : tuple of ndarray, each shape (N, 2 Nc)
        The (scaled) decision columns driving the surge force (even columns only) and the yaw
        moment (odd columns only) at each step.
    p : ModelParams
        Model.
    """

    def __init__(self, n: int, masks: tuple[NDArray, NDArray], p: ModelParams,
                 tail: int = 0) -> None:
        mu, mr = (np.asarray(m_, dtype=float) for m_ in masks)
        nz2 = mu.shape[1]
        if (mu.shape != (n, nz2) or mr.shape != (n, nz2) or nz2 % 2
                or np.any(mu[:, 1::2]) or np.any(mr[:, 0::2])):
            raise ValueError("masks must be (N, 2 Nc), surge on even and yaw on odd columns")
        self.n, self.p, self.T = n, p, p.T
        C = nz2 + 1
        self._nz2 = nz2
        self._mu = np.ascontiguousarray(mu[:, 0::2])  # (N, Nc)
        self._mr = np.ascontiguousarray(mr[:, 1::2])
        # row 0 surge (alpha, from u), row 1 yaw (beta, from r)
        self._rate_slope = np.array([[2.0 * p.b3_eff / p.b1], [2.0 * p.a3_eff / p.a1]])
        self._rate_const = np.array([[p.b2 / p.b1], [p.a2 / p.a1]])
        self._c1 = np.array([[p.b1], [p.a1]])
        self._c2 = np.array([[p.b2], [p.a2]])
        self._c3 = np.array([[p.b3_eff], [p.a3_eff]])
        self._sign = np.array([[-1.0], [1.0]])
        # Inputs: the nominal states xbar_0..xbar_N (the step writes them here; run() uses
        # xbar_0..xbar_{N-1}), the nominal inputs and the free response's input offset. Every
        # view used per step is made here once.
        self.xbar = np.zeros((n + 1, 5))
        self.tau = np.zeros((n, 2))
        self.off = np.zeros((n, 2))
        lin = self.xbar[:n]
        self._linT, self._lin1T = lin.T, self.xbar[1:n].T
        self._ur, self._th, self._u, self._r = lin[:, 3:5].T, lin[:, 2], lin[:, 3], lin[:, 4]
        self._tauT, self._offT = self.tau.T, self.off.T[:, None, :]
        # (2, N) rows: surge, yaw
        self._aur, self._lam, self._mz, self._absz = (np.empty((2, n)) for _ in range(4))
        self._small = np.empty((2, n), dtype=bool)
        self._phi0, self._phi3 = np.empty((2, n)), np.empty((2, n))
        # ZOH input gains before the division by b1 (Fu) and a1 (Fr), (input, state, step),
        # with two spare rows: phi_1 (pa1, pb1) and phi_2 (pa2, pb2) are computed straight
        # into their places (pa1 = G[Fu, u], pb1 = G[Fr, r], pb2 = G[Fr, theta]); the
        # structural zeros stay zero
        gx = np.zeros((12, n))
        self._G = gx[:10].reshape(2, 5, n)
        self._phi1 = gx[3::6]  # rows 3, 9
        self._phi2 = gx[11:6:-4]  # rows 11 (spare, pa2), 7
        self._G00, self._G10 = self._G[0, 0:2], self._G[1, 0:2]
        self._B = np.empty((2, 5, n))
        self._B1_thr = self._B[1, 2::2, :, None]
        self._B0_u = self._B[0, 3, :, None]
        self._B0_xy, self._B1_xy = self._B[0, 0:2, :, None], self._B[1, 0:2, :, None]
        self._BO = np.empty((2, 5, n))
        self._fi = np.empty((5, n))
        self._cs, self._pu, self._qu = np.empty((2, n)), np.empty((2, n)), np.empty((2, n))
        self._pu_rev = self._pu[::-1]
        self._g = np.empty((2, n))
        # the nonlinear successor's terms: ((A + Bc r) + G_u gu) + G_r gr
        self._A, self._Bc = np.zeros((5, n)), np.zeros((5, n))
        self._t, self._GG = np.empty((5, n)), np.empty((2, 5, n))
        self._nxt = np.empty((5, n))
        self._defect = np.zeros((5, n))  # the last node's defect stays zero
        # states, state-major: S[s, k] = X_k row s (k = 0..N); the free column of S[:, 0]
        # holds the initial deviation, all else of S[:, 0] is zero
        S = self._S = np.zeros((5, n + 1, C))
        # injections Bd_k (mask, offset and defect) of theta, u, r; the other input's
        # columns stay zero
        J = self._J = np.zeros((3, n, C))
        self._J_thr_in, self._J_u_in = J[0::2, :, 1:nz2:2], J[1, :, 0:nz2:2]
        # x and y: the three propagated terms and the injection side by side, summed in one
        # reduction in the plain formula's order ((a2 theta + a3 u) + a4 r) + injection
        self._xys = np.zeros((2, 4, n, C))
        self._xys_prod = self._xys[:, 0:3]
        self._xy_inj = self._xys[:, 3]
        self._xy_inj_even = self._xy_inj[:, :, 0:nz2:2]
        self._xy_inj_odd = self._xy_inj[:, :, 1:nz2:2]
        self._co = np.empty((2, 3, n))
        self._co_b = self._co[:, :, :, None]
        self._S_thur_cur = S[None, 2:5, :-1]
        self._E, self._invE = np.empty((2, n)), np.empty((2, n))
        self._K = np.zeros((2, n, n))  # the upper triangle stays zero
        self._tril = np.tri(n, dtype=bool)
        self._th_inc = np.empty((n, C))
        self._xy_inc = np.empty((2, n, C))
        # the result (N, 5, C), followed by ``tail`` spare entries for the caller (the MPC
        # keeps the constraint matrix's constant entries there, to gather A's CSC data from
        # one array)
        self._flat = np.zeros(n * 5 * C + tail)
        self._TW = self._flat[: n * 5 * C].reshape(n, 5, C)
        self._S_next_T = S[:, 1:].transpose(1, 0, 2)

    def run(self, lin_pts: NDArray, tau_nom: NDArray, off: NDArray, dx0: NDArray,
            with_next: bool) -> tuple[NDArray, NDArray | None]:
        """Discretize about ``lin_pts`` (N, 5) and condense.

        Parameters
        ----------
        lin_pts : ndarray, shape (N, 5)
            Linearization points (the nominal states ``xbar_0..xbar_{N-1}``).
        tau_nom : ndarray, shape (N, 2)
            Nominal inputs (for the nonlinear successors).
        off : ndarray, shape (N, 2)
            Input offset of the free response (``tau_{-1} - taubar_k`` or ``-taubar_k``).
        dx0 : ndarray, shape (5,)
            Initial deviation from ``lin_pts[0]``.
        with_next : bool
            Also form the nonlinear exponential-Euler successors and the shooting defects.

        Returns
        -------
        TW : ndarray, shape (N, 5, 2 Nc + 1)
            Prediction sensitivities with the free response as last column. A buffer that
            the next call overwrites.
        nxt : ndarray, shape (N, 5), or None
            The successors (only when ``with_next``; also a view of a buffer).
        """
        self.xbar[: self.n] = lin_pts
        self.tau[:] = tau_nom
        self.off[:] = off
        return self.run_buffers(dx0, with_next)

    def run_buffers(self, dx0: NDArray, with_next: bool) -> tuple[NDArray, NDArray | None]:
        """:meth:`run` on the inputs already in ``xbar``, ``tau`` and ``off``."""
        T = self.T
        S, G, B = self._S, self._G, self._B
        ur, lam, mz = self._ur, self._lam, self._mz
        aur = np.abs(ur, out=self._aur)
        np.multiply(aur, self._rate_slope, out=lam)
        lam += self._rate_const
        # phi_0..phi_3 of both rates, the formulas of phi_functions in place
        np.multiply(lam, -T, out=mz)  # -lam T, exactly the negation of lam T
        e_, p1, p2, p3 = self._phi0, self._phi1, self._phi2, self._phi3
        np.exp(mz, out=e_)
        np.abs(mz, out=self._absz)
        if np.less(self._absz, _SMALL_Z, out=self._small).any():
            # near-zero rate somewhere: the series branch (rare)
            for dst, src in zip((e_, p1, p2, p3), phi_functions(lam, T), strict=True):
                dst[...] = src
        else:
            np.expm1(mz, out=p1)
            p1 /= lam
            np.negative(p1, out=p1)
            np.subtract(T, p1, out=p2)
            p2 /= lam
            np.subtract(0.5 * T * T, p2, out=p3)
            p3 /= lam
        pa1, pb1 = p1
        cs, pu, qu = self._cs, self._pu, self._qu
        np.cos(self._th, out=cs[0])
        np.sin(self._th, out=cs[1])
        np.multiply(cs, self._u, out=pu)  # (u cos th, u sin th)
        np.multiply(self._pu_rev, self._sign, out=qu)  # (-u sin th, u cos th): d/dtheta
        # Bd = G / (b1, a1): Fu column rows 0, 1, 3; Fr column rows 0, 1, 2, 4
        np.multiply(cs, p2[0], out=self._G00)
        np.multiply(qu, p3[1], out=self._G10)
        np.divide(G, self._c1[:, :, None], out=B)
        # free response's input: Bd (tau_{-1} - taubar) (+ the defect below)
        BO, fi = self._BO, self._fi
        np.multiply(B, self._offT, out=BO)
        np.add(BO[0], BO[1], out=fi)
        nxt = None
        if with_next:
            g = self._g
            np.multiply(aur, self._c3, out=g)
            g += self._c2
            g *= ur
            np.subtract(self._tauT, g, out=g)
            g /= self._c1  # (gu, gr): the input-driven accelerations
            # successor xbar + ((A + Bc r) + G_u gu) + G_r gr, term by term in the order of
            # the plain formulas (x: T u c - u s hT2 r + c pa2 gu - u s pb3 gr, ...)
            A, Bc, t, GG = self._A, self._Bc, self._t, self._GG
            np.multiply(pu, T, out=A[0:2])
            np.multiply(self._r, T, out=A[2])
            np.multiply(qu, 0.5 * T * T, out=Bc[0:2])
            np.multiply(Bc, self._r, out=t)
            t += A
            np.multiply(G, g[:, None, :], out=GG)
            t += GG[0]
            t += GG[1]
            nxt = self._nxt
            np.add(self._linT, t, out=nxt)
            # defects of the shooting nodes: F(xbar_k) - xbar_{k+1}; the last node's
            # successor is its own nonlinear step, so its defect is zero
            np.subtract(nxt[:, :-1], self._lin1T, out=self._defect[:, :-1])
            fi += self._defect
        # injections: Fu columns even, Fr columns odd, the free response last
        J = self._J
        J[:, :, -1] = fi[2:5]
        np.multiply(self._B1_thr, self._mr, out=self._J_thr_in)  # theta, r
        np.multiply(self._B0_u, self._mu, out=self._J_u_in)  # u
        xy_inj = self._xy_inj
        xy_inj[:, :, -1] = fi[0:2]
        np.multiply(self._B0_xy, self._mu, out=self._xy_inj_even)
        np.multiply(self._B1_xy, self._mr, out=self._xy_inj_odd)
        S[:, 0, -1] = dx0
        # u and r are first-order: K[k, i] = prod_{m=i+1..k} a_m = E_k / E_i with
        # E_k = prod_{m<=k} a_m; over 25 steps E stays within about 1e-32 .. 1e7 (yaw decays
        # by 0.054 per step), far inside float64. Both as one batched product.
        E, invE = self._E, self._invE
        np.multiply.accumulate(e_, axis=1, out=E)
        np.divide(1.0, E, out=invE)
        np.multiply(E[:, :, None], invE[:, None, :], out=self._K, where=self._tril)
        np.matmul(self._K, J[1:3], out=S[3:5, 1:])
        x0u, x0r = float(dx0[3]), float(dx0[4])
        if x0u != 0.0:
            S[3, 1:, -1] += E[0] * x0u
        if x0r != 0.0:
            S[4, 1:, -1] += E[1] * x0r
        # theta integrates r
        thi = self._th_inc
        np.multiply(pb1[:, None], S[4, :-1], out=thi)
        thi += J[0]
        np.add.accumulate(thi, axis=0, out=S[2, 1:])
        if dx0[2] != 0.0:
            S[2, 1:, -1] += dx0[2]
        # x and y integrate ((a2 theta + a3 u) + a4 r) + injection
        co = self._co
        np.multiply(qu, T, out=co[:, 0])
        np.multiply(cs, pa1, out=co[:, 1])
        np.multiply(qu, p2[1], out=co[:, 2])
        np.multiply(self._co_b, self._S_thur_cur, out=self._xys_prod)
        xyi = np.add.reduce(self._xys, axis=1, out=self._xy_inc)
        np.add.accumulate(xyi, axis=1, out=S[0:2, 1:])
        if dx0[0] != 0.0 or dx0[1] != 0.0:
            S[0:2, 1:, -1] += dx0[0:2, None]
        TW = self._TW
        np.copyto(TW, self._S_next_T)
        return TW, (None if nxt is None else nxt.T)


def _zoh_condense(lin_pts: NDArray, tau_nom: NDArray, off: NDArray, dx0: NDArray,
                  masks: tuple[NDArray, NDArray], p: ModelParams, with_next: bool
                  ) -> tuple[NDArray, NDArray | None]:
    """One-off :class:`_ZohCondenser` run, returning fresh arrays: ``TW`` (N, 5, 2 Nc + 1),
    the prediction sensitivities with the free response as last column, and (when
    ``with_next``) the nonlinear exponential-Euler successors of the nominal points (N, 5)."""
    TW, nxt = _ZohCondenser(lin_pts.shape[0], masks, p).run(lin_pts, tau_nom, off, dx0,
                                                            with_next)
    return TW.copy(), (None if nxt is None else nxt.copy())


class LtvMpc:
    """Linear-time-varying MPC on the BSR model with OSQP (improved or traditional).

    Parameters
    ----------
    model : ModelParams
        Prediction model and limits.
    settings : MpcSettings
        Tuning.
    incremental : bool
        True for the improved MPC (increments as decision variables, increment limits),
        False for the traditional MPC.
    """

    def __init__(self, model: ModelParams, settings: MpcSettings | None = None,
                 incremental: bool = True) -> None:
        self.p = model
        self.s = settings or MpcSettings()
        self.incremental = incremental
        s = self.s
        self.N, self.M = s.np, s.nc
        self.nz = 2 * self.M + 1
        self._tau_max = np.array(model.tau_max)
        self._dtau_max = np.array(model.dtau_max)
        self._lims = [float(v) for v in self._tau_max]
        self._dlims = [float(v) for v in self._dtau_max]
        self._qdiag = np.tile(np.array(s.q), self.N)
        self._tm_tile = np.tile(self._tau_max, self.M)
        # which decision pairs j drive the input at step k: all j <= min(k, Nc-1) for
        # increments, only j = min(k, Nc-1) for absolute inputs
        kk = np.minimum(np.arange(self.N), self.M - 1)[:, None]
        jj = np.arange(self.M)[None, :]
        self._input_mask = ((jj <= kk) if incremental else (jj == kk)).astype(float)
        mu = np.zeros((self.N, 2 * self.M))
        mr = np.zeros((self.N, 2 * self.M))
        mu[:, 0::2] = self._input_mask
        mr[:, 1::2] = self._input_mask
        # decision variables are scaled to about [-1, 1]: z = D zhat; the fused ZOH path
        # takes the scaling in its input masks (the Euler path scales Theta afterwards)
        self._dvec = np.tile(self._dtau_max if incremental else self._tau_max, self.M)
        self._masks = (mu * self._dvec, mr * self._dvec)
        self._rdiag = np.tile(np.array(s.r), self.M) * self._dvec**2
        self._build_structure()
        self.reset()

    # ------------------------------------------------------------------ setup
    def _build_structure(self) -> None:
        N, M, nz = self.N, self.M, self.nz
        rows: list[NDArray] = []
        # (a) box on the decision inputs: increments (improved) or inputs (traditional)
        rows.append(np.hstack([np.eye(2 * M), np.zeros((2 * M, 1))]))
        # (b) input box through the cumulative sum (improved only)
        S = np.kron(np.tril(np.ones((M, M))), np.eye(2)) * self._dvec[None, :]
        self._S = S
        if self.incremental:
            rows.append(np.hstack([S, np.zeros((2 * M, 1))]))
        self._n_fixed = sum(r.shape[0] for r in rows)
        # (c) speed cap: two one-sided rows per constrained step; (d) walls: four rows per
        # constrained step (every constraint_stride-th step and the last). The predicted
        # state k+1 depends on the decision pairs j <= min(k, Nc-1) only (causality), which
        # fixes the sparsity pattern.
        ks = np.arange(N)
        stride = self.s.constraint_stride
        wk = np.unique(np.concatenate([ks[stride - 1:: stride],
                                       [N - 1]]))
        self._wall_k = wk if self.s.pool_walls else np.zeros(0, dtype=int)
        self._cap_k = wk
        nc_ = wk.size
        soft_k = np.concatenate([wk, wk] + [self._wall_k] * 4)
        n_soft = soft_k.size
        ncols = 2 * (np.minimum(soft_k, M - 1) + 1)
        pattern_soft = np.zeros((n_soft, nz), dtype=bool)
        for i, nc in enumerate(ncols):
            pattern_soft[i, :nc] = True
        pattern_soft[:, -1] = True
        # (e) eps >= 0
        eps_row = np.zeros((1, nz), dtype=bool)
        eps_row[0, -1] = True
        fixed = np.vstack(rows)
        self._fixed = fixed
        self._n_soft = n_soft
        pattern = np.vstack([fixed != 0, pattern_soft, eps_row])
        self._m = pattern.shape[0]
        self._A_mask = pattern
        # CSC data order = column-major walk over the pattern
        self._A_idx = np.nonzero(pattern.T)
        Pmask = np.triu(np.ones((nz, nz), dtype=bool))
        self._P_idx = np.nonzero(Pmask.T)
        # flat (row-major) positions of the CSC data in the dense matrix
        self._A_flat = self._A_idx[1] * nz + self._A_idx[0]
        self._Adense = np.zeros((self._m, nz))
        self._Adense[: fixed.shape[0]] = fixed
        self._Adense[-1, -1] = 1.0
        # soft rows' slack column coefficients
        su, sw = self.s.slack_speed_scale, self.s.slack_wall_scale
        nw = self._wall_k.size
        eps_col = [-su] * nc_ + [su] * nc_ + [-sw] * nw + [sw] * nw + [-sw] * nw + [sw] * nw
        self._eps_col = np.array(eps_col)
        r0, r1 = fixed.shape[0], fixed.shape[0] + n_soft
        self._soft = slice(r0, r1)
        self._Adense[self._soft, -1] = self._eps_col
        self._build_step_buffers(soft_k, nc_, nw, r0, r1)
        # placeholder matrices with the full pattern (values set on the first update)
        A0 = sp.csc_matrix(self._A_mask.astype(float))
        if A0.nnz != self._A_idx[0].size:  # pragma: no cover - construction invariant
            raise RuntimeError("constraint sparsity pattern mismatch")
        P0 = sp.csc_matrix(np.triu(np.ones((nz, nz))))
        self._solver = osqp.OSQP()
        settings: dict[str, Any] = dict(
            verbose=False, warm_starting=True, polishing=self.s.polish,
            max_iter=self.s.max_iter, eps_abs=self.s.eps_abs, eps_rel=self.s.eps_rel,
            check_termination=5, adaptive_rho=self.s.adaptive_rho, rho=self.s.osqp_rho,
            scaling=self.s.osqp_scaling,
        )
        if self.s.time_limit_s > 0:
            settings["time_limit"] = self.s.time_limit_s
        inf = np.full(self._m, np.inf)
        self._solver.setup(P=P0, q=np.zeros(nz), A=A0, l=-inf, u=inf, **settings)

    def _build_step_buffers(self, soft_k: NDArray, nc_: int, nw: int, r0: int, r1: int
                            ) -> None:
        """Buffers and index arrays of the per-step QP data (see :meth:`step`).

        The QP data (``q``, ``l``, ``u`` and the CSC values ``Px``, ``Ax``) live in arrays
        allocated here; each step overwrites only the entries that change, in place. OSQP
        copies them on ``update``, and nothing handed back to the caller aliases them.
        """
        N, M, nz = self.N, self.M, self.nz
        nz2 = 2 * M
        C = nz2 + 1
        # A's CSC data is gathered in one take from the condenser's result TW followed by A's
        # constant entries (fixed rows, slack column)
        ac, ar = self._A_idx
        var = (ar >= r0) & (ar < r1) & (ac < nz2)
        n_tw = N * 5 * C
        a_const = self._Adense.reshape(-1).take(self._A_flat)
        self._cond = _ZohCondenser(N, self._masks, self.p, tail=a_const.size)
        self._cond._flat[n_tw:] = a_const
        soft_s = np.concatenate([np.full(2 * nc_, 3), np.full(2 * nw, 0), np.full(2 * nw, 1)])
        i_soft = ar[var] - r0
        self._A_src = n_tw + np.arange(a_const.size)
        self._A_src[var] = soft_k[i_soft] * (5 * C) + soft_s[i_soft] * C + ac[var]
        self._Ax = np.empty(a_const.size)
        TW = self._cond._TW
        self._Tf = TW[:, :, :nz2].reshape(5 * N, nz2)  # a view
        if not np.shares_memory(self._Tf, TW):  # pragma: no cover - numpy invariant
            raise RuntimeError("Theta view of the condenser's result is a copy")
        self._w = TW[:, :, -1]
        self._zeros5 = np.zeros(5)
        self._dvec2 = self._dvec.reshape(M, 2)
        # the shifted previous plan, its last input held
        self._nom_idx = np.minimum(np.arange(1, N + 1), N - 1)
        # OSQP minimizes 1/2 z'Pz + q'z: the factor 2 of P = 2 H and q = 2 g is folded into
        # the weights (scaling by 2 is exact, so P and q are the same to the bit)
        self._qdiag2 = 2.0 * self._qdiag
        self._rdiag2 = 2.0 * self._rdiag
        # P's CSC data (upper triangle, column by column): the first entries are H's upper
        # triangle, then the slack column (zeros and 2 rho)
        pc, pr = self._P_idx
        n_h = int(np.count_nonzero(pc < nz2))
        self._H_take = pr[:n_h] * nz2 + pc[:n_h]
        self._Px = np.zeros(pc.size)
        self._Px[-1] = 2.0 * self.s.rho
        self._Px_head = self._Px[:n_h]
        self._q = np.zeros(nz)
        self._q_head = self._q[:nz2]
        self._QT = np.empty((5 * N, nz2))
        self._QT_T = self._QT.T
        self._H = np.empty((nz2, nz2))
        self._H_diag = self._H.reshape(-1)[:: nz2 + 1]
        self._free = np.empty((N, 5))
        self._free_flat = self._free.reshape(-1)
        self._err = np.empty(5 * N)
        self._err2 = self._err.reshape(N, 5)
        self._fs = np.empty(r1 - r0)
        # bounds: constant entries set here; the soft rows are constant - free response
        lo, hi = np.empty(self._m), np.empty(self._m)
        lo[:nz2], hi[:nz2] = -1.0, 1.0
        lo[-1], hi[-1] = 0.0, np.inf
        self._lo, self._hi = lo, hi
        if self.incremental:  # the input box through the cumulative sum
            self._lo_in = lo[nz2:2 * nz2].reshape(M, 2)
            self._hi_in = hi[nz2:2 * nz2].reshape(M, 2)
        self._tm2 = self._tm_tile.reshape(M, 2)
        self._neg_tm2 = -self._tm2
        cap, inf = self.s.u_cap, np.inf
        lo_c = [-inf] * nc_ + [-cap] * nc_
        hi_c = [cap] * nc_ + [inf] * nc_
        if self.s.pool_walls:
            m_ = self.s.wall_margin
            for lo_b, hi_b in ((m_, self.s.pool_length - m_), (m_, self.s.pool_width - m_)):
                lo_c += [-inf] * nw + [lo_b] * nw
                hi_c += [hi_b] * nw + [inf] * nw
        self._lo_soft_c, self._hi_soft_c = np.array(lo_c), np.array(hi_c)
        # only the finite bounds depend on the free response (an infinite one stays infinite
        # even for a non-finite prediction)
        self._lo_var, self._hi_var = np.isfinite(lo_c), np.isfinite(hi_c)
        lo[r0:r1], hi[r0:r1] = lo_c, hi_c
        self._lo_soft, self._hi_soft = lo[r0:r1], hi[r0:r1]
        self._soft_free = soft_k * 5 + soft_s
        # warm start: the solution and the input boxes' duals shifted by one decision pair
        self._zs_idx = np.r_[2:nz2, nz2 - 2:nz2, nz2]
        ys_idx = np.arange(self._m)
        ys_zero = []
        for b in ((0, nz2) if self.incremental else (0,)):
            ys_idx[b: b + nz2 - 2] = np.arange(b + 2, b + nz2)
            ys_zero += [b + nz2 - 2, b + nz2 - 1]
        self._ys_idx, self._ys_zero = ys_idx, np.array(ys_zero)

    def reset(self, tau_prev: ArrayLike | None = None) -> None:
        """Forget the plan; the previous input becomes ``tau_prev`` (default zero)."""
        self.tau_prev = np.zeros(2) if tau_prev is None else self._project(np.asarray(
            tau_prev, dtype=float), None)
        self.plan = np.tile(self.tau_prev, (self.N, 1))  # inputs tau_0..tau_{Np-1}
        self._z_prev: NDArray | None = None
        self._y_prev: NDArray | None = None
        self._fallback_count = 0
        self._pred_prev: NDArray | None = None

    # ------------------------------------------------------------------ helpers
    def _project(self, tau: NDArray, prev: NDArray | None) -> NDArray:
        """Project onto the exact limits (and the increment limits around ``prev``)."""
        vals = tau.tolist()
        prevs = prev.tolist() if prev is not None and self.incremental else None
        for i in range(2):
            lim = self._lims[i]
            v = min(max(vals[i], -lim), lim)
            if prevs is not None:
                d = self._dlims[i]
                v = min(max(v, prevs[i] - d), prevs[i] + d)
                v = min(max(v, -lim), lim)
            vals[i] = v
        return np.array(vals)

    def _project_floats(self, v0: float, v1: float, prev: list[float]) -> tuple[float, float]:
        """:meth:`_project` of ``(v0, v1)`` around ``prev``, unrolled, in plain floats."""
        l0, l1 = self._lims
        v0 = min(max(v0, -l0), l0)
        v1 = min(max(v1, -l1), l1)
        if self.incremental:
            d0, d1 = self._dlims
            p0, p1 = prev
            v0 = min(max(min(max(v0, p0 - d0), p0 + d0), -l0), l0)
            v1 = min(max(min(max(v1, p1 - d1), p1 + d1), -l1), l1)
        return v0, v1

    def _rollout(self, x0: NDArray, taus: NDArray) -> NDArray:
        """Nonlinear nominal rollout by exponential Euler (exact for the linear part)."""
        p, T = self.p, self.p.T
        b3, a3 = p.b3_eff, p.a3_eff
        X, Y, th, u, r = (float(v) for v in x0)
        u_lim = min(self.p.envelope().u_valid, 10.0)
        out = np.empty((self.N + 1, 5))
        out[0] = x0
        for k in range(self.N):
            fu, fr = taus[k, 0], taus[k, 1]
            alpha = (p.b2 + 2.0 * b3 * abs(u)) / p.b1
            beta = (p.a2 + 2.0 * a3 * abs(r)) / p.a1
            _, pa1, pa2, _ = _phi(alpha, T)
            _, pb1, pb2, pb3 = _phi(beta, T)
            gu = (fu - (p.b2 * u + b3 * u * abs(u))) / p.b1
            gr = (fr - (p.a2 * r + a3 * r * abs(r))) / p.a1
            c, s_ = math.cos(th), math.sin(th)
            X += T * u * c - u * s_ * (0.5 * T * T * r + pb3 * gr) + c * pa2 * gu
            Y += T * u * s_ + u * c * (0.5 * T * T * r + pb3 * gr) + s_ * pa2 * gu
            th += T * r + pb2 * gr
            u = min(max(u + pa1 * gu, -u_lim), u_lim)
            r += pb1 * gr
            out[k + 1] = (X, Y, th, u, r)
        return out

    # ------------------------------------------------------------------ step
    def step(self, t: float, x: ArrayLike, reference: Trajectory) -> tuple[NDArray, StepInfo]:
        """One control step.

        Parameters
        ----------
        t : float
            Time since the reference started [s].
        x : array_like, shape (5,)
            Current state ``[x, y, theta, u, r]``.
        reference : Trajectory
            The reference.

        Returns
        -------
        tau : ndarray, shape (2,)
            ``[Fu, Fr]`` to apply now [N, N*m]; finite and within the limits.
        info : StepInfo
        """
        t_start = time.perf_counter()
        x = np.asarray(x, dtype=float)
        if x.shape != (5,) or not math.isfinite(float(x.sum()) + t):
            return self._fallback("invalid_state", t_start, 0, 0.0)
        p, N, M = self.p, self.N, self.M
        xd, taud = reference.sample_grid(t, N + 1, p.T, p)
        x = x.copy()
        th_d = float(xd[0, 2])
        x[2] = th_d + wrap_angle(float(x[2]) - th_d)
        # nominal trajectory, written into the condenser's input buffers (xbar, tau_nom and
        # off are read within this step only; pred and free are new arrays)
        cond = self._cond
        xbar, tau_nom, off = cond.xbar, cond.tau, cond.off
        lin = self.s.linearization
        if lin != "reference":
            np.take(self.plan, self._nom_idx, axis=0, out=tau_nom)
        if lin == "rollout":
            xbar[...] = self._rollout(x, tau_nom)
            dx0 = self._zeros5
        elif lin == "shooting":
            pp = self._pred_prev
            if pp is None:
                xbar[...] = self._rollout(x, tau_nom)
            else:
                xbar[0] = x
                xbar[1:N] = pp[1:]
                turns = round((float(x[2]) - float(pp[0, 2])) / (2 * math.pi))
                if turns:
                    xbar[1:N, 2] += 2 * math.pi * turns
            dx0 = self._zeros5
        else:
            tau_nom[...] = taud[:N]
            xbar[...] = xd
            dx0 = x - xd[0]
        lin_pts = xbar[:N]
        nz2 = 2 * M
        if self.incremental:
            np.subtract(self.tau_prev, tau_nom, out=off)
        else:
            np.negative(tau_nom, out=off)
        shoot = lin == "shooting" and self._pred_prev is not None
        if self.s.discretization == "zoh":
            # TW is the condenser's buffer, overwritten next step; nothing below keeps a view
            TW, nxt = cond.run_buffers(dx0, shoot)
            if shoot:
                xbar[N] = nxt[-1]
        else:  # the paper's forward Euler, for comparison (general matrices, a loop)
            AB = [discretize_euler(xi, p) for xi in lin_pts]
            Ad = np.array([a for a, _ in AB])
            Bd = np.array([b for _, b in AB])
            drive = np.einsum("kij,kj->ki", Bd, off)
            if shoot:
                _, _, G = discretize_zoh(lin_pts, p)
                nxt = exp_euler_step(lin_pts, tau_nom, G, p)
                xbar[N] = nxt[-1]
                drive += nxt - xbar[1:]
            # condensing: dx_k = Theta_k z + w_k, k = 1..N; w is carried as one more column
            V = np.empty((N, 5, nz2 + 1))
            V[:, :, :nz2] = (Bd[:, :, None, :] * self._input_mask[:, None, :, None]).reshape(
                N, 5, nz2)
            V[:, :, -1] = drive
            X0 = np.zeros((5, nz2 + 1))
            X0[:, -1] = dx0
            TW_ = _propagate_loop(Ad, V, X0)
            TW_[:, :, :nz2] *= self._dvec
            TW = cond._TW
            TW[...] = TW_
        Tf, w = self._Tf, self._w  # views of TW: Theta as (5 N, 2 Nc) and the free response
        free = np.add(xbar[1:], w, out=self._free)
        err = self._err
        np.subtract(free, xd[1:], out=self._err2)
        # cost: P = 2 (Tf' Q Tf + R), q = 2 Tf' Q err, with the 2 in the weights (exact)
        QT = np.multiply(self._qdiag2[:, None], Tf, out=self._QT)
        H = np.matmul(Tf.T, QT, out=self._H)
        self._H_diag += self._rdiag2
        np.take(H, self._H_take, out=self._Px_head)
        np.matmul(self._QT_T, err, out=self._q_head)
        if not self.incremental:
            self._q_head -= self._rdiag2 * taud[:M].reshape(-1) / self._dvec
        # constraints: the input box through the cumulative sum and the soft rows' bounds
        # (constant - free response; -inf - f stays -inf), and the soft rows' Theta entries
        lo, hi = self._lo, self._hi
        if self.incremental:
            np.subtract(self._neg_tm2, self.tau_prev, out=self._lo_in)
            np.subtract(self._tm2, self.tau_prev, out=self._hi_in)
        fs = np.take(self._free_flat, self._soft_free, out=self._fs)
        np.subtract(self._lo_soft_c, fs, out=self._lo_soft, where=self._lo_var)
        np.subtract(self._hi_soft_c, fs, out=self._hi_soft, where=self._hi_var)
        Ax = np.take(cond._flat, self._A_src, out=self._Ax)
        t_qp = time.perf_counter()
        solver = self._solver
        solver.update(q=self._q, l=lo, u=hi, Px=self._Px, Ax=Ax)
        if self._z_prev is not None:
            if self._y_prev is not None:
                solver.warm_start(x=self._z_prev, y=self._y_prev)
            else:
                solver.warm_start(x=self._z_prev)
        if self.s.polish:
            with _QuietStdout():
                res = solver.solve(raise_error=False)
        else:
            res = solver.solve(raise_error=False)
        qp_s = time.perf_counter() - t_qp
        status = res.info.status
        if status != "solved" or res.x is None or not math.isfinite(float(res.x.sum())):
            self._z_prev = None
            self._y_prev = None
            return self._fallback(status, t_start, int(res.info.iter), qp_s)
        z = res.x
        # shift the solution for the next warm start
        zs = z.take(self._zs_idx)
        if self.incremental:
            zs[nz2 - 2: nz2] = 0.0
        # and the duals of the two input boxes, which are indexed by the decision pair too
        # (this warm start halved the worst iteration counts; the state rows sit on a strided
        # grid, where a one-step shift has no counterpart, and keep their duals)
        ys = res.y.take(self._ys_idx)
        ys[self._ys_zero] = 0.0
        self._z_prev, self._y_prev = zs, ys
        plan = np.empty((N, 2))  # a new array: the plan is kept by the caller too
        taus = plan[:M]
        np.multiply(z[:nz2].reshape(M, 2), self._dvec2, out=taus)
        if self.incremental:
            np.add.accumulate(taus, axis=0, out=taus)
            taus += self.tau_prev
        plan[M:] = plan[M - 1]
        # projection onto the exact limits, in plain floats (as _project)
        r0_, r1_ = plan[0].tolist()
        v0, v1 = self._project_floats(r0_, r1_, self.tau_prev.tolist())
        clipped = max(abs(v0 - r0_), abs(v1 - r1_)) > 1e-12
        tau = np.array((v0, v1))
        plan[0] = tau
        pred = np.add(xbar[1:], (Tf @ z[:nz2]).reshape(N, 5))
        pred += w
        self.plan = plan
        self.tau_prev = tau
        self._pred_prev = pred
        self._fallback_count = 0
        info = StepInfo(status=status, applied="solution", iterations=int(res.info.iter),
                        slack=float(max(z[-1], 0.0)),
                        compute_s=time.perf_counter() - t_start, qp_s=qp_s,
                        predicted=pred, clipped=clipped)
        return tau, info

    def _fallback(self, status: str, t_start: float, iters: int, qp_s: float
                  ) -> tuple[NDArray, StepInfo]:
        """Never apply a failed solve: shifted previous plan, then a ramp to zero thrust."""
        if self._fallback_count < self.s.fallback_steps and status != "invalid_state":
            self.plan = np.vstack([self.plan[1:], self.plan[-1:]])
            tau = self._project(self.plan[0], self.tau_prev)
            applied = "fallback_plan"
        else:
            target = np.zeros(2)
            tau = self._project(target, self.tau_prev)
            self.plan = np.tile(tau, (self.N, 1))
            applied = "fallback_neutral"
        self._pred_prev = None
        self._fallback_count += 1
        self.tau_prev = tau
        return tau, StepInfo(status=status, applied=applied, iterations=iters,
                             compute_s=time.perf_counter() - t_start, qp_s=qp_s)


def improved_mpc(model: ModelParams, settings: MpcSettings | None = None) -> LtvMpc:
    """The paper's improved MPC (incremental input, increment limits, slack)."""
    return LtvMpc(model, settings, incremental=True)


def traditional_mpc(model: ModelParams, settings: MpcSettings | None = None) -> LtvMpc:
    """The paper's traditional MPC (inputs as decision variables, no increment limits)."""
    return LtvMpc(model, settings, incremental=False)
