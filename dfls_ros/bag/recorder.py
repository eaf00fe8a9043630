"""``mcap_recorder``: record every topic of the ROS graph to a rosbag2 MCAP bag.

Entry points: :class:`McapRecorder` (an rclpy node; usable in any executor), :func:`main`
(``ros2 run dfls_ros mcap_recorder --ros-args -p output:=run1``).

What it records
---------------
Every topic that has a publisher (``topics`` / ``regex`` narrow it, ``exclude_regex`` /
``exclude_topics`` drop topics; hidden topics only with ``include_hidden_topics``), found by
polling the graph every ``discovery_period`` s, so topics that appear later are recorded too.
Messages are taken as raw serialized CDR (no per-type code) with a QoS adapted to the
publishers (:func:`dfls_ros.bag.qos.adapt_subscription_qos`): best-effort publishers get a
best-effort subscription; if every publisher is transient-local (latched) so is the
subscription, so messages published before the recorder started are caught.

Times
-----
``log_time``: receive time on the recorder's clock: the middleware's reception timestamp
(system clock; falls back to ``time.time_ns()``); with ``use_sim_time`` (and no ``lockstep``)
the node's ROS clock (``/clock``) when the message is taken.  With ``lockstep`` it is the sim
time at which the message was *published* (see "Lockstep" below).  ``publish_time``
(``publish_time_source``): ``middleware`` (default, as rosbag2 Jazzy) = the sender's source
timestamp from the rmw message info (system clock of the sender); ``header`` = ``header.stamp``
for types whose first field is ``std_msgs/Header``; ``receive`` = ``log_time``.  When the
chosen source is missing (zero timestamp, no header) ``log_time`` is used.  ``sequence`` = the
publisher's sequence number.

Throughput
----------
The rclpy executors take one message per wait-set round (~1.3 k msg/s measured here), so the
subscriptions are *not* handed to the node's executor: a dedicated thread waits on them with an
rcl wait set and drains every ready subscription (~20 k msg/s without loss measured on
2 busy cores, benchmarks/recorder_bench.py).  Only the discovery timer,
parameters and ``/clock`` run on the executor.  The subscriptions use rclpy's implementation
module directly (``rclpy.impl.implementation_singleton``), as rclpy itself does.

Lockstep (sim time, ``lockstep: true``)
---------------------------------------
The recorder joins sim_clock's lockstep as a participant (it acknowledges ticks on
``/dfls/sim/ready``) and reads the tick ledgers of the ``lockstep_nodes``
(:mod:`dfls_ros.nodes.sim_clock`): each says how many messages the node has published on each
of its topics for ticks up to t (a node working ahead of the clock, engine_sim, counts the next
tick's samples in the next tick's ledger). A message with sequence number n on a topic of node
N belongs to the tick of N's first ledger whose count reaches n; that tick is its log time (a
message published before the first tick, e.g. a latched one, gets 0). ``/clock``,
``/dfls/sim/ready`` and the ledgers are stamped with their tick; other topics (``/rosout``,
``/diagnostics``, ...) get the newest tick seen. The recorder acknowledges tick t only when
every lockstep node's ledger has reached t and every message those ledgers count has been
taken, each tick once and in order; sim_clock lets this acknowledgement lag one tick
(``lagging``), so the clock runs at most one tick ahead of the bag (the keep-last writers of
the lockstep nodes keep enough history for that: lossless at any speed) and the log times do
not depend on scheduling. Work published for a tick the clock never reached is dropped at close
and counted (``recorder_lockstep.ahead_dropped``). Each tick's messages are written together,
sorted by topic and sequence number; an identical payload on the same topic within one tick is
a repeat of a retried tick and is dropped (counted as ``duplicates``). It starts the lockstep
(creates its ``/dfls/sim/ready`` publisher, which sim_clock waits for) only once it has
subscribed to every topic of the lockstep nodes. A message a ledger announces that does not
arrive within ``lockstep_timeout`` (wall s) is given up for that tick (the run goes on) and
counted lost at close unless it arrives later.

Losses
------
Counted per topic at close and reported in the log and in ``metadata.yaml`` ``custom_data``
(``recorder_lost_messages``, ``recorder_lost_by_topic`` as JSON): with ``lockstep``, messages a
ledger announced that never arrived; otherwise gaps in the publisher sequence numbers of
topics that have had a single publisher throughout (rclpy does not say which of several
publishers sent a message).  ``queue_depth`` (default 1000) is the subscription history: at
the bench's rates (<= 20 Hz per topic) it holds 50 s of any topic; the bound for a stalled
recorder *process* is the middleware's, about 1 s here (docs/graph.md, "Recording").

Shutdown
--------
:meth:`McapRecorder.finish` (also called by ``destroy_node``) stops taking, drains what the
middleware already delivered, finalises the bag and writes ``metadata.yaml``.  :func:`main`
installs SIGINT/SIGTERM handlers that do exactly that, so Ctrl-C and ``kill`` lose nothing;
on SIGKILL at most the open chunk (``chunk_interval``, 0.5 s by default) is lost.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import Counter, defaultdict, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import rclpy
from rcl_interfaces.msg import ParameterDescriptor, ParameterType
from rclpy.clock import Clock, ClockType
from rclpy.executors import Executor, ExternalShutdownException
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rclpy.topic_or_service_is_hidden import topic_or_service_is_hidden
from rclpy.type_support import check_is_valid_msg_type
from std_msgs.msg import Header

from dfls_ros.bag.qos import adapt_subscription_qos, is_compatible, qos_to_dict
from dfls_ros.bag.reader import get_message_class
from dfls_ros.bag.writer import BagError, BagWriter
from dfls_ros.nodes.common import make_executor
from dfls_ros.nodes.sim_clock import LEDGER_TOPIC, LOCKSTEP_QOS, READY_TOPIC, parse_ledger_cdr

__all__ = ['McapRecorder', 'main', 'parse_custom_data', 'recorded_sequence', 'sequence_digest']

PUBLISH_TIME_SOURCES = ('middleware', 'header', 'receive')
#: MCAP Metadata record holding the text of the ``parameter_files`` ({path: text}).
PARAMETER_FILES_RECORD = 'dfls_parameter_files'
_DRAIN_BATCH = 2000          # messages taken from one subscription per round
_WAIT_TIMEOUT_NS = 100_000_000
_OVERLAP_S = 1.0             # old + new subscription overlap on a QoS change


def parse_custom_data(items: list[str]) -> dict[str, str]:
    """``['KEY=VALUE', ...]`` -> dict; raises ``ValueError`` naming the bad item."""
    out = {}
    for item in items:
        if not item:
            continue
        key, sep, value = item.partition('=')
        if not sep or not key.strip():
            raise ValueError(f'custom_data item {item!r} is not KEY=VALUE')
        out[key.strip()] = value
    return out


def _package_info() -> dict[str, str]:
    info = {}
    root = Path(__file__).resolve().parents[2]
    try:
        from importlib.metadata import version
        info['dfls_ros_version'] = version('dfls_ros')
    except Exception:  # noqa: BLE001 - not installed: read package.xml
        m = None
        with contextlib.suppress(OSError):
            m = re.search(r'<version>([^<]+)</version>', (root / 'package.xml').read_text())
        if m:
            info['dfls_ros_version'] = m.group(1).strip()
    try:
        rev = subprocess.run(['git', '-C', str(root), 'rev-parse', 'HEAD'], capture_output=True,
                             text=True, timeout=5, check=True).stdout.strip()
        dirty = subprocess.run(['git', '-C', str(root), 'status', '--porcelain',
                                '--untracked-files=no'], capture_output=True, text=True,
                               timeout=5).stdout.strip()
        info['git_revision'] = rev + ('-dirty' if dirty else '')
    except (OSError, subprocess.SubprocessError):
        pass
    return info


def recorded_sequence(bag: str | Path, prefix: str = '/dfls/') -> list[tuple[str, int, bytes]]:
    """The (topic, log time ns, payload) of every message on topics starting with
    ``prefix``, sorted by log time, topic and payload (messages of one topic and tick carry
    the same log time; sorting makes the order within a tick canonical)."""
    from dfls_ros.bag.reader import BagReader

    out = [(m.topic, m.log_time_ns, bytes(m.data)) for m in BagReader(bag).messages()
           if m.topic.startswith(prefix)]
    out.sort(key=lambda m: (m[1], m[0], m[2]))
    return out


def sequence_digest(seq: list[tuple[str, int, bytes]]) -> str:
    """SHA-256 of a :func:`recorded_sequence` (equal digests = identical sequences)."""
    import hashlib

    h = hashlib.sha256()
    for topic, log, data in seq:
        h.update(topic.encode() + b'\0' + log.to_bytes(8, 'little', signed=True)
                 + len(data).to_bytes(4, 'little') + data)
    return h.hexdigest()


# ---------------------------------------------------------------------- take loop
@dataclass
class _Sub:
    handle: Any
    msg_type: Any
    qos: QoSProfile
    callback: Callable[[bytes, dict], None]
    topic: str = ''
    retire_at: float | None = None   # monotonic time at which to destroy (QoS change)


class _TakeLoop(threading.Thread):
    """Waits on raw subscriptions with an rcl wait set and drains every ready one."""

    def __init__(self, node: Node, on_round: Callable[[], None]) -> None:
        super().__init__(name='mcap_recorder_take', daemon=True)
        self._node = node
        self._context = node.context
        self._on_round = on_round
        self._lock = threading.Lock()
        self._subs: list[_Sub] = []
        self._version = 0              # bumped on every change of _subs (wait set rebuilt)
        self._halt = threading.Event()
        with self._context.handle:
            self._gc = _rclpy.GuardCondition(self._context.handle)
        self.error: BaseException | None = None

    def add(self, sub: _Sub) -> None:
        with self._lock:
            self._subs.append(sub)
            self._version += 1
        self.wake()

    def subs_for(self, topic: str) -> list[_Sub]:
        with self._lock:
            return [s for s in self._subs if s.topic == topic]

    def wake(self) -> None:
        with contextlib.suppress(Exception):
            self._gc.trigger_guard_condition()

    def stop(self) -> None:
        self._halt.set()
        self.wake()

    @staticmethod
    def _drain(sub: _Sub, limit: int) -> int:
        take, mtype, cb = sub.handle.take_message, sub.msg_type, sub.callback
        n = 0
        while n < limit:
            r = take(mtype, True)
            if r is None:
                break
            cb(r[0], r[1])
            n += 1
        return n

    def run(self) -> None:
        try:
            self._loop()
        except BaseException as exc:  # noqa: BLE001 - reported by finish()
            self.error = exc
        finally:
            with contextlib.suppress(Exception):
                self._final_drain()

    def _loop(self) -> None:
        """One wait set for as long as the subscriptions do not change: their handles (and
        the context's, the guard condition's) stay entered meanwhile, so a round is the wait,
        the re-adding of the handles (rcl_wait clears the ones not ready) and the drains; a
        change (add, retire) rebuilds it. A retired subscription's destruction waits for the
        rebuild (``destroy_when_not_in_use``)."""
        stack: contextlib.ExitStack | None = None
        version = -1
        try:
            while not self._halt.is_set():
                if not self._context.ok():
                    return
                with self._lock:
                    if self._version != version:
                        version, subs = self._version, list(self._subs)
                        if stack is not None:
                            stack.close()
                        stack = contextlib.ExitStack()
                        stack.enter_context(self._context.handle)
                        stack.enter_context(self._gc)
                        for s in subs:
                            stack.enter_context(s.handle)
                        ws = _rclpy.WaitSet(len(subs), 1, 0, 0, 0, 0, self._context.handle)
                        by_pointer = {s.handle.pointer: s for s in subs}
                        handles = [s.handle for s in subs]
                ws.clear_entities()
                for h in handles:
                    ws.add_subscription(h)
                ws.add_guard_condition(self._gc)
                ws.wait(_WAIT_TIMEOUT_NS)
                for ptr in ws.get_ready_entities('subscription'):
                    self._drain(by_pointer[ptr], _DRAIN_BATCH)
                self._on_round()
                self._retire(subs)
        finally:
            if stack is not None:
                stack.close()

    def _retire(self, subs: list[_Sub]) -> None:
        now = time.monotonic()
        for s in subs:
            if s.retire_at is not None and now >= s.retire_at and s in self._subs:
                with s.handle:
                    self._drain(s, 1 << 30)
                with self._lock:
                    self._subs.remove(s)
                    self._version += 1
                s.handle.destroy_when_not_in_use()

    def _final_drain(self) -> None:
        with self._lock:
            subs = list(self._subs)
        if not self._context.ok():
            return
        for s in subs:
            with contextlib.suppress(Exception), s.handle:
                self._drain(s, 1 << 30)

    def destroy(self) -> None:
        with self._lock:
            subs, self._subs = self._subs, []
        for s in subs:
            with contextlib.suppress(Exception):
                s.handle.destroy_when_not_in_use()
        with contextlib.suppress(Exception):
            self._gc.destroy_when_not_in_use()


# ---------------------------------------------------------------------- lockstep
_CLOCK = '/clock'
_STAMPED = (_CLOCK, READY_TOPIC, LEDGER_TOPIC)   # log time = the tick they carry
_SEEN_TICKS = 64                                  # ticks kept for dropping late repeats


def _cdr_time(data: bytes, off: int = 4) -> int:
    """builtin_interfaces/Time at byte ``off`` of little-endian CDR (``/clock``, a Header)."""
    return (int.from_bytes(data[off:off + 4], 'little', signed=True) * 1_000_000_000
            + int.from_bytes(data[off + 4:off + 8], 'little'))


class _Lockstep:
    """The recorder's side of the tick protocol (module docstring, "Lockstep"). All methods
    but :meth:`start` run in the take thread."""

    def __init__(self, rec: McapRecorder, nodes: list[str], timeout_s: float) -> None:
        self.rec = rec
        self.nodes = list(nodes)
        self.timeout_s = timeout_s
        self.ready_pub: Any = None
        self.tick = 0                 # newest tick seen (sim time is 0 before the first)
        self.ticks_seen = 0
        self.acked = -1
        self.incomplete_since: float | None = None
        self.ledger_tick = dict.fromkeys(self.nodes, -1)
        self.owner: dict[str, str] = {}                       # counted topic -> node
        self.segments: dict[str, deque] = defaultdict(deque)  # topic -> (count, tick)
        self.covered: dict[str, int] = defaultdict(int)       # topic -> announced count
        self.waived: dict[str, int] = defaultdict(int)
        self.got: dict[str, int] = defaultdict(int)           # topic -> newest seq taken
        self.received: Counter = Counter()
        self.pending: dict[str, deque] = defaultdict(deque)   # not yet covered by a ledger
        self.buffers: dict[int, list] = defaultdict(list)     # tick -> messages to write
        self.seen: dict[int, set] = {}                        # tick -> {(topic, payload)}
        self.duplicates = 0
        self.given_up_ticks = 0
        # per tick: {topic: messages the ledgers of that tick announce}; and the announced
        # counts of every tick acknowledged (a tick is complete once both are taken)
        self.announced: dict[int, dict[str, int]] = defaultdict(dict)
        self.required: dict[str, int] = {}
        self.clock_ticks: deque = deque()                     # ticks seen, not acknowledged
        self.ahead_dropped = 0

    def start(self) -> None:
        """Join the lockstep (executor thread): sim_clock waits for this publisher."""
        self.ready_pub = self.rec.create_publisher(Header, READY_TOPIC, LOCKSTEP_QOS)
        self.rec.get_logger().info(f'lockstep: subscribed to every topic of {self.nodes}; '
                                   'acknowledging ticks')

    # -- messages
    def on_message(self, st: _TopicState, data: bytes, info: dict, pub: int) -> None:
        name = st.name
        if name in _STAMPED:
            t = _cdr_time(data)
            if name == _CLOCK:
                self.ticks_seen += 1
                if t > self.tick or self.ticks_seen == 1:
                    self.tick = t
                    self.clock_ticks.append(t)
            elif name == LEDGER_TOPIC:
                try:
                    self._ledger(*parse_ledger_cdr(data))
                except (ValueError, TypeError) as exc:
                    self.rec.get_logger().warning(f'bad ledger: {exc}',
                                                  throttle_duration_sec=5.0)
            self._place(st, 0, data, pub, t)
            return
        seq = info.get('publication_sequence_number') or 0
        # counted unless known not to be: a publisher not yet discovered (no owner, or the
        # middleware's placeholder name) waits in ``pending`` for its node's ledger
        other = bool(st.owner) and st.owner not in self.ledger_tick \
            and not st.owner.startswith('_NODE_NAME_UNKNOWN')
        if name not in self.owner and other or st.publishers > 1 or not seq:
            # not counted by any ledger (or its publisher not known yet): logged at the
            # newest tick, a resend of an identical payload in that tick recorded once
            self._place(st, seq, data, pub, self.tick)
            return
        if seq <= self.got[name]:
            self.duplicates += 1                          # delivered twice (never expected)
            return
        self.got[name] = seq
        self.received[name] += 1
        tick = self._attribute(name, seq)
        if tick is None:
            self.pending[name].append((seq, st, data, pub, self.tick))
        else:
            self._place(st, seq, data, pub, tick)

    def _attribute(self, topic: str, seq: int) -> int | None:
        segs = self.segments[topic]
        while segs and segs[0][0] < seq:
            segs.popleft()
        return segs[0][1] if segs else None

    def _ledger(self, node: str, t: int, counts: dict[str, int]) -> None:
        if node not in self.ledger_tick:
            return
        self.ledger_tick[node] = max(self.ledger_tick[node], t)
        ann = self.announced[t] if t > self.acked else self.required  # (a late repeat)
        for topic, c in counts.items():
            self.owner[topic] = node
            if c > ann.get(topic, 0):
                ann[topic] = c
            if c > self.covered[topic]:
                self.segments[topic].append((c, t))
                self.covered[topic] = c
            q = self.pending.get(topic)
            while q and q[0][0] <= c:
                seq, st, data, pub, _ = q.popleft()
                self._place(st, seq, data, pub, self._attribute(topic, seq))
        for topic, q in self.pending.items():  # the node's topics its ledger does not count
            if topic not in counts and q and q[0][1].owner == node:
                while q:
                    seq, st, data, pub, tick = q.popleft()
                    self._place(st, seq, data, pub, tick)

    def _place(self, st: _TopicState, seq: int, data: bytes, pub: int, tick: int) -> None:
        seen = self.seen.get(tick)
        if seen is None:
            seen = self.seen[tick] = set()
            while len(self.seen) > _SEEN_TICKS:
                del self.seen[min(self.seen)]
        key = (st.name, data)
        if key in seen:
            self.duplicates += 1       # a retried tick sent it again
            return
        seen.add(key)
        if tick <= self.acked:         # late (after a given-up tick, or a stamped repeat)
            self._write(st, data, tick, pub, seq)
        else:
            self.buffers[tick].append((st.name, seq, st, data, pub))

    def _write(self, st: _TopicState, data: bytes, log: int, pub: int, seq: int) -> None:
        try:
            self.rec._writer.write(st.name, data, log, pub, seq)
        except BagError:
            return  # closed during shutdown
        st.count += 1

    # -- ticks
    def missing(self) -> tuple[list[str], dict[str, int]]:
        """Nodes whose ledger has not reached the tick; topics with announced messages not
        taken yet (count)."""
        nodes = [n for n, t in self.ledger_tick.items() if t < self.tick]
        got, waived = self.got, self.waived
        topics = {k: c - max(got[k], waived[k]) for k, c in self.covered.items()
                  if c > got[k] and c > waived[k]}
        return nodes, topics

    def _next_complete(self) -> int | None:
        """The oldest tick not acknowledged yet if it is complete: every ledger has reached
        it and every message the ledgers of it and of the ticks before announce is taken
        (messages of the next tick may be missing: the clock runs up to one tick ahead of
        this acknowledgement, sim_clock ``lagging``). None if it is not."""
        ticks = self.clock_ticks
        while ticks and ticks[0] <= self.acked:
            ticks.popleft()
        if not ticks or any(lt < ticks[0] for lt in self.ledger_tick.values()):
            return None
        t = ticks[0]
        self._require(t)
        got, waived = self.got, self.waived
        if any(c > got[k] and c > waived[k] for k, c in self.required.items()):
            return None
        return t

    def _require(self, t: int) -> None:
        """Fold the counts the ledgers of ticks <= t announce into ``required``."""
        req = self.required
        for k in [k for k in self.announced if k <= t]:
            for topic, c in self.announced.pop(k).items():
                if c > req.get(topic, 0):
                    req[topic] = c

    def _ack(self, t: int) -> None:
        """Write tick t and acknowledge it (once per tick, in order: the bag records the
        acknowledgements too)."""
        self.flush(t)
        self.acked = t
        h = Header()
        h.stamp.sec, h.stamp.nanosec = divmod(t, 1_000_000_000)
        h.frame_id = self.rec.get_name()
        self.ready_pub.publish(h)

    def check(self) -> None:
        """After each take round: acknowledge every complete tick, oldest first."""
        if self.ready_pub is None or self.ticks_seen == 0 or self.tick <= self.acked:
            return
        progressed = False
        while self.tick > self.acked and (t := self._next_complete()) is not None:
            self._ack(t)
            progressed = True
        if self.tick <= self.acked or progressed:  # the next tick is timed from now
            self.incomplete_since = None if self.tick <= self.acked else time.monotonic()
            return
        now = time.monotonic()
        if self.incomplete_since is None:
            self.incomplete_since = now
            return
        if now - self.incomplete_since < self.timeout_s:
            return
        nodes, topics = self.missing()
        self.given_up_ticks += 1
        self.rec.get_logger().warning(
            f'lockstep: tick {self.tick * 1e-9:.3f} s incomplete after '
            f'{self.timeout_s} s (ledgers missing from {nodes}, messages missing {topics}); '
            'acknowledging it anyway', throttle_duration_sec=2.0)
        for k in topics:
            self.waived[k] = self.covered[k]
        self.incomplete_since = None
        for t in [t for t in self.clock_ticks if self.acked < t <= self.tick]:
            self._require(t)
            self._ack(t)

    def flush(self, upto: int | None = None) -> None:
        """Write the buffered ticks (<= ``upto``; all if None), each sorted by topic and
        sequence number."""
        for tick in sorted(self.buffers):
            if upto is not None and tick > upto:
                break
            for _name, seq, st, data, pub in sorted(self.buffers.pop(tick),
                                                   key=lambda m: (m[0], m[1], m[3])):
                self._write(st, data, tick, pub, seq)

    def close(self) -> dict[str, int]:
        """Write everything still held; lost messages per topic. Messages a node published
        after its ledger of the newest tick are work for a tick the clock never reached
        (engine_sim publishes the next tick's samples once it has acknowledged one, and
        fan_sim and the controller work on them): not part of the run, dropped and counted
        (``ahead_dropped``). Messages of a node whose ledger did not reach the newest tick
        are written at the tick they were taken in, as before."""
        for topic, q in self.pending.items():   # published after the node's last ledger
            node = self.owner.get(topic)
            ahead = node is not None and self.ledger_tick.get(node, -1) >= self.tick
            while q:
                seq, st, data, pub, tick = q.popleft()
                if ahead and seq > self.covered[topic]:
                    self.ahead_dropped += 1
                    continue
                self._place(st, seq, data, pub, tick)
        self.flush()
        return {k: c - self.received[k] for k, c in self.covered.items()
                if c > self.received[k]}


# ---------------------------------------------------------------------- node
@dataclass
class _TopicState:
    name: str
    type: str
    msg_type: Any
    has_header: bool
    qos: QoSProfile
    offered: dict[bytes, dict[str, Any]] = field(default_factory=dict)   # gid -> v9 map
    seen: set | None = None          # dedupe keys while two subscriptions overlap
    seen_until: float = 0.0
    count: int = 0
    publishers: int = 0              # publishers in the graph (sequence numbers are per one)
    owner: str = ''                  # node of the only publisher
    last_seq: int = 0                # real time: newest sequence number (gap = loss)
    lost: int = 0


def _gid(info: Any) -> bytes:
    g = info.endpoint_gid
    return bytes(g) if not isinstance(g, bytes) else g


class McapRecorder(Node):
    """Record all (or selected) topics to a rosbag2 MCAP bag; see the module docstring.

    Parameters (ROS)
    ----------------
    output (str): bag directory (default ``rosbag2_YYYY_MM_DD-HH_MM_SS``).
    topics (str[]): exact topic names to record ([] and no ``regex``: all).
    regex (str): record topics matching this regular expression (``re.search``).
    exclude_regex (str), exclude_topics (str[]): never record these.
    include_hidden_topics (bool): also record hidden topics (``_``-prefixed tokens).
    max_bag_size (int, bytes), max_bag_duration (float, s): split thresholds (0: off).
    custom_data (str[]): ``KEY=VALUE`` run information (profile, controller, parameter files,
    seed ...) -> ``metadata.yaml`` ``custom_data`` and the ``dfls_run`` MCAP Metadata record
    (plus ``dfls_ros_version``, ``git_revision``, ``hostname`` added automatically).
    parameter_files (str[]): files whose text is stored in the ``dfls_parameter_files`` MCAP
    Metadata record ({path: text}) of every ``.mcap``.
    discovery_period (float, s): graph polling period.
    chunk_interval (float, s): chunk age bound (data at risk on SIGKILL).
    compression (str): ``zstd`` | ``lz4`` | ``none``.
    queue_depth (int): subscription keep-last depth (1000 buffers 1 s of a 1 kHz topic; raise it
    for topics of several kHz so a scheduling stall does not overflow it).
    publish_time_source (str): ``middleware`` | ``header`` | ``receive``.
    lockstep (bool): take part in sim_clock's lockstep (needs ``use_sim_time``; module doc).
    lockstep_nodes (str[]): the nodes whose tick ledgers are awaited (with ``lockstep``).
    lockstep_timeout (float, s): wall-clock bound on waiting for a tick's announced messages.
    """

    def __init__(self, *, node_name: str = 'mcap_recorder', **kwargs: Any) -> None:
        super().__init__(node_name, **kwargs)
        d = self.declare_parameter
        sa = ParameterDescriptor(type=ParameterType.PARAMETER_STRING_ARRAY)
        stamp = _dt.datetime.now().strftime('rosbag2_%Y_%m_%d-%H_%M_%S')
        d('output', stamp, ParameterDescriptor(description='bag directory'))
        d('topics', [''], sa)
        d('regex', '')
        d('exclude_regex', '')
        d('exclude_topics', [''], sa)
        d('include_hidden_topics', False)
        d('max_bag_size', 0, ParameterDescriptor(description='split size, bytes (0: off)'))
        d('max_bag_duration', 0.0, ParameterDescriptor(description='split span, s (0: off)'))
        d('custom_data', [''], sa)
        d('parameter_files', [''], sa)
        d('discovery_period', 0.2, ParameterDescriptor(description='graph polling period, s'))
        d('chunk_interval', 0.5, ParameterDescriptor(description='max chunk age, s'))
        d('compression', 'zstd')
        d('queue_depth', 1000)
        d('publish_time_source', 'middleware')
        d('lockstep', False)
        d('lockstep_nodes', [''], sa)
        d('lockstep_timeout', 10.0, ParameterDescriptor(description='wall s per tick'))
        p = self.get_parameter
        self._include = {self._full(t) for t in p('topics').value if t}
        self._regex = re.compile(p('regex').value) if p('regex').value else None
        self._exclude_regex = (re.compile(p('exclude_regex').value)
                               if p('exclude_regex').value else None)
        self._exclude = {self._full(t) for t in p('exclude_topics').value if t}
        self._hidden = bool(p('include_hidden_topics').value)
        self._depth = int(p('queue_depth').value)
        if self._depth < 1:
            raise ValueError(f'queue_depth must be >= 1, got {self._depth}')
        self._pt_source = str(p('publish_time_source').value)
        if self._pt_source not in PUBLISH_TIME_SOURCES:
            raise ValueError(f'publish_time_source must be one of {PUBLISH_TIME_SOURCES}, '
                             f'got {self._pt_source!r}')
        custom = parse_custom_data(list(p('custom_data').value))
        param_files: dict[str, str] = {}
        for path in p('parameter_files').value:
            if not path:
                continue
            try:
                param_files[path] = Path(path).expanduser().read_text(encoding='utf-8')
            except OSError as exc:
                self.get_logger().warning(f'parameter file {path} not stored: {exc}')
        self._sim = bool(p('use_sim_time').value)
        lockstep_nodes = [n for n in p('lockstep_nodes').value if n]
        self._lockstep: _Lockstep | None = None
        if bool(p('lockstep').value):
            if not self._sim or not lockstep_nodes:
                raise ValueError('lockstep needs use_sim_time and lockstep_nodes')
            self._lockstep = _Lockstep(self, lockstep_nodes,
                                       float(p('lockstep_timeout').value))
        run_info = {
            **_package_info(),
            'hostname': socket.gethostname(),
            'recorder': 'dfls_ros mcap_recorder',
            'use_sim_time': str(self._sim).lower(),
            'start_wall_time': _dt.datetime.now(_dt.UTC).isoformat(),
        }
        self.output = Path(str(p('output').value)).expanduser()
        self._writer = BagWriter(
            self.output,
            max_bag_size=int(p('max_bag_size').value),
            max_bag_duration=float(p('max_bag_duration').value),
            chunk_interval=float(p('chunk_interval').value),
            compression=str(p('compression').value),
            custom_data=custom,
            run_metadata=run_info,
            file_metadata={PARAMETER_FILES_RECORD: param_files} if param_files else None)
        self._topics: dict[str, _TopicState] = {}
        self._skipped: set[str] = set()
        self._state_lock = threading.Lock()
        self._finished = False
        self._take = _TakeLoop(self, self._on_round)
        if self._lockstep is not None:  # the clock and the ledgers from the start (volatile)
            for name, tname, qos in ((_CLOCK, 'rosgraph_msgs/msg/Clock',
                                      QoSProfile(depth=10,
                                                 reliability=ReliabilityPolicy.RELIABLE)),
                                     (LEDGER_TOPIC, 'diagnostic_msgs/msg/DiagnosticArray',
                                      LOCKSTEP_QOS),
                                     (READY_TOPIC, 'std_msgs/msg/Header', LOCKSTEP_QOS)):
                self._add_topic(name, [tname], [], offered=[qos])
        self._take.start()
        self.get_logger().info(
            f'recording to {self.output} ({"all topics" if self._records_all else "selected"})')
        self.discover()
        # graph discovery on the steady clock: under use_sim_time the ROS clock stands still
        # until /clock runs, and the clock is only started once the recorder has subscribed
        self._timer = self.create_timer(float(p('discovery_period').value),
                                        self.discovery_callback,
                                        clock=Clock(clock_type=ClockType.STEADY_TIME))

    # -- selection
    def _full(self, name: str) -> str:
        return name if name.startswith('/') else '/' + name

    @property
    def _records_all(self) -> bool:
        return not self._include and self._regex is None

    def wants(self, topic: str) -> bool:
        """True if ``topic`` passes the include/exclude/hidden filters."""
        if topic in self._exclude:
            return False
        if self._exclude_regex is not None and self._exclude_regex.search(topic):
            return False
        if self._records_all:
            return self._hidden or not topic_or_service_is_hidden(topic)
        return topic in self._include or bool(self._regex and self._regex.search(topic))

    # -- discovery
    def discovery_callback(self) -> None:
        """Timer: poll the graph for new topics and publisher changes."""
        self.discover()

    def discover(self) -> None:
        """Subscribe to new topics and adapt to publisher QoS changes."""
        with self._state_lock:
            if not self._finished:
                self._discover()
                if self._lockstep is not None and self._lockstep.ready_pub is None \
                        and self._lockstep_ready():
                    self._lockstep.start()

    def _lockstep_ready(self) -> bool:
        """Every lockstep node is up and every topic it publishes is subscribed, each
        subscription matched with all of the topic's publishers."""
        assert self._lockstep is not None
        nodes = dict(self.get_node_names_and_namespaces())
        for node in self._lockstep.nodes:
            if node not in nodes:
                return False
            try:
                topics = self.get_publisher_names_and_types_by_node(node, nodes[node])
            except Exception:  # noqa: BLE001 - the node went away meanwhile
                return False
            if LEDGER_TOPIC not in {t for t, _ in topics}:
                return False
            for topic, _ in topics:
                if not self.wants(topic) and topic not in _STAMPED:
                    continue
                if topic not in self._topics:
                    return False
                subs = self._take.subs_for(topic)
                if not subs or min(s.handle.get_publisher_count() for s in subs) < \
                        self.count_publishers(topic):
                    return False
        return True

    def _discover(self) -> None:
        for name, types in self.get_topic_names_and_types():
            if not self.wants(name):
                continue
            try:
                infos = self.get_publishers_info_by_topic(name)
            except Exception:  # noqa: BLE001 - graph changed under us
                continue
            if not infos:
                continue
            st = self._topics.get(name)
            if st is None:
                self._add_topic(name, types, infos)
            else:
                self._update_topic(st, infos)

    def _on_round(self) -> None:
        if self._lockstep is not None:
            self._lockstep.check()
        self._writer.flush_if_due()

    def _add_topic(self, name: str, types: list[str], infos: list[Any],
                   offered: list[QoSProfile] | None = None) -> None:
        tname = types[0]
        if len(types) > 1:
            key = f'{name}:multi'
            if key not in self._skipped:
                self._skipped.add(key)
                self.get_logger().warning(f'topic {name} has several types {types}; '
                                          f'recording {tname} only')
        infos = [i for i in infos if i.topic_type == tname]
        try:
            msg_type = get_message_class(tname, name)
            check_is_valid_msg_type(msg_type)
        except Exception as exc:  # noqa: BLE001 - BagError, or no type support
            if name not in self._skipped:
                self._skipped.add(name)
                self.get_logger().warning(f'not recording {name}: {exc}')
            return
        profiles = offered if offered is not None else [i.qos_profile for i in infos]
        offered = {_gid(i): qos_to_dict(i.qos_profile) for i in infos}
        if not infos:  # subscribed before its publishers appear (lockstep topics)
            offered = {b'': qos_to_dict(profiles[0])}
        qos = adapt_subscription_qos(profiles, self._depth)
        type_hash = str(infos[0].topic_type_hash) if infos else ''
        if not type_hash.startswith('RIHS'):
            type_hash = None
        fields = list(msg_type.get_fields_and_field_types().items())
        has_header = bool(fields) and fields[0][1] == 'std_msgs/Header'
        st = _TopicState(name=name, type=tname, msg_type=msg_type, has_header=has_header,
                         qos=qos, offered=offered)
        self._set_publishers(st, infos)
        self._writer.add_topic(name, tname, list(offered.values()), type_hash)
        self._topics[name] = st
        self._subscribe(st, qos)
        self.get_logger().info(
            f'recording {name} [{tname}] '
            f'{"reliable" if qos.reliability == ReliabilityPolicy.RELIABLE else "best_effort"}'
            f'{", transient_local" if qos.durability == DurabilityPolicy.TRANSIENT_LOCAL else ""}')

    @staticmethod
    def _set_publishers(st: _TopicState, infos: list[Any]) -> None:
        n = len({_gid(i) for i in infos})
        if n > 1 or st.publishers > 1:  # sequence numbers interleave: gaps mean nothing
            st.publishers, st.lost = max(n, st.publishers), 0
        else:
            st.publishers = n
        st.owner = infos[0].node_name if st.publishers == 1 else ''

    def _update_topic(self, st: _TopicState, infos: list[Any]) -> None:
        infos = [i for i in infos if i.topic_type == st.type]
        self._set_publishers(st, infos)
        st.offered.pop(b'', None)
        new = {_gid(i): qos_to_dict(i.qos_profile) for i in infos}
        if not set(new) - set(st.offered):
            return
        st.offered.update(new)
        profiles = [i.qos_profile for i in infos]
        if is_compatible(st.qos, profiles):
            return
        # A publisher joined whose QoS the current subscription cannot match: subscribe anew
        # with the adapted QoS, keep the old one for _OVERLAP_S, drop duplicates meanwhile.
        qos = adapt_subscription_qos(profiles, self._depth)
        self.get_logger().info(f'{st.name}: publisher QoS changed, resubscribing')
        st.seen = set()
        st.seen_until = time.monotonic() + _OVERLAP_S + 1.0
        for s in self._take.subs_for(st.name):
            s.retire_at = time.monotonic() + _OVERLAP_S
        st.qos = qos
        self._subscribe(st, qos)

    def _subscribe(self, st: _TopicState, qos: QoSProfile) -> None:
        with self.handle:
            handle = _rclpy.Subscription(self.handle, st.msg_type, st.name,
                                         qos.get_c_qos_profile())
        self._take.add(_Sub(handle=handle, msg_type=st.msg_type, qos=qos,
                            callback=self._make_callback(st), topic=st.name))

    def _make_callback(self, st: _TopicState) -> Callable[[bytes, dict], None]:
        write = self._writer.write
        clock = self.get_clock()
        sim = self._sim
        source = self._pt_source
        header = st.has_header
        name = st.name
        time_ns = time.time_ns
        from_bytes = int.from_bytes
        lockstep = self._lockstep

        def callback(data: bytes, info: dict) -> None:
            if st.seen is not None:
                if time.monotonic() > st.seen_until:
                    st.seen = None
                else:
                    key = (info.get('source_timestamp'), info.get('publication_sequence_number'))
                    if key in st.seen:
                        return
                    st.seen.add(key)
            seq = info.get('publication_sequence_number') or 0
            if lockstep is not None:
                log = lockstep.tick
            elif sim:
                log = clock.now().nanoseconds
            else:
                log = info.get('received_timestamp') or time_ns()
            if source == 'middleware':
                pub = info.get('source_timestamp') or log
            elif source == 'header' and header and len(data) >= 12 and data[1] == 1:
                pub = (from_bytes(data[4:8], 'little', signed=True) * 1_000_000_000
                       + from_bytes(data[8:12], 'little')) or log
            else:
                pub = log
            if lockstep is not None:
                lockstep.on_message(st, data, info, pub)
                return
            if seq and st.publishers == 1:  # a gap in the publisher's numbers: lost
                if st.last_seq and seq > st.last_seq + 1:
                    st.lost += seq - st.last_seq - 1
                st.last_seq = max(st.last_seq, seq)
            try:
                write(name, data, log, pub, seq)
            except BagError:
                return  # closed during shutdown
            st.count += 1

        return callback

    # -- status / shutdown
    @property
    def writer(self) -> BagWriter:
        """The bag writer (for counts; do not close it directly, use :meth:`finish`)."""
        return self._writer

    @property
    def recorded_topics(self) -> dict[str, int]:
        """Topic -> messages recorded so far."""
        return {k: v.count for k, v in self._topics.items()}

    def finish(self) -> Any:
        """Stop, drain already-delivered messages, finalise the bag; idempotent.

        Returns the final :class:`~dfls_ros.bag.metadata.BagMetadata`.
        """
        with self._state_lock:
            if self._finished:
                return self._writer.metadata
            self._finished = True
        with contextlib.suppress(Exception):
            self._timer.cancel()
        self._take.stop()
        self._take.join(timeout=10.0)
        self._report_losses()
        meta = self._writer.close()
        self._take.destroy()
        if self._take.error is not None:
            self.get_logger().error(f'take loop failed: {self._take.error!r}')
        self.get_logger().info(
            f'bag {self.output} closed: {meta.message_count} messages on '
            f'{len(meta.topics)} topics, {meta.duration_ns / 1e9:.3f} s')
        return meta

    @property
    def lost_messages(self) -> dict[str, int]:
        """Topic -> messages known lost so far (module docstring, "Losses")."""
        return {k: v.lost for k, v in self._topics.items() if v.lost}

    def _report_losses(self) -> dict[str, int]:
        """At close: count what is lost, log it, store it in custom_data."""
        ls = self._lockstep
        if ls is not None:
            with contextlib.suppress(Exception):
                for topic, n in ls.close().items():
                    if topic in self._topics:
                        self._topics[topic].lost = n
        lost = self.lost_messages
        total = sum(lost.values())
        self._writer.custom_data['recorder_lost_messages'] = str(total)
        self._writer.custom_data['recorder_lost_by_topic'] = json.dumps(lost, sort_keys=True)
        if ls is not None:
            self._writer.custom_data['recorder_lockstep'] = json.dumps(
                {'ticks_acknowledged': ls.acked, 'ticks_given_up': ls.given_up_ticks,
                 'ahead_dropped': ls.ahead_dropped,
                 'repeats_dropped': ls.duplicates})
        log = self.get_logger()
        if total:
            log.error(f'lost {total} messages: {lost}')
        else:
            log.info('no message lost' + (f' ({ls.duplicates} repeats of retried ticks '
                                          f'dropped, {ls.given_up_ticks} ticks given up)'
                                          if ls is not None else ''))
        return lost

    def destroy_node(self) -> None:
        """Finish the bag, then destroy the node."""
        self.finish()
        super().destroy_node()


def main(args: list[str] | None = None) -> None:
    """Run the recorder until SIGINT/SIGTERM (or ROS shutdown), then finalise the bag."""
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    code = 0
    stop = threading.Event()

    def on_signal(signum: int, _frame: Any) -> None:
        stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, on_signal)
    node = None
    spin = None
    executor = make_executor()
    try:
        node = McapRecorder()
        executor.add_node(node)
        spin = threading.Thread(target=_spin, args=(executor,), name='executor', daemon=True)
        spin.start()
        while not stop.wait(0.1):
            if not spin.is_alive() or not rclpy.ok():
                break
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (BagError, ValueError, re.error) as exc:
        print(f'mcap_recorder: error: {exc}', file=sys.stderr)
        code = 1
    finally:
        if node is not None:
            node.finish()
        executor.shutdown(timeout_sec=2.0)
        if spin is not None:
            spin.join(timeout=5.0)  # a still-running spin thread aborts the interpreter exit
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    if code:
        raise SystemExit(code)


def _spin(executor: Executor) -> None:
    with contextlib.suppress(ExternalShutdownException, KeyboardInterrupt):
        executor.spin()


if __name__ == '__main__':
    main()
