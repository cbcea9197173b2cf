"""Start, watch and stop node processes (ROS-free; used by launchers and tests).

There is no ``ros2 launch`` in the PyPI wheels, so the launchers and the topic-level tests
start every node as a plain subprocess::

    with ProcessGroup(log_dir, env=ros_env(domain_id)) as group:
        group.start_node("simulator", "bsr_sim.sim_node", params_files=[cfg])
        group.wait_ready("simulator", timeout=20.0)
        ...                       # talk to it over DDS; group.check_alive() now and then
    # leaving the block stops all: SIGINT, then SIGTERM, then SIGKILL, each after a deadline

Each process writes stdout and stderr into one log file (``<log_dir>/<name>.log``). A node is
*ready* when it prints :func:`ready_line` (``"<node>: ready"``), which
:func:`bsr_ros.node_main.run` does once the node is constructed, just before spinning.

:class:`DomainLease` reserves a ``ROS_DOMAIN_ID`` with an advisory file lock, so test runs
started at the same time on one machine never share DDS traffic.
"""

from __future__ import annotations

import contextlib
import errno
import os
import re
import signal
import struct
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

__all__ = [
    "CPUS_ENV",
    "RT_PRIO_DDS_ENV",
    "RT_PRIO_ENV",
    "CPU_LATENCY_DEVICE",
    "CpuLatencyRequest",
    "DomainLease",
    "NodeProcess",
    "ProcessDiedError",
    "ProcessGroup",
    "describe_exit",
    "loop_cpu_plan",
    "node_command",
    "ready_line",
    "ros_env",
]

#: Exit status of a node that refused to start (bad parameter, bad file, startup error).
EXIT_CONFIG = 2
#: Exit status of a node that stopped on a runtime failure (e.g. model divergence).
EXIT_FAILURE = 1


def ready_line(node_name: str) -> str:
    """The line a node prints on stdout once it is constructed: ``"<node_name>: ready"``."""
    return f"{node_name}: ready"


def describe_exit(returncode: int | None) -> str:
    """Readable exit status: ``"running"``, ``"exited with status 2"``, ``"killed by SIGKILL"``."""
    if returncode is None:
        return "running"
    if returncode < 0:
        try:
            return f"killed by {signal.Signals(-returncode).name}"
        except ValueError:
            return f"killed by signal {-returncode}"
    return f"exited with status {returncode}"


def ros_env(domain_id: int, base: Mapping[str, str] | None = None) -> dict[str, str]:
    """Environment for node processes isolated on one DDS domain of this machine.

    Parameters
    ----------
    domain_id : int
        ``ROS_DOMAIN_ID``, 0..232 (0..101 keeps the DDS ports clear of Linux's ephemeral range).
    base : mapping, optional
        Environment to start from (default: this process's).

    Returns
    -------
    dict
        ``base`` with ``ROS_DOMAIN_ID`` set, ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``
        (Jazzy's replacement of ``ROS_LOCALHOST_ONLY``, which is removed since Jazzy warns
        about it and then ignores the discovery range), no ``ROS_STATIC_PEERS``, and
        ``PYTHONUNBUFFERED=1`` so log lines appear as they are printed.
    """
    if isinstance(domain_id, bool) or not isinstance(domain_id, int) or not 0 <= domain_id <= 232:
        raise ValueError(f"ROS domain id must be an integer in 0..232, got {domain_id!r}")
    env = dict(os.environ if base is None else base)
    env["ROS_DOMAIN_ID"] = str(domain_id)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env.pop("ROS_LOCALHOST_ONLY", None)
    env.pop("ROS_STATIC_PEERS", None)
    env["PYTHONUNBUFFERED"] = "1"
    env.update(single_thread_math_env())
    return env


#: Environment variable: CPUs (comma-separated ids) a node process runs on
#: (:func:`bsr_ros.node_main.run` applies it before rclpy starts its threads).
CPUS_ENV = "BSR_CPUS"


def loop_cpu_plan(names: Sequence[str], cpus: Iterable[int] | None = None) -> dict[str, str]:
    """CPUs for the nodes of a loop, in loop order: ``{name: "cpu"}`` for :data:`CPUS_ENV`.

    On two CPUs the nodes alternate (sim, localization, controller, driver -> A, B, A, B), so
    each stage runs on the other CPU than the one before it: what a node does after handing
    the loop on (observers' messages, preparing the next frame) overlaps the next stage
    instead of competing with it, and the loop's working set stays in each CPU's caches
    (measured here: lockstep 11.4-11.6x pinned against 10.6-10.9x free). With as many CPUs
    as nodes each gets its own; with one CPU, or ``BSR_PIN_CPUS=0`` in the environment,
    nothing is pinned (empty plan).

    Parameters
    ----------
    names : sequence of str
        Node names in loop order.
    cpus : iterable of int, optional
        CPUs to use (default: those this process may run on).
    """
    if os.environ.get("BSR_PIN_CPUS", "1") == "0":
        return {}
    avail = sorted(os.sched_getaffinity(0) if cpus is None else cpus)
    if len(avail) < 2:
        return {}
    if len(avail) >= len(names):
        return {n: str(avail[i]) for i, n in enumerate(names)}
    return {n: str(avail[i % 2]) for i, n in enumerate(names)}


#: Environment variable: the SCHED_FIFO priority (1-99) of every thread of a node process
#: (:func:`bsr_ros.node_main.run` applies it once the node is built).
RT_PRIO_ENV = "BSR_RT_PRIO"

#: Environment variable: the SCHED_FIFO priority (1-99) of the DDS threads of an observer's
#: node process (Fast DDS's ``dds.*`` threads), which take its messages off the transport as
#: they come, while its own work (a recorder's writing) stays on the default scheduler
#: (:func:`bsr_ros.node_main.run` applies it once the node is built).
RT_PRIO_DDS_ENV = "BSR_RT_PRIO_DDS"

#: Environment variable: the lowest priority of :func:`loop_rt_plan` (default
#: :data:`RT_PRIO_BASE`), or ``off`` for no real-time scheduling.
RT_PRIO_BASE_ENV = "BSR_RT_PRIORITY"
RT_PRIO_BASE = 10


def loop_rt_plan(names: Sequence[str]) -> dict[str, str]:
    """SCHED_FIFO priorities for the nodes of a real-time loop, in loop order:
    ``{name: "priority"}`` for :data:`RT_PRIO_ENV`, rising along the loop.

    Under the default time-sharing scheduler a stage of the loop waits whenever a CPU is
    busy with an observer (the launcher's monitor, a recorder, a shell), with what another
    node does after handing the loop on, or with a kernel worker. Under SCHED_FIFO each
    loop node runs as soon as its message arrives and keeps the CPU until it waits again;
    the later stages of the loop rank higher, so the sample in flight is finished before
    the leftover work of an earlier stage (publishing to observers, preparing the next
    frame) runs. The nodes wait for messages much of each cycle (in real time most of it; in
    lockstep while the other stages run), so the rest of the machine still gets the CPUs;
    the kernel's real-time throttling (``sched_rt_runtime_us``, 95 % by default) keeps a
    node stuck in a loop from taking all of one. Measured here (2-core x86_64, 20 Hz): p99
    7.0-9.6 ms against 8.4-13.3 ms without (six alternating 60 s runs each). The launcher
    uses it in real time, and in lockstep only on request (``BSR_LOCKSTEP_FIFO=1``): there
    the loop runs flat out (11.3-11.5x against 6.2-6.6x, two alternating pairs with the
    machine busy with other work) and takes the CPUs from every time-shared process beside
    it, a test client timing the run included. Observers (the launcher's monitor, a
    recorder) keep the default scheduler for their own work but run their DDS threads one
    priority above the loop (:data:`RT_PRIO_DDS_ENV`), so their deep histories take every
    message as it comes: an observer entirely on the default scheduler fell behind a loop
    under SCHED_FIFO and lost messages.

    The base priority is :data:`RT_PRIO_BASE_ENV` (default :data:`RT_PRIO_BASE`; ``off``
    gives an empty plan: every node under the default scheduler).

    Raises
    ------
    ValueError
        The base is not an integer, or the plan, with one priority above it for the
        launcher's monitor, would leave 1-99.
    """
    raw = os.environ.get(RT_PRIO_BASE_ENV, str(RT_PRIO_BASE)).strip()
    if raw.lower() == "off":
        return {}
    try:
        base = int(raw)
    except ValueError:
        raise ValueError(f"{RT_PRIO_BASE_ENV}={raw!r}: not an integer or 'off'") from None
    if not 1 <= base <= 99 - len(names):  # and one above the loop for the launcher's monitor
        raise ValueError(f"{RT_PRIO_BASE_ENV}={base}: the priorities {base}.."
                         f"{base + len(names)} (the loop and the monitor's DDS threads) must "
                         f"lie in 1..99")
    return {n: str(base + i) for i, n in enumerate(names)}


#: Linux PM QoS device: while a process holds it open with a value written, no CPU enters
#: an idle state whose wake-up takes longer than that many microseconds.
CPU_LATENCY_DEVICE = "/dev/cpu_dma_latency"


class CpuLatencyRequest:
    """Hold a PM QoS CPU wake-up latency request (the standard real-time tuning that
    ``cyclictest`` and the ROS 2 real-time guides use) while the object is open.

    In real time the loop sleeps most of each 50 ms cycle, and each hop then wakes a CPU from
    its idle state: measured here, with the request at 0 us (the CPUs poll instead of
    halting) the image-to-command latency was median 5.9-6.3 ms, p99 7.9-8.5 ms, against
    6.8-7.2 ms and 12.2-12.4 ms without. The cost: idle CPUs keep running (power, and the
    host of a virtual machine sees them busy).

    Parameters
    ----------
    latency_us : int
        Longest acceptable wake-up latency [us] (0: never sleep deeper than polling).
    device : str
        The PM QoS device (default :data:`CPU_LATENCY_DEVICE`).

    Attributes
    ----------
    active : bool
        Whether the request is held.
    reason : str
        Why not, when it is not (no such device, no permission).
    """

    def __init__(self, latency_us: int = 0, device: str = CPU_LATENCY_DEVICE) -> None:
        if isinstance(latency_us, bool) or not isinstance(latency_us, int) or latency_us < 0:
            raise ValueError(f"latency_us must be a non-negative integer, got {latency_us!r}")
        self.latency_us = latency_us
        self.reason = ""
        self._fd: int | None = None
        try:
            fd = os.open(device, os.O_WRONLY)
        except OSError as exc:
            self.reason = f"{device}: {exc.strerror or exc}"
            return
        try:
            os.write(fd, struct.pack("i", latency_us))
        except OSError as exc:
            os.close(fd)
            self.reason = f"{device}: {exc.strerror or exc}"
            return
        self._fd = fd

    @property
    def active(self) -> bool:
        return self._fd is not None

    def close(self) -> None:
        """Drop the request (the kernel drops it too when the process ends)."""
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> CpuLatencyRequest:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def single_thread_math_env() -> dict[str, str]:
    """One BLAS/OpenMP thread per node process.

    The nodes' linear algebra is on 5x5 to 30x30 matrices, where BLAS threads only add
    latency, and idle OpenBLAS threads spin: with several node processes on the robot's or a
    2-core machine's cores, that spinning alone takes a core (measured: the localization node
    went from ~100 % to ~10 % CPU in real time). Values the caller set are kept.
    """
    out = {}
    for key in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        out[key] = os.environ.get(key, "1")
    return out


class DomainLease:
    """Reserve a free ``ROS_DOMAIN_ID`` on this machine for as long as the lease is held.

    Every user of this class takes an exclusive ``flock`` on
    ``<tmp>/bsr-ros-domain-<id>.lock``; ids whose lock is held elsewhere are skipped. The
    first id tried is derived from the process id, so parallel runs rarely even contend.

    Parameters
    ----------
    lo, hi : int
        Inclusive range of ids to choose from (default 1..101).
    lock_dir : str or Path, optional
        Where the lock files live (default: the system temporary directory).
    """

    def __init__(self, lo: int = 1, hi: int = 101, lock_dir: str | Path | None = None) -> None:
        if not 0 <= lo <= hi <= 232:
            raise ValueError(f"domain id range must satisfy 0 <= lo <= hi <= 232, got {lo}..{hi}")
        self.lo, self.hi = lo, hi
        self.lock_dir = Path(lock_dir) if lock_dir is not None else Path(tempfile.gettempdir())
        self.domain_id: int | None = None
        self._fh: IO[bytes] | None = None

    def acquire(self) -> int:
        """Take the first free id and return it.

        Raises
        ------
        RuntimeError
            If every id in the range is held by someone else.
        """
        import fcntl

        if self.domain_id is not None:
            return self.domain_id
        n = self.hi - self.lo + 1
        start = (os.getpid() * 7919 + time.monotonic_ns() // 1000) % n
        for i in range(n):
            did = self.lo + (start + i) % n
            path = self.lock_dir / f"bsr-ros-domain-{did}.lock"
            fh = open(path, "ab")  # held open for the lease's life
            try:
                fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as exc:
                fh.close()
                if exc.errno in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                    continue
                raise
            self._fh, self.domain_id = fh, did
            return did
        raise RuntimeError(f"no free ROS domain id in {self.lo}..{self.hi} (all locked)")

    def release(self) -> None:
        """Give the id back (idempotent)."""
        if self._fh is not None:
            self._fh.close()  # closing drops the flock
            self._fh = None
        self.domain_id = None

    def __enter__(self) -> int:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()


class ProcessDiedError(RuntimeError):
    """A node process exited while it was expected to run (or to print a line).

    Attributes
    ----------
    name : str
        The process's name in its group.
    returncode : int
        Its exit status (negative: killed by that signal).
    tail : str
        The last lines of its log.
    """

    def __init__(self, name: str, returncode: int, tail: str) -> None:
        self.name, self.returncode, self.tail = name, returncode, tail
        super().__init__(
            f"process '{name}' {describe_exit(returncode)}; last output:\n{tail}"
        )


def _param_literal(value: Any) -> str:
    """A Python value as a ROS ``-p name:=value`` YAML literal."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, int):
        return str(value)
    if isinstance(value, str):
        return value
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_param_literal(v) for v in value) + "]"
    raise TypeError(f"cannot pass {value!r} as a ROS parameter literal")


def node_command(
    module: str,
    *,
    params_files: Iterable[str | Path] = (),
    params: Mapping[str, Any] | None = None,
    namespace: str | None = "/bsr",
    remaps: Mapping[str, str] | None = None,
    python: str | None = None,
) -> list[str]:
    """The argv that runs ``python -m module`` as a ROS node.

    Parameters
    ----------
    module : str
        Module with a ``main()``, e.g. ``"bsr_sim.sim_node"``.
    params_files : iterable of path
        ``--params-file`` arguments, in order (later files override earlier ones).
    params : mapping, optional
        Single overrides ``-p name:=value``. rcl files these under ``/**``, so they beat a
        ``/**`` value of a params file but **not** a value in the node's own section
        (``/**/<node>``, ``/<ns>/<node>``); to override one of those, pass a later params file
        with the same section (later files win).
    namespace : str or None
        Node namespace (``-r __ns:=...``); ``None`` keeps the node's default.
    remaps : mapping, optional
        Topic remappings ``-r from:=to``.
    python : str, optional
        Interpreter (default: this one).
    """
    argv = [python or sys.executable, "-m", module, "--ros-args"]
    if namespace is not None:
        argv += ["-r", f"__ns:={namespace}"]
    for src, dst in (remaps or {}).items():
        argv += ["-r", f"{src}:={dst}"]
    for path in params_files:
        argv += ["--params-file", str(path)]
    for name, value in (params or {}).items():
        argv += ["-p", f"{name}:={_param_literal(value)}"]
    return argv


@dataclass
class NodeProcess:
    """One started process with its log file.

    Attributes
    ----------
    name : str
        Name in its group (normally the ROS node name).
    argv : list of str
        The command line.
    log_path : Path
        File receiving its stdout and stderr.
    popen : subprocess.Popen
        The process.
    """

    name: str
    argv: list[str]
    log_path: Path
    popen: subprocess.Popen
    _read_pos: int = field(default=0, repr=False)
    _pending: str = field(default="", repr=False)

    @property
    def pid(self) -> int:
        """Process id."""
        return self.popen.pid

    @property
    def returncode(self) -> int | None:
        """Exit status, or ``None`` while it runs."""
        return self.popen.poll()

    def output(self) -> str:
        """Everything it has written so far."""
        try:
            return self.log_path.read_text(errors="replace")
        except FileNotFoundError:
            return ""

    def tail(self, lines: int = 20) -> str:
        """Its last ``lines`` lines of output."""
        return "\n".join(self.output().splitlines()[-lines:])

    def _new_lines(self) -> list[str]:
        with open(self.log_path, "rb") as fh:
            fh.seek(self._read_pos)
            chunk = fh.read()
        self._read_pos += len(chunk)
        text = self._pending + chunk.decode(errors="replace")
        *lines, self._pending = text.split("\n")
        return lines

    def wait_for_line(self, pattern: str | re.Pattern[str], timeout: float,
                      poll_s: float = 0.02) -> str:
        """Wait until a new output line matches ``pattern`` (``re.search``); return the line.

        Only lines not yet consumed by an earlier call are searched.

        Raises
        ------
        ProcessDiedError
            If the process exits first.
        TimeoutError
            If ``timeout`` [s] passes first.
        """
        rx = re.compile(pattern) if isinstance(pattern, str) else pattern
        deadline = time.monotonic() + timeout
        while True:
            for line in self._new_lines():
                if rx.search(line):
                    return line
            rc = self.popen.poll()
            if rc is not None:
                # the process may have printed its last lines just before exiting
                for line in self._new_lines() + ([self._pending] if self._pending else []):
                    if rx.search(line):
                        self._pending = ""
                        return line
                raise ProcessDiedError(self.name, rc, self.tail())
            if time.monotonic() >= deadline:
                raise TimeoutError(
                    f"process '{self.name}' printed no line matching {rx.pattern!r} within "
                    f"{timeout:.1f} s; last output:\n{self.tail()}"
                )
            time.sleep(poll_s)

    def wait(self, timeout: float) -> int:
        """Wait up to ``timeout`` [s] for it to exit; return its status.

        Raises
        ------
        TimeoutError
            If it is still running then.
        """
        try:
            return self.popen.wait(timeout=timeout)
        except subprocess.TimeoutExpired as exc:
            raise TimeoutError(
                f"process '{self.name}' still running after {timeout:.1f} s"
            ) from exc

    def stop(self, sigint_timeout: float = 5.0, sigterm_timeout: float = 3.0) -> int:
        """Stop it: SIGINT, then SIGTERM after ``sigint_timeout`` [s], then SIGKILL after
        ``sigterm_timeout`` [s]. Returns the exit status (idempotent)."""
        if self._signal_and_wait(signal.SIGINT, sigint_timeout):
            return self.popen.returncode
        return self._escalate(sigterm_timeout)

    def _signal_and_wait(self, sig: int, wait_s: float) -> bool:
        if self.popen.poll() is not None:
            return True
        with contextlib.suppress(ProcessLookupError):
            self.popen.send_signal(sig)
        try:
            self.popen.wait(timeout=wait_s)
        except subprocess.TimeoutExpired:
            return False
        return True

    def _escalate(self, sigterm_timeout: float) -> int:
        if not self._signal_and_wait(signal.SIGTERM, sigterm_timeout):
            with contextlib.suppress(ProcessLookupError):
                self.popen.kill()
        return self.popen.wait()


class ProcessGroup:
    """A set of named node processes started, watched and stopped together.

    Parameters
    ----------
    log_dir : str or Path
        Directory for the ``<name>.log`` files (created).
    env : mapping, optional
        Environment of every process (e.g. :func:`ros_env`); default: this process's.
    cwd : str or Path, optional
        Working directory of the processes.
    """

    def __init__(self, log_dir: str | Path, env: Mapping[str, str] | None = None,
                 cwd: str | Path | None = None) -> None:
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.env = dict(env) if env is not None else None
        self.cwd = cwd
        self.procs: dict[str, NodeProcess] = {}

    def start(self, name: str, argv: Sequence[str],
              env: Mapping[str, str] | None = None) -> NodeProcess:
        """Start ``argv`` under ``name`` (unique in the group), output to ``<name>.log``."""
        if name in self.procs:
            raise ValueError(f"a process named '{name}' was already started in this group")
        log_path = self.log_dir / f"{name}.log"
        use_env = dict(env) if env is not None else self.env
        with open(log_path, "wb") as log:
            popen = subprocess.Popen(
                list(argv), stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                env=use_env, cwd=self.cwd, start_new_session=True,
            )
        proc = NodeProcess(name, list(argv), log_path, popen)
        self.procs[name] = proc
        return proc

    def start_node(self, name: str, module: str, *, env: Mapping[str, str] | None = None,
                   **command: Any) -> NodeProcess:
        """Start ``python -m module --ros-args ...`` (see :func:`node_command`) as ``name``."""
        return self.start(name, node_command(module, **command), env=env)

    def __getitem__(self, name: str) -> NodeProcess:
        return self.procs[name]

    def wait_ready(self, name: str, timeout: float) -> None:
        """Wait until process ``name`` prints ``"<name>: ready"`` (see :func:`ready_line`).

        Raises
        ------
        ProcessDiedError, TimeoutError
            As :meth:`NodeProcess.wait_for_line`.
        """
        self.procs[name].wait_for_line(rf"^{re.escape(ready_line(name))}\s*$", timeout)

    def dead(self) -> list[tuple[str, int]]:
        """``(name, returncode)`` of every process that has exited."""
        out = []
        for name, proc in self.procs.items():
            rc = proc.returncode
            if rc is not None:
                out.append((name, rc))
        return out

    def check_alive(self) -> None:
        """Raise :class:`ProcessDiedError` for the first process that has exited."""
        for name, rc in self.dead():
            raise ProcessDiedError(name, rc, self.procs[name].tail())

    def stop_all(self, sigint_timeout: float = 5.0,
                 sigterm_timeout: float = 3.0) -> dict[str, int]:
        """Stop every process (SIGINT to all at once, then escalate per process).

        Returns
        -------
        dict
            Name to exit status.
        """
        for proc in self.procs.values():
            if proc.returncode is None:
                with contextlib.suppress(ProcessLookupError):
                    proc.popen.send_signal(signal.SIGINT)
        deadline = time.monotonic() + sigint_timeout
        codes = {}
        for name, proc in self.procs.items():
            remaining = max(0.0, deadline - time.monotonic())
            try:
                codes[name] = proc.popen.wait(timeout=remaining)
            except subprocess.TimeoutExpired:
                codes[name] = proc._escalate(sigterm_timeout)
        return codes

    def report(self) -> str:
        """One line per process: ``name: pid N, <status>, log <path>``."""
        return "\n".join(
            f"{name}: pid {p.pid}, {describe_exit(p.returncode)}, log {p.log_path}"
            for name, p in self.procs.items()
        )

    def __enter__(self) -> ProcessGroup:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop_all()
