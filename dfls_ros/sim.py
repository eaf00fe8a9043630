"""``dfls-sim``: the offline closed loop (no ROS): plant + sensor noise + controller + profile.

Entry points: :func:`run_closed_loop` (returns a :class:`SimResult` with the time series and
the metrics of :mod:`dfls_ros.metrics`), :func:`plot_result`, :func:`main` (the CLI)::

    dfls-sim --profile takeoff_preparation --controller ampc --seed 0 --json out.json \\
             [--duration S] [--plant-params FILE] [--plot out.png]

One period k (dt = 0.1 s, the network's sampling interval):

1. the sensors read the plant: engine torque and speed exact (torque and speed unit), thrust
   and lambda with Gaussian noise N(0, 0.005) on the normalised [-1, 1] scale of the network
   signals (paper section 4.3): sigma = 0.005 x half the scaling range of ``mpc.scale_y``,
   i.e. 0.375 kgf on 0-150 kgf and 0.00145 on lambda 0.68-1.26;
2. the controller gets that measurement and the reference preview for j = 1 .. N2;
3. the plant runs dt with the command held (zero-order hold).

The plant starts at the equilibrium whose thrust and lambda equal the profile's values at t = 0
(trimmed on the simulated plant), and the controller starts from that input. Profile
disturbances: ``thrust_output`` adds a force to the true thrust (what the force meter and the
metrics see), ``plant_param`` swaps in a plant with that parameter changed, state carried over.
``--plant-params`` changes the simulated plant only: the controller keeps its trained model and
its nominal fan/plant parameters (a model-mismatch test). It takes an override file or a
scenario (a file, or a name of ``config/scenarios``: drift and faults, possibly scheduled during
the run, :mod:`dfls_ros.plant.drift`). The scenario clock is the profile's (t = 0 at its start).
With sensor errors (force meter, lambda sensor) the controller gets the erroneous reading and
the metrics stay on the true output; ``metrics["measured_view"]`` then holds the errors of the
noise-free reading against the reference (what the controller tracks).
The loop tells the controller its torque / speed readings' noise (exact, or ``extra_noise``):
the adaptive AMPC's rest start weighs its first samples by it unless ``config/ampc.yaml``
gives ``adaptation.rest_noise`` explicitly (the ROS graph's controller, told nothing, uses
``adaptation.noise``: the engine_sim's 0.2 N.m / 0.5 rad/s).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from dfls_ros.cli_args import seed as seed_arg
from dfls_ros.metrics import tracking_metrics
from dfls_ros.plots import pyplot, save_figure
from dfls_ros.profiles import Profile, check_duration, load_profile
from dfls_ros.units import KGF

__all__ = ["SimResult", "main", "plot_result", "run_closed_loop"]

NOISE_SIGMA_NORMALISED = 0.005


@dataclass
class SimResult:
    """Time series of one closed-loop run (SI units) and its metrics."""

    profile: str
    controller: str
    seed: int
    t: np.ndarray
    reference: np.ndarray
    """(N, 2) [thrust N, lambda] at t."""
    output: np.ndarray
    """(N, 2) true [thrust N, lambda] at t."""
    measured: np.ndarray
    """(N, 2) noisy [thrust N, lambda] given to the controller at t."""
    inputs: np.ndarray
    """(N, 2) [TPS %, fuel kg/s] applied from t to t + dt."""
    engine: np.ndarray
    """(N, 2) [engine speed rad/s, engine torque N.m] at t."""
    step_s: np.ndarray
    """Controller wall-clock time per step [s]."""
    step_cpu_s: np.ndarray
    """Controller thread CPU time per step [s] (NaN if the controller does not report it)."""
    fallback: np.ndarray
    metrics: dict[str, Any] = field(default_factory=dict)
    stats: dict[str, Any] = field(default_factory=dict)


def _load_overrides(plant_params: str | Path | dict | None) -> dict | None:
    if plant_params is None or isinstance(plant_params, dict):
        return plant_params
    from dfls_ros.plant import load_plant_params
    from dfls_ros.plant.drift import resolve_scenario

    path = resolve_scenario(plant_params)
    load_plant_params(overrides=path)  # validated here, so that errors name the file
    data = yaml.safe_load(path.read_text()) or {}
    if not isinstance(data, dict):
        raise ValueError(f"{plant_params}: plant parameter overrides must be a mapping")
    return data


def _with_param(overrides: dict | None, dotted: str, value: float) -> dict:
    group, _, key = dotted.partition(".")
    if not key:
        raise ValueError(f"plant_param disturbance name must be 'group.key', got {dotted!r}")
    out = {g: dict(v) if isinstance(v, dict) else v for g, v in (overrides or {}).items()}
    out.setdefault(group, {})[key] = value
    return out


def run_closed_loop(
    profile: str | Path | Profile,
    controller: str = "ampc",
    seed: int = 0,
    duration: float | None = None,
    plant_params: str | Path | dict | None = None,
    ampc_config: Any = None,
    engine_model: Any = None,
    noise: bool = True,
    controller_obj: Any = None,
    extra_noise: dict[str, float] | None = None,
    plant_factory: Callable[[dict | None], Any] | None = None,
    fan: Any = None,
) -> SimResult:
    """Run one closed loop and compute its metrics.

    Parameters
    ----------
    profile : name in ``config/profiles``, a YAML path, or a :class:`Profile`
    controller : a name of :data:`dfls_ros.control.baselines.CONTROLLERS`
    seed : seed of the measurement noise
    duration : [s], default the profile's
    plant_params : overrides of the *simulated* plant (dict or YAML file)
    ampc_config : :class:`AMPCConfig` or dict (default ``config/ampc.yaml``)
    engine_model : an already loaded RBF model (avoids reloading in loops)
    noise : False for noise-free runs
    controller_obj : an already built controller (its ``reset`` is called), overrides the name
    extra_noise : optional sensor noise std on the channels the issue leaves exact,
        ``{"engine_speed": rad/s, "engine_torque": N.m}`` (as the ROS engine_sim adds)
    plant_factory : builds the simulated plant from its overrides (default
        ``DFLSPlant(load_plant_params(overrides=...))``); it may return a kept plant, since
        the run resets it (``dfls-sweep`` workers keep theirs between runs)
    fan : the controller's already built nominal ``DuctedFan`` (avoids rebuilding its maps)
    """
    from dfls_ros.control.ampc import AMPCConfig, load_ampc_config
    from dfls_ros.control.baselines import make_controller, steady_state_inputs
    from dfls_ros.plant import DFLSPlant, load_plant_params

    prof = profile if isinstance(profile, Profile) else load_profile(profile)
    cfg = ampc_config if ampc_config is not None else load_ampc_config()
    if not isinstance(cfg, AMPCConfig):
        cfg = AMPCConfig.from_dict(cfg)
    dt = cfg.mpc.dt
    T_end = check_duration(duration if duration is not None else prof.duration_s)
    n_steps = int(round(T_end / dt))
    overrides = _load_overrides(plant_params)
    if plant_factory is None:
        def plant_factory(ov: dict | None) -> Any:
            return DFLSPlant(load_plant_params(overrides=ov))
    plant = plant_factory(overrides)
    plant.t = 0.0  # a kept plant (dfls-sweep): the trim below sees the scenario's start
    thrust0, lam0 = prof.value(0.0)
    u0 = steady_state_inputs(plant, thrust0, lam0)
    out = plant.reset(tuple(u0))
    x0 = np.array([out.engine_torque, out.engine_speed, out.lambda_])
    if controller_obj is not None:
        ctl = controller_obj
    else:
        ctl = make_controller(controller, cfg, x0=x0, u0=u0, engine_model=engine_model,
                              fan=fan)
    ctl.reset(u0)
    sy = np.asarray(cfg.mpc.scale_y, dtype=float)
    sigma = NOISE_SIGMA_NORMALISED * 0.5 * (sy[:, 1] - sy[:, 0]) if noise else np.zeros(2)
    rng = np.random.default_rng(seed)
    nrng = np.random.default_rng([seed, 7])  # extra channels: own stream, same seed
    if extra_noise and set(extra_noise) - {"engine_speed", "engine_torque"}:
        raise ValueError(f"extra_noise channels must be engine_speed / engine_torque, got "
                         f"{sorted(extra_noise)}")
    tell = getattr(ctl, "set_reading_noise", None)
    if tell is not None:  # this bench's torque / speed readings: exact unless extra_noise
        tell(float((extra_noise or {}).get("engine_torque", 0.0)),
             float((extra_noise or {}).get("engine_speed", 0.0)))
    n2 = cfg.mpc.n2
    needs_state = getattr(ctl, "needs_plant_state", False)
    params_active: dict[str, float] = {}
    drifting = getattr(plant, "drift", None) is not None
    sensor_error = drifting and plant.drift.has_sensor_error

    t = np.arange(n_steps) * dt
    ref = prof.values(t)
    y = np.full((n_steps, 2), np.nan)
    ym = np.full((n_steps, 2), np.nan)
    yr = np.full((n_steps, 2), np.nan)  # noise-free sensor readings (with sensor errors)
    u = np.full((n_steps, 2), np.nan)
    eng = np.full((n_steps, 2), np.nan)
    step_s = np.full(n_steps, np.nan)
    step_cpu = np.full(n_steps, np.nan)
    fb = np.zeros(n_steps, dtype=bool)
    for k in range(n_steps):
        tk = t[k]
        # parameter-schedule disturbances: rebuild the plant, keep its state
        for d in prof.disturbances:
            if d.kind == "plant_param" and d.t_s <= tk and params_active.get(d.name) != d.value:
                overrides = _with_param(overrides, d.name, d.value)
                snap = plant.get_state()
                plant = plant_factory(overrides)
                plant.set_state(snap)
                out = plant.output()
                params_active[d.name] = d.value
        d_thrust = prof.disturbance_value("thrust_output", tk) or 0.0
        true_y = np.array([out.thrust + d_thrust, out.lambda_])
        if drifting:  # the sensors' view of the truth (force meter, lambda sensor errors)
            read_y = np.array(plant.measure(float(true_y[0]), float(true_y[1])))
            yr[k] = read_y
            noisy = read_y + sigma * rng.standard_normal(2)
        else:
            noisy = true_y + sigma * rng.standard_normal(2)
        meas = {"engine_torque": out.engine_torque, "engine_speed": out.engine_speed,
                "lambda_": noisy[1], "thrust": noisy[0]}
        if extra_noise:
            for ch, sd in extra_noise.items():
                meas[ch] += float(sd) * nrng.standard_normal()
        if needs_state:
            ctl.observe(plant.get_state())
        cmd = ctl.step(meas, prof.preview(tk, n2, dt))
        y[k], ym[k] = true_y, noisy
        eng[k] = (out.engine_speed, out.engine_torque)
        u[k] = (cmd.tps, cmd.fuel)
        step_s[k] = cmd.compute_s
        step_cpu[k] = getattr(cmd, "compute_cpu_s", np.nan)
        fb[k] = cmd.fallback
        try:
            out = plant.step((cmd.tps, cmd.fuel), dt)
        except ValueError:  # a non-finite command: cannot happen with our controllers
            break  # the rest stays NaN: the metrics report it as diverged
    stats = dict(getattr(ctl, "stats", {}))
    metrics = tracking_metrics(t, ref, y, u, step_s=step_s, fallbacks=int(fb.sum()))
    from dfls_ros.metrics import percentiles_ms

    metrics["step_cpu_ms"] = percentiles_ms(step_cpu)
    if sensor_error:  # item 3 of issue 12: what the controller tracks, against the reference
        seen = tracking_metrics(t, ref, yr, u)
        metrics["measured_view"] = {k: seen[k] for k in (
            "thrust_rel_err_pct", "afr_rel_err_pct", "thrust_rmse_kgf", "afr_rmse") if k in seen}
    metrics.update(profile=prof.name, controller=controller, seed=int(seed),
                   duration_s=T_end, controller_stats=stats)
    return SimResult(prof.name, controller, int(seed), t, ref, y, ym, u, eng, step_s, step_cpu,
                     fb, metrics, stats)


def plot_result(results: SimResult | list[SimResult], path: str | Path,
                title: str | None = None) -> Path:
    """Figure like the paper's figs. 23-26: thrust, lambda, inputs, engine speed and torque."""
    plt = pyplot()

    from dfls_ros.units import RPM_PER_RAD_S

    rs = results if isinstance(results, list) else [results]
    fig, ax = plt.subplots(3, 2, figsize=(11, 9), sharex=True)
    ax2 = ax[2, 0].twinx()
    ax3 = ax[2, 1].twinx()
    r0 = rs[0]
    ax[0, 0].plot(r0.t, r0.reference[:, 0] / KGF, "k--", lw=1.2, label="reference")
    ax[1, 0].plot(r0.t, r0.reference[:, 1], "k--", lw=1.2, label="reference")
    for r in rs:
        lab = f"{r.controller} (seed {r.seed})" if len(rs) > 1 else r.controller
        ax[0, 0].plot(r.t, r.output[:, 0] / KGF, lw=1, label=lab)
        ax[1, 0].plot(r.t, r.output[:, 1], lw=1, label=lab)
        with np.errstate(invalid="ignore", divide="ignore"):
            ax[0, 1].plot(r.t, 100 * (r.output[:, 0] - r.reference[:, 0]) / r.reference[:, 0],
                          lw=0.8)
            ax[1, 1].plot(r.t, 100 * (r.output[:, 1] - r.reference[:, 1]) / r.reference[:, 1],
                          lw=0.8)
        ax[2, 0].plot(r.t, r.inputs[:, 0], lw=1, label=f"TPS {lab}")
        ax2.plot(r.t, r.inputs[:, 1] * 1e3, lw=1, ls=":")
        ax[2, 1].plot(r.t, r.engine[:, 0] * RPM_PER_RAD_S, lw=1)
        ax3.plot(r.t, r.engine[:, 1], lw=1, ls=":")
    for a in (ax[0, 1], ax[1, 1]):
        a.axhline(0, color="k", lw=0.5)
        a.axvspan(0, 2.0, color="0.9")
    ax[0, 0].set_ylabel("thrust [kgf]")
    ax[0, 1].set_ylabel("thrust rel. error [%]")
    ax[1, 0].set_ylabel("lambda [-]")
    ax[1, 1].set_ylabel("AFR rel. error [%]")
    ax[2, 0].set_ylabel("TPS [%] (solid)")
    ax2.set_ylabel("fuel [g/s] (dotted)")
    ax[2, 1].set_ylabel("engine speed [rpm] (solid)")
    ax3.set_ylabel("engine torque [N.m] (dotted)")
    for a in ax[2]:
        a.set_xlabel("time [s]")
    ax[0, 0].legend(fontsize=7)
    fig.suptitle(title or f"{r0.profile}: {', '.join(sorted({r.controller for r in rs}))}")
    fig.tight_layout()
    return save_figure(fig, path)


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def main(argv: list[str] | None = None) -> int:
    """CLI entry point (``dfls-sim``)."""
    from dfls_ros.control.baselines import CONTROLLERS

    ap = argparse.ArgumentParser(prog="dfls-sim", description=__doc__.split("\n\n")[0])
    ap.add_argument("--profile", default="takeoff_preparation",
                    help="profile name in config/profiles or a YAML file")
    ap.add_argument("--controller", default="ampc", choices=sorted(CONTROLLERS))
    ap.add_argument("--seed", type=seed_arg, default=0, help="measurement-noise seed")
    ap.add_argument("--duration", type=float, default=None, help="[s], default the profile's")
    ap.add_argument("--json", default=None, help="write the metrics JSON here ('-' = stdout)")
    ap.add_argument("--plant-params", default=None,
                    help="YAML of plant parameter overrides or a scenario (file, or a name of "
                         "config/scenarios) of the simulated plant only")
    ap.add_argument("--list-scenarios", action="store_true",
                    help="list the scenarios of config/scenarios with their descriptions")
    ap.add_argument("--ampc-config", default=None, help="AMPC settings (default config/ampc.yaml)")
    ap.add_argument("--plot", default=None, help="write a figure (PNG) here")
    ap.add_argument("--no-noise", action="store_true", help="noise-free measurements")
    ap.add_argument("--noise-speed", type=float, default=0.0,
                    help="extra sensor noise std on the engine speed [rad/s] (default 0)")
    ap.add_argument("--noise-torque", type=float, default=0.0,
                    help="extra sensor noise std on the engine torque [N.m] (default 0)")
    a = ap.parse_args(argv)
    if a.list_scenarios:
        from dfls_ros.plant.drift import list_scenarios, resolve_scenario, scenario_description

        for name in list_scenarios():
            print(f"{name:28s} {scenario_description(resolve_scenario(name))}")
        return 0
    from dfls_ros.control.ampc import load_ampc_config

    try:
        cfg = load_ampc_config(a.ampc_config)
        extra = {k: v for k, v in (("engine_speed", a.noise_speed),
                                   ("engine_torque", a.noise_torque)) if v > 0}
        res = run_closed_loop(a.profile, a.controller, a.seed, a.duration, a.plant_params,
                              cfg, noise=not a.no_noise, extra_noise=extra or None)
    except (FileNotFoundError, ValueError) as exc:
        print(f"dfls-sim: error: {exc}", file=sys.stderr)
        return 2
    from dfls_ros.metrics import dumps_strict

    text = dumps_strict(res.metrics)  # strict JSON: null, never NaN
    if a.json in (None, "-"):
        print(text)
    else:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(text + "\n")
        m = res.metrics
        print(f"{res.profile} / {res.controller} / seed {res.seed}: thrust err "
              f"{m['thrust_rel_err_pct']['min']:+.2f} .. {m['thrust_rel_err_pct']['max']:+.2f} %,"
              f" AFR err {m['afr_rel_err_pct']['min']:+.2f} .. "
              f"{m['afr_rel_err_pct']['max']:+.2f} %, step p99 {m['step_ms']['p99']:.3f} ms,"
              f" diverged {m['diverged']} -> {a.json}")
    if a.plot:
        plot_result(res, a.plot)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
