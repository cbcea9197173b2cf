"""Improved MPC, traditional MPC and backstepping: a reference QP solution, closed-loop error
bounds on the nonlinear plant, the increment claim of the paper's Fig. 14, forced failures."""

import cvxpy as cp
import numpy as np
import pytest

from bsr_model import ModelParams
from bsr_model.linearization import discretize_zoh_expm
from bsr_mpc.mpc import LtvMpc, MpcSettings
from bsr_mpc.trajectories import make_trajectory
from bsr_sim.runner import make_controller, metrics, run_closed_loop


def test_qp_matches_an_independent_sparse_formulation_solved_by_clarabel():
    """Paper-style linearization about the reference: the condensed OSQP QP and a sparse
    formulation written here from scratch (states as variables, expm discretization) agree."""
    p = ModelParams()
    s = MpcSettings(linearization="reference", eps_abs=1e-6, eps_rel=1e-6, max_iter=20000)
    ctrl = LtvMpc(p, s, incremental=True)
    tr = make_trajectory("pool_line")
    x0 = np.array([0.45, 0.9, 0.3, 0.05, 0.0])
    tau_prev = np.array([0.5, 0.01])
    ctrl.reset(tau_prev)
    tau, info = ctrl.step(0.0, x0, tr)
    assert info.status == "solved"

    N, M = s.np, s.nc
    xd, taud = tr.sample(p.T * np.arange(N + 1), p)
    dx = cp.Variable((N + 1, 5))
    du = cp.Variable((M, 2))
    eps = cp.Variable(nonneg=True)
    cons = [dx[0] == x0 - xd[0]]
    cost = 0
    taus = []
    for k in range(N):
        tk = tau_prev + cp.sum(du[: min(k, M - 1) + 1], axis=0)
        taus.append(tk)
        Ad, Bd = discretize_zoh_expm(xd[k], p)
        cons.append(dx[k + 1] == Ad @ dx[k] + Bd @ (tk - taud[k]))
        cost += cp.sum_squares(cp.multiply(np.sqrt(s.q), dx[k + 1]))
        if (k + 1) % s.constraint_stride == 0 or k == N - 1:  # the documented stride
            cons += [cp.abs(xd[k + 1, 3] + dx[k + 1, 3]) <= s.u_cap + s.slack_speed_scale * eps]
    for j in range(M):
        cost += cp.sum_squares(cp.multiply(np.sqrt(s.r), du[j]))
        cons += [cp.abs(du[j]) <= np.array(p.dtau_max), cp.abs(taus[j]) <= np.array(p.tau_max)]
    cost += s.rho * cp.square(eps)
    cp.Problem(cp.Minimize(cost), cons).solve(solver="CLARABEL")
    ref_plan = tau_prev + np.cumsum(du.value, axis=0)
    np.testing.assert_allclose(ctrl.plan[:M], ref_plan, atol=2e-4)
    np.testing.assert_allclose(tau, ref_plan[0], atol=2e-4)


CASES = [
    ("paper_line", None, "literal", (0.015, 0.06, 0.03)),
    ("paper_square", None, "literal", (0.015, 0.06, 0.03)),
    ("pool_line", None, "literal", (0.005, 0.035, 0.03)),
    ("pool_square", 0.1, "literal", (0.025, 0.04, 0.20)),
    ("pool_square", 0.1, "fossen", (0.025, 0.04, 0.20)),
    ("pool_square", 0.2, "literal", (0.07, 0.09, 0.35)),
    ("pool_square", 0.2, "fossen", (0.07, 0.09, 0.35)),
]


@pytest.mark.parametrize("name,speed,drag,bounds", CASES)
def test_improved_mpc_tracks_within_the_error_bounds(name, speed, drag, bounds):
    p = ModelParams(drag=drag)
    tr = make_trajectory(name, speed=speed)
    ctrl = make_controller("improved", p, MpcSettings(pool_walls=tr.in_pool))
    run = run_closed_loop(tr, ctrl, p, name="improved")
    m = metrics(run)
    assert not run.diverged, run.reason
    assert m["mse"][0] <= bounds[0] and m["mse"][1] <= bounds[1] and m["mse"][2] <= bounds[2], \
        m["mse"]
    assert np.all(np.abs(run.tau) <= np.array(p.tau_max) + 1e-9)
    dtau = np.diff(np.vstack([np.zeros((1, 2)), run.tau]), axis=0)
    assert np.all(np.abs(dtau) <= np.array(p.dtau_max) + 1e-9)
    assert m["limit_violations"] == 0
    counts = m["solver_status"]
    assert counts.get("solved", 0) >= 0.99 * len(run.t), counts
    assert not any("infeasible" in k for k in counts), counts
    if tr.in_pool:
        assert m["inside_pool"]


def test_traditional_increments_exceed_the_limits_the_improved_mpc_respects():
    """The paper's Fig. 14 claim, on Case II; increments counted from rest (thrusters at
    zero before the first command)."""
    p = ModelParams()
    tr = make_trajectory("paper_square")
    out = {}
    for name in ("traditional", "improved"):
        run = run_closed_loop(tr, make_controller(name, p, MpcSettings()), p, name=name,
                              duration=40.0)
        out[name] = np.abs(np.diff(np.vstack([np.zeros((1, 2)), run.tau]), axis=0)).max(axis=0)
    assert out["traditional"][0] > p.dfu_max or out["traditional"][1] > p.dfr_max
    assert np.all(out["improved"] <= np.array(p.dtau_max) + 1e-9)


def test_rollout_linearization_diverges_on_case_i_so_it_is_not_the_default():
    p = ModelParams()
    tr = make_trajectory("paper_line")
    run = run_closed_loop(tr, LtvMpc(p, MpcSettings(linearization="rollout")), p)
    assert run.diverged and "envelope" in run.reason


@pytest.mark.parametrize("incremental", [True, False])
def test_failed_solves_never_yield_bad_thrust(incremental):
    p = ModelParams()
    tr = make_trajectory("pool_square")
    ctrl = LtvMpc(p, MpcSettings(max_iter=1, pool_walls=True), incremental=incremental)
    x = tr.x0.copy()
    prev = np.zeros(2)
    seen = set()
    for k in range(60):
        state = x if k % 7 else np.array([np.nan, 0, 0, 0, 0])
        tau, info = ctrl.step(k * p.T, state, tr)
        seen.add(info.applied)
        assert np.all(np.isfinite(tau))
        assert np.all(np.abs(tau) <= np.array(p.tau_max) + 1e-12)
        if incremental:
            assert np.all(np.abs(tau - prev) <= np.array(p.dtau_max) + 1e-12)
        assert info.applied != "solution" or info.status == "solved"
        prev = tau
    assert "fallback_neutral" in seen


def test_backstepping_unclipped_exceeds_limits_clipped_does_not():
    """The paper's Fig. 17: the unconstrained law overshoots the thruster limits."""
    from bsr_mpc.backstepping import Backstepping, BacksteppingSettings

    p = ModelParams(drag="fossen")
    tr = make_trajectory("pool_square", speed=0.2)
    run = run_closed_loop(tr, make_controller("backstepping", p), p)
    assert not run.diverged
    assert np.abs(run.tau).max(axis=0)[0] > p.fu_max
    assert metrics(run)["limit_violations"] > 0
    run = run_closed_loop(tr, Backstepping(p, BacksteppingSettings(clip=True)), p)
    assert np.all(np.abs(run.tau) <= np.array(p.tau_max) + 1e-12)


def _zoh_by_block_expm(x, p):  # noqa: ANN001, ANN202
    """Exact ZOH of the model linearized at ``x`` by one block matrix exponential:
    ``(Ad, Bd, G)`` with ``G = int_0^T e^{A s} ds`` (the reference for the MPC's closed form)."""
    import scipy.linalg

    from bsr_model.linearization import continuous_jacobians

    A, B = continuous_jacobians(x, p)
    Mx = np.zeros((10, 10))
    Mx[:5, :5], Mx[:5, 5:] = A, np.eye(5)
    E = scipy.linalg.expm(Mx * p.T)
    return E[:5, :5], E[:5, 5:] @ B, E[:5, 5:]


def test_fused_condensing_equals_matrix_exponentials_and_a_plain_recursion():
    """The MPC's loop-free condensing against scipy's expm and the textbook recursion."""

    from bsr_mpc.mpc import _zoh_condense

    p = ModelParams()
    rng = np.random.default_rng(3)
    N, M = 25, 15
    lin = rng.normal(size=(N, 5))
    lin[:, 3] = rng.uniform(-0.9, 0.9, N)
    lin[:, 4] = rng.uniform(-0.7, 0.7, N)
    tau_nom = rng.normal(size=(N, 2)) * [1.0, 0.05]
    off = rng.normal(size=(N, 2)) * [0.1, 0.01]
    dx0 = rng.normal(size=5) * 0.1
    mask = (np.arange(M)[None, :] <= np.minimum(np.arange(N), M - 1)[:, None]).astype(float)
    mu = np.zeros((N, 2 * M))
    mr = np.zeros((N, 2 * M))
    mu[:, 0::2], mr[:, 1::2] = mask, mask
    TW, nxt = _zoh_condense(lin, tau_nom, off, dx0, (mu, mr), p, with_next=True)
    # reference: block matrix exponentials and the plain recursion x+ = A x + B tau + defect
    Ads, Bds, Gs = zip(*(_zoh_by_block_expm(xk, p) for xk in lin), strict=True)
    from bsr_model.dynamics import f

    nxt_ref = np.array([lin[k] + Gs[k] @ f(lin[k], tau_nom[k], p) for k in range(N)])
    np.testing.assert_allclose(nxt, nxt_ref, atol=1e-12)
    defect = np.vstack([nxt_ref[:-1] - lin[1:], np.zeros((1, 5))])
    X = np.zeros((5, 2 * M + 1))
    X[:, -1] = dx0
    for k in range(N):
        inj = np.zeros((5, 2 * M + 1))
        inj[:, :-1] = (Bds[k][:, None, :] * mask[k][None, :, None]).reshape(5, 2 * M)
        inj[:, -1] = Bds[k] @ off[k] + defect[k]
        X = Ads[k] @ X + inj
        np.testing.assert_allclose(TW[k], X, atol=1e-10, rtol=1e-9)


def _dense_reference_qp(ctrl, t, x, tr, plan, tau_prev, pred_prev):
    """The improved MPC's QP (shooting nominal, ZOH, walls) written out densely from the
    documented formulation: block matrix exponentials, the plain condensing recursion, dense
    cost and constraint matrices."""

    from bsr_model.dynamics import f
    from bsr_mpc.base import wrap_angle

    p, s, N, M = ctrl.p, ctrl.s, ctrl.N, ctrl.M
    nz2, nz = 2 * M, 2 * M + 1
    xd, _ = tr.sample_grid(t, N + 1, p.T, p)
    x = np.array(x, dtype=float)
    x[2] = xd[0, 2] + wrap_angle(x[2] - xd[0, 2])
    tau_nom = np.vstack([plan[1:], plan[-1:]])
    xbar = np.empty((N + 1, 5))
    xbar[0] = x
    xbar[1:N] = pred_prev[1:]
    xbar[1:N, 2] += 2 * np.pi * np.round((x[2] - pred_prev[0, 2]) / (2 * np.pi))
    Ad, Bd, nxt = [], [], []
    for k in range(N):
        A_k, B_k, G_k = _zoh_by_block_expm(xbar[k], p)
        Ad.append(A_k)
        Bd.append(B_k)
        nxt.append(xbar[k] + G_k @ f(xbar[k], tau_nom[k], p))
    xbar[N] = nxt[-1]
    # tau_k = tau_prev + sum_{j <= min(k, Nc-1)} D dz_j; x_{k+1} = xbar_{k+1} + dx_{k+1}
    dvec = np.tile(np.array(p.dtau_max), M)
    Theta = np.zeros((N, 5, nz2))
    w = np.zeros((N, 5))
    X, xw = np.zeros((5, nz2)), np.zeros(5)
    for k in range(N):
        sel = np.zeros((2, nz2))
        for j in range(min(k, M - 1) + 1):
            sel[:, 2 * j: 2 * j + 2] = np.diag(dvec[2 * j: 2 * j + 2])
        defect = nxt[k] - xbar[k + 1] if k < N - 1 else np.zeros(5)
        X = Ad[k] @ X + Bd[k] @ sel
        xw = Ad[k] @ xw + Bd[k] @ (tau_prev - tau_nom[k]) + defect
        Theta[k], w[k] = X, xw
    free = xbar[1:] + w
    Tf = Theta.reshape(5 * N, nz2)
    Q = np.diag(np.tile(s.q, N))
    R = np.diag(np.tile(s.r, M) * dvec**2)
    P = np.zeros((nz, nz))
    P[:nz2, :nz2] = 2.0 * (Tf.T @ Q @ Tf + R)
    P[-1, -1] = 2.0 * s.rho
    q = np.zeros(nz)
    q[:nz2] = 2.0 * Tf.T @ Q @ (free - xd[1:]).reshape(-1)
    rows, lo, hi = [], [], []

    def add(row, lo_, hi_):
        rows.append(row)
        lo.append(lo_)
        hi.append(hi_)

    tm = np.tile(np.array(p.tau_max), M)
    for i in range(nz2):  # |dz| <= 1
        add(np.eye(nz)[i], -1.0, 1.0)
    cums = np.kron(np.tril(np.ones((M, M))), np.eye(2)) * dvec
    for i in range(nz2):  # |tau_prev + cumsum| <= tau_max
        add(np.r_[cums[i], 0.0], -tm[i] - tau_prev[i % 2], tm[i] - tau_prev[i % 2])
    ks = [k for k in range(N) if (k + 1) % s.constraint_stride == 0 or k == N - 1]
    su, sw, m_ = s.slack_speed_scale, s.slack_wall_scale, s.wall_margin
    for k in ks:  # u <= u_cap + su eps
        add(np.r_[Theta[k, 3], -su], -np.inf, s.u_cap - free[k, 3])
    for k in ks:  # u >= -u_cap - su eps
        add(np.r_[Theta[k, 3], su], -s.u_cap - free[k, 3], np.inf)
    for axis, length in ((0, s.pool_length), (1, s.pool_width)):
        for k in ks:
            add(np.r_[Theta[k, axis], -sw], -np.inf, length - m_ - free[k, axis])
        for k in ks:
            add(np.r_[Theta[k, axis], sw], m_ - free[k, axis], np.inf)
    add(np.eye(nz)[-1], 0.0, np.inf)  # eps >= 0
    return P, q, np.array(rows), np.array(lo), np.array(hi)


def test_qp_data_equal_a_dense_reference_over_a_closed_loop_run():
    """The QP data the improved MPC hands to OSQP (q, l, u and the CSC values of P and A)
    against the formulation written out densely, at every step of a closed-loop run on the
    pool square; and the returned plan and prediction are not overwritten by later steps."""
    p = ModelParams()
    tr = make_trajectory("pool_square", speed=0.2)
    ctrl = LtvMpc(p, MpcSettings(pool_walls=True))
    nz, m = ctrl.nz, ctrl._m
    records, held = [], []
    orig_step, orig_update = ctrl.step, ctrl._solver.update

    def update(**kw):
        records[-1]["qp"] = {k: np.array(v, copy=True) for k, v in kw.items()}
        orig_update(**kw)

    def step(t, x, ref):
        pred = None if ctrl._pred_prev is None else ctrl._pred_prev.copy()
        records.append(dict(t=t, x=np.array(x, copy=True), plan=ctrl.plan.copy(),
                            tau_prev=ctrl.tau_prev.copy(), pred_prev=pred))
        tau, info = orig_step(t, x, ref)
        held.append((tau, tau.copy(), ctrl.plan, ctrl.plan.copy(), info.predicted,
                     np.array(info.predicted, copy=True)))
        return tau, info

    ctrl._solver.update = update
    ctrl.step = step
    run = run_closed_loop(tr, ctrl, p)
    assert not run.diverged and len(records) == len(run.t) > 700
    checked = 0
    for rec in records[::2]:  # every other step, to keep the test short
        if rec["pred_prev"] is None or "qp" not in rec:
            continue
        P, q, A, lo, hi = _dense_reference_qp(ctrl, rec["t"], rec["x"], tr, rec["plan"],
                                              rec["tau_prev"], rec["pred_prev"])
        qp = rec["qp"]
        Pd = np.zeros((nz, nz))
        Pd[ctrl._P_idx[1], ctrl._P_idx[0]] = qp["Px"]
        Ad = np.zeros((m, nz))
        Ad[ctrl._A_idx[1], ctrl._A_idx[0]] = qp["Ax"]

        def close(a, b, what):  # to 1e-12 of the largest entry (and the same infinities)
            fin = np.isfinite(b)
            scale = max(np.max(np.abs(b[fin])), 1.0)
            np.testing.assert_array_equal(a[~fin], b[~fin], err_msg=what)
            np.testing.assert_allclose(a[fin], b[fin], rtol=0, atol=1e-12 * scale, err_msg=what)

        close(Pd, np.triu(P), "P")
        close(qp["q"], q, "q")
        close(Ad, A, "A")  # values and the sparsity pattern (zeros off the pattern)
        close(qp["l"], lo, "l")
        close(qp["u"], hi, "u")
        checked += 1
    assert checked >= len(records) // 2 - 2
    for tau, tau0, plan, plan0, pred, pred0 in held:  # no returned array aliases a buffer
        np.testing.assert_array_equal(tau, tau0)
        np.testing.assert_array_equal(plan, plan0)
        np.testing.assert_array_equal(pred, pred0)
