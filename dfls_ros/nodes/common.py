"""What every dfls_ros node shares: ``run_node`` (the Jazzy ``main()`` idiom), parameter
declaration with validation, and diagnostics helpers."""

from __future__ import annotations

import math
import sys
from collections.abc import Callable, Iterable, Mapping
from typing import Any

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node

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


def run_node(factory: Callable[[], Node], args: list[str] | None = None) -> int:
    """Init, build, spin until Ctrl-C/SIGTERM, destroy, shut down. Exit code 2 on bad params."""
    rclpy.init(args=args)
    node = None
    code = 0
    try:
        node = factory()
        freeze_startup_heap()
        rclpy.spin(node)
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
        rclpy.try_shutdown()
    return code
