"""The controller interface shared by the improved MPC, the traditional MPC and backstepping.

Every controller has one step call, ``tau, info = ctrl.step(t, x, reference)``: ``t`` [s] is the
time since the reference started, ``x = [x, y, theta, u, r]`` the measured or estimated state
(pool frame / base_link velocities) and ``reference`` a :class:`bsr_mpc.trajectories.Trajectory`.
The returned ``tau = [Fu, Fr]`` (N, N*m) is always finite and within the configured limits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

__all__ = ["StepInfo", "wrap_angle"]


def wrap_angle(a: float | NDArray) -> float | NDArray:
    """Wrap an angle [rad] to [-pi, pi)."""
    return (a + math.pi) % (2 * math.pi) - math.pi


@dataclass
class StepInfo:
    """What one controller step did.

    Attributes
    ----------
    status : str
        Solver status (OSQP's words, e.g. ``"solved"``), or ``"analytic"`` for backstepping,
        or ``"invalid_state"`` when the state was non-finite.
    applied : str
        ``"solution"``, ``"fallback_plan"`` (shifted previous plan), ``"fallback_neutral"``
        (ramping to zero thrust) or ``"control_law"``.
    iterations : int
        Solver iterations (0 when no solver ran).
    slack : float
        The slack variable epsilon of the soft state constraints (dimensionless, see the MPC).
    compute_s : float
        Wall time of the whole step [s].
    qp_s : float
        Wall time of the QP update and solve alone [s].
    predicted : ndarray, shape (Np, 5) or (0, 5)
        Predicted states over the horizon.
    clipped : bool
        True when the output had to be projected onto the limits.
    """

    status: str
    applied: str
    iterations: int = 0
    slack: float = 0.0
    compute_s: float = 0.0
    qp_s: float = 0.0
    predicted: NDArray = field(default_factory=lambda: np.zeros((0, 5)))
    clipped: bool = False
