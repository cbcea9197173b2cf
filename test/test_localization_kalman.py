"""EKF over [x, y, theta, u, r]: convergence on simulated runs, gating, ordering, yaw wrap."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bsr_localization.detection import CameraFix
from bsr_localization.kalman import LocalizationSettings, PoseEKF, arc_step, wrap_angle
from bsr_model.config import ConfigError
from bsr_model.dynamics import rk4_step
from bsr_model.params import ModelParams

T = 0.05
FIX_STD = 0.01  # camera fix noise per axis [m]
YAW_STD = 0.01
RATE_STD = 0.02


def _rms(a: list[float] | np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(a))))


def _fix(x: float, y: float, yaw: float | None = None, std: float = FIX_STD) -> CameraFix:
    return CameraFix(x, y, yaw, np.diag([std**2, std**2, 0.03**2 if yaw is not None else 1e6]))


def _tau(t: float) -> np.ndarray:
    return np.array([0.9 + 0.3 * math.sin(0.2 * t), 0.004 * math.sin(0.3 * t)])


def _simulate(n: int, seed: int, x0=(0.5, 0.5, 0.3, 0.0, 0.0)):
    """True states at k*T and noisy measurements (rk4 plant, the identified model)."""
    p = ModelParams()
    rng = np.random.default_rng(seed)
    xs = [np.array(x0, float)]
    for k in range(n):
        xs.append(rk4_step(xs[-1], _tau(k * T), T, p))
    xs = np.array(xs)
    fixes = xs[:, :2] + rng.normal(0.0, FIX_STD, (n + 1, 2))
    yaw = np.array([wrap_angle(v) for v in xs[:, 2] + rng.normal(0.0, YAW_STD, n + 1)])
    rate = xs[:, 4] + rng.normal(0.0, RATE_STD, n + 1)
    return xs, fixes, yaw, rate


@pytest.mark.parametrize("model", ["kinematic", "dynamic"])
def test_tracks_simulated_run_below_fix_noise(model: str) -> None:
    n = 800  # 40 s
    xs, fixes, yaw, rate = _simulate(n, seed=3)
    ekf = PoseEKF(LocalizationSettings(process_model=model))
    # start from a wrong state with an honest covariance: 0.2 m, 0.5 rad, 0.1 m/s off
    ekf.reset(0.0, xs[0] + [0.2, -0.15, 0.5, 0.1, 0.0], np.diag([0.1, 0.1, 1.0, 0.05, 0.1]))
    pos_err, raw_err, yaw_err, u_err = [], [], [], []
    for k in range(1, n + 1):
        t = k * T
        ekf.set_input((k - 1) * T, _tau((k - 1) * T))
        ekf.update_imu(t, yaw[k], rate[k])
        est = ekf.update_camera(t, _fix(*fixes[k]))
        assert est is not None and est.t == pytest.approx(t)
        if t > 5.0:
            pos_err.append(np.hypot(*(est.state[:2] - xs[k, :2])))
            raw_err.append(np.hypot(*(fixes[k] - xs[k, :2])))
            yaw_err.append(est.state[2] - xs[k, 2])
            u_err.append(est.state[3] - xs[k, 3])
    assert _rms(pos_err) < 0.6 * _rms(raw_err)  # measured about 0.4x (6 vs 14 mm)
    assert _rms(yaw_err) < 0.01
    assert _rms(u_err) < 0.05
    assert ekf.counts["camera_accepted"] >= n - 5


def test_filter_converges_from_a_wrong_start() -> None:
    n = 200
    xs, fixes, yaw, rate = _simulate(n, seed=4)
    ekf = PoseEKF()
    ekf.reset(0.0, xs[0] + [0.3, 0.3, -0.6, 0.15, 0.0], np.diag([0.2, 0.2, 1.0, 0.05, 0.1]))
    for k in range(1, n + 1):
        ekf.update_imu(k * T, yaw[k], rate[k])
        est = ekf.update_camera(k * T, _fix(*fixes[k]))
    assert est is not None
    assert np.hypot(*(est.state[:2] - xs[n, :2])) < 0.02
    assert abs(est.state[2] - xs[n, 2]) < 0.02


def _run_straight(ekf: PoseEKF, seconds: float, seed: int = 0) -> tuple[float, np.ndarray]:
    """A robot at 0.1 m/s along +x from (0.5, 1.0); returns the last time and true state."""
    rng = np.random.default_rng(seed)
    x = np.array([0.5, 1.0, 0.0, 0.1, 0.0])
    k = 0
    while k * T < seconds:
        k += 1
        x = np.array([0.5 + 0.1 * k * T, 1.0, 0.0, 0.1, 0.0])
        ekf.update_imu(k * T, rng.normal(0.0, YAW_STD), rng.normal(0.0, RATE_STD))
        ekf.update_camera(k * T, _fix(x[0] + rng.normal(0, FIX_STD), x[1] + rng.normal(0, FIX_STD)))
    return k * T, x


def test_outlier_is_gated_and_counted() -> None:
    ekf = PoseEKF()
    t, x = _run_straight(ekf, 3.0)
    before = ekf.estimate()
    assert before is not None
    est = ekf.update_camera(t + T, _fix(x[0] + 0.1 * T + 0.3, x[1] - 0.2))
    assert est is not None and est.status == "rejected"
    assert est.nis is not None and est.nis > 100.0
    assert ekf.counts["camera_rejected"] == 1
    # the rejected fix only advanced the state by prediction (estimated speed * 50 ms)
    assert est.state[0] - before.state[0] == pytest.approx(before.state[3] * T, abs=1e-4)
    assert abs(est.state[1] - before.state[1]) < 1e-4
    ok = ekf.update_camera(t + 2 * T, _fix(x[0] + 0.2 * T, x[1]))
    assert ok is not None and ok.status == "accepted"


def test_out_of_order_measurement_is_dropped() -> None:
    ekf = PoseEKF()
    t, x = _run_straight(ekf, 1.0)
    before = ekf.estimate()
    assert before is not None
    est = ekf.update_camera(t - 0.02, _fix(x[0], x[1]))
    assert est is not None and est.status == "dropped"
    imu = ekf.update_imu(t - 0.5, 0.0, 0.0)
    assert imu is not None and imu.status == "dropped"
    assert ekf.counts["camera_dropped"] == 1 and ekf.counts["imu_dropped"] == 1
    after = ekf.estimate()
    assert after is not None and after.t == before.t
    np.testing.assert_array_equal(after.state, before.state)
    np.testing.assert_array_equal(after.covariance, before.covariance)
    # a measurement with the same stamp as the last one is not out of order
    same = ekf.update_imu(t, 0.0, 0.0)
    assert same is not None and same.status == "accepted"


def test_missed_detections_only_predict() -> None:
    ekf = PoseEKF()
    t, x = _run_straight(ekf, 3.0)
    last = ekf.estimate()
    assert last is not None
    var = []
    for k in range(1, 21):  # one second without a camera fix
        est = ekf.predict(t + k * T)
        assert est is not None and est.status == "predicted"
        var.append(est.covariance[0, 0])
        # dead reckoning along the estimated arc (heading, speed and turn rate held)
        np.testing.assert_allclose(est.state, arc_step(last.state, k * T)[0], atol=1e-12)
    assert np.all(np.diff(var) > 0)  # uncertainty grows while no fix arrives
    assert ekf.time == t  # forecasting does not move the filter
    est = ekf.update_camera(t + 1.0, _fix(x[0] + 0.1, x[1]))
    assert est is not None and est.status == "accepted"
    assert est.covariance[0, 0] < var[-1]


@pytest.mark.parametrize("model", ["kinematic", "dynamic"])
def test_heading_stays_continuous_across_pi(model: str) -> None:
    # steady turn: u = 0.1 m/s, r = 0.5 rad/s for 30 s, i.e. 2.4 turns through +-pi
    p = ModelParams()
    u, r = 0.1, 0.5
    tau = np.array([p.b2 * u + p.b3_eff * u * abs(u), p.a2 * r + p.a3_eff * r * abs(r)])
    rng = np.random.default_rng(7)
    ekf = PoseEKF(LocalizationSettings(process_model=model))
    th0 = 3.0
    cx, cy = 1.75, 1.25
    rad = u / r

    def truth(t: float) -> np.ndarray:
        th = th0 + r * t
        return np.array([cx + rad * math.sin(th), cy - rad * math.cos(th), th, u, r])

    ekf.set_input(0.0, tau)
    errs, thetas = [], []
    for k in range(0, 601):
        t = k * T
        x = truth(t)
        ekf.update_imu(t, wrap_angle(x[2] + rng.normal(0, YAW_STD)), r + rng.normal(0, RATE_STD))
        est = ekf.update_camera(t, _fix(x[0] + rng.normal(0, FIX_STD),
                                        x[1] + rng.normal(0, FIX_STD),
                                        wrap_angle(x[2] + rng.normal(0, 0.03))))
        if est is not None:
            thetas.append(est.state[2])
            if t > 3.0:
                errs.append(est.state[2] - x[2])
    assert ekf.counts["camera_rejected"] == 0 and ekf.counts["imu_rejected"] == 0
    assert thetas[-1] == pytest.approx(th0 + r * 30.0, abs=0.05)  # unwrapped: about 18 rad
    assert np.all(np.diff(thetas[10:]) > 0)  # no 2 pi jumps
    assert _rms(errs) < 0.01


def test_arc_step_matches_the_circle_and_its_jacobian() -> None:
    x = np.array([1.0, 2.0, 0.7, 0.3, 0.4])
    dt = 0.8
    xn, F = arc_step(x, dt)
    # analytic circle of radius u/r about the turning centre
    rad = x[3] / x[4]
    c = x[:2] + rad * np.array([-math.sin(x[2]), math.cos(x[2])])
    th1 = x[2] + x[4] * dt
    np.testing.assert_allclose(xn[:2], c + rad * np.array([math.sin(th1), -math.cos(th1)]),
                               atol=1e-12)
    assert xn[2] == pytest.approx(th1)
    # Jacobian against central differences, both branches (turning and straight)
    for xx in (x, np.array([1.0, 2.0, 0.7, 0.3, 1e-6])):
        _, F = arc_step(xx, dt)
        num = np.zeros((5, 5))
        for j in range(5):
            h = np.zeros(5)
            h[j] = 1e-6
            num[:, j] = (arc_step(xx + h, dt)[0] - arc_step(xx - h, dt)[0]) / 2e-6
        np.testing.assert_allclose(F, num, atol=1e-6)


def test_first_fix_initializes_with_the_imu_heading() -> None:
    ekf = PoseEKF()
    assert ekf.predict(1.0) is None
    assert ekf.update_imu(0.0, yaw=2.0, yaw_rate=0.1) is None
    est = ekf.update_camera(0.05, _fix(1.0, 1.5))
    assert est is not None and est.status == "initialized"
    np.testing.assert_allclose(est.state, [1.0, 1.5, 2.0, 0.0, 0.1])
    assert est.covariance[0, 0] == pytest.approx(FIX_STD**2)


def test_reinitializes_after_a_run_of_rejections() -> None:
    ekf = PoseEKF(LocalizationSettings(reinit_after_rejections=5))
    t, x = _run_straight(ekf, 2.0)
    # the robot is lifted and put down 1 m away: the gate refuses, then the filter restarts
    for k in range(1, 6):
        est = ekf.update_camera(t + k * T, _fix(2.5, 2.0))
    assert est is not None and est.status == "initialized"
    assert ekf.counts["camera_rejected"] == 5 and ekf.counts["reinitialized"] == 1
    np.testing.assert_allclose(est.state[:2], [2.5, 2.0])


def test_settings_are_validated() -> None:
    with pytest.raises(ConfigError, match="localization.gate_probability"):
        LocalizationSettings(gate_probability=1.5)
    with pytest.raises(ConfigError, match="localization.process_model"):
        LocalizationSettings.from_flat({"localization.process_model": "magic"})
    with pytest.raises(ConfigError, match="unknown parameter 'localization.gate'"):
        LocalizationSettings.from_flat({"localization.gate": 0.9})
    s = LocalizationSettings.from_flat({"localization.accel_noise": 0.1, "camera.fx": 500.0})
    assert s.accel_noise == 0.1


def test_bad_input_is_refused() -> None:
    ekf = PoseEKF()
    with pytest.raises(ValueError, match="finite"):
        ekf.update_camera(0.0, _fix(float("nan"), 1.0))
    with pytest.raises(ValueError, match="yaw, yaw_rate or both"):
        ekf.update_imu(0.0)
    with pytest.raises(ValueError, match="tau"):
        ekf.set_input(0.0, [1.0])
    with pytest.raises(ValueError, match="time"):
        ekf.predict(float("inf"))


@pytest.mark.parametrize("model", ["kinematic", "dynamic"])
def test_prefetched_time_updates_give_the_same_estimates(model: str) -> None:
    """A filter that prefetches each time update (at the IMU stamp, before the reading is
    fused, and sometimes for a stamp that then does not come, or before its input changes)
    gives bit for bit the estimates of one that does not."""
    n = 120
    xs, fixes, yaw, rate = _simulate(n, seed=5)
    plain = PoseEKF(LocalizationSettings(process_model=model))
    ahead = PoseEKF(LocalizationSettings(process_model=model))
    for ekf in (plain, ahead):
        ekf.reset(0.0, xs[0], np.diag([0.01, 0.01, 0.01, 0.01, 0.01]))
    for k in range(1, n + 1):
        t = k * T
        if k % 7 == 3:
            ahead.prefetch(t + 0.013)  # a stamp that does not come: wasted, never used
        if k % 5 == 0:
            ahead.prefetch(t)  # before the input of this interval arrives: must not be used
        for ekf in (plain, ahead):
            ekf.set_input((k - 1) * T, _tau((k - 1) * T))
        ahead.prefetch(t)
        assert ahead.predict(t).state.tobytes() == plain.predict(t).state.tobytes()
        a, b = ahead.update_imu(t, yaw[k], rate[k]), plain.update_imu(t, yaw[k], rate[k])
        assert a.state.tobytes() == b.state.tobytes()
        assert a.covariance.tobytes() == b.covariance.tobytes()
        if k % 11 == 0:
            continue  # a missed detection
        a, b = ahead.update_camera(t, _fix(*fixes[k])), plain.update_camera(t, _fix(*fixes[k]))
        assert a.state.tobytes() == b.state.tobytes()
        assert a.covariance.tobytes() == b.covariance.tobytes()


def test_kinematic_process_noise_is_van_loans_block_exponential() -> None:
    """The closed-form Qd equals Van Loan's (expm of [[-A, Qc], [0, A^T]] dt) and the direct
    quadrature of exp(A s) Qc exp(A s)^T, over headings, speeds and steps."""
    import scipy.integrate
    import scipy.linalg

    from bsr_localization.kalman import kinematic_process_noise

    rng = np.random.default_rng(3)
    for _ in range(200):
        th, u = rng.uniform(-4.0, 4.0), rng.normal(0.0, 0.5)
        dt = float(rng.choice([1e-4, 0.01, 0.05, 0.2, 1.0]))
        qc = tuple(float(v) for v in 10.0 ** rng.uniform(-6.0, 0.0, 5))
        A = np.zeros((5, 5))
        A[0, 2], A[0, 3] = -u * math.sin(th), math.cos(th)
        A[1, 2], A[1, 3] = u * math.cos(th), math.sin(th)
        A[2, 4] = 1.0
        Qc = np.diag(qc)
        M = np.zeros((10, 10))
        M[:5, :5], M[:5, 5:], M[5:, 5:] = -A, Qc, A.T
        E = scipy.linalg.expm(M * dt)
        ref = E[5:, 5:].T @ E[:5, 5:]
        got = kinematic_process_noise(th, u, qc, dt)
        np.testing.assert_allclose(got, got.T, rtol=0, atol=0)
        np.testing.assert_allclose(got, 0.5 * (ref + ref.T), rtol=1e-9,
                                   atol=1e-12 * np.abs(ref).max())
    # one case by quadrature, independent of both
    th, u, dt, qc = 0.7, 0.3, 0.5, (1e-3, 2e-3, 3e-3, 4e-2, 5e-2)
    A = np.zeros((5, 5))
    A[0, 2], A[0, 3], A[1, 2], A[1, 3], A[2, 4] = (-u * math.sin(th), math.cos(th),
                                                   u * math.cos(th), math.sin(th), 1.0)
    quad, _ = scipy.integrate.quad_vec(
        lambda s: scipy.linalg.expm(A * s) @ np.diag(qc) @ scipy.linalg.expm(A * s).T, 0.0, dt)
    np.testing.assert_allclose(kinematic_process_noise(th, u, qc, dt), quad, rtol=1e-10,
                               atol=1e-15)
