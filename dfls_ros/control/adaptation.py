r"""Online adaptation of the AMPC's prediction model (issue 12): the model learns the bench.

Entry points: :class:`AdaptationSettings` (``adaptation:`` in ``config/ampc.yaml``),
:class:`RLSBlock` (guarded recursive least squares on a linear-in-parameters model),
:class:`ModelAdaptation` (the AMPC's adaptive LPV source: RBF network + fan factors).

What is adapted (every part is linear in its parameters, so each is a least-squares problem):

* **the RBF network's output weights** of the torque and lambda rows, in the network's own
  normalised units: :math:`y_k = \theta_k^T \psi(z)` with :math:`\psi = [\phi(z), 1, z]`
  (the Gaussians, the bias and the linear term of :mod:`dfls_ros.models.rbf`), from the bench's
  one-step data ``h(t-1) = [u(t-1), n(t-1), lambda(t-1)] -> x(t)``. Centres and radii stay, so
  the associated network's Jacobian stays analytic and the LPV model (A, B, x1) comes from the
  adapted network. The speed row is the shaft equation (``speed_row: shaft``), not adapted;
* **two fan factors** (the fan is the other half of the prediction model and the RBF network
  never sees it): a thrust gain, ``T = g_T T_nom(r n)`` (output map C and y1), from the force
  meter; a load gain, ``Q_load = g_P P_nom(n/g)/n`` (the shaft row), from the shaft equation
  with the measured torque and speeds. Air density, temperature and blade pitch act here.

Guards (each counted, and visible in :meth:`ModelAdaptation.diagnostics`):

* dead zone / information check: a sample updates the estimate only if its a-priori error,
  filtered from zero, leaves the dead zone (it carries information beyond the sensor noise
  and, per row, the offline network's own residual ``model_residual``); forgetting is applied
  only on such updates, so a steady hover within the noise neither forgets nor winds up;
* covariance bounded: trace capped at ``trace_max`` (rescaled), floored at ``trace_min``
  (adaptation stays alert); reset to P0 on a detected plant change (a-priori error above
  ``reset_error`` for ``reset_steps``) and after a monitor fallback;
* each sample's weight capped (``max_sample_weight``: no sample corrects more than that share
  of its a-priori error; fan gains: ``fan_resolution``, the cap scaled with the sample's
  signal-to-noise ratio, so force-meter samples at idle weigh less than at hover); the cap
  acts as an inflated measurement noise, so P shrinks only by what the capped sample taught;
* the change of the parameters bounded per step (``max_step``) and in total against the offline
  model (``max_total``: projection back onto the ball / box);
* a monitor of the one-step prediction error of the adapted vs the offline parameters (EWMA of
  squared normalised a-priori errors): when the adapted part predicts worse than the offline one
  by ``monitor_margin``, that part falls back to its offline parameters (P reset) and stays
  frozen for ``fallback_hold_s``;
* frozen (no update at all) with invalid inputs, in a controller fallback, in the safe state
  (the node says so), or outside the network's training range (extrapolation).

No ROS imports; one instance per controller, not thread-safe (the AMPC's step thread).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from dfls_ros.control.lpv import EngineLPV, Linearisation, OutputMap, ShaftRow

__all__ = ["AdaptationSettings", "ErrorMonitor", "ModelAdaptation", "RLSBlock"]

ENGINE_ROWS = {"torque": 0, "lambda": 2}


@dataclass
class AdaptationSettings:
    """Settings of the online adaptation (``adaptation:`` in ``config/ampc.yaml``)."""

    enabled: bool = False
    """False: the offline network as trained, re-linearised every period (the paper's mode)."""
    engine: bool = True
    """Adapt the RBF output weights of ``engine_rows``."""
    engine_rows: tuple[str, ...] = ("torque", "lambda")
    """Network rows adapted: torque, lambda (the speed row is the shaft equation)."""
    row_terms: dict[str, str] | None = field(
        default_factory=lambda: {"torque": "full", "lambda": "gain"})
    """Per adapted row, which output weights move (default 'full'): 'full' = all (Gaussians,
    bias, linear term; 30 parameters); 'local' = the Gaussians' weights only (a correction
    learned at one operating point stays near it); 'gain' = the row's whole weight vector
    scaled plus its bias shifted, theta = a theta0 + b e_bias (2 parameters: an output gain
    and offset, as a change of air mass acts on torque and lambda)."""
    row_scale: dict[str, float] | None = field(default_factory=lambda: {"lambda": 0.3})
    """Per adapted row, a factor on ``prior_std``, ``max_step`` and ``max_total`` (default 1)."""
    fan_thrust: bool = True
    """Adapt the fan thrust gain g_T (output map)."""
    fan_load: bool = True
    """Adapt the fan load gain g_P (shaft row; needs ``speed_row: shaft``)."""
    forgetting: float = 0.995
    """lambda of the RLS, per accepted update (memory ~ 1/(1 - lambda) updates)."""
    prior_std: float = 0.05
    """Prior std of each network output weight (normalised units): P0 = prior_std^2 I."""
    prior_std_fan: float = 0.1
    """Prior std of each fan factor (-)."""
    trace_max: float = 1.0
    """Cap of trace(P) as a fraction of trace(P0): never less certain than the prior."""
    trace_min: float = 0.02
    """Floor of trace(P) as a fraction of trace(P0): the adaptation stays alert."""
    noise: dict[str, float] | None = None
    """Sensor noise std per channel (torque N.m, lambda -, thrust N, speed rad/s): the unit of
    the dead zones and of the monitor."""
    dead_zone: float = 4.0
    """Dead zone of the information check: the a-priori error filtered over
    ``dead_zone_tau_s`` must exceed this many stds of the filtered sensor noise."""
    model_residual: dict[str, float] | None = None
    """Per network row (torque N.m, lambda -), the offline network's own one-step error on
    the plant it was trained for, added to that row's dead zone: errors of that size are the
    model's residual (dynamics it does not have), not a drift to learn. Default none."""
    dead_zone_tau_s: float = 0.5
    """Time constant of that filter [s]."""
    max_step: float = 0.03
    """Per-step bound of the network weight change, 2-norm per row (normalised units)."""
    max_total: float = 0.6
    """Bound of the network weight change against the offline model, 2-norm per row."""
    max_sample_weight: float = 0.1
    """At most this fraction of a sample's a-priori error is corrected by its update (the
    normalised RLS gain psi^T K capped, as an inflated measurement noise: the covariance
    shrinks by the same capped gain): no single sample, noise spike or not, moves the
    prediction at that point by more than this share of its error, so the estimate is an
    average over at least ~1/max_sample_weight informative samples (1: plain RLS)."""
    fan_resolution: float = 0.004
    """Fan gains, in place of ``max_sample_weight``: a sample's weight (the share of its
    error it corrects) is capped at fan_resolution / rho, rho = noise std / modelled value
    (the sample's relative precision): one noise std moves a gain by at most fan_resolution.
    A force-meter sample at idle (10 kgf: rho 3.7 %) is trusted 8x less than one at 80 kgf
    (rho 0.47 %). 0: only ``max_sample_weight``."""
    fan_max_step: float = 0.02
    """Per-step bound of a fan factor's change (-)."""
    fan_range: tuple[float, float] = (0.75, 1.25)
    """Bounds of each fan factor (offline model: 1)."""
    rest_start: bool = True
    """Fan gains from the first sample's equilibrium (needs the shaft row): at the first
    sample after a reset the plant is at rest (the AMPC's estimator assumes it too), so the
    engine torque equals the fan's load and r = Q / Q_load,nom(n) measures the load gain,
    and for an air-density drift (pressure, temperature: thrust and power both scale with
    the density) the thrust gain as well. Each gain starts towards 1 + w (r - 1), w the
    sample's weight as for the force meter's samples (fan_resolution / its relative noise,
    from ``rest_noise``: with the ROS engine_sim's 0.2 N.m at idle (5 %) w = 0.08, with the
    exact torque and speed of dfls-sim w = 1), moved at most ``fan_max_step`` per period;
    the force meter then corrects what is no density (a blade set). The force meter checks
    the thrust gain's target through the gain's dead zone and drops it when it disagrees (a
    first sample was no rest point). The first sample is only a candidate: the second
    confirms it (``rest_check``) before any target is set, and while a target stands the
    shaft equation checks the load gain's as the force meter checks the thrust gain's
    (through the load gain's dead zone; dropped when it disagrees). A dropped target stays
    dropped (the idle window does not set it again). False: both start at 1."""
    rest_noise: dict[str, float] | None = None
    """Noise std of the torque [N.m] and speed [rad/s] readings themselves, for the rest
    start. Per channel: a value given here wins; else the bench's own, when the bench knows
    it and tells it (:meth:`ModelAdaptation.set_reading_noise`: dfls-sim tells its sensor
    model's, exact unless ``--noise-torque`` / ``--noise-speed``); else ``noise``'s (the ROS
    engine_sim's 0.2 N.m / 0.5 rad/s: what the graph's controller node uses).
    ``noise.torque`` / ``noise.speed`` are also the unit of the load gain's shaft-equation
    error, whose speed derivative and discretisation make it far larger than the readings'
    own noise; here the readings are used as they are."""
    rest_window_s: float = 2.0
    """The rest start's idle window [s] (0: the first sample only). With noisy readings
    (``rest_noise`` > 0) the samples after the first are gathered while the profile holds its
    first value: the reference unchanged (the AMPC tells it, :meth:`ModelAdaptation.
    note_reference`), the speed within ``rest_speed_band`` of the first sample's, no freeze,
    at most this long. The closed loop does not hold the plant still (the estimator passes
    the reading noise into the commands: TPS +/-0.8 % at idle), so the window does not
    assume rest: it fits the shaft equation n(b) = n(0) + k sum(Q(j) - g Q_load,nom(n(j-1)))
    to the speed trajectory (least squares in n(0) and g) and takes g's standard error from
    the readings' noise (white speed noise, the torque's as a random walk through the sum).
    At the window's end (the first sign of motion) each gain gets a measurement update from
    where it is (the first sample's rest start and, for the thrust gain, the force meter's
    updates since are in it): target g + w (g_window - g), w = fan_resolution / SE (the
    first sample's rule; P shrinks by 1 - w); the gains move towards it by ``fan_max_step``
    per period and the force meter checks the thrust gain's target as before.
    ``adapt_rest_ratio`` / ``adapt_rest_se``: the window and the first sample combined by
    inverse variance. Exact readings: the first sample is exact, no window."""
    rest_speed_band: float = 0.05
    """The window ends when the speed leaves +/- this fraction of the first sample's (the
    plant moves: the fitted shaft equation's discretisation error grows in a fast transient)."""
    rest_check: float = 0.02
    """The rest point's confirmation at the second sample: at rest (g Q_load,nom(n(0)) =
    Q(0)) the shaft equation gives (n(1) - n(0)) / k = mean(Q) - Q(0), the period's mean
    torque between Q(0) and Q(1) (the torque's path within the period is not measured; the
    controller's first command moves it: -86 % .. +189 % at idle on drifted plants). The
    distance of (n(1) - n(0)) / k outside [0, Q(1) - Q(0)], / Q(0), is a lower bound of the
    first ratio's relative error |r - g| / r (``adapt_rest_residual``). The rest start stands
    if it is within ``rest_check`` + 4 of its noise stds (the readings' ``rest_noise``; 3:
    1 in 300 true rest points at idle rejected with the engine_sim's noise) and
    the speed moved less than ``rest_speed_band``; else no rest start
    (``adapt_rest_rejected``), the gains learn as usual. A first sample off rest that this
    cannot see (the torque's step hides it) is left to the shaft equation's check of the
    load target."""
    rest_thrust_std: float = 0.0
    """Relative std of the thrust gain about the load gain (the part of a drift that is no
    air density, e.g. a blade pitch: 8 % less pitch gives thrust 0.917, load 0.893), added
    to the rest sample's noise for the thrust gain's weight."""
    learn_after_command: bool = True
    """The AMPC runs the learning update of the network rows and the load gain after the
    period's command is computed (off the sample -> command path: :meth:`AMPC.learn` after
    the command went out, else at the start of the next step); the next period's model
    includes it. The thrust gain (one float update) stays before the linearisation. False:
    all before the linearisation (this period's model already includes this sample)."""
    input_margin: float = 0.1
    """Frozen when the network input leaves its training box by more than this (normalised)."""
    monitor_tau_s: float = 3.0
    """Time constant of the prediction-error EWMAs [s]."""
    monitor_margin: float = 1.2
    """Fallback to offline when EWMA(adapted) > margin x EWMA(offline) + ``monitor_floor``."""
    monitor_floor: float = 4.0
    """Absolute margin of the monitor [squared noise stds]: both within the noise is a tie."""
    monitor_min_s: float = 2.0
    """The monitor judges only after this much data since the last (re)start [s]."""
    fallback_hold_s: float = 2.0
    """A part that fell back to its offline parameters stays frozen this long [s]."""
    reset_error: float = 8.0
    """Covariance reset when the EWMA (tau 0.5 s) a-priori error exceeds this [noise units]."""
    reset_interval_s: float = 5.0
    """At most one covariance reset per part in this interval [s]."""

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> AdaptationSettings:
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown adaptation settings {sorted(unknown)}")
        kw = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
        if kw.get("row_terms") is not None:
            kw["row_terms"] = {str(k): str(v) for k, v in dict(kw["row_terms"]).items()}
        for key in ("noise", "row_scale", "model_residual", "rest_noise"):
            if kw.get(key) is not None:
                kw[key] = {str(k): float(v) for k, v in dict(kw[key]).items()}
        s = cls(**kw)
        s.validate()
        return s

    def noise_of(self, channel: str) -> float:
        return float((self.noise or {}).get(channel, DEFAULT_NOISE[channel]))

    def validate(self) -> None:
        if not 0.5 < float(self.forgetting) <= 1.0:
            raise ValueError(f"forgetting must lie in (0.5, 1], got {self.forgetting}")
        for name in ("prior_std", "prior_std_fan", "trace_max", "max_step", "fan_max_step",
                     "max_sample_weight",
                     "dead_zone_tau_s", "monitor_tau_s", "monitor_margin"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be > 0, got {v}")
        for name in ("trace_min", "dead_zone", "monitor_floor", "max_total", "input_margin",
                     "fan_resolution", "rest_thrust_std", "rest_window_s", "rest_speed_band",
                     "rest_check",
                     "monitor_min_s",
                     "fallback_hold_s", "reset_error", "reset_interval_s"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be >= 0, got {v}")
        if float(self.max_sample_weight) > 1.0:
            raise ValueError(f"max_sample_weight must lie in (0, 1], got "
                             f"{self.max_sample_weight}")
        if not self.trace_min < self.trace_max:
            raise ValueError("trace_min must be < trace_max")
        lo, hi = (float(v) for v in self.fan_range)
        if not 0 < lo <= 1.0 <= hi:
            raise ValueError(f"fan_range must be [lo, hi] with 0 < lo <= 1 <= hi, got "
                             f"{self.fan_range}")
        terms = dict(self.row_terms or {})
        if set(terms.values()) - {"full", "local", "gain"}:
            raise ValueError(f"row_terms must be full | local | gain, got {terms}")
        bad = (set(self.engine_rows) | set(terms)) - set(ENGINE_ROWS)
        if bad or not self.engine_rows:
            raise ValueError(f"engine_rows must be a non-empty subset of {sorted(ENGINE_ROWS)}")
        for row, v in (self.row_scale or {}).items():
            if row not in ENGINE_ROWS or not (math.isfinite(v) and v > 0):
                raise ValueError(f"row_scale.{row} must name a row of {sorted(ENGINE_ROWS)} "
                                 f"and be > 0, got {v}")
        for row, v in (self.model_residual or {}).items():
            if row not in ENGINE_ROWS or not (math.isfinite(v) and v >= 0):
                raise ValueError(f"model_residual.{row} must name a row of "
                                 f"{sorted(ENGINE_ROWS)} and be >= 0, got {v}")
        for ch, v in (self.rest_noise or {}).items():
            if ch not in ("torque", "speed") or not (math.isfinite(v) and v >= 0):
                raise ValueError(f"rest_noise.{ch} must be torque | speed and >= 0, got {v}")
        for ch, v in (self.noise or {}).items():
            if ch not in DEFAULT_NOISE:
                raise ValueError(f"unknown noise channel {ch!r}; known {sorted(DEFAULT_NOISE)}")
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"noise.{ch} must be > 0, got {v}")


REST_REF_TOL = 1e-3
"""Relative change of the reference that ends the rest start's idle window (the profile's
interpolation jitters by ~1e-5 of the value)."""

DEFAULT_NOISE = {"torque": 0.2, "lambda": 0.00145, "thrust": 3.68, "speed": 0.5}
"""Sensor noise std (N.m, -, N, rad/s): the dfls-sim force meter and lambda sensor (0.375 kgf,
0.00145) and the ROS engine_sim's torque and speed noise."""


class RLSBlock:
    r"""RLS with forgetting for a scalar output ``y = theta^T psi`` (p parameters).

    ``theta`` (p,) starts at ``theta0`` (the offline model), P = p0 I (prior covariance,
    parameter units), measurement noise variance ``r_noise``. :meth:`update` with the a-priori
    error e = y - theta^T psi: gain K = P psi / (lambda r_noise + psi^T P psi), its sample
    weight psi^T K capped at ``max_weight`` as an inflated measurement noise (denominator
    psi^T P psi / max_weight: the step and the covariance update use the same gain), the change
    K e bounded per step (2-norm, ``max_step``) and in total against theta0 (``total``:
    projection onto the ball; ``box``: clip), then P <- (P - K psi^T P) / lambda with
    trace(P) capped at ``trace_max`` (rescaled) and floored at ``trace_min`` (a constant
    added to the diagonal).
    """

    def __init__(self, theta0: np.ndarray, p0: float, forgetting: float, max_step: float,
                 trace_max: float, trace_min: float, total: float | None = None,
                 box: tuple[float, float] | None = None, r_noise: float = 1.0,
                 max_weight: float = 1.0) -> None:
        self.theta0 = np.array(theta0, dtype=float, copy=True).reshape(-1)
        self.p = self.theta0.size
        self.p0, self.lam, self.r_noise = float(p0), float(forgetting), float(r_noise)
        self.max_step, self.total, self.box = float(max_step), total, box
        self.max_weight = float(max_weight)
        self.trace_max, self.trace_min = float(trace_max), float(trace_min)
        self._eye = np.eye(self.p)
        self.updates = 0
        self.reset()

    def reset(self, theta: bool = True) -> None:
        """P back to P0; with ``theta`` also the parameters back to the offline ones."""
        if theta:
            self.theta = self.theta0.copy()
            self.updates = 0
        self.P = self._eye * self.p0
        self.tr = self.p0 * self.p

    @property
    def change_norm(self) -> float:
        """2-norm of theta - theta0."""
        d = self.theta - self.theta0
        return math.sqrt(float(d @ d))

    @property
    def trace(self) -> float:
        return float(self.tr)

    def update(self, psi: np.ndarray, err: float) -> str:
        """One step with the a-priori error ``err``. Returns '' if used, else why not."""
        e = float(err)
        if self.p == 1:
            return self.update_scalar(float(psi[0]), e)
        P = self.P
        Ppsi = P @ psi
        s = float(psi @ Ppsi)
        if not (math.isfinite(e) and math.isfinite(s)):   # P is finite: psi is not
            return "non-finite sample"
        den = self.lam * self.r_noise + s
        if s > self.max_weight * den:         # share s / den of e corrected at psi: capped
            den = s / self.max_weight         # as an inflated measurement noise, so that P
        pp = float(Ppsi @ Ppsi)               # below shrinks by the same (capped) gain
        # the step K e = Ppsi e / den, its 2-norm from |Ppsi| (bounded to max_step)
        n = math.sqrt(pp) * abs(e) / den
        c = e / den if n <= self.max_step else math.copysign(self.max_step / math.sqrt(pp), e)
        th = self.theta + c * Ppsi
        if self.total is not None:                                # ball around theta0
            dev = th - self.theta0
            dn = math.sqrt(float(dev @ dev))
            if dn > self.total:
                th = self.theta0 + dev * (self.total / dn)
        if self.box is not None:
            np.clip(th, self.box[0], self.box[1], out=th)
        self.theta = th
        inv = 1.0 / self.lam
        P = P * inv                           # a new array: P0 / a caller's P stay intact
        P -= np.multiply.outer(Ppsi, Ppsi * (inv / den))        # rank-1: (P - K psi^T P)
        tr = (self.tr - pp / den) * inv     # trace of the update, exactly
        if tr > self.trace_max:
            P *= self.trace_max / tr
            tr = self.trace_max
        elif tr < self.trace_min:
            P += self._eye * ((self.trace_min - tr) / self.p)
            tr = self.trace_min
        self.P, self.tr = P, tr
        self.updates += 1
        return ""

    def update_scalar(self, psi: float, e: float) -> str:
        """:meth:`update` for one parameter, in floats (theta and P written in place)."""
        if not (math.isfinite(e) and math.isfinite(psi)):
            return "non-finite sample"
        P = float(self.P[0, 0])
        Ppsi = P * psi
        s = psi * Ppsi
        den = self.lam * self.r_noise + s
        if s > self.max_weight * den:         # the cap as an inflated noise (see update)
            den = s / self.max_weight
        d = Ppsi / den * e
        d = max(-self.max_step, min(self.max_step, d))
        th0 = float(self.theta0[0])
        th = float(self.theta[0]) + d
        if self.total is not None:
            th = th0 + max(-self.total, min(self.total, th - th0))
        if self.box is not None:
            th = max(self.box[0], min(self.box[1], th))
        P = (P - Ppsi * Ppsi / den) / self.lam
        P = max(self.trace_min, min(self.trace_max, P))
        self.theta[0] = th                    # reset() gives fresh arrays: no one shares them
        self.P[0, 0] = P
        self.tr = P
        self.updates += 1
        return ""


class ErrorMonitor:
    """EWMAs of squared a-priori errors (noise units) of the adapted and the offline model."""

    def __init__(self, alpha: float, margin: float, min_samples: int, floor: float = 1.0
                 ) -> None:
        self.alpha, self.margin, self.min_samples, self.floor = (alpha, margin, min_samples,
                                                                 floor)
        self.reset()

    def reset(self) -> None:
        self.adapted = 0.0
        self.offline = 0.0
        self.n = 0

    def add(self, e_adapted: float, e_offline: float) -> None:
        a = self.alpha if self.n else 1.0
        self.adapted += a * (e_adapted - self.adapted)
        self.offline += a * (e_offline - self.offline)
        self.n += 1

    @property
    def worse(self) -> bool:
        """The adapted model predicts worse than the offline one (after enough samples):
        EWMA(adapted) > margin x EWMA(offline) + floor (squared noise units: 1 = the noise)."""
        return (self.n >= self.min_samples
                and self.adapted > self.margin * self.offline + self.floor)


class _Part:
    """One adapted part: RLS block, dead zone on the filtered a-priori error, monitor, change
    detector (covariance reset) and the fallback hold."""

    def __init__(self, name: str, block: RLSBlock, s: AdaptationSettings, dt: float,
                 noise: float) -> None:
        self.name, self.block = name, block
        self.noise = float(noise)
        self.monitor = ErrorMonitor(1.0 - math.exp(-dt / s.monitor_tau_s), s.monitor_margin,
                                    int(round(s.monitor_min_s / dt)), float(s.monitor_floor))
        # information check: the a-priori error filtered over dead_zone_tau_s must leave
        # +/- dead_zone noise stds *of the filtered noise* (white noise through the EWMA)
        self.alpha_dz = 1.0 - math.exp(-dt / s.dead_zone_tau_s)
        self.zone = s.dead_zone * self.noise * math.sqrt(self.alpha_dz / (2.0 - self.alpha_dz))
        self.alpha_change = 1.0 - math.exp(-dt / 0.5)
        self.reset_error2 = float(s.reset_error) ** 2
        self.reset_steps = int(round(s.reset_interval_s / dt))
        self.hold_steps = int(round(s.fallback_hold_s / dt))
        self.base_weight = float(block.max_weight)
        self.resolution = 0.0
        """> 0 for a gain (y = g psi): the sample weight cap is resolution |psi| / noise."""
        self.reset()

    def reset(self) -> None:
        self.block.reset()
        self.monitor.reset()
        self.e_filt = 0.0
        self.n_filt = 0
        self.change = 0.0
        self.since_reset = 10 ** 9
        self.hold = 0
        self.fallbacks = 0
        self.cov_resets = 0
        self.dead_zone_steps = 0
        self.last = "starting"
        self.err_adapted = float("nan")
        self.err_offline = float("nan")

    def step(self, psi: np.ndarray | float, e_adapted: float, e_offline: float) -> bool:
        """Monitor, change detection, information check, then the update (unless held);
        ``psi`` a float for a one-parameter part. Returns True if the parameters changed
        (updated or fell back)."""
        ea = e_adapted / self.noise
        eo = e_offline / self.noise
        self.err_adapted, self.err_offline = abs(ea), abs(eo)
        ea, eo = ea * ea, eo * eo
        self.since_reset += 1
        if self.hold > 0:
            self.hold -= 1
            self.last = "frozen: monitor fallback hold"
            return False
        self.monitor.add(ea, eo)
        if self.monitor.worse:
            self.block.reset()
            self.monitor.reset()
            self.e_filt = 0.0
            self.n_filt = 0
            self.fallbacks += 1
            self.hold = self.hold_steps
            self.last = "fallback to offline (adapted predicted worse)"
            return True
        self.change += self.alpha_change * (ea - self.change)
        if self.change > self.reset_error2 and self.since_reset >= self.reset_steps:
            self.block.reset(theta=False)   # a plant change: learn fast again
            self.cov_resets += 1
            self.since_reset = 0
        # the filter starts from 0 (no evidence of a model error yet): seeded with the first
        # raw sample, it would carry 3.2x the filtered noise std the dead zone is sized for
        self.e_filt += self.alpha_dz * (e_adapted - self.e_filt)
        self.n_filt += 1
        if abs(self.e_filt) <= self.zone:
            self.dead_zone_steps += 1
            self.last = "idle: dead zone"
            return False
        blk = self.block
        if blk.p == 1:
            ps = float(psi) if isinstance(psi, float) else float(np.asarray(psi).ravel()[0])
            if self.resolution > 0.0:
                blk.max_weight = min(1.0, self.resolution * abs(ps) / self.noise)
            why = blk.update_scalar(ps, e_adapted)
        else:
            why = blk.update(psi, e_adapted)
        self.last = "adapting" if not why else f"idle: {why}"
        return not why


class _GainOutput:
    """An output map with the thrust row scaled by a gain (1.0 = the offline map, exactly)."""

    def __init__(self, inner: OutputMap) -> None:
        self.inner, self.name, self.gain = inner, inner.name, 1.0

    def output_and_grad(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        y, C = self.inner.output_and_grad(x)
        if self.gain != 1.0:
            y = y.copy()
            y[0] *= self.gain
            C = C.copy()
            C[0] *= self.gain
        return y, C


class _GainShaftRow(ShaftRow):
    """The shaft row with the fan's load torque scaled by a gain (1.0 = offline, exactly)."""

    def __init__(self, inner: ShaftRow) -> None:
        super().__init__(inner.fan, inner.g, inner.inertia, inner.dt)
        self.gain = 1.0

    def load_torque(self, n: float) -> float:
        q = super().load_torque(n)
        return q * self.gain if self.gain != 1.0 else q


class ModelAdaptation:
    """The adaptive LPV source of the AMPC (``linearise`` as :class:`EngineLPV`) and its
    learning step :meth:`observe` (see the module docstring).

    Parameters
    ----------
    engine : the offline :class:`~dfls_ros.models.rbf.RBFModel` (not modified)
    output : the output map (C) of the offline model
    shaft : the shaft row, or None (``speed_row: network``: no load gain)
    settings : AdaptationSettings
    dt : control period [s]
    thrust_scale : [N], the thrust unit of the thrust gain's regression (the cost scaling range)
    """

    nx = 3

    def __init__(self, engine: Any, output: OutputMap, shaft: ShaftRow | None,
                 settings: AdaptationSettings, dt: float, thrust_scale: float = 1470.9975
                 ) -> None:
        for attr in ("weights", "bias", "linear", "centres", "in_scaler", "out_scaler"):
            if not hasattr(engine, attr):
                raise ValueError("online adaptation needs an RBF network (output weights)")
        self.s, self.dt = settings, float(dt)
        self.offline = engine
        self.model = copy.copy(engine)              # same centres/radii, own output arrays
        self.model.weights = engine.weights.copy(order="K")
        self.model.bias = engine.bias.copy(order="K")
        self.model.linear = engine.linear.copy(order="K")
        self.model._precompute()                     # its own fast-path constants too
        self._fast_rows = all(hasattr(self.model, a) for a in (
            "_lw_p", "_jac_p", "_lin_p", "_bias_p", "_neg_inv_s2"))
        self.output = _GainOutput(output)
        self.shaft = _GainShaftRow(shaft) if shaft is not None else None
        self.lpv = EngineLPV(self.model, self.output, self.shaft)
        # (network row, part name) of the adapted rows
        self._eng = [(ENGINE_ROWS[r], r) for r in settings.engine_rows] if settings.engine else []
        self._oi = np.asarray(engine.out_scaler.inv_scale, dtype=float)
        self._olo = np.asarray(engine.out_scaler.lo, dtype=float)
        self._ins = np.asarray(engine.in_scaler.scale, dtype=float)
        self._ino = np.asarray(engine.in_scaler.offset, dtype=float)
        self._nis2 = -1.0 / np.asarray(engine.radii, dtype=float) ** 2
        self._two_nis2 = 2.0 * np.asarray(getattr(engine, "_neg_inv_s2", self._nis2))
        self._centres = np.ascontiguousarray(engine.centres)
        theta0 = np.vstack([engine.weights.T, engine.bias[None, :], engine.linear.T])
        self._theta0 = theta0
        self._rows0 = np.ascontiguousarray(theta0.T)    # (3, p): each row's weights, contiguous
        self._n_centres = int(engine.n_centres)
        self._terms = {name: (settings.row_terms or {}).get(name, "full") for _, name in self._eng}
        lo, hi = (float(v) for v in settings.fan_range)
        # the fan factors' regressors in model units: thrust / its scale, load / torque scale
        self._t_scale = float(thrust_scale)
        self._q_scale = float(self._oi[0])
        self.parts: dict[str, _Part] = {}
        for row, name in self._eng:
            f = float((settings.row_scale or {}).get(name, 1.0))
            p0 = (settings.prior_std * f) ** 2
            p_eng = self._part_theta0(row, name).size
            # noise in the network's normalised units (y = (p - lo) / oi - 1)
            noise = settings.noise_of(name) / self._oi[row]
            self.parts[name] = _Part(name, RLSBlock(
                self._part_theta0(row, name), p0, settings.forgetting, settings.max_step * f,
                settings.trace_max * p0 * p_eng, settings.trace_min * p0 * p_eng,
                total=float(settings.max_total) * f, r_noise=noise ** 2,
                max_weight=settings.max_sample_weight), settings, dt, noise)
            self.parts[name].zone += float((settings.model_residual or {}).get(name, 0.0)
                                           ) / self._oi[row]
        noise_t = settings.noise_of("thrust") / self._t_scale
        k = shaft.dt / shaft.inertia if shaft is not None else 1.0
        # load target Q(t) - (n(t) - n(t-1)) / k: torque noise and two speed samples / k
        noise_l = math.hypot(settings.noise_of("torque"),
                             math.sqrt(2.0) * settings.noise_of("speed") / k) / self._q_scale
        pf = settings.prior_std_fan ** 2
        for name, on, noise in (("thrust", settings.fan_thrust, noise_t),
                                ("load", settings.fan_load and shaft is not None, noise_l)):
            if on:
                self.parts[name] = _Part(name, RLSBlock(
                    np.ones(1), pf, settings.forgetting, settings.fan_max_step,
                    settings.trace_max * pf, settings.trace_min * pf,
                    box=(lo, hi), r_noise=noise ** 2,
                    max_weight=settings.max_sample_weight), settings, dt, noise)
                self.parts[name].resolution = float(settings.fan_resolution)
        fan, ratio = getattr(output, "fan", None), getattr(output, "ratio", None)
        self._fan_thrust = (fan.thrust_at_speed if ratio is not None
                            and hasattr(fan, "thrust_at_speed") else None)
        self._fan_ratio = float(ratio) if ratio is not None else 1.0
        J = self._centres.shape[0]
        self._psi = np.empty(J + 5)
        """[phi (J), 1, z (4)]: the regressor of the network rows, one buffer."""
        self._psi[J] = 1.0
        self._z = self._psi[J + 1:]                  # a view: z is written once, in psi
        self._d = np.empty_like(self._centres)
        self._r2 = np.empty(J)
        self._zlim = 1.0 + float(settings.input_margin)
        ins, ino = self._ins.tolist(), self._ino.tolist()
        self._in_lin = tuple(zip(ins, ino, strict=True))
        # per adapted row: (row, name, part, term, out scale, out lo); their offline
        # weights stacked for one product
        self._rows = [(r, name, self.parts[name], self._terms[name], float(self._oi[r]),
                       float(self._olo[r])) for r, name in self._eng]
        self._rows0_eng = np.ascontiguousarray(self._rows0[[r for r, _ in self._eng]])
        self._gain_psi = {name: np.array([0.0, 1.0]) for _, name in self._eng}
        self._part_thrust = self.parts.get("thrust")
        self._part_load = self.parts.get("load") if self.shaft is not None else None
        self._inv_t_scale = 1.0 / self._t_scale
        self._rest_on = bool(settings.rest_start and self.shaft is not None
                             and (self._part_thrust is not None
                                  or self._part_load is not None))
        self.set_reading_noise()
        self.rest_ratio = float("nan")
        """Q / Q_load,nom(n) at the first sample (the rest start; NaN: none)."""
        self.rest_weight = 0.0
        self.rest_dropped = False
        """The force meter disagreed with the thrust gain's rest target (dropped)."""
        self.rest_se = float("nan")
        """Standard error of rest_ratio (relative; from the readings' noise)."""
        self.rest_samples = 0
        """Samples behind rest_ratio: 1 (the first) + the idle window's."""
        self._win_max = int(round(float(settings.rest_window_s) / self.dt))
        self.delta_x = np.zeros(3)
        """Change of the one-step prediction of x(t) [Q, n, lambda] made by the last
        :meth:`observe` (new minus old model at the sample): the estimator moves it from its
        disturbance into the model (bumpless, no double counting)."""
        self.delta_thrust = 0.0
        """Change of the modelled thrust at x(t) [N] made by the last :meth:`observe`."""
        self.reset()

    def _part_theta0(self, row: int, name: str) -> np.ndarray:
        if self._terms[name] == "gain":
            return np.array([1.0, 0.0])
        if self._terms[name] == "local":
            return self._rows0[row, :self._n_centres].copy()
        return self._rows0[row].copy()

    def _row_theta(self, row: int, name: str, th: np.ndarray) -> np.ndarray:
        """The row's full weight vector [LW (J), b, W (4)] from the part's parameters."""
        if self._terms[name] == "full":
            return th
        full = self._rows0[row].copy()
        J = self._n_centres
        if self._terms[name] == "gain":
            full *= th[0]
            full[J] += th[1]
        else:                                   # local
            full[:J] = th
        return full

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Back to the offline model, P0, no previous sample."""
        for part in self.parts.values():
            part.reset()
        self._prev: tuple[float, float] | None = None
        self._pending: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._rest_first = self._rest_on
        self._rest_target: dict[str, float] = {}
        self._win: dict[str, Any] | None = None
        self._ref: tuple[float, float] | None = None
        self.rest_ratio = float("nan")
        self.rest_weight = 0.0
        self.rest_dropped = False
        self.rest_se = float("nan")
        self.rest_samples = 0
        self.rest_window_ratio = float("nan")
        self.rest_window_se = float("nan")
        self._rest_cand: dict[str, float] | None = None
        self._load_pre: tuple[float, float] | None = None
        self.rest_rejected = False
        """The second sample disproved the first's rest point: no rest start."""
        self.rest_load_dropped = False
        """The shaft equation disagreed with the load gain's rest target (dropped)."""
        self.rest_residual = float("nan")
        """The rest check's shaft-equation residual / Q(0) at the second sample (-)."""
        self.frozen_reason = "starting"
        self.counts = {"samples": 0, "frozen": 0}
        self._apply()

    def defer(self, x: np.ndarray, y: np.ndarray, u_applied: np.ndarray) -> None:
        """Keep this period's data for :meth:`learn` (the AMPC's ``learn_after_command``:
        the network rows and the load gain are updated after the command went out, off the
        sample -> command path; the model of the next period includes them). The thrust
        gain is not in it: :meth:`observe_thrust` runs on the path (one float update)."""
        if self._pending is not None:
            self.learn()
        self._pending = (x, y, np.array(u_applied, dtype=float))

    def learn(self) -> bool:
        """Run the deferred :meth:`observe` of :meth:`defer`, if one is pending."""
        p = self._pending
        if p is None:
            return False
        self._pending = None
        self.observe(*p, thrust=False)
        return True

    def consume_delta(self) -> None:
        """The estimator took over :attr:`delta_x` / :attr:`delta_thrust`: zero them."""
        self.delta_x.fill(0.0)
        self.delta_thrust = 0.0

    def freeze(self, reason: str) -> None:
        """No update this period, and no sample pair across it (safe state, fallback, ...);
        a pending sample of the period before is learnt first."""
        if self._pending is not None:
            self.learn()
        self._prev = None
        self._rest_first = False      # the next sample is no rest point (nor the first)
        self._rest_cand = None        # nor confirms one
        self._win = None              # nor are the window's next samples: it is discarded
        self.delta_x[:] = 0.0
        self.delta_thrust = 0.0
        self.frozen_reason = reason
        self.counts["frozen"] += 1

    def forget_sample(self) -> None:
        """Drop the stored previous sample (e.g. after a reset from the safe state); a
        pending one is learnt first."""
        if self._pending is not None:
            self.learn()
        self._prev = None
        self._rest_first = False
        self._rest_cand = None
        self._win = None

    def set_reading_noise(self, torque: float | None = None,
                          speed: float | None = None) -> tuple[float, float]:
        """The bench's torque [N.m] and speed [rad/s] readings' noise std, for the rest start
        (before the first sample). Per channel, ``rest_noise`` given in the settings wins,
        else the value told here, else ``noise``'s. Returns the (torque, speed) in use;
        :attr:`reading_noise_source` says where each came from."""
        rn = self.s.rest_noise or {}
        src = []
        vals = []
        for ch, told in (("torque", torque), ("speed", speed)):
            if ch in rn:
                vals.append(float(rn[ch]))
                src.append("config")
            elif told is not None and math.isfinite(float(told)) and float(told) >= 0:
                vals.append(float(told))
                src.append("bench")
            else:
                vals.append(self.s.noise_of(ch))
                src.append("noise")
        self._noise_q, self._noise_n = vals
        self.reading_noise_source = {"torque": src[0], "speed": src[1]}
        return self._noise_q, self._noise_n

    @property
    def reading_noise(self) -> dict[str, float]:
        """The torque [N.m] / speed [rad/s] readings' noise std the rest start uses."""
        return {"torque": self._noise_q, "speed": self._noise_n}

    def note_reference(self, ref: np.ndarray) -> None:
        """The period's reference [thrust N, lambda] (the preview's first row): the rest
        start's idle window ends when it changes. Two floats."""
        self._ref = (float(ref[0]), float(ref[1]))

    def _apply(self, engine: bool = True, rows: tuple[int, ...] | None = None) -> None:
        """Push the current parameters into the LPV model (the network only if ``engine``:
        the adapted ``rows``, default all, written in place together with the model's
        fast-path constants of those rows)."""
        if self._eng and engine:
            m = self.model
            J = self._n_centres
            for r, name in self._eng:
                if rows is not None and r not in rows:
                    continue
                if self._terms[name] == "gain" and self._fast_rows:
                    self._apply_gain_row(r, name)
                    continue
                th = self._row_theta(r, name, self.parts[name].block.theta)
                m.weights[r] = th[:J]
                m.bias[r] = th[J]
                m.linear[r] = th[J + 1:]
                if self._fast_rows:   # RBFModel._precompute, row r only (same arithmetic)
                    oi = self._oi[r]
                    lw = m._lw_p[r]
                    np.multiply(m.weights[r], oi, out=lw)
                    np.multiply(lw, self._two_nis2, out=m._jac_p[r])
                    lin = m._lin_p[r]
                    np.multiply(m.linear[r], oi, out=lin)
                    lin *= self._ins
                    m._bias_p[r] = self._olo[r] + oi * (m.bias[r] + 1.0
                                                        + float(m.linear[r] @ self._ino))
            if not self._fast_rows:
                m._precompute()
        if "thrust" in self.parts:
            self.output.gain = float(self.parts["thrust"].block.theta[0])
        if "load" in self.parts and self.shaft is not None:
            self.shaft.gain = float(self.parts["load"].block.theta[0])

    def _apply_gain_row(self, r: int, name: str) -> None:
        """A 'gain' row (theta = [a, b]: weights a x offline, bias a b0 + b) written with its
        fast-path constants scaled from the offline model's (those of _precompute to
        rounding)."""
        a, b = self.parts[name].block.theta.tolist()
        m, off = self.model, self.offline
        np.multiply(off.weights[r], a, out=m.weights[r])
        np.multiply(off.linear[r], a, out=m.linear[r])
        m.bias[r] = a * float(off.bias[r]) + b
        np.multiply(off._lw_p[r], a, out=m._lw_p[r])
        np.multiply(off._jac_p[r], a, out=m._jac_p[r])
        np.multiply(off._lin_p[r], a, out=m._lin_p[r])
        # as _precompute (a = 1, b = 0: the offline constants exactly)
        m._bias_p[r] = self._olo[r] + self._oi[r] * (m.bias[r] + 1.0
                                                     + float(m.linear[r] @ self._ino))

    # ------------------------------------------------------------------ LPV
    def linearise(self, x: np.ndarray, u: np.ndarray) -> Linearisation:
        return self.lpv.linearise(x, u)

    # ------------------------------------------------------------------ learning
    def observe_thrust(self, x: np.ndarray, y: np.ndarray) -> None:
        """The thrust gain's update alone (y(t) vs x(t)): on the controller's path when the
        rest is deferred (:meth:`defer`); sets :attr:`delta_thrust`."""
        self.delta_thrust = 0.0
        pulled = (self._rest_step(x, y) if self._rest_target or self._rest_first
                  or self._rest_cand is not None or self._win is not None else ())
        if self._part_thrust is not None and "thrust" not in pulled and self._thrust_step(x, y):
            pulled = pulled or ("thrust",)
        if pulled:
            self._apply(engine=False)

    def _rest_step(self, x: np.ndarray, y: np.ndarray) -> tuple[str, ...]:
        """The rest start (``rest_start``): at the first sample set the fan gains' targets
        from its equilibrium, then move each towards its target by at most ``fan_max_step``
        per period (the period's update of that gain). The force meter checks the thrust
        gain's target: its a-priori error against the target, through the gain's dead-zone
        filter, must stay inside the dead zone, else the target is dropped (the first sample
        was no rest point, or the drift is no air density beyond the force meter's noise)
        and the gain learns from the force meter as usual from where it is. Sets
        :attr:`delta_thrust` and, for the load gain, :attr:`delta_x` [1] (the handover to
        the estimator). Returns the names of the gains it moved."""
        if self._rest_first:
            self._rest_first = False
            self._rest_init(x)
        elif self._rest_cand is not None:
            self._rest_confirm(x)
        elif self._win is not None:
            self._window_step(x)
        moved: list[str] = []
        for name, target in list(self._rest_target.items()):
            part = self.parts[name]
            blk = part.block
            if name == "thrust":
                t_nom = self._thrust_nominal(x)
                e = (float(y[0]) - target * t_nom) * self._inv_t_scale
                part.e_filt += part.alpha_dz * (e - part.e_filt)
                if not abs(part.e_filt) <= part.zone:       # NaN too: no target then
                    del self._rest_target[name]
                    self.rest_dropped = True
                    part.last = "rest start dropped: force meter disagrees"
                    continue
            g = float(blk.theta[0])
            d = max(-blk.max_step, min(blk.max_step, target - g))
            blk.theta[0] = g + d
            if d != 0.0:              # a period at the target is no update
                blk.updates += 1
            part.last = "rest start"
            if abs(target - blk.theta[0]) <= 1e-12 and self._win is None:
                del self._rest_target[name]
            moved.append(name)
            if name == "thrust":
                self.delta_thrust = d * self._thrust_nominal(x)
            elif self._prev is not None and self.shaft is not None:
                # the prediction of n(t) from n(t-1): the load term changed by d
                self.delta_x[1] -= self.shaft._k * d * ShaftRow.load_torque(
                    self.shaft, self._prev[0])
        return tuple(moved)

    def _rest_init(self, x: np.ndarray) -> None:
        q, n = float(x[0]), float(x[1])
        sh = self.shaft
        if sh is None or not (math.isfinite(q) and math.isfinite(n) and q > 0 and n > 0):
            return
        load = ShaftRow.load_torque(sh, n)
        if not load > 0:
            return
        r = q / load
        lo, hi = (float(v) for v in self.s.fan_range)
        if not lo <= r <= hi:     # no rest, or a drift beyond the box: leave the gains at 1
            return
        # relative noise of r: torque noise, and the load's n^2 through the speed noise
        rho = math.hypot(self._noise_q / q, 2.0 * self._noise_n / n)
        ld = self._part_load
        p_load = float(ld.block.P[0, 0]) if ld is not None else 0.0
        self.rest_ratio, self.rest_se = r, rho
        self.rest_samples = 1
        # a candidate: the second sample confirms the rest point before any target is set
        self._rest_cand = {"r": r, "rho": rho, "p_load": p_load, "q": q, "n": n}
        if rho > 0 and self._win_max >= 2:   # noisy readings: gather the idle window
            self._win = {"r0": r, "se0": rho, "p_load": p_load, "ref": self._ref,
                         "n": [n], "q": [], "load": [load]}

    def _rest_confirm(self, x: np.ndarray) -> None:
        """The second sample confirms the first's rest point (``rest_check``): then both
        gains' rest targets are set (and the idle window goes on with this sample); else no
        rest start at all (the window discarded, ``rest_rejected``)."""
        c, self._rest_cand = self._rest_cand, None
        q1, n1 = float(x[0]), float(x[1])
        k = self.shaft._k
        q0, n0 = c["q"], c["n"]
        # at rest (g Q_load,nom(n0) = Q0) the speed moves by the torque's change only:
        # (n1 - n0) / k = mean(Q) - Q0, the mean over the period between Q0 and Q1 (the
        # torque's path in it unknown): the distance outside [0, Q1 - Q0], / Q0, is at least
        # the first ratio's relative error |r - g| / r
        dq, dn = q1 - q0, (n1 - n0) / k
        resid = (dn - min(max(dn, min(0.0, dq)), max(0.0, dq))) / q0
        sd = math.sqrt(2.0) * math.hypot(self._noise_n / k, self._noise_q) / q0
        self.rest_residual = resid
        ok = (math.isfinite(resid) and abs(resid) <= float(self.s.rest_check) + 4.0 * sd
              and abs(n1 - n0) <= float(self.s.rest_speed_band) * n0)
        if not ok:                            # NaN too
            self.rest_rejected = True
            self._win = None
            for name in ("thrust", "load"):
                if name in self.parts:
                    self.parts[name].last = "rest start rejected: no rest point"
            return
        self._set_rest_targets(c["r"], c["rho"], c["p_load"])
        if self._win is not None:
            self._window_step(x)

    def _set_rest_targets(self, r: float, se: float, p_load: float) -> None:
        """Both gains' rest targets 1 + w (r - 1) from a ratio r of relative standard error
        se (w = fan_resolution / se, at most 1); the load gain's P shrinks from ``p_load``
        by what the estimate taught. A thrust target the force meter dropped stays dropped."""
        res = float(self.s.fan_resolution)
        self.rest_ratio, self.rest_se = r, se
        for name, extra in (("load", 0.0), ("thrust", float(self.s.rest_thrust_std))):
            part = self.parts.get(name)
            if part is None or (name == "load" and self._part_load is None):
                continue
            if (name == "thrust" and self.rest_dropped) or (
                    name == "load" and self.rest_load_dropped):
                continue
            rho_p = math.hypot(se, extra)
            w = min(1.0, res / rho_p) if res > 0 and rho_p > 0 else (
                1.0 if rho_p == 0 else float(self.s.max_sample_weight))
            if name == "load":
                self.rest_weight = w
                blk = part.block   # P shrinks by what the sample taught (as a capped update)
                if self._load_pre is None:   # where the rest start found it (undone on a drop)
                    self._load_pre = (float(blk.theta[0]), float(p_load))
                blk.P[0, 0] = max(blk.trace_min, (1.0 - w) * p_load)
                blk.tr = float(blk.P[0, 0])
            self._rest_target[name] = 1.0 + w * (r - 1.0)

    def _window_step(self, x: np.ndarray) -> None:
        """One sample of the rest start's idle window: kept while the profile holds (the
        reference as at the window's start, the speed within ``rest_speed_band``, at most
        ``rest_window_s``); the first sample that is not ends the window (:meth:`_close_window`),
        without it."""
        win = self._win
        q, n = float(x[0]), float(x[1])
        n0 = win["n"][0]
        ref0, ref = win["ref"], self._ref
        held = (math.isfinite(q) and math.isfinite(n) and q > 0
                and abs(n - n0) <= float(self.s.rest_speed_band) * n0
                and (ref0 is None or ref is None
                     or (abs(ref[0] - ref0[0]) <= REST_REF_TOL * max(abs(ref0[0]), 1.0)
                         and abs(ref[1] - ref0[1]) <= REST_REF_TOL * max(abs(ref0[1]), 1.0))))
        if not held:
            self._close_window()
            return
        win["q"].append(q)
        win["n"].append(n)
        win["load"].append(ShaftRow.load_torque(self.shaft, n))
        if len(win["q"]) >= self._win_max:
            self._close_window()

    def _close_window(self) -> None:
        """The idle window's estimate of the load gain: least squares of the shaft equation
        n(b) - k sum_{j<=b} Q(j) = n(0) - g k sum_{j<b} Q_load,nom(n(j)), b = 0..N, in n(0)
        and g; var(g) from white speed-reading noise and the torque readings' noise summed
        (a random walk in b); the gains' measurement update (see ``rest_window_s``). With
        fewer than 2 window samples, or an estimate outside the fan box, nothing changes."""
        win, self._win = self._win, None
        if win is None or len(win["q"]) < 2 or self.shaft is None:
            return
        k = self.shaft._k
        nb = np.asarray(win["n"])
        z = np.zeros(nb.size)
        z[1:] = -k * np.cumsum(win["load"][:-1])
        w = nb.copy()
        w[1:] -= k * np.cumsum(win["q"])
        zc = z - z.mean()
        szz = float(zc @ zc)
        if not szz > 0:
            return
        c = zc / szz                        # g = c . w (the OLS slope on z)
        g = float(c @ w)
        tail = np.cumsum(c[::-1])[::-1][1:]   # sum_{b >= j} c_b, j = 1..N
        var = (self._noise_n ** 2 * float(c @ c)
               + (k * self._noise_q) ** 2 * float(tail @ tail))
        se_w = math.sqrt(var)
        lo, hi = (float(v) for v in self.s.fan_range)
        if not (math.isfinite(g) and lo <= g <= hi and se_w > 0):
            return
        r0, se0 = win["r0"], win["se0"]
        iv = 1.0 / se0 ** 2 + 1.0 / se_w ** 2
        self.rest_ratio = (r0 / se0 ** 2 + g / se_w ** 2) / iv
        self.rest_se = 1.0 / math.sqrt(iv)
        self.rest_samples = nb.size
        self.rest_window_ratio, self.rest_window_se = g, se_w
        # a measurement update of each gain from where it is (the first sample's rest start
        # and, for the thrust gain, the force meter's updates since are in it): towards the
        # window's ratio by w = fan_resolution / SE (the first sample's rule)
        res = float(self.s.fan_resolution)
        for name, extra in (("load", 0.0), ("thrust", float(self.s.rest_thrust_std))):
            part = self.parts.get(name)
            if part is None or (name == "load" and self._part_load is None):
                continue
            if (self.rest_dropped if name == "thrust" else self.rest_load_dropped):
                continue                      # a dropped target stays dropped
            blk = part.block
            rho_p = math.hypot(se_w, extra)
            # (the Kalman weight P / (P + SE^2), ~0.99 here, was measured and dropped: the
            # window's 1.5 % noise then goes into the gain, nominal plant +4.6 % thrust)
            w = min(1.0, res / rho_p) if res > 0 else float(self.s.max_sample_weight)
            g_now = float(blk.theta[0])
            if name == "load" and self._load_pre is None:
                self._load_pre = (g_now, float(blk.P[0, 0]))
            blk.P[0, 0] = max(blk.trace_min, (1.0 - w) * float(blk.P[0, 0]))
            blk.tr = float(blk.P[0, 0])
            if name == "load":
                self.rest_weight = w
            self._rest_target[name] = g_now + w * (g - g_now)

    def _thrust_step(self, x: np.ndarray, y: np.ndarray) -> bool:
        th = self._part_thrust
        t_nom = self._thrust_nominal(x)
        psi_t = t_nom * self._inv_t_scale
        y_n = float(y[0]) * self._inv_t_scale
        g0 = float(th.block.theta[0])
        if th.step(psi_t, y_n - g0 * psi_t, y_n - psi_t):
            self.delta_thrust = (float(th.block.theta[0]) - g0) * t_nom
            return True
        return False

    def observe(self, x: np.ndarray, y: np.ndarray, u_applied: np.ndarray,
                thrust: bool = True) -> None:
        """One period's data: measured state x(t) = [Q, n, lambda], output y(t) = [T, lambda]
        and the input applied over the last period u(t-1). Uses the pair (x(t-1), u(t-1)) ->
        x(t) for the network and the load gain, y(t) vs x(t) for the thrust gain (unless
        ``thrust`` is False: :meth:`observe_thrust` did it).

        On the controller's step path: floats and preallocated buffers (no per-sample
        arrays), one product for the offline predictions of all adapted rows."""
        if self._pending is not None:       # a deferred sample comes first
            self.learn()
        prev = self._prev
        n1 = float(x[1])
        self._prev = (n1, float(x[2]))
        self.counts["samples"] += 1
        changed = False
        dx = self.delta_x
        dx.fill(0.0)
        pulled: tuple[str, ...] = ()
        if thrust:
            self.delta_thrust = 0.0
            if (self._rest_target or self._rest_first or self._rest_cand is not None
                    or self._win is not None):
                pulled = self._rest_step(x, y)
                changed = bool(pulled)
            if self._part_thrust is not None and "thrust" not in pulled:
                changed = self._thrust_step(x, y) or changed
        if prev is None:
            self.frozen_reason = "no previous sample"
            if changed:
                self._apply(engine=False)
            return
        n0, l0 = prev
        eng_rows: list[int] = []
        self.frozen_reason = ""
        if self._rows:
            (s0, o0), (s1, o1), (s2, o2), (s3, o3) = self._in_lin
            z0, z1 = float(u_applied[0]) * s0 + o0, float(u_applied[1]) * s1 + o1
            z2, z3 = n0 * s2 + o2, l0 * s3 + o3
            if max(abs(z0), abs(z1), abs(z2), abs(z3)) > self._zlim:
                self.frozen_reason = "outside the training range"
                for _, name in self._eng:
                    self.parts[name].last = "frozen: outside the training range"
            else:
                psi, z, d, r2 = self._psi, self._z, self._d, self._r2
                z[0], z[1], z[2], z[3] = z0, z1, z2, z3
                J = d.shape[0]
                np.subtract(z, self._centres, out=d)
                np.einsum("ij,ij->i", d, d, out=r2)
                r2 *= self._nis2
                np.exp(r2, out=psi[:J])
                off = (self._rows0_eng @ psi).tolist()   # offline predictions (normalised)
                for i, (r, name, part, term, oi, olo) in enumerate(self._rows):
                    target = (float(x[r]) - olo) / oi - 1.0
                    p_off = off[i]
                    blk = part.block
                    if term == "gain":                  # theta = [a, b]: a p_off + b
                        a, b = blk.theta.tolist()
                        ps = self._gain_psi[name]
                        ps[0] = p_off
                        pred = a * p_off + b
                    elif term == "local":               # the Gaussians' weights only
                        ps = psi[:J]
                        fixed = float(psi[J:] @ self._rows0[r, J:])
                        pred = float(ps @ blk.theta) + fixed
                    else:
                        ps = psi
                        pred = float(psi @ blk.theta)
                    if part.step(ps, target - pred, target - p_off):
                        if term == "gain":
                            a, b = blk.theta.tolist()
                            new = a * p_off + b
                        elif term == "local":
                            new = float(ps @ blk.theta) + fixed
                        else:
                            new = float(psi @ blk.theta)
                        dx[r] = oi * (new - pred)
                        eng_rows.append(r)
        sh = self.shaft
        if sh is not None:
            ld = self._part_load
            if ld is not None and "load" in self._rest_target:   # the rest start moves it
                # the shaft equation checks the target (as the force meter the thrust
                # gain's): its a-priori error against the target through the dead zone
                q_scale = self._q_scale
                load = ShaftRow.load_torque(sh, n0) / q_scale        # nominal load
                e = ((float(x[0]) - (n1 - n0) / sh._k) / q_scale
                     - self._rest_target["load"] * load)
                ld.e_filt += ld.alpha_dz * (e - ld.e_filt)
                if not abs(ld.e_filt) <= ld.zone:                   # NaN too
                    # the rest point was none: its moves undone (gain and P back to where
                    # the rest start found them); the gain learns as usual from there
                    del self._rest_target["load"]
                    self.rest_load_dropped = True
                    ld.last = "rest start dropped: shaft equation disagrees"
                    g_pre, p_pre = self._load_pre
                    dg = g_pre - float(ld.block.theta[0])
                    ld.block.theta[0] = g_pre
                    ld.block.P[0, 0] = p_pre
                    ld.block.tr = p_pre
                    ld.e_filt = 0.0
                    changed = True
                    dx[1] = sh._k * (dx[0] - dg * load * q_scale)
                else:
                    dx[1] += sh._k * dx[0]
            elif ld is not None:
                q_scale = self._q_scale
                load = ShaftRow.load_torque(sh, n0) / q_scale        # nominal load
                target = (float(x[0]) - (n1 - n0) / sh._k) / q_scale
                g = float(ld.block.theta[0])
                if ld.step(load, target - g * load, target - load):
                    changed = True
                dg = float(ld.block.theta[0]) - g
                dx[1] = sh._k * (dx[0] - dg * load * q_scale)
            else:
                dx[1] = sh._k * dx[0]
        if changed or eng_rows:
            self._apply(engine=bool(eng_rows), rows=tuple(eng_rows))

    def _thrust_nominal(self, x: np.ndarray) -> float:
        """The offline output map's thrust at x [N] (without its gradient when it can)."""
        if self._fan_thrust is not None:
            return float(self._fan_thrust(self._fan_ratio * float(x[1])))
        return float(self.output.inner.output_and_grad(x)[0][0])

    # ------------------------------------------------------------------ reporting
    @property
    def active(self) -> bool:
        """True if any part differs from the offline model now."""
        return any(p.block.change_norm > 0.0 for p in self.parts.values())

    def diagnostics(self) -> dict[str, Any]:
        """Flat values for ``/diagnostics`` (strict JSON friendly: None for NaN)."""
        def f(v: float) -> float | None:
            return float(v) if math.isfinite(v) else None

        out: dict[str, Any] = {"adapt_frozen": bool(self.frozen_reason),
                               "adapt_frozen_reason": self.frozen_reason,
                               "adapt_samples": self.counts["samples"],
                               "adapt_frozen_periods": self.counts["frozen"]}
        for name, p in self.parts.items():
            out[f"adapt_{name}_state"] = p.last
            out[f"adapt_{name}_change"] = p.block.change_norm
            out[f"adapt_{name}_cov_trace"] = p.block.trace
            out[f"adapt_{name}_err_adapted"] = f(p.err_adapted)
            out[f"adapt_{name}_err_offline"] = f(p.err_offline)
            out[f"adapt_{name}_updates"] = p.block.updates
            out[f"adapt_{name}_fallbacks"] = p.fallbacks
            out[f"adapt_{name}_cov_resets"] = p.cov_resets
        if self._rest_on:
            out["adapt_rest_ratio"] = f(self.rest_ratio)
            out["adapt_rest_weight"] = self.rest_weight
            out["adapt_rest_dropped"] = self.rest_dropped
            out["adapt_rest_load_dropped"] = self.rest_load_dropped
            out["adapt_rest_rejected"] = self.rest_rejected
            out["adapt_rest_residual"] = f(self.rest_residual)
            out["adapt_rest_se"] = f(self.rest_se)
            out["adapt_rest_samples"] = self.rest_samples
            out["adapt_rest_window_ratio"] = f(self.rest_window_ratio)
            out["adapt_rest_window_se"] = f(self.rest_window_se)
            out["adapt_rest_window_open"] = self._win is not None
        if "thrust" in self.parts:
            out["adapt_thrust_gain"] = self.output.gain
        if "load" in self.parts and self.shaft is not None:
            out["adapt_load_gain"] = self.shaft.gain
        return out
