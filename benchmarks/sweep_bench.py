"""dfls-sweep on Dask: speed-up of 2 workers over 1, per-run overhead, scheduler cost per task.

Campaign: 200 runs of the take-off profile (AMPC, seeds 0..199), batched as dfls-sweep does.

- ``closed_loop_s``: one run in this process with a warm cache (the same worker code, no Dask;
  mean over a subset of the seeds), i.e. the closed loop itself;
- ``workers_1`` / ``workers_2``: the campaign on a LocalCluster of 1 / 2 worker processes,
  workers warmed first (their one-off start-up, imports + fan maps, is reported apart);
- ``overhead_pct``: 1 worker's campaign wall time over ``n x closed_loop_s``, minus 100 %
  (targets: speed-up >= 1.8, overhead <= 5 %);
- ``in_worker_pct``: the runs' own wall times (measured in the workers) over the campaign's
  wall time x workers: the share of the workers' time spent in runs, measured in the same
  period (robust to other load on the machine, unlike the two separate timings above);
- ``scheduler_ms_per_task``: wall time per no-op task over 400 tasks on the 2-worker cluster.

Prints one strict JSON document; ``--smoke``: 6 runs of 2 s, a few seconds.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

TARGET_SPEEDUP = 1.8
TARGET_OVERHEAD_PCT = 5.0


def _noop(x: int) -> int:
    return x


def _warm(campaign) -> float:
    from dfls_ros.sweep.worker import run_one

    t0 = time.perf_counter()
    run_one(campaign.runs[0], campaign.resources)
    return time.perf_counter() - t0


def _on_cluster(campaign, workers: int, out: Path, n_noop: int) -> dict:
    from dfls_ros.sweep.engine import dask_client, run_campaign

    t0 = time.perf_counter()
    with dask_client(None, workers) as client:
        started = time.perf_counter() - t0
        warm = client.run(_warm, campaign)
        summary = run_campaign(campaign, out, client, progress=False)
        from dfls_ros.sweep.store import read_table

        in_runs = sum(w for w in read_table(out).column("wall_s").to_pylist() if w)
        res = {"cluster_start_s": started, "worker_warmup_s": max(warm.values()),
               "wall_s": summary["wall_s"], "tasks": summary["tasks"],
               "batch_size": summary["batch_size"], "failed": summary["failed"],
               "ran": summary["ran"],
               "in_worker_pct": 100.0 * in_runs / (summary["wall_s"] * workers)}
        if n_noop:
            client.gather(client.map(_noop, range(20)))  # warm the path
            t1 = time.perf_counter()
            client.gather(client.map(_noop, range(n_noop), pure=False))
            res["scheduler_ms_per_task"] = 1e3 * (time.perf_counter() - t1) / n_noop
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--smoke", action="store_true", help="tiny size, numbers mean nothing")
    ap.add_argument("--runs", type=int, default=200)
    a = ap.parse_args()
    from dfls_ros.sweep.spec import build_campaign
    from dfls_ros.sweep.worker import run_one

    n = 6 if a.smoke else a.runs
    spec = {"name": "bench", "controllers": ["ampc"], "seeds": n,
            "profiles": ["takeoff_preparation"]}
    if a.smoke:
        spec["duration_s"] = 2.0
    doc: dict = {"runs": n, "profile": "takeoff_preparation", "smoke": a.smoke}
    tmp = Path(tempfile.mkdtemp(prefix="sweep_bench_"))
    try:
        campaign = build_campaign(spec)
        doc["worker_warmup_in_process_s"] = _warm(campaign)
        sub = campaign.runs[: (3 if a.smoke else 40)]
        t0 = time.perf_counter()
        for r in sub:
            row = run_one(r, campaign.resources)
            if row["error"]:
                raise RuntimeError(row["error"])
        loop = (time.perf_counter() - t0) / len(sub)
        doc["closed_loop_s"] = loop
        one = _on_cluster(campaign, 1, tmp / "w1", 0)
        two = _on_cluster(campaign, 2, tmp / "w2", 100 if a.smoke else 400)
        doc["workers_1"], doc["workers_2"] = one, two
        doc["speedup_2_over_1"] = one["wall_s"] / two["wall_s"]
        doc["overhead_pct"] = 100.0 * (one["wall_s"] / (n * loop) - 1.0)
        doc["scheduler_ms_per_task"] = two.get("scheduler_ms_per_task")
        doc["targets"] = {"speedup_2_over_1": TARGET_SPEEDUP,
                          "overhead_pct": TARGET_OVERHEAD_PCT}
        doc["met"] = {"speedup": doc["speedup_2_over_1"] >= TARGET_SPEEDUP,
                      "overhead": doc["overhead_pct"] <= TARGET_OVERHEAD_PCT}
    except Exception as exc:  # reported, not raised: the JSON stays one document
        doc["error"] = f"{type(exc).__name__}: {exc}"
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    from dfls_ros.metrics import dumps_strict

    print(dumps_strict(doc))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
