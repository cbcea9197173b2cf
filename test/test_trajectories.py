"""Reference trajectories: the paper's equations, feasibility reports, waypoint files."""

import numpy as np
import pytest

from bsr_model import ModelParams, rk4_step
from bsr_mpc.trajectories import TrajectoryError, make_trajectory


def test_case_i_is_eq_30():
    p = ModelParams()
    tr = make_trajectory("paper_line")
    for t in (0.0, 3.0, 14.9):
        xd, tau = tr.sample(t, p)
        np.testing.assert_allclose(xd[:2], [0.5 * t, 0.5 * t], atol=1e-12)
        assert xd[2] == pytest.approx(np.pi / 4)
        assert xd[3] == pytest.approx(np.hypot(0.5, 0.5))
        # feed-forward = literal drag at 0.707 m/s
        assert tau[0] == pytest.approx(4.818 * 0.70711 - 4.8276 * 0.5, abs=1e-3)
    np.testing.assert_allclose(tr.x0, [0, 0, 0, 0, 0])


def test_case_ii_is_eq_31():
    p = ModelParams()
    tr = make_trajectory("paper_square")
    pts = {10: (5.0, 3.0), 50: (17.5, 3 - 0.5 * 15), 90: (17.5 - 0.5 * 20, -14.5),
           120: (0.0, -14.5 + 0.5 * 15)}
    for t, xy in pts.items():
        np.testing.assert_allclose(tr.sample(float(t), p)[0][:2], xy, atol=1e-9)
    np.testing.assert_allclose(tr.x0, [0, 4, np.pi / 4, 0, 0])
    # heading continuous (unwrapped): three -90 deg steps
    th = tr.sample(np.array([10.0, 50.0, 90.0, 120.0]), p)[0][:, 2]
    np.testing.assert_allclose(np.diff(th), -np.pi / 2, atol=1e-12)


def test_feasibility_names_the_first_infeasible_time_and_why():
    fossen = ModelParams(drag="fossen")
    rep = make_trajectory("paper_line").check_feasible(fossen)
    assert not rep.ok and rep.t_first == 0.0
    assert "surge force" in rep.reason and "exceeds the limit 3.0 N" in rep.reason
    assert make_trajectory("paper_line").check_feasible(ModelParams()).ok
    rep = make_trajectory("pool_square", speed=0.2).check_feasible(ModelParams(), u_cap=0.1)
    assert not rep.ok and "cap" in rep.reason


def test_circle_feed_forward_reproduces_the_reference_open_loop():
    p = ModelParams(drag="fossen")
    tr = make_trajectory("circle", speed=0.15)
    xd0, _ = tr.sample(0.0, p)
    x = xd0.copy()
    for k in range(40):  # 2 s open loop on the feed-forward alone
        _, tau = tr.sample(k * p.T + 0.5 * p.T, p)
        x = rk4_step(x, tau, p.T, p)
    xd, _ = tr.sample(40 * p.T, p)
    np.testing.assert_allclose(x[:3], xd[:3], atol=5e-3)
    np.testing.assert_allclose(x[3:], xd[3:], atol=5e-3)


def test_waypoint_files(tmp_path):
    good = tmp_path / "w.csv"
    good.write_text("t,x,y\n0,0.5,0.5\n10,2.5,0.5\n20,2.5,2.0\n")
    tr = make_trajectory("waypoints", waypoints=good)
    p = ModelParams()
    xd, _ = tr.sample(5.0, p)
    np.testing.assert_allclose(xd[:4], [1.5, 0.5, 0.0, 0.2])
    bad = tmp_path / "b.csv"
    bad.write_text("time,x,y\n0,0,0\n")
    with pytest.raises(TrajectoryError, match="header"):
        make_trajectory("waypoints", waypoints=bad)
    bad.write_text("t,x,y\n0,0,0\n0,1,1\n")
    with pytest.raises(TrajectoryError, match="increase"):
        make_trajectory("waypoints", waypoints=bad)
    with pytest.raises(TrajectoryError, match="unknown trajectory"):
        make_trajectory("spiral")
    with pytest.raises(TrajectoryError, match="speed"):
        make_trajectory("pool_line", speed=-1)
