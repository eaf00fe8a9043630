"""The kit's rclpy node: it subscribes to the bench like the controller does, sees the graph,
and (active mode) publishes commands, calls the arming services and raises the e-stop topic.

Own rclpy context on the chosen domain, spun in a background thread; the runner drives the
command sequence from the main thread. Every message goes through
:meth:`BenchInterface.decode_checked` at once (values only; timing is judged from the raw
header by :mod:`dfls_ros.conformance.clauses`). Nothing raises out of a callback.
"""

from __future__ import annotations

import threading
import time
from typing import Any

from dfls_ros.conformance.clauses import Endpoint, Graph, Sample, Semantics
from dfls_ros.interface import BenchInterface, Decoded, stamp_to_ns

NODE_NAME = "dfls_conformance"
TRIGGER_TYPE = "std_srvs/srv/Trigger"


def _qos_text(q: Any) -> str:
    def name(v: Any) -> str:
        return getattr(v, "name", str(v)).lower()

    return f"{name(q.reliability)}/{name(q.durability)}"


class BenchProbe:
    """Observer and commander of one bench side on ``domain_id``."""

    def __init__(self, bi: BenchInterface, sem: Semantics, domain_id: int) -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions

        self.bi, self.sem = bi, sem
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain_id,
                   signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node(NODE_NAME, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.lock = threading.Lock()
        self.samples: dict[str, list[Sample]] = {}
        self.recording = True
        self.callback_errors = 0
        self.diag_log: list[tuple[float, int]] = []
        self._diag_totals: dict[str, int] = {}
        self.bench_topics = [t.name for t in bi.by_direction("bench_to_controller")]
        for name in self.bench_topics:
            self.samples[name] = []
            self.node.create_subscription(bi.msg_type(name), name,
                                          lambda m, n=name: self._on_msg(n, m), bi.qos(name))
        from diagnostic_msgs.msg import DiagnosticArray

        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, 50)
        self._cmd_pub = None
        self._estop_pub = None
        self._clients: dict[str, Any] = {}
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._spin, name="conformance_spin", daemon=True)
        self.thread.start()

    # ------------------------------------------------------------------ spinning, callbacks
    def _spin(self) -> None:
        while not self._stop.is_set() and self.context.ok():
            try:
                self.executor.spin_once(timeout_sec=0.05)
            except Exception:  # noqa: BLE001 - shutting down, or a bad message in rclpy
                if self._stop.is_set() or not self.context.ok():
                    return

    def _on_msg(self, name: str, msg: Any) -> None:
        recv_ns, recv_s = time.time_ns(), time.monotonic()
        try:
            header = getattr(msg, "header", None)
            stamp = stamp_to_ns(header.stamp) if header is not None else None
            frame = str(header.frame_id) if header is not None else None
            out = self.bi.decode_checked(name, msg)
            with self.lock:
                if self.recording:
                    self.samples[name].append(Sample(recv_ns, recv_s, stamp, frame, out))
        except Exception:  # noqa: BLE001 - nothing raises out of a callback
            self.callback_errors += 1

    def _on_diag(self, msg: Any) -> None:
        """Every /diagnostics message with ``rejected_messages`` (RejectCounter's key):
        (receive time, the bench's total over every status seen so far)."""
        try:
            seen = False
            for st in msg.status:
                for kv in st.values:
                    if kv.key == "rejected_messages":
                        self._diag_totals[st.name] = int(kv.value)
                        seen = True
            if seen:
                with self.lock:
                    self.diag_log.append((time.monotonic(), sum(self._diag_totals.values())))
        except (ValueError, TypeError, AttributeError):
            self.callback_errors += 1

    # ------------------------------------------------------------------ observations
    def snapshot(self) -> dict[str, list[Sample]]:
        with self.lock:
            return {k: list(v) for k, v in self.samples.items()}

    def clear(self) -> None:
        """Forget what was received so far (the warm-up)."""
        with self.lock:
            for v in self.samples.values():
                v.clear()

    def latest_feedback(self) -> tuple[float, float, float] | None:
        """(receive time, throttle, fuel) of the newest valid applied-input message."""
        thr = self.sem.feedback["throttle_cmd"]
        fuel = self.sem.feedback["fuel_flow_cmd"]
        with self.lock:
            for s in reversed(self.samples.get(self.sem.feedback_topic, [])):
                if isinstance(s.out, Decoded):
                    return s.recv_s, s.out.signals[thr], s.out.signals[fuel]
        return None

    def count(self, topic: str) -> int:
        with self.lock:
            return len(self.samples.get(topic, []))

    def _mine(self, info: Any) -> bool:
        return (info.node_name == self.node.get_name()
                and info.node_namespace == self.node.get_namespace())

    def graph(self) -> Graph:
        """Foreign endpoints of every contract topic (types, QoS and its compatibility with
        the controller's side), and the services on the graph."""
        from rclpy.qos import QoSCompatibility, qos_check_compatible

        g = Graph()
        for t in self.bi.topics.values():
            ours = self.bi.qos(t.name)  # the controller's QoS for this topic
            pubs, subs = [], []
            for info in self.node.get_publishers_info_by_topic(t.name):
                if self._mine(info):
                    continue
                comp, why = qos_check_compatible(_normalised(info.qos_profile), ours)
                pubs.append(Endpoint(_node(info), info.topic_type, _qos_text(info.qos_profile),
                                     comp != QoSCompatibility.ERROR, why))
            for info in self.node.get_subscriptions_info_by_topic(t.name):
                if self._mine(info):
                    continue
                comp, why = qos_check_compatible(ours, _normalised(info.qos_profile))
                subs.append(Endpoint(_node(info), info.topic_type, _qos_text(info.qos_profile),
                                     comp != QoSCompatibility.ERROR, why))
            g.publishers[t.name], g.subscribers[t.name] = pubs, subs
        estop = self.sem.arming.get("estop_topic")
        if estop:
            g.subscribers[estop] = [
                Endpoint(_node(i), i.topic_type, _qos_text(i.qos_profile), True)
                for i in self.node.get_subscriptions_info_by_topic(estop) if not self._mine(i)]
        g.services = {n: list(ts) for n, ts in self.node.get_service_names_and_types()}
        return g

    def discovered(self) -> bool:
        """Every bench topic has a publisher and the command topic a subscriber."""
        return (all(self.node.count_publishers(t) > 0 for t in self.bench_topics)
                and self.node.count_subscribers(self.sem.command_topic) > 0)

    def ready(self) -> bool:
        """:meth:`discovered`, and two messages received on every topic whose publishers
        have the declared type (a topic of another type never delivers)."""
        if not self.discovered():
            return False
        for t in self.bench_topics:
            want = self.bi.topic(t).type
            types = {i.topic_type for i in self.node.get_publishers_info_by_topic(t)}
            if types == {want} and self.count(t) < 2:
                return False
        return True

    # ------------------------------------------------------------------ commanding
    def publish_command(self, throttle: float, fuel: float) -> None:
        if self._cmd_pub is None:
            name = self.sem.command_topic
            self._cmd_pub = self.node.create_publisher(self.bi.msg_type(name), name,
                                                       self.bi.qos(name))
        msg = self.bi.msg_type(self.sem.command_topic)()
        msg.data = [float(throttle), float(fuel)]  # NaN/inf on purpose in the C4.3 phase
        self._cmd_pub.publish(msg)

    def command_subscribers(self) -> int:
        return self.node.count_subscribers(self.sem.command_topic)

    def publish_estop(self, value: bool) -> None:
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from std_msgs.msg import Bool

        if self._estop_pub is None:
            qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
            self._estop_pub = self.node.create_publisher(Bool, self.sem.arming["estop_topic"],
                                                         qos)
        self._estop_pub.publish(Bool(data=bool(value)))

    @property
    def estop_raised(self) -> bool:
        return self._estop_pub is not None

    def call(self, key: str, timeout: float = 3.0) -> tuple[bool, str]:
        """Call the contract's Trigger service ``bench_semantics.arming[key]``: (success,
        message); (False, why) if it is missing or does not answer within ``timeout``."""
        from std_srvs.srv import Trigger

        name = self.sem.arming.get(key)
        if not name:
            return False, f"no '{key}' service in the contract"
        client = self._clients.get(name)
        if client is None:
            client = self._clients[name] = self.node.create_client(Trigger, name)
        deadline = time.monotonic() + timeout
        while not client.service_is_ready():
            if time.monotonic() > deadline:
                return False, f"{name} not available"
            time.sleep(0.02)
        future = client.call_async(Trigger.Request())
        done = threading.Event()
        future.add_done_callback(lambda _f: done.set())
        if not done.wait(max(0.0, deadline - time.monotonic())):
            client.remove_pending_request(future)
            return False, f"{name}: no answer within {timeout:g} s"
        res = future.result()
        return (bool(res.success), str(res.message)) if res is not None else (False, "no result")

    def close(self) -> None:
        import rclpy

        self._stop.set()
        self.thread.join(timeout=5.0)
        try:
            self.executor.shutdown(timeout_sec=1.0)
            self.node.destroy_node()
        finally:
            rclpy.try_shutdown(context=self.context)


def _normalised(q: Any) -> Any:
    """An endpoint's QoS with "infinite" durations as rclpy's default: the middleware reports a
    remote endpoint's infinite deadline / lease as the DDS maximum (about 68 years), which
    ``qos_check_compatible`` would take for a finite one ("subscription has a deadline")."""
    from rclpy.duration import Duration

    for attr in ("deadline", "lifespan", "liveliness_lease_duration"):
        d = getattr(q, attr, None)
        if d is not None and d.nanoseconds > 10**15:  # > 11 days: no real bench deadline
            setattr(q, attr, Duration())
    return q


def _node(info: Any) -> str:
    ns = info.node_namespace.rstrip("/")
    return f"{ns}/{info.node_name}"
