"""Tracking metrics against hand-computed values."""

from __future__ import annotations

import numpy as np
import pytest

from dfls_ros.metrics import tracking_metrics
from dfls_ros.units import KGF


def _run(n=101):
    t = np.linspace(0.0, 10.0, n)
    ref = np.column_stack((np.full(n, 50 * KGF), np.full(n, 1.0)))
    out = ref.copy()
    u = np.column_stack((np.full(n, 40.0), np.full(n, 0.003)))
    return t, ref, out, u


def test_perfect_tracking():
    t, ref, out, u = _run()
    m = tracking_metrics(t, ref, out, u, step_s=np.full(t.size, 2e-4), fallbacks=0)
    assert m["thrust_rel_err_pct"] == {"min": 0.0, "max": 0.0}
    assert m["thrust_rmse_kgf"] == 0.0 and m["afr_rmse"] == 0.0
    assert not m["diverged"] and m["constraint_violation_max"] == 0.0
    assert m["step_ms"]["p50"] == pytest.approx(0.2)
    assert m["n_samples"] == 81  # t >= 2 s


def test_errors_and_skip_window():
    t, ref, out, u = _run()
    out[t < 2.0, 0] *= 3.0  # huge error inside the skipped window: ignored
    out[50, 0] = 51 * KGF  # +2 %
    out[60, 1] = 0.98  # -2 %
    m = tracking_metrics(t, ref, out, u)
    assert m["thrust_rel_err_pct"]["max"] == pytest.approx(2.0)
    assert m["thrust_rel_err_pct"]["min"] == pytest.approx(0.0)
    assert m["afr_rel_err_pct"]["min"] == pytest.approx(-2.0)
    assert m["thrust_rmse_kgf"] == pytest.approx(np.sqrt(1.0 / 81))
    assert m["afr_rmse"] == pytest.approx(np.sqrt(0.02**2 / 81))
    assert not m["diverged"]


def test_divergence_and_violations():
    t, ref, out, u = _run()
    out[70, 0] = 160 * KGF  # above 150 kgf: 10/150 of the range, and > 20 % error
    u[30, 0] = 95.0  # 5 / 85 of the TPS range
    m = tracking_metrics(t, ref, out, u)
    assert not m["diverged"]  # one sample out (e.g. a reference step) is not divergence
    assert m["constraint_violation_max"] == pytest.approx(10 / 150)
    out[40:61, 1] = 1.2  # AFR +20 % for 2.0 s without a break
    assert tracking_metrics(t, ref, out, u)["diverged"]
    out[40:61, 1] = 1.0
    out[-1, 0] = 70 * KGF  # out of bounds at the end of the run
    assert tracking_metrics(t, ref, out, u)["diverged"]
    out[-1, 0] = 50 * KGF
    out[70, 0] = np.nan
    assert tracking_metrics(t, ref, out, u)["diverged"]


def test_shape_check():
    t, ref, out, u = _run()
    with pytest.raises(ValueError, match="output"):
        tracking_metrics(t, ref, out[:-1], u)
