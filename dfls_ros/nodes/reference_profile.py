"""``reference_profile``: publishes the thrust and lambda references of a profile with preview.

``/dfls/reference`` (trajectory_msgs/JointTrajectory, joints [thrust, lambda], SI units,
latched) every ``1/rate_hz`` s: point k holds the reference at ``header.stamp +
k * preview_dt_s`` for k = 0 .. ``preview_horizon_s / preview_dt_s``, so the controller has the
whole horizon when the profile is known. Before the start the profile's initial value is held;
after its end the last value. Start: at launch (``autostart``, the sim-time default) or by
the ``~/start`` service (std_srvs/Trigger), which the launcher calls once the graph is up. The
start time is latched on ``/dfls/sim/profile_start`` for the simulated bench's disturbances.
With ``lockstep`` (sim time) it publishes on every ``/clock`` tick and acknowledges the tick
to ``sim_clock``.
"""

from __future__ import annotations

import numpy as np
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Header
from std_srvs.srv import Trigger

from dfls_ros.interface import load_interface, stamp_to_ns
from dfls_ros.nodes.common import (
    DflsNode,
    ParameterError,
    declare,
    reject_unknown,
    require,
    require_positive,
    run_node,
)
from dfls_ros.nodes.sim_clock import LockstepParticipant, follow_clock
from dfls_ros.profiles import ProfileError, load_profile

REFERENCE_TOPIC = "/dfls/reference"
PROFILE_START_TOPIC = "/dfls/sim/profile_start"
READY_TOPIC = "/dfls/sim/ready"  # the lockstep acknowledgement topic of sim_clock
LOCKSTEP_HISTORY = 10  # lockstep: the preview writer's history (see __init__)

PARAMS = {
    "profile": ("takeoff_preparation", "profile name in config/profiles/ or a YAML file path"),
    "rate_hz": (10.0, "publication rate [Hz]"),
    "preview_horizon_s": (2.0, "preview length [s] (>= the controller's N2 * dt)"),
    "preview_dt_s": (0.1, "preview point spacing [s]"),
    "autostart": (True, "start the profile at launch (else on ~/start)"),
    "lockstep": (False, "sim-time lockstep: publish on every /clock tick and acknowledge it"),
}


class ReferenceProfile(DflsNode):
    def __init__(self) -> None:
        super().__init__("reference_profile")
        self.p = p = declare(self, PARAMS)
        reject_unknown(self)
        require_positive(p, "rate_hz", "preview_horizon_s", "preview_dt_s")
        try:
            self.profile = load_profile(p["profile"])
        except (ProfileError, ValueError, OSError) as exc:
            raise ParameterError(f"profile: {exc}") from None
        n = int(round(p["preview_horizon_s"] / p["preview_dt_s"]))
        require(n >= 1, "preview_horizon_s must cover at least one preview_dt_s")
        step_ns = int(round(p["preview_dt_s"] * 1e9))
        self.offsets_ns = [k * step_ns for k in range(n + 1)]  # n >= 1
        self.bi = load_interface()
        qos = self.bi.qos(REFERENCE_TOPIC)
        if p["lockstep"]:
            # the preview of tick k goes out at /clock k, which sim_clock publishes once the
            # recorder (lagging one tick) has acknowledged k - 2: k - 1's may not be taken
            # yet, and a reliable keep-last(1) writer would overwrite it if it needed a
            # retransmit. Measured: the bag of a seed is the same with either depth.
            qos.depth = max(qos.depth, LOCKSTEP_HISTORY)
        self.pub = self.create_publisher(self.bi.msg_type(REFERENCE_TOPIC), REFERENCE_TOPIC,
                                         qos)
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.start_pub = self.create_publisher(Header, PROFILE_START_TOPIC, latched)
        self.start_ns: int | None = None
        self.create_service(Trigger, "~/start", self.start_callback)
        if p["lockstep"]:
            # a lockstep participant: the preview for a tick is out before the tick is acked,
            # so the controller never runs on a preview that is more than one tick old
            reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
            self.lockstep = LockstepParticipant(self, [self.pub, self.start_pub])
            follow_clock(self, self.clock_callback, reliable)
        else:
            self.create_timer(1.0 / p["rate_hz"], self.timer_callback)
        if p["autostart"]:
            self.start(self.get_clock().now().nanoseconds)
        self.timer_callback()
        self.get_logger().info(f"profile '{self.profile.name}' ({self.profile.duration_s} s), "
                               f"{'started' if p['autostart'] else 'waiting for ~/start'}")

    def start(self, t_ns: int) -> None:
        self.start_ns = t_ns
        h = Header()
        h.stamp.sec, h.stamp.nanosec = divmod(t_ns, 1_000_000_000)
        h.frame_id = self.profile.name
        self.start_pub.publish(h)

    def start_callback(self, request: Trigger.Request, response: Trigger.Response):
        if self.start_ns is None:
            self.start(self.get_clock().now().nanoseconds)
            self.timer_callback()
            response.success, response.message = True, f"profile '{self.profile.name}' started"
        else:
            response.success, response.message = False, "profile already running"
        return response

    def clock_callback(self, msg: Clock) -> None:
        t_ns = stamp_to_ns(msg.clock)
        if t_ns % self.offsets_ns[1] == 0:  # previews only on their own grid: the points a
            self.timer_callback(t_ns)        # controller reads are then exact, never blended
        self.lockstep.done(t_ns)  # ack + tick ledger (the recorder's completeness)

    def timer_callback(self, now_ns: int | None = None) -> None:
        if now_ns is None:
            now_ns = self.get_clock().now().nanoseconds
        # profile time of each point from integer nanoseconds: the same absolute time gives
        # bit-identical values whichever message the controller happens to use
        if self.start_ns is None:
            times = np.zeros(len(self.offsets_ns))
        else:
            times = np.array([(now_ns + off - self.start_ns) * 1e-9 for off in self.offsets_ns])
        values = self.profile.values(np.maximum(times, 0.0))
        self.pub.publish(self.bi.encode_trajectory_cdr(REFERENCE_TOPIC, now_ns,
                                                       self.offsets_ns, values))


def main(args: list[str] | None = None) -> int:
    return run_node(ReferenceProfile, args)


if __name__ == "__main__":
    raise SystemExit(main())
