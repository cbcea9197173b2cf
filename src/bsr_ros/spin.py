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
messages.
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
        Services (the parameter services) and QoS event handlers are waited on at least
        this often [s] (default 0.1, steady clock), not at every wake-up: subscriptions,
        timers, guard conditions and clients are. A wait on a node's ~35 entities took
        ~200 us here, on its ~8 hot ones ~120 us; a parameter request or a QoS event is
        then served within ``cold_period_s``.
    """

    def __init__(self, node: Any, sigint: bool = True, cold_period_s: float = 0.1) -> None:
        from rclpy.event_handler import EventHandler
        from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy

        if not cold_period_s > 0.0:
            raise ValueError(f"cold_period_s must be > 0 s, got {cold_period_s!r}")
        self.cold_period_s = float(cold_period_s)
        self._cold_due = -math.inf  # the first wait serves everything
        self._event_handler = EventHandler
        self._hot_waitables: tuple = ()
        self._rclpy = _rclpy
        self.node = node
        self.context = node.context
        self._sigint = None
        if sigint:
            from rclpy.signals import SignalHandlerGuardCondition

            self._sigint = SignalHandlerGuardCondition(self.context)
        self._key: tuple | None = None
        self._ws: Any = None
        self._entities: tuple = ()

    def _entities_now(self) -> tuple:
        n = self.node
        return (tuple(n.subscriptions), tuple(n.timers), tuple(n.services), tuple(n.clients),
                tuple(n.guards), tuple(n.waitables))

    def _wait_set(self) -> tuple:
        ents = self._entities_now()
        key = tuple(id(e) for group in ents for e in group)
        if key != self._key or self._ws is None:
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
            if self._sigint is not None:
                n_gc += 1
            if self._ws is not None:
                self._ws.destroy_when_not_in_use()
            self._ws = self._rclpy.WaitSet(n_subs, n_gc, n_tmr, n_cli, n_srv, n_ev,
                                           self.context.handle)
            self._key, self._entities = key, ents
            self._hot_waitables = tuple(w for w in waitables
                                        if not isinstance(w, self._event_handler))
        return self._entities

    def spin_once(self, timeout_sec: float | None = None) -> int:
        """Wait up to ``timeout_sec`` (forever if None) and run what became ready.

        Returns
        -------
        int
            How many entities were ready and served (timers, subscriptions, guard conditions,
            clients, services, waitables; at most one message each): 0 when the wait timed
            out with nothing ready, so a caller drains its queues with
            ``while spinner.spin_once(0): pass``.

        Raises
        ------
        rclpy.executors.ExternalShutdownException
            The context was shut down (Ctrl-C, SIGTERM, ``rclpy.shutdown``).
        """
        from rclpy.executors import ExternalShutdownException

        if not self.context.ok():
            raise ExternalShutdownException()
        subs, timers, services, clients, guards, waitables = self._wait_set()
        now = time.monotonic()
        if now >= self._cold_due:  # this wait serves everything
            self._cold_due = now + self.cold_period_s
        else:  # only the hot entities, and not past the next full wait
            services, waitables = (), self._hot_waitables
            left = self._cold_due - now
            timeout_sec = left if timeout_sec is None else min(timeout_sec, left)
        ws = self._ws
        ws.clear_entities()
        for s in subs:
            ws.add_subscription(s.handle)
        for g in guards:
            ws.add_guard_condition(g.handle)
        if self._sigint is not None:
            ws.add_guard_condition(self._sigint.handle)
        for t in timers:
            ws.add_timer(t.handle)
        for c in clients:
            ws.add_client(c.handle)
        for s in services:
            ws.add_service(s.handle)
        for w in waitables:
            w.add_to_wait_set(ws)
        ws.wait(-1 if timeout_sec is None else max(int(timeout_sec * _NS_PER_S), 0))
        if not self.context.ok():
            raise ExternalShutdownException()
        return self._dispatch(ws, subs, timers, services, clients, guards, waitables)

    def _dispatch(self, ws: Any, subs: tuple, timers: tuple, services: tuple, clients: tuple,
                  guards: tuple, waitables: tuple) -> int:
        from rclpy.exceptions import InvalidHandle
        from rclpy.subscription import Subscription

        ready_w = [w for w in waitables if w.is_ready(ws)]
        ready_t = [t for i, t in enumerate(timers) if ws.is_ready("timer", i)]
        ready_s = [s for i, s in enumerate(subs) if ws.is_ready("subscription", i)]
        ready_g = [g for i, g in enumerate(guards) if ws.is_ready("guard_condition", i)]
        ready_c = [c for i, c in enumerate(clients) if ws.is_ready("client", i)]
        ready_v = [s for i, s in enumerate(services) if ws.is_ready("service", i)]
        served = (len(ready_w) + len(ready_t) + len(ready_s) + len(ready_g) + len(ready_c)
                  + len(ready_v))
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
