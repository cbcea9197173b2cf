"""Surge/yaw dynamics and planar kinematics of the BSR (Eq. 7-12) and an RK4 integrator.

State ``x = [x, y, theta, u, r]``: position [m] and heading [rad] in the ``pool`` frame
(yaw counter-clockwise from the pool's x axis), surge speed [m/s] and yaw rate [rad/s] in
``base_link``. Input ``tau = [Fu, Fr]``: surge force [N] and yaw moment [N*m].
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .params import ModelParams

__all__ = [
    "ModelDivergence",
    "drag",
    "f",
    "integrate",
    "rk4_floats",
    "rk4_step",
    "surge_drag",
    "yaw_drag",
]


class ModelDivergence(RuntimeError):
    """The simulated state left the model's validity envelope or became non-finite."""


def surge_drag(u: float | NDArray, p: ModelParams) -> float | NDArray:
    """Surge drag ``b2 u + b3_eff u|u|`` [N] for surge speed ``u`` [m/s]."""
    return p.b2 * u + p.b3_eff * u * np.abs(u)


def yaw_drag(r: float | NDArray, p: ModelParams) -> float | NDArray:
    """Yaw drag moment ``a2 r + a3_eff r|r|`` [N*m] for yaw rate ``r`` [rad/s]."""
    return p.a2 * r + p.a3_eff * r * np.abs(r)


def drag(v: ArrayLike, p: ModelParams) -> NDArray:
    """Drag vector ``D(v) v`` = [surge drag, yaw drag] for ``v = [u, r]``."""
    u, r = np.asarray(v, dtype=float)
    return np.array([surge_drag(u, p), yaw_drag(r, p)])


def f(x: ArrayLike, tau: ArrayLike, p: ModelParams) -> NDArray:
    """Continuous-time dynamics ``dx/dt = f(x, tau)`` of Eq. (12).

    Parameters
    ----------
    x : array_like, shape (5,)
        State ``[x, y, theta, u, r]`` (m, m, rad, m/s, rad/s).
    tau : array_like, shape (2,)
        Input ``[Fu, Fr]`` (N, N*m).
    p : ModelParams
        Model.

    Returns
    -------
    ndarray, shape (5,)
        ``[u cos(theta), u sin(theta), r, (Fu - Du)/b1, (Fr - Dr)/a1]``.
    """
    _, _, th, u, r = x
    fu, fr = tau
    return np.array(
        [
            u * math.cos(th),
            u * math.sin(th),
            r,
            (fu - (p.b2 * u + p.b3_eff * u * abs(u))) / p.b1,
            (fr - (p.a2 * r + p.a3_eff * r * abs(r))) / p.a1,
        ]
    )


def rk4_step(x: ArrayLike, tau: ArrayLike, dt: float, p: ModelParams,
             substeps: int = 10) -> NDArray:
    """Advance the state by ``dt`` [s] with ``tau`` held constant (classic RK4, substeps).

    The yaw mode's time constant is ``a1/a2`` (about 17 ms), so the substep should stay
    well below 40 ms; the default 10 substeps of T = 50 ms give 5 ms.
    """
    if type(x) is np.ndarray and x.dtype == np.float64 and x.shape == (5,):
        X, Y, th, u, r = x.tolist()  # (the simulator's state: floats without a loop)
    else:
        X, Y, th, u, r = (float(v) for v in x)
    return np.array(rk4_floats(X, Y, th, u, r, float(tau[0]), float(tau[1]), dt, p, substeps))


def rk4_floats(X: float, Y: float, th: float, u: float, r: float, fu: float, fr: float,
               dt: float, p: ModelParams, substeps: int = 10
               ) -> tuple[float, float, float, float, float]:
    """:func:`rk4_step` on plain floats: the state ``X, Y, th, u, r`` advanced by ``dt`` [s]
    with ``tau = (fu, fr)`` held, as a tuple (the same numbers, without the arrays).

    Parameters
    ----------
    X, Y, th, u, r : float
        State ``[x, y, theta, u, r]`` (m, m, rad, m/s, rad/s).
    fu, fr : float
        Input ``[Fu, Fr]`` (N, N*m).
    dt : float
        Step [s].
    p : ModelParams
        Model.
    substeps : int
        RK4 steps of ``dt / substeps`` each.

    Returns
    -------
    tuple of 5 float
        The state at ``t + dt``.
    """
    b1, b2, b3 = p.b1, p.b2, p.b3_eff
    a1, a2, a3 = p.a1, p.a2, p.a3_eff
    cos, sin, ab = math.cos, math.sin, abs
    h = dt / substeps
    # the four stages of f written out (no function call per stage: 40 a step); 0.5 * h * r
    # is (0.5 * h) * r and h / 6.0 * s is (h / 6.0) * s, so hh and h6 are the same numbers
    hh, h6 = 0.5 * h, h / 6.0
    for _ in range(substeps):
        k1u = (fu - (b2 * u + b3 * u * ab(u))) / b1
        k1r = (fr - (a2 * r + a3 * r * ab(r))) / a1
        t2, u2, r2 = th + hh * r, u + hh * k1u, r + hh * k1r
        k2u = (fu - (b2 * u2 + b3 * u2 * ab(u2))) / b1
        k2r = (fr - (a2 * r2 + a3 * r2 * ab(r2))) / a1
        t3, u3, r3 = th + hh * r2, u + hh * k2u, r + hh * k2r
        k3u = (fu - (b2 * u3 + b3 * u3 * ab(u3))) / b1
        k3r = (fr - (a2 * r3 + a3 * r3 * ab(r3))) / a1
        t4, u4, r4 = th + h * r3, u + h * k3u, r + h * k3r
        k4u = (fu - (b2 * u4 + b3 * u4 * ab(u4))) / b1
        k4r = (fr - (a2 * r4 + a3 * r4 * ab(r4))) / a1
        X += h6 * (u * cos(th) + 2.0 * (u2 * cos(t2)) + 2.0 * (u3 * cos(t3)) + u4 * cos(t4))
        Y += h6 * (u * sin(th) + 2.0 * (u2 * sin(t2)) + 2.0 * (u3 * sin(t3)) + u4 * sin(t4))
        th += h6 * (r + 2.0 * r2 + 2.0 * r3 + r4)
        u += h6 * (k1u + 2.0 * k2u + 2.0 * k3u + k4u)
        r += h6 * (k1r + 2.0 * k2r + 2.0 * k3r + k4r)
    return X, Y, th, u, r


def check_state(x: NDArray, p: ModelParams, t: float | None = None) -> None:
    """Raise :class:`ModelDivergence` if ``x`` is non-finite or outside the envelope."""
    when = f" at t = {t:.2f} s" if t is not None else ""
    if not np.all(np.isfinite(x)):
        raise ModelDivergence(f"state became non-finite{when}: {x}")
    env = p.envelope()
    if abs(x[3]) > env.u_valid:
        raise ModelDivergence(
            f"surge speed {x[3]:.3f} m/s left the model's validity envelope (|u| <= "
            f"{env.u_valid:.3f} m/s, drag '{p.drag}'){when}: the speed runs away"
        )


def integrate(x0: ArrayLike, taus: ArrayLike, dt: float, p: ModelParams,
              substeps: int = 10) -> NDArray:
    """Simulate a sequence of held inputs; returns states, shape (N+1, 5).

    Raises
    ------
    ModelDivergence
        As soon as the state leaves the validity envelope.
    """
    taus = np.atleast_2d(np.asarray(taus, dtype=float))
    out = np.empty((taus.shape[0] + 1, 5))
    out[0] = np.asarray(x0, dtype=float)
    for k, tau in enumerate(taus):
        out[k + 1] = rk4_step(out[k], tau, dt, p, substeps)
        check_state(out[k + 1], p, (k + 1) * dt)
    return out
