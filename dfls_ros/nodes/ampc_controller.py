"""``ampc_controller``: the RBF-LPV adaptive MPC (or a baseline) at 10 Hz on the bench contract.

Reads only bench-interface topics (shaft, lambda, force meter, the bench's applied inputs,
reference preview), publishes ``/dfls/cmd/actuators``, ``/dfls/controller/prediction`` and
``/diagnostics``. The applied inputs (``use_applied_input``) stand in for u(t-1), so a bench
that did not follow the last command (disarmed, watchdog, rate limits) causes no wind-up.

Timing: control instants are the 0.1 s grid of the node clock. A period runs as soon as every
sensor has a sample stamped at or after the instant (lowest sensor-to-command latency), or
``max_wait_s`` after the instant with the latest samples (a slow sensor cannot stall control);
with ``align_to_samples``, as soon as the samples the bench's measured sample grid expects are
overdue (``sample_deadline_guard_s``; dfls_ros/drivers/sample_clock.py, docs/bench_protocol.md).
With ``lockstep`` (sim time) it waits for the full set, so runs are repeatable.

Safety: a sensor older than ``stale_periods`` periods, non-finite or outside the plausible
range, or a missing/stale reference, puts the command at the safe state (idle throttle, minimum
fuel) with diagnostics ERROR; the controller restarts from idle by itself when valid data
returns. Whatever it receives, it never publishes a NaN or out-of-limit command.

Every message goes through :class:`dfls_ros.interface.InputGuard` first: one that does not
decode to valid signals (missing or short arrays, wrong names, non-finite or outside the
contract's range, a stamp out of order, stale or in the future) is dropped, counted per topic
and reason (``rejected_messages``, ``rejections`` in ``/diagnostics``) and logged at a bounded
rate; the period then works with the newest valid sample (until it is stale).
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
import yaml
from diagnostic_msgs.msg import DiagnosticArray

from dfls_ros.drivers.sample_clock import SampleDeadlines
from dfls_ros.interface import InputGuard, load_interface
from dfls_ros.nodes.common import (
    DIAG_ERROR,
    DIAG_OK,
    DIAG_WARN,
    DflsNode,
    ParameterError,
    declare,
    diagnostics_cdr,
    reject_unknown,
    require,
    require_nonneg,
    require_positive,
    run_node,
)
from dfls_ros.nodes.sim_clock import LockstepParticipant
from dfls_ros.paths import config_file

SENSORS = ("/dfls/engine/shaft", "/dfls/engine/lambda", "/dfls/fan/thrust")
ACTUATORS = "/dfls/engine/actuators"  # the bench's applied inputs (use_applied_input)
# plausible applied inputs: throttle fraction, fuel flow [kg/s]; outside -> invalid input
APPLIED_LIMITS = {"throttle_actual": (0.0, 1.0), "fuel_flow_actual": (0.0, 0.05)}
FOLLOW_TOL = np.array([0.01, 1e-6])  # applied input = a command [TPS %, kg/s] (align_to_samples)
REFERENCE = "/dfls/reference"
COMMAND = "/dfls/cmd/actuators"
PREDICTION = "/dfls/controller/prediction"
LOCKSTEP_HISTORY = 10  # lockstep: publisher history of the command and prediction (_out_qos)

PARAMS = {
    "controller": ("ampc", "ampc | ampc-paper | ampc-speed | linear-mpc | linear-mpc-paper | "
                           "sl-mpc | pi-lut"),
    "ampc_config": ("ampc.yaml", "AMPC settings file (relative to config/ or absolute)"),
    "period_s": (0.1, "control period [s] (the RBF network's sampling interval)"),
    "stale_periods": (3.0, "a sensor older than this many periods is stale"),
    "max_wait_s": (0.08, "run a period this long after the instant even if a sensor is late "
                         "(> one sensor period, so the fresh sample normally triggers it)"),
    "reference_timeout_s": (1.0, "reference preview older than this -> safe state [s]"),
    "lockstep": (False, "sim-time lockstep: wait for every sensor stamped at the instant"),
    "initial_tps_pct": (5.0, "input held before the first solve; linear MPC operating point"),
    "initial_fuel_kg_s": (0.0011, "input held before the first solve [kg/s]"),
    "use_applied_input": (True, "u(t-1) is the input the bench reports on "
                                "/dfls/engine/actuators, not the last command: bumpless when "
                                "the bench did not follow (disarmed, watchdog, rate limits)"),
    # the tuning knobs of eq. (16), defaults from ampc_config (ROS values override)
    "mpc.epsilon": (float("nan"), "weight on output tracking, eq. (16) (nan = from file)"),
    "mpc.xi": (float("nan"), "weight on input increments, eq. (16) (nan = from file)"),
    "mpc.n2": (0, "prediction horizon N2 (0 = from file)"),
    "mpc.nc": (0, "control horizon Nc (0 = from file)"),
    "estimator.enabled": ("", "'true'/'false' offset-free estimator ('' = from file)"),
    "adaptation.enabled": ("", "'true'/'false' online model adaptation ('' = from file)"),
    "align_to_samples": (True, "real time: a period steps from its sample's instant (the "
                               "reference from the sample's stamp: a bench sampling on its own "
                               "clock) and from the model's prediction when no newer sample "
                               "came (lost or late); not in lockstep, nor with adaptation"),
    "sample_deadline_guard_s": (0.002, "align_to_samples: a late period runs once the samples "
                                       "its instant expects are overdue on the bench's measured "
                                       "grid (stamp phase + p95 of the recent delays + this), "
                                       "max_wait_s at the latest or while the grid is unknown; "
                                       "< 0: max_wait_s only"),
    "solver_time_budget": (1.0, "real time only: fraction of the control period one OSQP "
                                "solve may take on the wall clock (a solve stopped by it falls "
                                "back to the shifted plan, counted); off in sim time, where the "
                                "wall clock must not change results"),
}


class AmpcController(DflsNode):
    def __init__(self) -> None:
        super().__init__("ampc_controller")
        self.p = p = declare(self, PARAMS)
        reject_unknown(self)
        require_positive(p, "period_s", "stale_periods", "reference_timeout_s")
        require_nonneg(p, "max_wait_s")  # finite: inf/NaN reach int(x * 1e9) in _schedule
        require(math.isfinite(p["sample_deadline_guard_s"]),
                f"parameter 'sample_deadline_guard_s' must be a finite number (< 0: off), got "
                f"{p['sample_deadline_guard_s']!r}")
        self.cfg = self._load_config()
        self.idle = np.array(self.cfg.mpc.u_min, dtype=float)
        self.u_min = np.array(self.cfg.mpc.u_min, dtype=float)
        self.u_max = np.array(self.cfg.mpc.u_max, dtype=float)
        u0 = np.array([p["initial_tps_pct"], p["initial_fuel_kg_s"]], dtype=float)
        require(bool(np.all(np.isfinite(u0))), "initial input must be finite")
        self.u0 = np.clip(u0, self.u_min, self.u_max)
        self.n2 = int(self.cfg.mpc.n2)
        self.period_ns = int(round(p["period_s"] * 1e9))
        self.ctl: Any = None
        if p["controller"] not in ("linear-mpc", "linear-mpc-paper"):
            self.ctl = self._make_controller(None)  # fail fast on a bad model/config
        self.bi = load_interface()
        # lockstep: the clock is driven from outside, so stamps are not compared with it
        self.guard = InputGuard(self.bi, log=self.get_logger().warning,
                                clock_ns=None if p["lockstep"] else
                                (lambda: self.get_clock().now().nanoseconds))
        self.latest: dict[str, tuple[int, dict[str, float], int]] = {}
        self.sensors = SENSORS + ((ACTUATORS,) if p["use_applied_input"] else ())
        self.limits = {**self.cfg.measurement_limits,
                       **(APPLIED_LIMITS if p["use_applied_input"] else {})}
        self.applied: np.ndarray | None = None  # the bench's applied input of this period
        for topic in self.sensors:
            self.create_subscription(self.bi.msg_type(topic), topic,
                                     lambda msg, t=topic: self.sensor_callback(t, msg),
                                     self.bi.qos(topic, p["lockstep"]))
        self.refs: list[tuple[int, np.ndarray, np.ndarray]] = []  # recent previews by stamp
        self.create_subscription(self.bi.msg_type(REFERENCE), REFERENCE,
                                 self.reference_callback, self.bi.qos(REFERENCE))
        self.cmd_pub = self.create_publisher(self.bi.msg_type(COMMAND), COMMAND,
                                             self._out_qos(COMMAND))
        self.pred_pub = self.create_publisher(self.bi.msg_type(PREDICTION), PREDICTION,
                                              self._out_qos(PREDICTION))
        self.diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.next_tick_ns: int | None = None
        self.last_done_ns = -1
        self.last_cmd_msg: Any = None
        self.period_start_ns = 0
        self.pending: list[tuple[int, dict]] = []  # lockstep periods waiting for a preview
        self._prepared: tuple[int, Any, tuple] | None = None  # real time: (t, refs, preview)
        self.by_stamp: dict[str, dict[int, tuple[int, dict[str, float], int]]] = {}
        self.mode = "starting"
        self.counts = {"periods": 0, "waiting_periods": 0, "safe_periods": 0,
                       "stale_inputs": 0, "invalid_inputs": 0, "reference_faults": 0,
                       "late_periods": 0, "skipped_periods": 0, "predicted_periods": 0,
                       "unaligned_periods": 0}
        self.state_ns: int | None = None  # align_to_samples: the last period's state instant
        self.sent_u: list[np.ndarray] = []  # the last two commands [TPS %, kg/s]
        self.last = {"solve_ms": float("nan"), "latency_ms": float("nan"),
                     "input_delay_ms": float("nan"), "qp_status": "",
                     "reason": ""}
        if not p["lockstep"]:
            self.create_timer(p["period_s"] / 5.0, self.timer_callback)
        # align_to_samples: the measured sample grid (stamps that are sample instants), and
        # with sample_deadline_guard_s a one-shot timer at the deadline
        self.late_ns = self.wait_ns = 0
        self.deadlines, self.deadline_timer = None, None
        if not p["lockstep"] and p["align_to_samples"]:
            self.deadlines = SampleDeadlines(self.sensors)
            if p["sample_deadline_guard_s"] >= 0:
                self.deadline_timer = self.create_timer(p["period_s"], self._deadline_callback)
                self.deadline_timer.cancel()
        # lockstep: tick ledger of the command and prediction (the recorder's completeness)
        self.lockstep = LockstepParticipant(
            self, [self.cmd_pub, self.pred_pub], ack=False,
            works_at=lambda t: t % self.period_ns == 0) if p["lockstep"] else None
        self.get_logger().info(f"ampc_controller up: controller={p['controller']}, "
                               f"N2={self.n2}, Nc={self.cfg.mpc.nc}, "
                               f"estimator={'on' if self.cfg.estimator.enabled else 'off'}, "
                               f"adaptation={'on' if self.cfg.adaptation.enabled else 'off'}")

    def _out_qos(self, topic: str) -> Any:
        """The contract's QoS; in lockstep with a history of LOCKSTEP_HISTORY: engine_sim
        publishes a tick's samples as soon as it has the previous command, so the command and
        prediction of period k go out while the recorder may not have taken those of k - 1
        (it has those of k - 2: the samples of k follow the clock's tick k - 1, which follows
        the recorder's acknowledgement of k - 2). A reliable keep-last(1) writer would drop a
        message not yet taken; two suffice, more cost nothing at one message per tick."""
        qos = self.bi.qos(topic)
        if self.p["lockstep"]:
            qos.depth = max(qos.depth, LOCKSTEP_HISTORY)
        return qos

    # -- configuration -------------------------------------------------------------------
    def _load_config(self):
        from dfls_ros.control.ampc import AMPCConfig

        path = config_file(self.p["ampc_config"]) if not self.p["ampc_config"].startswith(
            "/") else self.p["ampc_config"]
        try:
            data = yaml.safe_load(open(path, encoding="utf-8")) or {}
        except (OSError, yaml.YAMLError) as exc:
            raise ParameterError(f"ampc_config {path}: {exc}") from None
        flat: dict[str, Any] = {}
        for key in ("mpc.epsilon", "mpc.xi"):
            if math.isfinite(self.p[key]):
                require(self.p[key] >= 0.0, f"{key} must be >= 0")
                flat[key] = float(self.p[key])
        for key in ("mpc.n2", "mpc.nc"):
            if self.p[key]:
                require(self.p[key] > 0, f"{key} must be > 0")
                flat[key] = int(self.p[key])
        est = str(self.p["estimator.enabled"]).lower()
        require(est in ("", "true", "false"), "estimator.enabled must be '', 'true' or 'false'")
        if est:
            flat["estimator.enabled"] = est == "true"
        adapt = str(self.p["adaptation.enabled"]).lower()
        require(adapt in ("", "true", "false"),
                "adaptation.enabled must be '', 'true' or 'false'")
        if adapt:
            flat["adaptation.enabled"] = adapt == "true"
        budget = float(self.p["solver_time_budget"])
        require(0.0 <= budget <= 1.0, "solver_time_budget must be in [0, 1]")
        sim_time = bool(self.get_parameter("use_sim_time").value)
        flat["mpc.time_budget"] = 0.0 if sim_time else budget
        try:
            data = {**data, **flat}
            return AMPCConfig.from_dict(data)
        except (ValueError, TypeError) as exc:
            raise ParameterError(f"ampc_config {path}: {exc}") from None

    def _make_controller(self, x0: np.ndarray | None):
        from dfls_ros.control.baselines import CONTROLLERS, make_controller

        name = self.p["controller"]
        require(name in CONTROLLERS and name != "nmpc",
                f"controller '{name}' unknown; choose from {sorted(set(CONTROLLERS) - {'nmpc'})}")
        try:
            ctl = make_controller(name, self.cfg, x0=x0, u0=self.u0)
        except (OSError, ValueError) as exc:
            raise ParameterError(f"controller '{name}': {exc}") from None
        ctl.reset(self.u0)
        return ctl

    # -- inputs --------------------------------------------------------------------------
    def sensor_callback(self, topic: str, msg: Any) -> None:
        decoded = self.guard.decode(topic, msg)
        if decoded is None:
            return  # counted and logged by the guard; the newest valid sample stays
        values = decoded.signals
        stamp = decoded.stamp_ns if decoded.stamp_ns is not None else \
            self.get_clock().now().nanoseconds
        self.latest[topic] = (stamp, values, self.get_clock().now().nanoseconds)
        if self.deadlines is not None:
            self.deadlines.observe(topic, stamp, self.latest[topic][2])
        self.get_logger().debug(f"{topic} @ {stamp}")
        if self.p["lockstep"]:
            # samples of an instant may arrive interleaved with the next ones (separate
            # writers): keep the last few per stamp and run when every sensor has this one
            recent = self.by_stamp.setdefault(topic, {})
            recent[stamp] = self.latest[topic]
            while len(recent) > 8:
                del recent[min(recent)]
            if stamp % self.period_ns != 0:
                return
            if not all(stamp in self.by_stamp.get(t, {}) for t in self.sensors):
                return
            if stamp > self.last_done_ns and all(stamp != p[0] for p in self.pending):
                # the period reads the samples of its own instant; lockstep waits for every
                # input, the reference preview too, so periods may queue until it comes
                self.pending.append((stamp, {t: self.by_stamp[t][stamp] for t in self.sensors}))
                self._run_pending()
            elif stamp == self.last_done_ns and self.last_cmd_msg is not None:
                self.cmd_pub.publish(self.last_cmd_msg)  # a repeated tick: same command
                self.lockstep.progress(stamp)
        else:
            self._maybe_run(late=False)

    def reference_callback(self, msg: Any) -> None:
        decoded = self.guard.decode(REFERENCE, msg)
        if decoded is None:
            return
        ref = (int(decoded.stamp_ns or 0), decoded.times, decoded.values)
        self.refs = [r for r in self.refs if r[0] < ref[0]][-4:] + [ref]  # by stamp, last 5
        if self.p["lockstep"]:
            self._run_pending()
        elif self.next_tick_ns is not None:
            self._prepare(self.next_tick_ns)

    def _prepare(self, t_ns: int) -> None:
        """Real time: the preview of the period at t_ns, computed before its samples arrive
        (after the previous period, again when a newer preview comes), so it is off the path
        from the sample to the command. Used only if no preview came in between."""
        self._prepared = (t_ns, self.refs, self._preview(t_ns))

    def _preview_for(self, t_ns: int) -> tuple[np.ndarray | None, str]:
        p = self._prepared
        if p is not None and p[0] == t_ns and p[1] is self.refs:
            return p[2]
        return self._preview(t_ns)

    def _run_pending(self) -> None:
        """Lockstep: run the queued periods, in order, as far as the preview allows. A period
        that no preview can serve any more (all previews start after its horizon's first
        point; previews only get newer) is dropped and counted, so the queue cannot stall."""
        while self.pending:
            t = self.pending[0][0]
            preview = self._preview(t)
            if preview[0] is None:
                first = t + self.period_ns
                if not (self.refs and min(r[1][0] for r in self.refs if len(r[1])) > first):
                    return
                self.pending.pop(0)
                self.counts["skipped_periods"] += 1
                self.get_logger().warn(f"no reference preview for the period at {t} ns: "
                                       "skipped", throttle_duration_sec=2.0)
                continue
            t, samples = self.pending.pop(0)
            self.latest.update(samples)
            self.run_period(t, preview)

    def timer_callback(self) -> None:
        self._maybe_run(late=True)

    def _deadline_callback(self) -> None:
        self.deadline_timer.cancel()  # one-shot: re-armed for each period
        self._maybe_run(late=True)

    def _schedule(self, now: int) -> None:
        """The latest start of the period at next_tick_ns without all of its samples:
        max_wait_s after it (wait_ns), or when the frame the measured grid expects is overdue
        (late_ns; delay compensation steps from the prediction then: not with adaptation)."""
        tick = self.next_tick_ns
        self.late_ns = self.wait_ns = tick + int(self.p["max_wait_s"] * 1e9)
        if self.deadline_timer is None or getattr(self.ctl, "adaptation", None) is not None:
            return
        d = self.deadlines.deadline_ns(tick, int(self.p["sample_deadline_guard_s"] * 1e9))
        self.late_ns = min(self.late_ns, max(tick, d if d is not None else self.late_ns))
        self.deadline_timer.timer_period_ns = max(self.late_ns - now, 100_000)
        self.deadline_timer.reset()

    def _maybe_run(self, late: bool) -> None:
        now = self.get_clock().now().nanoseconds
        if self.next_tick_ns is None:
            self.next_tick_ns = (now // self.period_ns + 1) * self.period_ns
            self._schedule(now)
            return
        tick = self.next_tick_ns
        if now < tick:
            return
        complete = len(self.latest) == len(self.sensors) and all(
            self.latest[t][0] >= tick for t in self.sensors)
        # at the sample deadline only if the period will step from the prediction: nothing of
        # the instant came (part of a frame came: the rest is on its way, and a period on a mix
        # of old and new samples is worse) and the bench follows (else a newer sample is better)
        if complete or (late and (now >= self.wait_ns or now >= self.late_ns and
                                  self._would_predict(tick, self.state_ns,
                                                      self._latest_applied()))):
            if not complete:
                self.counts["late_periods"] += 1
            self.next_tick_ns = (now // self.period_ns + 1) * self.period_ns
            self.run_period(tick)
            self._schedule(self.get_clock().now().nanoseconds)

    def _measurement(self, now_ns: int) -> tuple[dict[str, float] | None, str]:
        stale_ns = self.p["stale_periods"] * self.period_ns
        vals: dict[str, float] = {}
        for t in self.sensors:
            if t not in self.latest:
                return None, f"no data on {t}"
            stamp, v, recv_ns = self.latest[t]
            # in lockstep the period is triggered by samples stamped at its instant, and the
            # clock is driven from outside (sim_clock, or a bag player): age is meaningless
            age = 0 if self.p["lockstep"] else now_ns - stamp
            if age > stale_ns:
                self.counts["stale_inputs"] += 1
                return None, (f"{t} is stale (newest sample {age * 1e-9:.2f} s old, received "
                              f"{(now_ns - recv_ns) * 1e-9:.2f} s ago)")
            vals.update(v)
        m = {"engine_torque": vals["engine_torque"], "engine_speed": vals["engine_speed"],
             "lambda_": vals["lambda"], "thrust": vals["thrust"]}
        if self.p["use_applied_input"]:
            m.update(throttle_actual=vals["throttle_actual"],
                     fuel_flow_actual=vals["fuel_flow_actual"])
        for k, v in m.items():
            lo, hi = self.limits[k]
            if not (math.isfinite(v) and lo <= v <= hi):
                self.counts["invalid_inputs"] += 1
                return None, f"measurement {k}={v!r} invalid (plausible {lo}..{hi})"
        if self.p["use_applied_input"]:
            self.applied = np.array([100.0 * m.pop("throttle_actual"),
                                     m.pop("fuel_flow_actual")])
        return m, ""

    def _preview(self, t_ns: int) -> tuple[np.ndarray | None, str]:
        """Reference over j = 1 .. N2 from the newest preview that starts by t + dt (a preview
        published a little ahead of the sensors, e.g. in a replayed bag, must not win)."""
        if not self.refs:
            return None, "no reference"
        want = t_ns + self.period_ns * np.arange(1, self.n2 + 1)
        usable = [r for r in self.refs if len(r[1]) and r[1][0] <= want[0]]
        if not usable:
            return None, "reference preview starts after the horizon"
        stamp, times, values = usable[-1]
        if not np.all(np.isfinite(values)):
            return None, "reference preview is not finite"
        if self.p["lockstep"]:
            if times[-1] < want[-1]:
                return None, "reference preview does not cover the horizon"
        elif t_ns - stamp > self.p["reference_timeout_s"] * 1e9:
            return None, f"reference is stale ({(t_ns - stamp) * 1e-9:.2f} s old)"
        xp = times.astype(np.float64)
        prev = np.column_stack([np.interp(want.astype(np.float64), xp, values[:, j])
                                for j in range(values.shape[1])])
        return prev, ""

    def _align(self, t_ns: int, meas: dict) -> tuple[int, tuple[dict, Any] | None]:
        """align_to_samples (real time): the instant of the state this period steps from: its
        sample's stamp; or, when the period ran late (no sample at its instant) with nothing
        newer than the last state's mid-period sample (lost, late) and the bench follows the
        commands (its applied input is one of the last two), the model's prediction one period
        after the last state (delay compensation: the command acts from about then).
        Only on stamps that are sample instants (a measured regular grid): arrival stamps
        carry the link's jitter, so the grid instant then (counted: unaligned_periods).
        -> (instant, (predicted measurement, its preview) or None)."""
        if not self.p["align_to_samples"] or self.p["lockstep"] or getattr(
                self.ctl, "adaptation", None) is not None:
            return t_ns, None
        if self.deadlines is not None and not self.deadlines.known():
            self.counts["unaligned_periods"] += 1
            return t_ns, None
        stamp = min(self.latest[t][0] for t in self.sensors)
        last, self.state_ns = self.state_ns, stamp
        if self._would_predict(t_ns, last, self.applied):
            pm = getattr(self.ctl, "predicted_measurement", lambda: None)()
            ref = self._preview(last + self.period_ns)[0] if pm is not None else None
            if ref is not None:
                self.state_ns = last + self.period_ns
                self.counts["predicted_periods"] += 1
                return self.state_ns, (pm, ref)
        return stamp, None

    def _would_predict(self, t_ns: int, last: int | None, applied: np.ndarray | None) -> bool:
        """A late period at t_ns steps from the prediction (``_align``): the bench follows (it
        applied one of the last two commands, and not merely the idle input a disarmed bench
        reports whatever it is sent), and no sensor has anything newer than the last state's
        (``last``) mid-period sample (one late sensor must not replace the fresh samples of
        the others; nothing of the instant came)."""
        if last is None or len(self.latest) < len(self.sensors):
            return False
        follows = applied is not None and any(
            bool(np.all(np.abs(applied - u) <= FOLLOW_TOL))
            and not bool(np.all(np.abs(self.idle - u) <= FOLLOW_TOL)) for u in self.sent_u)
        return follows and min(v[0] for v in self.latest.values()) < t_ns <= \
            last + 2 * self.period_ns and \
            max(v[0] for v in self.latest.values()) <= last + self.period_ns * 3 // 5

    def _latest_applied(self) -> np.ndarray | None:
        """The bench's applied input of the newest sample [TPS %, kg/s] (use_applied_input)."""
        a = self.latest.get(ACTUATORS) if self.p["use_applied_input"] else None
        return None if a is None else np.array([100.0 * a[1]["throttle_actual"],
                                                a[1]["fuel_flow_actual"]])

    # -- one control period --------------------------------------------------------------
    def run_period(self, t_ns: int,
                   preview_why: tuple[np.ndarray | None, str] | None = None) -> None:
        """One control period at instant t_ns (``preview_why``: ``_preview(t_ns)`` when the
        caller has already computed it)."""
        t0 = time.perf_counter()
        self.get_logger().debug(f"period {t_ns}")
        self.last_done_ns = t_ns
        self.counts["periods"] += 1
        now = self.get_clock().now().nanoseconds
        self.period_start_ns = now
        meas, why = self._measurement(now)
        if meas is None:
            preview, why_ref = None, ""
        else:
            preview, why_ref = preview_why if preview_why is not None else \
                self._preview_for(t_ns)
            if preview is None:
                self.counts["reference_faults"] += 1
        cmd_u, level, pred, t_pred = self.idle, DIAG_ERROR, None, t_ns
        if meas is None or preview is None:
            reason = why or why_ref
            if self.mode == "starting":  # no valid data yet: the bench idles meanwhile
                self.counts["waiting_periods"] += 1
                self.get_logger().info(f"waiting for valid data (idle command): {reason}",
                                       throttle_duration_sec=5.0)
            else:
                if self.mode != "safe":
                    self.get_logger().error(f"safe state: {reason}")
                self.mode = "safe"
                self.counts["safe_periods"] += 1
                ad = getattr(self.ctl, "adaptation", None)
                if ad is not None:  # the learnt model is kept, nothing is learnt meanwhile
                    ad.freeze("safe state")
        else:
            if self.mode != "tracking":
                self.get_logger().info("valid inputs: tracking")
                x0 = np.array([meas["engine_torque"], meas["engine_speed"], meas["lambda_"]])
                if self.ctl is None:
                    self.ctl = self._make_controller(x0)
                u_start = self.u0 if self.mode == "starting" else self.idle
                if getattr(self.ctl, "adaptation", None) is not None:
                    # back from the safe state: the bench has not changed, keep what was learnt
                    self.ctl.reset(u_start, keep_model=self.mode == "safe")
                else:
                    self.ctl.reset(u_start)
                self.state_ns = None
                self.sent_u = []  # the follow evidence starts with this tracking episode
            self.mode = "tracking"
            t_ref, predicted = self._align(t_ns, meas)
            t_pred = t_ref  # the prediction starts from the state's instant
            if predicted is not None:  # the reference from the instant of the state
                meas, preview = predicted
            else:
                if t_ref != t_ns and (aligned := self._preview(t_ref)[0]) is not None:
                    preview = aligned
                if self.applied is not None and hasattr(self.ctl, "track_applied_input"):
                    self.ctl.track_applied_input(self.applied)
            cmd = self.ctl.step(meas, preview)
            cmd_u = np.array([cmd.tps, cmd.fuel])
            reason = cmd.reason
            level = DIAG_WARN if cmd.fallback else DIAG_OK
            pred = cmd.y_pred
            res = getattr(self.ctl, "last_result", None)
            self.last["qp_status"] = str(getattr(res, "status", ""))
        if not np.all(np.isfinite(cmd_u)):  # never publish NaN, whatever happened above
            cmd_u, level, reason = self.idle, DIAG_ERROR, "non-finite command replaced by idle"
        cmd_u = np.clip(cmd_u, self.u_min, self.u_max)
        self.sent_u = [*self.sent_u[-1:], cmd_u]
        self.last_cmd_msg = self.bi.encode(COMMAND, {"throttle_cmd": cmd_u[0] / 100.0,
                                                     "fuel_flow_cmd": cmd_u[1]})
        self.cmd_pub.publish(self.last_cmd_msg)
        cmd_sent_ns = self.get_clock().now().nanoseconds
        if pred is not None and np.all(np.isfinite(pred)):
            offs = [self.period_ns * (j + 1) for j in range(pred.shape[0])]
            self.pred_pub.publish(self.bi.encode_trajectory_cdr(PREDICTION, t_pred, offs, pred))
        newest = max((v[0] for v in self.latest.values()), default=t_ns)
        if not self.p["lockstep"] and self.latest:  # the slowest sensor's stamp -> arrival
            self.last["input_delay_ms"] = max(v[2] - v[0] for v in self.latest.values()) * 1e-6
        latency = float("nan") if self.p["lockstep"] or self.mode != "tracking" else (
            cmd_sent_ns - newest) * 1e-6  # sensor stamp -> command published
        self.last.update(solve_ms=(time.perf_counter() - t0) * 1e3, latency_ms=latency,
                         reason=reason)
        self.publish_diagnostics(level, t_ns, cmd_u)
        if self.lockstep is not None:
            self.lockstep.progress(t_ns)
        elif self.next_tick_ns is not None:
            self._prepare(self.next_tick_ns)  # the next period's preview, while idle
        learn = getattr(self.ctl, "learn", None)
        if learn is not None:  # the adaptation's update, off the sample -> command path
            learn()

    def publish_diagnostics(self, level: int, t_ns: int, u: np.ndarray) -> None:
        stats = dict(getattr(self.ctl, "stats", {}) or {})
        est = getattr(self.ctl, "estimator", None)
        values: dict[str, Any] = {
            "mode": self.mode, "controller": self.p["controller"],
            "solve_ms": self.last["solve_ms"], "latency_ms": self.last["latency_ms"],
            "input_delay_ms": self.last["input_delay_ms"],
            "qp_status": self.last["qp_status"], "reason": self.last["reason"],
            "fallbacks": stats.get("fallbacks", 0), "tps_pct": u[0], "fuel_kg_s": u[1],
            "control_time_ns": t_ns, "period_start_ns": self.period_start_ns, **self.counts,
            **self.guard.rejects.diagnostics(),
        }
        ad = getattr(self.ctl, "adaptation", None)
        if ad is not None:
            values.update(ad.diagnostics())
        for name in ("d_x", "d_y"):
            arr = getattr(est, name, None)
            if arr is not None:
                # (np.array2string costs ~0.1 ms a call: as much as a QP solve)
                values[f"estimator_{name}"] = "[" + " ".join(
                    f"{v:.4g}" for v in np.asarray(arr, dtype=float).ravel()) + "]"
        msg = {DIAG_OK: "tracking", DIAG_WARN: "fallback command",
               DIAG_ERROR: "safe state" if self.mode != "starting" else
               "waiting for valid data (safe state)"}[level]
        # lockstep: stamped at the period's instant (it may run before /clock reaches it)
        stamp = t_ns if self.p["lockstep"] else self.get_clock().now().nanoseconds
        self.diag_pub.publish(diagnostics_cdr(stamp,
                                              [(level, "ampc_controller", msg, "dfls", values)]))


def main(args: list[str] | None = None) -> int:
    return run_node(AmpcController, args)


if __name__ == "__main__":
    raise SystemExit(main())
