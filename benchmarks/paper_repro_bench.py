"""The paper as published beside ours (issue 13): reproduction table, ablation, NMPC peers.

    .venv/bin/python benchmarks/paper_repro_bench.py [--seeds 10] [--out FILE.json]
        [--report docs/control_report.md] [--no-nmpc] [--smoke]

1. **Reproduction**: {the paper's controller (``ampc-paper``: PAPER_SETTING), ours
   (``ampc``)} x {the paper's plant (``config/plant_paper.yaml``: thrust from the absorbed
   power, section 2.3), our physical plant (thrust at the fan speed)}, plus the linear MPC
   (the paper's, ``linear-mpc-paper``, and ours, ``linear-mpc``) on both; take-off
   preparation, ``--seeds`` noise seeds; worst errors over the seeds beside the paper's
   -3.5 .. +1.0 % / -2.1 .. +2.2 %.
   The paper's controller also with the other reading of eq. (16)'s r(j): looking ahead
   (``reference: preview``) instead of holding r(k+1).
2. **Ablation**: the shipped setting with each of its eight departures from the paper
   (:data:`dfls_ros.control.baselines.DEPARTURES`) reverted alone, physical plant.
3. **NMPC peers** (needs CasADi): ``nmpc`` (IPOPT tol 1e-8, the reference optimum) and
   ``nmpc-fair`` (OSQP's tolerance, warm start, JIT-compiled), seeds interleaved with the
   AMPC's; step CPU time per controller and the AMPC's speed ratio against both.
4. **OSQP time limit**: the limit in force (the period budget) and the solves that hit it,
   summed over every AMPC / linear-MPC run above.

Prints one strict JSON document. ``--report FILE`` rewrites the generated block of FILE
(between ``<!-- paper_repro_bench:begin -->`` and ``<!-- paper_repro_bench:end -->``; every
number and every verdict in it comes from this run); the rest of FILE is left as it is.
``--smoke``: one seed, 2.5 s, two ablation rows, no JIT (the numbers mean nothing).
``--from-json FILE --report MD``: render the block from a saved run (``--out``).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import math
import platform
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from dfls_ros.control.ampc import load_ampc_config  # noqa: E402
from dfls_ros.control.baselines import (  # noqa: E402
    DEPARTURES,
    PAPER_SETTING,
    make_controller,
    steady_state_inputs,
    variant_config,
)
from dfls_ros.paths import config_dir, config_file  # noqa: E402
from dfls_ros.plant import DFLSPlant, load_plant_params  # noqa: E402
from dfls_ros.plant.fan import cached_fan  # noqa: E402
from dfls_ros.profiles import load_profile  # noqa: E402
from dfls_ros.sim import run_closed_loop  # noqa: E402

PAPER_THRUST = (-3.5, 1.0)
PAPER_AFR = (-2.1, 2.2)
WIDEN = 1.0  # points: the target for the paper's controller on the paper's plant
PLANTS = {"paper": "plant_paper.yaml", "physical": None}
REPRO = ("ampc-paper", "ampc", "linear-mpc-paper", "linear-mpc")
BEGIN, END = "<!-- paper_repro_bench:begin -->", "<!-- paper_repro_bench:end -->"


def _finite(x: Any) -> Any:
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    if isinstance(x, np.generic):
        return _finite(x.item())
    return x


class Runner:
    """Builds controllers the way dfls-sim does, keeping the objects (QP counters)."""

    def __init__(self, profile: str, duration: float | None) -> None:
        from dfls_ros.models.rbf import RBFModel

        self.cfg = load_ampc_config()
        self.model = RBFModel.load(config_dir() / self.cfg.model_file)
        self.fan = cached_fan(load_plant_params())
        self.profile = load_profile(profile)
        self.duration = duration
        self.solves = 0
        self.hits = 0

    def _overrides(self, plant: str) -> Path | None:
        name = PLANTS[plant]
        return None if name is None else config_file(name)

    def controller(self, name: str, plant: str, cfg=None) -> Any:
        cfg = cfg or self.cfg
        x0 = u0 = None
        if name.startswith("linear-mpc"):  # the operating point dfls-sim would use
            p = DFLSPlant(load_plant_params(overrides=self._overrides(plant)))
            u0 = steady_state_inputs(p, *self.profile.value(0.0))
            o = p.reset(tuple(u0))
            x0 = np.array([o.engine_torque, o.engine_speed, o.lambda_])
        return make_controller(name, cfg, x0=x0, u0=u0, engine_model=self.model, fan=self.fan)

    def run(self, name: str, plant: str, seed: int, cfg=None, ctl=None) -> dict[str, Any]:
        ctl = ctl if ctl is not None else self.controller(name, plant, cfg)
        qp = getattr(ctl, "qp", None)
        s0, h0 = (qp.solves, qp.time_limit_hits) if qp is not None else (0, 0)
        r = run_closed_loop(self.profile, name, seed, duration=self.duration,
                            plant_params=self._overrides(plant), ampc_config=cfg or self.cfg,
                            engine_model=self.model, controller_obj=ctl, fan=self.fan)
        if qp is not None:
            self.solves += qp.solves - s0
            self.hits += qp.time_limit_hits - h0
        m = r.metrics
        return {"thrust": [m["thrust_rel_err_pct"]["min"], m["thrust_rel_err_pct"]["max"]],
                "afr": [m["afr_rel_err_pct"]["min"], m["afr_rel_err_pct"]["max"]],
                "thrust_rmse_kgf": m["thrust_rmse_kgf"], "afr_rmse": m["afr_rmse"],
                "diverged": bool(m["diverged"]), "fallbacks": int(m["fallbacks"]),
                "step_cpu_ms": m["step_cpu_ms"], "step_ms": m["step_ms"]}


def _nanmin(v: list[float]) -> float | None:
    a = np.asarray([x for x in v if x is not None], dtype=float)
    a = a[np.isfinite(a)]
    return float(a.min()) if a.size else None


def _nanmax(v: list[float]) -> float | None:
    a = np.asarray([x for x in v if x is not None], dtype=float)
    a = a[np.isfinite(a)]
    return float(a.max()) if a.size else None


def summarise(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """Worst errors over the seeds, worst and mean RMSE, divergences."""
    rm = [r["thrust_rmse_kgf"] for r in runs]
    am = [r["afr_rmse"] for r in runs]
    return {
        "seeds": len(runs),
        "thrust_pct": [_nanmin([r["thrust"][0] for r in runs]),
                       _nanmax([r["thrust"][1] for r in runs])],
        "afr_pct": [_nanmin([r["afr"][0] for r in runs]), _nanmax([r["afr"][1] for r in runs])],
        "thrust_rmse_kgf_max": _nanmax(rm),
        "thrust_rmse_kgf_mean": float(np.mean(rm)) if all(
            x is not None and math.isfinite(x) for x in rm) else None,
        "afr_rmse_max": _nanmax(am),
        "diverged": sum(r["diverged"] for r in runs),
        "fallbacks": sum(r["fallbacks"] for r in runs),
    }


def _inside(rng: list[float | None], box: tuple[float, float], widen: float = 0.0) -> bool:
    return (rng[0] is not None and rng[1] is not None
            and rng[0] >= box[0] - widen and rng[1] <= box[1] + widen)


def reproduction(runner: Runner, seeds: list[int]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name in REPRO:
        for plant in PLANTS:
            ctl = runner.controller(name, plant)
            runs = [runner.run(name, plant, s, ctl=ctl) for s in seeds]
            out[f"{name}@{plant}"] = summarise(runs)
    # the reading of eq. (16)'s r(j) (MPCConfig.reference): PAPER_SETTING holds r(k+1); the
    # same controller looking ahead, on both plants
    look = variant_config(runner.cfg, PAPER_SETTING | {
        "mpc": PAPER_SETTING["mpc"] | {"reference": "preview"}})
    for plant in PLANTS:
        ctl = runner.controller("ampc", plant, look)
        runs = [runner.run("ampc", plant, s, cfg=look, ctl=ctl) for s in seeds]
        out[f"ampc-paper-preview@{plant}"] = summarise(runs)
    pp = out["ampc-paper@paper"]
    out["target"] = {
        "thrust_box_pct": [PAPER_THRUST[0] - WIDEN, PAPER_THRUST[1] + WIDEN],
        "afr_box_pct": [PAPER_AFR[0] - WIDEN, PAPER_AFR[1] + WIDEN],
        "thrust_met": _inside(pp["thrust_pct"], PAPER_THRUST, WIDEN),
        "afr_met": _inside(pp["afr_pct"], PAPER_AFR, WIDEN),
        "met": _inside(pp["thrust_pct"], PAPER_THRUST, WIDEN) and _inside(
            pp["afr_pct"], PAPER_AFR, WIDEN) and pp["diverged"] == 0,
    }
    return out


def ablation(runner: Runner, seeds: list[int], limit: int | None = None) -> dict[str, Any]:
    rows: dict[str, Any] = {}
    settings = {"shipped (config/ampc.yaml)": {}} | dict(DEPARTURES)
    for label, ov in list(settings.items())[:limit]:
        cfg = variant_config(runner.cfg, ov)
        ctl = runner.controller("ampc", "physical", cfg)
        runs = [runner.run("ampc", "physical", s, cfg=cfg, ctl=ctl) for s in seeds]
        rows[label] = {"override": ov, **summarise(runs)}
    return rows


def nmpc_peers(runner: Runner, seeds: list[int], jit: bool) -> dict[str, Any]:
    try:
        import casadi  # noqa: F401
    except ImportError:
        return {"skipped": "casadi not installed (make bench-deps)"}
    from dfls_ros.control.nmpc import build_nmpc

    t0 = time.perf_counter()
    fair = build_nmpc(runner.cfg, engine_model=runner.model, peer="fair", jit=jit)
    build_s = time.perf_counter() - t0
    ctls = {"ampc": runner.controller("ampc", "physical"),
            "nmpc": build_nmpc(runner.cfg, engine_model=runner.model, peer="reference"),
            "nmpc-fair": fair}
    runs: dict[str, list[dict[str, Any]]] = {k: [] for k in ctls}
    for s in seeds:  # interleaved: a load change on the shared host hits every peer alike
        for name, ctl in ctls.items():
            runs[name].append(runner.run(name, "physical", s, ctl=ctl))
    out: dict[str, Any] = {"fair_compiled": bool(fair.compiled), "fair_build_s": build_s,
                           "fair_tol": float(runner.cfg.mpc.eps_abs)}
    for name, rr in runs.items():
        cpu = [r["step_cpu_ms"]["p50"] for r in rr]
        cpu99 = [r["step_cpu_ms"]["p99"] for r in rr]
        wall = [r["step_ms"]["p50"] for r in rr]
        out[name] = summarise(rr) | {"step_cpu_ms_p50": float(np.median(cpu)),
                                     "step_cpu_ms_p99": float(np.max(cpu99)),
                                     "step_ms_p50": float(np.median(wall))}
    a = out["ampc"]
    for peer in ("nmpc", "nmpc-fair"):
        p = out[peer]
        out[f"ampc_vs_{peer}"] = {
            "speedup_p50_cpu": p["step_cpu_ms_p50"] / a["step_cpu_ms_p50"],
            "speedup_p50_wall": p["step_ms_p50"] / a["step_ms_p50"],
            "thrust_rmse_ratio": (a["thrust_rmse_kgf_mean"] / p["thrust_rmse_kgf_mean"]
                                  if a["thrust_rmse_kgf_mean"] and p["thrust_rmse_kgf_mean"]
                                  else None),
        }
    return out


REALTIME_BUDGET = 1.0  # the controller node's solver_time_budget default (fraction of dt)


def realtime_limit(runner: Runner, seeds: list[int], budget: float) -> dict[str, Any]:
    """The shipped AMPC with the real-time OSQP limit (``budget`` x dt): solves that hit it."""
    cfg = variant_config(runner.cfg, {"mpc": {"time_budget": budget, "time_limit": 0.0}})
    ctl = runner.controller("ampc", "physical", cfg)
    s0, h0 = runner.solves, runner.hits
    runs = [runner.run("ampc", "physical", s, cfg=cfg, ctl=ctl) for s in seeds]
    return {"time_budget": budget, "limit_s": cfg.mpc.solver_time_limit,
            "solves": runner.solves - s0, "hits": runner.hits - h0, **summarise(runs)}


# -------------------------------------------------------------------------------- report
def _r(v: list[float | None], nd: int = 2) -> str:
    if v[0] is None or v[1] is None:
        return "n/a"
    return f"{v[0]:+.{nd}f} .. {v[1]:+.{nd}f}"


def _f(x: float | None, nd: int = 3) -> str:
    return "n/a" if x is None else f"{x:.{nd}f}"


def markdown(doc: dict[str, Any]) -> str:
    rep, ab, nm, tl = doc["reproduction"], doc["ablation"], doc["nmpc"], doc["time_limit"]
    n = doc["seeds"]
    L = [BEGIN,
         f"*Generated by `benchmarks/paper_repro_bench.py --seeds {n}` on {doc['date']} "
         f"({doc['host']}); every number and verdict in this block comes from that run.*", "",
         f"### Reproduction: the paper's controller and ours, on the paper's plant and ours "
         f"({n} seeds, take-off preparation)", "",
         "Worst errors over the seeds (relative error [%], t >= 2 s). *Paper's plant*: "
         "`config/plant_paper.yaml` (thrust from the engine's output power, section 2.3); "
         "*physical plant*: `config/plant.yaml` (thrust at the fan speed). The paper's "
         "controller holds the next sample's set-point r(k+1) over the horizon "
         "(`reference: hold`); looking ahead it sees the profile's future r(k+j).", "",
         "| controller | plant | thrust err [%] | AFR err [%] | thrust RMSE max [kgf] | "
         "AFR RMSE max | diverged |", "|---|---|---|---|---|---|---|",
         f"| paper's AMPC (figs. 23-24) | paper's | {PAPER_THRUST[0]:+.1f} .. "
         f"{PAPER_THRUST[1]:+.1f} | {PAPER_AFR[0]:+.1f} .. {PAPER_AFR[1]:+.1f} | - | - | no |"]
    names = {"ampc-paper": "paper's controller (`ampc-paper`)", "ampc": "ours (`ampc`)",
             "linear-mpc-paper": "paper's linear MPC (`linear-mpc-paper`)",
             "linear-mpc": "our linear MPC (`linear-mpc`)"}
    names["ampc-paper-preview"] = ("paper's controller looking ahead (`ampc-paper`, "
                                   "`reference: preview`)")
    rows = [n for n in REPRO[:1] + ("ampc-paper-preview",) + REPRO[1:]
            if f"{n}@paper" in rep]  # a saved run from before the reading has no such row
    for name in rows:
        for plant in PLANTS:
            c = rep[f"{name}@{plant}"]
            L.append(f"| {names[name]} | {plant} | {_r(c['thrust_pct'])} | {_r(c['afr_pct'])} | "
                     f"{_f(c['thrust_rmse_kgf_max'])} | {_f(c['afr_rmse_max'], 4)} | "
                     f"{c['diverged']} / {c['seeds']} |")
    t = rep["target"]
    pp = rep["ampc-paper@paper"]
    verdict = "**met**" if t["met"] else "**not met**"
    L += ["", f"Target (the paper's controller on the paper's plant inside the paper's ranges "
          f"widened by {WIDEN:.0f} point: thrust {_r(t['thrust_box_pct'], 1)} %, AFR "
          f"{_r(t['afr_box_pct'], 1)} %): {verdict} (thrust {_r(pp['thrust_pct'])} %: "
          f"{'inside' if t['thrust_met'] else 'outside'}; AFR {_r(pp['afr_pct'])} %: "
          f"{'inside' if t['afr_met'] else 'outside'}; {pp['diverged']} of {pp['seeds']} "
          f"diverged).", ""]
    L += [f"### Ablation: each departure of the shipped setting reverted alone ({n} seeds, "
          "physical plant)", "",
          "| setting | thrust err [%] | AFR err [%] | thrust RMSE max / mean [kgf] | "
          "AFR RMSE max | diverged |", "|---|---|---|---|---|---|"]
    for label, c in ab.items():
        L.append(f"| {label} | {_r(c['thrust_pct'])} | {_r(c['afr_pct'])} | "
                 f"{_f(c['thrust_rmse_kgf_max'])} / {_f(c['thrust_rmse_kgf_mean'])} | "
                 f"{_f(c['afr_rmse_max'], 4)} | {c['diverged']} / {c['seeds']} |")
    L += [""]
    if "skipped" in nm:
        L += [f"### NMPC peers: skipped ({nm['skipped']})", ""]
    else:
        comp = ("NLP functions JIT-compiled with the system C compiler" if nm["fair_compiled"]
                else "CasADi virtual machine (JIT not available here)")
        L += [f"### NMPC peers ({n} seeds, physical plant, seeds interleaved)", "",
              f"`nmpc`: IPOPT tol 1e-8, exact Hessian, CasADi virtual machine. `nmpc-fair`: "
              f"IPOPT tol {nm['fair_tol']:g} (OSQP's eps_abs), warm start in primal and "
              f"multipliers, {comp} (build {nm['fair_build_s']:.0f} s). Step CPU time: median "
              "over the seeds of each run's p50; p99: worst run.", "",
              "| controller | thrust err [%] | AFR err [%] | thrust RMSE mean [kgf] | "
              "step CPU p50 / p99 [ms] | diverged |", "|---|---|---|---|---|---|"]
        for name in ("ampc", "nmpc", "nmpc-fair"):
            c = nm[name]
            L.append(f"| `{name}` | {_r(c['thrust_pct'])} | {_r(c['afr_pct'])} | "
                     f"{_f(c['thrust_rmse_kgf_mean'])} | {_f(c['step_cpu_ms_p50'])} / "
                     f"{_f(c['step_cpu_ms_p99'])} | {c['diverged']} / {c['seeds']} |")
        a1, a2 = nm["ampc_vs_nmpc"], nm["ampc_vs_nmpc-fair"]
        L += ["", f"AMPC speed ratio (CPU p50): **{a1['speedup_p50_cpu']:.1f}x** against "
              f"`nmpc`, **{a2['speedup_p50_cpu']:.1f}x** against `nmpc-fair` (wall clock: "
              f"{a1['speedup_p50_wall']:.1f}x, {a2['speedup_p50_wall']:.1f}x); thrust RMSE "
              f"AMPC / peer {_f(a1['thrust_rmse_ratio'], 2)} and "
              f"{_f(a2['thrust_rmse_ratio'], 2)}.", ""]
    lim = (f"{tl['limit_s'] * 1e3:.0f} ms per solve (`mpc.time_budget` {tl['time_budget']:g} "
           f"x dt {tl['dt']:g} s)" if tl["limit_s"] else
           "none (`mpc.time_budget` 0: offline and in sim time no wall-clock limit)")
    L += ["### OSQP time limit", "",
          f"Limit in the runs above: {lim}; solves in all AMPC and linear-MPC runs above: "
          f"{tl['solves']}, stopped by a limit: {tl['hits']}."]
    rt = tl.get("realtime")
    if rt and "error" not in rt:
        L += ["", f"With the real-time limit the controller node applies "
              f"(`solver_time_budget` {rt['time_budget']:g}: {rt['limit_s'] * 1e3:.0f} ms), "
              f"the shipped AMPC, {rt['seeds']} seeds: {rt['solves']} solves, **{rt['hits']} "
              f"stopped by the limit**; thrust {_r(rt['thrust_pct'])} %, AFR "
              f"{_r(rt['afr_pct'])} %."]
    L.append(END)
    return "\n".join(L)


def write_report(path: Path, block: str) -> None:
    text = path.read_text() if path.exists() else ""
    if BEGIN in text and END in text:
        head, rest = text.split(BEGIN, 1)
        tail = rest.split(END, 1)[1]
        text = head + block + tail
    else:
        text = text.rstrip() + "\n\n" + block + "\n"
    path.write_text(text)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--profile", default="takeoff_preparation")
    ap.add_argument("--duration", type=float, default=None)
    ap.add_argument("--out", default=None, help="also write the JSON here")
    ap.add_argument("--report", default=None, help="rewrite the generated block of this file")
    ap.add_argument("--no-nmpc", action="store_true")
    ap.add_argument("--no-jit", action="store_true", help="nmpc-fair without compilation")
    ap.add_argument("--smoke", action="store_true", help="one seed, 2.5 s, no JIT")
    ap.add_argument("--from-json", default=None, metavar="FILE",
                    help="no runs: render --report from the JSON a previous run wrote (--out)")
    a = ap.parse_args(argv)
    if a.from_json:
        doc = json.loads(Path(a.from_json).read_text())
        if not a.report:
            ap.error("--from-json needs --report")
        write_report(Path(a.report), markdown(doc))
        return 0
    if a.smoke:
        a.seeds, a.duration, a.no_jit, a.report = 1, 2.5, True, None
    runner = Runner(a.profile, a.duration)
    seeds = list(range(a.seeds))
    doc: dict[str, Any] = {"benchmark": "paper_repro", "seeds": a.seeds, "profile": a.profile,
                           "duration_s": a.duration, "smoke": a.smoke,
                           "date": _dt.date.today().isoformat(), "host": platform.node() or
                           platform.machine()}
    t0 = time.perf_counter()
    for key, fn in (("reproduction", lambda: reproduction(runner, seeds)),
                    ("ablation", lambda: ablation(runner, seeds, 2 if a.smoke else None)),
                    ("nmpc", lambda: {"skipped": "--no-nmpc"} if a.no_nmpc
                     else nmpc_peers(runner, seeds, jit=not a.no_jit))):
        try:
            doc[key] = fn()
        except Exception as exc:  # a failed section is reported, the others still run
            doc[key] = {"error": f"{type(exc).__name__}: {exc}"}
    mpc = runner.cfg.mpc
    doc["time_limit"] = {"limit_s": mpc.solver_time_limit, "time_budget": mpc.time_budget,
                         "dt": mpc.dt, "solves": runner.solves, "hits": runner.hits}
    try:  # the real-time budget the controller node applies (solver_time_budget, 1 period)
        doc["time_limit"]["realtime"] = realtime_limit(runner, seeds, REALTIME_BUDGET)
    except Exception as exc:
        doc["time_limit"]["realtime"] = {"error": f"{type(exc).__name__}: {exc}"}
    doc["wall_s"] = time.perf_counter() - t0
    doc = _finite(doc)
    if a.report and not any("error" in doc[k] for k in ("reproduction", "ablation", "nmpc")):
        write_report(Path(a.report), markdown(doc))
    text = json.dumps(doc, indent=1, allow_nan=False)
    if a.out:
        Path(a.out).write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
