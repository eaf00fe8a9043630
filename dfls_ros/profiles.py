"""Reference profiles for the DFLS controller: thrust and normalised AFR over time.

Entry points: :func:`load_profile` (a name in ``config/profiles/`` or a file path),
:func:`list_profiles`, :class:`Profile` (``value(t)``, ``values(ts)``, ``preview(t, n, dt)``).

A profile is one YAML file in ``config/profiles/``. Each signal is a list of ``[t, value]``
breakpoints, linearly interpolated; before the first breakpoint the first value holds, after the
last the last value holds. Two breakpoints at the same time make a step (the later one applies
from that instant on)::

    name: takeoff_preparation
    description: ...
    duration_s: 25.0
    thrust_kgf:            # or thrust_n (SI, N); exactly one of the two
      - [0.0, 10.0]
      - [10.0, 80.0]
    lambda:
      - [0.0, 0.82]
      - [15.0, 0.82]
      - [16.0, 1.0]
    disturbances:          # optional, applied by the simulator to the plant (dfls_ros.sim)
      - {kind: thrust_output, t_s: 12.0, value_n: -39.2}

Optional ``smooth_s`` (a number, or ``{thrust: s, lambda: s}``) replaces each signal by its
centred moving average over that window, computed exactly (the antiderivative of the
piecewise-linear function is piecewise quadratic): every kink becomes a parabolic blend of that
duration centred on the breakpoint and every step a linear ramp of that duration, so the
reference is C1 (a jerk-limited schedule, as a real take-off sequence would be).

``thrust_kgf`` is accepted for readability and converted to newtons on load
(1 kgf = :data:`dfls_ros.units.KGF` N); everything a :class:`Profile` returns is SI.

Disturbance kinds (validated here, applied by the simulator):

* ``thrust_output``: an additive force on the true thrust, ``value_n`` N (or ``value_kgf``),
  from ``t_s`` on (e.g. a load or ground-effect change that the force meter sees and the fan
  model does not).
* ``plant_param``: a plant parameter set to ``value`` from ``t_s`` on (``name`` is the dotted
  parameter path understood by the plant's override mechanism).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from dfls_ros.paths import config_dir
from dfls_ros.units import KGF

__all__ = [
    "Disturbance",
    "Profile",
    "ProfileError",
    "list_profiles",
    "load_profile",
    "profile_from_dict",
]

#: Plausibility bounds used by validation (not the controller's constraints).
THRUST_MAX_N = 500.0 * KGF
LAMBDA_RANGE = (0.3, 3.0)
#: the longest profile [s] (24 h: a day on the bench; a typo such as 1e12 s would be an
#: allocation of the run's arrays far beyond any machine's memory)
MAX_DURATION_S = 86400.0


def check_duration(value: Any, what: str = "duration") -> float:
    """A run's or profile's duration [s]: a number in (0, :data:`MAX_DURATION_S`]; ValueError
    naming ``what`` otherwise (the one check dfls-sim, dfls-bench, dfls-sweep and the profiles
    share)."""
    ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    if not (ok and math.isfinite(value) and 0.0 < value <= MAX_DURATION_S):
        raise ValueError(f"{what} must be positive and at most {MAX_DURATION_S:g} s, got "
                         f"{value!r}")
    return float(value)
DISTURBANCE_KINDS = ("thrust_output", "plant_param")


class ProfileError(ValueError):
    """A profile file or dict is malformed; the message names the file and the field."""


@dataclass(frozen=True)
class Disturbance:
    """A disturbance the simulator applies from ``t_s`` on.

    Attributes
    ----------
    kind : str
        ``thrust_output`` (additive true thrust ``value`` in N) or ``plant_param``.
    t_s : float
        Start time [s].
    value : float
        N for ``thrust_output``; the parameter's value (its own SI unit) for ``plant_param``.
    name : str
        Parameter path for ``plant_param``; empty otherwise.
    """

    kind: str
    t_s: float
    value: float
    name: str = ""


def _breakpoints(
    src: str, key: str, raw: Any, scale: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """Validated (times, values) arrays from a list of ``[t, value]`` pairs."""
    if not isinstance(raw, list) or len(raw) == 0:
        raise ProfileError(f"{src}: '{key}' must be a non-empty list of [t, value] pairs")
    ts, vs = [], []
    for i, item in enumerate(raw):
        if not (isinstance(item, list | tuple) and len(item) == 2):
            raise ProfileError(f"{src}: '{key}'[{i}] must be a pair [t, value], got {item!r}")
        try:
            t, v = float(item[0]), float(item[1])
        except (TypeError, ValueError) as exc:
            raise ProfileError(f"{src}: '{key}'[{i}] is not numeric: {item!r}") from exc
        if not (np.isfinite(t) and np.isfinite(v)):
            raise ProfileError(f"{src}: '{key}'[{i}] is not finite: {item!r}")
        ts.append(t)
        vs.append(v * scale)
    times = np.array(ts)
    if times[0] < 0.0:
        raise ProfileError(f"{src}: '{key}' starts at negative time {times[0]}")
    if np.any(np.diff(times) < 0.0):
        i = int(np.argmax(np.diff(times) < 0.0))
        raise ProfileError(
            f"{src}: '{key}' times must be non-decreasing, got {times[i]} then {times[i + 1]}"
        )
    if np.any((times[2:] == times[1:-1]) & (times[1:-1] == times[:-2])):
        raise ProfileError(f"{src}: '{key}' has three breakpoints at the same time")
    return times, np.array(vs)


def _interp(times: np.ndarray, values: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Piecewise-linear interpolation that allows steps (duplicate times), held at both ends."""
    t = np.asarray(t, dtype=float)
    idx = np.searchsorted(times, t, side="right")  # first breakpoint strictly after t
    hi = np.clip(idx, 1, len(times) - 1)
    lo = hi - 1
    t0, t1 = times[lo], times[hi]
    span = np.where(t1 > t0, t1 - t0, 1.0)
    w = np.clip((t - t0) / span, 0.0, 1.0)
    out = values[lo] + w * (values[hi] - values[lo])
    out = np.where(idx <= 0, values[0], out)
    return np.where(idx >= len(times), values[-1], out)


def _antiderivative(times: np.ndarray, values: np.ndarray, t: np.ndarray) -> np.ndarray:
    """F(t) = integral from times[0] to t of the held-at-both-ends PWL function (exact)."""
    t = np.asarray(t, dtype=float)
    dt = np.diff(times)
    cum = np.concatenate(([0.0], np.cumsum(0.5 * (values[1:] + values[:-1]) * dt)))
    k = np.clip(np.searchsorted(times, t, side="right") - 1, 0, len(times) - 1)
    slope = np.zeros(len(times))
    with np.errstate(divide="ignore", invalid="ignore"):
        slope[:-1] = np.where(dt > 0, np.diff(values) / np.where(dt > 0, dt, 1.0), 0.0)
    tau = t - times[k]
    inside = cum[k] + values[k] * tau + 0.5 * slope[k] * tau**2
    last = cum[-1] + values[-1] * (t - times[-1])
    out = np.where(t >= times[-1], last, inside)
    return np.where(t < times[0], values[0] * (t - times[0]), out)


def _evaluate(times: np.ndarray, values: np.ndarray, t: np.ndarray, smooth: float) -> np.ndarray:
    """The signal at t: PWL, or its centred moving average over ``smooth`` seconds."""
    if smooth <= 0.0:
        return _interp(times, values, t)
    t = np.asarray(t, dtype=float)
    h = 0.5 * smooth
    return (_antiderivative(times, values, t + h) - _antiderivative(times, values, t - h)) / smooth


@dataclass(frozen=True)
class Profile:
    """Thrust [N] and lambda [-] references as piecewise-linear functions of time [s]."""

    name: str
    description: str
    duration_s: float
    thrust_t: np.ndarray
    thrust_n: np.ndarray
    lambda_t: np.ndarray
    lambda_v: np.ndarray
    disturbances: tuple[Disturbance, ...] = field(default_factory=tuple)
    source: str = ""
    smooth_s: tuple[float, float] = (0.0, 0.0)
    """Moving-average window [s] applied to (thrust, lambda); 0 = plain piecewise-linear."""

    def value(self, t: float) -> tuple[float, float]:
        """(thrust_ref N, lambda_ref -) at time ``t`` [s]."""
        v = self.values(np.array([t]))[0]
        return float(v[0]), float(v[1])

    def values(self, ts: np.ndarray) -> np.ndarray:
        """References at the times ``ts`` [s]: array (len(ts), 2) of [thrust N, lambda]."""
        ts = np.asarray(ts, dtype=float).reshape(-1)
        return np.column_stack((
            _evaluate(self.thrust_t, self.thrust_n, ts, self.smooth_s[0]),
            _evaluate(self.lambda_t, self.lambda_v, ts, self.smooth_s[1]),
        ))

    def preview(self, t: float, n_steps: int, dt: float) -> np.ndarray:
        """Reference over a prediction horizon: rows at ``t + j dt`` for j = 1 .. n_steps.

        Returns
        -------
        numpy.ndarray
            (n_steps, 2) array of [thrust N, lambda]; row j-1 is the reference for the j-th
            predicted sample (the paper's eq. (16) sums j = k+N1 .. k+N2 with N1 = 1).
        """
        if n_steps < 1:
            raise ValueError(f"n_steps must be >= 1, got {n_steps}")
        if not (dt > 0.0 and np.isfinite(dt)):
            raise ValueError(f"dt must be a positive finite time step, got {dt}")
        return self.values(t + dt * np.arange(1, n_steps + 1))

    def disturbance_value(self, kind: str, t: float, name: str = "") -> float | None:
        """Latest value of the disturbances of ``kind`` (and ``name``) started by ``t``.

        ``thrust_output`` disturbances add up; for ``plant_param`` the latest one wins.
        Returns None if none of that kind has started.
        """
        active = [d for d in self.disturbances if d.kind == kind and d.name == name and d.t_s <= t]
        if not active:
            return None
        if kind == "thrust_output":
            return float(sum(d.value for d in active))
        return float(max(active, key=lambda d: d.t_s).value)


def _disturbances(src: str, raw: Any) -> tuple[Disturbance, ...]:
    if raw is None:
        return ()
    if not isinstance(raw, list):
        raise ProfileError(f"{src}: 'disturbances' must be a list")
    out = []
    for i, d in enumerate(raw):
        where = f"{src}: disturbances[{i}]"
        if not isinstance(d, dict):
            raise ProfileError(f"{where} must be a mapping")
        kind = d.get("kind")
        if kind not in DISTURBANCE_KINDS:
            raise ProfileError(f"{where}: kind must be one of {DISTURBANCE_KINDS}, got {kind!r}")
        try:
            t_s = float(d["t_s"])
        except (KeyError, TypeError, ValueError) as exc:
            raise ProfileError(f"{where}: needs a numeric 't_s' [s]") from exc
        if kind == "thrust_output":
            if ("value_n" in d) == ("value_kgf" in d):
                raise ProfileError(f"{where}: give exactly one of 'value_n' or 'value_kgf'")
            key = "value_n" if "value_n" in d else "value_kgf"
            try:
                value = float(d[key]) * (1.0 if key == "value_n" else KGF)
            except (TypeError, ValueError) as exc:
                raise ProfileError(f"{where}: '{key}' must be a number, got {d[key]!r}") from exc
            name = ""
        else:
            name = d.get("name")
            if not isinstance(name, str) or not name:
                raise ProfileError(f"{where}: plant_param needs a 'name'")
            try:
                value = float(d["value"])
            except (KeyError, TypeError, ValueError) as exc:
                raise ProfileError(f"{where}: plant_param needs a numeric 'value'") from exc
        if not (np.isfinite(t_s) and np.isfinite(value) and t_s >= 0.0):
            raise ProfileError(f"{where}: t_s and value must be finite, t_s >= 0")
        unknown = set(d) - {"kind", "t_s", "value_n", "value_kgf", "value", "name", "note"}
        if unknown:
            raise ProfileError(f"{where}: unknown keys {sorted(unknown)}")
        out.append(Disturbance(kind=kind, t_s=t_s, value=value, name=name))
    return tuple(out)


def profile_from_dict(data: Any, source: str = "<dict>") -> Profile:
    """Build and validate a :class:`Profile` from a parsed YAML mapping.

    Raises
    ------
    ProfileError
        On any missing/unknown key, non-numeric, non-finite, decreasing-time or implausible
        value; the message names ``source`` and the field.
    """
    src = source
    if not isinstance(data, dict):
        raise ProfileError(f"{src}: a profile must be a YAML mapping, got {type(data).__name__}")
    allowed = {"name", "description", "duration_s", "thrust_n", "thrust_kgf", "lambda",
               "disturbances", "smooth_s"}
    unknown = set(data) - allowed
    if unknown:
        raise ProfileError(f"{src}: unknown keys {sorted(unknown)} (allowed: {sorted(allowed)})")
    has_n, has_kgf = "thrust_n" in data, "thrust_kgf" in data
    if has_n == has_kgf:
        raise ProfileError(f"{src}: give exactly one of 'thrust_n' (N) or 'thrust_kgf' (kgf)")
    if has_n:
        tt, tv = _breakpoints(src, "thrust_n", data["thrust_n"])
    else:
        tt, tv = _breakpoints(src, "thrust_kgf", data["thrust_kgf"], scale=KGF)  # kgf -> N
    if "lambda" not in data:
        raise ProfileError(f"{src}: missing 'lambda' breakpoints")
    lt, lv = _breakpoints(src, "lambda", data["lambda"])
    if np.any(tv < 0.0) or np.any(tv > THRUST_MAX_N):
        raise ProfileError(f"{src}: thrust values must lie in [0, {THRUST_MAX_N:.0f}] N")
    if np.any(lv < LAMBDA_RANGE[0]) or np.any(lv > LAMBDA_RANGE[1]):
        raise ProfileError(f"{src}: lambda values must lie in {LAMBDA_RANGE}")
    default_duration = float(max(tt[-1], lt[-1]))
    try:
        duration = float(data.get("duration_s", default_duration))
    except (TypeError, ValueError) as exc:
        raise ProfileError(f"{src}: 'duration_s' must be a number [s]") from exc
    try:
        check_duration(duration, "'duration_s'")
    except ValueError as exc:
        raise ProfileError(f"{src}: {exc}") from None
    sm = data.get("smooth_s", 0.0)
    try:
        if isinstance(sm, dict):
            unknown_sm = set(sm) - {"thrust", "lambda"}
            if unknown_sm:
                raise ProfileError(f"{src}: smooth_s keys must be thrust/lambda, got "
                                   f"{sorted(unknown_sm)}")
            smooth = (float(sm.get("thrust", 0.0)), float(sm.get("lambda", 0.0)))
        else:
            smooth = (float(sm), float(sm))
    except (TypeError, ValueError) as exc:
        raise ProfileError(f"{src}: 'smooth_s' must be a number [s] or "
                           "{thrust: s, lambda: s}") from exc
    if not all(np.isfinite(x) and 0.0 <= x <= 10.0 for x in smooth):
        raise ProfileError(f"{src}: 'smooth_s' must lie in [0, 10] s, got {smooth}")
    name = data.get("name", Path(source).stem)
    if not isinstance(name, str) or not name:
        raise ProfileError(f"{src}: 'name' must be a non-empty string")
    return Profile(
        name=name,
        description=str(data.get("description", "")).strip(),
        duration_s=duration,
        thrust_t=tt,
        thrust_n=tv,
        lambda_t=lt,
        lambda_v=lv,
        disturbances=_disturbances(src, data.get("disturbances")),
        source=source,
        smooth_s=smooth,
    )


def profiles_dir() -> Path:
    """``config/profiles`` (see :func:`dfls_ros.paths.config_dir`)."""
    return config_dir() / "profiles"


def list_profiles() -> list[str]:
    """Names of the profiles shipped in ``config/profiles/`` (file stems, sorted)."""
    d = profiles_dir()
    return sorted(p.stem for p in d.glob("*.yaml")) if d.is_dir() else []


def load_profile(name_or_path: str | os.PathLike[str]) -> Profile:
    """Load a profile by name (``config/profiles/<name>.yaml``) or by file path.

    Raises
    ------
    FileNotFoundError
        Neither a file nor a known profile name; the message lists the known names.
    ProfileError
        The file is not valid YAML or not a valid profile.
    """
    p = Path(name_or_path)
    if not p.is_file():
        cand = profiles_dir() / f"{name_or_path}.yaml"
        if not cand.is_file():
            raise FileNotFoundError(
                f"profile {str(name_or_path)!r} is neither a file nor one of {list_profiles()}"
            )
        p = cand
    try:
        data = yaml.safe_load(p.read_text())
    except yaml.YAMLError as exc:
        raise ProfileError(f"{p}: not valid YAML ({exc})") from exc
    return profile_from_dict(data, source=str(p))
