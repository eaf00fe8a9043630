r"""NMPC peer (benchmark only): the AMPC's cost and constraints on the *nonlinear* RBF model,
solved by IPOPT through CasADi. Needs ``casadi`` (``requirements-bench.txt``).

Entry points: :func:`build_nmpc`, :class:`NMPC` (same ``reset``/``step``/``stats`` as the AMPC).

Prediction (single shooting over N2 steps, same disturbance estimator as the AMPC):

.. math::

    x_{j+1} = f_{RBF}(u_j, x_j) + d_x, \qquad y_j = [T(Q_j \omega_j),\ \lambda_j] + d_y,

with :math:`f_{RBF}` the network's forward map (eq. 15, with its scaling and linear terms) and
:math:`T(P)` the fan's power-matched thrust (eqs. 4-7) as a cubic B-spline of the brake power
(the same map as the AMPC's C row; ``output_map: speed`` uses the thrust at the fan speed).
Decision variables, cost (eq. 16 on the same scaled signals) and limits are those of
:mod:`dfls_ros.control.qp`: Nc scaled input moves, two output slacks.

Two peers (``build_nmpc(peer=...)``): ``reference`` (IPOPT tol 1e-8, exact Hessian, CasADi's
virtual machine: a yardstick of what the nonlinear optimum is) and ``fair`` (the speed peer:
IPOPT at the OSQP tolerance ``mpc.eps_abs``, warm-started in primal and both multipliers with
small bound pushes, and the NLP's functions compiled to C by CasADi's JIT with the system
compiler when one works here, else the virtual machine; ``NMPC.compiled`` tells which).
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from typing import Any

import numpy as np

from dfls_ros.control.ampc import AMPCConfig, Command, Measurement
from dfls_ros.control.estimator import DisturbanceEstimator

__all__ = ["NMPC", "build_nmpc"]


def _rbf_casadi(ca, model):
    """CasADi Function h (4) -> p (3) reproducing ``RBFModel.predict``."""
    h = ca.SX.sym("h", 4)
    ins, outs = model.in_scaler, model.out_scaler
    z = h * ca.DM(ins.scale) + ca.DM(ins.offset)
    C = np.asarray(model.centres)
    s2 = np.asarray(model.radii) ** 2
    phi = []
    for j in range(C.shape[0]):
        d = z - ca.DM(C[j])
        phi.append(ca.exp(-ca.sumsqr(d) / s2[j]))
    phi = ca.vertcat(*phi)
    pn = ca.mtimes(ca.DM(model.weights), phi) + ca.DM(model.bias) + \
        ca.mtimes(ca.DM(model.linear), z)
    p = ca.DM(outs.lo) + (pn + 1.0) * ca.DM(outs.inv_scale)
    return ca.Function("rbf", [h], [p])


def _thrust_casadi(ca, fan, output_map: str, ratio: float | None):
    """CasADi Function (Q_eng, omega) -> T as a B-spline of the fan map."""
    q = ca.SX.sym("q")
    w = ca.SX.sym("w")
    speeds = np.linspace(20.0, float(fan.speed_grid[-1]), 120)
    thrust = np.array([fan.thrust_at_speed(float(s)) for s in speeds])
    if output_map == "speed":
        spl = ca.interpolant("T_of_speed", "bspline", [speeds / ratio], thrust)
        return ca.Function("thrust", [q, w], [spl(w)])
    power = np.array([fan.power_at_speed(float(s)) for s in speeds])
    spl = ca.interpolant("T_of_P", "bspline", [power], thrust)
    P = ca.fmax(q * w, float(power[0]))
    return ca.Function("thrust", [q, w], [spl(P)])


def _load_casadi(ca, fan, ratio: float):
    """CasADi Function omega -> fan load torque at the crankshaft P_fan(omega r) / omega."""
    w = ca.SX.sym("w")
    speeds = np.linspace(20.0, float(fan.speed_grid[-1]), 120)
    load = np.array([fan.power_at_speed(float(s)) / (s / ratio) for s in speeds])
    spl = ca.interpolant("Qload", "bspline", [speeds / ratio], load)
    return ca.Function("qload", [w], [spl(w)])


class NMPC:
    """Nonlinear MPC with IPOPT, warm-started from the shifted previous solution."""

    def __init__(self, config: AMPCConfig, engine_model: Any, fan: Any,
                 ratio: float | None = None, ipopt_options: Mapping[str, Any] | None = None,
                 inertia: float | None = None, peer: str = "reference",
                 jit: bool | None = None):
        import casadi as ca

        self.config = cfg = config
        s = cfg.mpc
        self.model = engine_model
        self._fan = fan
        self.estimator = DisturbanceEstimator(cfg.estimator, nx=3)
        n2, nc = s.n2, s.nc
        su = np.asarray(s.scale_u, dtype=float)
        sy = np.asarray(s.scale_y, dtype=float)
        ku = 2.0 / (su[:, 1] - su[:, 0])
        ky = 2.0 / (sy[:, 1] - sy[:, 0])
        oy = -1.0 - sy[:, 0] * ky
        f = _rbf_casadi(ca, engine_model)
        g = _thrust_casadi(ca, fan, cfg.output_map, ratio)
        self._g = g
        shaft = cfg.speed_row == "shaft"
        if shaft:
            if inertia is None or ratio is None:
                raise ValueError("speed_row 'shaft' needs the inertia and the speed ratio")
            qload = _load_casadi(ca, fan, ratio)
            k_shaft = s.dt / inertia
        t_norm = 0.5 * (sy[0, 1] - sy[0, 0])
        iw = np.tile(np.asarray(s.input_weights, float), nc)
        dz = ca.SX.sym("dz", nc * 2)
        sl = ca.SX.sym("s", 2)
        P = ca.SX.sym("par", 3 + 2 + 2 * n2 + 3 + 2)  # x0, u_prev, ref, d_x, d_y
        x = P[0:3]
        u_prev = P[3:5]
        ref = ca.reshape(P[5 : 5 + 2 * n2], 2, n2)
        d_x = P[5 + 2 * n2 : 8 + 2 * n2]
        d_y = P[8 + 2 * n2 : 10 + 2 * n2]
        w = np.tile(np.asarray(s.output_weights, float), (n2, 1))
        w[: s.n1 - 1] = 0.0
        cost = 0
        u = u_prev
        g_u, g_y = [], []
        for j in range(n2):
            if j < nc:
                u = u + dz[2 * j : 2 * j + 2] / ca.DM(ku)
                g_u.append(u)
            p = f(ca.vertcat(u, x[1], x[2]))
            if shaft:  # speed from the crankshaft equation driven by the network torque
                p = ca.vertcat(p[0], x[1] + k_shaft * (p[0] - qload(x[1])), p[2])
            x = p + d_x
            y = ca.vertcat(g(x[0], x[1]), x[2]) + d_y
            ys = y * ca.DM(ky) + ca.DM(oy)
            rs = ref[:, j] * ca.DM(ky) + ca.DM(oy)
            e = ys - rs
            wt = w[j, 0]
            if s.thrust_error == "relative":
                wt = wt * (t_norm / ca.fmax(ref[0, j], s.thrust_floor)) ** 2
            cost += s.epsilon * (wt * e[0] ** 2 + w[j, 1] * e[1] ** 2)
            g_y.append(ys)
        cost += s.xi * ca.sum1(ca.DM(iw) * dz**2) + s.slack_quadratic * ca.sumsqr(sl) + \
            s.slack_linear * ca.sum1(sl)
        self._shaft = (k_shaft, ratio) if shaft else None
        ymax_s = np.asarray(s.y_max) * ky + oy
        ymin_s = np.asarray(s.y_min) * ky + oy
        cons = [ca.vertcat(*g_u)]
        lbg = [np.tile(s.u_min, nc)]
        ubg = [np.tile(s.u_max, nc)]
        for ys in g_y:
            cons += [ys - sl, ys + sl]
            lbg += [[-np.inf, -np.inf], ymin_s]
            ubg += [ymax_s, [np.inf, np.inf]]
        if peer not in ("reference", "fair"):
            raise ValueError(f"peer must be 'reference' or 'fair', got {peer!r}")
        self.peer = peer
        opts: dict[str, Any] = {"ipopt.print_level": 0, "print_time": False, "ipopt.tol": 1e-8,
                                "ipopt.max_iter": 100, "ipopt.sb": "yes",
                                "ipopt.warm_start_init_point": "yes"}
        if peer == "fair":
            tol = float(s.eps_abs)
            opts.update({"ipopt.tol": tol, "ipopt.acceptable_tol": 10 * tol,
                         "ipopt.constr_viol_tol": tol, "ipopt.dual_inf_tol": tol,
                         "ipopt.compl_inf_tol": tol,
                         "ipopt.warm_start_bound_push": 1e-6,
                         "ipopt.warm_start_mult_bound_push": 1e-6,
                         "ipopt.warm_start_slack_bound_push": 1e-6,
                         "ipopt.mu_init": 1e-3})
        opts.update(ipopt_options or {})
        nlp = {"x": ca.vertcat(dz, sl), "f": cost, "g": ca.vertcat(*cons), "p": P}
        self.compiled = False
        want_jit = (peer == "fair") if jit is None else bool(jit)
        self.solver = None
        if want_jit:
            try:
                jopts = dict(opts, jit=True, compiler="shell",
                             jit_options={"flags": ["-O1"], "verbose": False})
                self.solver = ca.nlpsol("nmpc", "ipopt", nlp, jopts)
                self.compiled = True
            except RuntimeError:  # no working compiler: the virtual machine
                self.solver = None
        if self.solver is None:
            self.solver = ca.nlpsol("nmpc", "ipopt", nlp, opts)
        self._lbg = np.concatenate([np.ravel(v) for v in lbg])
        self._ubg = np.concatenate([np.ravel(v) for v in ubg])
        self._lbx = np.concatenate([np.full(2 * nc, -np.inf), np.zeros(2)])
        self._ubx = np.full(2 * nc + 2, np.inf)
        self._ku = ku
        self._umin = np.asarray(s.u_min, float)
        self._umax = np.asarray(s.u_max, float)
        self._lim = dict(cfg.measurement_limits)
        self.reset(cfg.u_init)

    def reset(self, u0: Any = None) -> None:
        self.u_prev = np.asarray(u0 if u0 is not None else self.config.u_init, dtype=float)
        self.u_safe = self.u_prev.copy()
        self._z = np.zeros(2 * self.config.mpc.nc + 2)
        self._lam = None
        self._lam_x = None
        self._x_prev: np.ndarray | None = None
        self.estimator.reset()
        self.stats = {"steps": 0, "fallbacks": 0, "rejected_measurements": 0,
                      "solver_failures": 0}

    def step(self, measurement: Any, reference_preview: Any) -> Command:
        t0 = time.perf_counter()
        c0 = time.thread_time()
        s = self.config.mpc
        self.stats["steps"] += 1
        nan = np.full((s.n2, 2), np.nan)
        m = Measurement.from_any(measurement)
        vals = {"engine_torque": m.engine_torque, "engine_speed": m.engine_speed,
                "lambda_": m.lambda_, "thrust": m.thrust}
        if not all(np.isfinite(v) and lo <= v <= hi
                   for k, v in vals.items() for lo, hi in [self._lim[k]]):
            self.stats["rejected_measurements"] += 1
            self.stats["fallbacks"] += 1
            u = self.u_safe
            return Command(float(u[0]), float(u[1]), True, "bad measurement -> hold", nan,
                           time.perf_counter() - t0, time.thread_time() - c0)
        x = np.array([m.engine_torque, m.engine_speed, m.lambda_])
        ref = np.asarray(reference_preview, dtype=float).reshape(-1, 2)
        if ref.shape[0] < s.n2:
            ref = np.vstack((ref, np.repeat(ref[-1:], s.n2 - ref.shape[0], axis=0)))
        ref = ref[: s.n2]
        if s.reference == "hold":  # no look-ahead (MPCConfig.reference)
            ref = np.repeat(ref[:1], s.n2, axis=0)
        d_x = np.zeros(3)
        d_y = np.zeros(2)
        if self.estimator.enabled:
            x_pred = self._x_prev
            y_model = np.array([self._thrust(x), x[2]])
            d_x, d_y = self.estimator.update(x, x_pred, np.array([m.thrust, m.lambda_]),
                                             y_model)
        par = np.concatenate([x, self.u_prev, ref.reshape(-1), d_x, d_y])
        z0 = self._z.copy()
        nuc = 2 * s.nc
        z0[: nuc - 2] = self._z[2:nuc]
        z0[nuc - 2 : nuc] = 0.0
        kw = {"x0": z0, "p": par, "lbx": self._lbx, "ubx": self._ubx, "lbg": self._lbg,
              "ubg": self._ubg}
        if self._lam is not None:
            kw["lam_g0"] = self._lam
            if self.peer == "fair" and self._lam_x is not None:
                kw["lam_x0"] = self._lam_x
        sol = self.solver(**kw)
        ok = self.solver.stats().get("success", False)
        z = np.asarray(sol["x"]).reshape(-1)
        if not ok or not np.all(np.isfinite(z)):
            self.stats["solver_failures"] += 1
            self.stats["fallbacks"] += 1
            self._lam = None
            self._lam_x = None
            u = self.u_safe
            self.u_prev = u
            return Command(float(u[0]), float(u[1]), True, "IPOPT failed -> hold", nan,
                           time.perf_counter() - t0, time.thread_time() - c0)
        self._z = z
        self._lam = np.asarray(sol["lam_g"]).reshape(-1)
        self._lam_x = np.asarray(sol["lam_x"]).reshape(-1)
        self.stats["iterations"] = self.stats.get("iterations", 0) + int(
            self.solver.stats().get("iter_count", 0))
        u = np.clip(self.u_prev + z[:2] / self._ku, self._umin, self._umax)
        # the model's one-step prediction of the next state (for the estimator's innovation)
        self._x_prev = self._predict(u, x)
        self.u_prev = u
        self.u_safe = u.copy()
        return Command(float(u[0]), float(u[1]), False, "", nan, time.perf_counter() - t0,
                       time.thread_time() - c0)

    def _predict(self, u: np.ndarray, x: np.ndarray) -> np.ndarray:
        """Bare one-step prediction f(x, u) of the same model as the NLP (numpy)."""
        p = self.model.predict(np.array([u[0], u[1], x[1], x[2]]))
        if self._shaft is not None:
            k, ratio = self._shaft
            w = float(x[1])
            load = self._fan.power_at_speed(w * ratio) / max(w, 1.0)
            p[1] = w + k * (p[0] - load)
        return p

    def _thrust(self, x: np.ndarray) -> float:
        return float(self._g(x[0], x[1]))


def build_nmpc(config: AMPCConfig | Mapping[str, Any] | None = None,
               engine_model: Any = None, peer: str = "reference",
               jit: bool | None = None) -> NMPC:
    """The NMPC peer from the AMPC's config (same model file, fan and settings); ``peer``:
    'reference' (tol 1e-8, virtual machine) or 'fair' (OSQP's tolerance, warm start, JIT;
    ``jit=False`` skips the compilation)."""
    from dfls_ros.control.ampc import load_ampc_config
    from dfls_ros.paths import config_dir
    from dfls_ros.plant import DuctedFan, load_plant_params

    cfg = config if isinstance(config, AMPCConfig) else (
        AMPCConfig.from_dict(config) if config is not None else load_ampc_config())

    def _path(p: str):
        from pathlib import Path

        q = Path(p)
        return q if q.is_absolute() else config_dir() / q

    if engine_model is None:
        from dfls_ros.models.rbf import RBFModel

        engine_model = RBFModel.load(_path(cfg.model_file))
    params = load_plant_params(_path(cfg.plant_file))
    fan = DuctedFan(params)
    gear = float(params.transmission.gear_ratio)
    inertia = float(params.crankshaft.I_engine) + float(params.fan.I_fan) / gear**2
    return NMPC(cfg, engine_model, fan, 1.0 / gear, inertia=inertia, peer=peer, jit=jit)
