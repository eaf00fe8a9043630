"""All controllers side by side on the same closed loop; prints JSON.

Usage::

    .venv/bin/python benchmarks/controller_bench.py [--seeds 3] [--profile takeoff_preparation]
        [--controllers ampc,ampc-paper,linear-mpc-paper,sl-mpc,pi-lut,nmpc] [--out FILE]

For each controller and seed it runs ``dfls_ros.sim.run_closed_loop`` (plant, sensor noise
N(0, 0.005) on the normalised thrust and lambda, the profile's reference preview) and reports
the tracking metrics of :mod:`dfls_ros.metrics` plus the per-step compute time, as wall-clock
time and as the thread's CPU time (``time.thread_time``: what the controller itself consumed,
insensitive to other processes preempting it on a shared machine). The runs are interleaved
seed by seed (ampc seed 0, nmpc seed 0, ..., ampc seed 1, ...) so a load change on the host
affects all controllers alike. Summary ratios: NMPC / AMPC step p50 (wall and CPU) and the
AMPC / NMPC thrust RMSE.

The AMPC step is the whole ``AMPC.step`` call: measurement check, estimator, LPV update (RBF
associated network + fan C), condensed QP build and OSQP solve.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from dfls_ros.control.ampc import load_ampc_config  # noqa: E402
from dfls_ros.metrics import percentiles_ms  # noqa: E402
from dfls_ros.plots import pyplot, save_figure  # noqa: E402
from dfls_ros.sim import run_closed_loop  # noqa: E402

DEFAULT = "ampc,ampc-paper,ampc-power,ampc-noest,linear-mpc,linear-mpc-paper,sl-mpc,pi-lut,nmpc"


def _available(name: str) -> bool:
    if name != "nmpc":
        return True
    try:
        import casadi  # noqa: F401
    except ImportError:
        return False
    return True


def report(fig_dir: Path, n_seeds: int, out_json: Path | None) -> dict:
    """The control report's numbers and figures: AMPC / paper-setting AMPC / linear MPC over
    ``n_seeds`` seeds on the take-off profile, plus the design-choice and disturbance runs.

    Figures (``fig_dir/control_*.png``): take-off tracking like the paper's figs. 23-26, the
    linear MPC vs the AMPC, the C-matrix / speed-row choice, the hover disturbance with and
    without the estimator.
    """
    plt = pyplot()

    from dfls_ros.models.rbf import RBFModel
    from dfls_ros.paths import config_dir
    from dfls_ros.sim import plot_result
    from dfls_ros.units import KGF

    cfg = load_ampc_config()
    model = RBFModel.load(config_dir() / cfg.model_file)
    fig_dir.mkdir(parents=True, exist_ok=True)
    table: dict = {}
    runs: dict = {}
    for name in ("ampc", "ampc-paper", "linear-mpc-paper", "linear-mpc", "nmpc", "sl-mpc",
                 "pi-lut", "ampc-power", "ampc-speed-network", "ampc-noest", "ampc-absolute",
                 "ampc-equal-inputs"):
        if not _available(name):
            continue
        seeds = range(n_seeds) if name in ("ampc", "ampc-paper", "linear-mpc-paper") else [0]
        rs = [run_closed_loop("takeoff_preparation", name, s, ampc_config=cfg,
                              engine_model=model) for s in seeds]
        runs[name] = rs
        ms = [r.metrics for r in rs]
        table[name] = {
            "seeds": len(rs),
            "thrust_rel_err_pct": [min(m["thrust_rel_err_pct"]["min"] for m in ms),
                                   max(m["thrust_rel_err_pct"]["max"] for m in ms)],
            "afr_rel_err_pct": [min(m["afr_rel_err_pct"]["min"] for m in ms),
                                max(m["afr_rel_err_pct"]["max"] for m in ms)],
            "thrust_rmse_kgf": float(np.mean([m["thrust_rmse_kgf"] for m in ms])),
            "afr_rmse": float(np.mean([m["afr_rmse"] for m in ms])),
            "diverged": sum(bool(m["diverged"]) for m in ms),
            "fallbacks": sum(int(m["fallbacks"]) for m in ms),
            "constraint_violation_max": max(m["constraint_violation_max"] for m in ms),
            "step_cpu_ms": percentiles_ms(np.concatenate([r.step_cpu_s for r in rs])),
            "per_seed": [{"seed": r.seed, "thrust": [r.metrics["thrust_rel_err_pct"]["min"],
                                                     r.metrics["thrust_rel_err_pct"]["max"]],
                          "afr": [r.metrics["afr_rel_err_pct"]["min"],
                                  r.metrics["afr_rel_err_pct"]["max"]]} for r in rs],
        }
    # figs. 23-26 analogue: the AMPC, seed 0
    plot_result(runs["ampc"][0], fig_dir / "control_takeoff_ampc.png",
                "AMPC, take-off preparation (seed 0): cf. the paper's figs. 23-26")
    # all seeds' relative errors
    fig, ax = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    for r in runs["ampc"]:
        ax[0].plot(r.t, 100 * (r.output[:, 0] - r.reference[:, 0]) / r.reference[:, 0], lw=0.7)
        ax[1].plot(r.t, 100 * (r.output[:, 1] - r.reference[:, 1]) / r.reference[:, 1], lw=0.7)
    for a, lim, lab in ((ax[0], 2.0, "thrust"), (ax[1], 1.5, "AFR")):
        a.axhspan(-lim, lim, color="g", alpha=0.1, label=f"target +/-{lim} %")
        a.axvspan(0, 2, color="0.85")
        a.set_ylabel(f"{lab} rel. error [%]")
        a.legend(fontsize=7)
    ax[0].set_ylim(-8, 8)
    ax[1].set_ylim(-5, 5)
    ax[1].set_xlabel("time [s]")
    fig.suptitle(f"AMPC relative errors, {len(runs['ampc'])} noise seeds")
    fig.tight_layout()
    save_figure(fig, fig_dir / "control_takeoff_seeds.png")
    # linear MPC vs AMPC (paper's figs. 21-22 vs 23-24)
    cmp_ = [runs["linear-mpc-paper"][0], runs["ampc-paper"][0], runs["ampc"][0]]
    fig, ax = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    ax[0].plot(cmp_[0].t, cmp_[0].reference[:, 0] / KGF, "k--", lw=1, label="reference")
    ax[1].plot(cmp_[0].t, cmp_[0].reference[:, 1], "k--", lw=1)
    for r in cmp_:
        ax[0].plot(r.t, r.output[:, 0] / KGF, lw=1, label=r.controller)
        ax[1].plot(r.t, r.output[:, 1], lw=1)
    ax[0].set_ylabel("thrust [kgf]")
    ax[1].set_ylabel("lambda [-]")
    ax[1].set_xlabel("time [s]")
    ax[0].legend(fontsize=8)
    fig.suptitle("Linear MPC (frozen at idle) vs AMPC, take-off preparation, seed 0")
    fig.tight_layout()
    save_figure(fig, fig_dir / "control_linear_vs_ampc.png")
    # C / speed-row choice
    names = [n for n in ("ampc-power", "ampc-speed-network", "ampc") if n in runs]
    fig, ax = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    for n in names:
        r = runs[n][0]
        ax[0].plot(r.t, 100 * (r.output[:, 0] - r.reference[:, 0]) / r.reference[:, 0], lw=1,
                   label=n)
        ax[1].plot(r.t, r.output[:, 0] / KGF, lw=1, label=n)
    ax[1].plot(r.t, r.reference[:, 0] / KGF, "k--", lw=1, label="reference")
    ax[0].set_ylabel("thrust rel. error [%]")
    ax[0].set_ylim(-40, 20)
    ax[1].set_ylabel("thrust [kgf]")
    ax[1].set_xlabel("time [s]")
    ax[0].legend(fontsize=8)
    fig.suptitle("C matrix / speed row: power map + network speed (paper) vs speed-based C")
    fig.tight_layout()
    save_figure(fig, fig_dir / "control_c_choice.png")
    # hover disturbance, estimator on / off
    hov = [run_closed_loop("hover_hold", n, 0, ampc_config=cfg, engine_model=model)
           for n in ("ampc", "ampc-noest")]
    fig, ax = plt.subplots(figsize=(9, 4))
    ax.plot(hov[0].t, hov[0].reference[:, 0] / KGF, "k--", lw=1, label="reference")
    for r in hov:
        ax.plot(r.t, r.output[:, 0] / KGF, lw=1, label=r.controller)
    ax.axvspan(8, 20, color="0.92", label="-4 kgf load")
    ax.set_ylabel("thrust [kgf]")
    ax.set_xlabel("time [s]")
    ax.legend(fontsize=8)
    fig.suptitle("Hover hold with a 4 kgf load: output-disturbance estimator on / off")
    fig.tight_layout()
    save_figure(fig, fig_dir / "control_hover_disturbance.png")
    table["other_profiles"] = {}
    for prof in ("steps_up_down", "hover_hold", "takeoff_preparation_sharp"):
        for name in ("ampc", "nmpc", "sl-mpc", "pi-lut"):
            if not _available(name):
                continue
            m = run_closed_loop(prof, name, 0, ampc_config=cfg, engine_model=model).metrics
            table["other_profiles"][f"{prof}/{name}"] = {
                k: m[k] for k in ("thrust_rel_err_pct", "afr_rel_err_pct", "thrust_rmse_kgf",
                                  "afr_rmse", "diverged", "fallbacks")}
    sel = (hov[0].t > 14) & (hov[0].t < 20)
    table["hover_hold_steady_error_kgf"] = {
        r.controller: float(np.mean(r.output[sel, 0] - r.reference[sel, 0]) / KGF) for r in hov}
    if out_json is not None:
        out_json.parent.mkdir(parents=True, exist_ok=True)
        out_json.write_text(json.dumps(table, indent=2) + "\n")
    return table


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--profile", default="takeoff_preparation")
    ap.add_argument("--controllers", default=DEFAULT)
    ap.add_argument("--out", default=None, help="also write the JSON here")
    ap.add_argument("--report", default=None, metavar="FIG_DIR",
                    help="instead: the control report's seed table and figures into FIG_DIR")
    ap.add_argument("--report-seeds", type=int, default=10)
    ap.add_argument("--duration", type=float, default=None, help="[s], default the profile's")
    ap.add_argument("--smoke", action="store_true",
                    help="tiny run (ampc and nmpc, one seed, 3 s) to check the benchmark works")
    a = ap.parse_args(argv)
    if a.smoke:
        a.seeds, a.duration, a.controllers, a.report = 1, 3.0, "ampc,nmpc", None
    if a.report:
        table = report(Path(a.report), a.report_seeds, Path(a.out) if a.out else None)
        print(json.dumps(table, indent=2))
        return 0
    from dfls_ros.models.rbf import RBFModel
    from dfls_ros.paths import config_dir

    cfg = load_ampc_config()
    model = RBFModel.load(config_dir() / cfg.model_file)
    names = [n for n in a.controllers.split(",") if n]
    skipped = [n for n in names if not _available(n)]
    names = [n for n in names if n not in skipped]
    runs: dict[str, list] = {n: [] for n in names}
    t0 = time.time()
    for seed in range(a.seeds):
        for n in names:
            r = run_closed_loop(a.profile, n, seed, duration=a.duration, ampc_config=cfg,
                                engine_model=model)
            runs[n].append(r)
    out: dict = {
        "profile": a.profile,
        "smoke": a.smoke,
        "duration_s": a.duration,
        "seeds": a.seeds,
        "host": {"python": platform.python_version(), "machine": platform.machine()},
        "wall_s": round(time.time() - t0, 1),
        "skipped": skipped,
        "controllers": {},
    }
    for n, rs in runs.items():
        wall = np.concatenate([r.step_s for r in rs])
        cpu = np.concatenate([r.step_cpu_s for r in rs])
        ms = [r.metrics for r in rs]
        out["controllers"][n] = {
            "step_ms": percentiles_ms(wall),
            "step_cpu_ms": percentiles_ms(cpu),
            "thrust_rel_err_pct": {
                "min": min(m["thrust_rel_err_pct"]["min"] for m in ms),
                "max": max(m["thrust_rel_err_pct"]["max"] for m in ms),
            },
            "afr_rel_err_pct": {
                "min": min(m["afr_rel_err_pct"]["min"] for m in ms),
                "max": max(m["afr_rel_err_pct"]["max"] for m in ms),
            },
            "thrust_rmse_kgf": float(np.mean([m["thrust_rmse_kgf"] for m in ms])),
            "afr_rmse": float(np.mean([m["afr_rmse"] for m in ms])),
            "diverged": sum(bool(m["diverged"]) for m in ms),
            "fallbacks": sum(int(m["fallbacks"]) for m in ms),
            "constraint_violation_max": max(m["constraint_violation_max"] for m in ms),
        }
    c = out["controllers"]
    if "ampc" in c and "nmpc" in c:
        out["ampc_vs_nmpc"] = {
            "speedup_p50_wall": c["nmpc"]["step_ms"]["p50"] / c["ampc"]["step_ms"]["p50"],
            "speedup_p50_cpu": c["nmpc"]["step_cpu_ms"]["p50"] / c["ampc"]["step_cpu_ms"]["p50"],
            "thrust_rmse_ratio": c["ampc"]["thrust_rmse_kgf"] / c["nmpc"]["thrust_rmse_kgf"],
        }
    text = json.dumps(out, indent=2)
    print(text)
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
