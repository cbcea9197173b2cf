"""bsr-simulate: the command-line contract (JSON keys, exit codes, outputs)."""

import json
import subprocess
import sys

import pytest

KEYS = {"controller", "trajectory", "drag", "duration_s", "diverged", "mse", "max_abs_tau",
        "max_abs_dtau", "limit_violations", "solver_status", "step_ms"}


def _run(*args):
    return subprocess.run([sys.executable, "-m", "bsr_sim.runner", *args], capture_output=True,
                          text=True, timeout=300)


def test_json_has_the_contract_keys_and_one_entry_per_controller(tmp_path):
    res = _run("--trajectory", "pool_line", "--compare", "improved", "backstepping", "--json",
               "--out", str(tmp_path))
    assert res.returncode == 0, res.stderr
    doc = json.loads(res.stdout)
    assert [r["controller"] for r in doc["runs"]] == ["improved", "backstepping"]
    for r in doc["runs"]:
        assert KEYS <= set(r)
        assert len(r["mse"]) == 3 and len(r["max_abs_tau"]) == 2
        assert set(r["step_ms"]) == {"median", "p99", "max"}
    names = {p.name for p in tmp_path.iterdir()}
    for stem in ("pool_line_improved_literal", "pool_line_backstepping_literal"):
        assert f"{stem}.csv" in names
        for fig in ("path", "errors", "inputs", "increments"):
            assert f"{stem}_{fig}.png" in names
    head = (tmp_path / "pool_line_improved_literal.csv").read_text().splitlines()[0]
    assert head.startswith("t,x,y,theta,u,r,x_d,y_d,theta_d,u_d,r_d,Fu,Fr")


@pytest.mark.parametrize("args,needle", [
    (["--trajectory", "paper_line", "--drag", "fossen"], "surge force"),
    (["--trajectory", "spiral"], "unknown trajectory"),
    (["--trajectory", "waypoints"], "--waypoints"),
    (["--trajectory", "pool_line", "--speed", "3"], "--speed"),
])
def test_bad_input_exits_2_with_one_line(args, needle):
    res = _run(*args)
    assert res.returncode == 2
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and needle in lines[0], res.stderr


def test_waypoints_and_divergence_exit_status(tmp_path):
    wp = tmp_path / "w.csv"
    wp.write_text("t,x,y\n0,0.6,0.6\n8,2.2,0.6\n16,2.2,1.8\n")
    res = _run("--trajectory", "waypoints", "--waypoints", str(wp), "--json")
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["runs"][0]["diverged"] is False
    # unclipped backstepping on Case II with the literal drag runs away: exit 1, one line
    res = _run("--trajectory", "paper_square", "--controller", "backstepping", "--json")
    assert res.returncode == 1
    assert "diverged" in res.stderr and "envelope" in res.stderr
