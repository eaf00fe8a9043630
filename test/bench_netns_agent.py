"""Helper process for test_bench_netns.py: a stand-in controller or a bench-side monitor.

Prints one line per event on stdout (``time.monotonic()`` first, comparable across network
namespaces: one kernel, one clock)::

    tel <t> <throttle_actual>                       every /dfls/engine/actuators message
    diag <t> <device_state> <commands_forwarded>    every bench_driver link status (monitor)
    state <t> ERROR|OK                              ctrl: telemetry older than 0.3 s / back
    srv <t> <name> <success> <message>              ctrl: result of a "call <name>" stdin line

``--mode ctrl`` also publishes ``/dfls/cmd/actuators`` at 10 Hz (``--cmd THROTTLE FUEL``) and
reads ``call arm`` / ``call disarm`` / ... lines from stdin. Exits on SIGINT/SIGTERM or stdin EOF.
"""

from __future__ import annotations

import argparse
import queue
import signal
import sys
import threading
import time

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.executors import SingleThreadedExecutor
from rclpy.signals import SignalHandlerOptions
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger

from dfls_ros.interface import load_interface

STALE_S = 0.3


def say(*parts: object) -> None:
    print(" ".join(str(p) for p in parts), flush=True)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--mode", choices=("ctrl", "monitor"), required=True)
    ap.add_argument("--cmd", type=float, nargs=2, default=(0.45, 0.003))
    args = ap.parse_args()
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    node = rclpy.create_node(f"netns_{args.mode}")
    bi = load_interface()
    last_tel = [0.0]
    state = ["OK"]

    def on_tel(msg: JointState) -> None:
        last_tel[0] = time.monotonic()
        say("tel", f"{last_tel[0]:.6f}", msg.position[0])
        if state[0] != "OK":
            state[0] = "OK"
            say("state", f"{time.monotonic():.6f}", "OK")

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

        node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, 10)
    else:
        pub = node.create_publisher(Float64MultiArray, "/dfls/cmd/actuators",
                                    bi.qos("/dfls/cmd/actuators"))
        node.create_timer(0.1, lambda: pub.publish(Float64MultiArray(data=list(args.cmd))))

        def watchdog() -> None:
            if last_tel[0] and time.monotonic() - last_tel[0] > STALE_S and state[0] != "ERROR":
                state[0] = "ERROR"
                say("state", f"{time.monotonic():.6f}", "ERROR")

        node.create_timer(0.05, watchdog)

        def read_stdin() -> None:
            for line in sys.stdin:
                if line.startswith("call "):
                    calls.put(line.split()[1])
            stop.set()

        threading.Thread(target=read_stdin, daemon=True).start()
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
