"""Thrust <-> PWM mapping and the bench calibration tool."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from numpy.testing import assert_allclose

from bsr_model.config import ConfigError, load_ros_params
from bsr_thrusters.calibrate import isotonic_increasing, main
from bsr_thrusters.geometry import ThrusterGeometry
from bsr_thrusters.pwm import PwmMap, PwmSettings, default_table, settings_with_tables


def placeholder_thrust(p: float) -> float:
    """The documented placeholder curve: +-3.8 N * (offset beyond 25 us deadband / 375)^1.5."""
    off = abs(p - 1500.0) - 25.0
    return 0.0 if off <= 0 else float(np.sign(p - 1500.0)) * 3.8 * (off / 375.0) ** 1.5


def test_default_table_is_the_documented_placeholder():
    grid, thrust = default_table()
    assert grid[0] == 1100 and grid[-1] == 1900 and 1475 in grid and 1525 in grid
    assert_allclose(thrust, [placeholder_thrust(p) for p in grid], atol=1e-6)
    m = PwmMap()
    # exact at the grid, and between grid points within the chord error of the convex curve
    for p in range(1100, 1901, 7):
        assert m.to_thrust([p] * 4)[0] == pytest.approx(placeholder_thrust(p), abs=0.03)


def test_neutral_deadband_limits_and_monotone():
    m = PwmMap()
    assert m.to_pulse([0.0, 0.0, 0.0, 0.0]).tolist() == [1500] * 4
    assert m.to_pulse([0.004, -0.004, 0.0, -0.0]).tolist() == [1500] * 4
    assert m.neutral().tolist() == [1500] * 4
    # any real thrust jumps the deadband
    p = m.to_pulse([0.006, -0.006, 0.5, -0.5])
    assert p[0] >= 1525 and p[2] > 1525 and p[1] <= 1475 and p[3] < 1475
    # hard limits
    assert m.to_pulse([100.0, -100.0, 3.8, -3.8]).tolist() == [1900, 1100, 1900, 1100]
    assert_allclose(m.to_thrust([2500, 0, 1490, 1510]), [3.8, -3.8, 0.0, 0.0])
    # monotone both ways
    ts = np.linspace(-5, 5, 2001)
    pulses = np.array([m.to_pulse([t] * 4)[0] for t in ts])
    assert np.all(np.diff(pulses) >= 0)
    assert pulses.min() == 1100 and pulses.max() == 1900
    back = m.to_thrust(np.arange(1100, 1901)[:4])
    assert np.all(np.diff(back) >= 0)
    thrust_of = np.array([m.to_thrust([q] * 4)[0] for q in range(1100, 1901)])
    assert np.all(np.diff(thrust_of) >= 0)
    # the default table reaches the geometry's +-3 N
    g = ThrusterGeometry.default()
    assert m.covers(g.t_min, g.t_max)
    assert not m.covers([-4.0] * 4, [3.0] * 4)


def test_round_trips():
    m = PwmMap()
    # pulse -> thrust -> pulse, to the microsecond, wherever the thrust is not sent as zero
    for p in range(1100, 1901):
        t = m.to_thrust([p] * 4)
        if abs(t[0]) < m.settings.zero_thrust_n:
            continue
        assert m.to_pulse(t).tolist() == [p] * 4
    # thrust -> pulse -> thrust within half a microsecond of the steepest slope
    grid, thrust = default_table()
    slope = float(np.max(np.diff(thrust) / np.diff(grid)))  # N/us
    for t in np.linspace(-3.8, 3.8, 761):
        if abs(t) < m.settings.zero_thrust_n:
            continue
        back = m.to_thrust(m.to_pulse([t] * 4))
        assert abs(back[0] - t) <= 0.5 * slope + 1e-12


def test_per_thruster_tables():
    grid, thrust = default_table()
    weak = [0.8 * v for v in thrust]
    m = PwmMap(settings_with_tables(PwmSettings(), grid, [thrust, weak, thrust, thrust]))
    p = m.to_pulse([2.0, 2.0, -2.0, -2.0])
    assert p[1] > p[0]  # the weaker jet needs a longer pulse for the same thrust
    assert m.to_thrust(p)[1] == pytest.approx(2.0, abs=0.01)


def _reference_pulse(t: float, grid, table, s: PwmSettings) -> int:
    """The documented thrust -> pulse rule with np.interp over the table's own points on the
    requested side of the deadband (the deadband edges are grid points here, at 0 N)."""
    if abs(t) < s.zero_thrust_n or t == 0.0:
        return s.neutral_us
    g, th = np.asarray(grid), np.asarray(table)
    side = g >= s.neutral_us + s.deadband_us if t > 0 else g <= s.neutral_us - s.deadband_us
    p = float(np.interp(t, th[side], g[side]))
    return int(np.clip(np.rint(p), s.min_us, s.max_us))


@pytest.mark.parametrize("case", ["default", "per_thruster_beyond_limits"])
def test_to_pulse_equals_np_interp_of_the_table(case):
    grid, thrust = default_table()
    if case == "default":
        tables = [thrust] * 4
    else:  # a grid reaching past the hard limits (clipped) and four different curves
        grid = (1000.0, 1100.0, 1250.0, 1400.0, 1475.0, 1500.0, 1525.0, 1560.0, 1700.0,
                1900.0, 2000.0)
        base = np.array([-4.6, -3.9, -2.2, -0.7, 0.0, 0.0, 0.0, 0.13, 1.1, 3.7, 4.4])
        tables = [base.tolist(), (0.8 * base).tolist(), (1.3 * base).tolist(),
                  np.where(base > 0, 0.9 * base, 1.1 * base).tolist()]
    s = settings_with_tables(PwmSettings(), grid, tables)
    m = PwmMap(s)
    pts = [np.random.default_rng(7).uniform(-7.0, 7.0, 4000),
           np.linspace(-0.02, 0.02, 401),  # around the deadband and zero_thrust_n
           [0.0, -0.0, 5e-324, -5e-324, s.zero_thrust_n, -s.zero_thrust_n, 1e-3, -1e-3,
            20.0, -20.0, 1e300, -1e300]]
    for row in tables:  # exact table points, just beside them, and their mirror images
        r = np.asarray(row, dtype=float)
        pts += [r, -r, np.nextafter(r, np.inf), np.nextafter(r, -np.inf)]
    thrusts = np.concatenate(pts)
    thrusts = np.concatenate([thrusts, thrusts[::-1], thrusts[1:], thrusts[2:], thrusts[3:]])
    n = len(thrusts) // 4 * 4
    for quad in thrusts[:n].reshape(-1, 4):
        got = m.to_pulse(quad)
        assert got.dtype == np.int64
        want = [_reference_pulse(float(t), grid, tables[i], s) for i, t in enumerate(quad)]
        assert got.tolist() == want, quad.tolist()
    assert m.to_pulse([0.01, -0.01, 0.5, -0.5]).tolist() == m.to_pulse(
        (0.01, -0.01, 0.5, -0.5)).tolist()  # any array-like, not only a float array


def test_settings_refuse_bad_tables():
    grid, thrust = default_table()
    bad = list(thrust)
    bad[-2], bad[-1] = bad[-1], bad[-2]
    with pytest.raises(ConfigError, match="pwm.thrust_2_n' must be non-decreasing"):
        PwmSettings.from_flat({"pwm.thrust_2_n": bad})
    bad = list(thrust)
    for q in (1475.0, 1500.0, 1525.0):
        bad[grid.index(q)] = 0.01  # still non-decreasing, but pushes inside the deadband
    with pytest.raises(ConfigError, match="0 inside the deadband"):
        PwmSettings.from_flat({"pwm.thrust_1_n": bad})
    with pytest.raises(ConfigError, match="one value per pwm.table_us"):
        PwmSettings.from_flat({"pwm.thrust_3_n": thrust[:-1]})
    with pytest.raises(ConfigError, match="min_us < neutral - deadband"):
        PwmSettings.from_flat({"pwm.min_us": 1480})
    with pytest.raises(ConfigError, match="unknown parameter 'pwm.offset_us'"):
        PwmSettings.from_flat({"pwm.offset_us": 3})
    with pytest.raises(ConfigError, match="pwm.neutral_us' must be an integer"):
        PwmSettings.from_flat({"pwm.neutral_us": 1500.5})
    with pytest.raises(ValueError, match="finite"):
        PwmMap().to_pulse([np.nan, 0, 0, 0])
    with pytest.raises(ValueError, match="finite"):
        PwmMap().to_pulse(np.array([0.0, np.inf, 0.0, 0.0]))
    with pytest.raises(ValueError, match="shape"):
        PwmMap().to_pulse(np.zeros(3))
    with pytest.raises(ValueError, match="shape"):
        PwmMap().to_thrust([1500, 1500])


def test_isotonic_regression_against_brute_force():
    # PAVA solution is the projection onto non-decreasing sequences: compare with a QP
    import cvxpy as cp

    rng = np.random.default_rng(0)
    y = np.cumsum(rng.normal(0.1, 1.0, 30))
    w = rng.uniform(0.5, 3.0, 30)
    z = cp.Variable(30)
    cp.Problem(cp.Minimize(cp.sum(cp.multiply(w, cp.square(z - y)))),
               [cp.diff(z) >= 0]).solve(solver=cp.CLARABEL)
    assert_allclose(isotonic_increasing(y, w), z.value, atol=1e-6)


def _true_curve(p: np.ndarray, gain: float) -> np.ndarray:
    """A bench 'truth' unlike the placeholder: 40 us deadband, weaker reverse."""
    off = np.abs(p - 1500.0) - 40.0
    mag = np.where(off > 0, gain * (np.clip(off, 0, None) / 360.0) ** 1.3, 0.0)
    return np.where(p >= 1500, mag, -0.7 * mag)


def test_calibrate_from_csv(tmp_path, capsys):
    rng = np.random.default_rng(42)
    gains = [4.0, 3.6, 4.2, 3.9]
    lines = ["thruster,pwm_us,thrust_n,note"]
    sweep = np.arange(1100, 1901, 20, dtype=float)
    for k, gain in enumerate(gains, start=1):
        who = f"thruster_{k}" if k % 2 else str(k)  # names and 1-based indices both work
        for _ in range(3):  # three sweeps, averaged
            noisy = _true_curve(sweep, gain) + rng.normal(0.0, 0.02, sweep.size)
            for p, t in zip(sweep, noisy, strict=True):
                lines.append(f"{who},{p:.0f},{t:.5f},run")
    # a glitch that breaks monotonicity must be ironed out
    lines.append("thruster_1,1700,-0.5,glitch")
    csv = tmp_path / "bench.csv"
    csv.write_text("\n".join(lines) + "\n")
    out = tmp_path / "pwm.yaml"
    assert main([str(csv), "-o", str(out), "--deadband-us", "40"]) == 0
    flat = load_ros_params(out, "thruster_driver")
    s = PwmSettings.from_flat(flat, where=str(out))
    assert s.deadband_us == 40
    g = np.asarray(s.table_us)
    for k, gain in enumerate(gains, start=1):
        t = np.asarray(s.thrust_n[k - 1])
        outside = (g < 1460) | (g > 1540)
        assert np.all(np.diff(t[outside]) != 0)
        assert np.all(np.diff(t) >= 0)
        assert np.all(t[(g >= 1460) & (g <= 1540)] == 0.0)
        clean = g != 1700.0 if k == 1 else np.ones(g.size, bool)
        assert_allclose(t[clean], _true_curve(g[clean], gain), atol=0.06)
        # the glitch is averaged in (1 of 4 samples) and pooled, never breaks monotonicity
        if k == 1:
            assert 0.5 < t[g == 1700.0][0] < _true_curve(np.array([1700.0]), gain)[0]
    m = PwmMap(s)
    # 2 N forward on each thruster: pulse close to the inverse of the true curve
    for k, gain in enumerate(gains):
        want = 1540.0 + 360.0 * (2.0 / gain) ** (1 / 1.3)
        assert abs(m.to_pulse([2.0] * 4)[k] - want) < (12 if k == 0 else 6)

    # bad inputs: one-line reasons, exit status 2
    (tmp_path / "short.csv").write_text("thruster,pwm_us,thrust_n\n1,1200,-1\n1,1800,1\n")
    assert main([str(tmp_path / "short.csv")]) == 2
    assert "no measurements for thruster 'thruster_2'" in capsys.readouterr().err
    (tmp_path / "cols.csv").write_text("thruster,pwm,thrust_n\n1,1200,-1\n")
    assert main([str(tmp_path / "cols.csv")]) == 2
    assert "missing column(s) ['pwm_us']" in capsys.readouterr().err
    assert main([str(csv), "--grid", "1000,1500,1900"]) == 2
    assert "grid needs [1000.0, 1900.0]" in capsys.readouterr().err


def test_calibrate_runs_as_a_program(tmp_path):
    lines = ["thruster,pwm_us,thrust_n"]
    for k in range(1, 5):
        for p in range(1100, 1901, 100):
            lines.append(f"{k},{p},{placeholder_thrust(p):.6f}")
    csv = tmp_path / "b.csv"
    csv.write_text("\n".join(lines) + "\n")
    res = subprocess.run([sys.executable, "-m", "bsr_thrusters.calibrate", str(csv),
                          "--node", "/bsr/thruster_driver"],
                         capture_output=True, text=True, timeout=60, check=False)
    assert res.returncode == 0, res.stderr
    assert "/bsr/thruster_driver:" in res.stdout and "thrust_4_n:" in res.stdout
