"""Bench-side safety supervisor: arming gate, e-stop latch, watchdogs, limits, trips (no ROS).

A pure state machine; time is always passed in (``now``, seconds on a steady clock such as
``time.monotonic()``), so it is tested without sleeping. It sits between the command link and
the actuators: every set-point the actuators see is :meth:`SafetySupervisor.update`'s output.

States (``protocol.DeviceState``)::

    DISARMED --arm (checks pass)--> ARMED --disarm / command watchdog--> DISARMED
    any --estop--> ESTOP (latched) --clear--> DISARMED
    any but ESTOP --over-speed / lambda out of range / invalid sensor--> FAULT (latched)
    FAULT --clear (condition gone)--> DISARMED

The lambda trip (out of [lambda_min, lambda_max] for ``lambda_trip_delay``) is checked only in
ARMED and only once lambda has been inside the range since arming, so that a bench whose idle
mixture lies outside the range (a stalled or cold engine) can still be armed and brought up.

Outside ARMED the output is the safe set-point (idle throttle 5 %, minimum fuel 0.0011 kg/s) at
once, without rate limiting; in ARMED the output follows the last valid command, clamped to the
actuator range (paper sec. 4: TPS 5..90 %, fuel 0.0011..0.0055 kg/s) and slewed by the rate
limits. Commands are accepted only while ARMED; NaN/inf commands are rejected and counted; an
ARM leaves the output at the safe set-point until the first command after it. The command
watchdog: no valid command for ``command_timeout`` (0.5 s) -> DISARMED (``watchdog_action:
disarm``, default: re-arming is needed) or safe output while staying ARMED (``hold``: resumes
by itself when valid commands return). Units: throttle as a fraction 0..1 (TPS/100), fuel in
kg/s, speed in rad/s, lambda normalised (eq. 3).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

from dfls_ros.drivers.protocol import DeviceState, Status, TripReason


@dataclass(frozen=True)
class SupervisorConfig:
    """Limits and timeouts of the supervisor (SI; throttle as fraction 0..1)."""

    throttle_min: float = 0.05  # -, TPS 5 %
    throttle_max: float = 0.90  # -, TPS 90 %
    fuel_min: float = 0.0011  # kg/s
    fuel_max: float = 0.0055  # kg/s
    throttle_safe: float = 0.05  # -, idle throttle
    fuel_safe: float = 0.0011  # kg/s, minimum fuel
    throttle_rate_max: float = 1.0  # 1/s, |d throttle/dt| (full 5..90 % travel in 0.85 s)
    fuel_rate_max: float = 0.01  # kg/s per s (full fuel range in 0.44 s)
    command_timeout: float = 0.5  # s, command watchdog
    watchdog_action: str = "disarm"  # "disarm" | "hold"
    overspeed: float = 750.0  # rad/s (7160 rpm; rated 680 rad/s = 6500 rpm)
    # lambda trip: wider and slower than the controller's constraint 0.68..1.26 (paper sec. 4):
    # a spool-up from idle runs rich (< 0.45) for about 1 s in the plant; the trip is for a
    # sustained mixture fault (flooding, lean burn), not for transients
    lambda_min: float = 0.45  # -, trip below
    lambda_max: float = 1.45  # -, trip above
    lambda_trip_delay: float = 2.0  # s, lambda must stay out of range this long to trip
    measurement_timeout: float = 0.5  # s, measurements older than this: invalid

    def validate(self) -> SupervisorConfig:
        """Raise ``ValueError`` with a clear message if the configuration is inconsistent."""
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "watchdog_action":
                if v not in ("disarm", "hold"):
                    raise ValueError(f"watchdog_action must be 'disarm' or 'hold', got {v!r}")
                continue
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
                raise ValueError(f"supervisor parameter {f.name} must be a finite number: {v!r}")
        checks = [
            (0.0 <= self.throttle_min < self.throttle_max <= 1.0,
             "need 0 <= throttle_min < throttle_max <= 1 (fractions)"),
            (0.0 <= self.fuel_min < self.fuel_max, "need 0 <= fuel_min < fuel_max (kg/s)"),
            (self.throttle_min <= self.throttle_safe <= self.throttle_max,
             "throttle_safe must lie in [throttle_min, throttle_max]"),
            (self.fuel_min <= self.fuel_safe <= self.fuel_max,
             "fuel_safe must lie in [fuel_min, fuel_max]"),
            (self.throttle_rate_max > 0 and self.fuel_rate_max > 0, "rate limits must be > 0"),
            (self.command_timeout > 0 and self.measurement_timeout > 0,
             "timeouts must be > 0 s"),
            (self.lambda_trip_delay >= 0, "lambda_trip_delay must be >= 0 s"),
            (0 < self.lambda_min < self.lambda_max, "need 0 < lambda_min < lambda_max"),
            (self.overspeed > 0, "overspeed must be > 0 rad/s"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ValueError(f"invalid supervisor configuration: {msg}")
        return self

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any]) -> SupervisorConfig:
        """Build from a mapping of field names (unknown keys are an error), validated."""
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - names)
        if unknown:
            raise ValueError(f"unknown supervisor parameter(s): {', '.join(unknown)}; "
                             f"known: {', '.join(sorted(names))}")
        kw = {k: (str(v) if k == "watchdog_action" else v) for k, v in values.items()}
        return cls(**kw).validate()


_COUNTERS = (
    "commands_accepted", "commands_rejected", "commands_ignored", "commands_clamped",
    "rate_limited", "watchdog_trips", "overspeed_trips", "lambda_trips", "sensor_trips",
    "estops", "disarms", "arms", "arms_refused", "clears", "clears_refused",
    "measurements_invalid", "clock_backwards",
)


class SafetySupervisor:
    """The bench's safety state machine; see the module docstring.

    Call :meth:`observe` with every measurement, :meth:`command` with every received set-point,
    the ``request_*`` methods for arm/disarm/e-stop/clear, and :meth:`update` once per actuator
    period; apply only :meth:`update`'s return value to the actuators.
    """

    def __init__(self, config: SupervisorConfig | None = None, now: float = 0.0) -> None:
        self.config = (config or SupervisorConfig()).validate()
        c = self.config
        self.safe = (c.throttle_safe, c.fuel_safe)
        self.state = DeviceState.DISARMED
        self.last_trip = TripReason.NONE
        self.counters: dict[str, int] = dict.fromkeys(_COUNTERS, 0)
        self._output = self.safe
        self._target = self.safe
        self._t_update = now
        self._t_cmd: float | None = None  # last valid command while ARMED
        self._t_armed = now
        self._stale = False  # hold mode: output forced safe for want of commands
        self._clamped = False
        self._rate_limited = False
        self._t_meas: float | None = None
        self._speed = math.nan
        self._lambda = math.nan
        self._lambda_bad_since: float | None = None
        self._lambda_seen_ok = False

    # ----------------------------------------------------------------- requests
    def request_arm(self, now: float) -> tuple[bool, TripReason]:
        """Arm if DISARMED and every pre-arm check passes; (accepted, refusal reason)."""
        self._check_timeouts(now)
        if self.state == DeviceState.ARMED:
            return True, TripReason.NONE
        if self.state in (DeviceState.ESTOP, DeviceState.FAULT):
            self.counters["arms_refused"] += 1
            return False, TripReason.LATCHED
        if not self.checks_pass(now):
            self.counters["arms_refused"] += 1
            return False, TripReason.CHECKS_FAILED
        self.state = DeviceState.ARMED
        self.last_trip = TripReason.NONE
        self._output = self._target = self.safe
        self._t_cmd = None
        self._t_armed = now
        self._stale = False
        self._lambda_bad_since = None
        self._lambda_seen_ok = False
        self.counters["arms"] += 1
        return True, TripReason.NONE

    def request_disarm(self, now: float) -> tuple[bool, TripReason]:
        """ARMED -> DISARMED, safe output at once (a latched ESTOP/FAULT stays latched)."""
        self._check_timeouts(now)
        if self.state == DeviceState.ARMED:
            self.counters["disarms"] += 1
            self._enter(DeviceState.DISARMED, TripReason.DISARM_REQUEST)
        return True, TripReason.NONE

    def request_estop(self, now: float) -> tuple[bool, TripReason]:
        """Any state -> ESTOP (latched), safe output at once."""
        if self.state != DeviceState.ESTOP:
            self.counters["estops"] += 1
        self._enter(DeviceState.ESTOP, TripReason.ESTOP_REQUEST)
        return True, TripReason.NONE

    def request_clear(self, now: float) -> tuple[bool, TripReason]:
        """ESTOP/FAULT -> DISARMED; a FAULT clears only once its condition is gone."""
        self._check_timeouts(now)
        if self.state == DeviceState.ESTOP or (
                self.state == DeviceState.FAULT and self._conditions_ok(now)):
            self.state = DeviceState.DISARMED
            self._output = self._target = self.safe
            self.counters["clears"] += 1
            return True, TripReason.NONE
        if self.state == DeviceState.FAULT:
            self.counters["clears_refused"] += 1
            return False, TripReason.CONDITION_PRESENT
        return True, TripReason.NONE

    # ----------------------------------------------------------------- inputs
    def command(self, throttle: float, fuel: float, now: float) -> bool:
        """Offer a set-point (fraction, kg/s). True if accepted (ARMED, finite)."""
        self._check_timeouts(now)
        try:
            thr, fu = float(throttle), float(fuel)
        except (TypeError, ValueError):
            self.counters["commands_rejected"] += 1
            return False
        if not (math.isfinite(thr) and math.isfinite(fu)):
            self.counters["commands_rejected"] += 1
            return False
        if self.state != DeviceState.ARMED:
            self.counters["commands_ignored"] += 1
            return False
        c = self.config
        ct = min(max(thr, c.throttle_min), c.throttle_max)
        cf = min(max(fu, c.fuel_min), c.fuel_max)
        self._clamped = (ct != thr) or (cf != fu)
        if self._clamped:
            self.counters["commands_clamped"] += 1
        self._target = (ct, cf)
        self._t_cmd = now
        self._stale = False
        self.counters["commands_accepted"] += 1
        return True

    def observe(self, engine_speed: float, lambda_: float, now: float) -> None:
        """Feed the measurements (rad/s, -); trips on over-speed, lambda, NaN/inf."""
        self._check_timeouts(now)  # a gap in measurements trips even if they resume now
        self._t_meas = now
        self._speed, self._lambda = float(engine_speed), float(lambda_)
        c = self.config
        if not (math.isfinite(self._speed) and math.isfinite(self._lambda)):
            self.counters["measurements_invalid"] += 1
            if self.state == DeviceState.ARMED:
                self.counters["sensor_trips"] += 1
                self._enter(DeviceState.FAULT, TripReason.SENSOR_INVALID)
            return
        if self._speed > c.overspeed and self.state not in (DeviceState.FAULT,
                                                            DeviceState.ESTOP):
            self.counters["overspeed_trips"] += 1
            self._enter(DeviceState.FAULT, TripReason.OVERSPEED)
            return
        in_range = c.lambda_min <= self._lambda <= c.lambda_max
        if self.state == DeviceState.ARMED and in_range:
            self._lambda_seen_ok = True
        if self.state == DeviceState.ARMED and not in_range and self._lambda_seen_ok:
            if self._lambda_bad_since is None:
                self._lambda_bad_since = now
            if now - self._lambda_bad_since >= c.lambda_trip_delay:
                self.counters["lambda_trips"] += 1
                self._enter(DeviceState.FAULT, TripReason.LAMBDA_RANGE)
        else:
            self._lambda_bad_since = None

    def update(self, now: float) -> tuple[float, float]:
        """Advance to ``now``; return the actuator set-point (throttle fraction, fuel kg/s)."""
        dt = now - self._t_update
        if dt < 0:
            self.counters["clock_backwards"] += 1
            dt = 0.0
        self._t_update = max(now, self._t_update)
        self._check_timeouts(now)
        c = self.config
        if self.state != DeviceState.ARMED or self._stale:
            self._output = self.safe
            self._rate_limited = False
        else:
            (t0, f0), (t1, f1) = self._output, self._target
            st, sf = c.throttle_rate_max * dt, c.fuel_rate_max * dt
            nt = t0 + min(max(t1 - t0, -st), st)
            nf = f0 + min(max(f1 - f0, -sf), sf)
            self._rate_limited = (nt != t1) or (nf != f1)
            if self._rate_limited:
                self.counters["rate_limited"] += 1
            nt = min(max(nt, c.throttle_min), c.throttle_max)
            nf = min(max(nf, c.fuel_min), c.fuel_max)
            self._output = (nt, nf) if math.isfinite(nt) and math.isfinite(nf) else self.safe
        return self._output

    # ----------------------------------------------------------------- queries
    @property
    def output(self) -> tuple[float, float]:
        return self._output

    @property
    def armed(self) -> bool:
        return self.state == DeviceState.ARMED

    def checks_pass(self, now: float) -> bool:
        """Pre-arm checks: fresh finite measurements, no over-speed, not latched."""
        return self.state not in (DeviceState.ESTOP, DeviceState.FAULT) and \
            self._conditions_ok(now)

    def status_bits(self) -> int:
        """Telemetry status word (``protocol.Status``)."""
        c = self.config
        s = Status(0)
        if self.state == DeviceState.ARMED:
            s |= Status.ARMED
        elif self.state == DeviceState.ESTOP:
            s |= Status.ESTOP
        elif self.state == DeviceState.FAULT:
            s |= Status.FAULT
        if self.state != DeviceState.ARMED or self._stale:
            s |= Status.SAFE_OUTPUT
        if self._stale or (self.state == DeviceState.DISARMED
                           and self.last_trip == TripReason.COMMAND_TIMEOUT):
            s |= Status.CMD_STALE
        if self._clamped and self.state == DeviceState.ARMED:
            s |= Status.CLAMPED
        if self._rate_limited:
            s |= Status.RATE_LIMITED
        finite = math.isfinite(self._speed) and math.isfinite(self._lambda)
        if self._t_meas is not None and not finite:
            s |= Status.SENSOR_INVALID
        if finite and self._speed > c.overspeed:
            s |= Status.OVERSPEED
        if finite and not (c.lambda_min <= self._lambda <= c.lambda_max):
            s |= Status.LAMBDA_RANGE
        return int(s)

    def diagnostics(self, now: float | None = None) -> dict[str, Any]:
        """State, last trip, output, target and every counter, as a flat dict."""
        d: dict[str, Any] = {
            "state": self.state.name,
            "last_trip": self.last_trip.name,
            "throttle_out": self._output[0],
            "fuel_out": self._output[1],
            "throttle_target": self._target[0],
            "fuel_target": self._target[1],
            "status_bits": self.status_bits(),
        }
        if now is not None:
            d["command_age"] = (now - self._t_cmd) if self._t_cmd is not None else math.inf
        d.update(self.counters)
        return d

    # ----------------------------------------------------------------- internals
    def _enter(self, state: DeviceState, reason: TripReason) -> None:
        self.state = state
        self.last_trip = reason
        self._output = self._target = self.safe
        self._t_cmd = None
        self._stale = False
        self._rate_limited = False
        self._lambda_bad_since = None

    def _conditions_ok(self, now: float) -> bool:
        c = self.config
        return (self._t_meas is not None
                and now - self._t_meas <= c.measurement_timeout
                and math.isfinite(self._speed) and math.isfinite(self._lambda)
                and self._speed <= c.overspeed)

    def _check_timeouts(self, now: float) -> None:
        if self.state != DeviceState.ARMED:
            return
        c = self.config
        if self._t_meas is None or now - self._t_meas > c.measurement_timeout:
            self.counters["sensor_trips"] += 1
            self._enter(DeviceState.FAULT, TripReason.SENSOR_INVALID)
            return
        ref = self._t_cmd if self._t_cmd is not None else self._t_armed
        if now - ref > c.command_timeout:
            if c.watchdog_action == "hold":
                if not self._stale:
                    self.counters["watchdog_trips"] += 1
                    self._stale = True
                    self._output = self._target = self.safe
            else:
                self.counters["watchdog_trips"] += 1
                self._enter(DeviceState.DISARMED, TripReason.COMMAND_TIMEOUT)
