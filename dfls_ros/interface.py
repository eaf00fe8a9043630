"""The bench interface contract: ``config/bench_interface.yaml`` as code.

The only module that knows topic names, message types, fields and units. Nodes, the recorder's
analysis and a real bench driver go through :class:`BenchInterface`:

* :meth:`BenchInterface.encode` / :meth:`BenchInterface.decode`: signals (SI floats, by the
  names in the contract) <-> a message of the contract's type, using the field paths
  (``velocity[0]``, ``wrench.force.z``, ``data[1]``) of the file;
* :meth:`BenchInterface.encode_trajectory` / :meth:`BenchInterface.decode_trajectory`: the
  preview topics (``trajectory_msgs/JointTrajectory``, one point per future time);
* :meth:`BenchInterface.qos`: the QoS profile named in the contract.

Message classes are imported lazily (rosidl), so this module is usable without a ROS graph,
e.g. for reading bags.
"""

from __future__ import annotations

import importlib
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from dfls_ros.paths import config_file

__all__ = ["BenchInterface", "InterfaceError", "Signal", "Topic", "load_interface"]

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
        self.version = int(data.get("version", 0))
        self.namespace = str(data.get("namespace", "/dfls"))
        topics = {}
        for raw in data["topics"]:
            try:
                signals = tuple(Signal(str(s["name"]), str(s["field"]), str(s["unit"]),
                                       str(s.get("meaning", ""))) for s in raw["signals"])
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

    def decode(self, name: str, msg: Any) -> dict[str, float]:
        """Signals of topic ``name`` from a message (InterfaceError if a field is absent)."""
        topic = self.topic(name)
        out = {}
        for sig in topic.signals:
            obj = msg
            for field, idx in _parse_path(sig.field):
                obj = getattr(obj, field)
                if idx is not None:
                    if idx >= len(obj):
                        raise InterfaceError(f"{name}: field {sig.field} missing in message")
                    obj = obj[idx]
            out[sig.name] = float(obj)
        return out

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
