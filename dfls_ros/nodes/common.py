"""What every dfls_ros node shares: ``run_node`` (the Jazzy ``main()`` idiom), parameter
declaration with validation, and diagnostics helpers."""

from __future__ import annotations

import contextlib
import math
import os
import sys
import threading
from collections.abc import Callable, Iterable, Mapping
from typing import Any

import rclpy
from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.exceptions import InvalidHandle
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.subscription import Subscription
from rclpy.task import Task

from dfls_ros.cdr import CdrWriter
from dfls_ros.parameters import ParameterError, typed_parameter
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


class _Plan:
    """The entities of an executor's nodes and one wait set for them. The handles stay
    entered (valid) while the plan lives, so a round does not re-enter them; an entity a
    node destroys meanwhile is destroyed when the plan closes (``destroy_when_not_in_use``)."""

    def __init__(self, executor: LeanExecutor) -> None:
        self.stack = stack = contextlib.ExitStack()
        ctx = executor._context
        stack.enter_context(ctx.handle)

        def entered(ents: Iterable[Any]) -> list[Any]:
            out = []
            for e in ents:
                try:
                    stack.enter_context(e.handle)
                except InvalidHandle:  # destroyed meanwhile
                    continue
                out.append(e)
            return out

        nodes = executor.get_nodes()
        self.subs = entered(e for n in nodes for e in n.subscriptions)
        self.timers = entered(e for n in nodes for e in n.timers)
        self.srvs = entered(e for n in nodes for e in n.services)
        self.clis = entered(e for n in nodes for e in n.clients)
        self.gcs = entered(e for n in nodes for e in n.guards)
        self.guards = entered([executor._guard, executor._sigint_gc]) + self.gcs
        self.wts = []
        n = [len(self.subs), len(self.guards), len(self.timers), len(self.clis), len(self.srvs),
             0]
        for w in (w for nd in nodes for w in nd.waitables):
            try:
                stack.enter_context(w)
            except InvalidHandle:
                continue
            self.wts.append(w)
            c = w.get_num_entities()
            n[0] += c.num_subscriptions
            n[1] += c.num_guard_conditions
            n[2] += c.num_timers
            n[3] += c.num_clients
            n[4] += c.num_services
            n[5] += c.num_events
        self.ws = _rclpy.WaitSet(*n, ctx.handle)
        self.adders = ([(self.ws.add_subscription, e.handle) for e in self.subs]
                       + [(self.ws.add_timer, e.handle) for e in self.timers]
                       + [(self.ws.add_service, e.handle) for e in self.srvs]
                       + [(self.ws.add_client, e.handle) for e in self.clis]
                       + [(self.ws.add_guard_condition, e.handle) for e in self.guards])
        self.by_ptr = {e.handle.pointer: e for e in (*self.subs, *self.timers, *self.srvs,
                                                       *self.clis, *self.gcs)}
        self.guard_ptr = executor._guard.handle.pointer

    def close(self) -> None:
        self.stack.close()


class LeanExecutor(SingleThreadedExecutor):
    """A single-threaded executor with a short path from a wake-up to the callbacks.

    rclpy's :class:`SingleThreadedExecutor` runs one callback per ``spin_once`` through a
    generator, a Task and a coroutine, re-collects and re-enters every entity of every node
    and builds a new wait set for each wait, creates an rcl timer for each ``spin_once``
    timeout and triggers its guard condition twice per callback (so every callback costs an
    extra, empty wake-up). Here one wait serves every ready entity: each ready subscription is
    drained (up to ``drain`` messages), timers, services, clients, guard conditions and
    waitables (QoS events) are served in the same round; the entities and the wait set are
    kept (:class:`_Plan`) until the executor is woken (a node added, an entity created or
    destroyed: rclpy wakes its executor then; the rest of that round is left to the next one)
    and a timeout is the wait's own. Same callbacks, same API (``spin``, ``spin_once``,
    ``add_node``, ``shutdown``; ``spin_until_future_complete`` takes rclpy's path).
    Measured in docs/graph.md, "Overhead budget"."""

    drain = 64

    def __init__(self, *, context: Any = None) -> None:
        super().__init__(context=context)
        self._plan: _Plan | None = None
        self._dirty = False
        self._round_lock = threading.RLock()

    def wake(self) -> None:
        self._dirty = True
        super().wake()

    def shutdown(self, timeout_sec: float | None = None) -> bool:
        """As rclpy's: False if a round (a callback) is still running after ``timeout_sec``
        (None: wait for it)."""
        done = super().shutdown(timeout_sec)  # wakes a waiting round, which then returns
        if not self._round_lock.acquire(timeout=-1 if timeout_sec is None or timeout_sec < 0
                                        else max(timeout_sec, 0.0)):
            return False  # that round closes the plan when it ends (_round's finally)
        try:
            self._close_plan()
        finally:
            self._round_lock.release()
        return done

    def _close_plan(self) -> None:
        if self._plan is not None:
            self._plan.close()
            self._plan = None

    def spin(self) -> None:
        while self._context.ok() and not self._is_shutdown:
            self._round(-1)

    def spin_once(self, timeout_sec: float | None = None) -> None:
        self._round(-1 if timeout_sec is None or timeout_sec < 0
                    else int(timeout_sec * 1e9))

    def _run_tasks(self) -> None:
        """Tasks created by futures' done callbacks (service clients), ``create_task`` and
        waitables. A task that raised re-raises here, as in rclpy's executor."""
        with self._tasks_lock:
            tasks = list(self._tasks)
        failed = None
        for task, _entity, _node in tasks:
            if not task.executing() and not task.done():
                task()
                if failed is None and task.done() and task.exception() is not None:
                    failed = task.exception()
        with self._tasks_lock:
            self._tasks = [t for t in self._tasks if not t[0].done()]
        if failed is not None:
            raise failed

    def _round(self, timeout_ns: int) -> None:
        with self._round_lock:
            try:
                self._round_locked(timeout_ns)
            finally:
                if self._is_shutdown:  # also when shutdown(timeout) stopped waiting for us
                    self._close_plan()

    def _round_locked(self, timeout_ns: int) -> None:
        if self._is_shutdown or self._guard is None:
            self._close_plan()
            return
        if self._tasks:
            self._run_tasks()
        if self._dirty or self._plan is None:
            self._close_plan()
            self._dirty = False
            self._plan = _Plan(self)
        plan = self._plan
        ws = plan.ws
        ws.clear_entities()
        for add, handle in plan.adders:
            add(handle)
        for w in plan.wts:
            w.add_to_wait_set(ws)
        ws.wait(timeout_ns)
        if self._is_shutdown:
            self._close_plan()
            return
        if not self._context.ok():
            raise ExternalShutdownException()
        try:
            ready_gc = ws.get_ready_entities("guard_condition")
            if plan.guard_ptr in ready_gc:
                self._dirty = True  # woken: a node or an entity was added or removed
            ready_wt = [w for w in plan.wts if w.is_ready(ws)]
            by_ptr = plan.by_ptr
            for ptr in ws.get_ready_entities("timer"):
                if self._dirty:
                    break
                tmr = by_ptr[ptr]
                if tmr.handle.is_timer_ready():  # a cancelled timer is not (rcl)
                    tmr.handle.call_timer()
                    tmr.callback()
            for ptr in ws.get_ready_entities("subscription"):
                if self._dirty:
                    break
                self._drain(by_ptr[ptr])
            for ptr in ws.get_ready_entities("service"):
                if self._dirty:
                    break
                srv = by_ptr[ptr]
                request, header = srv.handle.service_take_request(srv.srv_type.Request)
                if header is not None:
                    srv.send_response(srv.callback(request, srv.srv_type.Response()), header)
            for ptr in ws.get_ready_entities("client"):
                if self._dirty:
                    break
                cli = by_ptr[ptr]
                header, response = cli.handle.take_response(cli.srv_type.Response)
                if header is None:
                    continue
                try:
                    future = cli.get_pending_request(header.request_id.sequence_number)
                except KeyError:
                    continue  # the request was cancelled
                future._set_executor(self)
                future.set_result(response)
            for gc in plan.gcs:
                if gc.handle.pointer in ready_gc and gc.callback:
                    if self._dirty:
                        gc.trigger()  # the wait consumed it: ready again next round
                    else:
                        gc.callback()
            for w in ready_wt:
                if self._dirty:
                    break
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
        except (RuntimeError, InvalidHandle) as exc:
            # a take or a callback on handles that shutdown (SIGINT) destroyed between
            # the wait and here: a clean exit, as rclpy's executor makes it
            if self._is_shutdown or not self._context.ok():
                raise ExternalShutdownException() from exc
            raise

    def _drain(self, sub: Subscription) -> None:
        """Take and serve up to ``drain`` messages (the plan keeps the handle valid)."""
        take, mtype, raw = sub.handle.take_message, sub.msg_type, sub.raw
        callback = sub.callback
        if sub._callback_type is Subscription.CallbackType.MessageOnly:
            for _ in range(self.drain):
                r = take(mtype, raw)
                if r is None:
                    return
                callback(r[0])
                if self._dirty:
                    return
        else:
            for _ in range(self.drain):
                r = take(mtype, raw)
                if r is None:
                    return
                callback(*r)
                if self._dirty:
                    return


class GridTimer:
    """A node-clock timer whose calls fall on the grid k * ``period_ns`` (engine_sim's sample
    timer, fan_sim's instant timer). rcl counts a timer's calls from its first one (next =
    previous + period, missed calls skipped), so one timer whose first call is the next grid
    instant and whose period is then set keeps the phase of its creation: the few us between
    the clock read and the timer's own (a one-shot timer that started a periodic one put the
    phase at the one-shot's wake-up, 0.2-0.5 ms late). After each call a timer whose next call
    is more than ``tolerance_ns`` off the grid (a clock step) is created again (counted in
    ``alignments``)."""

    def __init__(self, node: Node, period_ns: int, callback: Callable[[], None],
                 tolerance_ns: int = 100_000) -> None:
        self.node, self.period_ns, self.callback = node, int(period_ns), callback
        self.tolerance_ns = tolerance_ns
        self.timer: Any = None
        self.alignments = 0
        self.align()

    def align(self) -> None:
        """(Re)start the timer at the next grid instant."""
        if self.timer is not None:
            self.node.destroy_timer(self.timer)
        self.alignments += 1
        now_ns = self.node.get_clock().now().nanoseconds
        p = self.period_ns
        self.timer = self.node.create_timer(((-now_ns) % p or p) * 1e-9, self._call)
        self.timer.timer_period_ns = p

    def phase_error_ns(self) -> int:
        """How far the next call is off the grid [ns]. The clock is read right beside
        ``time_until_next_call`` (both relative to the same now: a ``now`` from the callback's
        start would add the callback's own run time, 0.2-3 ms, and rebuild the timer on every
        call)."""
        nxt = self.node.get_clock().now().nanoseconds + self.timer.time_until_next_call()
        p = self.period_ns
        return abs((nxt + p // 2) % p - p // 2)

    def _call(self) -> None:
        self.callback()
        if self.phase_error_ns() > self.tolerance_ns:
            self.align()


def declare(node: Node, specs: Mapping[str, tuple[Any, str]]) -> dict[str, Any]:
    """Declare ``{name: (default, description)}`` and return their values, each in its
    default's type (:func:`typed_parameter`: ``20`` for a rate of ``20.0`` is accepted, a text
    for a number is a :class:`ParameterError` naming it, not rclpy's traceback)."""
    from rcl_interfaces.msg import ParameterDescriptor

    values = {}
    for name, (default, doc) in specs.items():
        # dynamic typing so that typed_parameter, not rclpy, judges the file's value; read
        # only: the nodes read their parameters once, a later `param set` would change nothing
        node.declare_parameter(name, default, ParameterDescriptor(
            description=doc, dynamic_typing=True, read_only=True))
        try:
            values[name] = typed_parameter(name, node.get_parameter(name).value, default)
        except ParameterError as exc:
            raise ParameterError(f"{node.get_name()}: {exc}") from None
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


def diagnostics_cdr(stamp_ns: int, statuses: Iterable[tuple[int, str, str, str,
                                                               Mapping[str, Any]]],
                    frame_id: str = "") -> bytes:
    """A ``diagnostic_msgs/DiagnosticArray`` as its serialized form (little-endian CDR, zero
    padding: the bytes the middleware delivers for the message), from ``(level, name,
    message, hardware_id, values)`` per status, values formatted as :func:`diag_status` does.
    For ``Publisher.publish``, which sends bytes as they are: a controller's status of ~35
    values costs ~0.3 ms as a message (objects, then their conversion), a few tens of us as
    bytes; the lockstep ledgers (4 per tick) likewise."""
    w = CdrWriter()
    w.time_ns(stamp_ns)
    w.string(frame_id)
    statuses = list(statuses)
    w.u32(len(statuses))
    for level, name, message, hardware_id, values in statuses:
        w.octet(level)
        w.string(name)
        w.string(message)
        w.string(hardware_id)
        w.u32(len(values))
        for k, v in values.items():
            w.string(str(k))
            w.string(_fmt(v))
    return w.bytes()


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
