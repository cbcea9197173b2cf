"""Open-loop excitation for identification runs (bsr_mpc.excitation).

References: the planned input is checked by an independent simulation with
``bsr_model.dynamics.integrate`` for both drag readings (walls of the 3.5 m x 2.5 m pool,
the literal drag peak from the closed form ``u_peak = b2 / (2 |b3|)``), the limits of the
paper (Sec. 4), and the offline runner replaying it open loop.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from bsr_model.config import ConfigError
from bsr_model.dynamics import integrate
from bsr_model.params import ModelParams
from bsr_mpc.excitation import (
    ExcitationError,
    ExcitationSettings,
    OpenLoopController,
    check_excitation,
    excitation_inputs,
    plan_excitation,
)
from bsr_sim.runner import metrics, run_closed_loop

P = ModelParams()  # paper values, literal drag
U_PEAK = P.b2 / (2.0 * abs(P.b3))  # 0.499 m/s
POOL = (3.5, 2.5)


def _clearance(X: np.ndarray) -> float:
    return float(np.min([X[:, 0], POOL[0] - X[:, 0], X[:, 1], POOL[1] - X[:, 1]]))


@pytest.mark.parametrize("seed, x0", [
    (0, (1.75, 1.25, 0.0, 0.0, 0.0)),
    (1, (1.75, 1.25, 0.0, 0.0, 0.0)),
    (2, (0.6, 0.5, math.radians(-140.0), 0.0, 0.0)),   # near a corner, facing it
])
def test_excitation_stays_in_the_pool_and_within_limits(seed, x0):
    t, tau = excitation_inputs(120.0, P.T, P, seed=seed, x0=x0)
    assert t.shape == (2400,) and tau.shape == (2400, 2)
    np.testing.assert_allclose(t, 0.05 * np.arange(2400))
    # limits of the paper, increments counted from a zero command before the first sample
    assert np.abs(tau[:, 0]).max() <= 3.0 and np.abs(tau[:, 1]).max() <= 0.086
    dtau = np.diff(np.vstack([[0.0, 0.0], tau, [0.0, 0.0]]), axis=0)  # also back to zero
    assert np.abs(dtau[:, 0]).max() <= 0.08 + 1e-12
    assert np.abs(dtau[:, 1]).max() <= 0.02 + 1e-12
    for drag in ("literal", "fossen"):
        X = integrate(x0, tau, P.T, P.replace(drag=drag))
        clear = _clearance(X)
        print(f"seed {seed} {drag}: clearance {clear:.3f} m, max |u| "
              f"{np.abs(X[:, 3]).max():.3f} m/s")
        assert clear >= 0.2, (drag, clear)
        assert np.abs(X[:, 3]).max() < U_PEAK
        assert abs(X[-1, 3]) < 0.01     # at rest at the end


def test_excitation_is_rich():
    """Both surge directions at several levels with rests between; the yaw moment covers
    slow and fast frequencies (lowest and highest decade of the sweep)."""
    t, tau = excitation_inputs(160.0, P.T, P, seed=4)
    fu, fr = tau[:, 0], tau[:, 1]
    assert (fu > 0.5).mean() > 0.1 and (fu < -0.5).mean() > 0.1
    assert (np.abs(fu) < 1e-12).mean() > 0.05        # rests (and the stop at the end)
    held = np.abs(fu[1:][np.abs(np.diff(fu)) < 1e-12])
    held = held[held > 0.0]
    assert np.ptp(held) > 0.6                        # hold levels spread over > 0.6 N
    spec = np.abs(np.fft.rfft(fr)) ** 2
    f = np.fft.rfftfreq(fr.size, P.T)
    slow = spec[(f > 0.01) & (f < 0.08)].sum()
    fast = spec[(f > 0.3) & (f < 0.9)].sum()
    assert slow > 0.05 * spec.sum() and fast > 0.05 * spec.sum()


def test_plan_is_deterministic_and_seeded():
    a = excitation_inputs(30.0, P.T, P, seed=7)[1]
    b = excitation_inputs(30.0, P.T, P, seed=7)[1]
    c = excitation_inputs(30.0, P.T, P, seed=8)[1]
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).max() > 0.1


def test_other_sample_time():
    t, tau = excitation_inputs(40.0, 0.1, P, seed=0)
    assert t.size == 400 and t[1] == pytest.approx(0.1)
    p = P.replace(T=0.1)
    dtau = np.diff(np.vstack([[0.0, 0.0], tau]), axis=0)
    assert np.abs(dtau[:, 0]).max() <= p.dfu_max + 1e-12
    for drag in ("literal", "fossen"):
        assert _clearance(integrate(np.array([1.75, 1.25, 0, 0, 0]), tau, 0.1,
                                    p.replace(drag=drag), substeps=20)) >= 0.2


def test_plan_carries_its_check_and_planned_states():
    plan = plan_excitation(60.0, P, seed=1)
    assert plan.check.ok and plan.n_pulses >= 10
    X = integrate(plan.x0, plan.tau, P.T, P)
    np.testing.assert_allclose(plan.states, X, atol=1e-9)
    assert plan.check.min_clearance_m["literal"] == pytest.approx(_clearance(X))
    assert plan.check.u_peak == pytest.approx(U_PEAK)


def test_check_finds_walls_increments_and_runaway():
    n = 400
    # full speed ahead from the centre: reaches the wall in a few seconds
    ramp = np.minimum(0.05 * np.arange(1, n + 1), 1.0)
    c = check_excitation(np.c_[ramp, np.zeros(n)], P)
    assert not c.ok and any("from a wall" in r for r in c.reasons)
    # a step of 1 N in one sample breaks the increment limit
    c = check_excitation(np.c_[np.r_[np.zeros(5), np.full(5, 1.0)], np.zeros(10)], P)
    assert not c.ok and any("|dFu|" in r and "increment limit" in r for r in c.reasons)
    # 1.5 N beats the literal drag peak (1.2 N): the literal speed runs past u_peak
    slow = np.minimum(0.07 * np.arange(1, 61), 1.5)
    c = check_excitation(np.c_[slow, np.zeros(60)], P, x0=(0.3, 1.25, 0, 0, 0),
                         wall_margin_m=0.0)
    assert not c.ok and any("literal: the surge speed" in r for r in c.reasons)
    assert c.max_speed["fossen"] < U_PEAK
    with pytest.raises(ExcitationError, match=r"shape \(N, 2\)"):
        check_excitation(np.zeros(5), P)


def test_open_loop_controller_replays_the_input_in_the_runner():
    plan = plan_excitation(40.0, P, seed=2)
    ctrl = plan.controller()
    T = P.T
    for k in (0, 1, 17, plan.tau.shape[0] - 1):
        for frac in (0.0, 0.5, 0.999):
            tau, info = ctrl.step((k + frac) * T, np.zeros(5), None)
            np.testing.assert_array_equal(tau, plan.tau[k])
    assert info.status == "open_loop" and info.applied == "open_loop"
    np.testing.assert_array_equal(ctrl.step(plan.tau.shape[0] * T, np.zeros(5))[0], [0, 0])
    np.testing.assert_array_equal(ctrl.step(-1.0, np.zeros(5))[0], [0, 0])
    # the runner drives it open loop; on the planning model it follows the plan exactly
    ref = plan.reference()
    run = run_closed_loop(ref, ctrl, P, name="open_loop")
    m = metrics(run)
    np.testing.assert_array_equal(run.tau, plan.tau)
    assert max(m["mse"]) < 1e-12 and m["inside_pool"] and m["limit_violations"] == 0
    # on the other drag reading it strays from the plan but stays inside
    run = run_closed_loop(ref, ctrl, P, plant=P.replace(drag="fossen"))
    m = metrics(run)
    assert not run.diverged and m["inside_pool"] and max(m["mse"][:2]) > 1e-4


def test_bad_arguments_are_refused():
    with pytest.raises(ExcitationError, match="closer than 0.2 m"):
        excitation_inputs(30.0, P.T, P, x0=(0.1, 1.0, 0.0, 0.0, 0.0))
    with pytest.raises(ExcitationError, match="duration_s"):
        excitation_inputs(-1.0, P.T, P)
    with pytest.raises(ExcitationError, match="seed"):
        excitation_inputs(10.0, P.T, P, seed=-1)
    with pytest.raises(ExcitationError, match="x0"):
        excitation_inputs(10.0, P.T, P, x0=(1.0, 1.0))
    with pytest.raises(ExcitationError, match="T must be"):
        excitation_inputs(10.0, 0.0, P)
    with pytest.raises(ConfigError, match="hold_min_s"):
        ExcitationSettings(hold_min_s=3.0, hold_max_s=1.0)
    with pytest.raises(ConfigError, match="wall_margin_m"):
        ExcitationSettings.from_flat({"excitation.wall_margin_m": -1.0})
    with pytest.raises(ExcitationError, match="shape"):
        OpenLoopController(np.zeros((3, 3)), 0.05)
