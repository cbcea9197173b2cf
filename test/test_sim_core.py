"""Simulator core: plant against RK4 and analytic steady states, disturbance and IMU
statistics, seeded determinism, divergence handling, settings validation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bsr_model.config import ConfigError
from bsr_model.dynamics import ModelDivergence, rk4_step
from bsr_model.params import ModelParams
from bsr_sim.sim_core import SimNodeSettings, SimSettings, Simulator, wrap_angle
from bsr_thrusters.geometry import DEFAULT_LEVER_ARM_M, ThrusterGeometry

QUIET = SimSettings(yaw_noise_std_rad=0.0, yaw_rate_noise_std_radps=0.0)


def hand_wrench(t: np.ndarray) -> np.ndarray:
    """Default layout decoded by hand: all jets along +x, thruster_1/2 on the left
    (y = +l), thruster_3/4 on the right (y = -l): Fu = sum T, Fr = l (T3 + T4 - T1 - T2)."""
    lv = DEFAULT_LEVER_ARM_M
    return np.array([t.sum(), lv * (t[2] + t[3] - t[0] - t[1])])


def test_matches_rk4_exactly_without_disturbances():
    p = ModelParams()
    x0 = [0.3, -0.2, 0.7, 0.05, -0.1]
    sim = Simulator(p, QUIET.replace(initial_state=x0, substeps=7))
    rng = np.random.default_rng(1)
    x = np.array(x0)
    for _ in range(200):
        thrusts = rng.uniform(-0.3, 0.3, 4)
        sim.make_step(thrusts)
        tau = sim.ground_truth().tau
        np.testing.assert_allclose(tau, hand_wrench(thrusts), rtol=0, atol=1e-15)
        x = rk4_step(x, tau, p.T, p, substeps=7)
        np.testing.assert_array_equal(sim.state, x)
    assert sim.k == 200
    assert sim.t == pytest.approx(10.0, abs=1e-12)
    gt = sim.ground_truth()
    assert gt.k == 200 and gt.t == sim.t
    # the IMU without noise reads the true (wrapped) yaw and yaw rate
    yaw, rate = sim.imu()
    assert yaw == pytest.approx(wrap_angle(x[2]), abs=1e-12)
    assert rate == pytest.approx(x[4], abs=1e-15)


def test_steady_surge_and_yaw_match_the_analytic_equilibrium():
    # Fu = 1 N below the literal drag peak (1.2 N): b2 u + b3 u|u| = Fu, smaller root
    p = ModelParams()
    sim = Simulator(p, QUIET)
    thrusts = np.array([0.25, 0.25, 0.25, 0.25]) + np.array([-1, -1, 1, 1]) * 0.01
    fu, fr = hand_wrench(thrusts)
    c = -p.b3
    u_ss = (p.b2 - math.sqrt(p.b2**2 - 4 * c * fu)) / (2 * c)
    # a2 r + a3 r|r| = Fr (r > 0 here)
    r_ss = (p.a2 - math.sqrt(p.a2**2 - 4 * (-p.a3) * fr)) / (2 * (-p.a3))
    for _ in range(200):  # 10 s >> b1/b2 = 0.09 s and a1/a2 = 0.017 s
        sim.make_step(thrusts)
    assert sim.state[3] == pytest.approx(u_ss, rel=1e-9)
    assert sim.state[4] == pytest.approx(r_ss, rel=1e-9)


def test_constant_current_drifts_a_robot_at_rest():
    s = QUIET.replace(disturbance=True, current_mean_mps=[0.1, -0.05], current_std_mps=0.0,
                      wave_force_rms_n=0.0, wave_moment_rms_nm=0.0)
    sim = Simulator(ModelParams(), s)
    for _ in range(100):
        sim.make_step(np.zeros(4))
    assert sim.state == pytest.approx([0.5, -0.25, 0.0, 0.0, 0.0], abs=1e-12)


def test_current_is_a_gauss_markov_process_with_the_set_statistics():
    mean, std, tau = np.array([0.05, -0.02]), 0.03, 1.0
    s = QUIET.replace(disturbance=True, current_mean_mps=mean, current_std_mps=std,
                      current_tau_s=tau, wave_force_rms_n=0.0, wave_moment_rms_nm=0.0,
                      substeps=1, seed=4)
    sim = Simulator(ModelParams(), s)
    n = 20000  # 1000 s = 1000 correlation times
    cur = np.empty((n, 2))
    for k in range(n):
        sim.make_step(np.zeros(4))
        cur[k] = sim.ground_truth().current_mps
    np.testing.assert_allclose(cur.mean(axis=0), mean, atol=0.2 * std)
    np.testing.assert_allclose(cur.std(axis=0), std, rtol=0.1)
    lag = round(tau / sim.T)  # autocorrelation at one correlation time: e^-1
    d = cur - cur.mean(axis=0)
    rho = (d[:-lag] * d[lag:]).mean(axis=0) / d.var(axis=0)
    np.testing.assert_allclose(rho, math.exp(-1.0), atol=0.08)
    # the robot at rest drifts with the integral of the current
    assert sim.state[:2] == pytest.approx(cur.sum(axis=0) * sim.T, abs=1e-9)


def test_single_wave_component_forces_the_linear_surge_response():
    p = ModelParams()
    rms, period = 0.02, 2.0
    s = QUIET.replace(disturbance=True, current_std_mps=0.0, wave_force_rms_n=rms,
                      wave_moment_rms_nm=0.0, wave_period_s=period, wave_components=1)
    sim = Simulator(p, s)
    n = 800  # 40 s = 20 periods
    wave, u = np.empty(n), np.empty(n)
    for k in range(n):
        sim.make_step(np.zeros(4))
        wave[k] = sim.ground_truth().wave[0]
        u[k] = sim.state[3]
    assert np.sqrt(np.mean(wave**2)) == pytest.approx(rms, rel=1e-3)
    spec = np.abs(np.fft.rfft(wave))
    freqs = np.fft.rfftfreq(n, sim.T)
    assert freqs[np.argmax(spec)] == pytest.approx(1.0 / period, abs=1e-9)
    # small u: b1 du/dt + b2 u = F  ->  |u| / |F| = 1 / |b2 + i w b1|
    w = 2 * math.pi / period
    expected = rms * math.sqrt(2) / abs(complex(p.b2, w * p.b1))
    steady = u[n // 2:]
    assert (steady.max() - steady.min()) / 2 == pytest.approx(expected, rel=0.03)


def test_multi_component_wave_has_the_set_rms():
    s = QUIET.replace(disturbance=True, current_std_mps=0.0, wave_force_rms_n=0.05,
                      wave_moment_rms_nm=0.002, wave_period_s=2.0, wave_components=3,
                      seed=9)
    sim = Simulator(ModelParams(), s)
    t = np.arange(0, 2000, 0.05)
    w = np.array([sim.wave(tk) for tk in t])
    np.testing.assert_allclose(np.sqrt(np.mean(w**2, axis=0)), [0.05, 0.002], rtol=0.03)
    assert np.max(np.abs(w[:, 0])) <= 0.05 * math.sqrt(2.0 / 3.0) * 3 + 1e-12


def test_imu_noise_and_bias_statistics_and_wrapping():
    s = SimSettings(yaw_noise_std_rad=0.02, yaw_bias_rad=0.05, yaw_rate_noise_std_radps=0.1,
                    yaw_rate_bias_radps=-0.03, seed=11, substeps=2)
    sim = Simulator(ModelParams(), s)
    thrusts = np.array([-0.5, -0.5, 0.5, 0.5])  # turn: theta sweeps several turns
    n = 5000
    e_yaw, e_rate, yaws = np.empty(n), np.empty(n), np.empty(n)
    for k in range(n):
        sim.make_step(thrusts)
        yaw, rate = sim.imu()
        x = sim.state
        yaws[k] = yaw
        e_yaw[k] = wrap_angle(yaw - x[2])
        e_rate[k] = rate - x[4]
    assert sim.state[2] > 4 * math.pi
    assert np.all(yaws > -math.pi) and np.all(yaws <= math.pi)
    assert e_yaw.mean() == pytest.approx(0.05, abs=0.002)
    assert e_yaw.std() == pytest.approx(0.02, rel=0.05)
    assert e_rate.mean() == pytest.approx(-0.03, abs=0.006)
    assert e_rate.std() == pytest.approx(0.1, rel=0.05)


def _run(settings: SimSettings, n: int = 300) -> np.ndarray:
    sim = Simulator(ModelParams(), settings)
    rng = np.random.default_rng(123)
    rows = []
    for _ in range(n):
        sim.make_step(rng.uniform(-0.2, 0.4, 4))
        rows.append(np.concatenate([sim.state, sim.imu()]))
    return np.array(rows)


def test_same_seed_same_run_bit_for_bit_other_seed_differs():
    s = SimSettings(disturbance=True, seed=5)
    a, b = _run(s), _run(s)
    assert np.array_equal(a, b)
    c = _run(s.replace(seed=6))
    assert not np.allclose(a, c)


def test_imu_noise_does_not_depend_on_the_disturbance_switch():
    on = _run(SimSettings(disturbance=True, seed=2))
    off = _run(SimSettings(disturbance=False, seed=2))
    noise_on = np.array([wrap_angle(v) for v in on[:, 5] - on[:, 2]])
    noise_off = np.array([wrap_angle(v) for v in off[:, 5] - off[:, 2]])
    np.testing.assert_allclose(noise_on, noise_off, atol=1e-12)
    assert not np.allclose(on[:, :2], off[:, :2])


def test_runaway_stops_with_a_clear_error_and_a_finite_state():
    sim = Simulator(ModelParams(drag="literal"), QUIET)
    with pytest.raises(ModelDivergence, match="validity envelope"):
        for _ in range(2000):
            sim.make_step([0.75, 0.75, 0.75, 0.75])  # Fu = 3 N > drag peak 1.2 N
    assert np.all(np.isfinite(sim.state))
    assert sim.diverged is not None
    k = sim.k
    with pytest.raises(ModelDivergence, match="simulator stopped"):
        sim.make_step(np.zeros(4))
    assert sim.k == k


def test_fossen_drag_is_stable_at_full_thrust():
    p = ModelParams(drag="fossen")
    sim = Simulator(p, QUIET)
    for _ in range(200):
        sim.make_step([0.75, 0.75, 0.75, 0.75])
    assert sim.state[3] == pytest.approx(p.envelope().u_terminal, rel=1e-9)


def test_thrusts_are_clipped_to_each_thruster_range():
    a = Simulator(ModelParams(), QUIET)
    b = Simulator(ModelParams(), QUIET)
    a.make_step([5.0, 0.0, -4.0, 0.0])
    b.make_step([3.0, 0.0, -3.0, 0.0])
    assert np.array_equal(a.state, b.state)
    assert a.saturations == 2 and b.saturations == 0
    assert a.ground_truth().thrusts_n.tolist() == [3.0, 0.0, -3.0, 0.0]


def bits(a) -> list[str]:
    """Exact float representation (sign of zero and NaN included)."""
    return [float(v).hex() for v in np.atleast_1d(np.asarray(a, dtype=float))]


@pytest.mark.parametrize("drag", ["literal", "fossen"])
def test_step_equals_the_plain_numpy_reference_bit_for_bit(drag):
    # the reference is the step written with the public pieces (np.clip, the geometry's
    # wrench, rk4_step, the current and wave read-outs), as the simulator had it before its
    # plain-float fast path; one-way jets (t_min = 0) give thrusts of -0.0 to clip
    p = ModelParams(drag=drag)
    geo = ThrusterGeometry.from_flat({"thrusters.t_min_n": [0.0, -3.0, 0.0, -3.0],
                                      "thrusters.t_max_n": [3.0, 3.0, 0.5, 3.0]})
    settings = SimSettings(disturbance=True, seed=4, current_mean_mps=(0.01, -0.02),
                           initial_state=(1.0, 1.0, -0.0, 0.0, -0.0), substeps=6)
    sim = Simulator(p, settings, geo)
    rng = np.random.default_rng(2)
    # the IMU noise: the third stream of the seed, one pair per sample (see the module doc)
    imu_rng = np.random.default_rng(np.random.SeedSequence(4).spawn(3)[2])
    n0, n1 = imu_rng.standard_normal(2)  # (the reading at t = 0)
    assert bits(sim.imu()) == bits([wrap_angle(-0.0 + settings.yaw_noise_std_rad * n0),
                                    -0.0 + settings.yaw_rate_noise_std_radps * n1])
    x = np.array(settings.initial_state)
    saturations = 0
    for k in range(300):
        if k % 3 == 1:
            sim.prepare()  # drawing ahead (as the node does) changes nothing
        if k % 9 == 4:
            sim.prepare()
        t = rng.uniform(-0.8, 0.8, 4)
        if k % 5 == 0:
            t[rng.integers(0, 4)] = -0.0
        if k % 7 == 0:
            t[:] = 0.0
        current, wave = sim.current(), sim.wave(k * p.T + 0.5 * p.T)
        if k % 11 == 3:
            tau = np.array([0.4, -0.01])
            sim.make_step_wrench(tau)
            clipped = np.full(4, np.nan)
        else:
            clipped = np.clip(t, geo.t_min, geo.t_max)
            saturations += int(np.count_nonzero(clipped != t))
            tau = geo.wrench(clipped)
            sim.make_step(t)
        x = rk4_step(x, tau + wave, p.T, p, 6)
        x[0] += current[0] * p.T
        x[1] += current[1] * p.T
        gt = sim.ground_truth()
        assert bits(sim.state) == bits(x) == bits(gt.state)
        assert bits(gt.thrusts_n) == bits(clipped)
        assert bits(gt.tau) == bits(tau)
        assert bits(gt.current_mps) == bits(current) and bits(gt.wave) == bits(wave)
        assert gt.k == sim.k == k + 1 and gt.t == sim.t
        assert not gt.state.flags.writeable
        n0, n1 = imu_rng.standard_normal(2)
        yaw = wrap_angle(x[2] + settings.yaw_bias_rad + settings.yaw_noise_std_rad * n0)
        rate = x[4] + settings.yaw_rate_bias_radps + settings.yaw_rate_noise_std_radps * n1
        assert bits(sim.imu()) == bits([yaw, rate])
    assert sim.saturations == saturations > 0


def test_bad_inputs_are_refused():
    sim = Simulator(ModelParams(), QUIET)
    with pytest.raises(ValueError, match="shape"):
        sim.make_step([0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="finite"):
        sim.make_step([0.0, math.nan, 0.0, 0.0])
    with pytest.raises(ValueError, match="tau"):
        sim.make_step_wrench([1.0])
    assert sim.k == 0


def test_settings_are_validated_and_named():
    with pytest.raises(ConfigError, match="sim.substeps"):
        SimSettings(substeps=0)
    with pytest.raises(ConfigError, match="sim.initial_state"):
        SimSettings(initial_state=(0.0, 0.0))
    with pytest.raises(ConfigError, match="unknown parameter 'sim.disturbance.enabeld'"):
        SimSettings.from_flat({"sim.disturbance.enabeld": True})
    with pytest.raises(ConfigError, match="sim.mode"):
        SimNodeSettings.from_flat({"sim.mode": "fast"})
    flat = {"sim.seed": 3, "sim.mode": "realtime", "model.b2": 1.0, "sim.duration_s": 2}
    s = SimSettings.from_flat(flat)
    n = SimNodeSettings.from_flat(flat)
    assert s.seed == 3 and n.mode == "realtime" and n.duration_s == 2.0
    assert SimSettings.from_flat(s.to_flat()) == s
    assert n.steps(0.05) == 40 and SimNodeSettings().steps(0.05) is None


def test_initial_state_outside_the_envelope_is_refused():
    with pytest.raises(ModelDivergence):
        Simulator(ModelParams(), SimSettings(initial_state=[0, 0, 0, 5.0, 0]))
