"""Recursive-least-squares identification of Eq. (10)-(11) (bsr_model.identification).

References: batch least squares (numpy.linalg.lstsq) and its exponentially weighted form for
the RLS class; closed-form circular and uniformly accelerated motion for the differencing;
and, for the whole chain, data simulated with ``bsr_model.dynamics.rk4_step`` from the
paper's literal parameters, whose true values the estimates must recover.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from bsr_model.config import ConfigError
from bsr_model.dynamics import rk4_step
from bsr_model.identification import (
    IdentificationError,
    IdentificationSettings,
    RecursiveLeastSquares,
    differenced_rates,
    identify,
)
from bsr_model.params import ModelParams

TRUE = ModelParams()  # the paper's identified values, literal drag
NAMES = ("a1", "a2", "a3", "b1", "b2", "b3")


def _simulate(tau: np.ndarray, dt: float, p: ModelParams, substeps: int,
              x0: np.ndarray | None = None) -> np.ndarray:
    """States (N+1, 5) under inputs held over each step; keeps |u| below the drag peak."""
    x = np.zeros(5) if x0 is None else np.asarray(x0, dtype=float)
    out = np.empty((tau.shape[0] + 1, 5))
    out[0] = x
    for k, tk in enumerate(tau):
        x = rk4_step(x, tk, dt, p, substeps)
        out[k + 1] = x
    assert np.all(np.isfinite(out))
    return out


def _rel_err(res, p: ModelParams = TRUE) -> dict[str, float]:
    return {k: (res.values[k] - getattr(p, k)) / abs(getattr(p, k)) for k in NAMES}


def _multisine(t: np.ndarray, freqs, amps, rng: np.random.Generator) -> np.ndarray:
    ph = rng.uniform(0.0, 2.0 * np.pi, len(freqs))
    return sum(a * np.sin(2.0 * np.pi * f * t + q) for f, a, q in zip(freqs, amps, ph,
                                                                     strict=True))


# --------------------------------------------------------------------- data sets
@pytest.fixture(scope="module")
def fast_record():
    """1 kHz, 30 s, noise free. Surge: steps and ramps within |Fu| <= 3 N (short 2.5-3 N
    pulses, otherwise |Fu| <= 1.15 N so |u| stays below the literal drag peak at 0.5 m/s);
    yaw: a 0.2 -> 15 Hz chirp with slowly varying amplitude and offset, |Fr| <= 0.086 N*m,
    so the 17 ms yaw transient (a1) and several rate levels (a2 vs a3) are both seen."""
    dt = 1e-3
    t = np.arange(0.0, 30.0, dt)
    knots = [(0, 0), (0.5, 0), (0.5, 0.9), (2.5, 0.9), (2.5, -0.6), (4.5, -0.6), (6.5, 1.1),
             (6.5, -1.1), (8, -1.1), (8, 0.4), (9.5, 0.4), (9.5, -0.9), (11, -0.9), (11, 2.5),
             (11.12, 2.5), (11.12, 0.3), (13, 0.3), (13, -2.5), (13.1, -2.5), (13.1, -0.2),
             (14.5, -0.2), (16, 1.15), (16, -1.15), (18, 0.8), (19, 0.8), (19, 0.0),
             (20, 0.0), (20, 1.0), (22, -1.0), (23, -1.0), (23, 3.0), (23.12, 3.0),
             (23.12, 0.6), (25, 0.6), (27, -0.5), (27, 0.7), (30, 0.7)]
    tk, fk = zip(*knots, strict=True)
    fu = np.interp(t, tk, fk)
    phase = 2.0 * np.pi * (0.2 * t + (15.0 - 0.2) / (2.0 * 30.0) * t**2)
    fr = 0.03 * np.sin(2 * np.pi * t / 11.0) + (0.04 + 0.03 * np.sin(2 * np.pi * t / 7.0)) \
        * np.sin(phase)
    tau = np.c_[fu, np.clip(fr, -TRUE.fr_max, TRUE.fr_max)]
    assert np.abs(tau[:, 0]).max() <= TRUE.fu_max
    X = _simulate(tau, dt, TRUE, substeps=2)
    assert np.abs(X[:, 3]).max() < TRUE.envelope().u_peak
    return np.arange(X.shape[0]) * dt, X, tau


def _slow_inputs(t: np.ndarray, seed: int) -> np.ndarray:
    """20 Hz excitation: multisines from 0.01 to 0.6 Hz (surge) and 0.013 to 0.9 Hz (yaw).
    The surge thrust varies over seconds, with a small offset, clipped to |Fu| <= 1.15 N
    (below the 1.2 N drag peak, so |u| < 0.4 m/s); the yaw-rate levels drift slowly
    over +-0.7 rad/s so a2 is seen through quasi-steady turning."""
    rng = np.random.default_rng(seed)
    fu = 0.1 + _multisine(t, [0.011, 0.023, 0.047, 0.09, 0.19, 0.37, 0.61],
                          [0.4, 0.3, 0.3, 0.25, 0.25, 0.25, 0.2], rng)
    fr = _multisine(t, [0.013, 0.029, 0.061, 0.11, 0.23, 0.47, 0.9],
                    [0.03, 0.025, 0.02, 0.015, 0.012, 0.01, 0.008], rng)
    return np.c_[np.clip(fu, -1.15, 1.15), np.clip(fr, -TRUE.fr_max, TRUE.fr_max)]


@pytest.fixture(scope="module")
def slow_record():
    """The paper's 20 Hz, 240 s, true states (noise is added per test)."""
    dt = TRUE.T
    t = np.arange(0.0, 240.0, dt)
    tau = _slow_inputs(t, seed=1)
    X = _simulate(tau, dt, TRUE, substeps=10)
    assert np.abs(X[:, 3]).max() < 0.45
    return np.arange(X.shape[0]) * dt, X, tau


def _noisy(X: np.ndarray, pos_std: float, head_std: float, seed: int):
    rng = np.random.default_rng(seed)
    n = X.shape[0]
    return (X[:, 0] + rng.normal(0.0, pos_std, n), X[:, 1] + rng.normal(0.0, pos_std, n),
            X[:, 2] + rng.normal(0.0, head_std, n))


# ---------------------------------------------------------------------------- RLS
def test_rls_agrees_with_batch_least_squares():
    rng = np.random.default_rng(11)
    n, N = 4, 300
    A = rng.normal(size=(N, n)) * np.array([1.0, 3.0, 0.2, 10.0])
    theta_true = np.array([0.5, -2.0, 4.0, 0.03])
    y = A @ theta_true + 0.05 * rng.normal(size=N)
    rls = RecursiveLeastSquares(n, p0=1e8)
    for a, b in zip(A, y, strict=True):
        rls.update(a, b)
    ref, ssr, *_ = np.linalg.lstsq(A, y, rcond=None)
    np.testing.assert_allclose(rls.theta, ref, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(rls.covariance, np.linalg.inv(A.T @ A), rtol=1e-6)
    assert rls.cost == pytest.approx(float(ssr[0]), rel=1e-6)
    assert rls.residual_variance == pytest.approx(float(ssr[0]) / (N - n), rel=1e-6)
    assert rls.n_updates == N and rls.effective_samples == pytest.approx(N)


def test_rls_default_prior_is_the_papers():
    rls = RecursiveLeastSquares(3)
    np.testing.assert_array_equal(rls.theta, np.zeros(3))
    np.testing.assert_array_equal(rls.covariance, 1e5 * np.eye(3))
    # with the paper's P0 = 1e5 I the prior is negligible on well-scaled data
    rng = np.random.default_rng(12)
    A = rng.normal(size=(200, 3))
    y = A @ np.array([1.0, -1.0, 2.0])
    for a, b in zip(A, y, strict=True):
        rls.update(a, b)
    np.testing.assert_allclose(rls.theta, [1.0, -1.0, 2.0], rtol=1e-6)


def test_rls_forgetting_tracks_a_parameter_step():
    rng = np.random.default_rng(13)
    N, k_step, lam = 600, 300, 0.95
    A = rng.normal(size=(N, 2))
    th_a, th_b = np.array([1.0, 2.0]), np.array([-0.5, 3.0])
    truth = np.where(np.arange(N)[:, None] < k_step, th_a, th_b)
    y = np.sum(A * truth, axis=1) + 0.01 * rng.normal(size=N)
    track = RecursiveLeastSquares(2, p0=1e8, forgetting=lam)
    plain = RecursiveLeastSquares(2, p0=1e8)
    err_after = []
    for k, (a, b) in enumerate(zip(A, y, strict=True)):
        track.update(a, b)
        plain.update(a, b)
        if k == k_step + 100:
            err_after.append(np.abs(track.theta - th_b).max())
    # reference: exponentially weighted batch least squares
    w = np.sqrt(lam ** np.arange(N - 1, -1, -1, dtype=float))
    ref, *_ = np.linalg.lstsq(A * w[:, None], y * w, rcond=None)
    np.testing.assert_allclose(track.theta, ref, rtol=1e-7, atol=1e-9)
    assert track.effective_samples == pytest.approx((1 - lam**N) / (1 - lam))
    # 100 samples (5 memory lengths) after the step the old value is forgotten ...
    assert err_after[0] < 0.02
    assert np.abs(track.theta - th_b).max() < 0.01
    # ... while without forgetting the estimate is the unweighted fit of both halves,
    # far from either value
    mixed, *_ = np.linalg.lstsq(A, y, rcond=None)
    np.testing.assert_allclose(plain.theta, mixed, rtol=1e-7, atol=1e-9)
    assert np.abs(plain.theta - th_b).max() > 0.3 and np.abs(plain.theta - th_a).max() > 0.3


@pytest.mark.parametrize("kwargs, match", [
    ({"forgetting": 0.0}, "forgetting"),
    ({"forgetting": 1.5}, "forgetting"),
    ({"forgetting": float("nan")}, "forgetting"),
    ({"p0": -1.0}, "positive definite"),
    ({"p0": np.ones((2, 2))}, "shape"),
])
def test_rls_rejects_bad_construction(kwargs, match):
    with pytest.raises(ValueError, match=match):
        RecursiveLeastSquares(3, **kwargs)


def test_rls_rejects_bad_samples():
    rls = RecursiveLeastSquares(3)
    with pytest.raises(ValueError, match="3 elements"):
        rls.update([1.0, 2.0], 1.0)
    with pytest.raises(ValueError, match="finite"):
        rls.update([1.0, 2.0, 3.0], float("inf"))
    with pytest.raises(ValueError, match="positive int"):
        RecursiveLeastSquares(0)


# ------------------------------------------------------------------- differencing
@pytest.mark.parametrize("u_true", [0.3, -0.25])
def test_differenced_rates_on_a_circle(u_true):
    """Constant surge speed and turn rate: the heading-signed chord, scaled to the arc,
    gives u exactly; the unwrapped heading difference gives r across the +-pi wrap."""
    r_true, dt, th0 = 0.7, 0.05, 2.9
    t = 0.3 + dt * np.arange(200)
    th = th0 + r_true * (t - t[0])
    R = u_true / r_true
    x = 1.0 + R * (np.sin(th) - np.sin(th0))
    y = 2.0 - R * (np.cos(th) - np.cos(th0))
    wrapped = np.angle(np.exp(1j * th))
    for mode in ("projection", "distance"):
        d = differenced_rates(t, x, y, wrapped, surge_speed=mode)
        np.testing.assert_allclose(d.u, u_true, rtol=1e-12)
        np.testing.assert_allclose(d.r, r_true, rtol=1e-12)
        np.testing.assert_allclose(d.du_dt, 0.0, atol=1e-9)
        np.testing.assert_allclose(d.dr_dt, 0.0, atol=1e-9)
        np.testing.assert_allclose(d.t_mid, t[:-1] + dt / 2)


def test_differenced_rates_uniform_acceleration():
    """Straight run with u = u0 + a t: interval means equal u at the midpoints and the
    difference of consecutive means equals a, on an uneven time grid too."""
    rng = np.random.default_rng(14)
    t = np.cumsum(rng.uniform(0.04, 0.06, 100))
    u0, a, psi = -0.1, 0.2, -1.1
    s = u0 * t + 0.5 * a * t**2
    d = differenced_rates(t, 3.0 + s * np.cos(psi), -1.0 + s * np.sin(psi),
                          np.full_like(t, psi))
    np.testing.assert_allclose(d.u, u0 + a * d.t_mid, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(d.du_dt, a, rtol=1e-8)
    np.testing.assert_allclose(d.r, 0.0, atol=1e-12)
    np.testing.assert_array_equal(d.t_acc, t[1:-1])


# -------------------------------------------------------------------- full chain
def test_identify_recovers_all_six_from_1khz_noise_free_data(fast_record):
    t, X, tau = fast_record
    res = identify(t, X[:, 0], X[:, 1], X[:, 2], tau, window_s=0.1, rate_smoothing_s=0.0)
    err = _rel_err(res)
    print("1 kHz noise-free relative errors [%]:",
          {k: round(100 * v, 5) for k, v in err.items()})
    for k in NAMES:
        assert abs(err[k]) < 0.01, (k, err[k])
    assert res.excitation_ok and res.poorly_determined == () and res.warnings == ()
    for fit in (res.surge, res.yaw):
        assert fit.r2 > 0.999999 and fit.nrmse < 1e-4
        np.testing.assert_allclose(fit.theta_history[-1], fit.theta)
        assert fit.row_times[-1] <= t[-1]


@pytest.mark.parametrize("pos_std, head_deg, seed", [(0.002, 0.2, 21), (0.005, 0.5, 22)])
def test_identify_at_20hz_with_camera_noise(slow_record, pos_std, head_deg, seed):
    t, X, tau = slow_record
    x, y, th = _noisy(X, pos_std, math.radians(head_deg), seed)
    res = identify(t, x, y, th, tau)
    err = _rel_err(res)
    z = {k: (res.values[k] - getattr(TRUE, k)) / res.std[k] for k in NAMES}
    print(f"20 Hz, {pos_std * 1e3:.0f} mm / {head_deg} deg: error [%]",
          {k: round(100 * v, 2) for k, v in err.items()},
          "std [%]", {k: round(100 * res.std[k] / abs(getattr(TRUE, k)), 2) for k in NAMES},
          "flagged", res.poorly_determined)
    for k in ("b1", "b2", "b3", "a2"):
        assert abs(err[k]) < 0.05, (k, err[k])
        assert k not in res.poorly_determined
    for k in ("a1", "a3"):  # honest: within 3 reported sigma, or flagged
        assert abs(z[k]) <= 3.0 or k in res.poorly_determined, (k, err[k], z[k])
    # a3 r|r| is 0.2 % of the yaw drag: at 20 Hz it cannot be resolved and says so
    assert "a3" in res.poorly_determined
    assert res.yaw.rel_std[2] > 0.2
    # the noise was found in the data (projected position noise, heading noise)
    assert res.surge.noise_std == pytest.approx(pos_std, rel=0.15)
    assert res.yaw.noise_std == pytest.approx(math.radians(head_deg), rel=0.15)
    assert res.excitation_ok


def test_noise_handling_is_what_removes_the_bias(slow_record):
    """Two design choices, measured against their alternative (5 mm, 0.5 deg, mean of four
    noise draws): the errors-in-variables compensation removes the shrinkage of b1 with
    short windows, and the heading projection avoids the |dp| bias of the paper's distance."""
    t, X, tau = slow_record
    draws = [_noisy(X, 0.005, math.radians(0.5), 50 + i) for i in range(4)]

    def mean_err(name, **kw):
        return float(np.mean([_rel_err(identify(t, *d, tau, **kw))[name] for d in draws]))

    off = mean_err("b1", window_s=1.0, noise_compensation="off")
    on = mean_err("b1", window_s=1.0)
    print(f"b1 error, W = 1 s: uncompensated {100 * off:.1f} %, compensated {100 * on:.1f} %")
    assert off < -0.06 and abs(on) < 0.03
    dist = mean_err("b2", surge_speed="distance")
    proj = mean_err("b2")
    print(f"b2 error: |dp| signed {100 * dist:.1f} %, projection {100 * proj:.2f} %")
    assert dist < -0.15 and abs(proj) < 0.01


def test_identify_tracks_a_changed_model_with_forgetting():
    """Online use: the surge damping doubles halfway; with a per-sample forgetting factor
    of 0.995 (memory 10 s at 20 Hz) the final estimate is the new model's."""
    dt = TRUE.T
    t = np.arange(0.0, 240.0, dt)
    tau = _slow_inputs(t, seed=5)
    half = t.size // 2
    changed = TRUE.replace(b2=2.0 * TRUE.b2, b3=2.0 * TRUE.b3)
    X1 = _simulate(tau[:half], dt, TRUE, substeps=10)
    X2 = _simulate(tau[half:], dt, changed, substeps=10, x0=X1[-1])
    X = np.vstack([X1, X2[1:]])
    tt = np.arange(X.shape[0]) * dt
    res = identify(tt, X[:, 0], X[:, 1], X[:, 2], tau, forgetting=0.995)
    np.testing.assert_allclose(res.surge.theta, [changed.b1, changed.b2, changed.b3],
                               rtol=0.01)
    # just before the change the online estimate was the old model's
    k = int(np.searchsorted(res.surge.row_times, t[half]) - 1)
    np.testing.assert_allclose(res.surge.theta_history[k], [TRUE.b1, TRUE.b2, TRUE.b3],
                               rtol=0.01)


def test_constant_inputs_are_flagged_as_lacking_excitation():
    dt = TRUE.T
    t = np.arange(0.0, 60.0, dt)
    tau = np.c_[np.full(t.size, 0.8), np.full(t.size, 0.03)]
    X = _simulate(tau, dt, TRUE, substeps=10)
    tt = np.arange(X.shape[0]) * dt
    res = identify(tt, X[:, 0], X[:, 1], X[:, 2], tau)
    assert not res.excitation_ok
    assert res.surge.condition > 1e3 and res.yaw.condition > 1e3
    assert any("surge: the data lack excitation" in w and "b2, b3" in w for w in res.warnings)
    assert any("yaw: the data lack excitation" in w for w in res.warnings)
    assert set(res.poorly_determined) == set(NAMES)


# ------------------------------------------------------------------------ export
def test_result_to_model_params_and_flat(fast_record, slow_record):
    t, X, tau = fast_record
    res = identify(t, X[:, 0], X[:, 1], X[:, 2], tau, window_s=0.1, rate_smoothing_s=0.0)
    base = ModelParams(a1=1.0, a2=1.0, a3=0.0, b1=1.0, b2=1.0, b3=0.0, fu_max=2.0)
    p = res.to_model_params(base)
    for k in NAMES:
        assert getattr(p, k) == res.values[k]
    assert p.fu_max == 2.0 and p.drag == "literal"
    flat = res.to_flat()
    assert flat["model.drag"] == "literal"
    assert set(flat) == {f"model.{k}" for k in NAMES} | {"model.drag"}
    assert ModelParams.from_flat(flat) == ModelParams().replace(**res.values)
    # the literal (falling) quadratic surge drag has no 'fossen' representation
    with pytest.raises(IdentificationError, match="fossen"):
        res.to_model_params(base.replace(drag="fossen"))
    # poorly determined estimates can be left at the base values
    ts, Xs, taus = slow_record
    noisy = identify(ts, *_noisy(Xs, 0.003, math.radians(0.3), 31), taus)
    assert "a3" in noisy.poorly_determined
    kept = noisy.to_model_params(ModelParams(), skip_poorly_determined=True)
    assert kept.a3 == ModelParams().a3 and kept.b2 == noisy.values["b2"]


def test_fossen_drag_is_identified_and_exported(slow_record):
    """Data from the 'fossen' reading (quadratic terms always damp): the fit finds positive
    u|u| and r|r| coefficients and exports them in that reading's sign convention."""
    _, _, tau = slow_record
    fossen = TRUE.replace(drag="fossen")
    dt = TRUE.T
    X = _simulate(tau, dt, fossen, substeps=10)
    t = np.arange(X.shape[0]) * dt
    res = identify(t, X[:, 0], X[:, 1], X[:, 2], tau)
    assert res.values["b3"] == pytest.approx(fossen.b3_eff, rel=0.01)
    p = res.to_model_params(ModelParams(drag="fossen"))
    assert p.b3 < 0.0 and p.b3_eff == pytest.approx(fossen.b3_eff, rel=0.01)
    assert p.b2 == pytest.approx(fossen.b2, rel=0.01)
    assert res.to_flat("fossen")["model.b3"] == p.b3


# ------------------------------------------------------------------- bad input
def _short_record(n=400):
    t = 0.05 * np.arange(n)
    return t, 0.1 * t, np.zeros(n), np.zeros(n), np.zeros((n - 1, 2))


@pytest.mark.parametrize("mutate, match", [
    (lambda r: (r[0], r[1][:-1], *r[2:]), "x_pos has"),
    (lambda r: (r[0][::-1], *r[1:]), "strictly increasing"),
    (lambda r: (*r[:4], np.zeros((10, 2))), "tau must have shape"),
    (lambda r: (*r[:4], np.zeros((r[0].size - 1, 3))), "tau must have shape"),
    (lambda r: (r[0], np.where(r[0] > 1, np.nan, r[1]), *r[2:]), "non-finite"),
    (lambda r: tuple(a[:50] for a in r[:4]) + (r[4][:49],), "record too short"),
])
def test_identify_rejects_bad_input(mutate, match):
    with pytest.raises(IdentificationError, match=match):
        identify(*mutate(_short_record()))


def test_settings_are_validated():
    with pytest.raises(ConfigError, match="forgetting"):
        identify(*_short_record(), forgetting=0.0)
    with pytest.raises(ConfigError, match="unknown identification setting"):
        identify(*_short_record(), window=1.0)
    with pytest.raises(ConfigError, match="noise_compensation"):
        IdentificationSettings(noise_compensation="auto")
    s = IdentificationSettings.from_flat({"identification.window_s": 1.5, "model.a1": 0.1})
    assert s.window_s == 1.5 and s.p0 == 1e5 and s.forgetting == 1.0
    with pytest.raises(ConfigError, match="unknown parameter 'identification.foo'"):
        IdentificationSettings.from_flat({"identification.foo": 1})
