"""A bench side with deliberate contract violations, for test/test_conformance.py.

One rclpy process that plays a bench like ``engine_sim`` + ``fan_sim`` do: a small
first-order engine and fan (:class:`ToyPlant`: the real plant's idle operating point and
signs, none of its start-up cost) stepped at 20 Hz on the wall clock, messages built by
:meth:`BenchInterface.encode`, commands through the guarded decode, clamped to the contract's
limits, a 0.5 s command watchdog; except for what ``--break`` names (comma-separated)::

    wrong_type   /dfls/engine/manifold_pressure published as std_msgs/msg/Float64
    unit_scale   engine_speed in rpm instead of rad/s
    stale        /dfls/engine/lambda stamped 0.6 s in the past
    nan_field    thrust (wrench.force.z) NaN in every message
    half_rate    /dfls/engine/actuators at 10 Hz instead of 20
    no_watchdog  the last command stays applied when commands stop
    no_clamp     commands outside the actuator limits are applied (and reported) as sent

``--reject-limits`` (not a break: the contract's alternative to clamping): a command outside
the limits is not applied but rejected and counted in ``/diagnostics``.

``--break none``: a bench that follows the contract. Prints ``broken_bench ready`` once
serving, ``first command`` at the first valid command, ``watchdog: idle`` each time the
watchdog trips; exits 0 on SIGINT/SIGTERM.
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
import threading
import time

BREAKS = ("wrong_type", "unit_scale", "stale", "nan_field", "half_rate", "no_watchdog",
          "no_clamp")
RATE_HZ = 20.0
TIMEOUT_S = 0.5
STALE_NS = 600_000_000
LIMITS = ((5.0, 90.0), (0.0011, 0.0055))  # TPS %, fuel kg/s (bench_semantics.limits)
IDLE = (5.0, 0.0011)


class ToyPlant:
    """First-order engine + fan: speed follows the fuel (tau 0.5 s), thrust goes with the
    square of the speed, lambda is the throttle's air over the fuel's (tau 0.1 s). At idle
    it reads what the real plant does (154 rad/s, 77 N, lambda 0.79, 87 kPa)."""

    def __init__(self) -> None:
        self.speed, self.lam = 153.5, 0.79

    def step(self, tps: float, fuel: float, dt: float) -> dict[str, float]:
        speed_ss = 60.0 + 85000.0 * fuel
        air = 0.01277 * (1.0 + 0.08 * (tps - 5.0))
        lam_ss = air / (14.7 * fuel)
        self.speed += (speed_ss - self.speed) * min(1.0, dt / 0.5)
        self.lam += (lam_ss - self.lam) * min(1.0, dt / 0.1)
        return {"engine_speed": self.speed, "engine_torque": 3.0 + 0.05 * (self.speed - 154.0),
                "lambda": self.lam, "thrust": 77.0 * (self.speed / 154.0) ** 2,
                "manifold_pressure": 87000.0 + 300.0 * (tps - 5.0)}


def clamp(u: tuple[float, float]) -> tuple[tuple[float, float], bool]:
    c = tuple(min(max(v, lo), hi) for v, (lo, hi) in zip(u, LIMITS, strict=True))
    return (c[0], c[1]), c != tuple(u)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--break", dest="breaks", default="none",
                    help=f"comma-separated: {', '.join(BREAKS)} (or none)")
    ap.add_argument("--reject-limits", action="store_true",
                    help="reject (count) out-of-limit commands instead of clamping them")
    args = ap.parse_args(argv)
    breaks = set() if args.breaks == "none" else set(args.breaks.split(","))
    unknown = breaks - set(BREAKS)
    if unknown:
        ap.error(f"unknown break(s) {sorted(unknown)}; known: {', '.join(BREAKS)}")

    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions
    from std_msgs.msg import Float64

    from dfls_ros.interface import InputGuard, load_interface

    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    node = rclpy.create_node("broken_bench")
    bi = load_interface()
    plant = ToyPlant()
    idle = IDLE
    guard = InputGuard(bi, log=node.get_logger().warning)
    state = {"u": idle, "last_cmd": None, "tripped": True, "tick": 0}

    pubs = {}
    for t in bi.by_direction("bench_to_controller"):
        if t.name == "/dfls/engine/manifold_pressure" and "wrong_type" in breaks:
            pubs[t.name] = node.create_publisher(Float64, t.name, bi.qos(t.name))
        else:
            pubs[t.name] = node.create_publisher(bi.msg_type(t.name), t.name, bi.qos(t.name))
    diag_pub = node.create_publisher(DiagnosticArray, "/diagnostics", 10)

    def on_command(msg) -> None:
        d = guard.decode("/dfls/cmd/actuators", msg)
        if d is None:
            return  # NaN/inf, wrong length: counted by the guard, not applied
        u = (100.0 * d.signals["throttle_cmd"], d.signals["fuel_flow_cmd"])
        if args.reject_limits and clamp(u)[1]:
            guard.reject("/dfls/cmd/actuators", "out_of_range", f"command {u} outside limits")
            return
        state["u"] = u if "no_clamp" in breaks else clamp(u)[0]
        if state["last_cmd"] is None:
            print("first command", flush=True)
        state["last_cmd"] = time.monotonic()
        state["tripped"] = False

    node.create_subscription(bi.msg_type("/dfls/cmd/actuators"), "/dfls/cmd/actuators",
                             on_command, bi.qos("/dfls/cmd/actuators"))

    def applied() -> tuple[float, float]:
        last = state["last_cmd"]
        if (not state["tripped"] and "no_watchdog" not in breaks and last is not None
                and time.monotonic() - last > TIMEOUT_S):
            state["tripped"] = True
            print("watchdog: idle", flush=True)
        return idle if state["tripped"] else state["u"]

    def tick() -> None:
        u = applied()
        out = plant.step(*clamp(u)[0], 1.0 / RATE_HZ)  # the physics stays in its limits
        now = node.get_clock().now().nanoseconds
        speed = out["engine_speed"] * (60.0 / (2 * math.pi) if "unit_scale" in breaks else 1.0)
        values = {
            "/dfls/engine/shaft": {"engine_speed": speed, "engine_torque": out["engine_torque"]},
            "/dfls/engine/lambda": {"lambda": out["lambda"]},
            "/dfls/engine/actuators": {"throttle_actual": u[0] / 100.0,
                                       "fuel_flow_actual": u[1]},
            "/dfls/engine/manifold_pressure": {"manifold_pressure": out["manifold_pressure"]},
            "/dfls/fan/thrust": {"thrust": math.nan if "nan_field" in breaks
                                 else out["thrust"]},
        }
        state["tick"] += 1
        for topic, vals in values.items():
            if topic == "/dfls/engine/actuators" and "half_rate" in breaks and state["tick"] % 2:
                continue
            if topic == "/dfls/engine/manifold_pressure" and "wrong_type" in breaks:
                pubs[topic].publish(Float64(data=vals["manifold_pressure"]))
                continue
            stamp = now - STALE_NS if topic == "/dfls/engine/lambda" and "stale" in breaks \
                else now
            pubs[topic].publish(bi.encode(topic, vals, stamp))

    def diagnostics() -> None:
        arr = DiagnosticArray()
        arr.header.stamp = node.get_clock().now().to_msg()
        st = DiagnosticStatus(name="broken_bench", message=",".join(sorted(breaks)) or "ok")
        st.values = [KeyValue(key=k, value=str(v)) for k, v in guard.rejects.diagnostics().items()]
        arr.status = [st]
        diag_pub.publish(arr)

    node.create_timer(1.0 / RATE_HZ, tick)
    node.create_timer(1.0, diagnostics)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    # the first rclpy log call costs ~0.1 s (lazy set-up): made here, not at the first
    # rejected command, where it would stall the 20 Hz samples (as for engine_sim's start line)
    node.get_logger().info(f"breaks: {','.join(sorted(breaks)) or 'none'}")
    print(f"broken_bench ready breaks={','.join(sorted(breaks)) or 'none'}", flush=True)
    try:
        while not stop.is_set() and rclpy.ok():
            executor.spin_once(timeout_sec=0.05)
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
