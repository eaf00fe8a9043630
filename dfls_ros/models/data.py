"""Training, validation and test data for the engine networks (paper section 3.4, Fig. 4).

* Excitation: multi-level random steps (APRBS) in TPS [5, 90] % and fuel injection
  [0.0011, 0.0055] kg/s with random hold times, applied to the plant and sampled every 0.1 s.
  Mode ``'independent'``: TPS and fuel are independent APRBS. Mode ``'lambda_band'`` (default):
  each hold draws a TPS level and a target lambda in ``lambda_band``, and the fuel level is the
  one giving that lambda at steady state (from ``plant.steady_state``), so the data cover the
  engine's usable envelope instead of mostly far-lean / far-rich corners; a fraction ``p_free``
  of the fuel levels is still drawn uniformly over the full fuel range. Level pairs whose steady
  state is a stalled engine are re-drawn (see :func:`excitation`). Mode ``'ramps'`` (the
  controller's model, :func:`excite_ramps`): rate-limited ramps between random equilibria of a
  TPS band and a lambda band, each then held, with a random multiplicative dither on both
  inputs: the operating region of a control task (idle to hover) the way a closed loop moves
  through it, accelerating and decelerating.
* Noise: at a given SNR (the paper's definition, below) or, with ``noise_std``, a fixed standard
  deviation on the normalised scale. ``noise_on='measured'``: sensor noise on the logged
  engine signals (torque, speed, lambda) before the pairs are formed, so that n(t+1), lambda(t+1)
  of one pair and n, lambda of the next carry the same reading, as in a bench log; TPS and fuel
  are commands, known exactly.
* Samples: h(t) = [TPS(t), m_fi(t), n(t), lambda(t)], p(t) = [Q_eng(t+1), n(t+1), lambda(t+1)],
  where TPS(t), m_fi(t) are the inputs applied (after clamping) over [t, t+0.1 s] and n, lambda,
  Q_eng the plant outputs at t and t+0.1 s.
* Split: one trajectory of ``n_samples`` = 1000 pairs, the first 950 for training and the last
  50 (contiguous, noise-free) for validation, as in the paper; plus an independent test set of
  ``n_test_traj`` fresh trajectories (different seed), each with ``test_warmup`` leading samples
  that only initialise the Elman context and are excluded from every metric.
* Normalisation: all signals to [-1, 1] by min-max bounds of the noise-free 1000-sample data
  (inputs: the actuator limits for TPS and m_fi).
* SNR noise: Gaussian white noise on the normalised training samples at a given SNR. Definition:
  for each noisy channel k, with z_k the 950 normalised noise-free training values,
  P_k = mean(z_k^2) (signal power of the normalised signal, as MATLAB ``awgn(x, snr,
  'measured')``) and the noise is N(0, sigma_k^2), sigma_k^2 = P_k / 10^(SNR_dB/10), iid per
  sample. ``noise_on`` = 'outputs' (default: the targets p; the inputs h stay clean),
  'inputs', 'both' or 'measured' (above). SNR = inf means no noise. With ``noise_std`` set,
  sigma_k = noise_std on every noisy channel instead (physical: noise_std x half the channel's
  scaling range).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any, Protocol

import numpy as np

from dfls_ros.models.scaling import MinMaxScaler

__all__ = [
    "DataConfig",
    "EngineDataset",
    "SyntheticEngine",
    "add_noise",
    "aprbs",
    "generate_dataset",
    "make_pairs",
    "simulate",
]

TPS_LIMITS = (5.0, 90.0)            # %
FUEL_LIMITS = (0.0011, 0.0055)      # kg/s


class PlantLike(Protocol):
    """What the data generator needs from a plant (dfls_ros.plant.DFLSPlant fits)."""

    def reset(self, u: tuple[float, float]) -> Any: ...
    def step(self, u: tuple[float, float], dt: float = 0.1) -> Any: ...
    def steady_state(self, u: tuple[float, float]) -> Any: ...
    def get_state(self) -> np.ndarray: ...
    def set_state(self, snapshot: np.ndarray) -> None: ...


@dataclass
class DataConfig:
    """Excitation, split and noise settings (defaults = the paper's, see module docstring)."""

    seed: int = 0
    test_seed: int | None = None      # default: seed + 1000
    n_samples: int = 1000
    n_train: int = 950
    dt: float = 0.1                   # s
    tps_limits: tuple[float, float] = TPS_LIMITS
    fuel_limits: tuple[float, float] = FUEL_LIMITS
    hold_s: tuple[float, float] = (0.3, 4.0)      # s, uniform random hold time per level
    mode: str = "lambda_band"
    lambda_band: tuple[float, float] = (0.65, 1.35)
    p_free: float = 0.2
    reject_stall: bool = True                     # envelope guard, see excite()
    max_step: tuple[float, float] | None = (15.0, 0.2)   # |dTPS| %, |d lambda target| per hold
    speed_min: float = 150.0                      # rad/s, below it = stalled
    torque_min: float = 0.5                       # N.m, brake torque floor of the envelope
    lambda_accept: tuple[float, float] = (0.55, 1.6)
    max_trials: int = 30
    n_test_traj: int = 4
    test_len: int = 250
    test_warmup: int = 20
    snr_db: float = 5.0
    noise_on: str = "outputs"
    noise_std: float | None = None                # fixed normalised std instead of the SNR
    # mode 'ramps' (see excite_ramps)
    tps_band: tuple[float, float] | None = None   # %, equilibria drawn here (None: tps_limits)
    tps_power: float = 1.0                        # TPS = lo + (hi - lo) U^tps_power
    ramp_rate: float = 8.0                        # %TPS/s, fastest ramp (each: 25-100 % of it)
    dither: tuple[float, float] = (0.2, 0.1)      # relative amplitude on TPS, fuel
    dither_hold_s: tuple[float, float] = (0.1, 0.6)   # s, hold of each dither level
    p_dither: float = 0.7                         # probability a dither level is nonzero

    def resolved_test_seed(self) -> int:
        return self.seed + 1000 if self.test_seed is None else int(self.test_seed)


@dataclass
class EngineDataset:
    """Pairs (physical units), scalers, normalised noisy training data and the test set."""

    config: DataConfig
    h_train: np.ndarray               # (950, 4) clean
    p_train: np.ndarray               # (950, 3) clean
    h_val: np.ndarray                 # (50, 4)
    p_val: np.ndarray                 # (50, 3)
    h_test: list[np.ndarray]          # per trajectory (test_len + warmup, 4)
    p_test: list[np.ndarray]
    in_scaler: MinMaxScaler
    out_scaler: MinMaxScaler
    z_train: np.ndarray               # normalised, noisy as configured
    y_train: np.ndarray
    noise_sigma: dict[str, list[float]] = field(default_factory=dict)

    @property
    def h_test_eval(self) -> np.ndarray:
        w = self.config.test_warmup
        return np.vstack([h[w:] for h in self.h_test])

    @property
    def p_test_eval(self) -> np.ndarray:
        w = self.config.test_warmup
        return np.vstack([p[w:] for p in self.p_test])

    def summary(self) -> dict[str, Any]:
        """Ranges and settings, for the report and the model metadata."""
        allh = np.vstack([self.h_train, self.h_val])
        allp = np.vstack([self.p_train, self.p_val])
        return {
            "config": asdict(self.config),
            "h_min": allh.min(axis=0).tolist(),
            "h_max": allh.max(axis=0).tolist(),
            "p_min": allp.min(axis=0).tolist(),
            "p_max": allp.max(axis=0).tolist(),
            "noise_sigma_normalised": self.noise_sigma,
        }


def aprbs(
    rng: np.random.Generator, n: int, lo: float, hi: float, hold: tuple[int, int]
) -> np.ndarray:
    """Amplitude-modulated pseudo-random step signal: uniform levels, uniform hold lengths.

    ``hold`` = (min, max) samples per level, inclusive.
    """
    out = np.empty(n)
    i = 0
    while i < n:
        k = int(rng.integers(hold[0], hold[1] + 1))
        out[i:i + k] = rng.uniform(lo, hi)
        i += k
    return out


def _hold_samples(cfg: DataConfig) -> tuple[int, int]:
    return (max(1, int(round(cfg.hold_s[0] / cfg.dt))), max(1, int(round(cfg.hold_s[1] / cfg.dt))))


def fuel_for_lambda(plant: PlantLike, tps: float, lam: float, cfg: DataConfig) -> float:
    """Fuel [kg/s] whose steady state at ``tps`` has lambda ~ ``lam`` (fixed point, clamped)."""
    lo, hi = cfg.fuel_limits
    f = 0.5 * (lo + hi)
    for _ in range(4):
        ss = plant.steady_state(u=(tps, f))
        f_new = float(np.clip(f * float(ss.lambda_) / lam, lo, hi))
        if abs(f_new - f) < 1e-7:
            f = f_new
            break
        f = f_new
    return f


def _acceptable(plant: PlantLike, u: tuple[float, float], cfg: DataConfig) -> bool:
    """Steady state of u is in the running envelope (speed, torque, lambda; see excite())."""
    ss = plant.steady_state(u=u)
    lam_lo, lam_hi = cfg.lambda_accept
    return bool(ss.engine_speed >= cfg.speed_min and ss.engine_torque >= cfg.torque_min
                and lam_lo <= ss.lambda_ <= lam_hi)


def excite(
    rng: np.random.Generator, n: int, cfg: DataConfig, plant: PlantLike
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Excite the plant for ``n`` samples; (n, 2) inputs [TPS %, fuel kg/s] and the signals.

    Random levels held for random times. Each hold draws a TPS level uniformly in
    ``tps_limits`` and a fuel level: uniformly in ``fuel_limits`` ('independent' mode, or with
    probability ``p_free`` in 'lambda_band' mode), else the fuel whose steady state has a lambda
    drawn uniformly in ``lambda_band``. With ``max_step`` = (dTPS, dlambda) (default) the TPS
    level moves by a random 30-100 % of dTPS towards a goal level (once reached, a new goal is
    drawn uniformly in the lowest or, alternately, the highest 30 % of ``tps_limits``: staircase
    sweeps over the whole range between low and high throttle), and the
    target lambda is drawn within dlambda of the previous one.

    Envelope guard (``reject_stall``), as on a real test bench: a candidate level pair is
    re-drawn (up to ``max_trials`` times, then the previous level is held) if its steady state
    is stalled (n < ``speed_min``) or has lambda outside ``lambda_accept``, or if the transient
    it causes (simulated from a plant snapshot) leaves the running envelope: brake torque below
    ``torque_min``, lambda outside ``lambda_accept``, or speed below ``speed_min``. Unguarded,
    full-range jumps drive the MVEM through stalls, lambda 0.26 and negative brake torque (the
    fan's inertia motoring the engine after a throttle chop), which are not the operating
    conditions the networks are for and make a percentage error meaningless. A candidate whose
    transient leaves the envelope is approached by halving the step (TPS and target lambda
    halfway from the previous level) while the step is > 2 % TPS, so that the data still reach
    the low-speed region by staircases instead of only covering high throttle.
    """
    if cfg.mode == "ramps":
        return excite_ramps(rng, n, cfg, plant)
    if cfg.mode not in ("independent", "lambda_band"):
        raise ValueError(f"unknown excitation mode {cfg.mode!r}")
    hold = _hold_samples(cfg)
    tps_lo, tps_hi = cfg.tps_limits
    lam_lo, lam_hi = cfg.lambda_band
    u = np.empty((n, 2))
    sig = {k: np.empty(n + 1) for k in ("tps", "fuel", "speed", "lambda", "torque")}

    goal = [float(rng.uniform(tps_lo, tps_hi))]

    def draw(prev: tuple[float, float] | None) -> tuple[float, float, float]:
        if cfg.max_step is None or prev is None:
            tps = float(rng.uniform(tps_lo, tps_hi))
            lam = float(rng.uniform(lam_lo, lam_hi))
        else:
            # goal-directed staircase: steps of up to max_step towards a TPS goal drawn
            # uniformly over the range (new goal when reached), so that 1000 samples sweep the
            # whole envelope several times with bench-like moderate steps
            dt_, dl_ = cfg.max_step
            if abs(goal[0] - prev[0]) < 1.0:   # alternate low / high goals: full sweeps
                band = 0.3 * (tps_hi - tps_lo)
                mid = 0.5 * (tps_lo + tps_hi)
                goal[0] = float(rng.uniform(tps_lo, tps_lo + band) if goal[0] >= mid
                                else rng.uniform(tps_hi - band, tps_hi))
            step = float(rng.uniform(0.3, 1.0)) * dt_
            gap = goal[0] - prev[0]
            tps = float(np.clip(prev[0] + np.sign(gap) * min(step, abs(gap)), tps_lo, tps_hi))
            lam = float(rng.uniform(max(lam_lo, prev[1] - dl_), min(lam_hi, prev[1] + dl_)))
        if cfg.mode == "independent" or rng.uniform() < cfg.p_free:
            fuel = float(rng.uniform(*cfg.fuel_limits))
        else:
            fuel = fuel_for_lambda(plant, tps, lam, cfg)
        return tps, lam, fuel

    def record(i: int, out: Any) -> None:
        sig["speed"][i], sig["lambda"][i], sig["torque"][i] = (
            out.engine_speed, out.lambda_, out.engine_torque)

    def in_envelope(out: Any) -> bool:
        return bool(out.engine_torque >= cfg.torque_min and out.engine_speed >= cfg.speed_min
                    and cfg.lambda_accept[0] <= out.lambda_ <= cfg.lambda_accept[1])

    # first level: steady state only
    for _ in range(cfg.max_trials):
        tps, lam, fuel = draw(None)
        if not cfg.reject_stall or _acceptable(plant, (tps, fuel), cfg):
            break
    record(0, plant.reset(u=(tps, fuel)))
    prev = (tps, lam)
    cur = (tps, fuel)
    i = 0
    first = True
    while i < n:
        k = min(int(rng.integers(hold[0], hold[1] + 1)), n - i)
        chosen: tuple[float, float] | None = None
        outs: list[Any] = []
        target: tuple[float, float] | None = None     # rejected candidate to approach
        for _ in range(1 if first else cfg.max_trials):
            if first:
                tps, lam, fuel = cur[0], prev[1], cur[1]
            elif target is not None:
                # the transient to the candidate left the envelope: try halfway (a staircase)
                tps, lam = 0.5 * (prev[0] + target[0]), 0.5 * (prev[1] + target[1])
                fuel = (fuel_for_lambda(plant, tps, lam, cfg) if cfg.mode == "lambda_band"
                        else 0.5 * (cur[1] + fuel))
                target = (tps, lam) if abs(tps - prev[0]) > 2.0 else None
            else:
                tps, lam, fuel = draw(prev)
            if cfg.reject_stall and not _acceptable(plant, (tps, fuel), cfg):
                target = None
                continue
            snap = plant.get_state() if cfg.reject_stall else None
            outs = [plant.step(u=(tps, fuel), dt=cfg.dt) for _ in range(k)]
            if snap is None or all(in_envelope(o) for o in outs):
                chosen = (tps, fuel)
                break
            plant.set_state(snap)
            if target is None:
                target = (tps, lam)
        first = False
        if chosen is None:   # nothing acceptable: hold the previous level (steady, safe)
            tps, fuel = cur
            lam = prev[1]
            outs = [plant.step(u=cur, dt=cfg.dt) for _ in range(k)]
        prev, cur = (tps, lam), (tps, fuel)
        for j, out in enumerate(outs):
            u[i + j] = (out.throttle, out.fuel_flow)        # applied, after clamping
            record(i + j + 1, out)
        i += k
    sig["tps"][:n], sig["fuel"][:n] = u[:, 0], u[:, 1]
    sig["tps"][n], sig["fuel"][n] = u[-1, 0], u[-1, 1]
    return u, sig


def excite_ramps(
    rng: np.random.Generator, n: int, cfg: DataConfig, plant: PlantLike
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Mode 'ramps': ramps between random equilibria of an operating region, plus a dither.

    Each segment draws an equilibrium: TPS = lo + (hi - lo) U^``tps_power`` in ``tps_band``
    (U uniform) and the fuel of a target lambda drawn uniformly in ``lambda_band``
    (:func:`fuel_for_lambda`; clamped to the fuel limits, so near idle the mixture is as lean as
    the minimum fuel allows). Both inputs ramp linearly to it from the previous equilibrium at a
    random 25-100 % of ``ramp_rate`` (TPS %/s), then hold for a time drawn in ``hold_s``. On top,
    a dither multiplies TPS and fuel by (1 + a) with a uniform in +/-``dither`` (probability
    ``p_dither``, else 0), each level held for a time in ``dither_hold_s``: off-equilibrium
    combinations of throttle, fuel and speed as a closed loop produces while it accelerates.
    No envelope guard (the moves are bench-like: rate-limited, no throttle chops).
    """
    lo, hi = cfg.tps_band if cfg.tps_band is not None else cfg.tps_limits
    lam_lo, lam_hi = cfg.lambda_band
    hold = _hold_samples(cfg)
    dh = (max(1, int(round(cfg.dither_hold_s[0] / cfg.dt))),
          max(1, int(round(cfg.dither_hold_s[1] / cfg.dt))))
    umin = np.array([cfg.tps_limits[0], cfg.fuel_limits[0]])
    umax = np.array([cfg.tps_limits[1], cfg.fuel_limits[1]])
    u = np.empty((n, 2))
    sig = {k: np.empty(n + 1) for k in ("tps", "fuel", "speed", "lambda", "torque")}

    def draw() -> np.ndarray:
        tps = lo + (hi - lo) * float(rng.uniform()) ** cfg.tps_power
        lam = float(rng.uniform(lam_lo, lam_hi))
        return np.array([tps, fuel_for_lambda(plant, tps, lam, cfg)])

    def record(i: int, out: Any) -> None:
        sig["speed"][i], sig["lambda"][i], sig["torque"][i] = (
            out.engine_speed, out.lambda_, out.engine_torque)

    cur = draw()
    record(0, plant.reset(u=(float(cur[0]), float(cur[1]))))
    off = np.zeros(2)
    left = 0
    i = 0
    while i < n:
        new = draw()
        rate = cfg.ramp_rate * cfg.dt * float(rng.uniform(0.25, 1.0))    # % per sample
        k_ramp = max(1, int(math.ceil(abs(new[0] - cur[0]) / rate)))
        k = min(k_ramp + int(rng.integers(hold[0], hold[1] + 1)), n - i)
        base = cur
        for j in range(k):
            base = cur + min(1.0, (j + 1) / k_ramp) * (new - cur)
            if left <= 0:
                off = (rng.uniform(-1.0, 1.0, 2) * np.asarray(cfg.dither)
                       if rng.uniform() < cfg.p_dither else np.zeros(2))
                left = int(rng.integers(dh[0], dh[1] + 1))
            left -= 1
            ui = np.clip(base * (1.0 + off), umin, umax)
            out = plant.step(u=(float(ui[0]), float(ui[1])), dt=cfg.dt)
            u[i] = (out.throttle, out.fuel_flow)
            record(i + 1, out)
            i += 1
        cur = base
    sig["tps"][:n], sig["fuel"][:n] = u[:, 0], u[:, 1]
    sig["tps"][n], sig["fuel"][n] = u[-1, 0], u[-1, 1]
    return u, sig


def excitation(rng: np.random.Generator, n: int, cfg: DataConfig, plant: PlantLike) -> np.ndarray:
    """The (n, 2) input sequence of :func:`excite` (the plant is left at its end state)."""
    return excite(rng, n, cfg, plant)[0]


def simulate(plant: PlantLike, u: np.ndarray, dt: float) -> dict[str, np.ndarray]:
    """Reset at the steady state of u[0], apply u[i] over [t_i, t_i + dt]; signals (n+1,)."""
    n = u.shape[0]
    sig = {k: np.empty(n + 1) for k in ("tps", "fuel", "speed", "lambda", "torque")}
    out = plant.reset(u=(float(u[0, 0]), float(u[0, 1])))
    sig["speed"][0], sig["lambda"][0], sig["torque"][0] = (
        out.engine_speed, out.lambda_, out.engine_torque)
    for i in range(n):
        out = plant.step(u=(float(u[i, 0]), float(u[i, 1])), dt=dt)
        sig["tps"][i], sig["fuel"][i] = out.throttle, out.fuel_flow   # applied, after clamp
        sig["speed"][i + 1], sig["lambda"][i + 1], sig["torque"][i + 1] = (
            out.engine_speed, out.lambda_, out.engine_torque)
    sig["tps"][n], sig["fuel"][n] = sig["tps"][n - 1], sig["fuel"][n - 1]
    return sig


def make_pairs(sig: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """h (n, 4) = [TPS, m_fi, n, lambda](t), p (n, 3) = [Q_eng, n, lambda](t+1)."""
    h = np.column_stack([sig["tps"][:-1], sig["fuel"][:-1], sig["speed"][:-1], sig["lambda"][:-1]])
    p = np.column_stack([sig["torque"][1:], sig["speed"][1:], sig["lambda"][1:]])
    return h, p


def add_noise(
    y: np.ndarray, snr_db: float, rng: np.random.Generator, std: float | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(y + noise, sigma per column) with sigma_k^2 = mean(y_k^2) / 10^(snr_db/10).

    With ``std``: sigma_k = std for every column (``snr_db`` ignored).
    """
    y = np.asarray(y, dtype=float)
    if std is not None:
        sigma = np.full(y.shape[1], float(std))
        return y + rng.standard_normal(y.shape) * sigma[None, :], sigma
    if not math.isfinite(snr_db):
        return y.copy(), np.zeros(y.shape[1])
    sigma = np.sqrt(np.mean(y * y, axis=0) / 10.0 ** (snr_db / 10.0))
    return y + rng.standard_normal(y.shape) * sigma[None, :], sigma


NOISE_ON = ("outputs", "inputs", "both", "measured")
N_SIGNALS = 3   # logged engine signals: Q_eng, n, lambda


def training_noise(
    h: np.ndarray, p: np.ndarray, in_scaler: MinMaxScaler, out_scaler: MinMaxScaler,
    cfg: DataConfig,
) -> tuple[np.ndarray, np.ndarray, dict[str, list[float]]]:
    """Normalised noisy training samples (z, y) and the noise std per channel (normalised).

    ``h``, ``p``: the clean training pairs of one contiguous trajectory (physical units).
    'outputs' / 'inputs' / 'both': iid noise on the normalised targets / inputs (all four
    input channels) at ``snr_db`` (or ``noise_std``). 'measured': noise on the logged engine
    signals Q_eng, n, lambda: one reading per sample time, shared by p(t-1) and h(t) (n,
    lambda), std ``noise_std`` (or the SNR of each normalised output channel) x half the
    output scaling range; TPS and fuel stay exact. RNG: ``default_rng([seed, 5])``.
    """
    if cfg.noise_on not in NOISE_ON:
        raise ValueError(f"noise_on must be one of {'|'.join(NOISE_ON)}, got {cfg.noise_on!r}")
    nrng = np.random.default_rng([cfg.seed, 5])
    sig: dict[str, list[float]] = {}
    if cfg.noise_on == "measured":
        y = out_scaler.transform(p)               # readings at k = 1 .. N
        if cfg.noise_std is not None:
            s = np.full(N_SIGNALS, float(cfg.noise_std))
        elif math.isfinite(cfg.snr_db):
            s = np.sqrt(np.mean(y * y, axis=0) / 10.0 ** (cfg.snr_db / 10.0))
        else:
            s = np.zeros(N_SIGNALS)
        # the reading at k = 0 (n, lambda of h(0); its torque is not used)
        first = out_scaler.transform(np.array([[p[0, 0], h[0, 2], h[0, 3]]]))
        series = np.vstack([first, y])            # row k: p(k-1) and h(k) share it
        series = series + nrng.standard_normal(series.shape) * s[None, :]
        hn = np.array(h, dtype=float, copy=True)
        hn[:, 2:] = out_scaler.inverse(series[:-1])[:, 1:]
        sig["measured"] = s.tolist()
        return in_scaler.transform(hn), series[1:], sig
    z = in_scaler.transform(h)
    y = out_scaler.transform(p)
    if cfg.noise_on in ("outputs", "both"):
        y, s = add_noise(y, cfg.snr_db, nrng, cfg.noise_std)
        sig["outputs"] = s.tolist()
    if cfg.noise_on in ("inputs", "both"):
        z, s = add_noise(z, cfg.snr_db, nrng, cfg.noise_std)
        sig["inputs"] = s.tolist()
    return z, y, sig


def plant_factory(seed: int = 0) -> PlantLike:
    """A fresh :class:`dfls_ros.plant.DFLSPlant` with the default parameters (deterministic)."""
    from dfls_ros.plant import DFLSPlant, load_plant_params

    try:
        return DFLSPlant(load_plant_params(), seed=seed)  # type: ignore[call-arg]
    except TypeError:  # the plant has no random parts and takes no seed
        return DFLSPlant(load_plant_params())


def generate_dataset(
    plant_factory: Callable[[int], PlantLike], cfg: DataConfig | None = None,
    progress: Callable[[str], None] | None = None,
) -> EngineDataset:
    """Simulate the training/validation trajectory and the test trajectories; scale; add noise.

    ``plant_factory(seed)`` returns a fresh plant. Seeds: training trajectory and noise use
    ``cfg.seed``, the test trajectories ``cfg.resolved_test_seed()``.
    """
    cfg = cfg or DataConfig()
    if not 0 < cfg.n_train < cfg.n_samples:
        raise ValueError("need 0 < n_train < n_samples")
    rng = np.random.default_rng(cfg.seed)
    plant = plant_factory(cfg.seed)
    h, p = make_pairs(excite(rng, cfg.n_samples, cfg, plant)[1])
    if progress:
        progress("training trajectory")
    trng = np.random.default_rng(cfg.resolved_test_seed())
    h_test, p_test = [], []
    for k in range(cfg.n_test_traj):
        tplant = plant_factory(cfg.resolved_test_seed() + k)
        th, tp = make_pairs(excite(trng, cfg.test_len + cfg.test_warmup, cfg, tplant)[1])
        h_test.append(th)
        p_test.append(tp)
    if progress:
        progress("test trajectories")
    lo_in = np.array([cfg.tps_limits[0], cfg.fuel_limits[0], h[:, 2].min(), h[:, 3].min()])
    hi_in = np.array([cfg.tps_limits[1], cfg.fuel_limits[1], h[:, 2].max(), h[:, 3].max()])
    in_scaler = MinMaxScaler(lo_in, hi_in)
    out_scaler = MinMaxScaler.fit(p)
    ntr = cfg.n_train
    z, y, sig = training_noise(h[:ntr], p[:ntr], in_scaler, out_scaler, cfg)
    return EngineDataset(
        config=cfg,
        h_train=h[:ntr], p_train=p[:ntr], h_val=h[ntr:], p_val=p[ntr:],
        h_test=h_test, p_test=p_test,
        in_scaler=in_scaler, out_scaler=out_scaler,
        z_train=z, y_train=y, noise_sigma=sig,
    )


# ---------------------------------------------------------------------- synthetic system
@dataclass(frozen=True)
class _SynthOut:
    t: float
    engine_speed: float
    engine_torque: float
    lambda_: float
    throttle: float
    fuel_flow: float
    clamped: bool


class SyntheticEngine:
    """A small nonlinear engine-like system with the plant's interface (for plant-free tests).

    States: crankshaft speed w [rad/s], mixture lambda (first-order lag, tau 0.2 s).
    Air m_as = 0.075 (1 - exp(-TPS/25)) (0.6 + 0.4 w/600) kg/s, lambda_ss = m_as/(14.7 m_f),
    efficiency eta(lambda) = 0.12 + 0.18 exp(-((lambda - 0.9)/0.35)^2), torque
    Q = 43e6 eta m_f / w - (1 + 0.004 w), load 1.5e-4 w^2, inertia 0.5 kg m^2; RK4, 10 substeps.
    """

    def __init__(self, seed: int = 0) -> None:
        self.seed = seed
        self.t = 0.0
        self.x = np.array([600.0, 1.0])
        self.u = (40.0, 0.003)

    @staticmethod
    def _clamp(u: tuple[float, float]) -> tuple[tuple[float, float], bool]:
        tps = float(np.clip(u[0], *TPS_LIMITS))
        f = float(np.clip(u[1], *FUEL_LIMITS))
        return (tps, f), (tps, f) != (float(u[0]), float(u[1]))

    @staticmethod
    def _lam_ss(w: float, u: tuple[float, float]) -> float:
        air = 0.075 * (1.0 - math.exp(-u[0] / 25.0)) * (0.6 + 0.4 * w / 600.0)
        return air / (14.7 * u[1])

    @staticmethod
    def _torque(w: float, lam: float, u: tuple[float, float]) -> float:
        eta = 0.12 + 0.18 * math.exp(-(((lam - 0.9) / 0.35) ** 2))
        return 43e6 * eta * u[1] / w - (1.0 + 0.004 * w)

    def _f(self, x: np.ndarray, u: tuple[float, float]) -> np.ndarray:
        w = max(x[0], 50.0)
        q = self._torque(w, x[1], u)
        return np.array([(q - 1.5e-4 * w * w) / 0.5, (self._lam_ss(w, u) - x[1]) / 0.2])

    def _out(self, clamped: bool = False) -> _SynthOut:
        w, lam = float(self.x[0]), float(self.x[1])
        return _SynthOut(self.t, w, self._torque(max(w, 50.0), lam, self.u), lam,
                         self.u[0], self.u[1], clamped)

    def steady_state(self, u: tuple[float, float]) -> _SynthOut:
        uc, clamped = self._clamp(u)
        saved = (self.x.copy(), self.u, self.t)
        self.u = uc
        x = np.array([600.0, 1.0])
        for _ in range(400):     # explicit Euler, 40 s: time constants are < 3 s
            x = x + 0.1 * self._f(x, uc)
            x[0] = max(x[0], 50.0)
        self.x = x
        out = self._out(clamped)
        self.x, self.u, self.t = saved
        return out

    def get_state(self) -> np.ndarray:
        return np.array([*self.x, self.t, *self.u])

    def set_state(self, snapshot: np.ndarray) -> None:
        snap = np.asarray(snapshot, dtype=float)
        self.x, self.t, self.u = snap[:2].copy(), float(snap[2]), (float(snap[3]), float(snap[4]))

    def reset(self, u: tuple[float, float]) -> _SynthOut:
        ss = self.steady_state(u)
        self.x = np.array([ss.engine_speed, ss.lambda_])
        self.u = self._clamp(u)[0]
        self.t = 0.0
        return self._out()

    def step(self, u: tuple[float, float], dt: float = 0.1) -> _SynthOut:
        self.u, clamped = self._clamp(u)
        n_sub = 10
        hh = dt / n_sub
        x = self.x
        for _ in range(n_sub):
            k1 = self._f(x, self.u)
            k2 = self._f(x + 0.5 * hh * k1, self.u)
            k3 = self._f(x + 0.5 * hh * k2, self.u)
            k4 = self._f(x + hh * k3, self.u)
            x = x + hh / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
            x[0] = max(x[0], 50.0)
        self.x = x
        self.t += dt
        return self._out(clamped)
