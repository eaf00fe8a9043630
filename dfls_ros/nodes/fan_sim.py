"""``fan_sim``: the simulated bench's force meter under the ducted fan.

The fan's physics lives in the one plant ODE that ``engine_sim`` integrates (engine, belt and
fan are one shaft). This node is the force meter's view of it: from the fan shaft speed on
``/dfls/sim/fan_shaft`` it evaluates the ducted-fan thrust (eqs. 4, 7, same fan library and
parameters), adds the force meter's own sensor model (optional first-order lag, Gaussian noise,
calibration offset), any ``thrust_output`` disturbance of the running profile, and publishes
``/dfls/fan/thrust`` (geometry_msgs/WrenchStamped, force.z in N) with the shaft sample's stamp.
In real time a shaft sample stamped ahead of the node clock (engine_sim sends a control
instant's fan shaft as soon as it has prepared that sample, after the mid-period one) is read
at once and its reading published at the instant by a timer on the control grid, so the thrust
does not wait one more hop after the engine's samples (issue 16).

Scenarios (:mod:`dfls_ros.plant.drift`): the fan's air density (weather) scales the thrust and
the force meter's gain and bias (sensor_error) act on the reading, both at the scenario time
``t - t_start`` of the profile's start computed as engine_sim's plant computes it (the same
values at the same sample); ``/dfls/sim/thrust_truth`` stays the true thrust.
"""

from __future__ import annotations

import math

import numpy as np
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Header

from dfls_ros.interface import load_interface, stamp_to_ns
from dfls_ros.nodes.common import (
    DflsNode,
    GridTimer,
    ParameterError,
    declare,
    reject_unknown,
    require_nonneg,
    run_node,
)
from dfls_ros.nodes.engine_sim import CONTROL_PERIOD_NS, FAN_SHAFT_TOPIC
from dfls_ros.nodes.reference_profile import PROFILE_START_TOPIC
from dfls_ros.nodes.sim_clock import LockstepParticipant
from dfls_ros.plant import DuctedFan, load_plant_params
from dfls_ros.profiles import ProfileError, load_profile

THRUST_TOPIC = "/dfls/fan/thrust"
#: true thrust (with disturbances, without the force meter's noise, lag and offset), N in
#: wrench.force.z; internal to the simulated bench, for analysing emulated runs
THRUST_TRUTH_TOPIC = "/dfls/sim/thrust_truth"
#: real time: a shaft sample stamped this far ahead of the node clock is one engine_sim sent
#: ahead of its instant: its reading is held until the instant (the grid timer)
EARLY_NS = 1_000_000

PARAMS = {
    "plant_params": ("", "YAML file overriding config/plant.yaml values ('' = nominal)"),
    "seed": (1, "sensor noise seed"),
    "noise_thrust_n": (3.678, "1-sigma force meter noise [N] (paper: 0.005 on [-1,1] of 150 kgf)"),
    "lag_s": (0.0, "force meter first-order time constant [s] (0 = none)"),
    "offset_n": (0.0, "force meter calibration offset [N]"),
    "profile": ("", "profile whose thrust_output disturbances are applied ('' = none)"),
    "lockstep": (False, "sim-time lockstep: reliable sensor stream (repeatable runs)"),
}


class FanSim(DflsNode):
    def __init__(self) -> None:
        super().__init__("fan_sim")
        self.p = p = declare(self, PARAMS)
        reject_unknown(self)
        require_nonneg(p, "noise_thrust_n", "lag_s", "seed")
        try:
            params = load_plant_params(overrides=p["plant_params"] or None)
        except ValueError as exc:
            raise ParameterError(f"plant_params: {exc}") from None
        if params.thrust_model != "fan_speed":  # the force meter sees the fan at its speed
            raise ParameterError(
                f"plant_params: thrust_model {params.thrust_model!r} is an offline plant option "
                "(dfls-sim, dfls-sweep: config/plant_paper.yaml); the bench's fan_sim computes "
                "thrust at the fan's speed only")
        self.fan = DuctedFan(params)
        sched = params.drift_schedule()
        self.drift = None if sched.neutral else sched
        self.T_amb = params.ambient.T_amb
        self.profile = None
        if p["profile"]:
            try:
                self.profile = load_profile(p["profile"])
            except (ProfileError, ValueError, OSError) as exc:
                raise ParameterError(f"profile: {exc}") from None
        self.rng = np.random.default_rng(int(p["seed"]))
        self.bi = load_interface()
        self.pub = self.create_publisher(self.bi.msg_type(THRUST_TOPIC), THRUST_TOPIC,
                                         self.bi.qos(THRUST_TOPIC, p["lockstep"]))
        self.sent: tuple[int, object, object] | None = None
        internal = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)  # lossless
        self.truth_pub = self.create_publisher(self.bi.msg_type(THRUST_TOPIC), THRUST_TRUTH_TOPIC,
                                               internal)
        self.create_subscription(JointState, FAN_SHAFT_TOPIC, self.shaft_callback, internal)
        # lockstep: tick ledger (tick t is done once the shaft sample stamped t is served)
        self.lockstep = LockstepParticipant(self, [self.pub, self.truth_pub], ack=False,
                                            works_at=lambda t: True) if p["lockstep"] else None
        self.create_subscription(Header, PROFILE_START_TOPIC, self.start_callback,
                                 QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                                            durability=DurabilityPolicy.TRANSIENT_LOCAL))
        self.profile_start_ns: int | None = None
        self.filtered: float | None = None
        self.last_ns: int | None = None
        # real time: the reading of a shaft sample that came ahead of its instant (engine_sim
        # sends the control instant's fan shaft once it has prepared it, after the mid-period
        # sample), published at the instant by a timer on the control grid
        self.held: tuple[int, object, object] | None = None
        self.held_readings = 0
        self.grid = None if p["lockstep"] else GridTimer(self, CONTROL_PERIOD_NS,
                                                         self.release_held)
        self.get_logger().info("fan_sim up (force meter on the fan shaft)")

    def start_callback(self, msg: Header) -> None:
        self.profile_start_ns = stamp_to_ns(msg.stamp)

    def _emit(self, reading: tuple[int, object, object]) -> None:
        """Publish a (stamp, measurement, truth) reading: the measurement first (the
        controller waits for it), the truth after."""
        self.pub.publish(reading[1])
        self.truth_pub.publish(reading[2])

    def release_held(self) -> None:
        """Publish the held reading once its instant has come (the grid timer's call)."""
        held = self.held
        if held is not None and held[0] <= self.get_clock().now().nanoseconds + EARLY_NS:
            self.held = None
            self._emit(held)

    def shaft_callback(self, msg: JointState) -> None:
        if not msg.velocity or not math.isfinite(msg.velocity[0]):
            return
        t_ns = stamp_to_ns(msg.header.stamp)
        if self.held is not None:  # a newer sample: the held one is due (the order stays)
            held, self.held = self.held, None
            self._emit(held)
            if held[0] == t_ns:  # the same sample again (engine_sim discarded its prepared
                return  # instant and sent it at its time): published once, not twice
        if self.sent is not None and self.sent[0] == t_ns:  # repeated sample (lockstep retry)
            self._emit(self.sent)
            if self.lockstep is not None:
                self.lockstep.progress(t_ns)
            return
        thrust = self.fan.thrust_at_speed(float(msg.velocity[0]))
        dv = None
        if self.drift is not None:  # as DFLSPlant: tau = t - t_start from the same floats
            start = self.profile_start_ns
            dv = self.drift.at(-math.inf if start is None else t_ns * 1e-9 - start * 1e-9)
            thrust *= dv.density_factor(self.T_amb)
        if self.profile is not None and self.profile_start_ns is not None:
            d = self.profile.disturbance_value("thrust_output",
                                               (t_ns - self.profile_start_ns) * 1e-9)
            thrust += d or 0.0
        lag = self.p["lag_s"]
        if lag > 0.0 and self.filtered is not None and self.last_ns is not None:
            a = 1.0 - math.exp(-max(t_ns - self.last_ns, 0) * 1e-9 / lag)
            self.filtered += a * (thrust - self.filtered)
        else:
            self.filtered = thrust
        self.last_ns = t_ns
        reading = self.filtered if dv is None else dv.measured_thrust(self.filtered)
        measured = reading + self.p["offset_n"] + self.p["noise_thrust_n"] * float(
            self.rng.standard_normal())
        meas = self.bi.encode(THRUST_TOPIC, {"thrust": measured}, t_ns)
        truth = self.bi.encode(THRUST_TOPIC, {"thrust": thrust}, t_ns)
        truth.header.frame_id = "fan_truth"
        self.sent = (t_ns, meas, truth)
        if self.grid is not None and t_ns > self.get_clock().now().nanoseconds + EARLY_NS:
            self.held = (t_ns, meas, truth)  # published at its instant (release_held)
            self.held_readings += 1
            return
        self._emit(self.sent)
        if self.lockstep is not None:
            self.lockstep.progress(t_ns)


def main(args: list[str] | None = None) -> int:
    return run_node(FanSim, args)


if __name__ == "__main__":
    raise SystemExit(main())
