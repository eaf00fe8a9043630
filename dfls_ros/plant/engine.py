"""Two-stroke mean value engine model (MVEM), paper section 2.1, eqs. (1)-(3).

Four volumetric control units (paper, after [2022M]):

1. intake manifold filling: ``dp_m/dt = R T_m / V_m (m_at - m_as)`` with compressible
   throttle flow ``m_at`` (isentropic orifice, choked below the critical pressure ratio);
2. crankcase/cylinder scavenging: delivered air ``m_as = eta_del rho_m V_d omega / 2 pi``;
   a fraction ``k_f`` of the delivered charge short-circuits to the exhaust (it grows with
   over-scavenging and with the exhaust's detuning far below its tuned speed), the rest is
   trapped;
3. fuel injection: wall-film model (Aquino), a fast path ``(1 - X) m_fi`` and a slow path
   through the film ``dm_ff/dt = X m_fi - m_ff / tau_f``, then the injection-torque delay
   ``tau_d`` as a 3rd-order Erlang lag (a smooth, ODE-friendly transport delay);
4. crankshaft: eq. (1), ``I omega domega/dt = H_u eta_i (1 - k_f) m_f(t - tau_d) - P_f - P_b``.

The indicated efficiency ``eta_i = eta_max f_lambda(lambda) eta_sc(omega) eta_dr(DR)`` carries
the effects that close the paper's envelope (10 kgf idle from a minimum fuel flow that would
give several kW at constant efficiency):

* ``f_lambda``: power limited by trapped air in rich mixtures; at fixed air flow the power
  peaks at ``lambda_pmax`` and falls to zero at the lean limit;
* ``eta_sc = 1 / (1 + (omega_sc / omega)^n_sc)``: scavenging/combustion quality far below the
  tuned speed;
* ``eta_dr``: part-load combustion quality vs delivery ratio (residual gas, misfire), logistic.

Friction grows with the square of speed; throttling adds a pumping loss. :class:`TwoStrokeMVEM`
copies every parameter into plain floats once, because its methods run in the integrator's
inner loop (plain ``math``, no numpy).
"""

from __future__ import annotations

import math

from dfls_ros.plant.params import PlantParams

TWO_PI = 2.0 * math.pi
N_DELAY = 3  # order of the Erlang approximation of tau_d


class TwoStrokeMVEM:
    """Sub-models of the engine, all SI. Built once from :class:`PlantParams`."""

    def __init__(self, p: PlantParams) -> None:
        amb, thr, man, sc = p.ambient, p.throttle, p.manifold, p.scavenging
        cmb, fr, fu = p.combustion, p.friction, p.fuel
        g = amb.gamma
        self.p_amb = amb.p_amb
        self.g_exp1, self.g_exp2, self.g_fac = 2.0 / g, (g + 1.0) / g, 2.0 * g / (g - 1.0)
        self.pr_crit = (2.0 / (g + 1.0)) ** (g / (g - 1.0))
        self.pr_lin = man.pr_lin
        self.psi_crit = self._psi_isentropic(self.pr_crit)
        self.psi_lin = self._psi_isentropic(self.pr_lin)
        self.dpsi_lin = self.psi_lin / (1.0 - self.pr_lin)
        self.a_max = thr.n_throttles * math.pi * thr.d_throttle**2 / 4.0
        self.a_idle = thr.a_idle
        self.tps_closed = thr.tps_closed
        self.flow_coeff = thr.c_discharge * amb.p_amb / math.sqrt(amb.R_air * amb.T_amb)
        self.k_manifold = amb.R_air * man.T_m / man.V_m
        self.k_port = sc.eta_del * sc.V_d / (TWO_PI * amb.R_air * man.T_m)
        self.rho_amb_vd = amb.p_amb / (amb.R_air * amb.T_amb) * sc.V_d / TWO_PI
        self.v_d_2pi = sc.V_d / TWO_PI
        self.omega_ref = sc.omega_ref
        self.k_f0, self.k_f_dr, self.k_f_n = sc.k_f0, sc.k_f_dr, sc.k_f_n
        self.x_film, self.tau_film = fu.X_film, fu.tau_film
        self.l_th, self.h_u = fu.L_th, fu.H_u
        self.eta_max = cmb.eta_max
        self.lambda_pmax, self.k_lambda = cmb.lambda_pmax, cmb.k_lambda
        self.omega_sc, self.n_sc = cmb.omega_sc, cmb.n_sc
        self.dr_50, self.dr_width = cmb.dr_50, cmb.dr_width
        self.delay_rate = N_DELAY / cmb.tau_d
        self.fmep_0, self.fmep_2, self.k_pump = fr.fmep_0, fr.fmep_2, fr.k_pump
        # normaliser of f_lambda: max over lambda of lambda (1 - k (lambda - lp)^2)
        lp, k = self.lambda_pmax, self.k_lambda
        a2, a1, a0 = -3.0 * k, 4.0 * k * lp, 1.0 - k * lp * lp
        x_best = (-a1 - math.sqrt(a1 * a1 - 4.0 * a2 * a0)) / (2.0 * a2)
        self.lambda_best = x_best
        self.lambda_norm = x_best * (1.0 - k * (x_best - lp) ** 2)
        self._nominal = (amb.p_amb, amb.T_amb, man.T_m, amb.R_air, thr.c_discharge, man.V_m,
                         sc.eta_del, sc.V_d, cmb.eta_max, fr.fmep_0, fr.fmep_2)

    def set_drift(self, p_amb_factor: float = 1.0, T_amb_offset: float = 0.0,
                  eta_factor: float = 1.0, friction_factor: float = 1.0,
                  delivery_factor: float = 1.0) -> None:
        """Weather and wear relative to the parameters the model was built with.

        The ambient pressure scales by ``p_amb_factor``; the ambient and manifold temperatures
        shift by ``T_amb_offset`` (the intake air is the ambient air); the indicated
        efficiency, the friction mean effective pressure and the delivery ratio scale by their
        factors. All neutral: the constants of ``__init__`` exactly.
        """
        p0, t0, tm0, r, c_d, v_m, eta_del, v_d, eta_max, fmep_0, fmep_2 = self._nominal
        p_amb, t_amb, t_m = p0 * p_amb_factor, t0 + T_amb_offset, tm0 + T_amb_offset
        self.p_amb = p_amb
        self.flow_coeff = c_d * p_amb / math.sqrt(r * t_amb)
        self.k_manifold = r * t_m / v_m
        self.k_port = eta_del * delivery_factor * v_d / (TWO_PI * r * t_m)
        self.rho_amb_vd = p_amb / (r * t_amb) * v_d / TWO_PI
        self.eta_max = eta_max * eta_factor
        self.fmep_0, self.fmep_2 = fmep_0 * friction_factor, fmep_2 * friction_factor

    # -- unit 1: intake manifold ---------------------------------------------------------
    def _psi_isentropic(self, pr: float) -> float:
        return math.sqrt(max(self.g_fac * (pr**self.g_exp1 - pr**self.g_exp2), 0.0))

    def throttle_area(self, tps_pct: float) -> float:
        """Effective throttle area [m^2] at TPS [%]: butterfly law (1 - cos) + idle bypass."""
        opening = max(tps_pct - self.tps_closed, 0.0) / (100.0 - self.tps_closed)
        return self.a_idle + self.a_max * (1.0 - math.cos(0.5 * math.pi * opening))

    def throttle_flow(self, area: float, p_m: float) -> tuple[float, float]:
        """(m_at [kg/s], dm_at/dp_m [kg/(s.Pa)]) through the throttle at manifold pressure p_m.

        Isentropic compressible orifice; choked below the critical pressure ratio; linearised
        to zero between ``pr_lin`` and 1 (the square root's infinite slope at pr = 1 is
        unphysical and stiff); reverse flow mirrored for pr > 1.
        """
        pr = p_m / self.p_amb
        k = self.flow_coeff * area
        if pr <= self.pr_crit:
            return k * self.psi_crit, 0.0
        if pr < self.pr_lin:
            a, b = pr**self.g_exp1, pr**self.g_exp2
            psi = math.sqrt(self.g_fac * (a - b))
            dpsi = self.g_fac * (self.g_exp1 * a - self.g_exp2 * b) / (2.0 * psi * pr)
            return k * psi, k * dpsi / self.p_amb
        return k * self.dpsi_lin * (1.0 - pr), -k * self.dpsi_lin / self.p_amb

    def delivered_air(self, p_m: float, omega: float) -> float:
        """m_as [kg/s]: air delivered by crankcase pumping at manifold density."""
        return self.k_port * p_m * omega

    # -- unit 2: scavenging --------------------------------------------------------------
    def delivery_ratio(self, air_flow: float, omega: float) -> float:
        """Delivered air / (ambient density x swept volume per revolution)."""
        return air_flow / (self.rho_amb_vd * omega)

    def short_circuit_fraction(self, delivery_ratio: float, omega: float) -> float:
        """k_f of eq. (1): fraction of the delivered charge lost to the exhaust."""
        detune = 1.0 - min(omega / self.omega_ref, 1.0)
        k_f = self.k_f0 + self.k_f_dr * delivery_ratio + self.k_f_n * detune * detune
        return min(max(k_f, 0.0), 0.9)

    # -- combustion and crankshaft -------------------------------------------------------
    def lambda_efficiency(self, lam: float) -> float:
        """f_lambda in [0, 1]: fuel conversion vs normalised AFR (trapped-air limit if rich)."""
        g = 1.0 - self.k_lambda * (lam - self.lambda_pmax) ** 2
        return lam * g / self.lambda_norm if g > 0.0 and lam > 0.0 else 0.0

    def scavenging_quality(self, omega: float) -> float:
        """eta_sc in (0, 1): combustion/scavenging quality vs speed."""
        return 1.0 / (1.0 + (self.omega_sc / omega) ** self.n_sc)

    def charge_quality(self, delivery_ratio: float) -> float:
        """eta_dr in (0, 1): combustion quality vs delivery ratio (part-load misfire)."""
        z = (delivery_ratio - self.dr_50) / self.dr_width
        return 0.0 if z < -60.0 else 1.0 / (1.0 + math.exp(-z))

    def indicated_power(self, fuel_delayed: float, lam: float, omega: float,
                        delivery_ratio: float) -> float:
        """H_u eta_i (1 - k_f) m_f(t - tau_d) [W], the combustion term of eqs. (1)-(2)."""
        eta_i = (self.eta_max * self.lambda_efficiency(lam) * self.scavenging_quality(omega)
                 * self.charge_quality(delivery_ratio))
        k_f = self.short_circuit_fraction(delivery_ratio, omega)
        return self.h_u * eta_i * (1.0 - k_f) * fuel_delayed

    def friction_power(self, omega: float, p_m: float) -> float:
        """P_f [W] of eq. (1): friction (quadratic fmep in speed) plus pumping loss."""
        x = omega / self.omega_ref
        pump = self.k_pump * (self.p_amb - p_m) if p_m < self.p_amb else 0.0
        return (self.fmep_0 + self.fmep_2 * x * x + pump) * self.v_d_2pi * omega


    def shaft_terms(self, p_m: float, m_fd: float, w: float) -> tuple[float, float, float, float]:
        """(m_as, lambda, P_ind, P_f) at manifold pressure, delayed fuel and speed w > 0.

        The integrator's hot path: the same composition as :meth:`delivered_air`, eq. (3),
        :meth:`indicated_power` and :meth:`friction_power` (a test keeps them equal), written
        out with local variables because Python function calls dominate the plant's cost.
        """
        m_as = self.k_port * p_m * w
        lam = m_as / (m_fd * self.l_th) if m_fd > 0.0 else 10.0
        dr = m_as / (self.rho_amb_vd * w)
        g = 1.0 - self.k_lambda * (lam - self.lambda_pmax) ** 2
        f_lam = lam * g / self.lambda_norm if g > 0.0 else 0.0
        eta_sc = 1.0 / (1.0 + (self.omega_sc / w) ** self.n_sc)
        z = (dr - self.dr_50) / self.dr_width
        eta_dr = 0.0 if z < -60.0 else 1.0 / (1.0 + math.exp(-z))
        x = w / self.omega_ref
        detune = 1.0 - x if x < 1.0 else 0.0
        k_f = self.k_f0 + self.k_f_dr * dr + self.k_f_n * detune * detune
        k_f = 0.0 if k_f < 0.0 else (0.9 if k_f > 0.9 else k_f)
        p_ind = self.h_u * self.eta_max * f_lam * eta_sc * eta_dr * (1.0 - k_f) * m_fd
        pump = self.k_pump * (self.p_amb - p_m) if p_m < self.p_amb else 0.0
        p_fric = (self.fmep_0 + self.fmep_2 * x * x + pump) * self.v_d_2pi * w
        return m_as, lam, p_ind, p_fric


def normalised_afr(air_flow: float, fuel_flow: float, l_th: float) -> float:
    """Normalised air-fuel ratio, eq. (3): lambda = m_as / (m_f L_th)."""
    return air_flow / (fuel_flow * l_th)
