"""Ducted fan: blade element theory with momentum-theory inflow, eqs. (4)-(7).

At start-up the static (hover, V = 0) blade-element/momentum solution is computed on a grid of
fan speeds, radially integrated over ``n_elements`` blade elements (chord taper, helical twist,
a lift/drag polar with stall and a Reynolds-number drag correction). The result is stored as
the coefficient maps ``k_T(Omega) = T/Omega^2`` and ``k_Q(Omega) = Q/Omega^2``, so one plant
step only interpolates. The duct is applied with the static thrust ratio of eq. (7) at equal
absorbed power: ``T_DF = 1.26 (S3/S2)^(1/3) T_UDF``.
"""

from __future__ import annotations

import math
from collections import OrderedDict

import numpy as np

from dfls_ros.plant.params import PlantParams

#: eq. (7): ducted/unducted static thrust ratio at equal power for S3/S2 = 1, 2^(1/3).
DUCT_RATIO_COEFF = 1.26

_GRID_POINTS = 256
_GRID_MIN = 10.0  # rad/s; below it the maps are held constant (Reynolds correction blows up)


def solve_bemt(p: PlantParams, fan_speed: float) -> tuple[float, float]:
    """Static unducted thrust [N] and torque [N.m] of the rotor at ``fan_speed`` [rad/s]
    (:func:`solve_bemt_grid` at one speed)."""
    thrust, torque = solve_bemt_grid(p, np.array([float(fan_speed)]))
    return float(thrust[0]), float(torque[0])


def solve_bemt_grid(p: PlantParams, fan_speeds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Static unducted thrust and torque of the rotor at each of ``fan_speeds`` [rad/s].

    Each element balances blade-element thrust
    ``dT = B 1/2 rho U^2 c (Cl cos(phi) - Cd sin(phi)) dr`` (eq. 4 integrand)
    with annulus momentum ``dT = 4 pi rho r v_i^2 dr`` (static momentum theory), solved for the
    induced velocity ``v_i`` by bisection; torque ``dQ = B 1/2 rho U^2 c (Cl sin(phi) +
    Cd cos(phi)) r dr`` (eq. 5 integrand). Every speed and element is solved at once (one
    array per bisection step: the map of 256 speeds takes ~0.1 s, not 1.5 s).

    Returns
    -------
    (T_UDF [N], Q_UDF [N.m]), one entry per speed
    """
    f = p.fan
    n_el = int(f.n_elements)
    edges = np.linspace(f.R_hub, f.R_tip, n_el + 1)
    r = 0.5 * (edges[1:] + edges[:-1])
    dr = np.diff(edges)
    chord = f.chord_root + (f.chord_tip - f.chord_root) * (r - f.R_hub) / (f.R_tip - f.R_hub)
    theta = np.arctan(f.R_tip * math.tan(f.theta_tip) / r)
    rho, nb = f.rho_air, f.n_blades
    ut = np.asarray(fan_speeds, dtype=float).reshape(-1, 1) * r  # (speeds, elements)

    def element_forces(vi: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        phi = np.arctan2(vi, ut)
        alpha = theta - phi
        cl = f.cl_max * np.tanh(f.cl_alpha * (alpha - f.alpha_0) / f.cl_max)
        u2 = ut * ut + vi * vi
        reynolds = np.sqrt(u2) * chord / f.nu_air
        cd = f.cd_0 * (reynolds / f.re_ref) ** -0.2 + f.k_cd * cl * cl
        q = 0.5 * rho * u2 * chord * nb
        d_thrust = q * (cl * np.cos(phi) - cd * np.sin(phi))
        d_torque = q * (cl * np.sin(phi) + cd * np.cos(phi)) * r
        return d_thrust, d_torque, 4.0 * math.pi * rho * r * vi * vi

    lo = np.zeros_like(ut)
    hi = ut.copy()
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        bet, _, mom = element_forces(mid)
        excess = bet - mom
        lo = np.where(excess > 0.0, mid, lo)
        hi = np.where(excess > 0.0, hi, mid)
    d_thrust, d_torque, _ = element_forces(0.5 * (lo + hi))
    return np.sum(d_thrust * dr, axis=1), np.sum(d_torque * dr, axis=1)


class DuctedFan:
    """Ducted fan with precomputed coefficient maps (cheap to evaluate per step).

    Parameters
    ----------
    params
        Plant parameters (group ``fan``).
    """

    def __init__(self, params: PlantParams) -> None:
        f = params.fan
        self.duct_ratio = DUCT_RATIO_COEFF * f.area_ratio ** (1.0 / 3.0)  # eq. (7)
        self.inertia = f.I_fan
        self._w0 = _GRID_MIN
        self._dw = (f.speed_max - _GRID_MIN) / (_GRID_POINTS - 1)
        self._n = _GRID_POINTS
        speeds = _GRID_MIN + self._dw * np.arange(_GRID_POINTS)
        t_udf, q_udf = solve_bemt_grid(params, speeds)
        self._kt = [float(x) for x in self.duct_ratio * t_udf / (speeds * speeds)]
        self._kq = [float(x) for x in q_udf / (speeds * speeds)]
        self.speed_grid = speeds
        self._power = [self._kq[i] * speeds[i] ** 3 for i in range(self._n)]

    # -- coefficient maps -------------------------------------------------------------------
    def _coeffs(self, fan_speed: float) -> tuple[float, float, float, float]:
        """(k_T, k_Q, dk_T/dOmega, dk_Q/dOmega) by linear interpolation of the maps."""
        x = (abs(fan_speed) - self._w0) / self._dw
        if x <= 0.0:
            return self._kt[0], self._kq[0], 0.0, 0.0
        i = int(x)
        if i >= self._n - 1:
            i = self._n - 2
        s = x - i
        kt0, kt1 = self._kt[i], self._kt[i + 1]
        kq0, kq1 = self._kq[i], self._kq[i + 1]
        return (kt0 + s * (kt1 - kt0), kq0 + s * (kq1 - kq0),
                (kt1 - kt0) / self._dw, (kq1 - kq0) / self._dw)

    def thrust_at_speed(self, fan_speed: float) -> float:
        """Ducted static thrust T_DF [N] at fan speed [rad/s], eqs. (4), (7)."""
        kt, _, _, _ = self._coeffs(fan_speed)
        return kt * fan_speed * fan_speed

    def torque_at_speed(self, fan_speed: float) -> float:
        """Absorbed shaft torque [N.m] at fan speed [rad/s], eq. (5)."""
        _, kq, _, _ = self._coeffs(fan_speed)
        return kq * fan_speed * abs(fan_speed)

    def power_at_speed(self, fan_speed: float) -> float:
        """Absorbed power P_UDF = Omega Q [W], eq. (6) (2 pi n Q with n in rev/s)."""
        x = (fan_speed - self._w0) / self._dw  # inlined _coeffs: this is the plant's hot path
        if x <= 0.0:
            kq = self._kq[0]
        else:
            i = int(x)
            if i >= self._n - 1:
                i = self._n - 2
            kq = self._kq[i] + (x - i) * (self._kq[i + 1] - self._kq[i])
        return kq * fan_speed * fan_speed * fan_speed

    def speed_for_power(self, power: float) -> float:
        """Fan speed [rad/s] at which the fan absorbs ``power`` [W] (inverse of eq. 6)."""
        if power <= self._power[0]:
            return self._w0 * max(power, 0.0) / self._power[0] if power > 0 else 0.0
        lo, hi = 0, self._n - 1
        if power >= self._power[hi]:
            # beyond the map: extrapolate with the cube law of the last point
            return float(self.speed_grid[hi] * (power / self._power[hi]) ** (1.0 / 3.0))
        while hi - lo > 1:
            mid = (lo + hi) // 2
            if self._power[mid] < power:
                lo = mid
            else:
                hi = mid
        w = float(self.speed_grid[lo])
        for _ in range(3):  # Newton on the interpolated map (monotone, converges fast)
            kt, kq, dkt, dkq = self._coeffs(w)
            f = kq * w**3 - power
            df = dkq * w**3 + 3.0 * kq * w * w
            w -= f / df
        return w

    def thrust_from_shaft(self, engine_torque: float, engine_speed: float,
                          gear_ratio: float | None = None) -> float:
        """Quasi-static thrust [N] of the fan absorbing the brake power Q_eng * omega, eq. (6)-(7).

        This is the paper's output map for the controller's C matrix; at equilibrium it equals
        the plant's thrust. ``gear_ratio`` is unused (power is ratio-invariant) but accepted.
        """
        return self.thrust_from_shaft_grad(engine_torque, engine_speed)[0]

    def thrust_from_shaft_grad(self, engine_torque: float,
                               engine_speed: float) -> tuple[float, float, float]:
        """(T [N], dT/dQ_eng [N/(N.m)], dT/domega [N/(rad/s)]) of :meth:`thrust_from_shaft`."""
        power = engine_torque * engine_speed
        if power <= 0.0:
            return 0.0, 0.0, 0.0
        w = self.speed_for_power(power)
        kt, kq, dkt, dkq = self._coeffs(w)
        thrust = kt * w * w
        dthrust_dw = dkt * w * w + 2.0 * kt * w
        dpower_dw = dkq * w**3 + 3.0 * kq * w * w
        dthrust_dpower = dthrust_dw / dpower_dw
        return thrust, dthrust_dpower * engine_speed, dthrust_dpower * engine_torque


_FAN_CACHE: OrderedDict[tuple, DuctedFan] = OrderedDict()
_FAN_CACHE_SIZE = 8


def cached_fan(params: PlantParams) -> DuctedFan:
    """The :class:`DuctedFan` of ``params.fan``, shared by every plant with the same fan group
    in this process (its maps take a second to build and are read-only afterwards)."""
    key = tuple(sorted(params.fan.as_dict().items()))
    fan = _FAN_CACHE.get(key)
    if fan is None:
        fan = DuctedFan(params)
        _FAN_CACHE[key] = fan
        if len(_FAN_CACHE) > _FAN_CACHE_SIZE:
            _FAN_CACHE.popitem(last=False)
    else:
        _FAN_CACHE.move_to_end(key)
    return fan
