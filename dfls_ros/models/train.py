"""``dfls-train``: generate plant data, train the RBF / MLP / Elman engine networks, report.

Paper section 3.4: 1000 samples (950 training, 50 validation) at 0.1 s, signals normalised to
[-1, 1], Gaussian white noise at 5 dB SNR on the training samples; MAPE of torque, speed and AFR
(Table 2) and prediction / proportional-error plots (Figs. 13-15). Also an independent test set
of fresh trajectories (different seed) that no training step sees.

Two data sets, two roles:

* **Table 2** (the paper's setting, :class:`DataConfig` defaults): 1000 samples of the whole
  envelope, 5 dB SNR on the targets; RBF, MLP and Elman -> ``config/models/
  rbf_paper_engine.npz``, ``mlp_engine.npz``, ``elman_engine.npz``;
* **the controller's RBF** (:data:`CONTROLLER_DATA`): the same network and trainer on data of
  the control task's operating region (idle to beyond hover, rate-limited ramps with a dither,
  ``mode='ramps'``), 2000 samples, sensor noise N(0, 0.005) on the logged engine signals (the
  noise ``dfls-sim`` puts on its measurements) -> ``config/models/rbf_engine.npz``, the file the
  AMPC loads. Why: ``docs/models_report.md`` (measured).

Writes the model files, ``docs/models_report.md`` and ``docs/figures/models_*.png``; the full
run also compares the associated-network Jacobians with the plant along a closed loop
(:mod:`dfls_ros.models.lpv_check`) and runs the AMPC with both RBF files over 10 noise seeds.
``--json`` prints the tables.

The trainers and their settings are in :mod:`dfls_ros.models.trainers`, the report in
:mod:`dfls_ros.models.report`, the figures in :mod:`dfls_ros.models.figures`; this module is
the command line that runs them.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dfls_ros.cli_args import seed as seed_arg
from dfls_ros.models.base import EngineModel
from dfls_ros.models.data import DataConfig, generate_dataset, plant_factory
from dfls_ros.models.figures import controller_figures, table2_figures
from dfls_ros.models.report import fmt, fmt_range, write_report
from dfls_ros.models.study import closed_loop_10
from dfls_ros.models.trainers import (
    CONTROLLER_DATA,
    DEFAULTS,
    ELMAN_SETTINGS,
    MODEL_FILES,
    OUTPUT_LABELS,
    PAPER_TABLE2,
    PAPER_VARIANTS,
    controller_data_config,
    evaluate,
    persistence,
    renoise,
    train_network,
)

__all__ = ["main"]


# ---------------------------------------------------------------------- CLI
def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="dfls-train",
        description="Generate plant data, train the RBF/MLP/Elman engine networks (Table 2) and "
                    "the controller's RBF, write the model files, the report and figures "
                    "(paper sections 3, 4.2).",
    )
    ap.add_argument("--seed", type=seed_arg, default=0, help="data, noise and training seed (0)")
    ap.add_argument("--snr-db", type=float, default=5.0,
                    help="SNR of the Table-2 training-sample noise in dB (paper 5; 'inf' = none)")
    ap.add_argument("--noise-on", choices=("outputs", "inputs", "both"), default="outputs",
                    help="which normalised Table-2 training signals get the noise (outputs)")
    ap.add_argument("--out-dir", type=Path, default=None,
                    help="model directory (default config/models; with --quick: not written)")
    ap.add_argument("--report", type=Path, default=None,
                    help="markdown report (default docs/models_report.md; --quick: none)")
    ap.add_argument("--figures-dir", type=Path, default=None,
                    help="figure directory (default: docs/figures next to the report)")
    ap.add_argument("--study", type=Path, default=None,
                    help="JSON of `python -m dfls_ros.models.study` to include in the report "
                         "(default docs/figures/models_controller_study.json if present)")
    ap.add_argument("--no-closed-loop", action="store_true",
                    help="skip the Jacobian-vs-plant check and the 10-seed AMPC runs")
    ap.add_argument("--json", action="store_true", help="print the MAPE tables as JSON")
    ap.add_argument("--quick", action="store_true",
                    help="smoke run: short test sets, fewer epochs, no sensitivity sweep, no "
                         "figures, no closed loop; writes models/report only where given "
                         "explicitly")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    return ap


def _closed_loop(models: dict[str, EngineModel]) -> dict[str, Any]:
    """AMPC with each RBF, and sl-mpc, on the take-off profile over 10 noise seeds."""
    from dfls_ros.control.ampc import load_ampc_config

    cfg = load_ampc_config()
    out: dict[str, Any] = {"config": {
        "output_map": cfg.output_map, "speed_row": getattr(cfg, "speed_row", "network"),
        "N2": cfg.mpc.n2, "Nc": cfg.mpc.nc,
        "thrust_error": getattr(cfg.mpc, "thrust_error", "absolute")}}
    for key, m in models.items():
        out[key] = closed_loop_10(m, ampc_config=cfg)
    out["sl-mpc"] = closed_loop_10(None, "sl-mpc", ampc_config=cfg)
    return out


def _lpv_check(models: dict[str, EngineModel]) -> dict[str, Any]:
    """lpv_check.compare plus the 8-step step responses of each model (for the figure)."""
    from dfls_ros.models.lpv_check import closed_loop_points, compare, model_step_response
    from dfls_ros.plant import DFLSPlant, DuctedFan

    pts = closed_loop_points()
    res = compare(models, pts)
    plant = DFLSPlant()
    fan = DuctedFan(plant.params)
    gear = float(plant.params.transmission.gear_ratio)
    for key, m in models.items():
        for cmap in ("speed", "power"):
            res[key][f"G8_{cmap}"] = np.array([
                model_step_response(m, pt.x, pt.u_prev, cmap, fan, gear)[-1] for pt in pts])
    return res


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``dfls-train``."""
    args = _parser().parse_args(argv)
    from tqdm import tqdm

    from dfls_ros.paths import repo_root

    root = repo_root()
    out_dir = args.out_dir if args.out_dir is not None else (
        None if args.quick else root / "config" / "models")
    report = args.report if args.report is not None else (
        None if args.quick else root / "docs" / "models_report.md")
    fig_dir = args.figures_dir if args.figures_dir is not None else (
        report.parent / "figures" if report is not None else None)
    study_path = args.study if args.study is not None else (
        root / "docs" / "figures" / "models_controller_study.json")
    study = (json.loads(study_path.read_text())
             if report is not None and study_path.is_file() else None)
    closed_loop = not (args.quick or args.no_closed_loop)

    cfg = DataConfig(seed=args.seed, snr_db=args.snr_db, noise_on=args.noise_on)
    ccfg = controller_data_config(args.seed)
    if args.quick:
        cfg.n_test_traj, cfg.test_len = 1, 100
        ccfg.n_test_traj, ccfg.test_len = 1, 100
    elman_set = dict(ELMAN_SETTINGS)
    variants = {k: (kind, dict(v)) for k, (kind, v) in PAPER_VARIANTS.items()}
    if args.quick:
        elman_set["max_epochs"] = 150
        variants["mlp_paper_gd"][1]["max_epochs"] = 200
        variants["elman_paper_gd"][1]["max_epochs"] = 100
    steps = (["data", "controller data", "rbf", "mlp", "elman", "controller", *variants]
             + ([] if args.quick else ["sensitivity"])
             + (["jacobian check", "closed loop"] if closed_loop else []))
    bar = tqdm(total=len(steps), desc="dfls-train", unit="step", disable=args.no_progress,
               file=sys.stderr)
    timings: dict[str, float] = {}
    results: dict[str, dict] = {}

    bar.set_postfix_str("plant data")
    t0 = time.perf_counter()
    ds = generate_dataset(plant_factory, cfg)
    timings["data"] = time.perf_counter() - t0
    bar.update()
    bar.set_postfix_str("controller data")
    t0 = time.perf_counter()
    cds = generate_dataset(plant_factory, ccfg)
    timings["controller_data"] = time.perf_counter() - t0
    bar.update()

    models: dict[str, EngineModel] = {}
    for role in ("rbf", "mlp", "elman", "controller"):
        kind = MODEL_FILES[role][0]
        bar.set_postfix_str(f"training {role}")
        t0 = time.perf_counter()
        settings = elman_set if kind == "elman" else DEFAULTS[kind]
        data = cds if role == "controller" else ds
        m = train_network(kind, data, args.seed, settings,
                          role="controller" if role == "controller" else "table2")
        timings[role] = time.perf_counter() - t0
        models[role] = m
        results[role] = evaluate(m, data)
        results[role]["meta"] = m.meta.get("training", {})
        m.meta["mape_percent"] = {"validation": results[role]["validation"],
                                  "test": results[role]["test"]}
        bar.update()
    timings["total_default"] = timings["rbf"] + timings["mlp"] + timings["elman"]
    results["controller_on_paper"] = evaluate(models["controller"], ds)
    results["rbf_on_controller"] = evaluate(models["rbf"], cds)
    t_var = time.perf_counter()
    for name, (kind, settings) in variants.items():
        bar.set_postfix_str(f"training {name}")
        t0 = time.perf_counter()
        m = train_network(kind, ds, args.seed, settings)
        timings[name] = time.perf_counter() - t0
        results[name] = evaluate(m, ds)
        results[name]["meta"] = m.meta.get("training", {})
        bar.update()
    timings["variants"] = time.perf_counter() - t_var
    results["persistence"] = persistence(ds)

    sensitivity: list[dict] = []
    if not args.quick:
        bar.set_postfix_str("noise sensitivity")
        for snr in (5.0, 10.0, 20.0, 30.0, math.inf):
            dcfg = DataConfig(**{**cfg.__dict__, "snr_db": snr})
            d2 = renoise(ds, dcfg)
            r = evaluate(train_network("rbf", d2, args.seed), d2)
            sensitivity.append({"snr_db": snr, "validation": r["validation"], "test": r["test"]})
        bar.update()
    lpv = closed = None
    if closed_loop:
        rbfs = {"rbf": models["rbf"], "controller": models["controller"]}
        bar.set_postfix_str("jacobian vs plant")
        t0 = time.perf_counter()
        lpv = _lpv_check(rbfs)
        timings["lpv_check"] = time.perf_counter() - t0
        bar.update()
        bar.set_postfix_str("closed loop, 10 seeds")
        t0 = time.perf_counter()
        closed = _closed_loop(rbfs)
        timings["closed_loop"] = time.perf_counter() - t0
        bar.update()
    bar.close()

    files: dict[str, Path] = {}
    if out_dir is not None:
        for role, (_, fname) in MODEL_FILES.items():
            files[role] = models[role].save(Path(out_dir) / fname)
    figures: list[Path] = []
    if fig_dir is not None and not args.quick:
        figures = table2_figures(ds, results, Path(fig_dir))
        figures += controller_figures(cds, results, lpv, Path(fig_dir))
    if report is not None:
        write_report(Path(report), ds, cds, results, timings, sensitivity, figures, args,
                      files, lpv, closed, study)

    def _lpv_json(r: dict) -> dict:
        return {"pred_mae": np.asarray(r["pred_mae"]).tolist(),
                "jac_rel_err": np.asarray(r["jac_rel_err"]).tolist(), "G_err": r["G_err"]}

    table = {
        "seed": args.seed,
        "snr_db": args.snr_db,
        "noise_on": args.noise_on,
        "controller_data": {k: (list(v) if isinstance(v, tuple) else v)
                            for k, v in CONTROLLER_DATA.items()},
        "paper_table2": {k: dict(zip(OUTPUT_LABELS, v, strict=True))
                         for k, v in PAPER_TABLE2.items()},
        "validation": {k: r["validation"] for k, r in results.items()},
        "test": {k: r["test"] for k, r in results.items()},
        "nmae_validation": {k: r["nmae_validation"] for k, r in results.items()},
        "nmae_test": {k: r["nmae_test"] for k, r in results.items()},
        "train_time_s": {k: round(v, 3) for k, v in timings.items()},
        "sensitivity_rbf": sensitivity,
        "jacobian_vs_plant": ({k: _lpv_json(lpv[k]) for k in ("rbf", "controller")}
                              if lpv is not None else None),
        "closed_loop": closed,
        "files": {k: str(v) for k, v in files.items()},
    }
    if args.json:
        print(json.dumps(table, indent=2, default=lambda o: None if o is None else str(o)))
    else:
        for split in ("validation", "test"):
            print(f"MAPE [%] on {split}: torque / speed / AFR")
            for k, r in results.items():
                v = r[split]
                print(f"  {k:20s} {fmt(v['torque']):>6} {fmt(v['speed']):>6} "
                      f"{fmt(v['afr']):>6}")
        if closed is not None:
            for k in ("rbf", "controller", "sl-mpc"):
                print(f"closed loop {k:10s} thrust / AFR / diverged: {fmt_range(closed[k])}")
    return 0



if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
