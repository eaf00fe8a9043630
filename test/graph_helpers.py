"""Helpers for tests of the live node graph: node processes and an in-test observer node."""

from __future__ import annotations

import sys
import threading
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import yaml
from proc_utils import start_process

from dfls_ros.paths import config_dir

NODE_MODULES = {
    "engine_sim": "dfls_ros.nodes.engine_sim",
    "fan_sim": "dfls_ros.nodes.fan_sim",
    "reference_profile": "dfls_ros.nodes.reference_profile",
    "ampc_controller": "dfls_ros.nodes.ampc_controller",
}


def params_file(tmp: Path, node: str, values: dict[str, Any]) -> Path:
    path = tmp / f"{node}_override.yaml"
    path.write_text(yaml.safe_dump({node: {"ros__parameters": values}}))
    return path


def start_node(node: str, env: dict[str, str], tmp: Path, **overrides: Any):
    """Start a graph node as its own process with config/<node>.yaml plus ``overrides``."""
    args = [sys.executable, "-m", NODE_MODULES[node], "--ros-args",
            "--params-file", str(config_dir() / f"{node}.yaml")]
    if overrides:
        args += ["--params-file", str(params_file(tmp, node, overrides))]
    return start_process(args, env=env)


class Probe:
    """An rclpy node in the test process (own context on the test's domain), spun in a thread.

    ``subscribe(topic, type, qos)`` records ``(receive_monotonic_s, msg)`` in ``self.msgs``.
    """

    def __init__(self, domain_id: int, name: str = "test_probe") -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor

        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.node = rclpy.create_node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.msgs: dict[str, list[tuple[float, Any]]] = defaultdict(list)
        self.lock = threading.Lock()
        self._stop = False
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _spin(self) -> None:
        while not self._stop and self.context.ok():
            self.executor.spin_once(timeout_sec=0.05)

    def subscribe(self, topic: str, msg_type: Any, qos: Any) -> None:
        def cb(msg: Any, t: str = topic) -> None:
            with self.lock:
                self.msgs[t].append((time.monotonic(), msg))

        self.node.create_subscription(msg_type, topic, cb, qos)

    def publisher(self, topic: str, msg_type: Any, qos: Any):
        return self.node.create_publisher(msg_type, topic, qos)

    def get(self, topic: str) -> list[tuple[float, Any]]:
        with self.lock:
            return list(self.msgs[topic])

    def close(self) -> None:
        import rclpy

        self._stop = True
        self.thread.join(timeout=5.0)
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)
