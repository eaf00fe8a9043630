"""Live view: a Foxglove WebSocket bridge for the bench graph (started by ``dfls-bench --live``).

Entry points: :func:`main` (``python -m dfls_ros.live [--port 8765] [--host H] [--all-topics]``),
:class:`LiveBridge` (the rclpy node), :func:`build_layout` (the Foxglove layout shipped as
``config/foxglove_layout.json``; ``--write-layout PATH`` regenerates it).

What the Foxglove app sees (``foxglove-sdk`` WebSocket server, protocol ``foxglove.sdk.v1``):

* every bench-interface topic and ``/diagnostics`` under its own name, as the raw CDR the graph
  carries with its ``ros2msg`` schema, so Foxglove decodes them like any ROS 2 source (Raw
  Messages, Diagnostics panels, plots of message fields in SI units);
* ``/live<topic>`` JSON channels with the topic's contract signals (SI, by their contract names)
  plus bench units, derived at the edge: ``<name>_kgf`` (N), ``<name>_rpm`` (rad/s), ``<name>_g_s``
  (kg/s), ``<name>_kpa`` (Pa), ``<name>_pct`` (throttle fractions); a measured signal with a
  reference in the contract (``thrust`` / ``thrust_ref``) also carries the reference in force
  and the relative error ``<name>_rel_err_pct`` = 100 (y - r) / r. Preview topics give the value in
  force now (rule of :func:`dfls_ros.analysis.extract.reference_at`), the controller's prediction
  its first point (next-step prediction);
* ``/live/controller``: the controller's diagnostics entry as numbers (``solve_ms``, ``fallbacks``,
  ``level``, ``qp_status``, ``mode``).

Message times are the bridge's ROS clock at receipt (``use_sim_time`` follows ``/clock``). The
reference in force for a measurement is taken at its header stamp, or, for a message without
(or with a zero) stamp, at the latest stamp seen on the graph (measurements and previews).
Without ``--all-topics`` only the contract topics and ``/diagnostics`` are bridged; with it, any
other topic of the graph found by a 1 Hz discovery is bridged raw as well.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections import deque
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dfls_ros.analysis.extract import (
    DIAGNOSTICS_TOPIC,
    DIAGNOSTICS_TYPE,
    Preview,
    parse_controller_status,
    reference_at,
)
from dfls_ros.interface import (
    BenchInterface,
    InputGuard,
    Signal,
    Topic,
    load_interface,
    stamp_to_ns,
)
from dfls_ros.units import KGF, RPM_PER_RAD_S

__all__ = ["CONTROLLER_CHANNEL", "DEFAULT_PORT", "LIVE_PREFIX", "LiveBridge", "build_layout",
           "display_fields", "live_topic", "main"]

DEFAULT_PORT = 8765
LIVE_PREFIX = "/live"
CONTROLLER_CHANNEL = LIVE_PREFIX + "/controller"
_PREVIEWS_KEPT = 8

#: contract unit -> (field suffix, factor) for the bench-unit copy of a signal
_UNIT_DISPLAY: dict[str, tuple[str, float]] = {
    "N": ("kgf", 1.0 / KGF),
    "rad/s": ("rpm", RPM_PER_RAD_S),
    "kg/s": ("g_s", 1e3),
    "Pa": ("kpa", 1e-3),
}


def live_topic(topic: str) -> str:
    """Name of the derived JSON channel of a contract topic (``/live/dfls/fan/thrust``)."""
    return LIVE_PREFIX + topic


def _display(sig: Signal) -> tuple[str, float] | None:
    if sig.unit in _UNIT_DISPLAY:
        suffix, k = _UNIT_DISPLAY[sig.unit]
        return f"{sig.name}_{suffix}", k
    if sig.unit == "1" and sig.name.startswith("throttle"):
        return f"{sig.name}_pct", 100.0
    return None


def _ref_signal(itf: BenchInterface, sig: Signal) -> Signal | None:
    try:
        topic = itf.topic_of(f"{sig.name}_ref")
    except Exception:  # noqa: BLE001 - InterfaceError: no reference for this signal
        return None
    return next(s for s in topic.signals if s.name == f"{sig.name}_ref")


def display_fields(itf: BenchInterface, topic: Topic) -> list[str]:
    """Field names of the ``/live<topic>`` JSON channel of a contract topic."""
    fields: list[str] = []
    for sig in topic.signals:
        fields.append(sig.name)
        d = _display(sig)
        if d:
            fields.append(d[0])
        ref = None if topic.is_trajectory else _ref_signal(itf, sig)
        if ref is not None:
            fields.append(ref.name)
            dr = _display(ref)
            if dr:
                fields.append(dr[0])
            fields.append(f"{sig.name}_rel_err_pct")
    return fields


CONTROLLER_FIELDS = ("solve_ms", "cpu_ms", "fallbacks", "level", "qp_status", "mode")


def _json_schema(fields: Sequence[str], strings: Sequence[str] = ()) -> dict[str, Any]:
    props = {f: {"type": ["string"] if f in strings else ["number", "null"]} for f in fields}
    return {"type": "object", "properties": props}


def _clean(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


# ------------------------------------------------------------------------ the bridge
class LiveBridge:
    """Subscribes to the contract topics + ``/diagnostics`` and forwards them to Foxglove.

    Parameters
    ----------
    node
        The rclpy node to subscribe with.
    context
        The ``foxglove.Context`` whose sinks (the WebSocket server) get the channels.
    interface
        The bench interface contract (default ``config/bench_interface.yaml``).
    all_topics
        Also bridge (raw) every other topic found on the graph, checked once a second.
    """

    def __init__(self, node: Any, context: Any, interface: BenchInterface | None = None,
                 all_topics: bool = False) -> None:
        import foxglove

        self._fg = foxglove
        self.node = node
        self.ctx = context
        self.itf = interface or load_interface()
        self.raw_channels: dict[str, Any] = {}
        self.live_channels: dict[str, Any] = {}
        self.counts: dict[str, int] = {}
        # the contract's guarded decode: a message that is not valid signals is counted
        # (self.guard.rejects), logged at a bounded rate and not shown (its raw CDR still is)
        self.guard = InputGuard(self.itf, log=node.get_logger().warning, ordered=False)
        self._previews: dict[str, deque[Preview]] = {}
        self._graph_ns = 0
        self._subs: list[Any] = []
        for name, topic in self.itf.topics.items():
            self._bridge(name, topic.type, self.itf.qos(name), contract=topic)
            self.live_channels[name] = foxglove.Channel(
                live_topic(name), schema=_json_schema(display_fields(self.itf, topic)),
                context=context)
        self._bridge(DIAGNOSTICS_TOPIC, DIAGNOSTICS_TYPE, _any_qos(), contract=None)
        self.live_channels[DIAGNOSTICS_TOPIC] = foxglove.Channel(
            CONTROLLER_CHANNEL, schema=_json_schema(CONTROLLER_FIELDS, ("qp_status", "mode")),
            context=context)
        if all_topics:
            node.create_timer(1.0, self._discover)

    # -- subscriptions
    def _bridge(self, name: str, type_name: str, qos: Any, contract: Topic | None) -> bool:
        from dfls_ros.bag.reader import BagError, get_message_class
        from dfls_ros.bag.schema import SchemaError, message_definition

        try:
            cls = get_message_class(type_name, name)
            definition = message_definition(type_name)
        except (BagError, SchemaError) as exc:
            self.node.get_logger().warning(f"not bridging {name} ({type_name}): {exc}")
            return False
        schema = self._fg.Schema(name=type_name, encoding="ros2msg",
                                 data=definition.encode("utf-8"))
        self.raw_channels[name] = self._fg.Channel(name, message_encoding="cdr", schema=schema,
                                                   context=self.ctx)
        self.counts[name] = 0
        cb = self._callback(name, cls, contract)
        self._subs.append(self.node.create_subscription(cls, name, cb, qos, raw=True))
        return True

    def _discover(self) -> None:
        for name, types in self.node.get_topic_names_and_types():
            if name in self.raw_channels or len(types) != 1 or name.startswith("/rosout"):
                continue
            if name == "/parameter_events":
                continue
            if self._bridge(name, types[0], _any_qos(), contract=None):
                self.node.get_logger().info(f"bridging {name} ({types[0]})")

    def _now_ns(self) -> int:
        return int(self.node.get_clock().now().nanoseconds)

    def _callback(self, name: str, cls: Any, contract: Topic | None
                  ) -> Callable[[bytes], None]:
        from rclpy.serialization import deserialize_message

        def on_message(data: bytes) -> None:
            now = self._now_ns()
            self.counts[name] += 1
            self.raw_channels[name].log(bytes(data), log_time=now)
            live = self.live_channels.get(name)
            if live is None:
                return
            try:
                msg = deserialize_message(data, cls)
                values = self._derive(name, msg, contract)
            except Exception as exc:  # noqa: BLE001 - a bad message must not stop the view
                self.node.get_logger().warning(f"{name}: cannot decode: {exc}",
                                               throttle_duration_sec=5.0)
                return
            if values is not None:
                live.log(values, log_time=now)

        return on_message

    # -- derived values
    def _derive(self, name: str, msg: Any, contract: Topic | None) -> dict[str, Any] | None:
        if contract is None:  # /diagnostics
            cs = parse_controller_status(msg)
            if cs is None:
                return None
            return {"solve_ms": _clean(cs.solve_ms), "cpu_ms": _clean(cs.cpu_ms),
                    "fallbacks": cs.fallbacks if cs.fallbacks >= 0 else None,
                    "level": cs.level, "qp_status": cs.qp_status, "mode": cs.mode}
        header = getattr(msg, "header", None)
        stamp = stamp_to_ns(header.stamp) if header is not None else 0
        if stamp > 0:
            self._graph_ns = max(self._graph_ns, stamp)
        else:  # no header, or left unstamped
            stamp = self._graph_ns
        if contract.is_trajectory and contract.direction == "controller_to_observer":
            # a prediction: its first point, the controller's next-step prediction
            d = self.guard.decode(name, msg)
            if d is None:
                return None
            vals = d.values
            signals = {s.name: float(vals[0, j]) for j, s in enumerate(contract.signals)
                       if j < vals.shape[1]}
        elif contract.is_trajectory:
            d = self.guard.decode(name, msg)
            if d is None:
                return None
            st, times, vals = int(d.stamp_ns or 0), d.times, d.values
            self._graph_ns = max(self._graph_ns, st)
            q = self._previews.setdefault(name, deque(maxlen=_PREVIEWS_KEPT))
            q.append(Preview(st, times, vals))
            if not vals.size:
                return None
            row = reference_at(sorted(q, key=lambda p: p.stamp_ns), np.array([st]))[0]
            signals = {s.name: float(row[j]) for j, s in enumerate(contract.signals)
                       if j < row.size}
        else:
            d = self.guard.decode(name, msg)
            if d is None:
                return None
            signals = d.signals
        out: dict[str, Any] = {}
        for sig in contract.signals:
            if sig.name not in signals:
                continue
            v = signals[sig.name]
            out[sig.name] = _clean(v)
            d = _display(sig)
            if d:
                out[d[0]] = _clean(v * d[1])
            ref = None if contract.is_trajectory else _ref_signal(self.itf, sig)
            if ref is not None:
                r = self._reference_value(ref, stamp)
                out[ref.name] = _clean(r)
                dr = _display(ref)
                if dr:
                    out[dr[0]] = _clean(r * dr[1])
                out[f"{sig.name}_rel_err_pct"] = _clean(100.0 * (v - r) / r) if r else None
        return out

    def _reference_value(self, ref: Signal, t_ns: int) -> float:
        topic = self.itf.topic_of(ref.name)
        q = self._previews.get(topic.name)
        if not q:
            return float("nan")
        j = [s.name for s in topic.signals].index(ref.name)
        row = reference_at(sorted(q, key=lambda p: p.stamp_ns), np.array([t_ns]))[0]
        return float(row[j]) if j < row.size else float("nan")


def _any_qos() -> Any:
    """Best effort, volatile, depth 10: matches reliable and best-effort publishers alike."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                      reliability=ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.VOLATILE)


# ------------------------------------------------------------------------ layout
def _plot(title: str, series: Sequence[tuple[str, str, str | None]],
          y_label: str) -> dict[str, Any]:
    paths = []
    for value, label, style in series:
        p: dict[str, Any] = {"value": value, "enabled": True, "timestampMethod": "receiveTime",
                             "label": label}
        if style:
            p["lineStyle"] = style
        paths.append(p)
    return {"paths": paths, "showXAxisLabels": True, "showYAxisLabels": True,
            "showLegend": True, "legendDisplay": "floating", "showPlotValuesInLegend": True,
            "isSynced": True, "xAxisVal": "timestamp", "sidebarDimension": 240,
            "followingViewWidth": 60, "yAxisLabel": y_label, "foxglovePanelTitle": title}


def _split(items: Sequence[Any], direction: str) -> Any:
    """Mosaic tree of equal parts."""
    if len(items) == 1:
        return items[0]
    return {"first": items[0], "second": _split(items[1:], direction), "direction": direction,
            "splitPercentage": round(100.0 / len(items), 3)}


def build_layout(interface: BenchInterface | None = None) -> dict[str, Any]:
    """The bench engineer's Foxglove layout (app "Import from file" format): thrust vs reference
    [kgf], lambda vs reference, relative errors [%], throttle [%], fuel [g/s], QP solve time
    [ms], engine speed [rpm], torque [N.m], and the diagnostics summary."""
    itf = interface or load_interface()

    def path(signal: str, field: str | None = None) -> str:
        return f"{live_topic(itf.topic_of(signal).name)}.{field or signal}"

    def disp(signal: str) -> str:
        topic = itf.topic_of(signal)
        sig = next(s for s in topic.signals if s.name == signal)
        d = _display(sig)
        return path(signal, d[0] if d else signal)

    panels = {
        "Plot!thrust": _plot("Thrust vs reference [kgf]", [
            (disp("thrust"), "thrust (force meter)", None),
            (disp("thrust_ref"), "reference", "dashed"),
            (disp("thrust_pred"), "controller prediction (next step)", "dotted")], "kgf"),
        "Plot!lambda": _plot("Lambda vs reference [-]", [
            (disp("lambda"), "lambda (sensor)", None),
            (disp("lambda_ref"), "reference", "dashed"),
            (disp("lambda_pred"), "controller prediction (next step)", "dotted")],
            "lambda [-]"),
        "Plot!errors": _plot("Relative tracking error [%]", [
            (path("thrust", "thrust_rel_err_pct"), "thrust", None),
            (path("lambda", "lambda_rel_err_pct"), "lambda", None)], "%"),
        "Plot!throttle": _plot("Throttle TPS [%]", [
            (disp("throttle_cmd"), "command", None),
            (disp("throttle_actual"), "measured", "dashed")], "%"),
        "Plot!fuel": _plot("Fuel flow [g/s]", [
            (disp("fuel_flow_cmd"), "command", None),
            (disp("fuel_flow_actual"), "measured", "dashed")], "g/s"),
        "Plot!solve": _plot("QP solve time [ms]", [
            (f"{CONTROLLER_CHANNEL}.solve_ms", "solve time", None)], "ms"),
        "Plot!speed": _plot("Engine speed [rpm]", [
            (disp("engine_speed"), "engine speed", None)], "rpm"),
        "Plot!torque": _plot("Engine torque [N.m]", [
            (disp("engine_torque"), "engine torque", None)], "N.m"),
        "DiagnosticSummary!diag": {"minLevel": 0, "pinnedIds": [], "hardwareIdFilter": "",
                                   "topicToRender": DIAGNOSTICS_TOPIC, "sortByLevel": True},
    }
    columns = [
        _split(["Plot!thrust", "Plot!lambda", "Plot!errors"], "column"),
        _split(["Plot!throttle", "Plot!fuel", "Plot!solve"], "column"),
        _split(["Plot!speed", "Plot!torque", "DiagnosticSummary!diag"], "column"),
    ]
    return {"configById": panels, "globalVariables": {}, "userNodes": {},
            "playbackConfig": {"speed": 1}, "layout": _split(columns, "row")}


def layout_json(interface: BenchInterface | None = None) -> str:
    """:func:`build_layout` as the text of ``config/foxglove_layout.json``."""
    return json.dumps(build_layout(interface), indent=2) + "\n"


# ------------------------------------------------------------------------ main
def main(argv: list[str] | None = None) -> int:
    """``python -m dfls_ros.live``: start the WebSocket server and bridge until Ctrl-C."""
    raw = list(sys.argv[1:] if argv is None else argv)
    try:
        from rclpy.utilities import remove_ros_args

        own = remove_ros_args(["live", *raw])[1:]
    except ImportError:
        own = raw
    ap = argparse.ArgumentParser(prog="python -m dfls_ros.live",
                                 description="Foxglove WebSocket bridge for the bench graph.")
    ap.add_argument("--port", type=int, default=DEFAULT_PORT,
                    help=f"WebSocket port (default {DEFAULT_PORT}; 0 = any free port)")
    ap.add_argument("--host", default="127.0.0.1",
                    help="address to listen on (default 127.0.0.1; 0.0.0.0 for other machines)")
    ap.add_argument("--all-topics", action="store_true",
                    help="also bridge every other topic of the graph (raw)")
    ap.add_argument("--write-layout", metavar="PATH", default=None,
                    help="write the Foxglove layout JSON to PATH and exit")
    a = ap.parse_args(own)
    if a.write_layout:
        Path(a.write_layout).write_text(layout_json(), encoding="utf-8")
        return 0
    try:
        import foxglove
    except ImportError:
        print("dfls_ros.live: error: the 'foxglove-sdk' package is not installed "
              "(pip install foxglove-sdk)", file=sys.stderr)
        return 2
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.node import Node

    ctx = foxglove.Context()
    try:
        server = foxglove.start_server(name="dfls_ros", host=a.host, port=a.port, context=ctx)
    except RuntimeError as exc:
        print(f"dfls_ros.live: error: cannot listen on {a.host}:{a.port}: {exc}",
              file=sys.stderr)
        return 2
    rclpy.init(args=["live", *raw])
    node = None
    try:
        node = Node("foxglove_live")
        LiveBridge(node, ctx, all_topics=a.all_topics)
        host = "127.0.0.1" if a.host in ("0.0.0.0", "") else a.host
        print(f"foxglove bridge: ws://{host}:{server.port} (foxglove-sdk "
              f"{_sdk_version()}); in the Foxglove app open a 'Foxglove WebSocket' connection "
              "and import config/foxglove_layout.json", flush=True)
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        server.stop()
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


def _sdk_version() -> str:
    try:
        from importlib.metadata import version

        return version("foxglove-sdk")
    except Exception:  # noqa: BLE001
        return "?"


if __name__ == "__main__":
    raise SystemExit(main())
