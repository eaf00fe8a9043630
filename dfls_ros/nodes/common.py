"""What every dfls_ros node shares: ``run_node`` (the Jazzy ``main()`` idiom), parameter
declaration with validation, and diagnostics helpers."""

from __future__ import annotations

import contextlib
import math
import os
import sys
from collections.abc import Callable, Iterable, Mapping
from typing import Any

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.exceptions import InvalidHandle
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.subscription import Subscription
from rclpy.task import Task

from dfls_ros.process import freeze_startup_heap

#: diagnostic levels as ints (DiagnosticStatus stores them as one byte)
DIAG_OK, DIAG_WARN, DIAG_ERROR = (int.from_bytes(DiagnosticStatus.OK, "little"),
                                  int.from_bytes(DiagnosticStatus.WARN, "little"),
                                  int.from_bytes(DiagnosticStatus.ERROR, "little"))


class DflsNode(Node):
    """Base of the dfls_ros nodes. With :attr:`lean` set (the composed sim-time container
    does it), nodes start without parameter services and without the default QoS-event
    handlers: rclpy's executor rebuilds its wait set over every entity on each spin, and those
    entities halve the lockstep speed of a graph in one process (measured 15x -> 29x)."""

    lean = False

    def __init__(self, node_name: str, **kwargs: Any) -> None:
        if DflsNode.lean:
            kwargs.setdefault("start_parameter_services", False)
        super().__init__(node_name, **kwargs)

    def create_publisher(self, *args: Any, **kwargs: Any):
        if DflsNode.lean:
            kwargs.setdefault("event_callbacks",
                              PublisherEventCallbacks(use_default_callbacks=False))
        return super().create_publisher(*args, **kwargs)

    def create_subscription(self, *args: Any, **kwargs: Any):
        if DflsNode.lean:
            kwargs.setdefault("event_callbacks",
                              SubscriptionEventCallbacks(use_default_callbacks=False))
        return super().create_subscription(*args, **kwargs)


class LeanExecutor(SingleThreadedExecutor):
    """A single-threaded executor with a short path from a wake-up to the callbacks.

    rclpy's :class:`SingleThreadedExecutor` runs one callback per ``spin_once`` through a
    generator, a Task and a coroutine, re-collects every entity of every node for each wait,
    creates an rcl timer for each ``spin_once`` timeout and triggers its guard condition twice
    per callback (so every callback costs an extra, empty wake-up). Here one wait serves every
    ready entity: each ready subscription is drained (up to ``drain`` messages), timers,
    services, clients, guard conditions and waitables (QoS events) are served in the same
    round, the entity lists are rebuilt only when the executor is woken (a node added or
    an entity created/destroyed: rclpy wakes its executor then) and a timeout is the wait's
    own. Same callbacks, same API (``spin``, ``spin_once``, ``add_node``, ``shutdown``;
    ``spin_until_future_complete`` takes rclpy's path); it measured ~2x less CPU per lockstep
    tick per node (docs/graph.md, "Overhead budget")."""

    drain = 64

    def __init__(self, *, context: Any = None) -> None:
        super().__init__(context=context)
        self._plan: tuple | None = None

    def _entities(self) -> tuple:
        if self._plan is None:
            subs, timers, srvs, clis, gcs, wts = [], [], [], [], [], []
            for node in self.get_nodes():
                subs.extend(node.subscriptions)
                timers.extend(node.timers)
                srvs.extend(node.services)
                clis.extend(node.clients)
                gcs.extend(node.guards)
                wts.extend(node.waitables)
            self._plan = (subs, timers, srvs, clis, gcs, wts)
        return self._plan

    def spin(self) -> None:
        while self._context.ok() and not self._is_shutdown:
            self._round(-1)

    def spin_once(self, timeout_sec: float | None = None) -> None:
        self._round(-1 if timeout_sec is None or timeout_sec < 0
                    else int(timeout_sec * 1e9))

    def _run_tasks(self) -> None:
        """Tasks created by futures' done callbacks (service clients) and waitables."""
        with self._tasks_lock:
            tasks = list(self._tasks)
        for task, _entity, _node in tasks:
            if not task.executing() and not task.done():
                task()
        with self._tasks_lock:
            self._tasks = [t for t in self._tasks if not t[0].done()]

    def _round(self, timeout_ns: int) -> None:
        if self._is_shutdown or self._guard is None:
            return
        if self._tasks:
            self._run_tasks()
        subs, timers, srvs, clis, gcs, wts = self._entities()
        guards = [self._guard, self._sigint_gc, *gcs]
        with contextlib.ExitStack() as stack:
            live: list[list] = [[], [], [], [], [], []]
            for kind, ents in enumerate((subs, timers, srvs, clis, guards)):
                for e in ents:
                    try:
                        stack.enter_context(e.handle)
                    except InvalidHandle:  # destroyed meanwhile
                        self._plan = None
                        continue
                    live[kind].append(e)
            n_events = 0
            n = [len(x) for x in live[:5]]
            for w in wts:
                try:
                    stack.enter_context(w)
                except InvalidHandle:
                    self._plan = None
                    continue
                live[5].append(w)
                c = w.get_num_entities()
                n[0] += c.num_subscriptions
                n[4] += c.num_guard_conditions
                n[1] += c.num_timers
                n[3] += c.num_clients
                n[2] += c.num_services
                n_events += c.num_events
            stack.enter_context(self._context.handle)
            ws = _rclpy.WaitSet(n[0], n[4], n[1], n[3], n[2], n_events, self._context.handle)
            ws.clear_entities()
            for e in live[0]:
                ws.add_subscription(e.handle)
            for e in live[1]:
                ws.add_timer(e.handle)
            for e in live[2]:
                ws.add_service(e.handle)
            for e in live[3]:
                ws.add_client(e.handle)
            for e in live[4]:
                ws.add_guard_condition(e.handle)
            for w in live[5]:
                w.add_to_wait_set(ws)
            ws.wait(timeout_ns)
            if self._is_shutdown:
                return
            if not self._context.ok():
                raise ExternalShutdownException()
            ready_gc = ws.get_ready_entities("guard_condition")
            ready_wt = [w for w in live[5] if w.is_ready(ws)]
            ready_tm = ws.get_ready_entities("timer")
            ready_sub = ws.get_ready_entities("subscription")
            ready_srv = ws.get_ready_entities("service")
            ready_cli = ws.get_ready_entities("client")
        if self._guard.handle.pointer in ready_gc:
            self._plan = None  # woken: a node or an entity was added or removed
        for tmr in live[1]:
            if tmr.handle.pointer in ready_tm:
                try:
                    with tmr.handle:
                        if not tmr.handle.is_timer_ready():  # a cancelled timer (rcl)
                            continue
                        tmr.handle.call_timer()
                except InvalidHandle:
                    continue
                tmr.callback()
        for sub in live[0]:
            if sub.handle.pointer in ready_sub:
                self._drain(sub)
        for srv in live[2]:
            if srv.handle.pointer in ready_srv:
                try:
                    with srv.handle:
                        request, header = srv.handle.service_take_request(srv.srv_type.Request)
                except InvalidHandle:
                    continue
                if header is not None:
                    srv.send_response(srv.callback(request, srv.srv_type.Response()), header)
        for cli in live[3]:
            if cli.handle.pointer in ready_cli:
                try:
                    with cli.handle:
                        header, response = cli.handle.take_response(cli.srv_type.Response)
                except InvalidHandle:
                    continue
                if header is None:
                    continue
                try:
                    future = cli.get_pending_request(header.request_id.sequence_number)
                except KeyError:
                    continue  # the request was cancelled
                future._set_executor(self)
                future.set_result(response)
        for gc in gcs:
            if gc.handle.pointer in ready_gc and gc.callback is not None:
                gc.callback()
        for w in ready_wt:
            data = w.take_data()
            for f in w._futures:
                f._set_executor(self)
            task = Task(w.execute, (data,), executor=self)
            task()
            if not task.done():
                with self._tasks_lock:
                    self._tasks.append((task, w, None))
            elif task.exception() is not None:
                raise task.exception()
        if self._tasks:
            self._run_tasks()

    def _drain(self, sub: Subscription) -> None:
        message_only = sub._callback_type is Subscription.CallbackType.MessageOnly
        handle, mtype, raw = sub.handle, sub.msg_type, sub.raw
        for _ in range(self.drain):
            try:
                with handle:
                    r = handle.take_message(mtype, raw)
            except InvalidHandle:  # destroyed by a callback meanwhile
                return
            if r is None:
                return
            if message_only:
                sub.callback(r[0])
            else:
                sub.callback(*r)


class ParameterError(ValueError):
    """A node parameter is missing, of the wrong type or out of range (message names it)."""


def declare(node: Node, specs: Mapping[str, tuple[Any, str]]) -> dict[str, Any]:
    """Declare ``{name: (default, description)}`` and return their values."""
    from rcl_interfaces.msg import ParameterDescriptor

    values = {}
    for name, (default, doc) in specs.items():
        node.declare_parameter(name, default, ParameterDescriptor(description=doc))
        values[name] = node.get_parameter(name).value
    return values


def reject_unknown(node: Node) -> None:
    """Fail on parameters given (params file / command line) that the node does not declare,
    so a typo in a YAML file is an error instead of a silently ignored setting."""
    overrides = getattr(node, "_parameter_overrides", {})
    unknown = sorted(k for k in overrides if not node.has_parameter(k))
    require(not unknown, f"{node.get_name()}: unknown parameter(s) {unknown}")


def require(cond: bool, message: str) -> None:
    if not cond:
        raise ParameterError(message)


def require_positive(values: Mapping[str, Any], *names: str) -> None:
    for n in names:
        v = values[n]
        require(isinstance(v, (int, float)) and math.isfinite(v) and v > 0,
                f"parameter '{n}' must be a positive number, got {v!r}")


def require_nonneg(values: Mapping[str, Any], *names: str) -> None:
    for n in names:
        v = values[n]
        require(isinstance(v, (int, float)) and math.isfinite(v) and v >= 0,
                f"parameter '{n}' must be a non-negative number, got {v!r}")


def diag_status(name: str, level: int, message: str, values: Mapping[str, Any],
                hardware_id: str = "dfls") -> DiagnosticStatus:
    st = DiagnosticStatus()
    st.level = bytes([level])
    st.name = name
    st.message = message
    st.hardware_id = hardware_id
    st.values = [KeyValue(key=str(k), value=_fmt(v)) for k, v in values.items()]
    return st


def diag_array(node: Node, statuses: Iterable[DiagnosticStatus]) -> DiagnosticArray:
    arr = DiagnosticArray()
    arr.header.stamp = node.get_clock().now().to_msg()
    arr.status = list(statuses)
    return arr


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def make_executor() -> SingleThreadedExecutor:
    """The nodes' executor: :class:`LeanExecutor`, or rclpy's own with
    ``DFLS_EXECUTOR=rclpy`` in the environment (to compare the two)."""
    if os.environ.get("DFLS_EXECUTOR") == "rclpy":
        return SingleThreadedExecutor()
    return LeanExecutor()


def run_node(factory: Callable[[], Node], args: list[str] | None = None) -> int:
    """Init, build, spin until Ctrl-C/SIGTERM, destroy, shut down. Exit code 2 on bad params."""
    rclpy.init(args=args)
    node = None
    executor = None
    code = 0
    try:
        node = factory()
        freeze_startup_heap()
        executor = make_executor()
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except ParameterError as exc:
        print(f"[{getattr(node, 'get_name', lambda: 'dfls_ros')()}] parameter error: {exc}",
              file=sys.stderr, flush=True)
        code = 2
    finally:
        if node is not None:
            close = getattr(node, "close", None)
            if close is not None:
                close()
            node.destroy_node()
        if executor is not None:
            executor.shutdown()
        rclpy.try_shutdown()
    return code
