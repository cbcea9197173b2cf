"""The ``main()`` every BSR node uses (Jazzy pattern), with one-line startup errors.

::

    def main(args=None):
        run(SimNode, args)

:func:`run` initialises rclpy, builds the node, prints ``"<node>: ready"`` on stdout (the
line :func:`bsr_ros.procs.ProcessGroup.wait_ready` waits for) and spins until Ctrl-C /
SIGTERM / an external shutdown, or until a callback raises :class:`NodeExit`. The spin is
:func:`bsr_ros.spin.spin` (one reused wait set); ``BSR_EXECUTOR=rclpy`` in the environment
selects rclpy's ``SingleThreadedExecutor`` instead, for comparison. ``BSR_CPUS`` (e.g.
``"0"`` or ``"0,1"``) pins the process to those CPUs before rclpy starts, and
``BSR_RT_PRIO`` (1-99) runs it under SCHED_FIFO at that priority once the node is built
(:func:`bsr_ros.procs.loop_cpu_plan`, :func:`bsr_ros.procs.loop_rt_plan`; a value that
cannot be applied is reported and ignored).

Exit status: 0 after a shutdown request or ``NodeExit(0)``; 2 when the node cannot start
(a :class:`bsr_model.config.ConfigError` or any other error while parsing the arguments or
building the node), with one line ``<node>: <message>`` on stderr; the ``NodeExit`` code
otherwise (1 for runtime failures such as a model divergence, with its line on stderr).
"""

from __future__ import annotations

import os
import sys
import traceback
from collections.abc import Callable, Sequence
from typing import Any

from bsr_model.config import ConfigError

from .procs import CPUS_ENV, EXIT_CONFIG, EXIT_FAILURE, RT_PRIO_DDS_ENV, RT_PRIO_ENV, ready_line
from .qos import apply_dds_profile
from .spin import spin

__all__ = ["EXIT_CONFIG", "EXIT_FAILURE", "NodeExit", "run"]


class NodeExit(Exception):  # noqa: N818 - a control-flow signal, not an error
    """Raise from a callback to end :func:`run` with ``code`` and a one-line ``message``.

    Parameters
    ----------
    code : int
        Process exit status (0 = completed run).
    message : str
        Printed as ``<node>: <message>`` (stdout for 0, stderr otherwise).
    """

    def __init__(self, code: int = 0, message: str = "") -> None:
        super().__init__(message)
        self.code = int(code)
        self.message = message


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def _label(node_factory: Callable[..., Any], name: str | None) -> str:
    return (name or getattr(node_factory, "NODE_NAME", None)
            or getattr(node_factory, "__name__", None) or "node")


def _threads() -> list[int]:
    return [int(t) for t in os.listdir("/proc/self/task")]


def _thread_name(tid: int) -> str:
    """The kernel's name of a thread of this process (Fast DDS names its own ``dds.*``)."""
    try:
        with open(f"/proc/self/task/{tid}/comm") as fh:
            return fh.read().strip()
    except OSError:  # the thread ended
        return ""


def _apply_cpus(label: str) -> None:
    """Apply ``BSR_CPUS`` (CPU affinity) to every thread of this process, before rclpy starts
    its (and DDS's) threads so that they all inherit it; a value that cannot be applied is
    reported on stderr and the node runs without it."""
    cpus = os.environ.get(CPUS_ENV, "").strip()
    if cpus:
        try:
            mask = {int(c) for c in cpus.split(",")}
            for tid in _threads():  # with the threads started on import (BLAS)
                os.sched_setaffinity(tid, mask)
        except (ValueError, OSError, AttributeError) as exc:
            print(f"{label}: {CPUS_ENV}={cpus!r} not applied: {exc}", file=sys.stderr,
                  flush=True)


def _apply_rt_priority(label: str) -> None:
    """Apply ``BSR_RT_PRIO`` (SCHED_FIFO priority) to every thread of this process, and
    ``BSR_RT_PRIO_DDS`` to its DDS threads only (an observer's: Fast DDS names its threads
    ``dds.*``; the node's own threads, e.g. a recorder's writer, stay as they are), once the
    node is built: start-up (DDS participant, discovery, the node's own set-up) runs under
    the default scheduler, where processes starting side by side on one CPU share it (one
    real-time start of the whole graph had a node make no progress for 60 s when it was set
    before rclpy started). Threads started later inherit it from the thread that starts
    them. A value that cannot be applied is reported on stderr and the node runs without it.
    """
    for env, dds_only in ((RT_PRIO_ENV, False), (RT_PRIO_DDS_ENV, True)):
        prio = os.environ.get(env, "").strip()
        if not prio:
            continue
        try:
            param = os.sched_param(int(prio))
            for tid in _threads():
                if not dds_only or _thread_name(tid).startswith("dds."):
                    os.sched_setscheduler(tid, os.SCHED_FIFO, param)
        except (ValueError, OSError, AttributeError) as exc:  # EPERM: no CAP_SYS_NICE, RTPRIO
            print(f"{label}: {env}={prio!r} (SCHED_FIFO) not applied: {exc}",
                  file=sys.stderr, flush=True)


def run(node_factory: Callable[[], Any], args: Sequence[str] | None = None, *,
        name: str | None = None) -> None:
    """Run one node until shutdown, then exit the process (never returns).

    Parameters
    ----------
    node_factory : callable
        Builds the ``rclpy.node.Node`` (after ``rclpy.init``), e.g. the node class.
    args : sequence of str, optional
        Command line for ``rclpy.init`` (default ``sys.argv``).
    name : str, optional
        Node name used in error lines before the node exists (default: the factory's
        ``NODE_NAME`` attribute, else its ``__name__``).
    """
    import rclpy
    from rclpy.executors import ExternalShutdownException

    label = _label(node_factory, name)
    _apply_cpus(label)
    apply_dds_profile()
    try:
        rclpy.init(args=args)
    except Exception as exc:  # rcl refuses the command line or a params file
        print(f"{label}: {_one_line(exc)}", file=sys.stderr, flush=True)
        sys.exit(EXIT_CONFIG)

    node = None
    code = 0
    try:
        try:
            node = node_factory()
        except ConfigError as exc:
            print(f"{label}: {_one_line(exc)}", file=sys.stderr, flush=True)
            code = EXIT_CONFIG
            return
        except Exception as exc:
            print(f"{label}: cannot start: {_one_line(f'{type(exc).__name__}: {exc}')}",
                  file=sys.stderr, flush=True)
            code = EXIT_CONFIG
            return
        label = node.get_name()
        _apply_rt_priority(label)
        print(ready_line(label), flush=True)
        try:
            if os.environ.get("BSR_EXECUTOR", "lean") == "rclpy":
                rclpy.spin(node)  # rclpy's own executor, for comparison (bench/graph.py)
            else:
                spin(node)
        except NodeExit as done:
            code = done.code
            if done.message:
                print(f"{label}: {_one_line(done.message)}",
                      file=sys.stdout if code == 0 else sys.stderr, flush=True)
        except (KeyboardInterrupt, ExternalShutdownException):
            code = 0
        except Exception as exc:
            traceback.print_exc()
            print(f"{label}: crashed: {_one_line(f'{type(exc).__name__}: {exc}')}",
                  file=sys.stderr, flush=True)
            code = EXIT_FAILURE
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
        sys.stdout.flush()
        sys.exit(code)
