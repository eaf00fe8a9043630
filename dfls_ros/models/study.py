"""What the controller's RBF needs: training noise, excitation and sample count, measured.

``python -m dfls_ros.models.study [--out docs/figures/models_controller_study.json]`` trains the
RBF (same network and trainer as ``dfls-train``: 25 centres, :data:`~dfls_ros.models.train.
RBF_SETTINGS`) on a grid of data settings and measures for each model what the AMPC depends on:

* the step-response error of its LPV model against the plant along the take-off closed loop
  (:func:`dfls_ros.models.lpv_check.compare`, 'speed' and 'power' C of eq. (24));
* the AMPC closed loop (``dfls-sim --profile takeoff_preparation --controller ampc``, current
  ``config/ampc.yaml``) over 10 noise seeds, and with the paper's speed row
  (``speed_row: network``, the network's own speed output) for data seed 0;
* the successive-linearisation MPC (the plant's own Jacobian) on the same cost as yardstick;
* the controller variants of ``dfls-sim`` with both committed RBF files (:func:`run_variants`).

The JSON is read by ``dfls-train`` for the report (``docs/models_report.md``). ~20 min;
``--variants-only`` reruns only the variants (~5 min).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["VARIANTS", "cases", "closed_loop_10", "main", "run_study", "run_variants"]


def cases() -> list[tuple[str, dict[str, Any], tuple[int, ...]]]:
    """(name, DataConfig overrides on top of the defaults, data seeds) of every case."""
    from dfls_ros.models.train import CONTROLLER_DATA

    c = dict(CONTROLLER_DATA)
    snr = dict(c, noise_std=None)
    return [
        ("paper data 1000, 5 dB on targets (Table 2)", {}, (0,)),
        ("paper data 1000, sensor noise 0.005", dict(noise_on="measured", noise_std=0.005), (0,)),
        ("ramps 2000, 5 dB on targets", dict(snr, noise_on="outputs", snr_db=5.0), (0,)),
        ("ramps 2000, 20 dB on targets", dict(snr, noise_on="outputs", snr_db=20.0), (0,)),
        ("ramps 2000, 20 dB on inputs", dict(snr, noise_on="inputs", snr_db=20.0), (0,)),
        ("ramps 2000, sensor noise 0.02", dict(c, noise_std=0.02), (0,)),
        ("ramps 2000, noise-free", dict(c, noise_std=0.0), (0,)),
        ("ramps 1000, sensor noise 0.005", dict(c, n_samples=1000, n_train=950), (0, 1, 2, 3, 4)),
        ("ramps 2000, sensor noise 0.005 (controller)", dict(c), (0, 1, 2, 3, 4)),
        ("ramps 3000, sensor noise 0.005", dict(c, n_samples=3000, n_train=2850), (0, 1, 2, 3, 4)),
    ]


def closed_loop_10(model: Any, controller: str = "ampc", seeds: Sequence[int] = range(10),
                   ampc_config: Any = None, profile: str = "takeoff_preparation") -> dict:
    """Envelope of the error ranges of ``dfls-sim`` over the noise seeds."""
    from dfls_ros.sim import run_closed_loop

    t, lam, div, rmse = [], [], 0, []
    for s in seeds:
        m = run_closed_loop(profile, controller=controller, seed=int(s), engine_model=model,
                            ampc_config=ampc_config).metrics
        t += [m["thrust_rel_err_pct"]["min"], m["thrust_rel_err_pct"]["max"]]
        lam += [m["afr_rel_err_pct"]["min"], m["afr_rel_err_pct"]["max"]]
        div += int(bool(m["diverged"]))
        rmse.append(m["thrust_rmse_kgf"])
    return {"thrust_rel_err_pct": [float(np.nanmin(t)), float(np.nanmax(t))],
            "afr_rel_err_pct": [float(np.nanmin(lam)), float(np.nanmax(lam))],
            "diverged": div, "seeds": len(list(seeds)),
            "thrust_rmse_kgf_max": float(np.nanmax(rmse))}


def run_study(progress: bool = True) -> dict[str, Any]:
    """Run every case (see the module docstring); JSON-ready dict."""
    from dfls_ros.control.ampc import load_ampc_config
    from dfls_ros.models.data import DataConfig, generate_dataset, plant_factory
    from dfls_ros.models.lpv_check import closed_loop_points, compare
    from dfls_ros.models.train import train_network

    cfg = load_ampc_config()
    cfg_net = dataclasses.replace(cfg, speed_row="network")
    pts = closed_loop_points()
    out: dict[str, Any] = {
        "generated": time.strftime("%Y-%m-%d %H:%M"),
        "ampc_config": {"output_map": cfg.output_map, "speed_row": cfg.speed_row,
                        "n2": cfg.mpc.n2, "nc": cfg.mpc.nc,
                        "thrust_error": getattr(cfg.mpc, "thrust_error", "absolute")},
        "sl_mpc": closed_loop_10(None, "sl-mpc", ampc_config=cfg),
        "cases": [],
    }
    for name, over, seeds in cases():
        for dseed in seeds:
            t0 = time.perf_counter()
            dcfg = DataConfig(**{**dataclasses.asdict(DataConfig()), **over, "seed": dseed})
            ds = generate_dataset(plant_factory, dcfg)
            model = train_network("rbf", ds, dseed)
            lc = compare({"m": model}, pts)["m"]
            row = {"case": name, "data_seed": dseed, "data": over,
                   "G_err_speed": list(lc["G_err"]["speed"]),
                   "G_err_power": list(lc["G_err"]["power"]),
                   "ampc": closed_loop_10(model, ampc_config=cfg)}
            if dseed == seeds[0]:
                row["ampc_network_speed_row"] = closed_loop_10(model, ampc_config=cfg_net)
            row["seconds"] = round(time.perf_counter() - t0, 1)
            out["cases"].append(row)
            if progress:
                a = row["ampc"]
                te, le = a["thrust_rel_err_pct"], a["afr_rel_err_pct"]
                print(f"{name} [data seed {dseed}]: G speed {row['G_err_speed'][1]:.2f} "
                      f"thrust {te[0]:+.2f}..{te[1]:+.2f} AFR {le[0]:+.2f}..{le[1]:+.2f}"
                      f" div {a['diverged']}", file=sys.stderr, flush=True)
    return out


#: dfls-sim controller variants run with both RBF files (names of control.baselines).
VARIANTS = ("ampc", "ampc-speed-network", "ampc-noest", "ampc-power", "ampc-paper",
            "linear-mpc-paper")


def run_variants(model_files: dict[str, Path], progress: bool = True) -> dict[str, Any]:
    """Each controller variant of :data:`VARIANTS` with each model file, and ``sl-mpc``, on
    the take-off profile (10 noise seeds), plus the AMPC and ``sl-mpc`` with Nc = 8 and with
    N2 = 5 (horizon departures from the paper, measured for docs/control_report.md)."""
    from dfls_ros.control.ampc import load_ampc_config
    from dfls_ros.models.rbf import RBFModel

    cfg = load_ampc_config()
    models = {k: RBFModel.load(v) for k, v in model_files.items()}
    out: dict[str, Any] = {"generated": time.strftime("%Y-%m-%d %H:%M"), "rows": []}
    for ctl in VARIANTS:
        for key, m in models.items():
            out["rows"].append({"controller": ctl, "model": key, **closed_loop_10(m, ctl)})
            if progress:
                print(ctl, key, out["rows"][-1]["thrust_rel_err_pct"],
                      out["rows"][-1]["afr_rel_err_pct"], file=sys.stderr, flush=True)
    for name, mpc in (("Nc = 8", {"nc": 8}), ("N2 = 5", {"n2": 5})):
        c = dataclasses.replace(cfg, mpc=dataclasses.replace(cfg.mpc, **mpc))
        out["rows"].append({"controller": f"ampc, {name}", "model": "controller",
                            **closed_loop_10(models["controller"], ampc_config=c)})
        out["rows"].append({"controller": f"sl-mpc, {name}", "model": "-",
                            **closed_loop_10(None, "sl-mpc", ampc_config=c)})
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """CLI: run the study and write the JSON."""
    from dfls_ros.paths import repo_root

    ap = argparse.ArgumentParser(prog="python -m dfls_ros.models.study", description=__doc__)
    ap.add_argument("--out", type=Path,
                    default=repo_root() / "docs" / "figures" / "models_controller_study.json")
    ap.add_argument("--variants-only", action="store_true",
                    help="only (re)run the controller variants with the committed model files "
                         "and merge them into --out")
    args = ap.parse_args(argv)
    mdir = repo_root() / "config" / "models"
    files = {"controller": mdir / "rbf_engine.npz", "table2": mdir / "rbf_paper_engine.npz"}
    if args.variants_only:
        res = json.loads(args.out.read_text()) if args.out.is_file() else {}
    else:
        res = run_study()
    res["variants"] = run_variants(files)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=1))
    print(args.out)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
