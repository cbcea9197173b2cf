"""Thruster geometry and constrained allocation, checked against hand-derived geometry and
independent solvers (cvxpy/Clarabel QP, scipy HiGHS LP, closed-form pseudo-inverse)."""

from __future__ import annotations

import math
import time

import cvxpy as cp
import numpy as np
import pytest
import yaml
from numpy.testing import assert_allclose
from scipy.optimize import linprog

from bsr_model.config import ConfigError, flatten
from bsr_model.params import ModelParams
from bsr_thrusters.allocation import AllocationSettings, Allocator
from bsr_thrusters.geometry import ThrusterGeometry

LEVER = 0.086 / 3.0  # paper: 0.086 N*m per 3 N thruster


# ---------------------------------------------------------------------- references
class MinNormQP:
    """Independent reference for min ||T||^2 s.t. E T = w, lo <= T <= hi (cvxpy, Clarabel)."""

    def __init__(self, g: ThrusterGeometry) -> None:
        self.t = cp.Variable(g.n)
        self.w = cp.Parameter(2)
        cons = [g.effectiveness() @ self.t == self.w, self.t >= g.t_min, self.t <= g.t_max]
        self.prob = cp.Problem(cp.Minimize(cp.sum_squares(self.t)), cons)

    def __call__(self, w) -> np.ndarray:
        self.w.value = np.asarray(w, float)
        self.prob.solve(solver=cp.CLARABEL, tol_gap_abs=1e-12, tol_gap_rel=1e-12,
                        tol_feas=1e-12)
        assert self.prob.status == cp.OPTIMAL
        return np.asarray(self.t.value)


def lp_fu_range(g: ThrusterGeometry, fr: float) -> tuple[float, float]:
    """Min and max surge force with E[1] T = fr, by linear programming (HiGHS)."""
    E = g.effectiveness()
    bounds = list(zip(g.t_min, g.t_max, strict=True))
    out = []
    for sign in (1.0, -1.0):
        res = linprog(sign * E[0], A_eq=E[1:2], b_eq=[fr], bounds=bounds, method="highs")
        assert res.status == 0
        out.append(sign * res.fun)
    return out[0], out[1]


def lp_fr_range(g: ThrusterGeometry) -> tuple[float, float]:
    E = g.effectiveness()
    bounds = list(zip(g.t_min, g.t_max, strict=True))
    lo = linprog(E[1], bounds=bounds, method="highs").fun
    hi = -linprog(-E[1], bounds=bounds, method="highs").fun
    return lo, hi


def lp_max_scale(g: ThrusterGeometry, w) -> float:
    """Largest s in [0, 1] with s w achievable: variables [T, s], maximise s."""
    E = g.effectiveness()
    n = g.n
    A = np.hstack([E, -np.asarray(w, float).reshape(2, 1)])
    bounds = list(zip(g.t_min, g.t_max, strict=True)) + [(0.0, 1.0)]
    c = np.zeros(n + 1)
    c[-1] = -1.0
    res = linprog(c, A_eq=A, b_eq=[0.0, 0.0], bounds=bounds, method="highs")
    assert res.status == 0
    return -res.fun


def one_way_geometry() -> ThrusterGeometry:
    """Unidirectional jets from YAML: two push forward, two push backward (x sign flipped),
    angled 10 degrees outward, at the corners of a 0.1 m x 0.06 m rectangle."""
    text = """
    /**:
      ros__parameters:
        thrusters:
          names: [fl, rl, rr, fr]
          x_m: [0.05, -0.05, -0.05, 0.05]
          y_m: [0.03, 0.03, -0.03, -0.03]
          direction_rad: [0.17453292519943295, 2.9670597283903604, -2.9670597283903604,
                          -0.17453292519943295]
          t_min_n: [0.0, 0.0, 0.0, 0.0]
          t_max_n: [3.0, 3.0, 3.0, 3.0]
    """
    flat = flatten(yaml.safe_load(text)["/**"]["ros__parameters"])
    return ThrusterGeometry.from_flat(flat, where="one_way.yaml")


# ---------------------------------------------------------------------- geometry
def test_default_geometry_matches_paper_derivation():
    g = ThrusterGeometry.default()
    assert g.names == ("thruster_1", "thruster_2", "thruster_3", "thruster_4")
    assert_allclose(g.t_max, 3.0)
    assert_allclose(g.t_min, -3.0)
    # every jet along +x: each newton of thrust is a newton of surge
    assert_allclose(g.effectiveness()[0], [1, 1, 1, 1])
    # one thruster at its 3 N limit gives the paper's 0.086 N*m (left jets turn right)
    for i, sign in enumerate((-1, -1, 1, 1)):
        t = np.zeros(4)
        t[i] = 3.0
        assert_allclose(g.wrench(t), [3.0, sign * 0.086], atol=1e-15)
    # independent: moment about z = (r x F)_z with F along the jet direction
    rng = np.random.default_rng(1)
    t = rng.uniform(-3, 3, 4)
    mz = sum(np.cross([*g.positions[i], 0.0],
                      [t[i] * math.cos(g.directions[i]), t[i] * math.sin(g.directions[i]), 0])[2]
             for i in range(4))
    assert_allclose(g.wrench(t), [t.sum(), mz], atol=1e-15)


def test_default_geometry_contains_the_mpc_box():
    g = ThrusterGeometry.default()
    p = ModelParams()
    assert g.contains_box(p.fu_max, p.fr_max)
    # the achievable set: |Fu| <= 12 N at Fr = 0, |Fr| <= 4 * 0.086 N*m at Fu = 0
    assert g.contains_box(12.0, 0.0)
    assert not g.contains_box(12.001, 0.0)
    assert g.contains_box(0.0, 4 * 0.086)
    assert not g.contains_box(0.0, 4 * 0.086 + 1e-6)
    # corner (6, 0.172): two jets on one side at +3, the other two at 0 -> achievable;
    # (6.1, 0.172) is not (LP says Fu <= 6 there)
    assert g.contains_box(6.0, 0.172)
    assert not g.contains_box(6.1, 0.172)
    assert lp_fu_range(g, 0.172)[1] == pytest.approx(6.0)


def test_angled_thruster_moment_and_sway():
    g = ThrusterGeometry(names=("a",), positions=[[0.1, 0.0]], directions=[math.pi / 2],
                         t_min=[0.0], t_max=[1.0])
    # jet at x = 0.1 m pushing +y: no surge, moment +0.1 N*m per N, 1 N of sway
    assert_allclose(g.wrench([1.0]), [0.0, 0.1], atol=1e-16)
    assert g.sway([1.0]) == pytest.approx(1.0)


def test_geometry_refuses_bad_values():
    with pytest.raises(ConfigError, match="t_min"):
        ThrusterGeometry.from_flat({"thrusters.t_min_n": [0.5, 0, 0, 0]})
    with pytest.raises(ConfigError, match="thrusters.x_m.*4 elements"):
        ThrusterGeometry.from_flat({"thrusters.x_m": [0.0, 0.0, 0.0]})
    with pytest.raises(ConfigError, match="unique"):
        ThrusterGeometry.from_flat({"thrusters.names": ["a", "a", "b", "c"]})
    with pytest.raises(ConfigError, match="unknown parameter 'thrusters.z_m'"):
        ThrusterGeometry.from_flat({"thrusters.z_m": [0.0] * 4})
    with pytest.raises(ConfigError, match="t_min < t_max"):
        ThrusterGeometry.from_flat({"thrusters.t_min_n": [0.0] * 4,
                                    "thrusters.t_max_n": [0.0, 1, 1, 1]})
    g = ThrusterGeometry.default()
    assert ThrusterGeometry.from_flat(g.to_flat()) == g
    with pytest.raises(ValueError, match="finite"):
        g.achievable([math.nan, 0.0])


# ---------------------------------------------------------------------- allocation
@pytest.mark.parametrize("geom", ["default", "one_way"])
def test_in_set_grid_is_exact_min_norm(geom):
    g = ThrusterGeometry.default() if geom == "default" else one_way_geometry()
    alloc = Allocator(g)
    ref = MinNormQP(g)
    E = g.effectiveness()
    if geom == "default":
        fus, frs = np.linspace(-3, 3, 13), np.linspace(-0.086, 0.086, 9)
    else:
        fus, frs = np.linspace(-2.5, 2.5, 11), np.linspace(-0.05, 0.05, 7)
    n_unsat = 0
    for fu in fus:
        for fr in frs:
            w = np.array([fu, fr])
            assert alloc.achievable(w)
            a = alloc.allocate(w)
            assert a.exact
            assert np.all(a.thrusts >= g.t_min) and np.all(a.thrusts <= g.t_max)
            assert_allclose(E @ a.thrusts, w, atol=1e-6)
            assert_allclose(a.wrench, w, atol=1e-6)
            assert_allclose(a.thrusts, ref(w), atol=1e-6)
            pinv = np.linalg.pinv(E) @ w
            if np.all((pinv > g.t_min) & (pinv < g.t_max)):
                n_unsat += 1
                assert_allclose(a.thrusts, pinv, atol=1e-12)
    if geom == "default":
        assert n_unsat == len(fus) * len(frs)  # the MPC box never saturates a thruster
    else:
        assert n_unsat == 0  # opposed one-way jets: the pseudo-inverse always pulls on one


@pytest.mark.parametrize("geom", ["default", "one_way"])
def test_yaw_first_outside_the_set(geom):
    g = ThrusterGeometry.default() if geom == "default" else one_way_geometry()
    alloc = Allocator(g, AllocationSettings(priority="yaw_first"))
    ref = MinNormQP(g)
    fr_lo, fr_hi = lp_fr_range(g)
    assert_allclose(alloc.fr_range, (fr_lo, fr_hi), atol=1e-9)
    rng = np.random.default_rng(7)
    n_out = 0
    for _ in range(150):
        w = np.array([rng.uniform(-20, 20), rng.uniform(-0.6, 0.6)])
        a = alloc.allocate(w)
        assert np.all(a.thrusts >= g.t_min) and np.all(a.thrusts <= g.t_max)
        assert np.all(np.isfinite(a.thrusts))
        if a.exact:
            assert_allclose(a.wrench, w, atol=1e-9)
            continue
        n_out += 1
        fr_expect = min(max(w[1], fr_lo), fr_hi)
        assert a.wrench[1] == pytest.approx(fr_expect, abs=1e-9)
        fu_lo, fu_hi = lp_fu_range(g, fr_expect)
        assert a.wrench[0] == pytest.approx(min(max(w[0], fu_lo), fu_hi), abs=1e-7)
        # and among the thrusts that give this wrench, the least-norm ones
        assert_allclose(a.thrusts, ref(a.wrench), atol=1e-6)
    assert n_out > 50


def test_scale_priority_preserves_direction():
    g = ThrusterGeometry.default()
    alloc = Allocator(g, AllocationSettings.from_flat({"allocation.priority": "scale"}))
    rng = np.random.default_rng(3)
    for _ in range(100):
        w = np.array([rng.uniform(-30, 30), rng.uniform(-1.0, 1.0)])
        a = alloc.allocate(w)
        assert np.all(a.thrusts >= g.t_min) and np.all(a.thrusts <= g.t_max)
        s = lp_max_scale(g, w)
        assert_allclose(a.wrench, s * w, atol=1e-7)
        assert a.exact == (s == pytest.approx(1.0))


def test_one_way_jets_never_pull():
    g = one_way_geometry()
    alloc = Allocator(g)
    a = alloc.allocate([0.0, 0.0])
    assert_allclose(a.thrusts, 0.0)
    a = alloc.allocate([-1.0, 0.0])  # backward surge: only the two rear-pointing jets push
    assert a.exact
    assert np.all(a.thrusts >= 0.0)
    assert a.thrusts[0] == 0.0 and a.thrusts[3] == 0.0


def test_fast_path_is_the_previous_pseudo_inverse_formula_to_the_bit():
    """Unsaturated wrenches: thrusts ``pinv(E) @ w`` and wrench ``E @ thrusts``, computed as
    numpy computes them (the thrusts' last bit included, whatever form the wrench comes in)."""
    g = ThrusterGeometry.default()
    alloc = Allocator(g)
    E = g.effectiveness()
    P = np.ascontiguousarray(np.linalg.pinv(E, rcond=1e-12))
    rng = np.random.default_rng(11)
    ws = np.vstack([rng.uniform([-3.0, -0.086], [3.0, 0.086], (3000, 2)),
                    rng.uniform([-12.5, -0.4], [12.5, 0.4], (3000, 2))])
    n_fast = n_sat = 0
    for w in ws:
        t = P @ w
        forms = (tuple(w.tolist()), w.tolist(), w)
        outs = [alloc.allocate(f) for f in forms]
        if not np.all((t > g.t_min) & (t < g.t_max)):
            n_sat += 1
            assert all(np.all(a.thrusts >= g.t_min) and np.all(a.thrusts <= g.t_max)
                       for a in outs)
            continue
        n_fast += 1
        for a in outs:
            assert a.exact
            assert a.thrusts.tobytes() == (t + 0.0).tobytes()
            assert a.wrench.tobytes() == (E @ t).tobytes()
            assert a.requested.tobytes() == w.tobytes()
    assert n_fast > 3000 and n_sat > 1000


def test_bad_input_raises_and_output_is_deterministic_and_fast():
    alloc = Allocator(ThrusterGeometry.default())
    for bad in ([math.nan, 0.0], [0.0, math.inf], [1.0], [1.0, 2.0, 3.0], "ab", None,
                (math.nan, 0.0), (0.0, -math.inf), (1.0,), (1.0, "x")):
        with pytest.raises(ValueError, match="wrench"):
            alloc.allocate(bad)
    big = alloc.allocate([1e300, -1e300])
    assert np.all(np.isfinite(big.thrusts)) and np.all(np.isfinite(big.wrench))
    w = [1.234, -0.0567]
    assert alloc.allocate(w).thrusts.tobytes() == alloc.allocate(w).thrusts.tobytes()
    times = []
    for k in range(300):
        t0 = time.perf_counter()
        alloc.allocate([math.sin(k) * 5.0, math.cos(k) * 0.2])
        times.append(time.perf_counter() - t0)
    assert float(np.median(times)) < 1e-3
