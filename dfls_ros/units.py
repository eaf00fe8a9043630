"""Unit conversions used only at the edges (reports, plots, CLI output).

Everything inside dfls_ros is SI (REP-103): rad/s, N, N.m, kg/s, Pa. These helpers make the
conversion to the units people read on a bench (rpm, kgf, %) visible where it happens.
"""

from __future__ import annotations

import math

#: Newtons per kilogram-force (standard gravity, exact by definition).
KGF = 9.80665

RPM_PER_RAD_S = 60.0 / (2.0 * math.pi)


def rad_s_to_rpm(omega: float) -> float:
    """Angular speed in rad/s -> rev/min."""
    return omega * RPM_PER_RAD_S


def rpm_to_rad_s(rpm: float) -> float:
    """Angular speed in rev/min -> rad/s."""
    return rpm / RPM_PER_RAD_S


def n_to_kgf(force: float) -> float:
    """Force in N -> kgf."""
    return force / KGF


def kgf_to_n(force_kgf: float) -> float:
    """Force in kgf -> N."""
    return force_kgf * KGF


def fraction_to_pct(x: float) -> float:
    """Fraction 0..1 -> percent (throttle position on the wire is a fraction)."""
    return 100.0 * x


def pct_to_fraction(pct: float) -> float:
    """Percent -> fraction 0..1."""
    return pct / 100.0
