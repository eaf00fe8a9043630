r"""Baseline controllers on the same plant, cost and constraints as the AMPC.

Entry points: :func:`make_controller` (name -> controller, the registry ``dfls-sim`` and the
benchmark use), :func:`steady_state_inputs` (trim), :class:`SuccessiveLinearisationMPC`,
:class:`PILookupController`; the linear MPC is :func:`dfls_ros.control.ampc.build_ampc` with
``frozen_at``; the NMPC peer is :mod:`dfls_ros.control.nmpc` (needs CasADi, benchmark only).

Controllers (all share ``reset(u0)``, ``step(measurement, reference_preview) -> Command`` and a
``stats`` dict):

``ampc``
    The RBF-LPV AMPC as configured in ``config/ampc.yaml``; ``ampc-paper`` is the paper's
    exact setting (:data:`PAPER_SETTING`, complete: it inherits nothing of eq. 16 from the
    YAML); ``ampc-power``, ``ampc-speed-network``,
    ``ampc-noest``, ``ampc-absolute``, ``ampc-equal-inputs`` change one design choice each
    (:data:`VARIANTS`); ``ampc-adaptive`` switches the online adaptation on (issue 12).
``linear-mpc``
    The same QP with the LPV model frozen at the initial operating point (the paper's
    comparison). ``linear-mpc-paper``: frozen, in the paper's exact setting.
``sl-mpc``
    Successive linearisation: A, B, C of the *true plant equations* (a nominal copy of the
    plant, full 6-state model) by finite differences every step; it is given the plant's full
    state (an idealisation in its favour: no observer).
``pi-lut``
    Feedforward from an inverse steady-state look-up table (TPS, fuel) = LUT(T_ref, lambda_ref)
    plus two PI loops (thrust -> TPS, lambda -> fuel), the industrial practice the paper's
    introduction describes.
``nmpc``
    CasADi + IPOPT on the RBF network and the fan map, same cost and constraints.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from dfls_ros.control.ampc import AMPC, AMPCConfig, Command, Measurement, build_ampc
from dfls_ros.control.lpv import Linearisation
from dfls_ros.plant.trim import steady_state_inputs

__all__ = [
    "CONTROLLERS",
    "PILookupController",
    "PlantLPV",
    "SuccessiveLinearisationMPC",
    "make_controller",
    "steady_state_inputs",
]


# ---------------------------------------------------------------- successive linearisation
class PlantLPV:
    """Finite-difference linearisation of the plant's own equations (6 states), each step.

    ``x`` is the plant's state vector (:data:`dfls_ros.plant.dfls.STATE_NAMES`), the output is
    ``y = [thrust, lambda]`` from ``plant.output()``; D = 0 (neither output depends on u
    directly). Cost per call: 1 + 6 + 2 plant steps of dt and 7 output evaluations.
    """

    nx = 6
    _DX = np.array([50.0, 2e-6, 2e-6, 2e-6, 2e-6, 0.5])  # Pa, kg, kg/s x3, rad/s
    _DU = np.array([0.05, 2e-6])  # %, kg/s

    def __init__(self, plant: Any, dt: float = 0.1) -> None:
        self.plant, self.dt = plant, dt

    def _snap(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return np.concatenate((x, [0.0], u))

    def _step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        self.plant.set_state(self._snap(x, u))
        self.plant.step(tuple(u), self.dt)
        return self.plant.get_state()[: self.nx]

    def _out(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        self.plant.set_state(self._snap(x, u))
        o = self.plant.output()
        return np.array([o.thrust, o.lambda_])

    def linearise(self, x: np.ndarray, u: np.ndarray) -> Linearisation:
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        x1 = self._step(x, u)
        A = np.empty((self.nx, self.nx))
        for i in range(self.nx):
            e = np.zeros(self.nx)
            e[i] = self._DX[i]
            A[:, i] = (self._step(x + e, u) - x1) / self._DX[i]
        B = np.empty((self.nx, 2))
        for i in range(2):
            e = np.zeros(2)
            e[i] = self._DU[i] if u[i] < 0.5 * (self.plant.u_min[i] + self.plant.u_max[i]) \
                else -self._DU[i]
            B[:, i] = (self._step(x, u + e) - x1) / e[i]
        y1 = self._out(x1, u)
        C = np.empty((2, self.nx))
        for i in range(self.nx):
            e = np.zeros(self.nx)
            e[i] = self._DX[i]
            C[:, i] = (self._out(x1 + e, u) - y1) / self._DX[i]
        return Linearisation(A, B, C, x, u, x1, y1)


class SuccessiveLinearisationMPC(AMPC):
    """The AMPC's QP on a finite-difference linearisation of the plant equations each step.

    Call :meth:`observe` with the plant's ``get_state()`` snapshot before each :meth:`step`
    (the simulator does); the measurement is still validated as for the AMPC.
    """

    needs_plant_state = True

    def __init__(self, config: AMPCConfig | Mapping[str, Any], model_plant: Any) -> None:
        cfg = config if isinstance(config, AMPCConfig) else AMPCConfig.from_dict(config)
        super().__init__(cfg, PlantLPV(model_plant, cfg.mpc.dt))
        self._full: np.ndarray | None = None

    def observe(self, snapshot: np.ndarray) -> None:
        """The plant's full state (``DFLSPlant.get_state()``), used as the model state."""
        self._full = np.asarray(snapshot, dtype=float)[: self.lpv.nx].copy()

    def _state(self, m: Any):
        x, y, why = super()._state(m)
        if x is None:
            return x, y, why
        if self._full is None:
            return None, None, "no plant state observed"
        return self._full, y, ""


# ------------------------------------------------------------------------------ PI + LUT
#: LUT breakpoints: thrust [kgf] and lambda [-] (the take-off and hover envelope).
LUT_THRUST_KGF = np.array([2.0, 5, 8, 10, 12, 15, 20, 25, 30, 40, 50, 60, 70, 80, 90, 100, 110,
                           120, 130, 140])
LUT_LAMBDA = np.array([0.68, 0.75, 0.82, 0.9, 1.0, 1.1, 1.18, 1.26])


@functools.lru_cache(maxsize=4)
def _inverse_lut(params_key: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(thrust N, lambda, U (nT, nL, 2)): equilibrium inputs on the LUT grid (the calibration).

    Points outside the actuator box hold the clipped trim (the nearest reachable inputs).
    """
    from dfls_ros.plant import DFLSPlant, load_plant_params

    plant = DFLSPlant(load_plant_params(overrides=_unkey(params_key)))
    thrust = LUT_THRUST_KGF * 9.80665
    U = np.empty((thrust.size, LUT_LAMBDA.size, 2))
    guess = (10.0, 0.0012)
    for i, T in enumerate(thrust):
        for j, lam in enumerate(LUT_LAMBDA):
            U[i, j] = steady_state_inputs(plant, float(T), float(lam), u_guess=guess,
                                          max_iter=8)
        guess = tuple(U[i, 0])
    return thrust, LUT_LAMBDA.copy(), U


def _key(overrides: Mapping[str, Any] | None) -> str:
    import json

    return json.dumps(overrides or {}, sort_keys=True)


def _unkey(key: str) -> dict[str, Any] | None:
    import json

    d = json.loads(key)
    return d or None


class PILookupController:
    r"""Feedforward inverse steady-state LUT + PI feedback (thrust -> TPS, lambda -> fuel).

    The LUT is calibrated once on the *nominal* plant: equilibrium inputs on a grid of
    (thrust, lambda) (:data:`LUT_THRUST_KGF` x :data:`LUT_LAMBDA`), interpolated bilinearly;
    the PI loops correct the transients and model mismatch (TPS in %, e_T scaled by T_scale):

    .. math::

        TPS = TPS_{ff} + 100 (K_{pT} e_T + K_{iT} \sum e_T\,dt), \qquad
        \dot m_{fi} = \dot m_{fi,ff} (1 - K_{p\lambda} e_\lambda
                                        - K_{i\lambda} \sum e_\lambda dt)

    with :math:`e_T = (T^{ref} - T)/T_{scale}`, :math:`e_\lambda = \lambda^{ref} - \lambda`,
    integrators clamped (anti-windup) when the input saturates.
    """

    def __init__(
        self,
        config: AMPCConfig | None = None,
        plant_overrides: Mapping[str, Any] | None = None,
        gains: Mapping[str, float] | None = None,
    ) -> None:
        from scipy.interpolate import RegularGridInterpolator

        self.config = config or AMPCConfig()
        g = {"kp_t": 0.8, "ki_t": 1.2, "kp_l": 0.6, "ki_l": 2.5, "t_scale": 80 * 9.80665}
        g.update(gains or {})
        self.g = g
        thrust, lam, U = _inverse_lut(_key(plant_overrides))
        self._lut = RegularGridInterpolator((thrust, lam), U, bounds_error=False,
                                            fill_value=None)
        self._umin = np.asarray(self.config.mpc.u_min, dtype=float)
        self._umax = np.asarray(self.config.mpc.u_max, dtype=float)
        self.dt = self.config.mpc.dt
        self.reset(self.config.u_init)

    def feedforward(self, thrust: float, lam: float) -> np.ndarray:
        """LUT inputs [TPS %, fuel kg/s] for a thrust [N] and lambda (bilinear, clipped)."""
        u = self._lut(np.array([[thrust, lam]]))[0]
        return np.clip(u, self._umin, self._umax)

    def reset(self, u0: Any = None) -> None:
        self.u_prev = np.asarray(u0 if u0 is not None else self.config.u_init, dtype=float)
        self.i_t = 0.0
        self.i_l = 0.0
        self.stats = {"steps": 0, "fallbacks": 0, "rejected_measurements": 0}

    def step(self, measurement: Any, reference_preview: Any) -> Command:
        t0 = time.perf_counter()
        c0 = time.thread_time()
        self.stats["steps"] += 1
        nan = np.full((self.config.mpc.n2, 2), np.nan)
        try:
            m = Measurement.from_any(measurement)
            ok = np.isfinite([m.thrust, m.lambda_]).all() and 0.3 < m.lambda_ < 3.0
        except (KeyError, AttributeError, TypeError, ValueError):
            ok = False
        r = np.asarray(reference_preview, dtype=float).reshape(-1, 2)[0]
        if not ok or not np.all(np.isfinite(r)):
            self.stats["fallbacks"] += 1
            self.stats["rejected_measurements"] += 1
            u = self.u_prev
            return Command(float(u[0]), float(u[1]), True, "invalid input -> hold", nan,
                           time.perf_counter() - t0, time.thread_time() - c0)
        g = self.g
        e_t = (r[0] - m.thrust) / g["t_scale"]
        e_l = r[1] - m.lambda_
        ff = self.feedforward(r[0], r[1])
        i_t = self.i_t + e_t * self.dt
        i_l = self.i_l + e_l * self.dt
        tps = ff[0] + 100.0 * (g["kp_t"] * e_t + g["ki_t"] * i_t)
        fuel = ff[1] * (1.0 - g["kp_l"] * e_l - g["ki_l"] * i_l)
        u = np.array([tps, fuel])
        uc = np.clip(u, self._umin, self._umax)
        if uc[0] == u[0]:  # anti-windup: integrate only while not saturated
            self.i_t = i_t
        if uc[1] == u[1]:
            self.i_l = i_l
        self.u_prev = uc
        return Command(float(uc[0]), float(uc[1]), False, "", nan, time.perf_counter() - t0,
                       time.thread_time() - c0)


# ------------------------------------------------------------------------------ registry
#: The paper's exact AMPC setting, section 4: everything of eq. (16) as the paper gives it
#: ("N1 = 1, N2 = 8, Nc = 3, epsilon = 0.8, xi = 0.5", equal weights on both outputs and both
#: inputs, the absolute thrust error, the input held after Nc, and the reference r(k+1) held
#: over the horizon: eq. (16) writes r(j) without saying whether the controller knows the
#: profile's future; the paper's lag-dominated error range matches the held reading, see
#: docs/control_report.md), the limits of section 4.3, the
#: power-matched C of eq. (24) with the network's own speed row (eqs. 22-23), no disturbance
#: estimator and no online adaptation. Complete: nothing is inherited from config/ampc.yaml
#: except the solver's numerics (OSQP tolerances) and the measurement plausibility limits.
PAPER_SETTING: dict[str, Any] = {
    "output_map": "power",
    "speed_row": "network",
    "mpc": {
        "dt": 0.1,
        "n1": 1,
        "n2": 8,
        "nc": 3,
        "epsilon": 0.8,
        "xi": 0.5,
        "output_weights": (1.0, 1.0),
        "input_weights": (1.0, 1.0),
        "thrust_error": "absolute",
        "reference": "hold",
        "tail": "hold",
        "move_steps": (),
        "u_min": (5.0, 0.0011),
        "u_max": (90.0, 0.0055),
        "y_min": (0.0, 0.68),
        "y_max": (150.0 * 9.80665, 1.26),
        "scale_u": ((5.0, 90.0), (0.0011, 0.0055)),
        "scale_y": ((0.0, 150.0 * 9.80665), (0.68, 1.26)),
    },
    "estimator": {"enabled": False},
    "adaptation": {"enabled": False},
}

#: The eight departures of the shipped setting (config/ampc.yaml) from the paper's, each as the
#: override that reverts it alone (the ablation of benchmarks/paper_repro_bench.py).
DEPARTURES: dict[str, dict[str, Any]] = {
    "output map: speed -> paper's power": {"output_map": "power"},
    "speed row: shaft -> paper's network": {"speed_row": "network"},
    "Nc: 8 -> paper's 3": {"mpc": {"nc": 3}},
    "xi: 0.25 -> paper's 0.5": {"mpc": {"xi": 0.5}},
    "input weights: [1, 4] -> paper's [1, 1]": {"mpc": {"input_weights": (1.0, 1.0)}},
    "thrust error: relative -> paper's absolute": {"mpc": {"thrust_error": "absolute"}},
    "estimator: on -> paper's off": {"estimator": {"enabled": False}},
    "reference: preview -> paper's held": {"mpc": {"reference": "hold"}},
}

#: Controller variants: overrides of the AMPC config (``config/ampc.yaml``).
VARIANTS: dict[str, dict[str, Any]] = {
    "ampc": {},
    "ampc-paper": PAPER_SETTING,
    "ampc-power": {"output_map": "power", "speed_row": "network"},
    "ampc-speed": {"output_map": "speed"},
    "ampc-speed-network": {"output_map": "speed", "speed_row": "network"},
    "ampc-noest": {"estimator": {"enabled": False}},
    "ampc-absolute": {"mpc": {"thrust_error": "absolute"}},
    "ampc-equal-inputs": {"mpc": {"input_weights": (1.0, 1.0)}},
    "ampc-adaptive": {"adaptation": {"enabled": True}},
}


def variant_config(cfg: AMPCConfig, overrides: Mapping[str, Any]) -> AMPCConfig:
    """``cfg`` with nested overrides applied (``{"mpc": {...}, "estimator": {...}, ...}``: a
    mapping given for a dataclass field replaces fields of that dataclass)."""
    import dataclasses

    changes: dict[str, Any] = {}
    for k, v in overrides.items():
        cur = getattr(cfg, k)
        if isinstance(v, Mapping) and dataclasses.is_dataclass(cur):
            v = dataclasses.replace(cur, **dict(v))
            if hasattr(v, "validate"):
                v.validate()
        changes[k] = v
    return dataclasses.replace(cfg, **changes)


def make_controller(
    name: str,
    config: AMPCConfig | None = None,
    *,
    x0: np.ndarray | None = None,
    u0: np.ndarray | None = None,
    engine_model: Any = None,
    plant_overrides: Mapping[str, Any] | None = None,
    fan: Any = None,
) -> Any:
    """A controller by name (see the module docstring for the names).

    Parameters
    ----------
    config : the AMPC config (default ``config/ampc.yaml``); baselines share its settings.
    x0, u0 : the initial engine state [Q, n, lambda] and input: the linear MPC's operating point.
    engine_model : an already loaded RBF model (saves loading it again).
    plant_overrides : the *controller's* plant parameters for sl-mpc / pi-lut (default nominal:
        the controller does not know the simulated plant's mismatch).
    """
    from dfls_ros.control.ampc import load_ampc_config

    cfg = config if config is not None else load_ampc_config()
    if name in VARIANTS:
        return build_ampc(variant_config(cfg, VARIANTS[name]), engine_model=engine_model,
                          fan=fan)
    if name in ("linear-mpc", "linear-mpc-paper"):
        if x0 is None or u0 is None:
            raise ValueError("linear-mpc needs the operating point x0, u0")
        c = cfg if name == "linear-mpc" else variant_config(cfg, PAPER_SETTING)
        return build_ampc(c, engine_model=engine_model, fan=fan, frozen_at=(x0, u0))
    if name == "sl-mpc":
        from dfls_ros.plant import DFLSPlant, load_plant_params

        model_plant = DFLSPlant(load_plant_params(overrides=plant_overrides))
        return SuccessiveLinearisationMPC(cfg, model_plant)
    if name == "pi-lut":
        return PILookupController(cfg, plant_overrides)
    if name in ("nmpc", "nmpc-fair"):
        from dfls_ros.control.nmpc import build_nmpc

        return build_nmpc(cfg, engine_model=engine_model,
                          peer="fair" if name == "nmpc-fair" else "reference")
    raise ValueError(f"unknown controller {name!r}; known: {sorted(CONTROLLERS)}")


CONTROLLERS: dict[str, str] = {
    "ampc": "RBF-LPV AMPC as configured (config/ampc.yaml)",
    "ampc-paper": "RBF-LPV AMPC in the paper's exact setting (eq. 16: N1 1, N2 8, Nc 3, "
                  "epsilon 0.8, xi 0.5, equal weights, absolute error; power C, network speed "
                  "row, no estimator)",
    "ampc-power": "ampc with the paper's power-matched C and the network's speed row",
    "ampc-speed": "ampc with the speed-based C (the configured default; kept as a name)",
    "ampc-speed-network": "ampc with the speed-based C and the network's speed row",
    "ampc-noest": "ampc without the disturbance estimator",
    "ampc-absolute": "ampc with the paper's absolute thrust error",
    "ampc-equal-inputs": "ampc with the paper's equal input-move weights",
    "ampc-adaptive": "ampc with the online adaptation of its model on (config/ampc.yaml "
                     "adaptation section; issue 12)",
    "linear-mpc": "ampc's QP with the LPV model frozen at the initial operating point",
    "linear-mpc-paper": "linear MPC in the paper's exact setting (the paper's comparison)",
    "sl-mpc": "successive-linearisation MPC on the plant equations (finite differences)",
    "pi-lut": "PI + inverse steady-state look-up table",
    "nmpc": "CasADi/IPOPT NMPC on the same nonlinear model, cost and limits (benchmark only; "
            "IPOPT tol 1e-8, the reference optimum)",
    "nmpc-fair": "the NMPC as a speed peer: IPOPT at OSQP's tolerance, warm start in primal "
                 "and multipliers, NLP functions JIT-compiled (benchmark only)",
}

ControllerFactory = Callable[..., Any]
