"""Linearization of Eq. (12) and its discretizations.

Continuous Jacobians (Appendix A, with the quadratic drag differentiated properly)::

    A_c = [[0, 0, -u sin(th), cos(th), 0     ],
           [0, 0,  u cos(th), sin(th), 0     ],
           [0, 0,  0,         0,       1     ],
           [0, 0,  0,        -alpha,   0     ],
           [0, 0,  0,         0,      -beta  ]]
    B_c = [[0, 0], [0, 0], [0, 0], [1/b1, 0], [0, 1/a1]]

with ``alpha = (b2 + 2 b3_eff |u|)/b1`` and ``beta = (a2 + 2 a3_eff |r|)/a1`` [1/s].
(The paper's ``A22 = M^-1 D`` omits the factor 2 of d(u|u|)/du and the minus sign.)

Exact zero-order hold: ``A_d = exp(A_c T)`` and ``B_d = int_0^T exp(A_c s) ds B_c``. Because
A_c is triangular with eigenvalues (0, 0, 0, -alpha, -beta), both have a closed form in the
functions ``phi_n(lam) = int_0^T phi_{n-1}``, ``phi_0 = exp(-lam s)``, evaluated here for many
linearization points at once. The paper's forward Euler ``A = I + T A_c``, ``B = T B_c`` is kept
for comparison: at T = 0.05 s its yaw-rate pole ``1 - T a2/a1 = -1.92`` is outside the unit
circle, so it is unstable, while ZOH's ``exp(-T a2/a1) = 0.054`` is not.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike, NDArray

from .params import ModelParams

__all__ = [
    "continuous_jacobians",
    "decay_rates",
    "discretize_euler",
    "discretize_zoh",
    "discretize_zoh_expm",
    "exp_euler_step",
    "phi_functions",
]


def decay_rates(u: ArrayLike, r: ArrayLike, p: ModelParams) -> tuple[NDArray, NDArray]:
    """Linearized surge and yaw decay rates ``alpha(u)``, ``beta(r)`` [1/s]."""
    u = np.asarray(u, dtype=float)
    r = np.asarray(r, dtype=float)
    alpha = (p.b2 + 2.0 * p.b3_eff * np.abs(u)) / p.b1
    beta = (p.a2 + 2.0 * p.a3_eff * np.abs(r)) / p.a1
    return alpha, beta


def continuous_jacobians(x: ArrayLike, p: ModelParams) -> tuple[NDArray, NDArray]:
    """``A_c = df/dx`` (5x5) and ``B_c = df/dtau`` (5x2) at state ``x`` (any input)."""
    _, _, th, u, r = np.asarray(x, dtype=float)
    alpha, beta = decay_rates(u, r, p)
    A = np.zeros((5, 5))
    A[0, 2] = -u * np.sin(th)
    A[0, 3] = np.cos(th)
    A[1, 2] = u * np.cos(th)
    A[1, 3] = np.sin(th)
    A[2, 4] = 1.0
    A[3, 3] = -alpha
    A[4, 4] = -beta
    B = np.zeros((5, 2))
    B[3, 0] = 1.0 / p.b1
    B[4, 1] = 1.0 / p.a1
    return A, B


_INV_FACT = [1.0 / math.factorial(k) for k in range(16)]
#: Below this |lam T| the closed forms lose digits to cancellation and a series is used.
_SMALL_Z = 0.02
_SERIES_TERMS = 7  # truncation error < 0.02^7 / 7! ~ 3e-16 relative


#: Row n-1 holds 1/(K+n)!, ..., 1/n! (highest power first) for phi_n, n = 1..3.
_SERIES_COEF = np.array([[_INV_FACT[k + n] for k in range(_SERIES_TERMS, -1, -1)]
                         for n in (1, 2, 3)])


def phi_functions(lam: ArrayLike, T: float) -> tuple[NDArray, NDArray, NDArray, NDArray]:
    """``phi_0..phi_3`` of a decay rate ``lam`` [1/s] over ``[0, T]``.

    ``phi_0 = exp(-lam T)``, ``phi_1 = (1 - phi_0)/lam``, ``phi_2 = (T - phi_1)/lam``,
    ``phi_3 = (T^2/2 - phi_2)/lam``; a Taylor series is used where ``|lam T| < 0.02``, so
    ``lam`` may be zero or negative (the literal model's unstable surge above the drag peak).
    The closed forms keep a relative accuracy better than 1e-11 down to that threshold.
    """
    lam = np.asarray(lam, dtype=float)
    z = lam * T
    p0 = np.exp(-z)
    small = np.abs(z) < _SMALL_Z
    if not np.any(small):
        p1 = -np.expm1(-z) / lam
        p2 = (T - p1) / lam
        return p0, p1, p2, (0.5 * T * T - p2) / lam
    ls = np.where(small, 1.0, lam)
    p1 = -np.expm1(-z) / ls
    p2 = (T - p1) / ls
    p3 = (0.5 * T * T - p2) / ls
    zz = -z[small]
    h = _SERIES_COEF[:, :1] * np.ones_like(zz)  # phi_1..phi_3 together, Horner's rule
    for k in range(1, _SERIES_TERMS + 1):
        h = h * zz + _SERIES_COEF[:, k: k + 1]
    p1[small] = T * h[0]
    p2[small] = T * T * h[1]
    p3[small] = T**3 * h[2]
    return p0, p1, p2, p3


def discretize_zoh(xs: ArrayLike, p: ModelParams, T: float | None = None
                   ) -> tuple[NDArray, NDArray, NDArray]:
    """Exact ZOH discretization about one or many linearization points.

    Parameters
    ----------
    xs : array_like, shape (5,) or (N, 5)
        Linearization states ``[x, y, theta, u, r]``.
    p : ModelParams
        Model.
    T : float, optional
        Sample time [s]; default ``p.T``.

    Returns
    -------
    Ad : ndarray, shape (N, 5, 5)
        ``exp(A_c T)``.
    Bd : ndarray, shape (N, 5, 2)
        ``int_0^T exp(A_c s) ds B_c``.
    G : ndarray, shape (N, 5, 5)
        ``int_0^T exp(A_c s) ds``, used by :func:`exp_euler_step`.
    """
    T = p.T if T is None else T
    xs = np.atleast_2d(np.asarray(xs, dtype=float))
    n = xs.shape[0]
    th, u, r = xs[:, 2], xs[:, 3], xs[:, 4]
    alpha, beta = decay_rates(u, r, p)
    ea, a1, a2, _ = phi_functions(alpha, T)
    eb, b1_, b2_, b3_ = phi_functions(beta, T)
    c, s = np.cos(th), np.sin(th)
    Ad = np.zeros((n, 5, 5))
    Ad[:, 0, 0] = 1.0
    Ad[:, 1, 1] = 1.0
    Ad[:, 2, 2] = 1.0
    Ad[:, 0, 2] = -u * s * T
    Ad[:, 1, 2] = u * c * T
    Ad[:, 0, 3] = c * a1
    Ad[:, 1, 3] = s * a1
    Ad[:, 0, 4] = -u * s * b2_
    Ad[:, 1, 4] = u * c * b2_
    Ad[:, 2, 4] = b1_
    Ad[:, 3, 3] = ea
    Ad[:, 4, 4] = eb
    G = np.zeros((n, 5, 5))
    G[:, 0, 0] = T
    G[:, 1, 1] = T
    G[:, 2, 2] = T
    G[:, 0, 2] = -u * s * 0.5 * T * T
    G[:, 1, 2] = u * c * 0.5 * T * T
    G[:, 0, 3] = c * a2
    G[:, 1, 3] = s * a2
    G[:, 0, 4] = -u * s * b3_
    G[:, 1, 4] = u * c * b3_
    G[:, 2, 4] = b2_
    G[:, 3, 3] = a1
    G[:, 4, 4] = b1_
    Bd = np.zeros((n, 5, 2))
    Bd[:, :, 0] = G[:, :, 3] / p.b1
    Bd[:, :, 1] = G[:, :, 4] / p.a1
    return Ad, Bd, G


def discretize_zoh_expm(x: ArrayLike, p: ModelParams, T: float | None = None
                        ) -> tuple[NDArray, NDArray]:
    """Reference ZOH by one matrix exponential of the block matrix ``[[A, B], [0, 0]] T``."""
    T = p.T if T is None else T
    A, B = continuous_jacobians(x, p)
    M = np.zeros((7, 7))
    M[:5, :5] = A
    M[:5, 5:] = B
    E = scipy.linalg.expm(M * T)
    return E[:5, :5], E[:5, 5:]


def discretize_euler(x: ArrayLike, p: ModelParams, T: float | None = None
                     ) -> tuple[NDArray, NDArray]:
    """The paper's forward-Euler discretization ``A = I + T A_c``, ``B = T B_c`` (Eq. 16)."""
    T = p.T if T is None else T
    A, B = continuous_jacobians(x, p)
    return np.eye(5) + T * A, T * B


def exp_euler_step(x: NDArray, tau: NDArray, G: NDArray, p: ModelParams) -> NDArray:
    """Exponential-Euler step ``x + G f(x, tau)``, exact for linear dynamics.

    Vectorized over leading dimensions; ``G`` from :func:`discretize_zoh` at ``x``. Used for
    the MPC's fast nominal rollout (stable at T = 50 ms despite the 17 ms yaw mode).
    """
    th, u, r = x[..., 2], x[..., 3], x[..., 4]
    fx = np.stack(
        [
            u * np.cos(th),
            u * np.sin(th),
            r,
            (tau[..., 0] - (p.b2 * u + p.b3_eff * u * np.abs(u))) / p.b1,
            (tau[..., 1] - (p.a2 * r + p.a3_eff * r * np.abs(r))) / p.a1,
        ],
        axis=-1,
    )
    return x + np.einsum("...ij,...j->...i", G, fx)
