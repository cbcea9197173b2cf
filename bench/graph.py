"""Benchmark: the full graph (five node processes over DDS) on the pool square.

1. Lockstep (sim time): simulated seconds per wall second of the stepping phase, the median of
   --lockstep-runs identical runs (their speed varies by about 15 % from run to run here);
   the same with the loop under SCHED_FIFO (``BSR_LOCKSTEP_FIFO=1``), each such run right
   after a default one (the machine's speed drifts).
2. Real time at 20 Hz: latency from a measurement's stamp (camera image, IMU and ground truth
   share it) to the receipt of the thruster command carrying that stamp (its reception by the
   DDS reader of the launcher's monitor, whose DDS threads run one real-time priority above
   the loop; also to the monitor's callback, an observer's thread), median / p99 / max,
   and missed cycles (a command that never came, or came after the next measurement) over the
   run: the --duration seconds of the reference, which the trajectory publisher starts 1 s
   after the controller's first answer; once for the whole run and once in steady state (from
   2 s after its start). The cycles between the first command and the reference's start
   (the graph connecting, the robot held at rest) are reported apart, with their misses.

Each run goes through ``bsr-launch sim --json`` on a leased ROS domain of this machine.
Usage: python bench/graph.py [--duration 60]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys

from bsr_ros.procs import DomainLease


def _launch(domain: int, *args: str, fifo: bool = False) -> dict:
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain))
    env.pop("BSR_LOCKSTEP_FIFO", None)
    if fifo:
        env["BSR_LOCKSTEP_FIFO"] = "1"
    res = subprocess.run([sys.executable, "-m", "bsr_ros.launcher", "sim", "--json", *args],
                         env=env, capture_output=True, text=True, timeout=900)
    if res.returncode != 0:
        raise SystemExit(f"bench/graph.py: run failed: {res.stderr.strip()[-500:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])["runs"][0]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0, help="real-time run length [s]")
    ap.add_argument("--lockstep-runs", type=int, default=5,
                    help="lockstep runs (identical; their speed varies run to run) [default 5]")
    args = ap.parse_args()
    with DomainLease() as domain:
        locks, fifos = [], []
        for _ in range(max(1, args.lockstep_runs)):
            locks.append(_launch(domain, "--trajectory", "pool_square", "--speed", "0.2"))
            fifos.append(_launch(domain, "--trajectory", "pool_square", "--speed", "0.2",
                                 fifo=True))
        # the pool square at 0.1 m/s lasts 80 s; --duration cuts it
        rt = _launch(domain, "--trajectory", "pool_square", "--speed", "0.1", "--realtime",
                     "--duration", str(args.duration))
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python "
          f"{platform.python_version()}")
    print(f"{'run':<34}{'value':>12}  notes")
    lock = locks[0]
    for label, runs in (("lockstep sim s per wall s, median", locks),
                        ("  the same, loop under SCHED_FIFO", fifos)):
        speeds = sorted(r["timing"]["sim_per_wall"] for r in runs)
        same = all(r["mse"] == lock["mse"] for r in runs)
        print(f"{label:<34}{speeds[len(speeds) // 2]:>12.2f}  "
              f"pool square 0.2 m/s, {lock['duration_s']:.0f} s, {len(runs)} runs "
              f"({', '.join(f'{v:.2f}' for v in speeds)}), MSE "
              f"{[round(v, 4) for v in lock['mse']]}"
              f"{' in every run' if same else ' (runs differ!)'}")
    t = rt["timing"]
    st = t.get("steady") or {}
    for label, part in (("whole run", t), (f"steady, from {st.get('after_s', 0):.0f} s", st)):
        lat = part.get("latency_ms") or {}
        print(f"{'real time, ' + label + ':':<34}")
        print(f"{'  latency median [ms]':<34}{lat.get('median', float('nan')):>12.2f}"
              f"  image stamp -> thrusters/command received (DDS)")
        print(f"{'  latency p99 [ms]':<34}{lat.get('p99', float('nan')):>12.2f}")
        print(f"{'  latency max [ms]':<34}{lat.get('max', float('nan')):>12.2f}")
        cb = part.get("callback_latency_ms") or {}
        if cb:
            print(f"{'  to the callback, median / p99':<34}{cb['median']:>12.2f}  "
                  f"{cb['p99']:.2f} ms: the same to the monitor's callback (an observer)")
        print(f"{'  missed cycles':<34}{part.get('missed_cycles', -1):>12d}  of "
              f"{part.get('cycles', 0)}")
    print(f"{'':<34}{'':>12}  cycles of the reference's run ({t.get('startup_cycles', 0)} "
          f"before it while the graph starts, {t.get('startup_missed', 0)} of those after the "
          f"first command missed); {rt['duration_s']:.0f} s at 20 Hz, MSE "
          f"{[round(v, 4) for v in rt['mse']]}")
    if t.get("missed_at_s"):
        print(f"{'':<34}{'':>12}  missed at {t['missed_at_s']} s after the start")
    print(f"{'real time: sim s per wall s':<34}{t['sim_per_wall']:>12.3f}")


if __name__ == "__main__":
    main()
