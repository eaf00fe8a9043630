"""``engine_sim``: the simulated bench's engine side (ECU + torque/speed measuring unit).

It owns the one coupled plant ODE (:class:`dfls_ros.plant.DFLSPlant`: engine, belt and fan
shaft) and publishes what the engine instruments report: shaft speed and torque, lambda,
manifold pressure, actual throttle and fuel flow (topics of ``config/bench_interface.yaml``).
It also publishes the fan shaft speed on the internal topic ``/dfls/sim/fan_shaft``, from which
``fan_sim`` (the force meter) derives thrust: the physics stays one ODE whatever the process
scheduling, the fan node only adds its sensor.

Actuator commands (``/dfls/cmd/actuators``) are clamped to the actuator limits
(``clamped_commands``); invalid ones (NaN, wrong length: :meth:`BenchInterface.decode_checked`)
are rejected, counted (``rejected_commands``, ``rejections`` by reason in ``/diagnostics``) and
logged at a bounded rate; with no valid command for ``command_timeout_s`` the bench falls back
to idle (TPS 5 %, minimum fuel).

Lockstep (``lockstep: true`` with ``use_sim_time``; driven by ``sim_clock``): the plant steps on
every ``/clock`` tick, and at control instants the node acknowledges the tick on
``/dfls/sim/ready`` only after the controller's command for that instant has arrived (bounded
wait in ``sim_clock``), so runs are bit-for-bit repeatable.

Scenarios (``plant_params`` = a file of ``config/scenarios``, :mod:`dfls_ros.plant.drift`): the
plant applies the drift itself; the scenario clock starts with the reference profile
(``/dfls/sim/profile_start``), before it the static values hold. The lambda sensor's error is
applied to the published ``lambda``; ``/dfls/sim/truth`` keeps the true value.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, Header

from dfls_ros.interface import InputGuard, load_interface, stamp_to_ns
from dfls_ros.nodes.common import (
    DIAG_OK,
    DIAG_WARN,
    DflsNode,
    GridTimer,
    ParameterError,
    declare,
    diagnostics_cdr,
    reject_unknown,
    require,
    require_nonneg,
    require_positive,
    run_node,
)
from dfls_ros.nodes.reference_profile import PROFILE_START_TOPIC
from dfls_ros.nodes.sim_clock import LockstepParticipant, follow_clock
from dfls_ros.plant import DFLSPlant, load_plant_params
from dfls_ros.plant.drift import NEUTRAL

FAN_SHAFT_TOPIC = "/dfls/sim/fan_shaft"
READY_TOPIC = "/dfls/sim/ready"
TRUTH_TOPIC = "/dfls/sim/truth"
#: names of /dfls/sim/truth (sensor_msgs/JointState, values in ``position``, SI): the true
#: plant outputs without sensor noise, for analysing emulated runs (not part of the contract)
TRUTH_NAMES = ("engine_speed", "engine_torque", "lambda", "thrust_fan_map", "throttle_pct",
               "fuel_kg_s", "manifold_pressure")
CONTROL_PERIOD_NS = 100_000_000
STEP_QUANTUM_NS = 1_000_000  # plant steps are whole milliseconds (see advance_to)
ALIGN_TOLERANCE_NS = 100_000  # the sample timer's next call this far off the grid re-aligns it
# (its phase is set at creation to a few us; a clock step would move it)

PARAMS = {
    "plant_params": ("", "YAML file overriding config/plant.yaml values ('' = nominal)"),
    "publish_rate_hz": (20.0, "sensor publication and plant step rate [Hz]"),
    "initial_tps_pct": (5.0, "throttle of the initial equilibrium [%]"),
    "initial_fuel_kg_s": (0.0011, "fuel flow of the initial equilibrium [kg/s]"),
    "command_timeout_s": (0.5, "no valid command for this long -> idle [s]"),
    "lockstep": (False, "step on /clock ticks and acknowledge them (sim-time mode)"),
    "seed": (0, "sensor noise seed"),
    "noise_speed_rad_s": (0.5, "1-sigma speed sensor noise [rad/s]"),
    "noise_torque_nm": (0.2, "1-sigma torque sensor noise [N.m]"),
    "noise_lambda": (0.00145, "1-sigma lambda noise (paper: 0.005 on the [-1,1] scale)"),
    "noise_pressure_pa": (100.0, "1-sigma manifold pressure noise [Pa]"),
}


class EngineSim(DflsNode):
    def __init__(self) -> None:
        super().__init__("engine_sim")
        self.p = p = declare(self, PARAMS)
        reject_unknown(self)
        require_positive(p, "publish_rate_hz", "command_timeout_s")
        require_nonneg(p, "noise_speed_rad_s", "noise_torque_nm", "noise_lambda",
                       "noise_pressure_pa", "seed")
        try:
            params = load_plant_params(overrides=p["plant_params"] or None)
        except ValueError as exc:
            raise ParameterError(f"plant_params: {exc}") from None
        self.plant = DFLSPlant(params)
        u0 = (p["initial_tps_pct"], p["initial_fuel_kg_s"])
        require(all(isinstance(v, float) and math.isfinite(v) for v in u0),
                f"initial_tps_pct/initial_fuel_kg_s must be finite numbers, got {u0}")
        self.idle = self.plant.u_min
        # plant time = the clock's t_ns * 1e-9 (so the scenario time t - t_start is computed
        # exactly as fan_sim computes it); the scenario clock waits for the profile's start
        self.plant.scenario_t0 = math.inf
        self.t_ns = self.get_clock().now().nanoseconds // STEP_QUANTUM_NS * STEP_QUANTUM_NS
        self.t0_ns = self.t_ns
        self.plant.reset(u0, t=self.t_ns * 1e-9)
        self.u = self.plant.clamp(u0)[0]
        self.rng = np.random.default_rng(int(p["seed"]))
        self.bi = load_interface()
        self.guard = InputGuard(self.bi, log=self.get_logger().warning)  # commands: no stamp
        self.pubs = {t.name: self.create_publisher(self.bi.msg_type(t.name), t.name,
                                                   self.bi.qos(t.name, p["lockstep"]))
                     for t in self.bi.by_direction("bench_to_controller")
                     if t.name != "/dfls/fan/thrust"}
        internal = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)  # lossless
        self.fan_pub = self.create_publisher(JointState, FAN_SHAFT_TOPIC, internal)
        self.truth_pub = self.create_publisher(JointState, TRUTH_TOPIC, internal)
        cmd = "/dfls/cmd/actuators"
        self.create_subscription(Float64MultiArray, cmd, self.command_callback,
                                 self.bi.qos(cmd))
        self.diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.profile_start_ns: int | None = None
        if self.plant.drift is not None:
            self.create_subscription(Header, PROFILE_START_TOPIC, self.start_callback,
                                     QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                                                durability=DurabilityPolicy.TRANSIENT_LOCAL))
        self.counts = {"commands": 0, "rejected_commands": 0, "clamped_commands": 0,
                       "watchdog_trips": 0, "lockstep_missed_commands": 0,
                       "lockstep_prepared_samples": 0, "lockstep_prepare_mismatches": 0,
                       "lockstep_prepare_redone": 0, "lockstep_ticks_ahead": 0,
                       "sampling_alignments": 0}
        self.watchdog_tripped = True  # idle until the first valid command
        self.last_cmd_ns: int | None = None
        # plant time moves in whole STEP_QUANTUM_NS from a start on that grid, so the sample
        # taken when the timer fires at k / rate + delay is stamped exactly k / rate (a start
        # off the grid would stamp some samples just *before* their instant, and the
        # controller would wait for the next one: a period 50 ms late): self.t_ns above
        self.dt_ns = int(round(1e9 / p["publish_rate_hz"]))
        self.awaiting_command = False
        self.ticks = 0
        self.tick_ns = self.t_ns    # lockstep: the newest tick (the plant may be prepared ahead)
        self.tick_step_ns = 0       # and its distance from the one before
        self.prepared: deque = deque()  # lockstep: (sample ns, its messages, output) built ahead
        self._undo: tuple | None = None  # lockstep: the state before the preparation
        self._prep_u: tuple[float, float] | None = None  # and the command it assumed
        # lockstep, work ahead: the tick whose prepared samples are out before its /clock, the
        # newest of them (for /diagnostics once the tick comes), whether the command for that
        # tick came before its /clock too, and whether this tick began with a missed command
        # (then the preparation is held: a late command may be followed by the tick's own)
        self.ahead_ns: int | None = None
        self._ahead_out: tuple[int, object] | None = None
        self.command_ahead = False
        self._hold_ahead = False
        self._hold_next = False  # a repeated tick holds the work ahead of the next one too
        self.rt_prepared: tuple[int, list, object] | None = None  # real time: the next instant
        self.sent: list = []
        self.sent_out: tuple[int, object] | None = None  # the newest published sample's output
        if p["lockstep"]:  # acks + tick ledger of every sample topic (recorder: lossless)
            self.lockstep = LockstepParticipant(
                self, [*self.pubs.values(), self.fan_pub, self.truth_pub])
            follow_clock(self, self.clock_callback, internal)
        else:
            # phase-lock the sample instants to the period grid of the clock (k / rate), so a
            # controller on the 0.1 s grid gets a fresh sample right after each of its instants
            # (GridTimer: the phase of its creation, a few us; aligned again after a clock step)
            self.grid = GridTimer(self, self.dt_ns, self.timer_callback, ALIGN_TOLERANCE_NS)
            self.publish(self.t_ns)
        self.create_timer(1.0, self.diagnostics_callback)
        self.get_logger().info(
            f"engine_sim up: {params.source}, start u={self.u}, "
            f"{'lockstep' if p['lockstep'] else 'free-running'} at {p['publish_rate_hz']} Hz")

    def start_callback(self, msg: Header) -> None:
        """The reference profile started: the scenario clock's zero."""
        self.profile_start_ns = stamp_to_ns(msg.stamp)
        self.plant.scenario_t0 = self.profile_start_ns * 1e-9

    # -- commands ------------------------------------------------------------------------
    def command_callback(self, msg: Float64MultiArray) -> None:
        decoded = self.guard.decode("/dfls/cmd/actuators", msg)
        if decoded is None:  # counted (by reason) and logged by the guard
            self.counts["rejected_commands"] += 1
            return
        data = decoded.signals["throttle_cmd"], decoded.signals["fuel_flow_cmd"]
        (tps, fuel), clamped = self.plant.clamp((100.0 * data[0], data[1]))
        self.counts["commands"] += 1
        self.counts["clamped_commands"] += int(clamped)
        self.u = (tps, fuel)
        # the command's time for the watchdog: the newest published sample's (in real time
        # the plant may already be prepared up to the next instant, up to 50 ms ahead of the
        # command's arrival: that would delay the watchdog by as much)
        self.last_cmd_ns = self.tick_ns if self.p["lockstep"] else (
            self.sent_out[0] if self.sent_out is not None else self.t_ns)
        self.watchdog_tripped = False
        if self.awaiting_command:
            self.awaiting_command = False
            self._acknowledge()
        elif self.ahead_ns is not None:
            # the command for the tick whose samples are already out (the controller ran on
            # them before /clock reached that tick): acknowledged when the tick comes
            self.command_ahead = True
            self.last_cmd_ns = self.ahead_ns
        elif self.prepared and self._undo is not None and self.u != self._prep_u:
            # another command for a tick already acknowledged (e.g. a late one after an
            # acknowledgement timeout, then this tick's own): the prepared samples assumed the
            # first; without preparation the step at the next tick would take this one, so
            # undo the preparation and prepare again with it
            self._rollback()
            self.counts["lockstep_prepare_redone"] += 1
            self._prepare()

    def applied_input(self) -> tuple[float, float]:
        """The command in force, or idle if the command watchdog has tripped."""
        timeout_ns = int(self.p["command_timeout_s"] * 1e9)
        if (not self.watchdog_tripped and self.last_cmd_ns is not None
                and self.t_ns - self.last_cmd_ns > timeout_ns):
            self.watchdog_tripped = True
            self.counts["watchdog_trips"] += 1
            self.get_logger().warn("no valid actuator command for "
                                   f"{self.p['command_timeout_s']} s: idle")
        return self.idle if self.watchdog_tripped else self.u

    # -- stepping --------------------------------------------------------------------------
    def advance_to(self, t_ns: int) -> None:
        """Integrate up to t_ns in whole multiples of STEP_QUANTUM_NS (the remainder is carried
        to the next call, so plant time never drifts from the clock): the plant's exact
        fuel-path propagators are cached per step length, and timer jitter would otherwise
        make every step length new."""
        u = self.applied_input()
        step_ns = (t_ns - self.t_ns) // STEP_QUANTUM_NS * STEP_QUANTUM_NS
        if step_ns > 0:
            self.plant.step(u, step_ns * 1e-9, t_end=(self.t_ns + step_ns) * 1e-9)
            self.t_ns += step_ns

    def timer_callback(self) -> None:
        now = self.get_clock().now().nanoseconds
        rt = self.rt_prepared
        self.rt_prepared = None
        if rt is not None and rt[0] == self.t_ns and now >= rt[0]:
            # the instant's sample, built after the mid-period one (below): only published
            # here (stamped at its instant, as the plant was there, however late the wake-up)
            self._send(rt[1], rt[2], rt[0])
        else:
            self.advance_to(now)
            self.publish(self.t_ns)
        nxt = (self.t_ns // self.dt_ns + 1) * self.dt_ns
        if nxt % CONTROL_PERIOD_NS == 0:
            # preparation: the plant step up to the next control instant and that sample's
            # messages are computed now, not when the sample is due, so the sample the
            # controller waits for goes out without the step's ~0.4 ms and the messages'
            # ~0.1 ms. Its input is known: the next command follows that instant. (A command
            # more than half a period late then takes effect from that instant instead of
            # from this sample.) The same steps and noise draws in the same order.
            self.advance_to(nxt)
            if self.t_ns == nxt:
                msgs, out = self._build(nxt)
                # the fan shaft sample goes out now, ahead of its instant: fan_sim computes
                # the force meter's reading now and publishes it at the instant itself (its
                # own grid timer), so the thrust no longer waits for this node's wake-up and
                # a second hop (issue 16: the fan_sim hop was ~0.5-1 ms of every period)
                fan_pub, fan_msg = msgs[0]
                fan_pub.publish(fan_msg)
                self.rt_prepared = (nxt, msgs[1:], out)

    def clock_callback(self, msg: Clock) -> None:
        """Lockstep tick: step to the new time, publish, acknowledge (after the command if
        this is a control instant). A tick that comes while a command is still awaited means
        sim_clock gave up waiting: the missing command is counted, the old one stays."""
        t_ns = stamp_to_ns(msg.clock)
        if t_ns < self.tick_ns:
            return
        if t_ns == self.tick_ns and self.ticks > 0:
            # sim_clock repeats a tick it has no acknowledgement for (a sample or the command
            # was not matched yet): send the identical messages again, or the ack
            if self.awaiting_command:
                self.republish()
                # the controller answers repeated samples by resending its command, which may
                # come after this tick's own, even after the next tick's /clock: not taken for
                # the next tick's (work ahead held this tick and the next, so a resend taken
                # as the next tick's command only prepares, and the tick's own redoes it)
                self._hold_ahead = self._hold_next = True
            else:
                self.ready(t_ns)
            return
        # held: this tick begins with a missed command, or follows a repeated tick
        self._hold_ahead, self._hold_next = self.awaiting_command or self._hold_next, False
        if self.awaiting_command:
            self.counts["lockstep_missed_commands"] += 1
            self.awaiting_command = False
        self.ticks += 1
        self.tick_step_ns = t_ns - self.tick_ns if self.ticks > 1 else 0
        ahead, self.ahead_ns = self.ahead_ns, None
        if ahead == t_ns:  # its samples went out ahead, after the previous tick's command
            self.sent_out = self._ahead_out
        else:
            if ahead is not None:  # cannot happen with a clock stepping by the control period
                self.counts["lockstep_prepare_mismatches"] += 1
                self.get_logger().error(f"lockstep: samples published ahead for {ahead} ns, "
                                        f"tick is {t_ns} ns (the run is not repeatable)")
                self.command_ahead = False
            # one tick may span several sensor periods: publish every sample in between (the
            # sensor streams keep their rate; the clock only steps as often as it must)
            first = self.tick_ns + self.dt_ns if self.ticks > 1 else t_ns
            last = self.tick_ns
            for sample_ns in range(first, t_ns + 1, self.dt_ns):
                self._send(*self._sample(sample_ns), sample_ns)
                last = sample_ns
            if last != t_ns:  # a tick off the sample grid
                self._send(*self._sample(t_ns), t_ns)
        self.tick_ns = t_ns
        self._undo = None  # the preparation (if any) is published: nothing to undo
        if t_ns % CONTROL_PERIOD_NS == 0:
            if self.command_ahead:  # its command is here already
                self.command_ahead = False
                self._acknowledge()
            else:
                self.awaiting_command = True
        else:
            self.ready(t_ns)

    def ready(self, t_ns: int) -> None:
        self.get_logger().debug(f"ready {t_ns}")
        self.lockstep.done(t_ns)

    def publish(self, t_ns: int) -> None:
        """Publish the sample at t_ns (the plant's state now), the fan shaft first: the force
        meter (fan_sim) derives the thrust from it, and that second hop is the longest path to
        the controller, so it goes out before the other messages are even built."""
        self.sent = []
        out = self.plant.output()
        for pub, msg in self._messages(t_ns, out):
            pub.publish(msg)
            self.sent.append((pub, msg))
        self.sent_out = (t_ns, out)

    def _send(self, messages: list, out: object, t_ns: int) -> None:
        for pub, msg in messages:
            pub.publish(msg)
        self.sent = messages
        self.sent_out = (t_ns, out)

    def _build(self, t_ns: int) -> tuple[list, object]:
        """The sample's messages at the plant's current state, and its output."""
        out = self.plant.output()
        return list(self._messages(t_ns, out)), out

    def _messages(self, t_ns: int, out):
        """The sample's messages for the plant output ``out`` at t_ns, in publication order
        (a generator: each is built when it is asked for)."""
        fan = JointState()
        fan.header.stamp.sec, fan.header.stamp.nanosec = divmod(t_ns, 1_000_000_000)
        fan.header.frame_id = "fan_shaft"
        fan.name = ["fan"]
        fan.velocity = [out.fan_speed]
        yield self.fan_pub, fan
        n = self.rng.standard_normal(4) * (self.p["noise_speed_rad_s"], self.p["noise_torque_nm"],
                                           self.p["noise_lambda"], self.p["noise_pressure_pa"])
        lam_read = self.plant.measure(out.thrust, out.lambda_)[1]  # lambda sensor error
        values = {
            "/dfls/engine/shaft": {"engine_speed": out.engine_speed + n[0],
                                   "engine_torque": out.engine_torque + n[1]},
            "/dfls/engine/lambda": {"lambda": lam_read + n[2]},
            "/dfls/engine/actuators": {"throttle_actual": out.throttle / 100.0,
                                       "fuel_flow_actual": out.fuel_flow},
            # the controller does not read it: after the three topics it waits for
            "/dfls/engine/manifold_pressure": {"manifold_pressure": out.manifold_pressure + n[3]},
        }
        for topic, vals in values.items():
            yield self.pubs[topic], self.bi.encode(topic, vals, t_ns)
        truth = JointState()
        truth.header = fan.header
        truth.name = list(TRUTH_NAMES)
        truth.position = [out.engine_speed, out.engine_torque, out.lambda_, out.thrust,
                          out.throttle, out.fuel_flow, out.manifold_pressure]
        yield self.truth_pub, truth

    def _sample(self, t_ns: int) -> tuple[list, object]:
        """Lockstep: the sample at t_ns (messages, output), prepared earlier
        (:meth:`_prepare`) or now."""
        if self.prepared:
            if self.prepared[0][0] == t_ns:
                self.counts["lockstep_prepared_samples"] += 1
                return self.prepared.popleft()[1:]
            # cannot happen with a clock stepping by the control period (the only case that
            # is prepared); the plant is then ahead of this sample: say so, loudly
            self.counts["lockstep_prepare_mismatches"] += 1
            self.get_logger().error(f"lockstep: prepared sample {self.prepared[0][0]} ns, "
                                    f"tick wants {t_ns} ns (the run is not repeatable)")
            self.prepared.clear()
        self.advance_to(t_ns)
        return self._build(t_ns)

    def _snapshot(self) -> tuple:
        """What a preparation changes: the plant (and its engine's drift constants), the
        noise generator, plant time and the command watchdog (all rebound, never mutated in
        place, so shallow copies hold them)."""
        return (dict(self.plant.__dict__), dict(self.plant.engine.__dict__),
                self.rng.bit_generator.state, self.t_ns, self.watchdog_tripped,
                self.counts["watchdog_trips"])

    def _rollback(self) -> None:
        plant, engine, rng, t_ns, tripped, trips = self._undo
        self.plant.__dict__.update(plant)
        self.plant.engine.__dict__.update(engine)
        self.rng.bit_generator.state = rng
        self.t_ns, self.watchdog_tripped = t_ns, tripped
        self.counts["watchdog_trips"] = trips
        self.prepared.clear()
        self._undo = None

    def _prepare(self) -> None:
        """Lockstep, once the command for the tick has arrived and the tick is acknowledged:
        step the plant and build the samples up to the next control instant, while the clock
        collects the other acknowledgements (the next tick then only publishes them). Their
        input is this command: the next one comes after that instant. The same plant steps
        and random draws in the same order as at the tick, so the messages are identical.
        Only while the clock steps by the control period, and with a drift scenario only once
        the profile's start (the scenario clock) is known."""
        if self.tick_step_ns != CONTROL_PERIOD_NS or (self.plant.drift is not None
                                                      and self.profile_start_ns is None):
            return
        if not self.prepared:
            self._undo, self._prep_u = self._snapshot(), self.u
        s = (self.prepared[-1][0] if self.prepared else self.tick_ns) + self.dt_ns
        while s <= self.tick_ns + CONTROL_PERIOD_NS:
            self.advance_to(s)
            self.prepared.append((s, *self._build(s)))
            s += self.dt_ns

    def _acknowledge(self) -> None:
        """Lockstep: the command for the current tick is here: acknowledge the tick and
        prepare the next one's samples; publish them at once (work ahead) where allowed."""
        if not self._run_ahead():
            self.ready(self.tick_ns)
            self._prepare()

    def _run_ahead(self) -> bool:
        """Lockstep, once the command for tick t has arrived: step the plant to the next tick
        and publish its samples now, not when its /clock comes, so fan_sim and the controller
        work on them while the clock collects the other acknowledgements (the tick's chain
        loses the clock -> engine hop). The messages are the ones the tick would publish (the
        same steps and noise draws in the same order); the ledger of t is marked before them,
        so they count in the next tick's and log at that tick. Order: each fan shaft sample as
        soon as the plant is there (fan_sim's hop is the longest path to the controller), the
        contract samples, then the acknowledgement and ledger of t, then the truth.
        Not after a tick that began with a missed command (a late command may then be
        followed by the tick's own, and the preparation must stay undoable), nor after a
        repeated tick whose samples were sent again (the controller resends its command for
        them: it must not pass for the next tick's, commands carry no stamp), nor where
        :meth:`_prepare` would not prepare. -> whether it ran (and acknowledged t)."""
        t = self.tick_ns
        nxt = t + CONTROL_PERIOD_NS
        if self._hold_ahead or self.prepared or self.tick_step_ns != CONTROL_PERIOD_NS or (
                self.plant.drift is not None and self.profile_start_ns is None):
            return False
        self.lockstep.mark(t)  # everything out so far is tick t's
        contract, truths, last = [], [], None
        for s in range(t + self.dt_ns, nxt + 1, self.dt_ns):
            self.advance_to(s)
            msgs, out = self._build(s)
            fan_pub, fan_msg = msgs[0]
            fan_pub.publish(fan_msg)
            contract += msgs[1:-1]
            truths.append(msgs[-1])
            last = (s, msgs, out)
            self.counts["lockstep_prepared_samples"] += 1
        for pub, msg in contract:
            pub.publish(msg)
        self.lockstep.mark(nxt)  # (before t's ledger: it must not count them as t's)
        self.ready(t)
        for pub, msg in truths:
            pub.publish(msg)
        if last is not None:
            self.sent, self._ahead_out = last[1], (last[0], last[2])
        self.ahead_ns = nxt
        self._undo = None  # published: nothing to undo
        self.counts["lockstep_ticks_ahead"] += 1
        return True

    def republish(self) -> None:
        """(Re)send the messages of the current sample (identical on a repeated tick)."""
        for pub, msg in self.sent:
            pub.publish(msg)

    def diagnostics_callback(self) -> None:
        level, msg = DIAG_OK, "running"
        if self.watchdog_tripped:
            level, msg = DIAG_WARN, "idle: no valid actuator command"
        if self.counts["rejected_commands"]:
            level = max(level, DIAG_WARN)
        # the newest published sample, not the plant itself: that may be prepared ahead
        t_ns, out = self.sent_out if self.sent_out is not None else (self.t_ns,
                                                                    self.plant.output())
        if not self.p["lockstep"]:
            self.counts["sampling_alignments"] = self.grid.alignments
        values = dict(self.counts)
        values.update(self.guard.rejects.diagnostics())
        values.update(tps_pct=out.throttle, fuel_kg_s=out.fuel_flow, thrust_n=out.thrust,
                      plant_time_s=(t_ns - self.t0_ns) * 1e-9)
        if self.plant.drift is not None:  # the scenario's drift in force (non-neutral ones)
            started = self.profile_start_ns is not None
            values["scenario_time_s"] = ((t_ns - self.profile_start_ns) * 1e-9 if started
                                         else "not started")
            dv = self.plant.drift_values(t_ns * 1e-9)
            for name, v in dv._asdict().items():
                if v != NEUTRAL._asdict()[name]:
                    values[f"drift.{name}"] = v
        self.diag_pub.publish(diagnostics_cdr(self.get_clock().now().nanoseconds,
                                              [(level, "engine_sim", msg, "dfls", values)]))


def main(args: list[str] | None = None) -> int:
    return run_node(EngineSim, args)


if __name__ == "__main__":
    raise SystemExit(main())
