"""Engine-network benchmarks (issue 3 targets). Prints JSON.

* RBF ``predict_and_jacobian`` for one point (the AMPC's per-step LPV update): p50 / p99 in
  microseconds over many calls at random envelope points (target <= 50 us); also
  ``lpv_matrices`` and the separate ``predict`` + ``jacobian`` calls for comparison.
* Training time of all three networks with the default trainers of ``dfls-train`` on the
  plant's 950 training samples (target <= 120 s on 2 cores), plus data generation.

Uses ``config/models/rbf_engine.npz`` when present, otherwise trains one.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from dfls_ros.models import RBFModel
from dfls_ros.models.data import DataConfig, generate_dataset, plant_factory
from dfls_ros.models.trainers import train_network
from dfls_ros.paths import repo_root


def _percentiles(fn, points: np.ndarray, repeat: int = 5) -> dict[str, float]:
    samples = []
    for _ in range(repeat):
        for h in points:
            t0 = time.perf_counter_ns()
            fn(h)
            samples.append(time.perf_counter_ns() - t0)
    us = np.array(samples) / 1000.0
    return {"p50_us": round(float(np.percentile(us, 50)), 2),
            "p99_us": round(float(np.percentile(us, 99)), 2),
            "mean_us": round(float(us.mean()), 2), "n": int(us.size)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--smoke", action="store_true",
                    help="tiny run (few timing points) to check the benchmark works")
    a = ap.parse_args()
    n_pts, repeat = (100, 1) if a.smoke else (2000, 5)
    t0 = time.perf_counter()
    cfg = DataConfig(seed=0, snr_db=5.0)
    if a.smoke:  # a tenth of the data, one test trajectory
        cfg = DataConfig(seed=0, snr_db=5.0, n_samples=100, n_train=95, n_test_traj=1,
                         test_len=60)
    ds = generate_dataset(plant_factory, cfg)
    t_data = time.perf_counter() - t0
    times = {}
    models = {}
    for kind in ("rbf", "mlp", "elman"):
        t0 = time.perf_counter()
        models[kind] = train_network(kind, ds, 0)
        times[kind] = round(time.perf_counter() - t0, 3)
    path = repo_root() / "config" / "models" / "rbf_engine.npz"
    rbf = RBFModel.load(path) if Path(path).is_file() else models["rbf"]
    rng = np.random.default_rng(0)
    lo, hi = rbf.in_scaler.lo, rbf.in_scaler.hi
    pts = lo + rng.uniform(0, 1, (n_pts, 4)) * (hi - lo)
    for h in pts[:200]:   # warm-up
        rbf.predict_and_jacobian(h)
    out = {
        "smoke": a.smoke,
        "model_file": str(path) if Path(path).is_file() else None,
        "rbf_predict_and_jacobian_one_point": _percentiles(rbf.predict_and_jacobian, pts,
                                                           repeat),
        "rbf_lpv_matrices_one_point": _percentiles(rbf.lpv_matrices, pts, repeat),
        "rbf_predict_then_jacobian_one_point": _percentiles(
            lambda h: (rbf.predict(h), rbf.jacobian(h)), pts[:500], repeat=min(repeat, 2)),
        "target_us": 50.0,
        "train_time_s": {**times, "all_three": round(sum(times.values()), 3)},
        "train_target_s": 120.0,
        "data_generation_s": round(t_data, 3),
        "train_samples": cfg.n_train,
    }
    out["rbf_predict_and_jacobian_meets_target"] = (
        out["rbf_predict_and_jacobian_one_point"]["p50_us"] <= 50.0)
    out["train_meets_target"] = out["train_time_s"]["all_three"] <= 120.0
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
