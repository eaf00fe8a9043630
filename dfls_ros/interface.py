"""The bench interface contract: ``config/bench_interface.yaml`` as code.

The only module that knows topic names, message types, fields and units. Nodes, the recorder's
analysis and a real bench driver go through :class:`BenchInterface`:

* :meth:`BenchInterface.encode`: signals (SI floats, by the names in the contract) -> a
  message of the contract's type, using the field paths (``velocity[0]``, ``wrench.force.z``,
  ``data[1]``) of the file; the way back is only the guarded decode below;
* :meth:`BenchInterface.encode_trajectory` / :meth:`BenchInterface.decode_trajectory`: the
  preview topics (``trajectory_msgs/JointTrajectory``, one point per future time);
* :meth:`BenchInterface.decode_checked`: the guarded decode every subscriber uses (a
  :class:`Decoded` or a :class:`Rejection` with its reason, never an exception), with
  :class:`InputGuard` (per-topic stamp order, :class:`RejectCounter`: counts per topic and
  reason, log lines at a bounded rate) around it;
* :meth:`BenchInterface.qos`: the QoS profile named in the contract.

Message classes are imported lazily (rosidl), so this module is usable without a ROS graph,
e.g. for reading bags.
"""

from __future__ import annotations

import importlib
import json
import math
import re
import struct
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from dataclasses import field as dc_field
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from dfls_ros.cdr import CdrWriter
from dfls_ros.paths import config_file

__all__ = ["BenchInterface", "Decoded", "InputGuard", "InterfaceError", "RejectCounter",
           "Rejection", "Signal", "Topic", "load_interface"]

_FIELD = re.compile(r"^([a-z_]+)(?:\[(\d+)\])?$")
_KNOWN_QOS = ("sensor", "command", "latched")
_DIRECTIONS = ("bench_to_controller", "controller_to_bench", "reference_to_controller",
               "controller_to_observer")


class InterfaceError(ValueError):
    """The contract file is malformed, or a message does not follow it."""


@dataclass(frozen=True)
class Signal:
    name: str
    field: str
    unit: str
    meaning: str
    #: the quantity's physical (measuring) range [lo, hi] from the contract's ``range``; a
    #: value outside is not a reading (None: no range in the contract)
    range: tuple[float, float] | None = None


#: why :meth:`BenchInterface.decode_checked` rejected a message
REJECT_REASONS = ("malformed", "missing_field", "bad_length", "wrong_names", "empty",
                  "nonfinite", "out_of_range", "stale", "future", "out_of_order")


@dataclass(frozen=True)
class Rejection:
    """A message that does not decode to valid signals: ``reason`` is one of
    :data:`REJECT_REASONS`, ``detail`` says what exactly."""

    topic: str
    reason: str
    detail: str


@dataclass(frozen=True)
class Decoded:
    """The valid signals of one message. ``stamp_ns``: its header stamp (None without a
    header). Plain topics fill ``signals``; preview topics ``times`` (absolute, ns) and
    ``values`` (one row per point, one column per joint)."""

    topic: str
    stamp_ns: int | None
    signals: dict[str, float] = dc_field(default_factory=dict)
    times: np.ndarray | None = None
    values: np.ndarray | None = None


@dataclass(frozen=True)
class Topic:
    name: str
    type: str              # pkg/msg/Type
    direction: str
    rate_hz: float
    qos: str               # sensor | command | latched
    signals: tuple[Signal, ...]
    frame_id: str = ""
    joint_names: tuple[str, ...] = ()

    @property
    def is_trajectory(self) -> bool:
        return self.type == "trajectory_msgs/msg/JointTrajectory"


def _range(raw: Any) -> tuple[float, float] | None:
    if raw is None:
        return None
    lo, hi = (float(v) for v in raw)
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise ValueError(f"range {raw!r} must be two finite numbers lo < hi")
    return lo, hi




@cache
def _parse_path(path: str) -> list[tuple[str, int | None]]:
    parts = []
    for token in path.split("."):
        m = _FIELD.match(token)
        if m is None:
            raise InterfaceError(f"bad field path '{path}'")
        parts.append((m.group(1), None if m.group(2) is None else int(m.group(2))))
    return parts


@cache
def message_class(type_name: str) -> Any:
    """The rosidl Python class of ``pkg/msg/Type`` (e.g. ``sensor_msgs/msg/JointState``)."""
    try:
        pkg, kind, name = type_name.split("/")
        return getattr(importlib.import_module(f"{pkg}.{kind}"), name)
    except (ValueError, ImportError, AttributeError):
        raise InterfaceError(f"message type '{type_name}' is not installed") from None


class BenchInterface:
    """The parsed contract. Use :func:`load_interface`."""

    def __init__(self, data: Mapping[str, Any], source: str) -> None:
        self.source = source
        if not isinstance(data, Mapping) or "topics" not in data:
            raise InterfaceError(f"{source}: expected a mapping with 'topics'")
        try:
            self.version = int(data.get("version", 0))
        except (TypeError, ValueError, OverflowError):
            raise InterfaceError(f"{source}: version must be an integer, got "
                                 f"{data.get('version')!r}") from None
        self.namespace = str(data.get("namespace", "/dfls"))
        if not isinstance(data["topics"], list):
            raise InterfaceError(f"{source}: topics must be a list of topic entries, got "
                                 f"{data['topics']!r}")
        #: the optional ``bench_semantics`` mapping (what a bench does with commands: limits,
        #: idle, watchdog, arming names); its consumer, dfls_ros.conformance, validates it
        semantics = data.get("bench_semantics") or {}
        if not isinstance(semantics, Mapping):
            raise InterfaceError(f"{source}: bench_semantics must be a mapping")
        self.semantics: dict[str, Any] = dict(semantics)
        topics = {}
        for raw in data["topics"]:
            try:
                signals = tuple(Signal(str(s["name"]), str(s["field"]), str(s["unit"]),
                                       str(s.get("meaning", "")), _range(s.get("range")))
                                for s in raw["signals"])
                topic = Topic(str(raw["name"]), str(raw["type"]), str(raw["direction"]),
                              float(raw["rate_hz"]), str(raw["qos"]), signals,
                              str(raw.get("frame_id", "")),
                              tuple(str(j) for j in raw.get("joint_names", ())))
            except (KeyError, TypeError, ValueError) as exc:
                raise InterfaceError(
                    f"{source}: topic entry {raw!r} is incomplete: {exc}") from None
            if topic.qos not in _KNOWN_QOS:
                raise InterfaceError(f"{source}: {topic.name}: unknown qos '{topic.qos}'")
            if topic.direction not in _DIRECTIONS:
                raise InterfaceError(f"{source}: {topic.name}: bad direction '{topic.direction}'")
            if not topic.name.startswith(self.namespace + "/"):
                raise InterfaceError(f"{source}: {topic.name} is not under {self.namespace}")
            if not topic.is_trajectory:
                for s in signals:
                    _parse_path(s.field)
            topics[topic.name] = topic
        self.topics: dict[str, Topic] = topics
        self._by_signal = {s.name: t for t in topics.values() for s in t.signals}

    # -- lookup --------------------------------------------------------------------------
    def topic(self, name: str) -> Topic:
        try:
            return self.topics[name]
        except KeyError:
            raise InterfaceError(f"topic {name} is not in the bench interface contract") from None

    def topic_of(self, signal: str) -> Topic:
        """The topic that carries a signal (``engine_speed`` -> ``/dfls/engine/shaft``)."""
        try:
            return self._by_signal[signal]
        except KeyError:
            raise InterfaceError(f"signal '{signal}' is not in the contract") from None

    def by_direction(self, direction: str) -> list[Topic]:
        return [t for t in self.topics.values() if t.direction == direction]

    def qos(self, name: str, lockstep: bool = False) -> Any:
        """rclpy QoSProfile for a topic (sensor: best effort; command; latched).

        ``lockstep``: sim-time runs make the sensor streams reliable (depth 200) on both ends,
        so no sample of a repeatable run can be dropped. A reliable publisher still serves
        best-effort subscribers, so a recorder or viewer with the contract's QoS keeps working.
        """
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

        kind = self.topic(name).qos
        if kind == "sensor":
            return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=200 if lockstep else 5,
                              reliability=ReliabilityPolicy.RELIABLE if lockstep
                              else ReliabilityPolicy.BEST_EFFORT,
                              durability=DurabilityPolicy.VOLATILE)
        if kind == "command":
            return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                              reliability=ReliabilityPolicy.RELIABLE,
                              durability=DurabilityPolicy.VOLATILE)
        return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                          reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.TRANSIENT_LOCAL)

    def msg_type(self, name: str) -> Any:
        return message_class(self.topic(name).type)

    # -- signals <-> messages --------------------------------------------------------------
    def encode(self, name: str, values: Mapping[str, float], stamp_ns: int | None = None) -> Any:
        """Message for topic ``name`` carrying ``values`` (every signal of the topic, SI)."""
        topic = self.topic(name)
        if topic.is_trajectory:
            raise InterfaceError(f"{name} is a trajectory topic: use encode_trajectory")
        msg = message_class(topic.type)()
        if hasattr(msg, "header"):
            if stamp_ns is not None:
                _set_stamp(msg.header.stamp, stamp_ns)
            msg.header.frame_id = topic.frame_id
        if hasattr(msg, "name") and topic.joint_names:
            msg.name = list(topic.joint_names)
        elif hasattr(msg, "name") and topic.frame_id:
            msg.name = [topic.frame_id]
        arrays: dict[str, list[float]] = {}
        width = max(1, len(topic.joint_names))
        for sig in topic.signals:
            if sig.name not in values:
                raise InterfaceError(f"{name}: missing signal '{sig.name}'")
            value = float(values[sig.name])
            parts = _parse_path(sig.field)
            if len(parts) == 1 and parts[0][1] is not None:  # array field, e.g. velocity[1]
                field, idx = parts[0]
                arr = arrays.setdefault(field, [0.0] * max(width, idx + 1))
                if idx >= len(arr):
                    arr.extend([0.0] * (idx + 1 - len(arr)))
                arr[idx] = value
            else:
                obj = msg
                for field, _ in parts[:-1]:
                    obj = getattr(obj, field)
                setattr(obj, parts[-1][0], value)
        for field, arr in arrays.items():
            setattr(msg, field, arr)
        return msg

    def decode_checked(self, name: str, msg: Any, now_ns: int | None = None,
                       newest_ns: int | None = None, max_age_ns: int | None = None,
                       max_future_ns: int | None = None) -> Decoded | Rejection:
        """The guarded decode: the message's signals if it follows the contract, else a
        :class:`Rejection` naming why. Never raises for a bad message (only for a topic that
        is not in the contract).

        Checks: every field present, arrays of the contract's length (JointState: one entry
        per joint name), the names (JointState ``name``, JointTrajectory ``joint_names``),
        every value finite and inside the signal's ``range``, previews non-empty with
        increasing times. Stamps, where the message has a header: older than ``newest_ns``
        (the newest stamp accepted on this topic) -> ``out_of_order``; with ``now_ns``, older
        than ``max_age_ns`` -> ``stale``, later than ``now + max_future_ns`` -> ``future``.
        """
        topic = self.topic(name)
        try:
            if topic.is_trajectory:
                out = self._check_trajectory(topic, msg)
            else:
                out = self._check_plain(topic, msg)
        except (AttributeError, TypeError, ValueError, IndexError, OverflowError) as exc:
            return Rejection(name, "malformed", f"{type(exc).__name__}: {exc}")
        if isinstance(out, Rejection) or out.stamp_ns is None:
            return out
        stamp = out.stamp_ns
        if newest_ns is not None and stamp < newest_ns:
            return Rejection(name, "out_of_order", f"stamp {stamp} ns is older than the "
                             f"newest accepted, {newest_ns} ns")
        if now_ns is not None:
            if max_age_ns is not None and now_ns - stamp > max_age_ns:
                return Rejection(name, "stale", f"stamp {(now_ns - stamp) * 1e-9:.3f} s old")
            if max_future_ns is not None and stamp - now_ns > max_future_ns:
                return Rejection(name, "future",
                                 f"stamp {(stamp - now_ns) * 1e-9:.3f} s in the future")
        return out

    def _expected_names(self, topic: Topic) -> list[str]:
        if topic.joint_names:
            return list(topic.joint_names)
        return [topic.frame_id] if topic.frame_id else []

    def _check_plain(self, topic: Topic, msg: Any) -> Decoded | Rejection:
        name = topic.name
        if hasattr(msg, "name") and not isinstance(msg.name, str):
            got = list(msg.name)
            want = self._expected_names(topic)
            if got != want:
                return Rejection(name, "wrong_names", f"name {got[:4]!r} != {want!r}")
            width = len(want)
        else:
            width = 0
        arrays = _array_widths(topic)
        values: dict[str, float] = {}
        for sig in topic.signals:
            obj = msg
            for fname, idx in _parse_path(sig.field):
                obj = getattr(obj, fname)
                if idx is not None:
                    n = len(obj)
                    want_n = max(width, arrays[fname])
                    if n <= idx:
                        return Rejection(name, "missing_field" if n == 0 else "bad_length",
                                         f"{sig.field} missing ({fname} has {n} entries)")
                    if n != want_n:
                        return Rejection(name, "bad_length",
                                         f"{fname} has {n} entries, expected {want_n}")
                    obj = obj[idx]
            v = float(obj)
            bad = _bad_value(sig, v)
            if bad is not None:
                return Rejection(name, bad, f"{sig.name}={v!r}" + (
                    f" outside {sig.range[0]:g}..{sig.range[1]:g}" if bad == "out_of_range"
                    else ""))
            values[sig.name] = v
        stamp = stamp_to_ns(msg.header.stamp) if hasattr(msg, "header") else None
        return Decoded(name, stamp, values)

    def _check_trajectory(self, topic: Topic, msg: Any) -> Decoded | Rejection:
        name = topic.name
        got = list(msg.joint_names)
        if got != list(topic.joint_names):
            return Rejection(name, "wrong_names",
                             f"joint_names {got[:4]!r} != {list(topic.joint_names)!r}")
        if len(msg.points) == 0:
            return Rejection(name, "empty", "no points")
        joints = len(topic.joint_names)
        for k, p in enumerate(msg.points):
            if len(p.positions) != joints:
                return Rejection(name, "bad_length", f"point {k} has {len(p.positions)} "
                                 f"positions, expected {joints}")
        stamp, times, values = self.decode_trajectory(name, msg)
        if np.any(np.diff(times) <= 0):
            return Rejection(name, "malformed", "point times do not increase")
        for j, sig in enumerate(topic.signals[:joints]):
            col = values[:, j]
            if not np.all(np.isfinite(col)):
                return Rejection(name, "nonfinite", f"{sig.name} not finite")
            if sig.range is not None and not np.all((col >= sig.range[0])
                                                    & (col <= sig.range[1])):
                return Rejection(name, "out_of_range", f"{sig.name} outside "
                                 f"{sig.range[0]:g}..{sig.range[1]:g}")
        return Decoded(name, stamp, {}, times, values)

    def encode_trajectory(self, name: str, stamp_ns: int, offsets_ns: Sequence[int],
                          values: np.ndarray) -> Any:
        """JointTrajectory for a preview topic: ``values[k]`` (one column per joint name) at
        ``stamp + offsets_ns[k]``."""
        topic = self.topic(name)
        cls = message_class(topic.type)
        point_cls = message_class("trajectory_msgs/msg/JointTrajectoryPoint")
        msg = cls()
        _set_stamp(msg.header.stamp, stamp_ns)
        msg.joint_names = list(topic.joint_names)
        values = np.asarray(values, dtype=float)
        points = []
        for off, row in zip(offsets_ns, values, strict=True):
            pt = point_cls()
            pt.positions = [float(v) for v in row]
            pt.time_from_start.sec, pt.time_from_start.nanosec = divmod(int(off), 1_000_000_000)
            points.append(pt)
        msg.points = points
        return msg

    def encode_trajectory_cdr(self, name: str, stamp_ns: int, offsets_ns: Sequence[int],
                              values: np.ndarray) -> bytes:
        """:meth:`encode_trajectory` as its serialized form (little-endian CDR, zero padding:
        the bytes the middleware delivers for that message), for ``Publisher.publish``, which
        sends bytes as they are. Building and converting a 21-point preview message costs
        ~0.6 ms in rclpy, these bytes ~0.05 ms (the message is the same: test_graph_budget)."""
        topic = self.topic(name)
        values = np.asarray(values, dtype=float)
        if values.ndim != 2 or values.shape[0] != len(offsets_ns):
            raise InterfaceError(f"{name}: values must be (len(offsets_ns), joints)")
        w = CdrWriter()
        w.time_ns(stamp_ns)
        w.string("")  # header.frame_id (encode_trajectory leaves it empty)
        w.u32(len(topic.joint_names))
        for jn in topic.joint_names:
            w.string(jn)
        w.u32(len(offsets_ns))
        width = values.shape[1]
        doubles = struct.Struct(f"<{width}d")
        for off, row in zip(offsets_ns, values.tolist(), strict=True):
            w.u32(width)
            if width:
                w.raw(doubles.pack(*row), align=8)
            for _ in range(3):  # velocities, accelerations, effort: empty sequences
                w.u32(0)
            w.time_ns(off)  # time_from_start
        return w.bytes()

    def decode_trajectory(self, name: str, msg: Any) -> tuple[int, np.ndarray, np.ndarray]:
        """(stamp_ns, absolute times [ns] (int64), values (n, joints)) of a preview message."""
        topic = self.topic(name)
        if list(msg.joint_names) != list(topic.joint_names):
            raise InterfaceError(f"{name}: joint_names {list(msg.joint_names)} != "
                                 f"{list(topic.joint_names)}")
        stamp = stamp_to_ns(msg.header.stamp)
        times = np.array([stamp + p.time_from_start.sec * 1_000_000_000
                          + p.time_from_start.nanosec for p in msg.points], dtype=np.int64)
        values = np.array([list(p.positions) for p in msg.points], dtype=float)
        if values.size and values.shape[1] != len(topic.joint_names):
            raise InterfaceError(f"{name}: points must have {len(topic.joint_names)} positions")
        return stamp, times, values.reshape(len(msg.points), len(topic.joint_names))


@cache
def _array_widths_of(fields: tuple[str, ...]) -> dict[str, int]:
    widths: dict[str, int] = {}
    for f in fields:
        parts = _parse_path(f)
        if len(parts) == 1 and parts[0][1] is not None:
            widths[parts[0][0]] = max(widths.get(parts[0][0], 0), parts[0][1] + 1)
    return widths


def _array_widths(topic: Topic) -> dict[str, int]:
    """Array field -> the length the contract gives it (highest index + 1)."""
    return _array_widths_of(tuple(s.field for s in topic.signals))


def _bad_value(sig: Signal, v: float) -> str | None:
    if not math.isfinite(v):
        return "nonfinite"
    if sig.range is not None and not (sig.range[0] <= v <= sig.range[1]):
        return "out_of_range"
    return None


class RejectCounter:
    """Counts rejected messages per topic and reason; logs them at a bounded rate (one line
    per topic per ``interval_s`` at most, saying how many were rejected since the last one).

    ``log``: a callable taking one string (e.g. an rclpy logger's ``warning``).
    """

    def __init__(self, log: Callable[[str], Any] | None = None, interval_s: float = 5.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.log = log
        self.interval_s = float(interval_s)
        self.clock = clock
        self.total = 0
        self.by_topic: dict[str, dict[str, int]] = {}
        self._last_log: dict[str, float] = {}
        self._unlogged: dict[str, int] = {}

    def add(self, rej: Rejection) -> None:
        self.total += 1
        reasons = self.by_topic.setdefault(rej.topic, {})
        reasons[rej.reason] = reasons.get(rej.reason, 0) + 1
        self._unlogged[rej.topic] = self._unlogged.get(rej.topic, 0) + 1
        if self.log is None:
            return
        now = self.clock()
        last = self._last_log.get(rej.topic)
        if last is not None and now - last < self.interval_s:
            return
        n = self._unlogged.pop(rej.topic)
        self._last_log[rej.topic] = now
        more = f" ({n - 1} more since the last report)" if n > 1 else ""
        try:
            self.log(f"rejected a message on {rej.topic}: {rej.reason}: {rej.detail}{more}")
        except Exception:  # noqa: BLE001 - logging must not take the subscriber down
            pass

    def count(self, topic: str | None = None, reason: str | None = None) -> int:
        """Rejections so far (of one topic and/or one reason)."""
        return sum(n for t, rs in self.by_topic.items() if topic in (None, t)
                   for r, n in rs.items() if reason in (None, r))

    def as_dict(self) -> dict[str, Any]:
        return {"total": self.total,
                "by_topic": {t: dict(sorted(r.items())) for t, r in sorted(self.by_topic.items())}}

    def diagnostics(self) -> dict[str, Any]:
        """Key/values for a node's /diagnostics: ``rejected_messages`` (total) and
        ``rejections`` (strict JSON: {topic: {reason: count}})."""
        return {"rejected_messages": self.total,
                "rejections": json.dumps(self.as_dict()["by_topic"], separators=(",", ":"))}


class InputGuard:
    """One subscriber's guarded input path: :meth:`BenchInterface.decode_checked` with the
    newest accepted stamp per topic (``ordered``), stamp sanity against ``clock_ns`` (None:
    no age/future check, e.g. sim time or bags) and a :class:`RejectCounter`.

    ``decode(topic, msg)`` returns the :class:`Decoded` message, or None if it was rejected
    (counted and logged; the caller drops it). Never raises for a bad message.
    """

    def __init__(self, bi: BenchInterface, log: Callable[[str], Any] | None = None,
                 clock_ns: Callable[[], int] | None = None, max_age_s: float = 1.0,
                 max_future_s: float = 0.1, ordered: bool = True,
                 log_interval_s: float = 5.0) -> None:
        self.bi = bi
        self.clock_ns = clock_ns
        self.max_age_ns = int(max_age_s * 1e9)
        self.max_future_ns = int(max_future_s * 1e9)
        self.ordered = ordered
        self.newest: dict[str, int] = {}
        self.rejects = RejectCounter(log, log_interval_s)

    def decode(self, name: str, msg: Any) -> Decoded | None:
        now = self.clock_ns() if self.clock_ns is not None else None
        out = self.bi.decode_checked(name, msg, now_ns=now,
                                     newest_ns=self.newest.get(name) if self.ordered else None,
                                     max_age_ns=self.max_age_ns, max_future_ns=self.max_future_ns)
        if isinstance(out, Rejection):
            self.rejects.add(out)
            return None
        if out.stamp_ns is not None and out.stamp_ns > self.newest.get(name, -1 << 62):
            self.newest[name] = out.stamp_ns
        return out

    def reject(self, topic: str, reason: str, detail: str) -> None:
        """Count a message the caller found bad itself (e.g. on a topic outside the contract)."""
        self.rejects.add(Rejection(topic, reason, detail))


def stamp_to_ns(stamp: Any) -> int:
    """builtin_interfaces/Time -> integer nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _set_stamp(stamp: Any, ns: int) -> None:
    stamp.sec, stamp.nanosec = divmod(int(ns), 1_000_000_000)


def all_finite(values: Mapping[str, float]) -> bool:
    return all(math.isfinite(v) for v in values.values())


def load_interface(path: str | Path | None = None) -> BenchInterface:
    """Parse ``config/bench_interface.yaml`` (or another contract file)."""
    p = Path(path) if path is not None else config_file("bench_interface.yaml")
    try:
        data = yaml.safe_load(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InterfaceError(f"bench interface file not found: {p}") from None
    except yaml.YAMLError as exc:
        raise InterfaceError(f"bench interface file {p} is not valid YAML: {exc}") from None
    return BenchInterface(data, str(p))
