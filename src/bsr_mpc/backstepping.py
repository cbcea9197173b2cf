"""Backstepping trajectory-tracking baseline (the paper's Sec. 4.2 comparison, after [19]).

Kinematic step (Kanayama-type law on the body-frame errors)::

    e_x =  cos(th) (x_d - x) + sin(th) (y_d - y)
    e_y = -sin(th) (x_d - x) + cos(th) (y_d - y)
    e_th = wrap(th_d - th)
    u_c = u_d cos(e_th) + k_x e_x
    r_c = r_d + u_d (k_y e_y + k_th sin(e_th))

Dynamic step: the surge and yaw equations (10)-(11) are inverted so that the velocity errors
decay at rates ``k_u``, ``k_r``::

    Fu = b1 (du_c/dt + k_u (u_c - u)) + Du(u)
    Fr = a1 (dr_c/dt + k_r (r_c - r)) + Dr(r)

with du_c/dt, dr_c/dt by backward differences. The law is unconstrained; ``clip = True`` clips
to the thrust limits, as the paper's experiment did to protect the thrusters.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from bsr_model.config import Param, validate
from bsr_model.dynamics import surge_drag, yaw_drag
from bsr_model.params import ModelParams

from .base import StepInfo, wrap_angle
from .trajectories import Trajectory

__all__ = ["BACKSTEPPING_PARAMS", "Backstepping", "BacksteppingSettings"]

BACKSTEPPING_PARAMS: tuple[Param, ...] = (
    Param("backstepping.k_x", 1.0, "along-track gain k_x [1/s]", lo=0.0, hi=100.0),
    Param("backstepping.k_y", 4.0, "cross-track gain k_y [1/m^2... rad/(m*s) per m/s]",
          lo=0.0, hi=1000.0),
    Param("backstepping.k_th", 2.0, "heading gain k_th [rad/s per m/s]", lo=0.0, hi=1000.0),
    Param("backstepping.k_u", 2.0, "surge-speed error decay rate k_u [1/s]", lo=0.0, hi=1000.0),
    Param("backstepping.k_r", 5.0, "yaw-rate error decay rate k_r [1/s]", lo=0.0, hi=1000.0),
    Param("backstepping.k_th_rest", 1.0, "heading gain used when u_d = 0 [1/s]", lo=0.0,
          hi=1000.0),
    Param("backstepping.clip", False, "clip the output to the thrust limits", kind="bool"),
)


@dataclass(frozen=True)
class BacksteppingSettings:
    """Frozen backstepping gains."""

    k_x: float = 1.0
    k_y: float = 4.0
    k_th: float = 2.0
    k_u: float = 2.0
    k_r: float = 5.0
    k_th_rest: float = 1.0
    clip: bool = False

    def __post_init__(self) -> None:
        validate(BACKSTEPPING_PARAMS, {f"backstepping.{k}": v for k, v in self.__dict__.items()},
                 where="BacksteppingSettings")

    @classmethod
    def from_flat(cls, values: Mapping[str, Any], where: str = "") -> BacksteppingSettings:
        """Build from dotted names (``backstepping.*``)."""
        mine = {k: v for k, v in values.items() if k.startswith("backstepping.")}
        checked = validate(BACKSTEPPING_PARAMS, mine, where=where)
        return cls(**{k.split(".", 1)[1]: v for k, v in checked.items()})


class Backstepping:
    """Backstepping controller with the common ``step(t, x, reference)`` interface."""

    incremental = False

    def __init__(self, model: ModelParams, settings: BacksteppingSettings | None = None) -> None:
        self.p = model
        self.s = settings or BacksteppingSettings()
        self.reset()

    def reset(self) -> None:
        """Forget the differentiator memory."""
        self._prev: tuple[float, float, float] | None = None
        self.tau_prev = np.zeros(2)

    def step(self, t: float, x: ArrayLike, reference: Trajectory) -> tuple[NDArray, StepInfo]:
        """One control step; see the module docstring. Non-finite state -> zero thrust."""
        t0 = time.perf_counter()
        x = np.asarray(x, dtype=float)
        p, s = self.p, self.s
        if x.shape != (5,) or not np.all(np.isfinite(x)) or not math.isfinite(t):
            self.tau_prev = np.zeros(2)
            return np.zeros(2), StepInfo("invalid_state", "fallback_neutral",
                                         compute_s=time.perf_counter() - t0)
        xd, _ = reference.sample(t, p)
        X, Y, th, u, r = x
        c, sn = math.cos(th), math.sin(th)
        dx, dy = xd[0] - X, xd[1] - Y
        ex = c * dx + sn * dy
        ey = -sn * dx + c * dy
        eth = float(wrap_angle(xd[2] - th))
        ud, rd = xd[3], xd[4]
        uc = ud * math.cos(eth) + s.k_x * ex
        kth = s.k_th * ud if ud > 1e-6 else s.k_th_rest
        rc = rd + ud * s.k_y * ey + kth * math.sin(eth)
        if self._prev is None or t <= self._prev[0]:
            duc = drc = 0.0
        else:
            dt = t - self._prev[0]
            duc = (uc - self._prev[1]) / dt
            drc = (rc - self._prev[2]) / dt
        self._prev = (t, uc, rc)
        fu = p.b1 * (duc + s.k_u * (uc - u)) + float(surge_drag(u, p))
        fr = p.a1 * (drc + s.k_r * (rc - r)) + float(yaw_drag(r, p))
        tau = np.array([fu, fr])
        clipped = False
        if s.clip:
            lim = np.array(p.tau_max)
            out = np.clip(tau, -lim, lim)
            clipped = bool(np.any(out != tau))
            tau = out
        if not np.all(np.isfinite(tau)):
            tau = np.zeros(2)
        self.tau_prev = tau
        return tau, StepInfo("analytic", "control_law", compute_s=time.perf_counter() - t0,
                             clipped=clipped)
