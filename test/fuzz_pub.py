"""A seeded fuzzer for the bench graph (a test utility, its own process, real rclpy over DDS).

Publishes a mix of bad messages on every bench_to_controller topic of the contract and on
``/dfls/reference``, with the contract's message types and QoS, ``--rate`` messages per second
per topic for ``--duration`` s: non-finite and huge values, empty, short and long arrays,
wrong joint names, stale, future and zero stamps; previews that are empty, short, non-finite,
out of range, with wrong joint names or non-increasing times. Every message it sends has at
least one defect that :meth:`dfls_ros.interface.BenchInterface.decode_checked` detects (a valid
message would not be fuzz: a plausible but wrong value is indistinguishable from a reading).

Usage::

    python test/fuzz_pub.py --seed 0 --rate 50 --duration 30 [--report PATH] [--on-profile-start]

``--on-profile-start``: join the graph at once but send the first message only when the
profile starts (the latched ``/dfls/sim/profile_start``), bounded by ``--wait-timeout``. The
fuzzer's own DDS discovery then happens while the graph starts up, not in the middle of the
run (a participant joining a running graph stalls the real-time bench here for 0.2-0.4 s,
fuzz or not: a separate matter from bad messages).

Prints ``fuzz_pub start <ns>`` at its first message and ``fuzz_pub end <ns>`` after its last
(ROS time, the wall clock), then writes the report (strict JSON: what it sent per topic and
kind, the start and end stamps) to ``--report`` and exits 0. Ctrl-C/SIGTERM end it early (the
report is still written).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

#: a plausible operating point of the bench (SI), the base every fuzz message corrupts
GOOD = {"engine_speed": 480.0, "engine_torque": 37.0, "lambda": 0.85,
        "manifold_pressure": 90_000.0, "throttle_actual": 0.3, "fuel_flow_actual": 0.003,
        "thrust": 785.0, "thrust_ref": 785.0, "lambda_ref": 0.9}
NONFINITE = (math.nan, math.inf, -math.inf)
HUGE = (1e12, -1e12, 1e300, -1e300)
#: the defects per kind of message
PLAIN_KINDS = ("nonfinite", "huge", "stale", "future", "zero_stamp")
ARRAY_KINDS = PLAIN_KINDS + ("empty_arrays", "short_array", "long_array", "wrong_names")
PREVIEW_KINDS = ("empty", "short_positions", "nonfinite", "huge", "wrong_names", "stale",
                 "future", "times_not_increasing")


class Fuzzer:
    """Builds the bad messages (no ROS graph needed: usable from a unit test too)."""

    def __init__(self, seed: int) -> None:
        from dfls_ros.interface import load_interface

        self.bi = load_interface()
        self.rng = np.random.default_rng(seed)
        self.topics = [t.name for t in self.bi.by_direction("bench_to_controller")]
        self.topics += [t.name for t in self.bi.by_direction("reference_to_controller")]
        self.sent: dict[str, dict[str, int]] = {t: {} for t in self.topics}

    def _pick(self, seq: Any) -> Any:
        return seq[int(self.rng.integers(len(seq)))]

    def _stamp(self, kind: str, now_ns: int) -> int:
        if kind == "stale":
            return max(0, now_ns - int(self.rng.uniform(1.5, 30.0) * 1e9))
        if kind == "future":
            return now_ns + int(self.rng.uniform(1.0, 30.0) * 1e9)
        if kind == "zero_stamp":
            return 0
        return now_ns

    def message(self, topic: str, now_ns: int) -> tuple[str, Any]:
        """(kind, message) of one bad message on ``topic`` at ROS time ``now_ns``."""
        t = self.bi.topic(topic)
        if t.is_trajectory:
            kind = self._pick(PREVIEW_KINDS)
            msg = self._preview(topic, kind, now_ns)
        else:
            arrays = any("[" in s.field for s in t.signals)
            kind = self._pick(ARRAY_KINDS if arrays else PLAIN_KINDS)
            msg = self._plain(topic, kind, now_ns)
        self.sent[topic][kind] = self.sent[topic].get(kind, 0) + 1
        return kind, msg

    def _plain(self, topic: str, kind: str, now_ns: int) -> Any:
        t = self.bi.topic(topic)
        values = {s.name: GOOD[s.name] for s in t.signals}
        victim = self._pick([s.name for s in t.signals])
        if kind == "nonfinite":
            values[victim] = self._pick(NONFINITE)
        elif kind == "huge":
            values[victim] = self._pick(HUGE)
        msg = self.bi.encode(topic, values, self._stamp(kind, now_ns))
        fields = sorted({s.field.split("[")[0] for s in t.signals if "[" in s.field})
        if kind == "empty_arrays":
            for f in ("name", "position", "velocity", "effort"):
                setattr(msg, f, [])
        elif kind == "short_array":
            f = self._pick(fields)
            setattr(msg, f, list(getattr(msg, f))[:-1])
        elif kind == "long_array":
            f = self._pick(fields)
            setattr(msg, f, list(getattr(msg, f)) + [0.0])
        elif kind == "wrong_names":
            msg.name = self._pick([["fuzz"], [], list(msg.name) + ["extra"],
                                   list(reversed(msg.name)) + ["x"]])
        return msg

    def _preview(self, topic: str, kind: str, now_ns: int) -> Any:
        n = 21
        offs = [k * 100_000_000 for k in range(n)]
        values = np.tile([GOOD["thrust_ref"], GOOD["lambda_ref"]], (n, 1))
        if kind == "nonfinite":
            values[int(self.rng.integers(n)), int(self.rng.integers(2))] = self._pick(NONFINITE)
        elif kind == "huge":
            values[int(self.rng.integers(n)), int(self.rng.integers(2))] = self._pick(HUGE)
        stamp = self._stamp(kind, now_ns)
        if kind == "times_not_increasing":
            offs[int(self.rng.integers(1, n))] = 0
        msg = self.bi.encode_trajectory(topic, stamp, offs, values)
        if kind == "empty":
            msg.points = []
        elif kind == "short_positions":
            k = int(self.rng.integers(n))
            msg.points[k].positions = list(msg.points[k].positions)[:1]
        elif kind == "wrong_names":
            msg.joint_names = self._pick([["lambda", "thrust"], ["thrust"], []])
        return msg


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="fuzz_pub", description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--rate", type=float, default=50.0, help="messages per second per topic")
    ap.add_argument("--duration", type=float, default=30.0, help="seconds of fuzz")
    ap.add_argument("--report", type=Path, help="write the strict-JSON report here")
    ap.add_argument("--on-profile-start", action="store_true",
                    help="start fuzzing when /dfls/sim/profile_start arrives")
    ap.add_argument("--wait-timeout", type=float, default=120.0,
                    help="with --on-profile-start: give up after this many seconds (exit 1)")
    args = ap.parse_args(argv)
    if not (args.rate > 0 and args.duration > 0):
        print("fuzz_pub: --rate and --duration must be > 0", file=sys.stderr)
        return 2

    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Header

    fz = Fuzzer(args.seed)
    rclpy.init()
    node = rclpy.create_node("fuzz_pub")
    pubs = {t: node.create_publisher(fz.bi.msg_type(t), t, fz.bi.qos(t)) for t in fz.topics}
    state: dict[str, Any] = {"start_ns": None, "end_ns": None, "ticks": 0,
                             "go": not args.on_profile_start}
    period_ns = int(1e9 / args.rate)

    def on_start(_msg: Header) -> None:
        state["go"] = True

    if args.on_profile_start:
        node.create_subscription(Header, "/dfls/sim/profile_start", on_start,
                                 QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                                            durability=DurabilityPolicy.TRANSIENT_LOCAL))
    t_wait_end = node.get_clock().now().nanoseconds + int(args.wait_timeout * 1e9)

    def publish_tick(now: int) -> None:
        for topic in fz.topics:
            pubs[topic].publish(fz.message(topic, now)[1])
        state["last_ns"] = node.get_clock().now().nanoseconds
        state["ticks"] += 1

    # ticks on an absolute schedule (start + k * period): a tick the host delayed is made up
    # at once, so the run sends rate * duration ticks per topic even on a loaded machine
    next_ns = 0
    try:
        while rclpy.ok() and state["end_ns"] is None:
            now = node.get_clock().now().nanoseconds
            if not state["go"]:
                if now > t_wait_end:
                    state["end_ns"] = state["last_ns"] = now
                    state["timed_out"] = True
                    break
                rclpy.spin_once(node, timeout_sec=0.02)
                continue
            if state["start_ns"] is None:
                state["start_ns"] = next_ns = now
                print(f"fuzz_pub start {now}", flush=True)
            if now - state["start_ns"] >= args.duration * 1e9:
                state["end_ns"] = state["last_ns"]
                break
            if now >= next_ns:
                publish_tick(now)
                next_ns += period_ns
                continue
            rclpy.spin_once(node, timeout_sec=(next_ns - now) * 1e-9)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        end = state["end_ns"] or state.get("last_ns")
        print(f"fuzz_pub end {end}", flush=True)
        report = {"seed": args.seed, "rate_hz": args.rate, "duration_s": args.duration,
                  "start_ns": state["start_ns"], "end_ns": end, "ticks": state["ticks"],
                  "sent": fz.sent}
        if args.report is not None:
            args.report.write_text(json.dumps(report, indent=1, allow_nan=False))
        node.destroy_node()
        rclpy.try_shutdown()
    if state.get("timed_out"):
        print("fuzz_pub: no profile start within --wait-timeout", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
