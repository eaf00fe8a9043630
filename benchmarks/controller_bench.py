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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--profile", default="takeoff_preparation")
    ap.add_argument("--controllers", default=DEFAULT)
    ap.add_argument("--out", default=None, help="also write the JSON here")
    a = ap.parse_args(argv)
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
            r = run_closed_loop(a.profile, n, seed, ampc_config=cfg, engine_model=model)
            runs[n].append(r)
    out: dict = {
        "profile": a.profile,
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
