"""``bsr-launch``: start the suite as separate node processes and report the run.

``bsr-launch sim`` (also ``launch/sim.py``) starts the simulator, localization, trajectory
publisher, controller and thruster driver as five processes on the caller's ROS environment
(``ROS_DOMAIN_ID`` and the rest are inherited; discovery stays on localhost unless the caller
set a range), waits until each is up, and supervises them: Ctrl-C or any node dying stops all
of them, and a dead node is named with its exit status. In lockstep (default) every node runs on
the simulator's ``/clock``. When the simulator finishes (``sim.duration_s``) the launcher prints
the tracking metrics computed from ``sim/ground_truth`` against the reference, with
``--json`` as one object with the keys of ``bsr-simulate --json``.

Exit status: 0 on a completed run; 1 when a node died or the run diverged; 2 on bad input.
"""

from __future__ import annotations

import argparse
import json
import os
import struct
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from bsr_model.config import ConfigError, load_ros_params
from bsr_model.params import ModelParams
from bsr_mpc.mpc import MpcSettings
from bsr_mpc.trajectories import TRAJECTORY_NAMES, TrajectoryError, make_trajectory
from bsr_sim.runner import (
    CONTROLLERS,
    RunResult,
    format_table,
    metrics,
    run_from_stamps,
    write_outputs,
)

from .procs import (
    CPUS_ENV,
    RT_PRIO_DDS_ENV,
    RT_PRIO_ENV,
    CpuLatencyRequest,
    ProcessDiedError,
    ProcessGroup,
    loop_cpu_plan,
    loop_rt_plan,
    single_thread_math_env,
)
from .spin import LeanSpinner

__all__ = ["SIM_NODES", "default_config", "main"]

#: (node name, module) of the simulated suite, in start order.
SIM_NODES: tuple[tuple[str, str], ...] = (
    ("thruster_driver", "bsr_thrusters.driver_node"),
    ("controller", "bsr_mpc.controller_node"),
    ("localization", "bsr_localization.localization_node"),
    ("trajectory_publisher", "bsr_mpc.trajectory_node"),
    ("simulator", "bsr_sim.sim_node"),
)


def default_config(name: str = "sim.yaml") -> Path:
    """The repository's ``config/<name>``."""
    return Path(__file__).resolve().parents[2] / "config" / name


#: Niceness of the launcher's monitor thread in lockstep (it only observes the loop).
MONITOR_NICE = 10
#: Environment variable: ``1`` runs a lockstep loop under SCHED_FIFO as well (see
#: :func:`bsr_ros.procs.loop_rt_plan`); the default leaves lockstep time-shared
LOCKSTEP_FIFO_ENV = "BSR_LOCKSTEP_FIFO"
#: Lockstep: the monitor takes its messages in batches, every this many seconds [s]: woken
#: for each (ground truth, camera fix, diagnostics: three a step) it took a core from the
#: loop's nodes three times a step (lockstep 7.6-8.1x woken against 8.7-8.8x batched, two
#: interleaved pairs). Its deep queues hold a batch many times over.
MONITOR_BATCH_S = 0.02

#: Real-time latency statistics "steady" start this long after the reference starts [s].
STEADY_AFTER_S = 2.0

#: How long the graph's DDS discovery is given before the run proper [s]. Fast DDS matches
#: the pairs of processes that its initial announcements missed only at their first periodic
#: one, 3 s after each participant's creation, and a writer then waits up to a third of a
#: second for the new reader's shared-memory port (its health check) while holding the
#: writer's lock: a publish in the loop blocks that long. Real time: the reference starts at
#: least this long after the controller's first answer (``trajectory.start_delay_s`` when
#: that is shorter); every loop participant exists before that answer. Lockstep: the
#: simulator, started last, takes its first step no earlier than this after its start
#: (``sim.start_settle_s``).
DISCOVERY_SETTLE_S = 4.0


def _stamp_of_cdr(raw: bytes) -> int | None:
    """``header.stamp`` [ns] of a serialized message whose first field is a
    ``std_msgs/Header`` (CDR: 4 bytes of encapsulation, then int32 sec and uint32 nanosec)."""
    if len(raw) < 12 or raw[0] != 0 or raw[1] not in (0, 1):
        return None
    sec, nsec = struct.unpack_from("<iI" if raw[1] == 1 else ">iI", raw, 4)
    return sec * 1_000_000_000 + nsec


class _Monitor:
    """An in-process rclpy node that records what the metrics need.

    It takes its topics *serialized* (``raw=True``) and keeps the bytes, with the stamp read
    off the CDR header and the receipt time; messages are deserialized only when a metric
    asks for them, after the run. Deserializing ground truth, fixes and diagnostics as they
    came cost this process most of a core in lockstep, on the same two cores the loop runs on.
    """

    def __init__(self, namespace: str = "/bsr", command_timing: bool = True,
                 nice: int = 0, dds_rt_prio: int | None = None, batch_s: float = 0.0) -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseWithCovarianceStamped
        from nav_msgs.msg import Odometry
        from trajectory_msgs.msg import MultiDOFJointTrajectory

        self._rclpy = rclpy
        self._types = {"gt": Odometry, "fix": PoseWithCovarianceStamped,
                       "diag": DiagnosticArray, "ref": MultiDOFJointTrajectory}
        self.ref_start_ns: int | None = None
        self.lock = threading.RLock()  # the decoded views take it inside metric code holding it
        self._raw_gt: dict[int, bytes] = {}      # latest per stamp
        self._raw_fix: dict[int, bytes] = {}     # latest per stamp
        self._raw_diag: list[bytes] = []
        self._decoded: dict[str, Any] = {}
        # reception of each ground-truth stamp by this process's DDS reader [s, system clock]
        # (the callback's time where the middleware gives none): with batched takes the
        # callback runs up to ``batch_s`` later
        self.gt_wall: dict[int, float] = {}
        self._batch_s = float(batch_s)
        self.cmd_rx_ns: dict[int, int] = {}  # DDS reception in this process [ns, wall]
        self.cmd_cb_ns: dict[int, int] = {}  # the callback on the monitor's thread [ns, wall]
        self.dds_rt_note = ""  # why dds_rt_prio was not applied, if it was not
        self._stop = False
        self._setup_error: BaseException | None = None
        self._up = threading.Event()
        # rclpy's context, node and DDS participant are made on the monitor's own thread, so
        # that with ``nice`` > 0 (lockstep) it and the DDS threads it spawns yield the cores
        # to the loop's nodes: an observer's deliveries then fill idle time
        self._thread = threading.Thread(target=self._spin, args=(namespace, command_timing,
                                                                 nice, dds_rt_prio),
                                        daemon=True)
        self._thread.start()
        if not self._up.wait(60.0):
            raise TimeoutError("the launcher's monitor node did not come up within 60 s")
        if self._setup_error is not None:
            raise self._setup_error

    def _setup(self, namespace: str, command_timing: bool, nice: int,
               dds_rt_prio: int | None) -> None:
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import JointState

        from .qos import latched_qos

        if nice > 0:
            try:  # Linux: the niceness of this thread (and the threads it starts)
                os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), nice)
            except OSError:
                pass
        if dds_rt_prio is not None:
            # the DDS threads of this participant (started below, from this thread) inherit
            # SCHED_FIFO: a command's reception is stamped as it lands, not when a CPU is free
            # of the loop's nodes; this thread drops back to the default scheduler below
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(dds_rt_prio))
            except (OSError, AttributeError) as exc:
                self.dds_rt_note = f"SCHED_FIFO {dds_rt_prio} not applied: {exc}"
                dds_rt_prio = None
        rclpy = self._rclpy
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node("launch_monitor", namespace=namespace,
                                      context=self.context)
        deep = QoSProfile(depth=5000, reliability=ReliabilityPolicy.RELIABLE)
        n, t = self.node, self._types
        n.create_subscription(t["gt"], "sim/ground_truth", self._on_gt, deep, raw=True)
        n.create_subscription(t["ref"], "reference/trajectory", self._on_ref,
                              latched_qos(), raw=True)
        n.create_subscription(t["diag"], "/diagnostics", self._on_diag, deep, raw=True)
        if command_timing:  # only the real-time latency needs it: one wake-up less per step
            n.create_subscription(JointState, "thrusters/command", self._on_cmd, deep, raw=True)
        n.create_subscription(t["fix"], "localization/camera_fix", self._on_fix,
                              deep, raw=True)
        self._spinner = LeanSpinner(n, sigint=False)
        if dds_rt_prio is not None:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))

    @staticmethod
    def _ns(stamp: Any) -> int:
        return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)

    def _spin(self, namespace: str, command_timing: bool, nice: int,
              dds_rt_prio: int | None) -> None:
        from rclpy.executors import ExternalShutdownException

        try:
            self._setup(namespace, command_timing, nice, dds_rt_prio)
        except BaseException as exc:  # noqa: BLE001 - re-raised by __init__
            self._setup_error = exc
            self._up.set()
            return
        self._up.set()
        try:
            spinner, batch = self._spinner, self._batch_s
            while not self._stop and self._rclpy.ok(context=self.context):
                if spinner.spin_once(0.05) and batch > 0.0:
                    while spinner.spin_once(0.0):  # what else is queued, then sleep
                        pass
                    time.sleep(batch)
        except ExternalShutdownException:
            pass

    def _key(self, raw: bytes, kind: str) -> int | None:
        k = _stamp_of_cdr(raw)
        if k is None:  # not little/big-endian plain CDR: decode it the slow way
            from rclpy.serialization import deserialize_message

            k = self._ns(deserialize_message(raw, self._types[kind]).header.stamp)
        return k

    def _on_gt(self, raw: bytes, info: Any) -> None:
        rx = info.get("received_timestamp") if hasattr(info, "get") else None
        now = int(rx) * 1e-9 if rx else time.time()
        k = self._key(raw, "gt")
        with self.lock:
            self._raw_gt[k] = raw
            self.gt_wall.setdefault(k, now)
            self._decoded.pop("gt", None)

    def _on_cmd(self, raw: bytes, info: Any) -> None:
        now = time.time_ns()
        k = _stamp_of_cdr(raw)
        if k is not None:
            # reception by this process's DDS reader (system clock, like the stamps); the
            # callback's own time where the middleware gives none
            rx = info.get("received_timestamp") if hasattr(info, "get") else None
            with self.lock:
                self.cmd_rx_ns.setdefault(k, int(rx) if rx else now)
                self.cmd_cb_ns.setdefault(k, now)

    def _on_fix(self, raw: bytes) -> None:
        k = self._key(raw, "fix")
        with self.lock:
            self._raw_fix[k] = raw
            self._decoded.pop("fix", None)

    def _on_diag(self, raw: bytes) -> None:
        with self.lock:
            self._raw_diag.append(raw)
            self._decoded.pop("diag", None)

    # ------------------------------------------------------------------ decoded views
    def _view(self, kind: str) -> Any:
        """Decode (once, then cached until new data came) what the metrics read."""
        from rclpy.serialization import deserialize_message

        from .convert import ControllerSteps, controller_step, odometry_to_state

        with self.lock:
            if kind in self._decoded:
                return self._decoded[kind]
            if kind == "gt":
                out: Any = {k: odometry_to_state(deserialize_message(r, self._types["gt"]))
                            for k, r in self._raw_gt.items()}
            elif kind == "fix":
                out = {}
                for k, r in self._raw_fix.items():
                    p = deserialize_message(r, self._types["fix"]).pose.pose.position
                    out[k] = np.array([p.x, p.y])
            else:
                out = ControllerSteps()
                for r in self._raw_diag:
                    for st in deserialize_message(r, self._types["diag"]).status:
                        step = controller_step(st)
                        if step is not None:
                            out.add(step)
            self._decoded[kind] = out
            return out

    @property
    def gt(self) -> dict[int, np.ndarray]:
        """Ground-truth states by stamp [ns]."""
        return self._view("gt")

    @property
    def wrench(self) -> dict[int, np.ndarray]:
        """The controller's answer ``[Fu, Fr]`` by stamp [ns] (carried, exactly, by its
        per-step diagnostics: one delivery per step less than a ``cmd/wrench`` subscription,
        whose every publish pays for each subscriber on the loop's critical path)."""
        return self._view("diag").wrench

    @property
    def fix(self) -> dict[int, np.ndarray]:
        """Camera fixes ``[x, y]`` by stamp [ns]."""
        return self._view("fix")

    @property
    def status(self) -> dict[int, str]:
        """Solver status by stamp [ns] (the controller's per-step diagnostics)."""
        return self._view("diag").status

    @property
    def step_ms(self) -> dict[int, float]:
        """Controller compute time by stamp [ms]."""
        return self._view("diag").step_ms

    @property
    def slack(self) -> dict[int, float]:
        """MPC slack by stamp."""
        return self._view("diag").slack

    def timing_stats(self, realtime: bool, period_s: float,
                     settle_s: float = STEADY_AFTER_S,
                     duration_s: float | None = None) -> dict[str, Any]:
        """Sim seconds per wall second (lockstep: from the first step's ground truth to the
        last; real time: over the run); in real time also the latency from a measurement's
        stamp (camera image, IMU and ground truth share it) to the receipt of the thruster
        command carrying that stamp [ms] (its reception by this process's DDS reader), and
        the cycles whose command never came or came after the next measurement (missed);
        ``callback_latency_ms`` is the same to the monitor's callback (an observer's thread
        on the default scheduler: what it adds is not the loop's).

        Cycles count from the reference's start on, the run proper (from the first command
        if no reference came). Before it the graph is starting and the robot is held at rest
        (``startup_cycles``, with ``startup_missed`` of them missed: the first command comes
        while DDS discovery among the processes is still settling, which stalls the first few
        cycles). With ``duration_s`` the run ends that long after the reference's start:
        the measurements after it (the graph is being stopped, and the last of them go
        unanswered) are not counted. ``latency_ms`` / ``missed_cycles`` / ``missed_at_s``
        (seconds after the start) cover the run; ``steady`` the same from ``settle_s`` after
        its start.
        """
        with self.lock:
            ks = sorted(self.gt_wall)
            out: dict[str, Any] = {"sim_per_wall": None}
            # lockstep: from the first step (t_0 is republished while the simulator waits)
            span = ks if realtime else (ks[1:] or ks)
            if realtime and self.ref_start_ns is not None:  # the run, not the start's bursts
                span = [k for k in ks if k >= self.ref_start_ns] or ks
            if len(span) >= 2:
                wall = self.gt_wall[span[-1]] - self.gt_wall[span[0]]
                out["sim_per_wall"] = ((span[-1] - span[0]) * 1e-9 / wall if wall > 0
                                       else None)
            if realtime and ks:
                first = min(self.cmd_rx_ns) if self.cmd_rx_ns else ks[-1]
                if self.ref_start_ns is not None:
                    first = max(first, self.ref_start_ns)
                end = ks[-1]
                if duration_s is not None and self.ref_start_ns is not None:
                    end = min(end, self.ref_start_ns + int(duration_s * 1e9) + 1)
                loop = [k for k in ks[:-1] if first <= k < end]
                before = [k for k in ks[:-1] if k < first and self.cmd_rx_ns
                          and k >= min(self.cmd_rx_ns)]
                steady = [k for k in loop if k >= first + settle_s * 1e9]

                def is_missed(k: int) -> bool:  # no command, or after the next measurement
                    return k not in self.cmd_rx_ns or self.cmd_rx_ns[k] - k > period_s * 1e9

                def latency(cycles: list[int], at: dict[int, int]) -> dict[str, float] | None:
                    lat = np.array([(at[k] - k) * 1e-6 for k in cycles if k in at])
                    return ({"median": float(np.median(lat)),
                             "p99": float(np.percentile(lat, 99)),
                             "max": float(lat.max())} if lat.size else None)

                def stats(cycles: list[int]) -> tuple[dict[str, float] | None, int]:
                    return (latency(cycles, self.cmd_rx_ns),
                            sum(1 for k in cycles if is_missed(k)))

                out["latency_ms"], out["missed_cycles"] = stats(loop)
                out["callback_latency_ms"] = latency(loop, self.cmd_cb_ns)
                # when they were, in seconds after the start
                out["missed_at_s"] = [round((k - first) * 1e-9, 3) for k in loop
                                      if is_missed(k)]
                out["cycles"] = len(loop)
                out["startup_cycles"] = len([k for k in ks if k < first])
                out["startup_missed"] = stats(before)[1]  # from the first command on
                lat_s, missed_s = stats(steady)
                out["steady"] = {"after_s": settle_s, "latency_ms": lat_s,
                                 "missed_cycles": missed_s, "cycles": len(steady)}
        return out

    def camera_fix_stats(self) -> dict[str, Any]:
        """RMS of the camera fixes against the ground truth at the same stamps [m]."""
        with self.lock:
            ks = [k for k in self.fix if k in self.gt]
            n_img = len(self.gt)
            if not ks:
                return {"count": 0, "rms_m": None, "max_m": None, "rate": 0.0}
            err = np.array([np.hypot(*(self.fix[k] - self.gt[k][:2])) for k in ks])
        return {"count": len(ks), "rms_m": float(np.sqrt(np.mean(err**2))),
                "max_m": float(err.max()), "rate": len(ks) / max(n_img, 1)}

    def _on_ref(self, raw: bytes) -> None:
        k = self._key(raw, "ref")  # only the start time: deserializing it all took ~50 ms
        with self.lock:
            self.ref_start_ns = k

    def reached(self, t_rel_s: float) -> bool:
        """True once a ground-truth sample at ``t_rel_s`` after the reference start came."""
        with self.lock:
            if self.ref_start_ns is None or not self._raw_gt:
                return False
            return max(self._raw_gt) - self.ref_start_ns >= t_rel_s * 1e9

    def wait_for_publishers(self, topics: tuple[str, ...], timeout: float) -> None:
        """Wait (bounded) until every topic has a publisher this monitor has discovered."""
        ns = self.node.get_namespace().rstrip("/")
        deadline = time.monotonic() + timeout
        for topic in topics:
            full = topic if topic.startswith("/") else f"{ns}/{topic}"
            while self.node.count_publishers(full) < 1:
                if time.monotonic() > deadline:
                    raise TimeoutError(f"no publisher of '{full}' appeared within {timeout} s")
                time.sleep(0.02)

    def close(self) -> None:
        self._stop = True
        self._thread.join(timeout=2.0)
        self._spinner.destroy()
        self.node.destroy_node()
        self._rclpy.try_shutdown(context=self.context)


def _run_result(mon: _Monitor, ref: Any, model: ModelParams, controller: str,
                duration: float) -> RunResult:
    with mon.lock:
        if mon.ref_start_ns is None:
            raise RuntimeError("no reference/trajectory was received")
        return run_from_stamps(dict(mon.gt), dict(mon.wrench), dict(mon.status),
                               dict(mon.step_ms), dict(mon.slack), mon.ref_start_ns, duration,
                               lambda t: ref.sample(t, model)[0], model, controller, ref.name)


def _overrides_yaml(per_node: dict[str, dict[str, Any]]) -> str:
    """A ROS parameter file with one ``/**/<node>`` section per node (flat dotted keys)."""
    import yaml

    doc = {f"/**/{n}": {"ros__parameters": dict(v)} for n, v in per_node.items()}
    return yaml.safe_dump(doc, default_flow_style=None, sort_keys=False)


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="bsr-launch", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="what", required=True)
    sim = sub.add_parser("sim", help="the whole suite in simulation")
    sim.add_argument("--trajectory", default="pool_square", help=", ".join(TRAJECTORY_NAMES))
    sim.add_argument("--speed", type=float, default=None)
    sim.add_argument("--waypoints", default=None)
    sim.add_argument("--controller", default="improved", choices=CONTROLLERS)
    sim.add_argument("--drag", choices=("literal", "fossen"), default=None)
    sim.add_argument("--realtime", action="store_true")
    sim.add_argument("--duration", type=float, default=None)
    sim.add_argument("--seed", type=int, default=0)
    sim.add_argument("--record", default=None)
    sim.add_argument("--config", default=None)
    sim.add_argument("--json", action="store_true")
    sim.add_argument("--log-dir", default=None, help="node logs (default: a temporary dir)")
    sim.add_argument("--out", default=None, help="directory for the time series CSV and figures")
    from .launch_hw import add_host_parser, add_robot_parser

    add_host_parser(sub)
    add_robot_parser(sub)
    return ap


def launch_sim(args: argparse.Namespace) -> int:
    """Run ``bsr-launch sim``; returns the exit status."""
    cfg = Path(args.config) if args.config else default_config()
    try:
        flat = load_ros_params(cfg, "controller")
        model = ModelParams.from_flat(flat, where=str(cfg))
        if args.drag:
            model = model.replace(drag=args.drag)
        ref = make_trajectory(args.trajectory, speed=args.speed, waypoints=args.waypoints)
        mpc = MpcSettings.from_flat(flat, where=str(cfg))
        feas = ref.check_feasible(model, u_cap=mpc.u_cap)
        if not feas.ok:
            raise ConfigError(f"trajectory '{ref.name}' is infeasible: {feas.reason}")
        if args.record:
            rec = Path(args.record)
            if rec.exists() and (not rec.is_dir() or any(rec.iterdir())):
                raise ConfigError(f"--record {rec}: exists and is not an empty directory")
        if args.duration is not None and not 0 < args.duration <= 3600:
            raise ConfigError(f"--duration must be in (0, 3600] s, got {args.duration}")
        traj_flat = load_ros_params(cfg, "trajectory_publisher")
    except (ConfigError, TrajectoryError, ValueError) as exc:
        print(f"bsr-launch: {exc}", file=sys.stderr)
        return 2
    delay = float(traj_flat.get("trajectory.start_delay_s", 1.0))
    duration = args.duration if args.duration is not None else ref.duration
    lockstep = not args.realtime
    if not lockstep:
        delay = max(delay, DISCOVERY_SETTLE_S)
    shared: dict[str, Any] = {"use_sim_time": lockstep}
    if args.drag:
        shared["model.drag"] = args.drag
    per_node: dict[str, dict[str, Any]] = {
        "simulator": {"sim.mode": "lockstep" if lockstep else "realtime",
                      "sim.start_observers": (2 if args.record else 1) if lockstep else 0,
                      "sim.start_settle_s": DISCOVERY_SETTLE_S if lockstep else 0.0,
                      "sim.seed": int(args.seed),
                      # lockstep: sim time is the reference's time base, so the simulator
                      # knows when to stop; real time: the launcher stops the run once the
                      # reference (started after the simulator) is over
                      "sim.duration_s": float(delay + duration) if lockstep else 0.0,
                      "sim.initial_state": [float(v) for v in ref.x0]},
        "trajectory_publisher": {"trajectory.name": ref.name,
                                 "trajectory.speed": float(args.speed or 0.2),
                                 # real time: started first, it starts the reference once
                                 # the controller answers (lockstep: at sim time 0 + delay)
                                 "trajectory.start_on": ("startup" if lockstep
                                                         else "controller_ready"),
                                 "trajectory.start_delay_s": float(delay)},
        "controller": {"controller.type": args.controller, "mpc.pool_walls": bool(ref.in_pool)},
        "localization": {},
        "thruster_driver": {},
    }
    if args.waypoints:
        per_node["trajectory_publisher"]["trajectory.waypoints"] = str(
            Path(args.waypoints).resolve())
    env = dict(os.environ)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    env.update(single_thread_math_env())
    env["PYTHONUNBUFFERED"] = "1"
    # the loop's nodes on alternating CPUs (loop_cpu_plan); the others where they like
    loop = ["simulator", "localization", "controller", "thruster_driver"]
    pins = loop_cpu_plan(loop)
    # real time: the loop's nodes under SCHED_FIFO, rising along the loop (loop_rt_plan;
    # BSR_RT_PRIORITY=off leaves them to the default scheduler). Lockstep only with
    # BSR_LOCKSTEP_FIFO=1 (LOCKSTEP_FIFO_ENV): there the loop runs flat out, and takes the
    # CPUs from everything time-shared beside it, a test client's or a user's tools as well
    # (faster, but their clocks and deliveries lag). The observers (monitor, trajectory
    # publisher, recorder) keep the default scheduler, but the monitor's and the recorder's
    # DDS threads run one priority above the loop: an observer entirely on the default
    # scheduler fell behind a loop under SCHED_FIFO and lost messages (a recorder lost
    # thruster commands)
    try:
        prios = (loop_rt_plan(loop) if not lockstep or os.environ.get(LOCKSTEP_FIFO_ENV) == "1"
                 else {})
    except ValueError as exc:
        print(f"bsr-launch: {exc}", file=sys.stderr)
        return 2
    observer_dds_prio = max(int(v) for v in prios.values()) + 1 if prios else None

    def node_env(name: str) -> dict[str, str]:
        extra = {CPUS_ENV: pins[name]} if name in pins else {}
        if name in prios:
            extra[RT_PRIO_ENV] = prios[name]
        if name == "recorder" and observer_dds_prio is not None:
            extra[RT_PRIO_DDS_ENV] = str(observer_dds_prio)
        return dict(env, **extra) if extra else env

    log_dir = Path(args.log_dir) if args.log_dir else Path(tempfile.mkdtemp(prefix="bsr-launch-"))
    log_dir.mkdir(parents=True, exist_ok=True)
    # command-line choices as a second parameter file with node-specific sections: a
    # "-p" override on the command line would lose against the "/**/<node>" sections of cfg
    overrides = log_dir / "launch_overrides.yaml"
    nodes = [n for n, _ in SIM_NODES]
    if args.record:
        per_node["recorder"] = {"record.path": str(Path(args.record).resolve()),
                                "record.trajectory": ref.name,
                                "record.duration_s": float(duration)}
        nodes.append("recorder")
    overrides.write_text(_overrides_yaml({n: {**shared, **per_node[n]} for n in nodes}))
    # the monitor's DDS threads run one priority above the loop (in real time they time the
    # commands' arrival, which must not wait for a core; in lockstep they keep up with the
    # loop), its own thread on the default scheduler, in lockstep niced and taking batches
    mon = _Monitor(command_timing=args.realtime, nice=0 if args.realtime else MONITOR_NICE,
                   batch_s=0.0 if args.realtime else MONITOR_BATCH_S,
                   dds_rt_prio=observer_dds_prio)
    if mon.dds_rt_note:
        print(f"bsr-launch: monitor: {mon.dds_rt_note}", file=sys.stderr)
    group = ProcessGroup(log_dir, env=env)
    failed: str | None = None
    # real time: keep the CPUs out of deep idle states while the loop runs (CpuLatencyRequest;
    # BSR_CPU_LATENCY_US sets the bound in us, "off" leaves the CPUs alone)
    latency_req: CpuLatencyRequest | None = None
    want_us = os.environ.get("BSR_CPU_LATENCY_US", "0").strip()
    if not lockstep and want_us != "off":
        try:
            latency_req = CpuLatencyRequest(int(want_us))
        except ValueError as exc:
            raise SystemExit(f"bsr-launch: BSR_CPU_LATENCY_US={want_us!r}: {exc}") from exc
        if not latency_req.active:
            print(f"bsr-launch: CPU wake-up latency not bounded ({latency_req.reason}); "
                  f"real-time latency will be higher", file=sys.stderr)
    try:
        # Lockstep: the simulator starts last, once the monitor is matched with the other
        # nodes, and it steps only once the monitor is matched with it too
        # (sim.start_observers); the reference is timed on its /clock from t = 0.
        # Real time: the trajectory publisher starts first and publishes the reference once the
        # controller answers the simulated robot's odometry (trajectory.start_on =
        # controller_ready), the reference timed on the wall clock from that odometry.
        if args.record:  # the recorder first: it must miss nothing
            from .recorder import RECORDER_MODULE

            group.start_node("recorder", RECORDER_MODULE, params_files=[cfg, overrides],
                             env=node_env("recorder"))
            group.wait_ready("recorder", timeout=60.0)
        order = list(SIM_NODES) if lockstep else [n for n in SIM_NODES
                                                  if n[0] == "trajectory_publisher"] + [
            n for n in SIM_NODES if n[0] != "trajectory_publisher"]
        if not lockstep:
            # the trajectory publisher first (start_on = controller_ready): no process starts,
            # and no DDS participant joins, while the loop runs (each did stall it)
            name, module = order.pop(0)
            group.start_node(name, module, params_files=[cfg, overrides], env=node_env(name))
            group.wait_ready(name, timeout=60.0)
            order.append((name, module))
        for name, module in order[:-1]:
            group.start_node(name, module, params_files=[cfg, overrides], env=node_env(name))
        for name, _ in order[:-1]:
            group.wait_ready(name, timeout=60.0)
        # lockstep: the simulator is not started yet; real time: the monitor must also have
        # matched the loop's ends, or the run's first cycles go uncounted
        wanted = (("cmd/wrench", "localization/camera_fix", "reference/trajectory")
                  if lockstep else ("cmd/wrench", "localization/camera_fix",
                                    "sim/ground_truth", "thrusters/command"))
        mon.wait_for_publishers(wanted, timeout=30.0)
        if lockstep:
            name, module = order[-1]
            group.start_node(name, module, params_files=[cfg, overrides], env=node_env(name))
            group.wait_ready(name, timeout=60.0)
        if not args.json:
            print(f"bsr-launch: {len(SIM_NODES)} nodes up ({'lockstep' if lockstep else 'realtime'}"
                  f", logs in {log_dir})", file=sys.stderr)
        wall_limit = time.monotonic() + 120.0 + (delay + duration) * (1.5 if lockstep else 1.2)
        sim = group["simulator"]
        while sim.returncode is None:
            for name, rc in group.dead():
                if name != "simulator":
                    raise ProcessDiedError(name, rc, group[name].tail())
            if time.monotonic() > wall_limit:
                raise TimeoutError("the simulation did not finish in time")
            if not lockstep and mon.reached(duration + 0.1):
                break
            time.sleep(0.1)
        if sim.returncode not in (None, 0):
            raise ProcessDiedError("simulator", sim.returncode, sim.tail())
        time.sleep(0.5)  # let the monitor drain the last messages
    except KeyboardInterrupt:
        failed = "interrupted"
    except (ProcessDiedError, TimeoutError) as exc:
        failed = " ".join(str(exc).split())[:400]
    finally:
        group.stop_all(sigint_timeout=10.0)  # the recorder writes its index on SIGINT
        if latency_req is not None:
            latency_req.close()
    try:
        if failed:
            print(f"bsr-launch: {failed}", file=sys.stderr)
            return 1
        run = _run_result(mon, ref, model, args.controller, duration)
        row = metrics(run)
        row["camera_fix"] = mon.camera_fix_stats()
        row["timing"] = mon.timing_stats(not lockstep, model.T, duration_s=duration)
        if args.out:
            write_outputs(run, Path(args.out))
        if args.json:
            print(json.dumps({"runs": [row]}))
        else:
            print(format_table([row]))
        return 0
    except RuntimeError as exc:
        print(f"bsr-launch: {exc}", file=sys.stderr)
        return 1
    finally:
        mon.close()


def _interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point."""
    args = _parser().parse_args(argv)
    # Ctrl-C and SIGTERM stop every node cleanly, also when started as a background job
    # (where SIGINT would otherwise be ignored) or by a supervisor
    import signal

    signal.signal(signal.SIGINT, _interrupt)
    signal.signal(signal.SIGTERM, _interrupt)
    if args.what == "sim":
        return launch_sim(args)
    return int(args.func(args))  # host / robot (bsr_ros.launch_hw)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
