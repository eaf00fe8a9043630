"""The coupled DFLS plant: two-stroke MVEM -> belt -> ducted fan on one shaft ODE.

Engine crankshaft and fan are one rigid drive train through the belt (ratio ``g = omega /
Omega``), so there is a single speed state and eq. (1) holds with the total inertia reflected
to the crankshaft, ``I = I_engine + I_fan / g^2``, and the fan's absorbed power as the load
``P_b = P_UDF(omega / g)`` (eq. 6). The measured engine (brake) torque is eq. (2); thrust is the
ducted-fan thrust at the fan speed (eqs. 4, 7).

State ``x = [p_m, m_ff, m_d1, m_d2, m_d3, omega]`` (Pa, kg, kg/s x3, rad/s); inputs held
constant over a call to :meth:`DFLSPlant.step` (zero-order hold, as a real actuator between
commands); fixed-step RK4 with substeps of at most ``integration.h_max``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import brentq

from dfls_ros.plant.engine import TwoStrokeMVEM
from dfls_ros.plant.fan import DuctedFan
from dfls_ros.plant.params import PlantParams, load_plant_params

STATE_NAMES = ("manifold_pressure", "fuel_film", "fuel_delay_1", "fuel_delay_2",
               "fuel_delay_3", "engine_speed")
STATE_UNITS = ("Pa", "kg", "kg/s", "kg/s", "kg/s", "rad/s")
_SLOW = range(5)  # indices of the non-stiff states [m_ff, m_d1, m_d2, m_d3, omega]


@dataclass(frozen=True)
class PlantOutput:
    """What the bench measures (true values, no sensor noise), plus internal states. SI."""

    t: float                  # s, plant time
    engine_speed: float       # rad/s, crankshaft
    engine_torque: float      # N.m, brake torque Q_eng, eq. (2)
    lambda_: float            # 1, normalised AFR, eq. (3)
    thrust: float             # N, ducted fan thrust T_DF, eq. (7)
    manifold_pressure: float  # Pa
    air_flow: float           # kg/s, delivered air m_as
    fuel_flow: float          # kg/s, injection actually applied (after clamp)
    throttle: float           # %, TPS actually applied (after clamp)
    fan_speed: float          # rad/s
    fuel_film: float          # kg, wall-film mass
    clamped: bool             # the requested input was outside the actuator limits

    @property
    def brake_power(self) -> float:
        """Engine brake power Q_eng * omega [W]."""
        return self.engine_torque * self.engine_speed


class DFLSPlant:
    """Engine-driven ducted fan lift system (the physical bench).

    Parameters
    ----------
    params
        Plant parameters; default :func:`load_plant_params` (``config/plant.yaml``).

    Examples
    --------
    >>> plant = DFLSPlant()
    >>> out = plant.reset(u=(20.0, 0.0015))
    >>> out = plant.step(u=(30.0, 0.0020), dt=0.1)
    """

    def __init__(self, params: PlantParams | None = None) -> None:
        self.params = params if params is not None else load_plant_params()
        p = self.params
        self.fan = DuctedFan(p)
        self.engine = TwoStrokeMVEM(p)
        self._gear = p.transmission.gear_ratio
        self._inertia = p.crankshaft.I_engine + p.fan.I_fan / self._gear**2
        self._omega_min = p.crankshaft.omega_min
        self._h_max = p.integration.h_max
        a = p.actuators
        self.u_min = (a.tps_min, a.fuel_min)
        self.u_max = (a.tps_max, a.fuel_max)
        self.t = 0.0
        self._x = [p.ambient.p_amb, 0.0, 0.0, 0.0, 0.0, self._omega_min]
        self._u = (a.tps_min, a.fuel_min)
        self._clamped = False

    # -- inputs --------------------------------------------------------------------------
    def clamp(self, u: Sequence[float]) -> tuple[tuple[float, float], bool]:
        """Actuator limits: returns ((TPS %, fuel kg/s) applied, clamped?). NaN -> ValueError."""
        if len(u) != 2:
            raise ValueError(f"plant input u must be (TPS %, fuel kg/s), got {u!r}")
        tps, fuel = float(u[0]), float(u[1])
        if not math.isfinite(tps):
            raise ValueError(f"plant input TPS is not finite: {tps!r}")
        if not math.isfinite(fuel):
            raise ValueError(f"plant input fuel injection is not finite: {fuel!r}")
        tps_c = min(max(tps, self.u_min[0]), self.u_max[0])
        fuel_c = min(max(fuel, self.u_min[1]), self.u_max[1])
        return (tps_c, fuel_c), (tps_c != tps or fuel_c != fuel)

    # -- model ---------------------------------------------------------------------------
    def _powers(self, p_m: float, m_fd: float, omega: float) -> tuple[float, ...]:
        """(clipped speed, m_as, lambda, P_ind, P_f) at the given states (shared by all)."""
        e = self.engine
        w = omega if omega > self._omega_min else self._omega_min
        m_as = e.k_port * p_m * w
        lam = m_as / (m_fd * e.l_th) if m_fd > 0.0 else 10.0  # eq. (3)
        dr = m_as / (e.rho_amb_vd * w)
        p_ind = e.indicated_power(m_fd, lam, w, dr)
        return w, m_as, lam, p_ind, e.friction_power(w, p_m)

    def _slow_rates(self, y: list[float], p_m: float, fuel: float) -> list[float]:
        """d/dt of [m_ff, m_d1, m_d2, m_d3, omega] with the manifold pressure held."""
        e = self.engine
        m_ff, d1, d2, d3, omega = y
        w, _, _, p_ind, p_fric = self._powers(p_m, d3, omega)
        m_fc = (1.0 - e.x_film) * fuel + m_ff / e.tau_film
        rate = e.delay_rate
        p_load = self.fan.power_at_speed(omega / self._gear)
        domega = (p_ind - p_fric - p_load) / (self._inertia * w)  # eq. (1)
        if omega <= self._omega_min and domega < 0.0:
            domega = 0.0  # stalled: the model does not run the engine backwards
        return [e.x_film * fuel - m_ff / e.tau_film, rate * (m_fc - d1), rate * (d1 - d2),
                rate * (d2 - d3), domega]

    def _manifold_step(self, p_m: float, area: float, omega: float, tau: float) -> float:
        """Exponential-Euler step of the (stiff) manifold filling ODE over tau seconds.

        ``dp_m/dt = k (m_at(p_m) - m_as(p_m))`` is linearised at p_m and integrated exactly;
        near wide-open throttle its time constant is well under a millisecond, so an explicit
        step of that size would be unstable.
        """
        e = self.engine
        w = omega if omega > self._omega_min else self._omega_min
        m_at, dm_at = e.throttle_flow(area, p_m)
        f = e.k_manifold * (m_at - e.k_port * w * p_m)
        a = -e.k_manifold * (dm_at - e.k_port * w)
        if a * tau < 1e-8:
            return p_m + f * tau
        return p_m + f * (-math.expm1(-a * tau)) / a

    def _integrate(self, x: list[float], area: float, fuel: float, dt: float) -> list[float]:
        """Strang splitting per substep: manifold half step, RK4 of the rest, manifold half."""
        n_sub = max(1, math.ceil(dt / self._h_max - 1e-9))
        h = dt / n_sub
        p_m, y = x[0], x[1:]
        f = self._slow_rates
        for _ in range(n_sub):
            p_m = self._manifold_step(p_m, area, y[4], 0.5 * h)
            k1 = f(y, p_m, fuel)
            k2 = f([y[i] + 0.5 * h * k1[i] for i in _SLOW], p_m, fuel)
            k3 = f([y[i] + 0.5 * h * k2[i] for i in _SLOW], p_m, fuel)
            k4 = f([y[i] + h * k3[i] for i in _SLOW], p_m, fuel)
            y = [y[i] + h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]) for i in _SLOW]
            if y[4] < self._omega_min:
                y[4] = self._omega_min
            p_m = self._manifold_step(p_m, area, y[4], 0.5 * h)
        return [p_m, *y]

    def _output(self, x: Sequence[float], u: tuple[float, float], clamped: bool) -> PlantOutput:
        p_m, omega = x[0], x[5]
        w, m_as, lam, p_ind, p_fric = self._powers(p_m, x[4], omega)
        return PlantOutput(
            t=self.t,
            engine_speed=omega,
            engine_torque=(p_ind - p_fric) / w,  # eq. (2)
            lambda_=lam,
            thrust=self.fan.thrust_at_speed(omega / self._gear),
            manifold_pressure=p_m,
            air_flow=m_as,
            fuel_flow=u[1],
            throttle=u[0],
            fan_speed=omega / self._gear,
            fuel_film=x[1],
            clamped=clamped,
        )

    # -- public API ----------------------------------------------------------------------
    def step(self, u: Sequence[float], dt: float) -> PlantOutput:
        """Advance ``dt`` seconds with input u = (TPS %, fuel kg/s) held; return the outputs."""
        if not (math.isfinite(dt) and dt > 0.0):
            raise ValueError(f"plant step dt must be a positive finite time, got {dt!r}")
        (tps, fuel), clamped = self.clamp(u)
        self._x = self._integrate(self._x, self.engine.throttle_area(tps), fuel, dt)
        self._u = (tps, fuel)
        self._clamped = clamped
        self.t += dt
        return self._output(self._x, self._u, clamped)

    def output(self) -> PlantOutput:
        """Outputs at the current state and last applied input (no time advance)."""
        return self._output(self._x, self._u, self._clamped)

    def _manifold_equilibrium(self, area: float, omega: float) -> float:
        """p_m [Pa] where throttle flow equals the engine's delivered air at speed omega."""
        e = self.engine

        def balance(p_m: float) -> float:
            return e.throttle_flow(area, p_m)[0] - e.delivered_air(p_m, omega)

        return brentq(balance, 1.0, e.p_amb, xtol=1e-7, rtol=1e-13)

    def _equilibrium_state(self, u: tuple[float, float]) -> list[float]:
        tps, fuel = u
        p = self.params
        area = self.engine.throttle_area(tps)

        def state_at(omega: float) -> list[float]:
            p_m = self._manifold_equilibrium(area, omega)
            m_ff = p.fuel.X_film * fuel * p.fuel.tau_film
            return [p_m, m_ff, fuel, fuel, fuel, omega]

        def net_power(omega: float) -> float:
            x = state_at(omega)
            return self._slow_rates(x[1:], x[0], fuel)[4] * self._inertia * omega

        grid = np.linspace(self._omega_min * 1.0001, 1500.0, 150)
        values = [net_power(float(w)) for w in grid]
        root = None
        for i in range(len(grid) - 1, 0, -1):  # highest stable equilibrium: + then -
            if values[i - 1] > 0.0 >= values[i]:
                root = brentq(net_power, float(grid[i - 1]), float(grid[i]),
                              xtol=1e-10, rtol=1e-13)
                break
        if root is None:
            root = self._omega_min if values[0] <= 0.0 else float(grid[-1])
        return state_at(root)

    def steady_state(self, u: Sequence[float]) -> PlantOutput:
        """Equilibrium outputs for constant input u (no change to the plant's state)."""
        (tps, fuel), clamped = self.clamp(u)
        x = self._equilibrium_state((tps, fuel))
        return self._output(x, (tps, fuel), clamped)

    def reset(self, u: Sequence[float] | None = None, t: float = 0.0) -> PlantOutput:
        """Put the plant at the equilibrium of u (default: idle, minimum inputs); time = t."""
        (tps, fuel), clamped = self.clamp(u if u is not None else self.u_min)
        self._x = self._equilibrium_state((tps, fuel))
        self._u = (tps, fuel)
        self._clamped = clamped
        self.t = t
        return self.output()

    def get_state(self) -> np.ndarray:
        """Copy of the state vector (see :data:`STATE_NAMES`), plus time and last input."""
        return np.array([*self._x, self.t, *self._u], dtype=float)

    def set_state(self, snapshot: np.ndarray) -> None:
        """Restore a snapshot from :meth:`get_state` (e.g. for finite differences)."""
        snap = np.asarray(snapshot, dtype=float)
        if snap.shape != (len(STATE_NAMES) + 3,) or not np.all(np.isfinite(snap)):
            raise ValueError("plant state snapshot has the wrong shape or is not finite")
        self._x = [float(v) for v in snap[: len(STATE_NAMES)]]
        self.t = float(snap[len(STATE_NAMES)])
        self._u = (float(snap[-2]), float(snap[-1]))
