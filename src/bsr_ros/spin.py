"""A lean single-threaded spin for one rclpy node (what every BSR node process runs).

rclpy's ``SingleThreadedExecutor`` rebuilds its wait set in Python at every wake-up: it
filters every entity through its callback group, enters each handle's context manager,
allocates a new ``WaitSet``, and hands each ready callback out through a generator and a
``Task``. Measured on the lockstep graph (py-spy, 2-core x86_64), that bookkeeping was a
quarter of every node's CPU; in a ring of do-nothing processes it was 0.05-0.09 ms of each
hop's 0.3 ms (``bench/rclpy_floor.py --lean``).

:class:`LeanSpinner` serves the same entities of one node (subscriptions, timers, services,
clients, guard conditions, waitables such as the QoS event handlers) with one reused wait set,
rebuilt only when the node's entities change, and calls each ready callback directly on the
spinning thread, one message per ready subscription per wake-up, timers first, as rclpy does.
Services and QoS event handlers, which no loop message waits for, are in the wait only every
``cold_period_s`` (0.1 s): every entity in a wait costs each wake-up of a node at 20 Hz x 5
messages. Likewise ``/clock``, while no timer runs on the node's ROS clock: each wake-up takes
the latest one first (see :class:`LeanSpinner`), so a node wakes once a lockstep step instead
of twice. The entities' handles are gathered once, and ready entities are found with one call
per kind (``WaitSet.get_ready_entities``).
What it does not do: callback groups and several threads (every BSR node is single-threaded
by design), and tasks or futures handed to an executor (no BSR node uses them; a callback
that is a coroutine function is run to completion on the spot, without awaiting anything
else).
"""

from __future__ import annotations

import inspect
import math
import time
from typing import Any

__all__ = ["LeanSpinner", "spin"]

_NS_PER_S = 1_000_000_000


def _run(callback: Any, *args: Any) -> Any:
    """Call ``callback``; a coroutine function is driven until it returns."""
    if inspect.iscoroutinefunction(callback):
        coro = callback(*args)
        try:
            while True:
                coro.send(None)
        except StopIteration as done:
            return done.value
    return callback(*args)


class _Plan:
    """What one kind of wait adds to the wait set and serves: entities and their handles."""

    __slots__ = ("waitables", "_adds", "_by_ptr")

    def __init__(self, subs: tuple, timers: tuple, services: tuple, clients: tuple,
                 guards: tuple, waitables: tuple, extra_guard_handles: tuple) -> None:
        self.waitables = waitables
        # (wait-set method name, handles) in the order the wait set takes them
        self._adds = (("add_subscription", tuple(e.handle for e in subs)),
                      ("add_guard_condition",
                       tuple(g.handle for g in guards) + extra_guard_handles),
                      ("add_timer", tuple(e.handle for e in timers)),
                      ("add_client", tuple(e.handle for e in clients)),
                      ("add_service", tuple(e.handle for e in services)))
        # an entity by its rcl pointer, per kind, for WaitSet.get_ready_entities
        self._by_ptr = {kind: {e.handle.pointer: e for e in group}
                        for kind, group in (("subscription", subs), ("timer", timers),
                                            ("guard_condition", guards),
                                            ("client", clients), ("service", services))}

    def fill(self, ws: Any) -> None:
        """Clear ``ws`` and add this plan's entities (raises InvalidHandle or RCLError for a
        destroyed one)."""
        ws.clear_entities()
        for method, handles in self._adds:
            add = getattr(ws, method)
            for h in handles:
                add(h)
        for w in self.waitables:
            w.add_to_wait_set(ws)

    def ready(self, ws: Any, kind: str) -> list:
        """This plan's entities of ``kind`` that ``ws`` reports ready, in wait-set order."""
        by_ptr = self._by_ptr[kind]
        if not by_ptr:
            return []
        return [by_ptr[p] for p in ws.get_ready_entities(kind) if p in by_ptr]


class LeanSpinner:
    """Spin one node on the calling thread with one reused wait set.

    Parameters
    ----------
    node : rclpy.node.Node
        The node whose entities are served.
    sigint : bool, optional
        Register a guard condition with rclpy's signal handler, so that Ctrl-C / SIGTERM
        wake a blocked wait at once (default True; only possible in the main thread's
        process-wide handler, which every node process has).
    cold_period_s : float, optional
        A full wait, on every entity of the node, comes at least this often [s] (default
        0.1, steady clock); the waits between are on the hot entities only (see below). A
        wait on a node's ~35 entities took ~200 us here, on its ~8 hot ones ~120 us.

    Notes
    -----
    The hot entities are the subscriptions, timers, guard conditions and clients, not the
    services (the parameter services) and QoS event handlers, which are then served within
    ``cold_period_s``. The time source's ``/clock`` subscription is not hot either while no
    timer of the node runs on its ROS clock (sim time): every node then woke up twice a
    lockstep step, once for ``/clock`` and once for its input. Instead, each wake-up first
    takes the latest ``/clock`` that has arrived and hands it to the time source, before any
    other callback, so a callback reads the same time as before; a node with nothing else to
    do takes it within ``cold_period_s``. A timer on the ROS clock keeps ``/clock`` hot, so
    sim time still fires it on time; a subscription of the node's own on ``/clock`` (a
    recorder's) stays hot and gets every message.

    The node's entities are read again at each full wait, and at once when the wait set meets
    a destroyed one: an entity that a callback creates is served from the next full wait, at
    most ``cold_period_s`` later.
    """

    def __init__(self, node: Any, sigint: bool = True, cold_period_s: float = 0.1) -> None:
        from rclpy.clock import ClockType
        from rclpy.event_handler import EventHandler
        from rclpy.exceptions import InvalidHandle
        from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
        from rclpy.time_source import TimeSource

        if not cold_period_s > 0.0:
            raise ValueError(f"cold_period_s must be > 0 s, got {cold_period_s!r}")
        self.cold_period_s = float(cold_period_s)
        self._cold_due = -math.inf  # the first wait serves everything
        self._event_handler = EventHandler
        # what adding a destroyed entity's handle raises (its pointer is null by then)
        self._invalid_handle = InvalidHandle
        self._destroyed = (InvalidHandle, _rclpy.RCLError)
        self._ros_time = ClockType.ROS_TIME
        self._time_source = TimeSource
        self._rclpy = _rclpy
        self.node = node
        self.context = node.context
        self._sigint = None
        if sigint:
            from rclpy.signals import SignalHandlerGuardCondition

            self._sigint = SignalHandlerGuardCondition(self.context)
        self._key: tuple | None = None
        self._ws: Any = None
        self._full: _Plan | None = None
        self._hot: _Plan | None = None
        self._lazy: tuple = ()

    @property
    def lazy_subscriptions(self) -> tuple:
        """The subscriptions taken at each wake-up instead of waited on (``/clock`` while no
        timer runs on the ROS clock; empty before the first wait)."""
        return self._lazy

    def _entities_now(self) -> tuple:
        n = self.node
        return (tuple(n.subscriptions), tuple(n.timers), tuple(n.services), tuple(n.clients),
                tuple(n.guards), tuple(n.waitables))

    def _refresh(self) -> None:
        """Read the node's entities; rebuild the wait set and the plans if they changed."""
        ents = self._entities_now()
        key = tuple(id(e) for group in ents for e in group)
        if key == self._key and self._ws is not None:
            return
        subs, timers, services, clients, guards, waitables = ents
        n_subs, n_gc, n_tmr = len(subs), len(guards), len(timers)
        n_cli, n_srv, n_ev = len(clients), len(services), 0
        for w in waitables:
            c = w.get_num_entities()
            n_subs += c.num_subscriptions
            n_gc += c.num_guard_conditions
            n_tmr += c.num_timers
            n_cli += c.num_clients
            n_srv += c.num_services
            n_ev += c.num_events
        extra = ()
        if self._sigint is not None:
            n_gc += 1
            extra = (self._sigint.handle,)
        if self._ws is not None:
            self._ws.destroy_when_not_in_use()
        self._ws = self._rclpy.WaitSet(n_subs, n_gc, n_tmr, n_cli, n_srv, n_ev,
                                       self.context.handle)
        self._key = key
        on_ros_clock = any(getattr(t.clock, "clock_type", None) == self._ros_time
                           for t in timers)
        # only the time source's own /clock subscription: another one (a recorder's) is the
        # node's business and gets every message
        self._lazy = () if on_ros_clock else tuple(
            s for s in subs if s.topic_name == "/clock"
            and isinstance(getattr(s.callback, "__self__", None), self._time_source))
        hot_subs = tuple(s for s in subs if all(s is not x for x in self._lazy))
        hot_waitables = tuple(w for w in waitables if not isinstance(w, self._event_handler))
        self._full = _Plan(subs, timers, services, clients, guards, waitables, extra)
        self._hot = _Plan(hot_subs, timers, (), clients, guards, hot_waitables, extra)

    def spin_once(self, timeout_sec: float | None = None) -> int:
        """Wait up to ``timeout_sec`` (forever if None) and run what became ready.

        Returns
        -------
        int
            How many entities were ready and served (timers, subscriptions, guard conditions,
            clients, services, waitables; at most one message each; a lazily taken
            ``/clock`` counts as one): 0 when the wait timed out with nothing ready, so a
            caller drains its queues with ``while spinner.spin_once(0): pass``.

        Raises
        ------
        rclpy.executors.ExternalShutdownException
            The context was shut down (Ctrl-C, SIGTERM, ``rclpy.shutdown``).
        """
        from rclpy.executors import ExternalShutdownException

        if not self.context.ok():
            raise ExternalShutdownException()
        now = time.monotonic()
        full = self._ws is None or now >= self._cold_due
        if full:  # this wait serves everything, on the node's entities read afresh
            self._refresh()
            self._cold_due = now + self.cold_period_s
        else:  # only the hot entities, and not past the next full wait
            left = self._cold_due - now
            timeout_sec = left if timeout_sec is None else min(timeout_sec, left)
        plan = self._full if full else self._hot
        try:
            plan.fill(self._ws)
        except self._destroyed:  # a callback destroyed an entity: read them again
            self._refresh()
            plan = self._full if full else self._hot
            plan.fill(self._ws)
        ws = self._ws
        ws.wait(-1 if timeout_sec is None else max(int(timeout_sec * _NS_PER_S), 0))
        if not self.context.ok():
            raise ExternalShutdownException()
        return self._dispatch(ws, plan, () if full else self._lazy)

    def _take_latest(self, lazy: tuple) -> int:
        """Take the newest message of each lazy subscription (dropping older ones) and run
        its callback; how many ran."""
        served = 0
        for s in lazy:
            last = None
            try:
                while (got := s.handle.take_message(s.msg_type, s.raw)) is not None:
                    last = got
            except self._invalid_handle:
                continue
            if last is not None:
                _run(s.callback, last[0])
                served += 1
        return served

    def _dispatch(self, ws: Any, plan: _Plan, lazy: tuple) -> int:
        from rclpy.exceptions import InvalidHandle
        from rclpy.subscription import Subscription

        ready_w = [w for w in plan.waitables if w.is_ready(ws)]
        ready_t = plan.ready(ws, "timer")
        ready_s = plan.ready(ws, "subscription")
        ready_g = plan.ready(ws, "guard_condition")
        ready_c = plan.ready(ws, "client")
        ready_v = plan.ready(ws, "service")
        served = (len(ready_w) + len(ready_t) + len(ready_s) + len(ready_g) + len(ready_c)
                  + len(ready_v))
        # the time first (lazy /clock), then as rclpy: waitables, timers, subscriptions...
        if lazy:
            served += self._take_latest(lazy)
        # from here on a callback may destroy entities of the node: InvalidHandle skips them
        for w in ready_w:
            try:
                data = w.take_data()
            except InvalidHandle:
                continue
            _run(w.execute, data)
        for t in ready_t:
            try:
                if not t.handle.is_timer_ready():  # a cancelled timer (rcl quirk)
                    continue
                t.handle.call_timer()
            except InvalidHandle:
                continue
            _run(t.callback)
        message_only = Subscription.CallbackType.MessageOnly
        for s in ready_s:
            try:
                got = s.handle.take_message(s.msg_type, s.raw)
            except InvalidHandle:
                continue
            if got is None:
                continue
            if s._callback_type is message_only:
                _run(s.callback, got[0])
            else:
                _run(s.callback, *got)
        for g in ready_g:
            if g.callback is not None:
                _run(g.callback)
        for c in ready_c:
            try:
                header, response = c.handle.take_response(c.srv_type.Response)
            except InvalidHandle:
                continue
            if header is None:
                continue
            try:
                future = c.get_pending_request(header.request_id.sequence_number)
            except KeyError:  # the request was cancelled
                continue
            future.set_result(response)
        for s in ready_v:
            try:
                request, header = s.handle.service_take_request(s.srv_type.Request)
            except InvalidHandle:
                continue
            if header is None:
                continue
            s.send_response(_run(s.callback, request, s.srv_type.Response()), header)
        return served

    def spin(self, period_s: float = 0.5) -> None:
        """Spin until the context shuts down (raises ``ExternalShutdownException`` then).

        ``period_s`` bounds each wait, so a shutdown that no guard condition announces is
        still noticed within it.
        """
        while True:
            self.spin_once(period_s)

    def destroy(self) -> None:
        """Release the wait set and the signal guard condition."""
        if self._ws is not None:
            self._ws.destroy_when_not_in_use()
            self._ws = None
        if self._sigint is not None:
            try:
                self._sigint.destroy()
            except Exception:  # noqa: BLE001 - already destroyed with its context
                pass
            self._sigint = None


def spin(node: Any) -> None:
    """Spin ``node`` with a :class:`LeanSpinner` until shutdown (see :meth:`LeanSpinner.spin`)."""
    spinner = LeanSpinner(node)
    try:
        spinner.spin()
    finally:
        spinner.destroy()
