"""Helper process for test_bench_netns.py: the operator's console on the controller side, or
a monitor on the bench side.

Prints one line per event on stdout (``time.monotonic()`` first, comparable across network
namespaces: one kernel, one clock)::

    tel <t> <throttle_actual>                       every /dfls/engine/actuators message
    diag <t> <device_state> <commands_forwarded>    every bench_driver link status (monitor)
    state <t> ERROR|OK <mode>                       operator: the ampc_controller's /diagnostics
                                                    level changed (WARN counts as OK)
    srv <t> <name> <success> <message>              operator: result of a "call <name>" line

``--mode operator`` reads ``call arm`` / ``call disarm`` / ... lines from stdin (Trigger services
of bench_driver) and exits on stdin EOF; both modes exit on SIGINT/SIGTERM.
"""

from __future__ import annotations

import argparse
import queue
import signal
import sys
import threading
import time

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.executors import SingleThreadedExecutor
from rclpy.signals import SignalHandlerOptions
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from dfls_ros.interface import load_interface


def say(*parts: object) -> None:
    print(" ".join(str(p) for p in parts), flush=True)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--mode", choices=("operator", "monitor"), required=True)
    args = ap.parse_args()
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    node = rclpy.create_node(f"netns_{args.mode}")
    bi = load_interface()

    def on_tel(msg: JointState) -> None:
        say("tel", f"{time.monotonic():.6f}", msg.position[0])

    node.create_subscription(JointState, "/dfls/engine/actuators", on_tel,
                             bi.qos("/dfls/engine/actuators"))
    calls: queue.Queue[str] = queue.Queue()
    if args.mode == "monitor":
        def on_diag(arr: DiagnosticArray) -> None:
            for st in arr.status:
                if st.name.endswith(": link"):
                    kv = {k.key: k.value for k in st.values}
                    say("diag", f"{time.monotonic():.6f}", kv.get("device_state"),
                        kv.get("commands_forwarded"))
    else:
        state = [""]

        def on_diag(arr: DiagnosticArray) -> None:
            for st in arr.status:
                if st.name == "ampc_controller":
                    level = "ERROR" if st.level == DiagnosticStatus.ERROR else "OK"
                    if level != state[0]:
                        state[0] = level
                        mode = {k.key: k.value for k in st.values}.get("mode", "")
                        say("state", f"{time.monotonic():.6f}", level, mode)

        def read_stdin() -> None:
            for line in sys.stdin:
                if line.startswith("call "):
                    calls.put(line.split()[1])
            stop.set()

        threading.Thread(target=read_stdin, daemon=True).start()
    node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, 50)
    clients: dict[str, object] = {}
    waiting: list[str] = []  # calls whose service is not discovered yet
    pending: list[tuple[str, object, float]] = []  # (name, future, resend deadline)
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    while not stop.is_set():
        ex.spin_once(timeout_sec=0.02)
        while not calls.empty():
            waiting.append(calls.get())
        for name in list(waiting):
            cli = clients.get(name) or node.create_client(Trigger, f"/bench_driver/{name}")
            clients[name] = cli
            if cli.service_is_ready():
                waiting.remove(name)
                pending.append((name, cli.call_async(Trigger.Request()), time.monotonic() + 3))
        for item in list(pending):
            name, fut, deadline = item
            if fut.done():
                pending.remove(item)
                r = fut.result()
                say("srv", f"{time.monotonic():.6f}", name, r.success, r.message)
            elif time.monotonic() > deadline:  # response lost (DDS matching race): resend
                pending.remove(item)
                clients[name].remove_pending_request(fut)
                waiting.append(name)
    node.destroy_node()
    rclpy.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
