"""Benchmark: one improved-MPC step (Np = 25, Nc = 15) on a recorded closed-loop run.

Records the states of a closed-loop run on the pool square (improved MPC, literal drag, walls
on), then replays them through a fresh controller and reports the full step (nominal,
linearization, condensing, QP update and solve) and the QP part alone, and solves the very same
QPs again formulated with cvxpy Parameters (DPP, OSQP backend, warm start), with the ratio.

Usage: python bench/mpc_step.py [--trajectory pool_square] [--speed 0.2]
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import cvxpy as cp
import numpy as np

from bsr_model import ModelParams
from bsr_mpc.mpc import LtvMpc, MpcSettings
from bsr_mpc.trajectories import make_trajectory
from bsr_sim.runner import run_closed_loop


def _stats(a_ms: np.ndarray) -> str:
    return (f"{np.median(a_ms):8.3f} {np.percentile(a_ms, 99):8.3f} {np.max(a_ms):8.3f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trajectory", default="pool_square")
    ap.add_argument("--speed", type=float, default=0.2)
    args = ap.parse_args()
    p = ModelParams()
    tr = make_trajectory(args.trajectory, speed=args.speed)
    s = MpcSettings(pool_walls=tr.in_pool)
    run = run_closed_loop(tr, LtvMpc(p, s), p)

    # replay through a fresh controller, capturing each QP
    ctrl = LtvMpc(p, s)
    captured = []
    orig = ctrl._solver.update

    def capture(**kw):
        captured.append({k: np.array(v, copy=True) for k, v in kw.items()})
        orig(**kw)

    ctrl._solver.update = capture
    full, qp, first = [], [], []
    for k in range(len(run.t)):
        tau, info = ctrl.step(run.t[k], run.x[k], tr)
        full.append(info.compute_s * 1e3)
        qp.append(info.qp_s * 1e3)
        first.append(tau.copy())
    full, qp = np.array(full), np.array(qp)

    # the same QPs with cvxpy Parameters
    nz, m = ctrl.nz, ctrl._m
    Lt = cp.Parameter((nz, nz))
    q = cp.Parameter(nz)
    A = cp.Parameter((m, nz))
    lo = cp.Parameter(m)
    hi = cp.Parameter(m)
    z = cp.Variable(nz)
    prob = cp.Problem(cp.Minimize(0.5 * cp.sum_squares(Lt @ z) + q @ z),
                      [A @ z >= lo, A @ z <= hi])
    cvx_ms, diffs = [], []
    for c in captured:
        P = np.zeros((nz, nz))
        P[ctrl._P_idx[1], ctrl._P_idx[0]] = c["Px"]
        P = np.triu(P) + np.triu(P, 1).T
        Ad = np.zeros((m, nz))
        Ad[ctrl._A_idx[1], ctrl._A_idx[0]] = c["Ax"]
        t0 = time.perf_counter()
        Lt.value = np.linalg.cholesky(P).T
        q.value = c["q"]
        A.value = Ad
        lo.value = np.maximum(c["l"], -1e9)
        hi.value = np.minimum(c["u"], 1e9)
        prob.solve(solver="OSQP", warm_start=True, eps_abs=s.eps_abs, eps_rel=s.eps_rel,
                   max_iter=s.max_iter, polish=s.polish)
        cvx_ms.append((time.perf_counter() - t0) * 1e3)
    cvx_ms = np.array(cvx_ms)
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"Python {platform.python_version()}; trajectory {tr.name} at {args.speed} m/s, "
          f"{len(run.t)} steps, Np = {s.np}, Nc = {s.nc}, walls {'on' if s.pool_walls else 'off'}")
    print(f"{'part':<34}{'median':>8} {'p99':>8} {'max':>8}   [ms]")
    print(f"{'full step (ours)':<34}{_stats(full)}")
    print(f"{'QP update + solve (ours)':<34}{_stats(qp)}")
    print(f"{'same QP, cvxpy Parameters + OSQP':<34}{_stats(cvx_ms)}")
    print(f"ratio cvxpy / full step (median): {np.median(cvx_ms) / np.median(full):.1f}x; "
          f"cvxpy / QP part: {np.median(cvx_ms) / np.median(qp):.1f}x")
    del diffs, first


if __name__ == "__main__":
    main()
