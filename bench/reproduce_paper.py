"""Reproduce the paper's simulation cases and its pool experiments in simulation.

Hou et al., Appl. Sci. 2020 (improved MPC for the BSR): Sec. 4 (Case I line, Case II square;
improved MPC, traditional MPC, backstepping; the control increments of Figure 14), Sec. 5
(pool line and pool square with the improved MPC, Table 3; the pool-square comparison of the
three controllers, Table 4) and Sec. 2.3 (identification from a 20 Hz run), all with the
offline closed-loop runner (``bsr_sim.runner``: nonlinear plant, no ROS, no sensor noise)
except the identification, which uses the simulator's IMU noise and camera-like position
noise. Prints the tables side by side with the paper's published numbers and, with
``--out``, writes them as Markdown with figures (PNG, dpi 80).

Usage::

    python bench/reproduce_paper.py [--out docs/reproduction.md] [--figures docs/figures]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bsr_model.identification import identify
from bsr_model.params import ModelParams
from bsr_mpc.backstepping import BacksteppingSettings
from bsr_mpc.base import wrap_angle
from bsr_mpc.excitation import plan_excitation
from bsr_mpc.mpc import MpcSettings
from bsr_mpc.trajectories import POOL_LENGTH_M, POOL_WIDTH_M, make_trajectory
from bsr_sim.runner import RunResult, make_controller, metrics, run_closed_loop
from bsr_sim.sim_core import SimSettings, Simulator

#: Published numbers (the paper's Tables 3 and 4, pool experiments), MSE x, y [m^2], theta [rad^2].
PAPER_TABLE3 = {"pool_line": (0.208, 0.210, 0.246), "pool_square": (0.080, 0.067, 0.437)}
PAPER_TABLE4 = {"traditional": (0.046, 0.038, 0.336), "backstepping": (0.043, 0.027, 0.329),
                "improved": (0.037, 0.026, 0.317)}
#: Sec. 2.3 identified values (the model every run here uses as its plant).
PAPER_PARAMS = ModelParams()
CONTROLLER_LABEL = {"improved": "improved MPC", "traditional": "traditional MPC",
                    "backstepping": "backstepping", "backstepping_clipped":
                    "backstepping, clipped"}
DPI = 80


@dataclass
class Case:
    """One closed-loop run and its metrics."""

    trajectory: str
    controller: str
    drag: str
    run: RunResult
    m: dict[str, Any]
    feasible: str       # "" or the reason the reference is infeasible for this model


def run_case(trajectory: str, controller: str, drag: str) -> Case:
    """Run one controller on one reference with the paper's model in one drag reading."""
    p = PAPER_PARAMS.replace(drag=drag)
    ref = make_trajectory(trajectory)
    mpc = MpcSettings(pool_walls=ref.in_pool)
    feas = ref.check_feasible(p, u_cap=mpc.u_cap)
    if controller == "backstepping_clipped":
        ctrl = make_controller("backstepping", p, mpc, BacksteppingSettings(clip=True))
    else:
        ctrl = make_controller(controller, p, mpc)
    run = run_closed_loop(ref, ctrl, p, name=controller)
    return Case(trajectory, controller, drag, run, metrics(run), "" if feas.ok else feas.reason)


# ----------------------------------------------------------------------- formatting
def _mse(m: dict[str, Any]) -> str:
    return " / ".join(f"{v:.4f}" for v in m["mse"])


def _paper(v: tuple[float, float, float]) -> str:
    return " / ".join(f"{x:.3f}" for x in v)


def _violations(run: RunResult) -> tuple[int, int]:
    """Samples beyond the input limits and beyond the increment limits."""
    p = run.model
    if not len(run.t):
        return 0, 0
    dtau = np.diff(np.vstack([np.zeros((1, 2)), run.tau]), axis=0)
    n_tau = int(np.sum((np.abs(run.tau) > np.array(p.tau_max) + 1e-9).any(axis=1)))
    n_dtau = int(np.sum((np.abs(dtau) > np.array(p.dtau_max) + 1e-9).any(axis=1)))
    return n_tau, n_dtau


def _status(c: Case) -> str:
    notes = []
    if c.run.diverged:
        notes.append(f"**diverged** at t = {c.run.t[-1] + c.run.model.T:.2f} s")
    n_tau, n_dtau = _violations(c.run)
    if n_tau:
        notes.append(f"{n_tau} sample{'s' if n_tau > 1 else ''} beyond the input limits")
    if n_dtau:
        notes.append(f"{n_dtau} sample{'s' if n_dtau > 1 else ''} beyond the increment "
                     "limits" + (" (not constrained)" if c.controller != "improved" else ""))
    if c.run.trajectory.startswith("pool") and not c.m["inside_pool"]:
        notes.append("left the pool")
    return ", ".join(notes) or "ok"


def _case_table(cases: list[Case]) -> list[str]:
    out = ["| reference | controller | drag | MSE x / y / θ [m², m², rad²] | max \\|Fu\\| [N] "
           "| max \\|Fr\\| [N·m] | max \\|ΔFu\\| [N] | max \\|ΔFr\\| [N·m] | run |",
           "|---|---|---|---|---|---|---|---|---|"]
    for c in cases:
        m = c.m
        out.append(f"| {c.trajectory} | {CONTROLLER_LABEL[c.controller]} | {c.drag} | "
                   f"{_mse(m)} | {m['max_abs_tau'][0]:.3f} | {m['max_abs_tau'][1]:.4f} | "
                   f"{m['max_abs_dtau'][0]:.3f} | {m['max_abs_dtau'][1]:.4f} | {_status(c)} |")
    return out


# -------------------------------------------------------------------------- figures
def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _errors(run: RunResult) -> np.ndarray:
    e = run.x[:, :3] - run.xd[:, :3]
    e[:, 2] = wrap_angle(e[:, 2])
    return e


def _pool_box(ax) -> None:
    ax.plot([0, POOL_LENGTH_M, POOL_LENGTH_M, 0, 0], [0, 0, POOL_WIDTH_M, POOL_WIDTH_M, 0],
            "k-", lw=1.0, label="pool walls")


def fig_paths(cases: list[Case], title: str, path: Path, pool: bool = False) -> Path:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.5, 4.5))
    ref = cases[0].run
    ax.plot(ref.xd[:, 0], ref.xd[:, 1], "b--", lw=1.2, label="reference")
    for c in cases:
        ax.plot(c.run.x[:, 0], c.run.x[:, 1], lw=1.0,
                label=CONTROLLER_LABEL[c.controller] + (" (diverged)" if c.run.diverged
                                                         else ""))
    if pool:
        _pool_box(ax)
    ax.plot(*ref.x[0, :2], "k*", ms=9)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.axis("equal")
    ax.legend(fontsize=7)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def fig_errors(cases: list[Case], title: str, path: Path) -> Path:
    plt = _plt()
    fig, axes = plt.subplots(3, 1, figsize=(6, 5), sharex=True)
    for c in cases:
        e = _errors(c.run)
        for i, ax in enumerate(axes):
            ax.plot(c.run.t, e[:, i], lw=0.9, label=CONTROLLER_LABEL[c.controller])
    for ax, lab in zip(axes, ("x - x_d [m]", "y - y_d [m]", "θ - θ_d [rad]"), strict=True):
        ax.set_ylabel(lab, fontsize=8)
    axes[0].legend(fontsize=7)
    axes[-1].set_xlabel("t [s]")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def fig_signals(cases: list[Case], which: str, title: str, path: Path) -> Path:
    """Inputs (``which='tau'``) or their per-sample increments (``'dtau'``)."""
    plt = _plt()
    p = PAPER_PARAMS
    fig, axes = plt.subplots(2, 1, figsize=(6, 4), sharex=True)
    for c in cases:
        d = c.run.tau
        if which == "dtau":
            d = np.diff(np.vstack([np.zeros((1, 2)), d]), axis=0)
        for i, ax in enumerate(axes):
            ax.plot(c.run.t, d[:, i], lw=0.9, label=CONTROLLER_LABEL[c.controller])
    lims = p.dtau_max if which == "dtau" else p.tau_max
    labels = (("ΔFu [N]", "ΔFr [N·m]") if which == "dtau" else ("Fu [N]", "Fr [N·m]"))
    for i, ax in enumerate(axes):
        ax.axhline(lims[i], color="k", ls=":", lw=0.8)
        ax.axhline(-lims[i], color="k", ls=":", lw=0.8)
        ax.set_ylabel(labels[i], fontsize=8)
    axes[0].legend(fontsize=7)
    axes[-1].set_xlabel("t [s]")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


# ------------------------------------------------------------------- identification
def identification_run(duration_s: float = 120.0, seed: int = 0,
                       pos_std: float = 0.003) -> dict[str, Any]:
    """Excitation in the pool, simulated at 20 Hz with IMU yaw noise and position noise,
    identified by RLS from positions and headings."""
    p = PAPER_PARAMS
    plan = plan_excitation(duration_s, p, seed=seed)
    sim = Simulator(p, SimSettings(initial_state=tuple(plan.x0), seed=seed))
    rng = np.random.default_rng(seed + 1)
    n = plan.tau.shape[0]
    rec = np.empty((n, 4))
    truth = np.empty((n, 5))
    for k in range(n):
        yaw, _ = sim.imu()
        s = sim.state
        truth[k] = s
        rec[k] = (sim.t, s[0] + rng.normal(0.0, pos_std), s[1] + rng.normal(0.0, pos_std), yaw)
        sim.make_step_wrench(plan.tau[k])
    res = identify(rec[:, 0], rec[:, 1], rec[:, 2], rec[:, 3], plan.tau)
    return {"plan": plan, "truth": truth, "res": res, "pos_std": pos_std,
            "yaw_std": sim.settings.yaw_noise_std_rad, "duration_s": duration_s}


def fig_identification(ident: dict[str, Any], path: Path) -> Path:
    plt = _plt()
    plan, truth, res = ident["plan"], ident["truth"], ident["res"]
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6))
    ax = axes[0]
    for drag, st in plan.check.states.items():
        ax.plot(st[:, 0], st[:, 1], lw=0.7, label=f"planned, {drag} drag")
    ax.plot(truth[:, 0], truth[:, 1], "k-", lw=0.4, alpha=0.6, label="simulated (literal)")
    _pool_box(ax)
    m = 0.2
    ax.plot([m, POOL_LENGTH_M - m, POOL_LENGTH_M - m, m, m],
            [m, m, POOL_WIDTH_M - m, POOL_WIDTH_M - m, m], "r:", lw=0.8, label="0.2 m margin")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend(fontsize=6, loc="upper right")
    ax.set_title("excitation run in the pool", fontsize=9)
    ax = axes[1]
    for fit in (res.surge, res.yaw):
        for i, name in enumerate(fit.names):
            true = getattr(PAPER_PARAMS, name)
            ax.plot(fit.row_times, fit.theta_history[:, i] / true, lw=0.9, label=name)
    ax.axhline(1.0, color="k", lw=0.6)
    ax.set_ylim(0.5, 1.5)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("online estimate / paper value")
    ax.legend(fontsize=7, ncol=2)
    ax.set_title("online RLS estimates", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


# ---------------------------------------------------------------------------- main
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None, help="write the report as Markdown here")
    ap.add_argument("--figures", default=None, help="directory for the PNG figures "
                    "(default: figures/ next to --out)")
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    out = Path(args.out) if args.out else None
    figdir = Path(args.figures) if args.figures else (out.parent / "figures" if out else None)
    if figdir:
        figdir.mkdir(parents=True, exist_ok=True)

    def rel(p: Path) -> str:
        return os.path.relpath(p, out.parent) if out else str(p)

    # ---- Sec. 4: simulation cases
    sim_cases: list[Case] = []
    for drag in ("literal", "fossen"):
        sim_cases.append(run_case("paper_line", "improved", drag))
        for ctrl in ("improved", "traditional", "backstepping", "backstepping_clipped"):
            sim_cases.append(run_case("paper_square", ctrl, drag))
    by = {(c.trajectory, c.controller, c.drag): c for c in sim_cases}
    # ---- Sec. 5: pool experiments in simulation
    pool_cases: list[Case] = []
    for drag in ("literal", "fossen"):
        pool_cases.append(run_case("pool_line", "improved", drag))
        for ctrl in ("improved", "traditional", "backstepping_clipped", "backstepping"):
            pool_cases.append(run_case("pool_square", ctrl, drag))
    by.update({(c.trajectory, c.controller, c.drag): c for c in pool_cases})
    # ---- Sec. 2.3: identification
    ident = identification_run()

    md: list[str] = []
    md += ["# Reproduction of Hou et al. (2020) in simulation", "",
           "Generated by `python bench/reproduce_paper.py --out docs/reproduction.md` (do not "
           "edit by hand; rerun it). Every closed-loop run uses the offline runner "
           "(`bsr_sim.runner.run_closed_loop`): the nonlinear surge/yaw model of Eq. (12) with "
           "the paper's identified parameters as the plant, the controller fed the true state, "
           "no sensor noise, no disturbance, no thruster mismatch. Controller settings are the "
           "paper's (T = 0.05 s, Np = 25, Nc = 15, Q = I, R = 5 I, ρ = 10, |Fu| ≤ 3 N, "
           "|Fr| ≤ 0.086 N·m, |ΔFu| ≤ 0.08 N, |ΔFr| ≤ 0.02 N·m). MSE is the mean over the "
           "run of the squared error to the reference at the same time (θ wrapped), in m², "
           "m², rad², as in Tables 3-4.", "",
           "Drag readings: `literal` is Eq. (10)-(11) as printed (b3 < 0: the surge drag "
           f"peaks at {PAPER_PARAMS.envelope().drag_peak:.2f} N near "
           f"{PAPER_PARAMS.envelope().u_peak:.2f} m/s and falls beyond it); `fossen` reads "
           "the quadratic term as always damping (see `bsr_model.params`). The paper's "
           "parameters are printed in the literal form; which reading its own simulator used is "
           "not stated.", ""]

    # Sec. 4 table
    md += ["## Simulation cases (Sec. 4, Figures 6-17)", "",
           "Case I: line x_d = y_d = 0.5 t, 15 s, x0 = 0 (Eq. 30). Case II: 17.5 m square at "
           "0.5 m/s per side, 140 s, x0 = [0, 4, π/4, 0, 0] (Eq. 31). The paper shows these "
           "as figures only (no MSE table).", ""]
    md += _case_table(sim_cases)
    md += [""]
    infeasible = sorted({(c.trajectory, c.feasible) for c in sim_cases
                         if c.drag == "fossen" and c.feasible})
    if infeasible:
        md += ["With the `fossen` reading the paper's 0.5 m/s references are **infeasible** "
               "(the damping grows with speed, so holding them needs more than the 3 N "
               "limit): " + "; ".join(f"{n}: {r}" for n, r in infeasible) + ". Those rows "
               "show the robot falling behind, not a controller defect.", ""]
    imp, tra = by[("paper_square", "improved", "literal")], by[("paper_square", "traditional",
                                                                 "literal")]
    p = PAPER_PARAMS
    corners = (35.0, 70.0, 105.0)
    md += ["### Control increments, Case II (Figure 14)", "",
           "Largest per-sample increments in three phases: the start (t < 2 s, the initial "
           "error), around the three corners (±3 s) and elsewhere.", "",
           "| controller (literal drag) | start \\|ΔFu\\| / \\|ΔFr\\| | corners "
           "\\|ΔFu\\| / \\|ΔFr\\| | elsewhere \\|ΔFu\\| / \\|ΔFr\\| | samples beyond "
           "an increment limit | MSE x / y / θ |",
           "|---|---|---|---|---|---|"]
    phase_max = {}
    for c in (tra, imp):
        dtau = np.abs(np.diff(np.vstack([np.zeros((1, 2)), c.run.tau]), axis=0))
        nviol = _violations(c.run)[1]
        t = c.run.t
        start = t < 2.0
        near = np.any([np.abs(t - tc) <= 3.0 for tc in corners], axis=0)
        rest = ~(start | near)
        ph = {k: dtau[mask].max(axis=0) for k, mask in
              (("start", start), ("corners", near), ("elsewhere", rest))}
        phase_max[c.controller] = ph
        md.append(f"| {CONTROLLER_LABEL[c.controller]} | "
                  + " | ".join(f"{v[0]:.3f} N / {v[1]:.4f} N·m" for v in ph.values())
                  + f" | {nviol} | {_mse(c.m)} |")
    ratio_u = tra.m["max_abs_dtau"][0] / imp.m["max_abs_dtau"][0]
    tc = phase_max["traditional"]["corners"]
    corner_jump = bool(np.any(tc > np.array(p.dtau_max) + 1e-9))
    md += ["", f"The traditional MPC (input, not increment, as decision variable; no "
           f"increment constraint) makes the largest jump, {ratio_u:.0f} times the improved "
           f"MPC's largest surge increment; the improved MPC stays within |ΔFu| ≤ "
           f"{p.dfu_max} N and |ΔFr| ≤ {p.dfr_max} N·m throughout."]
    if corner_jump:
        md += ["As in Figure 14, the traditional MPC also jumps beyond the increment limits "
               "at the corners."]
    else:
        md += [f"Unlike Figure 14, here its jump happens only at the start: at the corners "
               f"its increments stay below the limits ({tc[0]:.3f} N, {tc[1]:.4f} N·m; "
               f"likely because the 1.25 s horizon previews the heading change and R = 5 I "
               f"penalises large inputs). The paper's sharp corner increments are not "
               f"reproduced by this formulation."]
    md += [""]
    bs, bsc = (by[("paper_square", "backstepping", "literal")],
               by[("paper_square", "backstepping_clipped", "literal")])
    bsf = by[("paper_square", "backstepping", "fossen")]
    md += ["### Backstepping on Case II (Figures 15-17)", ""]
    if bs.run.diverged:
        md += [f"With the literal drag the unconstrained backstepping law **diverges** on "
               f"Case II: {bs.run.reason}. To remove the initial error it commands up to |Fu| = "
               f"{bs.m['max_abs_tau'][0]:.2f} N and |Fr| = {bs.m['max_abs_tau'][1]:.3f} N·m "
               f"(the paper reports jumps to -6 N and -0.18 N·m at the start, Figure 17); a "
               f"surge force above the literal drag peak "
               f"({PAPER_PARAMS.envelope().drag_peak:.2f} N) pushes the speed past the peak, "
               f"where the literal drag falls with speed and the model runs away."]
    else:
        md += [f"Unconstrained backstepping with the literal drag: MSE {_mse(bs.m)}, peak "
               f"|Fu| {bs.m['max_abs_tau'][0]:.2f} N."]
    md += ["", f"Clipped to the thrust limits (as the paper's experiment did): MSE "
           f"{_mse(bsc.m)}, peak |ΔFu| {bsc.m['max_abs_dtau'][0]:.2f} N per sample "
           f"({_violations(bsc.run)[1]} samples beyond the increment limits: the clip bounds "
           f"the input, not its rate). With the `fossen` drag the unconstrained law does not "
           f"diverge (MSE {_mse(bsf.m)}) but asks for |Fu| up to "
           f"{bsf.m['max_abs_tau'][0]:.1f} N and |Fr| up to {bsf.m['max_abs_tau'][1]:.3f} "
           f"N·m, beyond the 3 N / 0.086 N·m thrusters.", ""]

    # Table 3 / 4
    md += ["## Pool experiments in simulation (Sec. 5)", "",
           "pool_line: (0.5, 1.0) → (3.0, 1.0) m, x0 = [0.45, 1.0, 35°, 0, 0]; pool_square: "
           "2 m square counter-clockwise from (1.0, 0.25) m, x0 = [1.0, 0.25, -140°, 0, 0]; "
           "both at 0.2 m/s (the suite's default; the paper does not state the speed) in the "
           "3.5 m × 2.5 m pool, MPC wall constraints on. The paper's "
           "values are measured on the real robot (camera localization, IMU, thruster "
           "mismatch, reflected waves); ours are the ideal plant with the true state, so "
           "they show what the controllers do, not the experiment's noise.", "",
           "### Table 3: MSE of the improved MPC", "",
           "| trajectory | paper x / y / θ | simulated, literal | simulated, fossen |",
           "|---|---|---|---|"]
    for tr in ("pool_line", "pool_square"):
        md.append(f"| {tr} | {_paper(PAPER_TABLE3[tr])} | "
                  f"{_mse(by[(tr, 'improved', 'literal')].m)} | "
                  f"{_mse(by[(tr, 'improved', 'fossen')].m)} |")
    line = by[("pool_line", "improved", "literal")].m["mse"]
    sqm = by[("pool_square", "improved", "literal")].m["mse"]
    md += ["", f"The ideal-plant MSEs are well below the experiment's: pool line x / y "
           f"{PAPER_TABLE3['pool_line'][0] / line[0]:.0f} / "
           f"{PAPER_TABLE3['pool_line'][1] / line[1]:.0f} times smaller, pool square θ "
           f"{PAPER_TABLE3['pool_square'][2] / sqm[2]:.1f} times smaller. The paper itself "
           f"attributes its errors to the localization, the sensors and thruster differences "
           f"(Sec. 5.3.1), none of which this simulation contains; the square's θ error, which "
           f"the heading jumps of the reference dominate, comes closest."]
    md += ["", "### Table 4: pool square, three controllers", "",
           "| controller | paper x / y / θ | simulated, literal | simulated, fossen | run "
           "(literal) |", "|---|---|---|---|---|"]
    for ctrl, key in (("traditional", "traditional"), ("backstepping_clipped", "backstepping"),
                      ("backstepping", None), ("improved", "improved")):
        lit, fos = by[("pool_square", ctrl, "literal")], by[("pool_square", ctrl, "fossen")]
        md.append(f"| {CONTROLLER_LABEL[ctrl]} | "
                  f"{_paper(PAPER_TABLE4[key]) if key else '—'} | {_mse(lit.m)} | "
                  f"{_mse(fos.m)} | {_status(lit)} |")
    md += [""]
    md += ["All pool runs in detail:", ""]
    md += _case_table(pool_cases)
    # honest comparison of the orderings
    sq = {c: by[("pool_square", c, "literal")].m["mse"] for c in
          ("improved", "traditional", "backstepping_clipped")}
    best = {i: min(sq, key=lambda c, i=i: sq[c][i]) for i in range(3)}
    md += ["", "Ordering (literal drag, lowest MSE per state): "
           + ", ".join(f"{lab}: {CONTROLLER_LABEL[best[i]]}"
                       for i, lab in enumerate(("x", "y", "θ")))
           + ". The paper has the proposed MPC lowest in all three.", ""]
    # θ share of the initial heading error
    r = by[("pool_square", "improved", "literal")].run
    e = _errors(r)
    n5 = int(round(5.0 / r.model.T))
    share = float(np.sum(e[:n5, 2] ** 2) / max(np.sum(e[:, 2] ** 2), 1e-12))
    md += [f"The θ MSE of the pool square comes {'mostly' if share > 0.5 else 'partly'} from "
           f"the start (x0 heads -140° while the first side heads 0°: {100 * share:.0f} % of "
           f"the improved MPC's squared θ error falls in the first 5 s), the rest from the "
           f"three 90° heading jumps of the reference at the corners (the paper names these "
           f"for its 0.437 rad²).", ""]

    # identification
    res = ident["res"]
    md += ["## Identification (Sec. 2.3)", "",
           f"Open-loop excitation (`bsr_mpc.excitation`: surge pulses at the largest "
           f"allowed slope and levels below the literal drag peak, a yaw chirp "
           f"0.02-0.8 Hz with a slow offset), {ident['duration_s']:.0f} s at 20 Hz, planned "
           f"to keep 0.2 m from the walls for both drag readings (clearance "
           f"{ident['plan'].check.min_clearance_m['literal']:.2f} m literal, "
           f"{ident['plan'].check.min_clearance_m['fossen']:.2f} m fossen), run on "
           f"`bsr_sim.sim_core.Simulator` (literal drag) with its IMU yaw noise "
           f"({ident['yaw_std']} rad) and {1e3 * ident['pos_std']:.0f} mm position noise; "
           f"RLS (Θ0 = 0, P0 = 1e5 I) on Eq. (10)-(11) with speeds from differenced "
           f"positions and headings, as `bsr-identify` runs it.", "",
           "| parameter | paper (true here) | estimate | std | error | flagged |",
           "|---|---|---|---|---|---|"]
    for name in ("a1", "a2", "a3", "b1", "b2", "b3"):
        true = getattr(PAPER_PARAMS, name)
        v, s = res.values[name], res.std[name]
        md.append(f"| {name} | {true:.5g} | {v:.5g} | {s:.2g} | "
                  f"{100 * (v - true) / abs(true):+.1f} % | "
                  f"{'poorly determined' if name in res.poorly_determined else ''} |")
    md += ["", f"Fit: yaw R² {res.yaw.r2:.5f}, surge R² {res.surge.r2:.5f}; condition numbers "
           f"{res.yaw.condition:.0f} (yaw), {res.surge.condition:.0f} (surge). At 20 Hz a3 "
           "(r|r| is about 0.2 % of the yaw drag) cannot be resolved and is flagged; a1 (the "
           "17 ms yaw transient is shorter than a sample) comes with a few percent "
           "uncertainty.", ""]

    # figures
    if figdir:
        lit_sq = [by[("paper_square", c, "literal")] for c in ("improved", "traditional")]
        figs = [
            ("Case I, improved MPC (Figures 6-7)",
             fig_paths([by[("paper_line", "improved", "literal")]], "Case I line, literal drag",
                       figdir / "case1_path.png")),
            ("Case I state errors",
             fig_errors([by[("paper_line", "improved", "literal")]], "Case I errors",
                        figdir / "case1_errors.png")),
            ("Case II, improved vs traditional MPC vs clipped backstepping (Figures 9, 12, 15)",
             fig_paths(lit_sq + [bsc], "Case II square, literal drag",
                       figdir / "case2_paths.png")),
            ("Case II state errors (Figures 10, 13, 16)",
             fig_errors(lit_sq + [bsc], "Case II errors, literal drag",
                        figdir / "case2_errors.png")),
            ("Case II control increments (Figure 14)",
             fig_signals(lit_sq, "dtau", "Case II increments, literal drag",
                         figdir / "case2_increments.png")),
            ("Case II control inputs, improved MPC vs backstepping (Figures 11, 17)",
             fig_signals([imp, bsc, bs], "tau", "Case II inputs, literal drag",
                         figdir / "case2_inputs.png")),
            ("Pool line, improved MPC (Figure 21)",
             fig_paths([by[("pool_line", "improved", "literal")]], "pool line, literal drag",
                       figdir / "pool_line_path.png", pool=True)),
            ("Pool square, three controllers (Figure 24)",
             fig_paths([by[("pool_square", c, "literal")] for c in
                        ("improved", "traditional", "backstepping_clipped")],
                       "pool square, literal drag", figdir / "pool_square_paths.png",
                       pool=True)),
            ("Pool square state errors",
             fig_errors([by[("pool_square", c, "literal")] for c in
                         ("improved", "traditional", "backstepping_clipped")],
                        "pool square errors, literal drag", figdir / "pool_square_errors.png")),
            ("Identification run and online estimates",
             fig_identification(ident, figdir / "identification.png")),
        ]
        md += ["## Figures", ""]
        for title, path in figs:
            md += [f"**{title}**", "", f"![{title}]({rel(path)})", ""]

    md += [f"Total run time of the bench: {time.perf_counter() - t_start:.0f} s."]
    text = "\n".join(md) + "\n"
    if out:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text)
    _print_console(sim_cases, pool_cases, by, ident)
    if out:
        print(f"\nwrote {out}" + (f" and {len(list(figdir.glob('*.png')))} figures in {figdir}"
                                  if figdir else ""))
    return 0


def _print_console(sim_cases: list[Case], pool_cases: list[Case], by: dict, ident) -> None:
    print("Simulation cases (Sec. 4)")
    hdr = (f"{'reference':<13}{'controller':<23}{'drag':<8}{'MSE x':>9}{'MSE y':>9}"
           f"{'MSE th':>9}{'|dFu|max':>10}{'|dFr|max':>10}  run")
    for group in (sim_cases, pool_cases):
        print(hdr)
        for c in group:
            m = c.m
            print(f"{c.trajectory:<13}{CONTROLLER_LABEL[c.controller]:<23}{c.drag:<8}"
                  f"{m['mse'][0]:>9.4f}{m['mse'][1]:>9.4f}{m['mse'][2]:>9.4f}"
                  f"{m['max_abs_dtau'][0]:>10.3f}{m['max_abs_dtau'][1]:>10.4f}  {_status(c)}")
        print()
    print("Table 3 (improved MPC)          paper x/y/th        sim literal               "
          "sim fossen")
    for tr in ("pool_line", "pool_square"):
        print(f"  {tr:<29} {_paper(PAPER_TABLE3[tr]):<19} "
              f"{_mse(by[(tr, 'improved', 'literal')].m):<25} "
              f"{_mse(by[(tr, 'improved', 'fossen')].m)}")
    print("Table 4 (pool square)")
    for ctrl, key in (("traditional", "traditional"), ("backstepping_clipped", "backstepping"),
                      ("improved", "improved")):
        print(f"  {CONTROLLER_LABEL[ctrl]:<29} {_paper(PAPER_TABLE4[key]):<19} "
              f"{_mse(by[('pool_square', ctrl, 'literal')].m):<25} "
              f"{_mse(by[('pool_square', ctrl, 'fossen')].m)}")
    res = ident["res"]
    errs = []
    for k, v in res.values.items():
        true = getattr(PAPER_PARAMS, k)
        errs.append(f"{k} {v:.4g} ({100 * (v - true) / abs(true):+.1f} %)")
    print("Identification (20 Hz, noisy):", ", ".join(errs), "| flagged:",
          ", ".join(res.poorly_determined) or "none")


if __name__ == "__main__":
    sys.exit(main())
