"""Online adaptation of the AMPC (issue 12 part 2): scenarios x {none, estimator, adaptation,
both}, side-by-side step timing, a long steady hover; prints JSON.

Usage::

    .venv/bin/python benchmarks/adaptation_bench.py [--seeds 10] [--workers 2]
        [--scenarios all|name,name] [--hover-s 600] [--out FILE] [--figures DIR]
        [--report docs/control_report.md] [--smoke]

Variants (the AMPC of ``config/ampc.yaml`` with): ``none`` = no estimator, no adaptation (the
paper's mode); ``estimator`` = the shipped output-disturbance estimator only (today's AMPC);
``adaptation`` = online adaptation, no estimator; ``both`` = adaptation and estimator (the
adaptive AMPC whose targets the issue sets). Every run is ``dfls_ros.sim.run_closed_loop`` on
the take-off preparation profile (the plant drifts per ``config/scenarios/<name>.yaml``; the
controller keeps its offline model and nominal fan), errors over t >= 2 s on the true plant
output. Steps and ramps during the run (the scenario's schedule): the recovery time after each
breakpoint (last instant outside the band, thrust +/-2 %, AFR +/-1.5 %), and the worst errors
outside the 3 s after each breakpoint. Sensor-bias scenarios (force meter, lambda sensor) are
reported against the true and the measured output and not counted in the targets.

Timing: the adaptive AMPC drives the loop and a non-adaptive AMPC (estimator only) is stepped
with the same measurements and previews in the same loop (its command discarded), so both
step times come from the same run; thread CPU time (``time.thread_time``) and wall time.

Hover: ``--hover-s`` seconds at 80 kgf / lambda 1 with the sensor noise of dfls-sim plus the
ROS engine_sim's torque and speed noise (0.2 N.m, 0.5 rad/s), nominal and thin-air plant:
the weight change and covariance trace of every adapted part over time (bounded or not).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from dfls_ros.control.ampc import AMPCConfig, build_ampc, load_ampc_config  # noqa: E402
from dfls_ros.metrics import dumps_strict, percentiles_ms  # noqa: E402

VARIANTS = ("none", "estimator", "adaptation", "both")
PROFILE = "takeoff_preparation"
T_SKIP = 2.0
BAND = {"thrust": 2.0, "afr": 1.5}            # % (the targets)
RECOVERY_S = 3.0
TODAY_NOMINAL = {"thrust": (-1.44, 1.69), "afr": (-0.45, 0.51)}   # 10 seeds, issue 12
EXTRA_NOISE = {"engine_torque": 0.2, "engine_speed": 0.5}        # the ROS engine_sim's


def variant_config(name: str, base: AMPCConfig | None = None) -> AMPCConfig:
    """The AMPC config of a variant (see the module docstring). The torque / speed readings'
    noise (the adaptation's ``rest_noise``) is not set here: config/ampc.yaml leaves it to
    the bench, and ``run_closed_loop`` tells the controller dfls-sim's (exact; the hover's
    extra noise), as ``dfls-sim --controller ampc-adaptive`` with the shipped file."""
    cfg = base if base is not None else load_ampc_config()
    est = name in ("estimator", "both")
    ad = name in ("adaptation", "both")
    return dataclasses.replace(
        cfg, estimator=dataclasses.replace(cfg.estimator, enabled=est),
        adaptation=dataclasses.replace(cfg.adaptation, enabled=ad))


def scenario_info(name: str | None) -> dict[str, Any]:
    """Breakpoints [s] and whether the scenario has a sensor error."""
    if name is None:
        return {"breakpoints": [], "sensor": False}
    from dfls_ros.plant import load_plant_params
    from dfls_ros.plant.drift import resolve_scenario

    sched = load_plant_params(overrides=resolve_scenario(name)).drift_schedule()
    return {"breakpoints": [t for t in sched.breakpoints() if t >= T_SKIP],
            "sensor": bool(sched.has_sensor_error)}


def _rel(a: np.ndarray, ref: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore", divide="ignore"):
        return 100.0 * (a - ref) / ref


def _minmax(e: np.ndarray) -> list[float | None]:
    e = e[np.isfinite(e)]
    return [float(e.min()), float(e.max())] if e.size else [None, None]


def _recovery(t: np.ndarray, e: np.ndarray, band: float, t0: float, t1: float) -> float:
    """Seconds after t0 until e stays inside +/-band up to t1 (inf if never)."""
    m = (t >= t0) & (t < t1)
    if not np.any(m):
        return 0.0
    out = ~(np.abs(e[m]) <= band)        # NaN counts as outside
    if not np.any(out):
        return 0.0
    last = t[m][np.nonzero(out)[0][-1]]
    return float(last + (t[1] - t[0]) - t0) if last < t1 - 1e-9 else float("inf")


_SHARED: dict[str, Any] = {}


def controller(variant: str) -> Any:
    """A fresh AMPC of the variant (every run its own); the network and the fan model are
    loaded once per process."""
    if not _SHARED:
        from dfls_ros.models.rbf import RBFModel
        from dfls_ros.paths import config_dir
        from dfls_ros.plant import DuctedFan, load_plant_params

        cfg = load_ampc_config()
        _SHARED["engine_model"] = RBFModel.load(config_dir() / cfg.model_file)
        _SHARED["fan"] = DuctedFan(load_plant_params(config_dir() / cfg.plant_file))
    return build_ampc(variant_config(variant), **_SHARED)


def _shared() -> dict[str, Any]:
    controller("none")
    return _SHARED


def run_one(job: tuple[str, str | None, int, float | None]) -> dict[str, Any]:
    """One closed loop: (variant, scenario or None, seed, duration) -> metrics."""
    from dfls_ros.sim import run_closed_loop

    variant, scenario, seed, duration = job
    cfg = variant_config(variant)
    info = scenario_info(scenario)
    t0 = time.perf_counter()
    ctl = controller(variant)
    res = run_closed_loop(PROFILE, "ampc", seed, duration, scenario, cfg, controller_obj=ctl)
    t, y, ref = res.t, res.output, res.reference
    et, ea = _rel(y[:, 0], ref[:, 0]), _rel(y[:, 1], ref[:, 1])
    keep = t >= T_SKIP
    bps = info["breakpoints"]
    excl = np.zeros_like(keep)
    rec: list[dict[str, float]] = []
    for i, b in enumerate(bps):
        nxt = bps[i + 1] if i + 1 < len(bps) else float(t[-1]) + 1.0
        excl |= (t >= b) & (t < b + RECOVERY_S)
        rec.append({"at_s": b,
                    "thrust_s": _recovery(t, et, BAND["thrust"], b, nxt),
                    "afr_s": _recovery(t, ea, BAND["afr"], b, nxt)})
    steady = keep & ~excl
    m = res.metrics
    out: dict[str, Any] = {
        "variant": variant, "scenario": scenario or "nominal", "seed": seed,
        "thrust_pct": _minmax(et[keep]), "afr_pct": _minmax(ea[keep]),
        "thrust_pct_outside_recovery": _minmax(et[steady]),
        "afr_pct_outside_recovery": _minmax(ea[steady]),
        "thrust_rmse_kgf": m.get("thrust_rmse_kgf"), "afr_rmse": m.get("afr_rmse"),
        "diverged": bool(m.get("diverged")), "fallbacks": int(m.get("fallbacks", 0)),
        "constraint_violation_max": m.get("constraint_violation_max"),
        "recovery": rec, "wall_s": time.perf_counter() - t0,
    }
    if "measured_view" in m:
        out["measured_view"] = m["measured_view"]
    if ctl.adaptation is not None:
        d = ctl.adaptation.diagnostics()
        out["adaptation"] = {k: v for k, v in d.items()
                             if k.endswith(("_gain", "_change", "_fallbacks", "_updates",
                                            "_cov_resets", "_rejected", "_dropped"))}
        out["rest_noise"] = ctl.adaptation.reading_noise
        out["rest_noise_source"] = ctl.adaptation.reading_noise_source
    return out


# ------------------------------------------------------------------------------ timing
class _SideBySide:
    """Steps a driving controller and a shadow one on the same inputs (shadow discarded)."""

    def __init__(self, main: Any, shadow: Any) -> None:
        self.main, self.shadow = main, shadow
        self.cpu: dict[str, list[float]] = {"adaptive": [], "non_adaptive": []}
        self.wall: dict[str, list[float]] = {"adaptive": [], "non_adaptive": []}
        self.learn_cpu: list[float] = []   # the adaptive's deferred update, per step (0: none)
        self.k = 0

    @property
    def stats(self) -> dict[str, Any]:
        return self.main.stats

    def reset(self, u0: Any = None) -> None:
        self.main.reset(u0)
        self.shadow.reset(u0)

    def set_reading_noise(self, torque: float | None, speed: float | None) -> None:
        self.main.set_reading_noise(torque, speed)
        self.shadow.set_reading_noise(torque, speed)

    def step(self, meas: Any, preview: Any) -> Any:
        self.k += 1
        order = (("adaptive", self.main), ("non_adaptive", self.shadow))
        if self.k % 2:
            order = order[::-1]          # alternate who goes first (caches)
        cmd = None
        for name, c in order:
            out = c.step(meas, preview)
            self.cpu[name].append(out.compute_cpu_s)
            self.wall[name].append(out.compute_s)
            if c is self.main:
                cmd = out
                # the node's order: command out, then the deferred learning update
                c.learn_cpu_s = 0.0
                c.learn()
                self.learn_cpu.append(c.learn_cpu_s)
        if hasattr(self.shadow, "track_applied_input"):
            self.shadow.track_applied_input(cmd.u)   # the shadow sees what the plant got
        return cmd


def timing(seeds: int, duration: float | None, scenarios: list[str | None]) -> dict[str, Any]:
    from dfls_ros.sim import run_closed_loop

    both, est = variant_config("both"), variant_config("estimator")
    sbs = _SideBySide(build_ampc(both, **_shared()), build_ampc(est, **_shared()))
    for sc in scenarios:
        for seed in range(seeds):
            run_closed_loop(PROFILE, "ampc", seed, duration, sc, both, controller_obj=sbs)
    out: dict[str, Any] = {"runs": seeds * len(scenarios), "steps": len(sbs.cpu["adaptive"]),
                           "scenarios": [s or "nominal" for s in scenarios]}
    for name in sbs.cpu:
        out[name] = {"cpu_ms": percentiles_ms(np.array(sbs.cpu[name])),
                     "wall_ms": percentiles_ms(np.array(sbs.wall[name]))}
    # adaptive: cpu_ms = sample -> command (step()); learn_cpu_ms = the deferred learning
    # update after the command; whole_cpu_ms = both, per step (the whole period's work)
    learn = np.array(sbs.learn_cpu)
    out["adaptive"]["learn_cpu_ms"] = percentiles_ms(learn)
    out["adaptive"]["whole_cpu_ms"] = percentiles_ms(np.array(sbs.cpu["adaptive"]) + learn)
    out["learn_after_command"] = bool(both.adaptation.learn_after_command)
    a, n = out["adaptive"]["cpu_ms"], out["non_adaptive"]["cpu_ms"]
    w = out["adaptive"]["whole_cpu_ms"]
    out["cpu_p99_ms_adaptive"] = a["p99"]
    out["cpu_p99_ms_adaptive_whole"] = w["p99"]
    out["cpu_p50_extra_ms"] = a["p50"] - n["p50"]
    out["cpu_p50_extra_ms_whole"] = w["p50"] - n["p50"]
    out["target_p99_le_1ms_met"] = bool(a["p99"] <= 1.0)
    out["target_p99_le_1ms_met_whole"] = bool(w["p99"] <= 1.0)
    return out


# ------------------------------------------------------------------------------ hover
def hover(duration_s: float, scenarios: list[str | None], seed: int = 0,
          figure: Path | None = None) -> dict[str, Any]:
    """Steady hover with noise: adapted parts' weight change and covariance over time."""
    from dfls_ros.profiles import load_profile
    from dfls_ros.sim import run_closed_loop

    cfg = variant_config("both")   # run_closed_loop tells it the extra noise
    out: dict[str, Any] = {"duration_s": duration_s, "seed": seed,
                           "extra_noise": EXTRA_NOISE, "runs": {}}
    series: dict[str, dict[str, Any]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        prof_path = Path(tmp) / "hover_soak.yaml"
        prof_path.write_text(
            "name: hover_soak\ndescription: steady hover 80 kgf, lambda 1.0\n"
            f"duration_s: {duration_s}\nthrust_kgf:\n  - [0.0, 80.0]\nlambda:\n  - [0.0, 1.0]\n")
        prof = load_profile(prof_path)
    for sc in scenarios:
        ctl = build_ampc(cfg, **_shared())
        rec: list[dict[str, Any]] = []
        orig = ctl.step

        def step(meas: Any, preview: Any, _o: Any = orig, _c: Any = ctl,
                 _r: list = rec) -> Any:
            cmd = _o(meas, preview)
            _r.append(_c.adaptation.diagnostics())
            return cmd

        ctl.step = step  # type: ignore[method-assign]
        res = run_closed_loop(prof, "ampc", seed, None, sc, cfg, controller_obj=ctl,
                              extra_noise=EXTRA_NOISE)
        name = sc or "nominal"
        parts = [p for p in ctl.adaptation.parts]
        t = res.t
        half = t >= duration_s / 2
        et = _rel(res.output[:, 0], res.reference[:, 0])
        r: dict[str, Any] = {"rest_noise": ctl.adaptation.reading_noise,
                             "thrust_pct": _minmax(et[t >= T_SKIP]),
                             "afr_pct": _minmax(_rel(res.output[:, 1], res.reference[:, 1])
                                                [t >= T_SKIP]),
                             "diverged": bool(res.metrics["diverged"]), "parts": {}}
        series[name] = {"t": t}
        for p in parts:
            ch = np.array([d[f"adapt_{p}_change"] for d in rec])
            tr = np.array([d[f"adapt_{p}_cov_trace"] for d in rec])
            up = np.array([d[f"adapt_{p}_updates"] for d in rec])
            blk = ctl.adaptation.parts[p].block
            r["parts"][p] = {
                "change_max": float(ch.max()), "change_end": float(ch[-1]),
                "change_bound": blk.total,
                "trace_max": float(tr.max()), "trace_end": float(tr[-1]),
                "trace_cap": blk.trace_max, "trace_p0": blk.p0 * blk.p,
                "trace_max_second_half": float(tr[half].max()),
                "updates": int(up[-1]), "updates_second_half": int(up[-1] - up[half][0]),
            }
            series[name][p] = (ch, tr / (blk.p0 * blk.p))
        r["bounded"] = bool(all(
            v["trace_max"] <= v["trace_cap"] * (1 + 1e-9)
            and (v["change_bound"] is None or v["change_max"] <= v["change_bound"] + 1e-9)
            for v in r["parts"].values()))
        out["runs"][name] = r
    if figure is not None:
        _hover_figure(series, figure)
        out["figure"] = str(figure.relative_to(ROOT) if figure.is_relative_to(ROOT) else figure)
    return out


def _hover_figure(series: dict[str, dict[str, Any]], path: Path) -> None:
    from dfls_ros.plots import pyplot, save_figure

    plt = pyplot()
    fig, ax = plt.subplots(2, len(series), figsize=(5.5 * len(series), 6), sharex=True,
                           squeeze=False)
    for j, (name, s) in enumerate(series.items()):
        for p, v in s.items():
            if p == "t":
                continue
            ax[0, j].plot(s["t"], v[0], lw=1, label=p)
            ax[1, j].plot(s["t"], v[1], lw=1, label=p)
        ax[0, j].set_title(f"hover 80 kgf, {name}")
        ax[0, j].set_ylabel("weight change (2-norm)")
        ax[1, j].set_ylabel("trace(P) / trace(P0)")
        ax[1, j].set_xlabel("time [s]")
        ax[1, j].set_yscale("log")
        ax[0, j].legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, path, dpi=100)


# ------------------------------------------------------------------------------ summary
def _worst(vals: list[list[float | None]]) -> list[float | None]:
    lo = [v[0] for v in vals if v[0] is not None]
    hi = [v[1] for v in vals if v[1] is not None]
    return [min(lo) if lo else None, max(hi) if hi else None]


def summarise(runs: list[dict[str, Any]], infos: dict[str, dict[str, Any]]) -> dict[str, Any]:
    table: dict[str, dict[str, Any]] = {}
    for r in runs:
        row = table.setdefault(r["scenario"], {}).setdefault(r["variant"], [])
        row.append(r)
    out: dict[str, Any] = {}
    for sc, by_var in table.items():
        info = infos[sc]
        out[sc] = {"sensor_error": info["sensor"], "breakpoints": info["breakpoints"],
                   "variants": {}}
        for var, rs in by_var.items():
            def mean(key: str, _rs: list = rs) -> float | None:
                v = [x[key] for x in _rs if x[key] is not None and math.isfinite(x[key])]
                return float(np.mean(v)) if v else None

            rec_t = [x["thrust_s"] for r_ in rs for x in r_["recovery"]]
            rec_a = [x["afr_s"] for r_ in rs for x in r_["recovery"]]
            s = {"seeds": len(rs), "diverged": sum(r_["diverged"] for r_ in rs),
                 "fallbacks": sum(r_["fallbacks"] for r_ in rs),
                 "thrust_pct": _worst([r_["thrust_pct"] for r_ in rs]),
                 "afr_pct": _worst([r_["afr_pct"] for r_ in rs]),
                 "thrust_pct_outside_recovery": _worst(
                     [r_["thrust_pct_outside_recovery"] for r_ in rs]),
                 "afr_pct_outside_recovery": _worst(
                     [r_["afr_pct_outside_recovery"] for r_ in rs]),
                 "thrust_rmse_kgf": mean("thrust_rmse_kgf"), "afr_rmse": mean("afr_rmse"),
                 "recovery_thrust_s_max": max(rec_t) if rec_t else None,
                 "recovery_afr_s_max": max(rec_a) if rec_a else None,
                 "constraint_violation_max": max(
                     (r_["constraint_violation_max"] or 0.0) for r_ in rs)}
            if info["sensor"]:
                mv = [r_.get("measured_view", {}) for r_ in rs]
                s["measured_thrust_pct"] = _worst(
                    [[m.get("thrust_rel_err_pct", {}).get("min"),
                      m.get("thrust_rel_err_pct", {}).get("max")] for m in mv])
                s["measured_afr_pct"] = _worst(
                    [[m.get("afr_rel_err_pct", {}).get("min"),
                      m.get("afr_rel_err_pct", {}).get("max")] for m in mv])
            if not info["sensor"]:
                th = s["thrust_pct_outside_recovery"]
                af = s["afr_pct_outside_recovery"]
                ok = (s["diverged"] == 0 and None not in th and None not in af
                      and max(abs(th[0]), abs(th[1])) <= BAND["thrust"]
                      and max(abs(af[0]), abs(af[1])) <= BAND["afr"]
                      and s["constraint_violation_max"] <= 1e-9)
                if info["breakpoints"]:
                    ok = ok and (s["recovery_thrust_s_max"] or 0.0) <= RECOVERY_S
                s["target_met"] = bool(ok)
            out[sc]["variants"][var] = s
    return out


def targets(summary: dict[str, Any], variant: str = "both") -> dict[str, Any]:
    counted = {sc: v for sc, v in summary.items()
               if not v["sensor_error"] and sc != "nominal" and variant in v["variants"]}
    missed = sorted(sc for sc, v in counted.items() if not v["variants"][variant]["target_met"])
    out: dict[str, Any] = {"variant": variant, "scenarios_counted": len(counted),
                           "met": len(counted) - len(missed), "missed": missed}
    nom = summary.get("nominal", {}).get("variants", {}).get(variant)
    if nom is not None:
        th, af = nom["thrust_pct"], nom["afr_pct"]

        def within(v: list[float | None], lo: float, hi: float) -> bool:
            # at the resolution (its figures have two decimals)
            return None not in v and round(v[0], 2) >= lo and round(v[1], 2) <= hi

        out["nominal"] = {"thrust_pct": th, "afr_pct": af, "today": TODAY_NOMINAL,
                          "no_worse": bool(within(th, *TODAY_NOMINAL["thrust"])
                                           and within(af, *TODAY_NOMINAL["afr"]))}
        est = summary["nominal"]["variants"].get("estimator")
        if est is not None:   # today's AMPC in the same run, same seeds
            out["nominal"]["estimator_same_run"] = {"thrust_pct": est["thrust_pct"],
                                                    "afr_pct": est["afr_pct"]}
    return out


def markdown(summary: dict[str, Any]) -> str:
    """The report's scenario x variant table."""
    def rng(v: list[float | None]) -> str:
        return "n/a" if None in v else f"{v[0]:+.2f} .. {v[1]:+.2f}"

    def num(v: float | None, f: str) -> str:
        return "n/a" if v is None else format(v, f)

    lines = ["| scenario | variant | diverged | thrust err [%] | AFR err [%] | "
             "thrust RMSE [kgf] | AFR RMSE | recovery thrust [s] | target |",
             "|---|---|---|---|---|---|---|---|---|"]
    for sc in sorted(summary, key=lambda s: (s != "nominal", s)):
        v = summary[sc]
        for var in VARIANTS:
            if var not in v["variants"]:
                continue
            s = v["variants"][var]
            th = s["thrust_pct_outside_recovery"] if v["breakpoints"] else s["thrust_pct"]
            af = s["afr_pct_outside_recovery"] if v["breakpoints"] else s["afr_pct"]
            rec = (num(s["recovery_thrust_s_max"], ".1f") if v["breakpoints"] else "")
            tgt = ("sensor" if v["sensor_error"] else
                   ("met" if s.get("target_met") else "missed"))
            name = sc + (" (true)" if v["sensor_error"] else "")
            lines.append(f"| {name} | {var} | {s['diverged']}/{s['seeds']} | {rng(th)} | "
                         f"{rng(af)} | {num(s['thrust_rmse_kgf'], '.3f')} | "
                         f"{num(s['afr_rmse'], '.4f')} | {rec} | {tgt} |")
            if v["sensor_error"] and "measured_thrust_pct" in s:
                lines.append(f"| {sc} (measured) | {var} | | {rng(s['measured_thrust_pct'])}"
                             f" | {rng(s['measured_afr_pct'])} | | | | |")
    return "\n".join(lines) + "\n"


def _readings(rs: list[dict[str, Any]]) -> str:
    out = []
    for r in rs:
        v = r.get("readings") or {}
        src = r.get("source")
        where = (f" ({src['torque']} / {src['speed']})" if src else "")
        out.append(f"{v.get('torque', float('nan')):g} / {v.get('speed', float('nan')):g}{where}")
    return ", ".join(dict.fromkeys(out)) or "n/a"


BEGIN, END = "<!-- adaptation_bench:begin -->", "<!-- adaptation_bench:end -->"


def write_report(path: Path, doc: dict[str, Any]) -> None:
    """Replace the generated block between the markers of ``path`` (the section's prose
    stays as written)."""
    text = path.read_text()
    if BEGIN not in text or END not in text:
        raise ValueError(f"{path}: markers {BEGIN} / {END} not found")
    t, tim, hov = doc["targets"], doc["timing"], doc["hover"]
    nom = t.get("nominal", {})
    hov_runs = list(hov.get("runs", {}).values())
    parts = [BEGIN, "",
             f"Generated by `benchmarks/adaptation_bench.py --seeds {doc['seeds']}` "
             f"({doc['runs']} closed loops, {doc['wall_s']:.0f} s on {doc['cpus']} shared "
             f"cores); JSON: `{doc.get('out', 'stdout')}`.", "",
             f"**Targets (variant `both`)**: {t['met']} of {t['scenarios_counted']} counted "
             f"scenarios met (thrust +/-2 %, AFR +/-1.5 % on the true output, t >= 2 s, 10 "
             f"seeds, outside the 3 s after a mid-run step; recovery <= 3 s; no divergence); "
             f"missed: {', '.join(t['missed']) or 'none'}.", "",
             f"**Torque / speed readings** told to the adaptation's rest start "
             f"(`rest_noise`, std N.m / rad/s): scenario runs "
             f"{_readings(doc.get('rest_noise', []))}; hover "
             f"{_readings([{'readings': r.get('rest_noise')} for r in hov_runs])}.", "",
             f"**Nominal** (`both`, {doc['seeds']} seeds): thrust "
             f"{nom.get('thrust_pct', [None, None])[0]:+.2f} .. "
             f"{nom.get('thrust_pct', [None, None])[1]:+.2f} %, AFR "
             f"{nom.get('afr_pct', [None, None])[0]:+.2f} .. "
             f"{nom.get('afr_pct', [None, None])[1]:+.2f} % (today: -1.44 .. +1.69 %, "
             f"-0.45 .. +0.51 %): {'no worse' if nom.get('no_worse') else 'WORSE'}"
             f" at the issue's resolution.", "",
             f"**Step time, same run** ({tim['steps']} steps, adaptive drives, non-adaptive "
             f"shadow on the same inputs; thread CPU time; learning update "
             f"{'after the command' if tim.get('learn_after_command') else 'before'}): "
             f"p50 / p99 adaptive sample -> command "
             f"{tim['adaptive']['cpu_ms']['p50']:.3f} / {tim['adaptive']['cpu_ms']['p99']:.3f}"
             f" ms, its learning update {tim['adaptive']['learn_cpu_ms']['p50']:.3f} / "
             f"{tim['adaptive']['learn_cpu_ms']['p99']:.3f} ms, the whole (both, per period) "
             f"{tim['adaptive']['whole_cpu_ms']['p50']:.3f} / "
             f"{tim['adaptive']['whole_cpu_ms']['p99']:.3f} ms; non-adaptive "
             f"{tim['non_adaptive']['cpu_ms']['p50']:.3f} / "
             f"{tim['non_adaptive']['cpu_ms']['p99']:.3f} ms (target p99 <= 1 ms: "
             f"sample -> command {'met' if tim['target_p99_le_1ms_met'] else 'missed'}, "
             f"whole {'met' if tim['target_p99_le_1ms_met_whole'] else 'missed'}).", ""]
    for name, r in hov["runs"].items():
        ps = "; ".join(f"{p} change max {v['change_max']:.3g} (bound {v['change_bound']}), "
                       f"trace max {v['trace_max'] / v['trace_p0']:.3g} x P0, updates "
                       f"{v['updates']} ({v['updates_second_half']} in the 2nd half)"
                       for p, v in r["parts"].items())
        parts.append(f"**Hover {hov['duration_s']:.0f} s, {name}** (noise incl. torque "
                     f"0.2 N.m / speed 0.5 rad/s): thrust {r['thrust_pct'][0]:+.2f} .. "
                     f"{r['thrust_pct'][1]:+.2f} %, bounded: {r['bounded']}; {ps}.")
        parts.append("")
    if "figure" in hov:
        parts += [f"![hover]({Path(hov['figure']).relative_to('docs')})", ""]
    parts += [markdown(doc["summary"]), END]
    a, rest = text.split(BEGIN, 1)
    _, b = rest.split(END, 1)
    path.write_text(a + "\n".join(parts) + b)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--scenarios", default="all", help="all, or names of config/scenarios")
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--duration", type=float, default=None, help="[s], default the profile's")
    ap.add_argument("--hover-s", type=float, default=600.0)
    ap.add_argument("--timing-seeds", type=int, default=3)
    ap.add_argument("--out", default=None, help="also write the JSON here")
    ap.add_argument("--figures", default=None, help="write the hover figure here (a dir)")
    ap.add_argument("--report", default=None, help="rewrite the generated block of this file")
    ap.add_argument("--smoke", action="store_true", help="tiny sizes (the smoke test)")
    a = ap.parse_args(argv)
    from dfls_ros.plant.drift import list_scenarios

    if a.smoke:
        a.seeds, a.workers, a.duration, a.hover_s, a.timing_seeds = 1, 1, 4.0, 6.0, 1
        scenarios: list[str | None] = [None, "step_thin_air"]
    elif a.scenarios == "all":
        scenarios = [None] + list_scenarios()
    else:
        scenarios = [None if s == "nominal" else s for s in a.scenarios.split(",")]
    variants = a.variants.split(",")
    t0 = time.perf_counter()
    doc: dict[str, Any] = {"benchmark": "adaptation", "smoke": a.smoke, "seeds": a.seeds,
                           "profile": PROFILE, "cpus": os.cpu_count(),
                           "python": platform.python_version()}
    infos = {sc or "nominal": scenario_info(sc) for sc in scenarios}
    jobs = [(v, sc, seed, a.duration) for seed in range(a.seeds) for sc in scenarios
            for v in variants]
    try:
        if a.workers > 1:   # the sweep engine's Dask cluster (embedded LocalCluster)
            from dfls_ros.sweep.engine import dask_client

            with dask_client(workers=a.workers) as client:
                runs = client.gather(client.map(run_one, jobs, pure=False))
        else:
            runs = [run_one(j) for j in jobs]
        doc["runs"] = len(runs)
        doc["summary"] = summarise(runs, infos)
        seen = {dumps_strict([r["rest_noise"], r["rest_noise_source"]]) for r in runs
                if "rest_noise" in r}
        doc["rest_noise"] = [dict(zip(("readings", "source"), json.loads(v), strict=True))
                             for v in sorted(seen)]
        doc["targets"] = targets(doc["summary"])
        doc["targets_adaptation_only"] = targets(doc["summary"], "adaptation")
    except Exception as exc:  # noqa: BLE001 - reported, not raised (benchmark convention)
        doc["scenarios"] = {"error": f"{type(exc).__name__}: {exc}"}
    try:
        doc["timing"] = timing(a.timing_seeds, a.duration, [None, "thin_air"][:1 if a.smoke
                                                                              else 2])
    except Exception as exc:  # noqa: BLE001
        doc["timing"] = {"error": f"{type(exc).__name__}: {exc}"}
    try:
        fig = Path(a.figures) / "adaptation_hover.png" if a.figures else None
        doc["hover"] = hover(a.hover_s, [None, "thin_air"], figure=fig)
    except Exception as exc:  # noqa: BLE001
        doc["hover"] = {"error": f"{type(exc).__name__}: {exc}"}
    doc["wall_s"] = time.perf_counter() - t0
    if a.out:
        doc["out"] = a.out
    text = dumps_strict(doc)
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(text + "\n")
    if a.report:
        write_report(Path(a.report), doc)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
