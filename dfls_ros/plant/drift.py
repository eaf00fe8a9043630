"""Drift and faults of a real bench (weather, wear, actuator and sensor errors) and their
time schedules.

The drift parameters are four groups of ``config/plant.yaml``, all neutral by default:

* ``weather``: ambient pressure factor and temperature offset; they act on the engine's intake
  (throttle upstream state, manifold temperature, delivery-ratio reference, pumping loss) and
  on the fan's air density alike (``rho ~ p / T``);
* ``wear``: indicated-efficiency factor, friction factor, delivery (crankcase compression)
  factor;
* ``actuator_error``: injector gain and offset, throttle plate offset, first-order throttle lag
  (the ECU reports the command, the engine gets the erroneous value);
* ``sensor_error``: gain and bias of the force meter and of the lambda sensor (the controller
  sees the measurement, the true output stays the plant's).

A scenario file (``config/scenarios/*.yaml``) is a plant override file plus two optional
top-level keys: ``description`` (text) and ``schedule``, a list of events that move one drift
parameter during a run::

    description: air 10 % thinner from 30 s (5 s ramp)
    schedule:
      - {param: weather.p_amb_factor, at: 30.0, over: 5.0, to: 0.9}

From ``at`` [s] to ``at + over`` the value ramps linearly from the one in force before (the
static value or the previous event's ``to``) to ``to``; ``over: 0`` (default) is a step. The
clock is the scenario time: plant time since the run's start (``dfls-sim``: t = 0 of the
profile; the ROS bench: the reference profile's start). Before the start the static values
hold. Only the drift groups can change during a run (the others define the fan maps and the
engine's geometry).

Entry points: :class:`DriftValues`, :class:`DriftSchedule`, :func:`parse_schedule`,
:func:`resolve_scenario`, :func:`list_scenarios`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

#: drift group -> parameter names (their order is the order of :class:`DriftValues`)
DRIFT_GROUPS: dict[str, tuple[str, ...]] = {
    "weather": ("p_amb_factor", "T_amb_offset"),
    "wear": ("eta_factor", "friction_factor", "delivery_factor"),
    "actuator_error": ("injector_gain", "injector_offset", "throttle_offset", "throttle_tau"),
    "sensor_error": ("thrust_gain", "thrust_bias", "lambda_gain", "lambda_bias"),
}

#: plausible range of every drift parameter [lo, hi] (inclusive); outside it is an error
DRIFT_RANGES: dict[str, tuple[float, float]] = {
    "p_amb_factor": (0.5, 1.2),       # 1 = ambient.p_amb; 0.5 ~ 5.5 km altitude
    "T_amb_offset": (-60.0, 60.0),    # K
    "eta_factor": (0.5, 1.2),
    "friction_factor": (0.5, 3.0),
    "delivery_factor": (0.5, 1.2),
    "injector_gain": (0.5, 1.5),
    "injector_offset": (-1e-3, 1e-3),  # kg/s
    "throttle_offset": (-20.0, 20.0),  # % TPS
    "throttle_tau": (0.0, 2.0),        # s
    "thrust_gain": (0.5, 1.5),
    "thrust_bias": (-500.0, 500.0),    # N
    "lambda_gain": (0.5, 1.5),
    "lambda_bias": (-0.3, 0.3),
}

#: scenario-file keys that are not parameter groups
SCENARIO_KEYS = ("description", "schedule")
_EVENT_KEYS = {"param", "at", "over", "to"}


class DriftValues(NamedTuple):
    """The drift parameters in force at one instant (SI; neutral = the defaults)."""

    p_amb_factor: float = 1.0
    T_amb_offset: float = 0.0
    eta_factor: float = 1.0
    friction_factor: float = 1.0
    delivery_factor: float = 1.0
    injector_gain: float = 1.0
    injector_offset: float = 0.0
    throttle_offset: float = 0.0
    throttle_tau: float = 0.0
    thrust_gain: float = 1.0
    thrust_bias: float = 0.0
    lambda_gain: float = 1.0
    lambda_bias: float = 0.0

    def density_factor(self, T_amb: float) -> float:
        """Air density / nominal at the same drift (ideal gas, rho ~ p / T)."""
        return self.p_amb_factor * T_amb / (T_amb + self.T_amb_offset)

    def measured_thrust(self, thrust: float) -> float:
        """What the force meter reads for a true thrust [N] (gain and bias, no noise)."""
        return self.thrust_gain * thrust + self.thrust_bias

    def measured_lambda(self, lam: float) -> float:
        """What the lambda sensor reads for a true lambda (gain and bias, no noise)."""
        return self.lambda_gain * lam + self.lambda_bias

    @property
    def has_sensor_error(self) -> bool:
        n = NEUTRAL
        return (self.thrust_gain, self.thrust_bias, self.lambda_gain, self.lambda_bias) != (
            n.thrust_gain, n.thrust_bias, n.lambda_gain, n.lambda_bias)


NEUTRAL = DriftValues()
_INDEX = {name: i for i, name in enumerate(DriftValues._fields)}
assert set(_INDEX) == {k for keys in DRIFT_GROUPS.values() for k in keys} == set(DRIFT_RANGES)


@dataclass(frozen=True)
class DriftEvent:
    """One scheduled change: ``param`` ramps to ``to`` from ``at`` over ``over`` seconds."""

    group: str
    key: str
    at: float
    over: float
    to: float

    @property
    def param(self) -> str:
        return f"{self.group}.{self.key}"


class DriftSchedule:
    """The drift parameters as a function of scenario time (pure: no state).

    Parameters
    ----------
    base
        The static values (from the parameter groups).
    events
        Validated events (:func:`parse_schedule`), any order.
    """

    def __init__(self, base: DriftValues, events: Sequence[DriftEvent] = ()) -> None:
        self.base = base
        self.events = tuple(sorted(events, key=lambda e: (_INDEX[e.key], e.at)))
        by_key: dict[int, list[DriftEvent]] = {}
        for e in self.events:
            by_key.setdefault(_INDEX[e.key], []).append(e)
        self._by_key = tuple(by_key.items())

    @property
    def neutral(self) -> bool:
        """True if nothing ever departs from the nominal plant."""
        return self.base == NEUTRAL and all(
            e.to == NEUTRAL[_INDEX[e.key]] for e in self.events)

    @property
    def has_sensor_error(self) -> bool:
        """True if a force-meter or lambda-sensor error is in force at some time."""
        return self.base.has_sensor_error or any(
            e.group == "sensor_error" and e.to != NEUTRAL[_INDEX[e.key]] for e in self.events)

    def at(self, tau: float) -> DriftValues:
        """The values in force at scenario time ``tau`` [s] (``-inf``: before the start)."""
        if not self._by_key:
            return self.base
        vals = list(self.base)
        for i, evs in self._by_key:
            v = vals[i]
            for e in evs:
                if tau < e.at:
                    break
                if tau < e.at + e.over:
                    v += (e.to - v) * (tau - e.at) / e.over
                    break
                v = e.to
            vals[i] = v
        return DriftValues(*vals)

    def breakpoints(self) -> list[float]:
        """Instants [s] where a step happens or a ramp starts or ends (sorted, unique)."""
        return sorted({t for e in self.events for t in (e.at, e.at + e.over)})


def _number(v: Any) -> float | None:
    if isinstance(v, str):  # PyYAML (YAML 1.1) reads '1e-3' as a string
        try:
            v = float(v)
        except ValueError:
            return None
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        return None
    return float(v)


def check_range(key: str, value: float, where: str) -> None:
    """ValueError naming ``where`` if ``value`` is outside :data:`DRIFT_RANGES` of ``key``."""
    lo, hi = DRIFT_RANGES[key]
    if not lo <= value <= hi:
        raise ValueError(f"{where} = {value!r} is outside its range [{lo:g}, {hi:g}]")


def parse_schedule(raw: Any, origin: str) -> tuple[DriftEvent, ...]:
    """Validate a scenario's ``schedule`` list; errors name the file and the event."""
    if raw is None:
        return ()
    if not isinstance(raw, list):
        raise ValueError(f"{origin}: 'schedule' must be a list of events "
                         f"{{param, at, over, to}}, got {type(raw).__name__}")
    events: list[DriftEvent] = []
    for i, ev in enumerate(raw):
        where = f"{origin}: schedule[{i}]"
        if not isinstance(ev, Mapping):
            raise ValueError(f"{where} must be a mapping {{param, at, over, to}}, got {ev!r}")
        unknown = set(ev) - _EVENT_KEYS
        if unknown:
            raise ValueError(f"{where}: unknown key(s) {sorted(unknown)}; known "
                             f"{sorted(_EVENT_KEYS)}")
        missing = {"param", "at", "to"} - set(ev)
        if missing:
            raise ValueError(f"{where}: missing {sorted(missing)}")
        param = ev["param"]
        group, _, key = str(param).partition(".")
        if group not in DRIFT_GROUPS:
            raise ValueError(f"{where}: '{param}' cannot change during a run; only the drift "
                             f"groups can ({', '.join(sorted(DRIFT_GROUPS))})")
        if key not in DRIFT_GROUPS[group]:
            raise ValueError(f"{where}: unknown drift parameter '{param}'; '{group}' has "
                             f"{list(DRIFT_GROUPS[group])}")
        at, over, to = _number(ev["at"]), _number(ev.get("over", 0.0)), _number(ev["to"])
        for name, val in (("at", at), ("over", over), ("to", to)):
            if val is None:
                raise ValueError(f"{where} ({param}): '{name}' = {ev.get(name)!r} is not a "
                                 "finite number")
        assert at is not None and over is not None and to is not None
        if at < 0.0:
            raise ValueError(f"{where} ({param}): 'at' = {at!r} s must be >= 0")
        if over < 0.0:
            raise ValueError(f"{where} ({param}): 'over' = {over!r} s must be >= 0")
        check_range(key, to, f"{where} ({param}): 'to'")
        events.append(DriftEvent(group, key, at, over, to))
    by_param: dict[str, list[DriftEvent]] = {}
    for e in events:
        by_param.setdefault(e.param, []).append(e)
    for param, evs in by_param.items():
        evs.sort(key=lambda e: e.at)
        for a, b in zip(evs, evs[1:], strict=False):
            if b.at < a.at + a.over or b.at == a.at:
                raise ValueError(f"{origin}: schedule events of '{param}' overlap (one at "
                                 f"{a.at:g} s over {a.over:g} s, the next at {b.at:g} s)")
    return tuple(events)


def scenarios_dir() -> Path:
    """``config/scenarios`` (the named scenario library)."""
    from dfls_ros.paths import config_dir

    return config_dir() / "scenarios"


def list_scenarios() -> list[str]:
    """Names of the scenario library (file stems of ``config/scenarios/*.yaml``)."""
    d = scenarios_dir()
    return sorted(p.stem for p in d.glob("*.yaml")) if d.is_dir() else []


def resolve_scenario(ref: str | Path) -> Path:
    """A scenario as given: an existing file, else a name of the library (``hot_day``)."""
    p = Path(ref)
    if p.is_file():
        return p
    cand = scenarios_dir() / f"{ref}.yaml"
    if p.suffix == "" and len(p.parts) == 1 and cand.is_file():
        return cand
    raise ValueError(f"plant parameter file not found: {ref} (nor a scenario of "
                     f"config/scenarios: {', '.join(list_scenarios())})")


def scenario_description(path: str | Path) -> str:
    """The ``description`` of a scenario file ('' if none)."""
    import yaml

    data = yaml.safe_load(Path(path).read_text()) or {}
    return str(data.get("description", "")).strip() if isinstance(data, Mapping) else ""
