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
``log_time``: receive time on the recorder's clock.  With ``use_sim_time`` it is the node's ROS
clock (``/clock``) when the message is taken; otherwise the middleware's reception timestamp
(system clock; falls back to ``time.time_ns()``).  ``publish_time`` (``publish_time_source``):
``middleware`` (default, as rosbag2 Jazzy) = the sender's source timestamp from the rmw message
info (system clock of the sender); ``header`` = ``header.stamp`` for types whose first field is
``std_msgs/Header``; ``receive`` = ``log_time``.  When the chosen source is missing (zero
timestamp, no header) ``log_time`` is used.  ``sequence`` = the publisher's sequence number.

Throughput
----------
The rclpy executors take one message per wait-set round (~1.3 k msg/s measured here), so the
subscriptions are *not* handed to the node's executor: a dedicated thread waits on them with an
rcl wait set and drains every ready subscription (~20 k msg/s without loss measured on
2 busy cores, benchmarks/recorder_bench.py).  Only the discovery timer,
parameters and ``/clock`` run on the executor.  The subscriptions use rclpy's implementation
module directly (``rclpy.impl.implementation_singleton``), as rclpy itself does.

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
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import rclpy
from rcl_interfaces.msg import ParameterDescriptor, ParameterType
from rclpy.clock import Clock, ClockType
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rclpy.topic_or_service_is_hidden import topic_or_service_is_hidden
from rclpy.type_support import check_is_valid_msg_type

from dfls_ros.bag.qos import adapt_subscription_qos, is_compatible, qos_to_dict
from dfls_ros.bag.reader import get_message_class
from dfls_ros.bag.writer import BagError, BagWriter

__all__ = ['McapRecorder', 'main', 'parse_custom_data']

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
        self._halt = threading.Event()
        with self._context.handle:
            self._gc = _rclpy.GuardCondition(self._context.handle)
        self.error: BaseException | None = None

    def add(self, sub: _Sub) -> None:
        with self._lock:
            self._subs.append(sub)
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
        while not self._halt.is_set():
            with self._lock:
                subs = list(self._subs)
            if not self._context.ok():
                return
            with contextlib.ExitStack() as stack:
                stack.enter_context(self._context.handle)
                stack.enter_context(self._gc)
                for s in subs:
                    stack.enter_context(s.handle)
                ws = _rclpy.WaitSet(len(subs), 1, 0, 0, 0, 0, self._context.handle)
                ws.clear_entities()
                for s in subs:
                    ws.add_subscription(s.handle)
                ws.add_guard_condition(self._gc)
                ws.wait(_WAIT_TIMEOUT_NS)
                ready = set(ws.get_ready_entities('subscription'))
                if ready:
                    for s in subs:
                        if s.handle.pointer in ready:
                            self._drain(s, _DRAIN_BATCH)
            self._on_round()
            self._retire(subs)

    def _retire(self, subs: list[_Sub]) -> None:
        now = time.monotonic()
        for s in subs:
            if s.retire_at is not None and now >= s.retire_at:
                with s.handle:
                    self._drain(s, 1 << 30)
                with self._lock:
                    self._subs.remove(s)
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
        self._take = _TakeLoop(self, self._writer.flush_if_due)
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

    def _add_topic(self, name: str, types: list[str], infos: list[Any]) -> None:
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
        offered = {_gid(i): qos_to_dict(i.qos_profile) for i in infos}
        qos = adapt_subscription_qos([i.qos_profile for i in infos], self._depth)
        type_hash = str(infos[0].topic_type_hash) if infos else ''
        if not type_hash.startswith('RIHS'):
            type_hash = None
        fields = list(msg_type.get_fields_and_field_types().items())
        has_header = bool(fields) and fields[0][1] == 'std_msgs/Header'
        st = _TopicState(name=name, type=tname, msg_type=msg_type, has_header=has_header,
                         qos=qos, offered=offered)
        self._writer.add_topic(name, tname, list(offered.values()), type_hash)
        self._topics[name] = st
        self._subscribe(st, qos)
        self.get_logger().info(
            f'recording {name} [{tname}] '
            f'{"reliable" if qos.reliability == ReliabilityPolicy.RELIABLE else "best_effort"}'
            f'{", transient_local" if qos.durability == DurabilityPolicy.TRANSIENT_LOCAL else ""}')

    def _update_topic(self, st: _TopicState, infos: list[Any]) -> None:
        infos = [i for i in infos if i.topic_type == st.type]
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

        def callback(data: bytes, info: dict) -> None:
            if st.seen is not None:
                if time.monotonic() > st.seen_until:
                    st.seen = None
                else:
                    key = (info.get('source_timestamp'), info.get('publication_sequence_number'))
                    if key in st.seen:
                        return
                    st.seen.add(key)
            if sim:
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
            try:
                write(name, data, log, pub, info.get('publication_sequence_number') or 0)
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
        meta = self._writer.close()
        self._take.destroy()
        if self._take.error is not None:
            self.get_logger().error(f'take loop failed: {self._take.error!r}')
        self.get_logger().info(
            f'bag {self.output} closed: {meta.message_count} messages on '
            f'{len(meta.topics)} topics, {meta.duration_ns / 1e9:.3f} s')
        return meta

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
    executor = SingleThreadedExecutor()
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


def _spin(executor: SingleThreadedExecutor) -> None:
    with contextlib.suppress(ExternalShutdownException, KeyboardInterrupt):
        executor.spin()


if __name__ == '__main__':
    main()
