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

3. The machine's condition, since the figures above follow it (the same code ran at half the
   speed in some hours than in others here): the share of the CPU time the hypervisor took
   for others during each lockstep run (``steal`` in ``/proc/stat``), and before each default
   lockstep run the floor of ``bench/rclpy_floor.py`` (a ring of four relays doing nothing
   but pass the message on, with the suite's LeanSpinner and a camera-sized first hop): the
   lockstep speed that the four processes of the loop could reach with no work at all, in
   those minutes. The graph's speed over that floor is the part that depends on the code.

Each run goes through ``bsr-launch sim --json`` on a leased ROS domain of this machine.
Usage: python bench/graph.py [--duration 60] [--lockstep-runs 5] [--no-floor]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import subprocess
import sys
from pathlib import Path
from statistics import median

from bsr_ros.procs import DomainLease

FLOOR = Path(__file__).with_name("rclpy_floor.py")


def _cpu_times() -> tuple[int, int]:
    """(all, steal) CPU ticks of the machine so far (``/proc/stat``; zeros elsewhere)."""
    try:
        with open("/proc/stat") as f:
            fields = [int(v) for v in f.readline().split()[1:]]
    except (OSError, ValueError):
        return 0, 0
    # user nice system idle iowait irq softirq steal (guest time is inside user)
    return sum(fields[:8]), (fields[7] if len(fields) > 7 else 0)


def _steal_share(before: tuple[int, int], after: tuple[int, int]) -> float:
    total = after[0] - before[0]
    return (after[1] - before[1]) / total if total > 0 else float("nan")


def _floor() -> float:
    """The lockstep bound [x] that bench/rclpy_floor.py measures now (4 relays, image hop)."""
    res = subprocess.run([sys.executable, str(FLOOR), "--hops", "4", "--image", "--rounds",
                          "300"], capture_output=True, text=True, timeout=300)
    m = re.search(r"lockstep bound at a 50 ms step \[x\]\s+([0-9.]+)", res.stdout)
    if res.returncode != 0 or m is None:
        raise SystemExit(f"bench/graph.py: the floor run failed: {res.stderr.strip()[-500:]}")
    return float(m.group(1))


def _launch(domain: int, *args: str, fifo: bool = False) -> dict:
    """One ``bsr-launch sim --json`` run; its result, with ``steal`` (the machine's CPU share
    stolen meanwhile) added."""
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain))
    env.pop("BSR_LOCKSTEP_FIFO", None)
    if fifo:
        env["BSR_LOCKSTEP_FIFO"] = "1"
    before = _cpu_times()
    res = subprocess.run([sys.executable, "-m", "bsr_ros.launcher", "sim", "--json", *args],
                         env=env, capture_output=True, text=True, timeout=900)
    after = _cpu_times()
    if res.returncode != 0:
        raise SystemExit(f"bench/graph.py: run failed: {res.stderr.strip()[-500:]}")
    run = json.loads(res.stdout.strip().splitlines()[-1])["runs"][0]
    run["steal"] = _steal_share(before, after)
    return run


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0, help="real-time run length [s]")
    ap.add_argument("--lockstep-runs", type=int, default=5,
                    help="lockstep runs (identical; their speed varies run to run) [default 5]")
    ap.add_argument("--no-floor", action="store_true",
                    help="skip the ring floor measured before each default lockstep run")
    args = ap.parse_args()
    with DomainLease() as domain:
        locks, fifos, floors = [], [], []
        for _ in range(max(1, args.lockstep_runs)):
            if not args.no_floor:
                floors.append(_floor())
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
        speeds = [r["timing"]["sim_per_wall"] for r in runs]
        same = all(r["mse"] == lock["mse"] for r in runs)
        print(f"{label:<34}{median(speeds):>12.2f}  "
              f"pool square 0.2 m/s, {lock['duration_s']:.0f} s, {len(runs)} runs "
              f"({', '.join(f'{v:.2f}' for v in speeds)}, in run order), MSE "
              f"{[round(v, 4) for v in lock['mse']]}"
              f"{' in every run' if same else ' (runs differ!)'}")
        print(f"{'  CPU stolen by the host, median':<34}"
              f"{100 * median([r['steal'] for r in runs]):>11.1f}%  "
              f"({', '.join(f'{100 * v:.1f}' for v in (r['steal'] for r in runs))} %)")
    if floors:
        ratio = [r["timing"]["sim_per_wall"] / f for r, f in zip(locks, floors, strict=True)]
        print(f"{'ring floor [x], median':<34}{median(floors):>12.2f}  "
              f"bench/rclpy_floor.py --hops 4 --image before each default run "
              f"({', '.join(f'{v:.2f}' for v in floors)})")
        print(f"{'  lockstep / floor, median':<34}{median(ratio):>12.2f}  "
              f"({', '.join(f'{v:.2f}' for v in ratio)}): the code's share, machine aside")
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
