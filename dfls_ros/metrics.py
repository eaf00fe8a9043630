r"""Tracking metrics of a closed-loop run: the one implementation shared by ``dfls-sim``, the
controller benchmark and the bag analysis.

Entry points: :func:`tracking_metrics` (arrays in, JSON-ready dict out); :func:`run_metrics`
(a bench run's summary from a :class:`RunRecord` keyed by message stamps: ``dfls-bench`` and
``dfls-analyze`` both call it); :func:`dumps_strict` (strict JSON: ``null``, never ``NaN``).

Definitions (all on the *true* plant output, never the noisy measurement, and only over the
samples with ``t >= t_skip``, default 2 s, the paper's figs. 23b/24b start after the idle hold):

.. math::

    e_T(k) = 100 \frac{T(k) - T^{ref}(k)}{T^{ref}(k)}\;[\%], \qquad
    e_\lambda(k) = 100 \frac{\lambda(k) - \lambda^{ref}(k)}{\lambda^{ref}(k)}\;[\%]

* ``thrust_rel_err_pct``/``afr_rel_err_pct``: ``{min, max}`` of :math:`e_T`, :math:`e_\lambda`
  (the paper reports -3.5 .. +1.0 % and -2.1 .. +2.2 %). Samples whose thrust reference is below
  ``thrust_ref_floor_n`` (default 1 kgf) are left out of the relative thrust error.
* ``thrust_rmse_kgf``: RMS of :math:`T - T^{ref}` in kgf; ``afr_rmse``: RMS of
  :math:`\lambda - \lambda^{ref}` (dimensionless).
* ``diverged``: any non-finite output or input, or :math:`|e_T|` > ``diverge_thrust_pct``
  (default 20 %) or :math:`|e_\lambda|` > ``diverge_afr_pct`` (default 10 %) for at least
  ``diverge_hold_s`` (default 2 s) without a break, or at the last sample (a reference step
  briefly exceeds any relative bound; a controller that has lost the reference stays out).
* ``step_ms``: ``{p50, p99, max}`` of the controller's compute time per step [ms].
* ``fallbacks``: number of steps on which the controller used its fallback command.
* ``constraint_violation_max``: the largest violation of any limit, as a fraction of that
  limit's range: outputs (thrust 0-150 kgf, lambda 0.68-1.26, soft in the controller) and
  applied inputs (TPS 5-90 %, fuel 0.0011-0.0055 kg/s, hard). 0 when all limits hold.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dfls_ros.units import KGF

__all__ = ["CONTROLLER_COUNTS", "DEFAULT_LIMITS", "LINK_COUNTS", "TRUTH_FIELDS", "WALL_CLOCK_KEYS",
           "PeriodRecord", "RunRecord", "dumps_strict", "json_safe", "parse_period",
           "percentiles_ms", "run_metrics", "tracking_metrics"]

#: Limits checked by ``constraint_violation_max``: (lo, hi) per signal, SI units.
DEFAULT_LIMITS: dict[str, tuple[float, float]] = {
    "thrust": (0.0, 150.0 * KGF),
    "lambda": (0.68, 1.26),
    "tps": (5.0, 90.0),
    "fuel": (0.0011, 0.0055),
}


def percentiles_ms(step_s: Sequence[float] | np.ndarray) -> dict[str, float]:
    """``{p50, p99, max}`` in ms of per-step compute times given in seconds."""
    a = np.asarray(step_s, dtype=float).reshape(-1) * 1e3
    a = a[np.isfinite(a)]
    if a.size == 0:
        return {"p50": float("nan"), "p99": float("nan"), "max": float("nan")}
    return {
        "p50": float(np.percentile(a, 50)),
        "p99": float(np.percentile(a, 99)),
        "max": float(a.max()),
    }


def _minmax(a: np.ndarray) -> dict[str, float]:
    a = a[np.isfinite(a)]
    if a.size == 0:
        return {"min": float("nan"), "max": float("nan")}
    return {"min": float(a.min()), "max": float(a.max())}


def _violation(x: np.ndarray, lo: float, hi: float) -> float:
    x = x[np.isfinite(x)]
    if x.size == 0:
        return 0.0
    v = np.maximum(np.maximum(lo - x, x - hi), 0.0).max()
    return float(v / (hi - lo))


def _persistent(t: np.ndarray, bad: np.ndarray, hold_s: float) -> bool:
    """True if ``bad`` holds over an unbroken stretch of at least ``hold_s`` or at the end."""
    if bad.size == 0:
        return False
    if bad[-1]:
        return True
    start = None
    for k in range(bad.size):
        if bad[k]:
            if start is None:
                start = t[k]
            if t[k] - start >= hold_s:
                return True
        else:
            start = None
    return False


def tracking_metrics(
    t: np.ndarray,
    reference: np.ndarray,
    output: np.ndarray,
    inputs: np.ndarray | None = None,
    step_s: np.ndarray | None = None,
    fallbacks: int = 0,
    t_skip: float = 2.0,
    limits: dict[str, tuple[float, float]] | None = None,
    thrust_ref_floor_n: float = 1.0 * KGF,
    diverge_thrust_pct: float = 20.0,
    diverge_afr_pct: float = 10.0,
    diverge_hold_s: float = 2.0,
) -> dict[str, Any]:
    """Tracking metrics of one run (see the module docstring for the definitions).

    Parameters
    ----------
    t : (N,) array
        Sample times [s].
    reference : (N, 2) array
        [thrust_ref N, lambda_ref -] at each sample.
    output : (N, 2) array
        True plant [thrust N, lambda -] at each sample.
    inputs : (N, 2) array, optional
        Applied [TPS %, fuel kg/s].
    step_s : array, optional
        Controller compute time per step [s].
    fallbacks : int
        Number of fallback commands.
    t_skip : float
        Samples with ``t < t_skip`` are excluded from the error metrics [s].

    Returns
    -------
    dict
        JSON-ready: ``thrust_rel_err_pct``, ``afr_rel_err_pct``, ``thrust_rmse_kgf``,
        ``afr_rmse``, ``diverged``, ``step_ms``, ``fallbacks``, ``constraint_violation_max``,
        ``n_samples``, ``t_skip_s``.
    """
    t = np.asarray(t, dtype=float).reshape(-1)
    ref = np.asarray(reference, dtype=float)
    out = np.asarray(output, dtype=float)
    n = t.size
    if ref.shape != (n, 2):
        raise ValueError(f"reference must have shape ({n}, 2), got {ref.shape}")
    if out.shape != (n, 2):
        raise ValueError(f"output must have shape ({n}, 2), got {out.shape}")
    u = None
    if inputs is not None:
        u = np.asarray(inputs, dtype=float)
        if u.shape != (n, 2):
            raise ValueError(f"inputs must have shape ({n}, 2), got {u.shape}")
    lim = dict(DEFAULT_LIMITS)
    if limits:
        lim.update(limits)

    sel = t >= t_skip
    r, y = ref[sel], out[sel]
    thrust_ok = r[:, 0] >= thrust_ref_floor_n
    e_t = 100.0 * (y[thrust_ok, 0] - r[thrust_ok, 0]) / r[thrust_ok, 0]
    e_l = 100.0 * (y[:, 1] - r[:, 1]) / r[:, 1]
    finite = bool(np.all(np.isfinite(out)) and (u is None or np.all(np.isfinite(u))))
    ts = t[sel]
    with np.errstate(invalid="ignore"):
        out_t = np.zeros(ts.size, dtype=bool)
        out_t[thrust_ok] = ~(np.abs(e_t) <= diverge_thrust_pct)
        out_l = ~(np.abs(e_l) <= diverge_afr_pct)
    big = _persistent(ts, out_t, diverge_hold_s) or _persistent(ts, out_l, diverge_hold_s)
    dT = (y[:, 0] - r[:, 0]) / KGF
    dl = y[:, 1] - r[:, 1]
    viol = [
        _violation(out[:, 0], *lim["thrust"]),
        _violation(out[:, 1], *lim["lambda"]),
    ]
    if u is not None:
        viol += [_violation(u[:, 0], *lim["tps"]), _violation(u[:, 1], *lim["fuel"])]
    return {
        "thrust_rel_err_pct": _minmax(e_t),
        "afr_rel_err_pct": _minmax(e_l),
        "thrust_rmse_kgf": float(np.sqrt(np.mean(dT**2))) if dT.size else float("nan"),
        "afr_rmse": float(np.sqrt(np.mean(dl**2))) if dl.size else float("nan"),
        "diverged": (not finite) or big,
        "step_ms": percentiles_ms(step_s if step_s is not None else []),
        "fallbacks": int(fallbacks),
        "constraint_violation_max": float(max(viol)),
        "n_samples": int(sel.sum()),
        "t_skip_s": float(t_skip),
    }


# ------------------------------------------------------------------------ a bench run
#: The controller's counters in its ``/diagnostics`` entry, carried into a run's summary.
CONTROLLER_COUNTS = ("periods", "waiting_periods", "safe_periods", "stale_inputs",
                     "invalid_inputs", "reference_faults", "late_periods", "skipped_periods")
#: Counters of the link-delay compensation (issue 15: periods stepped from the prediction,
#: periods left on the grid instant); in a summary only when the controller reported them
#: (a bag recorded before they existed analyses to its own summary).
LINK_COUNTS = ("predicted_periods", "unaligned_periods")
#: Leading values of ``/dfls/sim/truth`` (``position``) a run's metrics use, in order.
TRUTH_FIELDS = ("engine_speed", "engine_torque", "lambda", "thrust_fan_map", "throttle_pct",
                "fuel_kg_s")
#: Keys of :func:`run_metrics` that only wall-clock time can measure (left out in sim time).
WALL_CLOCK_KEYS = ("sensor_to_command_ms", "control_period_jitter_ms", "period_start_delay_ms")
CONTROL_PERIOD_S = 0.1


@dataclass(frozen=True)
class PeriodRecord:
    """One control period from the controller's ``/diagnostics`` entry."""

    period_start_ns: int            # when it ran (node clock)
    solve_ms: float                 # compute time
    latency_ms: float               # sensor stamp -> command published (NaN in lockstep)
    fallbacks: int | None = None    # cumulative, as reported
    counts: Mapping[str, int] = field(default_factory=dict)  # CONTROLLER_COUNTS, cumulative


def parse_period(values: Mapping[str, str]) -> tuple[int, PeriodRecord] | None:
    """``(control_time_ns, PeriodRecord)`` from a controller diagnostics entry's key/values;
    None when a timing key is missing or not a number (the entry is not a period report)."""
    try:
        ct = int(values["control_time_ns"])
        rec = PeriodRecord(int(values["period_start_ns"]), float(values["solve_ms"]),
                           float(values["latency_ms"]),
                           int(values["fallbacks"]) if "fallbacks" in values else None,
                           {k: int(values[k]) for k in CONTROLLER_COUNTS + LINK_COUNTS
                            if k in values})
    except (KeyError, TypeError, ValueError):
        return None
    return ct, rec


@dataclass
class RunRecord:
    """The signals a run's metrics are computed from, each keyed by the messages' own stamps
    [ns] (never by receive or log time): what ``dfls-bench``'s monitor collects and what
    ``dfls-analyze`` reads back from the bag.

    ``truth``: stamp -> the :data:`TRUTH_FIELDS` values of ``/dfls/sim/truth``;
    ``thrust_truth``: stamp -> fan_sim's true thrust [N]; ``thrust_meas`` / ``lambda_meas``:
    the measured thrust [N] and lambda (used only when there is no truth: a real bench);
    ``periods``: control instant -> :class:`PeriodRecord`; ``commands_nonfinite``: commands
    with a non-finite value.
    """

    truth: dict[int, tuple[float, ...]] = field(default_factory=dict)
    thrust_truth: dict[int, float] = field(default_factory=dict)
    thrust_meas: dict[int, float] = field(default_factory=dict)
    lambda_meas: dict[int, float] = field(default_factory=dict)
    periods: dict[int, PeriodRecord] = field(default_factory=dict)
    commands_nonfinite: int = 0


def run_metrics(rec: RunRecord, reference: Callable[[np.ndarray], np.ndarray],
                profile_start_ns: int, duration_s: float | None, sim_time: bool,
                t_skip: float = 2.0) -> dict[str, Any]:
    """Metrics of a bench run: the one function behind ``dfls-bench``'s summary and
    ``dfls-analyze``'s first block, so the two agree by construction.

    ``reference(t)`` gives (len(t), 2) [thrust N, lambda] at ``t`` seconds since the profile
    start (the profile the reference node serves). Samples and control periods count from
    ``profile_start_ns`` to ``profile_start_ns + duration_s`` (inclusive; no end when
    ``duration_s`` is None). Outputs are the truth (``thrust_truth`` at a stamp, else the
    truth's fan-map thrust; the truth's lambda), or, without truth, the measured thrust with
    the measured lambda interpolated to its stamps. The :func:`tracking_metrics` keys plus
    ``controller_counts``, ``safe_periods``, ``outputs``, ``commands_nonfinite`` and, in wall-
    clock time only (:data:`WALL_CLOCK_KEYS`), latency and period timing.

    Raises ``ValueError`` when there is no sample in the run's span.
    """
    start = int(profile_start_ns)
    end = start + int(round(duration_s * 1e9)) if duration_s is not None else None

    def span(keys: Iterable[int]) -> list[int]:
        return sorted(k for k in keys if k >= start and (end is None or k <= end))

    measured = not rec.truth
    if measured:
        ts = span(rec.thrust_meas)
        lt = sorted(rec.lambda_meas)
        if not ts or not lt:
            raise ValueError("no thrust/lambda samples in the run's span")
        t_ns = np.array(ts, dtype=np.int64)
        lam = np.interp(t_ns, np.array(lt, dtype=np.int64), [rec.lambda_meas[t] for t in lt])
        out = np.column_stack([[rec.thrust_meas[t] for t in ts], lam])
        inputs = None
    else:
        ts = span(rec.truth)
        if not ts:
            raise ValueError("no truth samples in the run's span")
        t_ns = np.array(ts, dtype=np.int64)
        rows = np.array([rec.truth[t][:len(TRUTH_FIELDS)] for t in ts], dtype=float)
        thrust = np.array([rec.thrust_truth.get(t, r) for t, r in zip(ts, rows[:, 3],
                                                                    strict=True)])
        out = np.column_stack([thrust, rows[:, 2]])
        inputs = rows[:, 4:6]
    t = (t_ns - start) * 1e-9
    ref = np.asarray(reference(t), dtype=float).reshape(-1, 2)
    # timing over the same window as the errors (t >= t_skip: no start-up transient)
    instants = [k for k in span(rec.periods) if k >= start + t_skip * 1e9]
    timing = np.array([(rec.periods[k].period_start_ns, rec.periods[k].solve_ms,
                        rec.periods[k].latency_ms) for k in instants],
                      dtype=float).reshape(-1, 3)
    # the controller's cumulative counters as of the run's last control period
    last = next((rec.periods[k] for k in reversed(span(rec.periods))), None)
    fallbacks = last.fallbacks if last is not None and last.fallbacks is not None else 0
    m = tracking_metrics(t, ref, out, inputs=inputs, step_s=timing[:, 1] * 1e-3,
                         fallbacks=fallbacks, t_skip=t_skip)
    counts = dict(last.counts) if last is not None else {}
    m["controller_counts"] = {k: int(counts.get(k, 0)) for k in CONTROLLER_COUNTS}
    m["controller_counts"].update({k: int(counts[k]) for k in LINK_COUNTS if k in counts})
    m["safe_periods"] = m["controller_counts"]["safe_periods"]
    m["outputs"] = "measured (sensor noise included)" if measured else "true plant output"
    if not sim_time:
        m["sensor_to_command_ms"] = percentiles_ms(timing[:, 2] * 1e-3)
        if len(timing) > 2:  # the controller's own period start times (node clock)
            gaps = np.diff(timing[:, 0].astype(np.int64)) * 1e-9
            m["control_period_jitter_ms"] = percentiles_ms(np.abs(gaps - CONTROL_PERIOD_S))
            # how long after its control instant each period ran: the sensor samples' phase
            # plus the input delay
            m["period_start_delay_ms"] = percentiles_ms(
                (timing[:, 0] - np.array(instants, dtype=float)) * 1e-9)
    m["commands_nonfinite"] = int(rec.commands_nonfinite)
    return m


# ------------------------------------------------------------------------ strict JSON
def json_safe(obj: Any) -> Any:
    """``obj`` with every non-finite float as None (JSON ``null``), numpy scalars and arrays
    as Python values, paths as strings: what :func:`dumps_strict` writes."""
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_safe(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, (str, int, bool)) or obj is None:
        return obj
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def dumps_strict(obj: Any, indent: int | None = 2) -> str:
    """Strict JSON text (``null`` for NaN/inf, never the non-standard ``NaN``)."""
    return json.dumps(json_safe(obj), indent=indent, allow_nan=False)
