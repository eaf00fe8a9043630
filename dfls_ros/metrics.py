r"""Tracking metrics of a closed-loop run: the one implementation shared by ``dfls-sim``, the
controller benchmark and the bag analysis.

Entry point: :func:`tracking_metrics` (arrays in, JSON-ready dict out).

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

from collections.abc import Sequence
from typing import Any

import numpy as np

from dfls_ros.units import KGF

__all__ = ["DEFAULT_LIMITS", "tracking_metrics", "percentiles_ms"]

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
