"""The coupled DFLS plant: two-stroke MVEM -> belt -> ducted fan on one shaft ODE.

Engine crankshaft and fan are one rigid drive train through the belt (ratio ``g = omega /
Omega``), so there is a single speed state and eq. (1) holds with the total inertia reflected
to the crankshaft, ``I = I_engine + I_fan / g^2``, and the fan's absorbed power as the load
``P_b = P_UDF(omega / g)`` (eq. 6). The measured engine (brake) torque is eq. (2); thrust is the
ducted-fan thrust at the fan speed (eqs. 4, 7) with ``thrust_model: fan_speed`` (the default),
or, with ``thrust_model: absorbed_power`` (the paper's section 2.3, ``config/plant_paper.yaml``),
the thrust of the fan absorbing the engine's output power ``Q_eng * omega`` (eqs. 2, 4-7: the
same fan map inverted at that power). The two are equal at every equilibrium; in transients the
second credits the fan with the power that is accelerating (or, decelerating, taken from) the
shaft's inertia. The shaft dynamics are the same in both.

State ``x = [p_m, m_ff, m_d1, m_d2, m_d3, omega]`` (Pa, kg, kg/s x3, rad/s); inputs held
constant over a call to :meth:`DFLSPlant.step` (zero-order hold, as a real actuator between
commands); fixed-step RK4 with substeps of at most ``integration.h_max``.

Drift and faults (:mod:`dfls_ros.plant.drift`; the groups ``weather``, ``wear``,
``actuator_error``, ``sensor_error`` of the parameters, with their optional ``schedule``) are
evaluated at the start of each :meth:`DFLSPlant.step` at the scenario time ``t -
scenario_t0`` and held over the step. With all of them neutral and no schedule the plant runs
the exact code path of the nominal model (no drift evaluation at all).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from dfls_ros.plant.drift import NEUTRAL, DriftValues
from dfls_ros.plant.engine import TwoStrokeMVEM
from dfls_ros.plant.fan import DuctedFan, cached_fan
from dfls_ros.plant.params import PlantParams, load_plant_params


def brentq(f: Callable[[float], float], a: float, b: float, **kw: float) -> float:
    """scipy's ``brentq``, imported on first use: scipy costs ~0.4 s of every node's start-up,
    and only the equilibrium and inverse solves need it."""
    from scipy.optimize import brentq as scipy_brentq

    return scipy_brentq(f, a, b, **kw)


def expm(m: np.ndarray) -> np.ndarray:
    """scipy's matrix exponential, imported on first use (see :func:`brentq`)."""
    from scipy.linalg import expm as scipy_expm

    return scipy_expm(m)


STATE_NAMES = ("manifold_pressure", "fuel_film", "fuel_delay_1", "fuel_delay_2",
               "fuel_delay_3", "engine_speed")
STATE_UNITS = ("Pa", "kg", "kg/s", "kg/s", "kg/s", "rad/s")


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
    fuel_flow: float          # kg/s, injection command accepted (after clamp; ECU's view)
    throttle: float           # %, TPS command accepted (after clamp; ECU's view)
    fan_speed: float          # rad/s
    fuel_film: float          # kg, wall-film mass
    clamped: bool             # the requested input was outside the actuator limits
    fuel_injected: float = math.nan  # kg/s, fuel really injected (actuator_error drift)
    throttle_plate: float = math.nan  # %, real throttle plate position (offset and lag)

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
        self.fan: DuctedFan = cached_fan(p)  # read-only maps, shared per fan group
        self.engine = TwoStrokeMVEM(p)
        self._gear = p.transmission.gear_ratio
        self._inertia = p.crankshaft.I_engine + p.fan.I_fan / self._gear**2
        self._omega_min = p.crankshaft.omega_min
        self.thrust_model = p.thrust_model
        self._absorbed = p.thrust_model == "absorbed_power"
        self._h_max = p.integration.h_max
        a = p.actuators
        self.u_min = (a.tps_min, a.fuel_min)
        self.u_max = (a.tps_max, a.fuel_max)
        self.t = 0.0
        self._x = [p.ambient.p_amb, 0.0, 0.0, 0.0, 0.0, self._omega_min]
        self._u = (a.tps_min, a.fuel_min)
        self._clamped = False
        self._fuel_cache: dict[float, tuple[tuple, ...]] = {}
        # drift: None = the nominal plant (no drift code runs at all)
        sched = p.drift_schedule()
        self.drift = None if sched.neutral else sched
        self.scenario_t0 = 0.0  # plant time at which the scenario clock starts [s]
        self._rho_f = 1.0  # fan air density / nominal
        self._dv = NEUTRAL  # drift values applied to the model
        self._u_true = self._u  # (throttle plate %, injected fuel kg/s) in force
        self._plate = self._u[0]  # throttle plate [%] (lags its target with throttle_tau)

    # -- drift ---------------------------------------------------------------------------
    def drift_values(self, t: float | None = None) -> DriftValues:
        """Drift parameters in force at plant time t (default: now)."""
        if self.drift is None:
            return NEUTRAL
        return self.drift.at((self.t if t is None else t) - self.scenario_t0)

    def _sync_drift(self) -> DriftValues:
        """Apply the drift in force now to the model (engine constants, fan density)."""
        dv = self.drift_values()
        if dv != self._dv:
            self.engine.set_drift(dv.p_amb_factor, dv.T_amb_offset, dv.eta_factor,
                                  dv.friction_factor, dv.delivery_factor)
            self._rho_f = dv.density_factor(self.params.ambient.T_amb)
            self._dv = dv
        return dv

    def _true_input(self, u: tuple[float, float]) -> tuple[float, float]:
        """(plate target %, injected fuel kg/s) the actuators make of the accepted command."""
        dv = self._dv
        if dv is NEUTRAL:
            return u
        plate = min(max(u[0] + dv.throttle_offset, 0.0), 100.0)
        return plate, max(dv.injector_gain * u[1] + dv.injector_offset, 0.0)

    def _command_for(self, plate: float, fuel: float) -> tuple[float, float]:
        """Inverse of :meth:`_true_input` (unclamped)."""
        dv = self._dv
        if dv is NEUTRAL:
            return plate, fuel
        return plate - dv.throttle_offset, (fuel - dv.injector_offset) / dv.injector_gain

    def measure(self, thrust: float, lam: float) -> tuple[float, float]:
        """What the force meter and the lambda sensor read now (no noise) for true values."""
        if self.drift is None:
            return thrust, lam
        dv = self.drift_values()
        return dv.measured_thrust(thrust), dv.measured_lambda(lam)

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
        w = omega if omega > self._omega_min else self._omega_min
        return (w, *self.engine.shaft_terms(p_m, m_fd, w))

    def _slow_rates(self, y: list[float], p_m: float, fuel: float) -> list[float]:
        """d/dt of [m_ff, m_d1, m_d2, m_d3, omega] with the manifold pressure held."""
        e = self.engine
        m_ff, d1, d2, d3, omega = y
        w = omega if omega > self._omega_min else self._omega_min
        _, _, p_ind, p_fric = e.shaft_terms(p_m, d3, w)
        evaporation = m_ff / e.tau_film
        m_fc = (1.0 - e.x_film) * fuel + evaporation
        rate = e.delay_rate
        p_load = self.fan.power_at_speed(omega / self._gear) * self._rho_f
        domega = (p_ind - p_fric - p_load) / (self._inertia * w)  # eq. (1)
        if omega <= self._omega_min and domega < 0.0:
            domega = 0.0  # stalled: the model does not run the engine backwards
        return [e.x_film * fuel - evaporation, rate * (m_fc - d1), rate * (d1 - d2),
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

    def _shaft_accel(self, omega: float, p_m: float, m_fd: float) -> float:
        """domega/dt [rad/s^2] of eq. (1) for the coupled shaft."""
        w = omega if omega > self._omega_min else self._omega_min
        _, _, p_ind, p_fric = self.engine.shaft_terms(p_m, m_fd, w)
        domega = (p_ind - p_fric - self.fan.power_at_speed(omega / self._gear) * self._rho_f) / (
            self._inertia * w)
        return 0.0 if omega <= self._omega_min and domega < 0.0 else domega

    def _fuel_propagator(self, h: float) -> tuple[tuple, ...]:
        """Exact flow of the linear fuel path z = [m_ff, m_d1, m_d2, m_d3] over h/2 and h.

        ``dz/dt = M z + b m_fi`` (wall film then the Erlang delay chain) is linear with the
        injection held, so ``z(t + s) = E(s) z + g(s) m_fi`` with ``E = expm(M s)``,
        ``g = M^-1 (E - I) b``. Cached per substep length.
        """
        cached = self._fuel_cache.get(h)
        if cached is None:
            e = self.engine
            r, tf, xf = e.delay_rate, e.tau_film, e.x_film
            m = np.array([[-1.0 / tf, 0, 0, 0], [r / tf, -r, 0, 0], [0, r, -r, 0],
                          [0, 0, r, -r]])
            b = np.array([xf, r * (1.0 - xf), 0.0, 0.0])
            mats = []
            for s in (0.5 * h, h):
                big = expm(m * s)
                mats += [big, np.linalg.solve(m, (big - np.eye(4)) @ b)]
            # plain-float rows: 4x4 numpy products cost more than the arithmetic here
            cached = tuple(tuple(map(tuple, a.tolist())) if a.ndim == 2 else tuple(a.tolist())
                           for a in mats)
            if len(self._fuel_cache) >= 64:  # bounded: callers with jittery dt rotate keys
                self._fuel_cache.clear()
            self._fuel_cache[h] = cached
        return cached

    def _integrate(self, x: list[float], area: float, fuel: float, dt: float,
                   plate: tuple[float, float, float] | None = None) -> list[float]:
        """Advance the state dt seconds with the inputs held.

        Per substep h (Strang splitting): manifold half step (exponential Euler), then the
        fuel path exactly (linear) and the shaft speed by RK4 using the exact fuel path at the
        RK4 stage times, then the second manifold half step. ``plate = (start %, target %,
        tau s)``: a throttle lag, the plate's exact first-order path evaluated at the middle
        of each manifold half step (``area`` is then unused).
        """
        n_sub = max(1, math.ceil(dt / self._h_max - 1e-9))
        h = dt / n_sub
        e_half, g_half, e_full, g_full = self._fuel_propagator(h)
        z0, z1, z2, z3 = x[1:5]
        p_m, omega = x[0], x[5]
        accel = self._shaft_accel
        e_area = self.engine.throttle_area
        r3 = e_half[3]
        q0, q1, q2, q3 = e_full
        gh3, (g0, g1, g2, g3) = g_half[3] * fuel, g_full
        for i in range(n_sub):
            if plate is not None:
                p0, target, tau = plate
                area = e_area(target + (p0 - target) * math.exp(-(i + 0.25) * h / tau))
            p_m = self._manifold_step(p_m, area, omega, 0.5 * h)
            d3_0 = z3
            d3_half = r3[0] * z0 + r3[1] * z1 + r3[2] * z2 + r3[3] * z3 + gh3
            z0, z1, z2, z3 = (
                q0[0] * z0 + g0 * fuel,
                q1[0] * z0 + q1[1] * z1 + g1 * fuel,
                q2[0] * z0 + q2[1] * z1 + q2[2] * z2 + g2 * fuel,
                q3[0] * z0 + q3[1] * z1 + q3[2] * z2 + q3[3] * z3 + g3 * fuel,
            )
            d3_1 = z3
            k1 = accel(omega, p_m, d3_0)
            k2 = accel(omega + 0.5 * h * k1, p_m, d3_half)
            k3 = accel(omega + 0.5 * h * k2, p_m, d3_half)
            k4 = accel(omega + h * k3, p_m, d3_1)
            omega += h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
            if omega < self._omega_min:
                omega = self._omega_min
            if plate is not None:
                area = e_area(target + (p0 - target) * math.exp(-(i + 0.75) * h / tau))
            p_m = self._manifold_step(p_m, area, omega, 0.5 * h)
        return [p_m, z0, z1, z2, z3, omega]

    def _output(self, x: Sequence[float], u: tuple[float, float], clamped: bool,
                u_true: tuple[float, float] | None = None) -> PlantOutput:
        p_m, omega = x[0], x[5]
        plate, fuel_in = u if u_true is None else u_true
        w, m_as, lam, p_ind, p_fric = self._powers(p_m, x[4], omega)
        torque = (p_ind - p_fric) / w  # eq. (2)
        if self._absorbed:  # the paper: the fan absorbs the engine's output power
            thrust = self.thrust_at_power(torque * omega)
        else:
            thrust = self.fan.thrust_at_speed(omega / self._gear) * self._rho_f
        return PlantOutput(
            t=self.t,
            engine_speed=omega,
            engine_torque=torque,
            lambda_=lam,
            thrust=thrust,
            manifold_pressure=p_m,
            air_flow=m_as,
            fuel_flow=u[1],
            throttle=u[0],
            fan_speed=omega / self._gear,
            fuel_film=x[1],
            clamped=clamped,
            fuel_injected=fuel_in,
            throttle_plate=plate,
        )

    def thrust_at_power(self, power: float) -> float:
        """Thrust [N] of the fan absorbing ``power`` [W] in the air in force (density factor
        rho_f: it absorbs rho_f P_UDF(Omega) and gives rho_f T_DF(Omega)); 0 for power <= 0."""
        if not power > 0.0:
            return 0.0
        rho_f = self._rho_f
        return self.fan.thrust_at_speed(self.fan.speed_for_power(power / rho_f)) * rho_f

    # -- public API ----------------------------------------------------------------------
    def step(self, u: Sequence[float], dt: float, t_end: float | None = None) -> PlantOutput:
        """Advance ``dt`` seconds with input u = (TPS %, fuel kg/s) held; return the outputs.

        ``t_end``: the plant time after the step, for an owner that keeps time in integer
        nanoseconds (default ``t + dt``); the drift is evaluated at the start of the step
        (held over it) and again at ``t_end`` (the outputs' instant).
        """
        if not (math.isfinite(dt) and dt > 0.0):
            raise ValueError(f"plant step dt must be a positive finite time, got {dt!r}")
        (tps, fuel), clamped = self.clamp(u)
        if self.drift is None:
            self._x = self._integrate(self._x, self.engine.throttle_area(tps), fuel, dt)
            self._u_true = (tps, fuel)
        else:
            dv = self._sync_drift()
            target, fuel_in = self._true_input((tps, fuel))
            p0 = self._plate
            if dv.throttle_tau > 0.0 and p0 != target:
                self._x = self._integrate(self._x, 0.0, fuel_in, dt,
                                          plate=(p0, target, dv.throttle_tau))
                self._plate = target + (p0 - target) * math.exp(-dt / dv.throttle_tau)
            else:
                self._x = self._integrate(self._x, self.engine.throttle_area(target), fuel_in,
                                          dt)
                self._plate = target
            self._u_true = (self._plate, fuel_in)
        self._u = (tps, fuel)
        self._clamped = clamped
        if t_end is None:
            self.t += dt
        else:
            self.t = float(t_end)
        if self.drift is not None:
            self._sync_drift()
        return self._output(self._x, self._u, clamped, self._u_true)

    def output(self) -> PlantOutput:
        """Outputs at the current state and last applied input (no time advance)."""
        return self._output(self._x, self._u, self._clamped, self._u_true)

    def _manifold_equilibrium(self, area: float, omega: float) -> float:
        """p_m [Pa] where throttle flow equals the engine's delivered air at speed omega."""
        e = self.engine

        def balance(p_m: float) -> float:
            return e.throttle_flow(area, p_m)[0] - e.delivered_air(p_m, omega)

        return brentq(balance, 1.0, e.p_amb, xtol=1e-7, rtol=1e-13)

    def _equilibrium_state(self, u: tuple[float, float]) -> list[float]:
        """Equilibrium state at the true (plate %, injected fuel) input u."""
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
        if self.drift is not None:
            self._sync_drift()
        u_true = self._true_input((tps, fuel))
        x = self._equilibrium_state(u_true)
        return self._output(x, (tps, fuel), clamped, u_true)

    def operating_point(self, thrust: float, lam: float) -> tuple[float, float]:
        """Inputs (TPS %, fuel kg/s) whose equilibrium gives ``thrust`` [N] at ``lam``.

        Inverse of :meth:`steady_state`: the fan fixes the speed for the thrust, lambda fixes
        fuel per air, and the power balance fixes the manifold pressure, hence the throttle
        area. With actuator errors in force, the command whose true input that is. Raises
        ValueError if the point is outside the actuator box.
        """
        if not (math.isfinite(thrust) and math.isfinite(lam) and thrust > 0.0 and lam > 0.0):
            raise ValueError(f"operating point needs finite thrust > 0 and lambda > 0, "
                             f"got {thrust!r}, {lam!r}")
        e, fan = self.engine, self.fan
        top = 5.0 * float(fan.speed_grid[-1])
        if self.drift is not None:
            self._sync_drift()
        rho_f = self._rho_f
        fan_speed = brentq(lambda w: fan.thrust_at_speed(w) * rho_f - thrust, 1.0, top)
        omega = fan_speed * self._gear
        p_load = fan.power_at_speed(fan_speed) * rho_f

        def net(p_m: float) -> float:
            air = e.delivered_air(p_m, omega)
            _, _, p_ind, p_fric = e.shaft_terms(p_m, air / (lam * e.l_th), omega)
            return p_ind - p_fric - p_load

        grid = np.linspace(2e3, e.p_amb * 0.9999, 120)
        values = [net(float(x)) for x in grid]
        for i in range(len(grid) - 1):
            if values[i] < 0.0 <= values[i + 1]:
                p_m = brentq(net, float(grid[i]), float(grid[i + 1]), xtol=1e-6)
                break
        else:
            raise ValueError(f"no equilibrium with thrust {thrust:.1f} N at lambda {lam:.3f}")
        air = e.delivered_air(p_m, omega)
        fuel = air / (lam * e.l_th)
        area = air / e.throttle_flow(1.0, p_m)[0]
        opening = (area - e.a_idle) / e.a_max
        if not 0.0 <= opening < 1.0:
            raise ValueError(f"thrust {thrust:.1f} N at lambda {lam:.3f} needs a throttle area "
                             "outside the throttle's range")
        tps = e.tps_closed + (100.0 - e.tps_closed) * math.acos(1.0 - opening) / (0.5 * math.pi)
        tps, fuel = self._command_for(tps, fuel)
        (tps_c, fuel_c), clamped = self.clamp((tps, fuel))
        if clamped:
            raise ValueError(f"thrust {thrust:.1f} N at lambda {lam:.3f} needs TPS {tps:.1f} % "
                             f"and fuel {fuel:.5f} kg/s, outside the actuator limits")
        return tps, fuel

    def reset(self, u: Sequence[float] | None = None, t: float = 0.0) -> PlantOutput:
        """Put the plant at the equilibrium of u (default: idle, minimum inputs); time = t."""
        (tps, fuel), clamped = self.clamp(u if u is not None else self.u_min)
        self.t = t
        if self.drift is not None:
            self._sync_drift()
        self._u_true = self._true_input((tps, fuel))
        self._plate = self._u_true[0]  # settled
        self._x = self._equilibrium_state(self._u_true)
        self._u = (tps, fuel)
        self._clamped = clamped
        return self.output()

    def get_state(self) -> np.ndarray:
        """Copy of the state vector (see :data:`STATE_NAMES`), plus time and last input.

        The throttle plate of a lagging throttle is not in it: a restored snapshot has the
        plate settled at its target."""
        return np.array([*self._x, self.t, *self._u], dtype=float)

    def set_state(self, snapshot: np.ndarray) -> None:
        """Restore a snapshot from :meth:`get_state` (e.g. for finite differences)."""
        snap = np.asarray(snapshot, dtype=float)
        if snap.shape != (len(STATE_NAMES) + 3,) or not np.all(np.isfinite(snap)):
            raise ValueError("plant state snapshot has the wrong shape or is not finite")
        self._x = [float(v) for v in snap[: len(STATE_NAMES)]]
        self.t = float(snap[len(STATE_NAMES)])
        self._u = (float(snap[-2]), float(snap[-1]))
        if self.drift is not None:
            self._sync_drift()
        self._u_true = self._true_input(self._u)
        self._plate = self._u_true[0]  # settled
