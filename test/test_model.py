"""BSR model: integrator vs solve_ivp, envelope, linearization vs finite differences, ZOH vs expm,
forward Euler instability, parameter validation."""

import math

import numpy as np
import pytest
import scipy.linalg
from scipy.integrate import solve_ivp

from bsr_model import ConfigError, ModelDivergence, ModelParams, f, integrate, rk4_step
from bsr_model.dynamics import rk4_floats
from bsr_model.linearization import (
    continuous_jacobians,
    discretize_euler,
    discretize_zoh,
    discretize_zoh_expm,
)


def _tau(t):
    return np.array([0.8 + 0.3 * np.sin(0.7 * t), 0.05 * np.sin(1.3 * t)])


@pytest.mark.parametrize("drag", ["literal", "fossen"])
def test_rk4_agrees_with_solve_ivp_over_10_s(drag):
    p = ModelParams(drag=drag)
    T = p.T
    x = np.array([0.2, -0.1, 0.3, 0.0, 0.0])
    ref = x.copy()
    for k in range(int(10.0 / T)):
        tau = _tau(k * T)
        x = rk4_step(x, tau, T, p, substeps=10)
        sol = solve_ivp(lambda t, s, tau=tau: f(s, tau, p), (0, T), ref, rtol=1e-12,
                        atol=1e-12, method="DOP853")
        ref = sol.y[:, -1]
    np.testing.assert_allclose(x, ref, atol=1e-6, rtol=0)


def test_literal_envelope_matches_the_paper_numbers():
    env = ModelParams().envelope()
    assert env.u_peak == pytest.approx(0.50, abs=0.005)
    assert env.drag_peak == pytest.approx(1.20, abs=0.005)
    assert env.u_zero == pytest.approx(1.0, abs=0.005)
    assert env.u_terminal == np.inf  # 3 N beats the 1.2 N drag peak: runaway
    fos = ModelParams(drag="fossen").envelope()
    # terminal speed solves 4.818 u + 4.8276 u^2 = 3
    assert 4.818 * fos.u_terminal + 4.8276 * fos.u_terminal**2 == pytest.approx(3.0)


def test_literal_runaway_is_detected_not_nan():
    p = ModelParams()
    with pytest.raises(ModelDivergence, match="validity envelope"):
        integrate(np.zeros(5), np.tile([3.0, 0.0], (200, 1)), p.T, p)


@pytest.mark.parametrize("drag", ["literal", "fossen"])
@pytest.mark.parametrize("x", [[1.0, 2.0, 0.7, 0.3, 0.2], [0, 0, -2.5, -0.4, -0.5],
                               [0, 0, 3.0, 0.8, 0.05]])
def test_jacobian_matches_finite_differences(drag, x):
    p = ModelParams(drag=drag)
    x = np.array(x, dtype=float)
    tau = np.array([0.5, 0.01])
    A, B = continuous_jacobians(x, p)
    h = 1e-6
    An = np.column_stack([(f(x + h * e, tau, p) - f(x - h * e, tau, p)) / (2 * h)
                          for e in np.eye(5)])
    Bn = np.column_stack([(f(x, tau + h * e, p) - f(x, tau - h * e, p)) / (2 * h)
                          for e in np.eye(2)])
    np.testing.assert_allclose(A, An, atol=1e-6)
    np.testing.assert_allclose(B, Bn, atol=1e-6)


@pytest.mark.parametrize("u", [0.0, 0.3, 0.499, 0.5, 0.8, -0.3, 0.4807, 0.4815, 0.5165, 0.5173])
def test_closed_form_zoh_equals_matrix_exponential(u):
    p = ModelParams()
    x = np.array([0.3, 0.1, 1.1, u, 0.25])
    Ad, Bd, _ = discretize_zoh(x, p)
    A, B = continuous_jacobians(x, p)
    M = np.zeros((7, 7))
    M[:5, :5], M[:5, 5:] = A, B
    E = scipy.linalg.expm(M * p.T)
    np.testing.assert_allclose(Ad[0], E[:5, :5], atol=1e-12)
    np.testing.assert_allclose(Bd[0], E[:5, 5:], atol=1e-11)
    np.testing.assert_allclose(discretize_zoh_expm(x, p)[0], E[:5, :5], atol=1e-14)


def test_forward_euler_makes_the_yaw_mode_unstable_and_zoh_does_not():
    p = ModelParams()
    assert p.a2 / p.a1 == pytest.approx(58.3, abs=0.1)
    x = np.array([0.0, 0.0, 0.0, 0.2, 0.0])
    Ae, _ = discretize_euler(x, p)
    Az, _, _ = discretize_zoh(x, p)
    assert np.max(np.abs(np.linalg.eigvals(Ae))) > 1.9  # 1 - T a2/a1 = -1.92
    assert np.max(np.abs(np.linalg.eigvals(Az[0]))) <= 1.0 + 1e-12


def test_parameter_validation_names_the_key(tmp_path):
    with pytest.raises(ConfigError, match="model.b1"):
        ModelParams(b1=-1.0)
    with pytest.raises(ConfigError, match="model.drag"):
        ModelParams(drag="sideways")
    good = tmp_path / "m.yaml"
    good.write_text("/**:\n  ros__parameters:\n    model:\n      b2: 5.0\n    limits:\n"
                    "      fu_max: 2.5\n")
    p = ModelParams.from_yaml(good)
    assert (p.b2, p.fu_max, p.a1) == (5.0, 2.5, 0.0021)
    bad = tmp_path / "bad.yaml"
    bad.write_text("/**:\n  ros__parameters:\n    model:\n      b22: 5.0\n")
    with pytest.raises(ConfigError, match="model.b22"):
        ModelParams.from_yaml(bad)
    wrong = tmp_path / "wrong.yaml"
    wrong.write_text("/**:\n  ros__parameters:\n    limits:\n      fu_max: fast\n")
    with pytest.raises(ConfigError, match="limits.fu_max"):
        ModelParams.from_yaml(wrong)


def _rk4_step_reference(x, tau, dt, p, substeps=10):
    """rk4_step as it was written before its stages were inlined (a call of f per stage)."""
    def f_(th, u, r):
        return (u * math.cos(th), u * math.sin(th), r,
                (tau[0] - (p.b2 * u + p.b3_eff * u * abs(u))) / p.b1,
                (tau[1] - (p.a2 * r + p.a3_eff * r * abs(r))) / p.a1)
    X, Y, th, u, r = (float(v) for v in x)
    h = dt / substeps
    for _ in range(substeps):
        k1 = f_(th, u, r)
        k2 = f_(th + 0.5 * h * k1[2], u + 0.5 * h * k1[3], r + 0.5 * h * k1[4])
        k3 = f_(th + 0.5 * h * k2[2], u + 0.5 * h * k2[3], r + 0.5 * h * k2[4])
        k4 = f_(th + h * k3[2], u + h * k3[3], r + h * k3[4])
        X += h / 6.0 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        Y += h / 6.0 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
        th += h / 6.0 * (k1[2] + 2 * k2[2] + 2 * k3[2] + k4[2])
        u += h / 6.0 * (k1[3] + 2 * k2[3] + 2 * k3[3] + k4[3])
        r += h / 6.0 * (k1[4] + 2 * k2[4] + 2 * k3[4] + k4[4])
    return np.array([X, Y, th, u, r])


@pytest.mark.parametrize("drag", ["literal", "fossen"])
def test_rk4_step_is_bit_identical_to_the_stagewise_reference(drag):
    p = ModelParams(drag=drag)
    rng = np.random.default_rng(11)
    for k in range(500):
        x = rng.normal(size=5) * [2.0, 2.0, 4.0, 0.3, 0.5]
        tau = (rng.uniform(-3, 3), rng.uniform(-0.086, 0.086))
        if k % 4 == 0:  # signs of zero must come out as the reference has them
            x[rng.random(5) < 0.5] = -0.0
            x[rng.random(5) < 0.3] = 0.0
            tau = (-0.0, 0.0) if k % 8 else (0.0, -0.0)
        dt = float(rng.choice([0.005, 0.05, 0.2]))
        n = int(rng.integers(1, 12))
        want = _rk4_step_reference(x, tau, dt, p, n).tobytes()
        assert rk4_step(x, tau, dt, p, n).tobytes() == want  # (bytes: -0.0 is not 0.0)
        assert rk4_step(x.tolist(), np.array(tau), dt, p, n).tobytes() == want
        assert np.array(rk4_floats(*x.tolist(), *tau, dt, p, n)).tobytes() == want
