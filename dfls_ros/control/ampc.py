r"""The RBF-LPV adaptive MPC of the paper's section 4: one class, ``AMPC.step(measurement,
reference_preview) -> Command``.

Entry points: :class:`AMPCConfig` (all settings; ``config/ampc.yaml``, or any dict such as the
ROS node's parameters), :class:`AMPC`, :class:`Measurement`, :class:`Command`,
:func:`build_ampc` (config -> controller with the RBF model and fan model loaded).

One control period (dt = 0.1 s):

1. validate the measurement (finite, inside ``measurement_limits``) and the reference preview;
2. update the disturbance estimator (:mod:`dfls_ros.control.estimator`) with the innovations of
   the previous step's prediction;
3. linearise: A, B and the one-step prediction x1 from the RBF associated network at
   ``h = [u(t-1), n(t), lambda(t)]``, C from the fan model at x1 (:mod:`dfls_ros.control.lpv`);
4. build and solve the condensed QP of eq. (16) (:mod:`dfls_ros.control.qp`);
5. apply the first planned input, clipped to the hard limits.

Fallback: if the measurement or reference is rejected, or the solver fails or returns
non-finite values, the command is the next input of the previous plan (shifted plan) while one
is left, else the last safe input; every fallback is counted in :attr:`AMPC.stats`. A command is
never NaN.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from dfls_ros.control.adaptation import AdaptationSettings, ModelAdaptation
from dfls_ros.control.estimator import DisturbanceEstimator, EstimatorSettings
from dfls_ros.control.field_types import typed_fields
from dfls_ros.control.lpv import Linearisation, LPVSource
from dfls_ros.control.qp import AffineModel, CondensedQP, MPCSettings

__all__ = ["AMPC", "AMPCConfig", "Command", "Measurement", "build_ampc", "load_ampc_config"]


@dataclass(frozen=True)
class Measurement:
    """What the controller reads each period (SI units)."""

    engine_torque: float
    """Q_eng [N.m] (torque and speed measuring unit)."""
    engine_speed: float
    """n [rad/s]."""
    lambda_: float
    """Normalised AFR [-] (lambda sensor)."""
    thrust: float
    """T_DF [N] (force meter)."""

    @classmethod
    def from_any(cls, m: Any) -> Measurement:
        """From a Measurement, a PlantOutput-like object or a mapping with the same names."""
        if isinstance(m, Measurement):
            return m
        if type(m) is dict or isinstance(m, Mapping):
            lam = m["lambda_"] if "lambda_" in m else m["lambda"]
            return cls(float(m["engine_torque"]), float(m["engine_speed"]), float(lam),
                       float(m["thrust"]))
        return cls(float(m.engine_torque), float(m.engine_speed), float(m.lambda_),
                   float(m.thrust))


@dataclass(frozen=True)
class Command:
    """The controller's output for one period."""

    tps: float
    """Throttle position [%], within the hard limits."""
    fuel: float
    """Fuel injection mass flow [kg/s], within the hard limits."""
    fallback: bool
    """True if this is a fallback command (shifted plan or hold)."""
    reason: str
    """'' when optimal, else why the fallback was used."""
    y_pred: np.ndarray
    """Predicted [thrust N, lambda] at j = 1 .. N2 (NaN rows when not available)."""
    compute_s: float
    """Wall-clock time spent in ``step`` [s]."""
    compute_cpu_s: float = float("nan")
    """CPU time of this thread spent in ``step`` [s] (immune to preemption on a busy host)."""

    @property
    def u(self) -> np.ndarray:
        return np.array([self.tps, self.fuel])


@dataclass
class AMPCConfig:
    """All AMPC settings. Paths are relative to the config directory unless absolute."""

    model_file: str = "models/rbf_engine.npz"
    """The trained RBF engine network (A, B, one-step prediction)."""
    plant_file: str = "plant.yaml"
    """Plant parameters whose fan model gives C (the controller's nominal fan)."""
    output_map: str = "power"
    """C matrix: 'power' (paper, quasi-static power-matched map) or 'speed' (fan speed)."""
    speed_row: str = "network"
    """Speed row of A, B: 'network' (the paper: the RBF's own speed output) or 'shaft' (the
    crankshaft equation, eq. (1), driven by the network's torque; see lpv.ShaftRow)."""
    u_init: tuple[float, float] = (10.0, 0.0015)
    """Input held until the first successful solve, and the initial 'last safe input'."""
    measurement_limits: dict[str, tuple[float, float]] = field(
        default_factory=lambda: {
            "engine_torque": (-100.0, 500.0),
            "engine_speed": (0.0, 2000.0),
            "lambda_": (0.3, 3.0),
            "thrust": (-500.0, 5000.0),
        }
    )
    """Plausible range per measured signal; anything outside (or non-finite) is rejected."""
    mpc: MPCSettings = field(default_factory=MPCSettings)
    estimator: EstimatorSettings = field(default_factory=EstimatorSettings)
    adaptation: AdaptationSettings = field(default_factory=AdaptationSettings)
    """Online adaptation of the model (:mod:`dfls_ros.control.adaptation`); off by default."""

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> AMPCConfig:
        """From a nested mapping (``config/ampc.yaml``) or flat dotted keys (``mpc.n2: 8``, as
        ROS parameters come). Unknown keys raise ValueError naming them."""
        d = _unflatten(dict(d))
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown AMPC settings {sorted(unknown)}")
        d = typed_fields(cls, d, "")
        kw: dict[str, Any] = {}
        for k, v in d.items():
            if k == "mpc":
                kw[k] = MPCSettings.from_dict(typed_fields(MPCSettings, v or {}, "mpc"))
            elif k == "estimator":
                kw[k] = EstimatorSettings.from_dict(
                    typed_fields(EstimatorSettings, v or {}, "estimator"))
            elif k == "adaptation":
                kw[k] = AdaptationSettings.from_dict(
                    typed_fields(AdaptationSettings, v or {}, "adaptation"))
            elif k == "measurement_limits":
                lim = AMPCConfig().measurement_limits
                for name, rng in dict(v).items():
                    if name not in lim:
                        raise ValueError(f"unknown measurement limit {name!r}")
                    lo, hi = (float(x) for x in rng)
                    if not lo < hi:
                        raise ValueError(f"measurement limit {name!r} needs lo < hi")
                    lim[name] = (lo, hi)
                kw[k] = lim
            elif k == "u_init":
                kw[k] = tuple(float(x) for x in v)
            else:
                kw[k] = v
        cfg = cls(**kw)
        if cfg.output_map not in ("power", "speed"):
            raise ValueError(f"output_map must be 'power' or 'speed', got {cfg.output_map!r}")
        if cfg.speed_row not in ("network", "shaft"):
            raise ValueError(f"speed_row must be 'network' or 'shaft', got {cfg.speed_row!r}")
        return cfg


def _unflatten(d: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(k, str) and "." in k:
            head, rest = k.split(".", 1)
            sub = out.setdefault(head, {})
            if not isinstance(sub, dict):
                raise ValueError(f"setting {head!r} given both as a value and as a section")
            sub.update(_unflatten({rest: v}))
        elif isinstance(v, Mapping) and isinstance(out.get(k), dict):
            out[k].update(_unflatten(dict(v)))
        else:
            out[k] = _unflatten(dict(v)) if isinstance(v, Mapping) else v
    return out


def load_ampc_config(path: str | Path | None = None) -> AMPCConfig:
    """``config/ampc.yaml`` (or ``path``) -> :class:`AMPCConfig`."""
    from dfls_ros.paths import config_file

    p = Path(path) if path is not None else config_file("ampc.yaml")
    try:
        data = yaml.safe_load(p.read_text()) or {}
    except yaml.YAMLError as exc:
        raise ValueError(f"{p} is not valid YAML: {exc}") from None
    if not isinstance(data, dict):
        raise ValueError(f"{p}: expected a mapping")
    return AMPCConfig.from_dict(data)


class AMPC:
    """Adaptive MPC with an LPV prediction model (see the module docstring).

    Parameters
    ----------
    config : AMPCConfig or mapping
    lpv : LPVSource
        Gives A, B, C and the one-step prediction at (x, u); :class:`~dfls_ros.control.lpv.
        EngineLPV` for the paper's controller, a frozen one for the linear MPC.
    """

    def __init__(self, config: AMPCConfig | Mapping[str, Any], lpv: LPVSource) -> None:
        if not isinstance(config, AMPCConfig):
            config = AMPCConfig.from_dict(config)
        self.config = config
        self.lpv = lpv
        # the adaptive model (ModelAdaptation) is an LPV source that also learns
        self.adaptation: ModelAdaptation | None = (
            lpv if isinstance(lpv, ModelAdaptation) else None)
        self._after_fallback = False
        self._defer = bool(self.adaptation is not None
                           and config.adaptation.learn_after_command)
        self.learn_cpu_s = 0.0
        """CPU time of the last :meth:`learn` that ran a deferred update [s]."""
        self.settings = config.mpc
        self.qp = CondensedQP(config.mpc, nx=lpv.nx)
        self.estimator = DisturbanceEstimator(config.estimator, nx=lpv.nx)
        self._umin = np.asarray(config.mpc.u_min, dtype=float)
        self._umax = np.asarray(config.mpc.u_max, dtype=float)
        self._lim = {k: (float(a), float(b)) for k, (a, b) in config.measurement_limits.items()}
        self.reset(config.u_init)

    # ---------------------------------------------------------------- state
    def reset(self, u0: tuple[float, float] | np.ndarray | None = None,
              keep_model: bool = False) -> None:
        """Forget plan, estimates and statistics; hold ``u0`` (default ``u_init``). The adapted
        model goes back to the offline one unless ``keep_model`` (a restart after the safe
        state: the bench has not changed; only the sample pair across the gap is dropped)."""
        u = np.asarray(u0 if u0 is not None else self.config.u_init, dtype=float)
        if u.shape != (2,) or not np.all(np.isfinite(u)):
            raise ValueError(f"u0 must be 2 finite numbers [TPS %, fuel kg/s], got {u0!r}")
        self.u_prev = np.clip(u, self._umin, self._umax)
        self.u_safe = self.u_prev.copy()
        self._plan: np.ndarray | None = None
        self._plan_idx = 0
        self._last: Linearisation | None = None
        self.qp.reset()
        self.estimator.reset()
        if self.adaptation is not None:
            if keep_model:
                self.adaptation.forget_sample()   # learns a pending sample first
            else:
                self.adaptation.reset()
        self._after_fallback = False
        self.stats = {"steps": 0, "fallbacks": 0, "rejected_measurements": 0,
                      "rejected_references": 0, "solver_failures": 0}
        self.last_result = None
        self._c0 = time.thread_time()

    def set_reading_noise(self, torque: float | None, speed: float | None) -> None:
        """The bench tells its torque [N.m] and speed [rad/s] readings' noise std (the
        adaptation's rest start; ``rest_noise`` given in the config wins). No-op without
        adaptation."""
        if self.adaptation is not None:
            self.adaptation.set_reading_noise(torque, speed)

    def learn(self) -> None:
        """The deferred learning update of the last period (``adaptation.learn_after_command``):
        call it after the command went out; if not called, :meth:`step` runs it first (then
        on the sample -> command path). No-op without adaptation or a pending sample."""
        if self.adaptation is not None:
            c = time.thread_time()
            try:
                learned = self.adaptation.learn()
            except (ValueError, FloatingPointError, ArithmeticError) as exc:
                # never out of a caller's callback: the model stays, nothing learnt now
                self.adaptation.freeze(f"learning update failed ({exc})")
                learned = False
            if learned:
                self.learn_cpu_s = time.thread_time() - c

    def track_applied_input(self, u: np.ndarray) -> None:
        """Take ``u`` [TPS %, fuel kg/s], the input the bench reports it applied over the last
        period, as u(t-1) in place of the last command: the increment cost, the linearisation
        point and the estimator's one-step prediction then start from what the plant really
        got, so a bench that did not follow (disarmed, watchdog, rate limits) causes no
        wind-up. Equal to the last command when the bench follows it."""
        u = np.asarray(u, dtype=float)
        if u.shape == (2,) and np.all(np.isfinite(u)):
            self.u_prev = np.clip(u, self._umin, self._umax)

    def predicted_measurement(self) -> dict[str, float] | None:
        """The model's measurement one period after the last step, with the input it
        commanded: the state f(x, u) (+ the estimator's d_x), thrust and lambda from the last
        plan's first predicted output. For a period whose fresh sample was lost or is late
        (delay compensation: step from the predicted state, not an old sample). None unless
        the last step was a solve (first step, fallback, reset)."""
        lin, res = self._last, self.last_result
        if lin is None or res is None or self._plan is None or self._plan_idx != 0:
            return None
        x = lin.x1 + lin.B @ (self.u_prev - lin.u0)
        if self.estimator.enabled:
            x = x + self.estimator.d_x
        y = res.y_pred[0]
        out = {"engine_torque": float(x[0]), "engine_speed": float(x[1]),
               "lambda_": float(y[1]), "thrust": float(y[0])}
        return out if all(math.isfinite(v) for v in out.values()) else None

    # ---------------------------------------------------------------- inputs
    def _state(self, m: Any) -> tuple[np.ndarray | None, np.ndarray | None, str]:
        try:
            meas = Measurement.from_any(m)
        except (KeyError, AttributeError, TypeError, ValueError) as exc:
            return None, None, f"unreadable measurement ({exc})"
        vals = (("engine_torque", meas.engine_torque), ("engine_speed", meas.engine_speed),
                ("lambda_", meas.lambda_), ("thrust", meas.thrust))
        for name, v in vals:
            lo, hi = self._lim[name]
            if not (math.isfinite(v) and lo <= v <= hi):
                return None, None, f"measurement {name}={v!r} outside [{lo}, {hi}]"
        x = np.array([meas.engine_torque, meas.engine_speed, meas.lambda_])
        return x, np.array([meas.thrust, meas.lambda_]), ""

    def _reference(self, ref: Any) -> np.ndarray | None:
        """The validated (N2, 2) reference over the horizon (None if invalid); with
        ``reference: hold`` the first row held over it (no look-ahead)."""
        r = self._horizon_reference(ref)
        if r is not None and self.settings.reference == "hold":
            r = np.repeat(r[:1], r.shape[0], axis=0)
        return r

    def _horizon_reference(self, ref: Any) -> np.ndarray | None:
        n2 = self.settings.n2
        try:
            r = np.asarray(ref, dtype=float)
        except (TypeError, ValueError):
            return None
        if r.shape == (n2, 2):  # the usual case: exactly the horizon
            return r if math.isfinite(r.sum()) else None
        if r.ndim == 1:
            if r.shape != (2,):
                return None
            r = r[None, :]
        if r.ndim != 2 or r.shape[1] != 2 or r.shape[0] < 1 or not np.all(np.isfinite(r)):
            return None
        if r.shape[0] >= n2:
            return r[:n2]
        return np.vstack((r, np.repeat(r[-1:], n2 - r.shape[0], axis=0)))  # hold the last

    # ---------------------------------------------------------------- control
    def step(self, measurement: Any, reference_preview: Any) -> Command:
        """One control period.

        Parameters
        ----------
        measurement
            :class:`Measurement`, a ``PlantOutput``-like object or a mapping
            (engine_torque N.m, engine_speed rad/s, lambda_ -, thrust N).
        reference_preview
            (k, 2) array of [thrust N, lambda] for j = 1 .. k (k < N2: the last row is held;
            k > N2: truncated), or one (2,) reference held over the horizon.

        Returns
        -------
        Command
            Never NaN; ``fallback`` tells whether it is the optimiser's.
        """
        t0 = time.perf_counter()
        c0 = time.thread_time()
        self._c0 = c0
        self.stats["steps"] += 1
        if self._defer:   # the last period's learning, if the caller did not run it
            self.learn()
        x, y, why = self._state(measurement)
        if x is None:
            self.stats["rejected_measurements"] += 1
            if self.adaptation is not None:
                self.adaptation.freeze("invalid measurement")
            return self._fallback(why, t0)
        ref = self._reference(reference_preview)
        if ref is None:
            self.stats["rejected_references"] += 1
            if self.adaptation is not None:
                self.adaptation.freeze("invalid reference")
            return self._fallback("invalid reference preview", t0)
        u_prev = self.u_prev
        sample = False   # learn this period's sample after the command (learn_after_command)
        if self.adaptation is not None:
            self.adaptation.note_reference(ref[0])   # the rest start's idle window
            if self._after_fallback:  # no sample pair across a fallback command
                self.adaptation.freeze("after a controller fallback")
                self._after_fallback = False
            elif self._defer:   # the thrust gain now (cheap), the rest after the command
                self.adaptation.observe_thrust(x, y)
                sample = True
            else:
                self.adaptation.observe(x, y, u_prev)
        try:
            lin = self.lpv.linearise(x, u_prev)
        except (ValueError, FloatingPointError, ArithmeticError) as exc:
            self.stats["solver_failures"] += 1
            return self._fallback(f"linearisation failed ({exc})", t0)
        # disturbance estimates from this step's innovations
        d_x = d_y = None
        if self.estimator.enabled:
            prev = self._last
            y_model = lin.y1 + lin.C @ (x - lin.x1)  # g(x_meas) to first order
            if prev is None:  # first step: assume rest, start d_x at the model's bias there;
                # d_y starts at 0 (one force-meter sample carries 0.375 kgf of noise)
                d_x, d_y = self.estimator.initialise(x - lin.x1, np.zeros(2))
            else:
                x_pred = prev.x1 + prev.B @ (u_prev - prev.u0)
                if self.adaptation is not None:  # the model just changed: bumpless transfer
                    ad = self.adaptation
                    x_pred = x_pred + ad.delta_x
                    self.estimator.shift(ad.delta_x, ad.delta_thrust)
                    ad.consume_delta()
                d_x, d_y = self.estimator.update(x, x_pred, y, y_model)
        self._last = lin
        c = lin.x1 - x
        y1 = lin.y1
        if d_x is not None:
            c = c + d_x
            y1 = y1 + lin.C @ d_x + d_y
        model = AffineModel(lin.A, lin.B, lin.C, c, y1, u_prev)
        # one finite check for all of them: any NaN/inf makes the sum non-finite
        if not math.isfinite(lin.A.sum() + lin.B.sum() + lin.C.sum() + c.sum() + y1.sum()):
            self.stats["solver_failures"] += 1
            return self._fallback("non-finite prediction model", t0)
        res = self.qp.solve(model, ref)
        self.last_result = res
        if not res.ok or not math.isfinite(res.u_plan.sum()):
            self.stats["solver_failures"] += 1
            return self._fallback(f"QP: {res.status}", t0)
        plan = np.clip(res.u_plan, self._umin, self._umax)
        self._plan, self._plan_idx = plan, 0
        u = plan[0]
        self.u_prev = u
        self.u_safe = u.copy()
        if sample:   # a period that ended in a fallback learns nothing
            self.adaptation.defer(x, y, u_prev)
        return Command(float(u[0]), float(u[1]), False, "", res.y_pred,
                       time.perf_counter() - t0, time.thread_time() - c0)

    def _fallback(self, reason: str, t0: float) -> Command:
        """Shifted previous plan while one is left, else hold the last safe input."""
        self.stats["fallbacks"] += 1
        self.qp.reset()
        if self.adaptation is not None:
            self._after_fallback = True
            if not self.adaptation.frozen_reason.startswith("invalid"):
                self.adaptation.freeze("controller fallback")
        if self._plan is not None and self._plan_idx + 1 < self._plan.shape[0]:
            self._plan_idx += 1
            u = self._plan[self._plan_idx]
            self.u_safe = u.copy()  # a validated, clipped optimiser output
            reason += " -> shifted plan"
        else:
            self._plan = None
            u = self.u_safe
            reason += " -> hold last safe input"
        u = np.clip(u, self._umin, self._umax)
        if not np.all(np.isfinite(u)):  # cannot happen (u_safe is validated); belt and braces
            u = np.clip(np.asarray(self.config.u_init, dtype=float), self._umin, self._umax)
        self.u_prev = u.copy()
        nan = np.full((self.settings.n2, 2), np.nan)
        return Command(float(u[0]), float(u[1]), True, reason, nan, time.perf_counter() - t0,
                       time.thread_time() - self._c0)


def build_ampc(
    config: AMPCConfig | Mapping[str, Any] | None = None,
    engine_model: Any = None,
    fan: Any = None,
    frozen_at: tuple[np.ndarray, np.ndarray] | None = None,
) -> AMPC:
    """The paper's controller from its config: RBF network + fan model -> :class:`AMPC`.

    Parameters
    ----------
    config : AMPCConfig, mapping or None (``config/ampc.yaml``)
    engine_model : optional, an already loaded engine network (else ``config.model_file``)
    fan : optional, a ``DuctedFan`` (else built from ``config.plant_file``)
    frozen_at : optional (x, u): freeze the LPV model there (the linear MPC baseline)
    """
    from dfls_ros.control.lpv import EngineLPV, FrozenLPV, ShaftRow, make_output_map
    from dfls_ros.paths import config_dir

    if config is None:
        config = load_ampc_config()
    elif not isinstance(config, AMPCConfig):
        config = AMPCConfig.from_dict(config)

    def _path(p: str) -> Path:
        q = Path(p)
        return q if q.is_absolute() else config_dir() / q

    if engine_model is None:
        from dfls_ros.models.rbf import RBFModel

        engine_model = RBFModel.load(_path(config.model_file))
    from dfls_ros.plant import DuctedFan, load_plant_params

    params = load_plant_params(_path(config.plant_file))
    if fan is None:
        fan = DuctedFan(params)
    gear = float(params.transmission.gear_ratio)  # engine speed / fan speed
    shaft = None
    if config.speed_row == "shaft":
        inertia = float(params.crankshaft.I_engine) + float(params.fan.I_fan) / gear**2
        shaft = ShaftRow(fan, gear, inertia, config.mpc.dt)
    output = make_output_map(config.output_map, fan, 1.0 / gear)
    lpv: LPVSource = EngineLPV(engine_model, output, shaft)
    if config.adaptation.enabled and frozen_at is None:
        lpv = ModelAdaptation(engine_model, output, shaft, config.adaptation, config.mpc.dt)
    if frozen_at is not None:
        x, u = frozen_at
        lpv = FrozenLPV(lpv.linearise(np.asarray(x, float), np.asarray(u, float)))
    return AMPC(config, lpv)
