"""``sim_clock``: the simulated clock (``/clock``) for sim-time runs, in lockstep.

Publishes ``/clock`` in steps of ``step_s``; after each tick it waits (wall clock, bounded by
``ack_timeout_s``) until every participant in ``participants`` has acknowledged that time on
``/dfls/sim/ready``, then advances. ``engine_sim`` acknowledges a control instant only after
the controller's command for it has arrived, so the whole graph moves in lockstep and two runs
with the same seeds give the same messages. ``speed`` paces it against the wall clock (1.0 =
real time, 20 = twenty times faster); ``speed: 0`` runs as fast as the graph allows.
"""

from __future__ import annotations

import sys
import time

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Header
from std_srvs.srv import Trigger

from dfls_ros.interface import stamp_to_ns
from dfls_ros.nodes.common import (
    DflsNode,
    ParameterError,
    declare,
    reject_unknown,
    require,
    require_nonneg,
    require_positive,
)
from dfls_ros.nodes.engine_sim import READY_TOPIC
from dfls_ros.process import freeze_startup_heap

PARAMS = {
    "step_s": (0.1, "clock step [s] (the control period; sensor samples in between are sent)"),
    "speed": (0.0, "wall-clock pacing: sim seconds per wall second (0 = as fast as possible)"),
    "duration_s": (0.0, "stop advancing after this much sim time (0 = run until stopped)"),
    "participants": (["engine_sim"], "nodes whose /dfls/sim/ready acknowledgements are awaited"),
    "ack_timeout_s": (2.0, "wall-clock bound on waiting for an acknowledgement [s]"),
    "retry_s": (0.25, "repeat an unacknowledged tick after this long (wall) [s]"),
    "start_timeout_s": (30.0, "wall-clock bound on waiting for participants to appear [s]"),
    "autostart": (True, "start when the participants are up (else on the ~/start service)"),
}


class SimClock(DflsNode):
    def __init__(self) -> None:
        super().__init__("sim_clock")
        self.p = p = declare(self, PARAMS)
        reject_unknown(self)
        require_positive(p, "step_s", "ack_timeout_s", "start_timeout_s", "retry_s")
        require_nonneg(p, "speed", "duration_s")
        require(all(isinstance(x, str) and x for x in p["participants"]),
                "participants must be a list of node names")
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self.pub = self.create_publisher(Clock, "/clock", qos)
        self.create_subscription(Header, READY_TOPIC, self.ready_callback, qos)
        self.acks: dict[str, int] = {}
        self.step_ns = int(round(p["step_s"] * 1e9))
        self.timeouts = 0
        self.retries = 0
        self.finished = False
        self.t_ns = 0
        self.started = bool(p["autostart"])
        self.create_service(Trigger, "~/start", self.start_callback)

    def start_callback(self, request: Trigger.Request, response: Trigger.Response):
        response.success = not self.started
        response.message = "clock started" if not self.started else "already running"
        self.started = True
        return response

    def ready_callback(self, msg: Header) -> None:
        self.acks[msg.frame_id] = max(self.acks.get(msg.frame_id, -1), stamp_to_ns(msg.stamp))

    def publish_clock(self) -> None:
        c = Clock()
        c.clock.sec, c.clock.nanosec = divmod(self.t_ns, 1_000_000_000)
        self.pub.publish(c)

    def acked(self) -> bool:
        return all(self.acks.get(n, -1) >= self.t_ns for n in self.p["participants"])

    def run(self, executor: SingleThreadedExecutor) -> None:
        deadline = time.monotonic() + self.p["start_timeout_s"]
        while not self.started or (
                self.pub.get_subscription_count() < len(self.p["participants"])
                or self.count_publishers(READY_TOPIC) < len(self.p["participants"])):
            if time.monotonic() > deadline:
                raise ParameterError("participants did not appear within start_timeout_s")
            executor.spin_once(timeout_sec=0.05)
        end_ns = int(self.p["duration_s"] * 1e9) if self.p["duration_s"] > 0 else None
        wall0 = time.monotonic()
        self.get_logger().info(f"lockstep clock starts: step {self.p['step_s']} s, "
                               f"speed {self.p['speed'] or 'max'}")
        while rclpy.ok():
            if end_ns is not None and self.t_ns > end_ns:  # done: hold the last time
                if not self.finished:
                    self.finished = True
                    self.get_logger().info(
                        f"lockstep done: {self.t_ns * 1e-9:.2f} s of sim time in "
                        f"{time.monotonic() - wall0:.2f} s wall, {self.retries} repeated "
                        f"ticks, {self.timeouts} acknowledgement timeouts")
                executor.spin_once(timeout_sec=0.1)
                continue
            self.publish_clock()
            wait_until = time.monotonic() + self.p["ack_timeout_s"]
            retry_at = time.monotonic() + self.p["retry_s"]
            while not self.acked():
                if time.monotonic() > retry_at:  # a message was not matched yet: repeat
                    self.retries += 1
                    self.get_logger().debug(f"repeating tick t={self.t_ns * 1e-9:.2f} s; acks "
                                            f"{self.acks}")
                    self.publish_clock()
                    retry_at = time.monotonic() + self.p["retry_s"]
                if time.monotonic() > wait_until:
                    self.timeouts += 1
                    self.get_logger().warn(f"no acknowledgement for t={self.t_ns * 1e-9:.2f} s "
                                           f"from {self.p['participants']}: advancing",
                                           throttle_duration_sec=2.0)
                    break
                executor.spin_once(timeout_sec=0.01)
            if self.p["speed"] > 0:
                target = wall0 + (self.t_ns + self.step_ns) * 1e-9 / self.p["speed"]
                while time.monotonic() < target:
                    executor.spin_once(timeout_sec=max(target - time.monotonic(), 0.0))
            self.t_ns += self.step_ns


def main(args: list[str] | None = None) -> int:
    rclpy.init(args=args)
    node = None
    executor = SingleThreadedExecutor()
    code = 0
    try:
        node = SimClock()
        executor.add_node(node)
        freeze_startup_heap()
        node.run(executor)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except ParameterError as exc:
        print(f"[sim_clock] error: {exc}", file=sys.stderr, flush=True)
        code = 2
    finally:
        executor.shutdown()
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == "__main__":
    raise SystemExit(main())
