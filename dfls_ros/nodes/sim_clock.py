"""``sim_clock``: the simulated clock (``/clock``) for sim-time runs, in lockstep.

Publishes ``/clock`` in steps of ``step_s``; after each tick it waits (wall clock, bounded by
``ack_timeout_s``) until every participant in ``participants`` has acknowledged that time on
``/dfls/sim/ready`` (a ``lagging`` one, the recorder by default, the tick before it), then
advances. ``engine_sim`` acknowledges a control instant only after
the controller's command for it has arrived, so the whole graph moves in lockstep and two runs
with the same seeds give the same messages. ``speed`` paces it against the wall clock (1.0 =
real time, 20 = twenty times faster); ``speed: 0`` runs as fast as the graph allows. It starts
once every participant (by node name) subscribes to ``/clock`` and publishes on
``/dfls/sim/ready``.

The tick ledger (:class:`LockstepParticipant`)
----------------------------------------------
Every node that publishes in the lockstep graph counts what it publishes and, when it has done
its work for tick t (and again after any repeat of that work on a retried tick), publishes a
*ledger* on ``/lockstep/ledger`` (diagnostic_msgs/DiagnosticArray: ``header.stamp`` = t,
``header.frame_id`` = node, one status whose values are ``topic = messages published so far``).
A publisher's n-th message carries the middleware sequence number n, so the recording
participant (``mcap_recorder`` with ``lockstep``) knows exactly which messages exist, which
tick each was published in (the first ledger whose count covers its sequence number) and when
it has all of them; it acknowledges a tick only then, so the clock cannot run ahead of the bag.
See docs/graph.md, "Recording".
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections import deque
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.executors import Executor, ExternalShutdownException
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Header
from std_srvs.srv import Trigger

from dfls_ros.interface import stamp_to_ns
from dfls_ros.nodes.common import (
    DflsNode,
    ParameterError,
    declare,
    diagnostics_cdr,
    make_executor,
    reject_unknown,
    require,
    require_nonneg,
    require_positive,
)
from dfls_ros.process import freeze_startup_heap

READY_TOPIC = "/dfls/sim/ready"
LEDGER_TOPIC = "/lockstep/ledger"
#: lossless, in-order lockstep traffic (a tick is acknowledged once; depth covers retries)
LOCKSTEP_QOS = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)

PARAMS = {
    "step_s": (0.1, "clock step [s] (the control period; sensor samples in between are sent)"),
    "speed": (0.0, "wall-clock pacing: sim seconds per wall second (0 = as fast as possible)"),
    "duration_s": (0.0, "stop advancing after this much sim time (0 = run until stopped)"),
    "participants": (["engine_sim"], "nodes whose /dfls/sim/ready acknowledgements are awaited"),
    "lagging": (["mcap_recorder"], "participants whose acknowledgement may lag one tick: tick t "
                "is published once they have acknowledged t - step (the others t - step too); "
                "the last tick waits for all ([''] = none)"),
    "ack_timeout_s": (10.0, "wall-clock bound on waiting for an acknowledgement [s] (a tick "
                      "advanced without every acknowledgement makes the run unrepeatable)"),
    "retry_s": (0.25, "repeat an unacknowledged tick after this long (wall) [s]"),
    "start_timeout_s": (30.0, "wall-clock bound on waiting for participants to appear [s]"),
    "autostart": (True, "start when the participants are up (else on the ~/start service)"),
    "status_file": ("", "write the lockstep counters (JSON: ticks, repeated_ticks, "
                    "ack_timeouts) here when the run ends and at shutdown ('' = none)"),
}


def follow_clock(node: Any, callback: Callable[[Clock], None], qos: QoSProfile) -> Any:
    """Subscribe ``callback`` to ``/clock`` and let that one subscription drive the node's
    sim-time ROS clock too: rclpy's TimeSource has its own ``/clock`` subscription, a second
    reader of every tick per node (the clock's publish and each take cost ~50 us; issue 16).
    The ROS clock is set before ``callback`` runs, as when the TimeSource's subscription (the
    node's first) was served first in the round."""
    source = getattr(node, "_time_source", None)
    own = getattr(source, "_clock_sub", None) if source is not None else None
    if own is None:  # no sim time, or an rclpy without these internals: two subscriptions
        return node.create_subscription(Clock, "/clock", callback, qos)
    node.destroy_subscription(own)
    source._clock_sub = None
    feed = source.clock_callback

    def both(msg: Clock) -> None:
        feed(msg)
        callback(msg)

    return node.create_subscription(Clock, "/clock", both, qos)


class LockstepParticipant:
    """A lockstep node's side of the tick protocol: counts the messages of ``publishers``
    (every ``publish`` call of each, one topic per publisher), acknowledges ticks on
    ``/dfls/sim/ready`` (``ack``) and publishes the tick ledger (module docstring).

    Two ways to use it: call :meth:`done` when the node has finished tick t (engine_sim,
    reference_profile, which follow ``/clock`` themselves), or give ``works_at`` and call
    :meth:`progress` after publishing for a sample/instant (fan_sim, ampc_controller): the
    helper then follows ``/clock`` itself and finishes tick t once progress reaches t (at once
    for ticks at which ``works_at`` is false). Progress at or before a finished tick is a
    repeat (a retried tick): the ledger of that tick is sent again.

    Work ahead of the clock: engine_sim publishes the next tick's samples as soon as it has
    acknowledged a tick (the clock is still at it), so fan_sim and the controller may do the
    work of tick t + 1 before ``/clock`` reaches t + 1, or even before it reaches t in their
    own queue. The ledger of tick t therefore counts what was published *for* ticks <= t, not
    what was published so far: :meth:`progress` and :meth:`mark` snapshot the counts after the
    work of a tick, and a ledger carries the newest snapshot at or before its tick (the same
    counts on a repeat), so the log time of every message stays the tick its work belongs to
    whatever the order of arrivals (docs/graph.md, "Sim time in lockstep").
    """

    def __init__(self, node: Any, publishers: Iterable[Any], *, ack: bool = True,
                 works_at: Callable[[int], bool] | None = None) -> None:
        self.node = node
        self.name = node.get_name()
        self.counts: dict[str, int] = {}
        for pub in publishers:
            self._count(pub)
        self.ready_pub = node.create_publisher(Header, READY_TOPIC, LOCKSTEP_QOS) if ack \
            else None
        self.ledger_pub = node.create_publisher(DiagnosticArray, LEDGER_TOPIC, LOCKSTEP_QOS)
        self.works_at = works_at
        self.finished_ns = -1          # newest tick finished
        self.pending_ns: int | None = None
        self.progress_ns = -1
        # (tick, counts after the work of ticks <= it), oldest first; the first is the base
        self.marks: deque[tuple[int, dict[str, int]]] = deque([(-1, dict(self.counts))])
        if works_at is not None:
            follow_clock(node, self._clock_callback, LOCKSTEP_QOS)

    def _count(self, pub: Any) -> None:
        topic = pub.topic_name
        if topic in self.counts:
            raise ValueError(f"{self.name}: two counted publishers on {topic}")
        self.counts[topic] = 0
        publish = pub.publish

        def counted(msg: Any) -> None:
            publish(msg)
            self.counts[topic] += 1

        pub.publish = counted

    def mark(self, t_ns: int) -> None:
        """Everything published so far is the work of ticks <= t_ns (the node works ahead of
        the clock: its next messages belong to a later tick)."""
        snap = (max(t_ns, self.marks[-1][0]), dict(self.counts))
        if snap[0] == self.marks[-1][0]:
            self.marks[-1] = snap
        else:
            self.marks.append(snap)

    def ledger_counts(self, t_ns: int) -> dict[str, int]:
        """The counts of tick t_ns's ledger: the messages published for ticks <= t_ns. With no
        work of a later tick published, all so far (a repeat's resent messages included)."""
        if self.marks[-1][0] <= t_ns:
            self.mark(t_ns)
            while len(self.marks) > 1:  # ledger ticks never decrease: the older ones are done
                self.marks.popleft()
            return self.marks[-1][1]
        while len(self.marks) > 1 and self.marks[1][0] <= t_ns:
            self.marks.popleft()  # older snapshots are no tick's ledger any more
        return self.marks[0][1]

    def done(self, t_ns: int) -> None:
        """Tick t_ns finished (or repeated): acknowledge it, then publish the ledger."""
        self.finished_ns = max(self.finished_ns, t_ns)
        counts = self.ledger_counts(t_ns)
        sec, nsec = divmod(t_ns, 1_000_000_000)
        if self.ready_pub is not None:
            h = Header()
            h.stamp.sec, h.stamp.nanosec = sec, nsec
            h.frame_id = self.name
            self.ready_pub.publish(h)
        # as CDR bytes (diagnostics_cdr): the same message, without building its objects
        self.ledger_pub.publish(diagnostics_cdr(t_ns, [(0, self.name, "", "", counts)],
                                                frame_id=self.name))

    def progress(self, t_ns: int) -> None:
        """The node has published everything for the sample/instant t_ns."""
        if t_ns <= self.finished_ns:
            self.done(self.finished_ns)  # a repeat: its messages belong to that tick
            return
        self.mark(t_ns)
        self.progress_ns = max(self.progress_ns, t_ns)
        if self.pending_ns is not None and self.progress_ns >= self.pending_ns:
            t, self.pending_ns = self.pending_ns, None
            self.done(t)

    def _clock_callback(self, msg: Clock) -> None:
        t = stamp_to_ns(msg.clock)
        if t <= self.finished_ns:
            return
        assert self.works_at is not None
        if not self.works_at(t) or self.progress_ns >= t:
            self.pending_ns = None
            self.done(t)
        else:
            self.pending_ns = t  # a newer tick supersedes one that never completed


def tick_acked(acks: dict[str, int], participants: Iterable[str], lagging: Iterable[str],
               t_ns: int, step_ns: int) -> bool:
    """Every participant has acknowledged tick t_ns, a ``lagging`` one the tick before it
    (the recorder: it then acknowledges t while the graph works on t + 1): the next tick may
    be published. ``acks``: the newest tick acknowledged per node."""
    lag = set(lagging)
    return all(acks.get(n, -1) >= (t_ns - step_ns if n in lag else t_ns) for n in participants)


def parse_ledger(msg: DiagnosticArray) -> tuple[str, int, dict[str, int]]:
    """(node, tick ns, {topic: messages published so far}) of a ledger message."""
    counts = {kv.key: int(kv.value) for st in msg.status for kv in st.values}
    return msg.header.frame_id, stamp_to_ns(msg.header.stamp), counts


def parse_ledger_cdr(data: bytes) -> tuple[str, int, dict[str, int]]:
    """:func:`parse_ledger` of a ledger's serialized form (little-endian CDR, as the
    middleware delivers it raw), without building the message: the recorder takes four
    ledgers per tick. ``ValueError`` on anything that is not a well-formed ledger."""
    try:
        if data[:2] != b"\x00\x01":
            raise ValueError("not little-endian CDR")
        pos = 4  # CDR alignment counts from here (after the encapsulation header)

        def u32() -> int:
            nonlocal pos
            pos += -(pos - 4) % 4
            if pos + 4 > len(data):
                raise ValueError("truncated")
            v = int.from_bytes(data[pos:pos + 4], "little")
            pos += 4
            return v

        def string() -> str:
            nonlocal pos
            n = u32()
            if n < 1 or pos + n > len(data) or data[pos + n - 1] != 0:
                raise ValueError("bad string")
            v = data[pos:pos + n - 1].decode()
            pos += n
            return v

        sec = u32()
        sec -= (sec >> 31) << 32  # int32
        nsec = u32()
        node = string()
        counts: dict[str, int] = {}
        for _ in range(u32()):   # statuses
            pos += 1             # level (octet)
            string(), string(), string()  # name, message, hardware_id
            for _ in range(u32()):
                key = string()
                counts[key] = int(string())
        return node, sec * 1_000_000_000 + nsec, counts
    except (IndexError, UnicodeDecodeError) as exc:
        raise ValueError(f"bad ledger: {exc}") from None


class SimClock(DflsNode):
    def __init__(self) -> None:
        super().__init__("sim_clock")
        self.p = p = declare(self, PARAMS)
        reject_unknown(self)
        require_positive(p, "step_s", "ack_timeout_s", "start_timeout_s", "retry_s")
        require_nonneg(p, "speed", "duration_s")
        require(all(isinstance(x, str) and x for x in p["participants"]),
                "participants must be a list of node names")
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self.pub = self.create_publisher(Clock, "/clock", qos)
        self.create_subscription(Header, READY_TOPIC, self.ready_callback, LOCKSTEP_QOS)
        self.acks: dict[str, int] = {}
        self.step_ns = int(round(p["step_s"] * 1e9))
        # a lagging participant (the recorder) acknowledges tick t while the graph works on
        # t + 1: its round trip is off the tick's chain (docs/graph.md, "Sim time in lockstep")
        self.lagging = {n for n in p["lagging"] if n}
        self.timeouts = 0
        self.retries = 0
        self.ticks = 0
        self.wall_s = 0.0  # wall time from the first tick to the end (run phase)
        self.finished = False
        self.t_ns = 0
        self.started = bool(p["autostart"])
        self.create_service(Trigger, "~/start", self.start_callback)

    def start_callback(self, request: Trigger.Request, response: Trigger.Response):
        response.success = not self.started
        response.message = "clock started" if not self.started else "already running"
        self.started = True
        return response

    def ready_callback(self, msg: Header) -> None:
        self.acks[msg.frame_id] = max(self.acks.get(msg.frame_id, -1), stamp_to_ns(msg.stamp))

    def publish_clock(self) -> None:
        c = Clock()
        c.clock.sec, c.clock.nanosec = divmod(self.t_ns, 1_000_000_000)
        self.pub.publish(c)

    def acked(self) -> bool:
        return tick_acked(self.acks, self.p["participants"], self.lagging, self.t_ns,
                          self.step_ns)

    def missing_participants(self) -> list[str]:
        """Participants (by node name) not yet subscribed to /clock or publishing acks."""
        clock = {i.node_name for i in self.get_subscriptions_info_by_topic("/clock")}
        ready = {i.node_name for i in self.get_publishers_info_by_topic(READY_TOPIC)}
        return [n for n in self.p["participants"] if n not in clock or n not in ready]

    def status(self) -> dict[str, Any]:
        """The lockstep counters: ticks published, ticks repeated, ticks advanced on a
        timeout (each one breaks repeatability), the sim time reached [s]."""
        return {"ticks": self.ticks, "repeated_ticks": self.retries,
                "ack_timeouts": self.timeouts, "sim_time_s": self.t_ns * 1e-9,
                "wall_s": self.wall_s, "finished": self.finished}

    def write_status(self) -> None:
        """The counters to ``status_file`` (strict JSON, replaced atomically)."""
        if not self.p["status_file"]:
            return
        path = Path(self.p["status_file"])
        try:
            tmp = path.with_name(path.name + ".tmp")
            tmp.write_text(json.dumps(self.status(), allow_nan=False) + "\n")
            os.replace(tmp, path)
        except OSError as exc:
            self.get_logger().error(f"cannot write status_file {path}: {exc}")

    def _final_acked(self, executor: Executor) -> bool:
        """At the end: the lagging participants have acknowledged the last tick too (spins
        once while not; bounded by ``ack_timeout_s``)."""
        if tick_acked(self.acks, self.p["participants"], (), self.t_ns - self.step_ns, 0):
            return True
        if self._final_wait is None:
            self._final_wait = time.monotonic() + self.p["ack_timeout_s"]
        if time.monotonic() > self._final_wait:
            self.timeouts += 1
            self.get_logger().warn(f"no acknowledgement of the last tick from "
                                   f"{sorted(self.lagging)}: finishing")
            return True
        executor.spin_once(timeout_sec=0.01)
        return False

    def run(self, executor: Executor) -> None:
        deadline = time.monotonic() + self.p["start_timeout_s"]
        while not self.started or self.missing_participants():
            if time.monotonic() > deadline:
                raise ParameterError("participants did not appear within start_timeout_s: "
                                     f"{self.missing_participants()}")
            executor.spin_once(timeout_sec=0.05)
        end_ns = int(self.p["duration_s"] * 1e9) if self.p["duration_s"] > 0 else None
        self._final_wait: float | None = None
        wall0 = time.monotonic()
        self.get_logger().info(f"lockstep clock starts: step {self.p['step_s']} s, "
                               f"speed {self.p['speed'] or 'max'}")
        while rclpy.ok():
            if end_ns is not None and self.t_ns > end_ns:  # done: hold the last time
                if not self.finished and self.lagging and not self._final_acked(executor):
                    continue
                if not self.finished:
                    self.finished = True
                    self.wall_s = time.monotonic() - wall0
                    self.get_logger().info(
                        f"lockstep done: {self.t_ns * 1e-9:.2f} s of sim time in "
                        f"{time.monotonic() - wall0:.2f} s wall, {self.retries} repeated "
                        f"ticks, {self.timeouts} acknowledgement timeouts")
                    self.write_status()
                executor.spin_once(timeout_sec=0.1)
                continue
            self.publish_clock()
            self.ticks += 1
            wait_until = time.monotonic() + self.p["ack_timeout_s"]
            retry_at = time.monotonic() + self.p["retry_s"]
            while not self.acked():
                if time.monotonic() > retry_at:  # a message was not matched yet: repeat
                    self.retries += 1
                    self.get_logger().debug(f"repeating tick t={self.t_ns * 1e-9:.2f} s; acks "
                                            f"{self.acks}")
                    self.publish_clock()
                    retry_at = time.monotonic() + self.p["retry_s"]
                if time.monotonic() > wait_until:
                    self.timeouts += 1
                    self.get_logger().warn(f"no acknowledgement for t={self.t_ns * 1e-9:.2f} s "
                                           f"from {self.p['participants']}: advancing",
                                           throttle_duration_sec=2.0)
                    break
                executor.spin_once(timeout_sec=0.01)
            if self.p["speed"] > 0:
                target = wall0 + (self.t_ns + self.step_ns) * 1e-9 / self.p["speed"]
                while time.monotonic() < target:
                    executor.spin_once(timeout_sec=max(target - time.monotonic(), 0.0))
            self.t_ns += self.step_ns


def main(args: list[str] | None = None) -> int:
    rclpy.init(args=args)
    node = None
    executor = make_executor()
    code = 0
    try:
        node = SimClock()
        executor.add_node(node)
        freeze_startup_heap()
        node.run(executor)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except ParameterError as exc:
        print(f"[sim_clock] error: {exc}", file=sys.stderr, flush=True)
        code = 2
    finally:
        if node is not None:
            node.write_status()
        executor.shutdown()
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == "__main__":
    raise SystemExit(main())
