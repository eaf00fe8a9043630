"""The whole node graph: real-time timing and sim-time speed (issue 7 targets). Prints JSON.

* real time, paper profile: control period jitter p99 (target <= 2 ms), sensor-to-command
  latency p99 (target <= 5 ms), from the controller's own diagnostics; default scheduling
  (``--no-realtime``) and SCHED_RR for the control path (``--realtime``, dfls-bench's default
  for real-time runs where permitted; root or CAP_SYS_NICE);
* sim time (lockstep, as fast as possible): sim seconds per wall second of the run phase
  (target >= 20x), with a process per node and composed in one process (--compose), and
  that real and sim time agree (thrust/AFR error ranges side by side).

Every node is its own process on this host (2 cores here, shared). Run on a quiet machine:
these numbers measure the scheduler as much as the code.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path


def bench_run(extra: list[str], domain: int, duration: float) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "m.json"
        env = dict(os.environ, ROS_DOMAIN_ID=str(domain),
                   ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
        proc = subprocess.run([sys.executable, "-m", "dfls_ros.launch", "--no-progress",
                               "--no-record", "--duration", str(duration), "--out",
                               str(Path(tmp) / "run"), "--json", str(out), *extra],
                              env=env, capture_output=True, text=True, timeout=900)
        if proc.returncode != 0:
            raise SystemExit(f"dfls-bench failed:\n{proc.stdout}\n{proc.stderr}")
        return json.loads(out.read_text())


def timing(m: dict) -> dict:
    return {k: m.get(k) for k in ("control_period_jitter_ms", "sensor_to_command_ms",
                                  "period_start_delay_ms", "step_ms", "scheduling")}


def steal_ticks() -> int:
    """CPU time the hypervisor gave to other guests (field 8 of /proc/stat's cpu line)."""
    try:
        with open("/proc/stat") as f:
            return int(f.readline().split()[8])
    except (OSError, IndexError, ValueError):
        return -1


def real_time(extra: list[str], domain: int, duration: float, repeats: int) -> dict:
    """``repeats`` runs (the tails of one run on a shared host are noisy); each run's timing,
    the median over runs of each p99, the tracking errors of the first."""
    runs, first = [], None
    for _ in range(repeats):
        s0 = steal_ticks()
        m = bench_run(extra, domain, duration)
        runs.append({**timing(m), "steal_ticks": steal_ticks() - s0})
        first = first or m
    med = {k: statistics.median(r[k]["p99"] for r in runs)
           for k in ("control_period_jitter_ms", "sensor_to_command_ms", "period_start_delay_ms")}
    keys = ("thrust_rel_err_pct", "afr_rel_err_pct", "thrust_rmse_kgf", "afr_rmse")
    return {"median_p99_ms": med, "runs": runs, **{k: first[k] for k in keys}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=25.0)
    ap.add_argument("--domain", type=int, default=None,
                    help="ROS_DOMAIN_ID (default: a free one, locked as the tests do)")
    ap.add_argument("--repeats", type=int, default=3, help="real-time runs per scheduling")
    ap.add_argument("--smoke", action="store_true",
                    help="tiny run (3 s; one real-time run, composed sim time; SCHED_RR and "
                         "sim time per process skipped) to check that the benchmark works")
    a = ap.parse_args()
    if a.smoke:
        a.duration, a.repeats = 3.0, 1
    lock = None
    if a.domain is None:
        sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "test"))
        from domain_lock import acquire_domain

        lock = acquire_domain()
        a.domain = lock.domain_id
    try:
        report(a)
    finally:
        if lock is not None:
            lock.release()


def report(a: argparse.Namespace) -> None:
    rt = real_time(["--no-realtime"], a.domain, a.duration, a.repeats)
    rr = (real_time(["--realtime"], a.domain, a.duration, a.repeats)
          if os.geteuid() == 0 and not a.smoke else None)
    st = None if a.smoke else bench_run(["--sim-time", "--max-speed"], a.domain, a.duration)
    sc = bench_run(["--sim-time", "--max-speed", "--compose"], a.domain, a.duration)
    keys = ("thrust_rel_err_pct", "afr_rel_err_pct", "thrust_rmse_kgf", "afr_rmse")
    print(json.dumps({
        "smoke": a.smoke,
        "duration_s": a.duration,
        "targets": {"jitter_p99_ms": 2.0, "latency_p99_ms": 5.0, "sim_time_factor": 20.0},
        "real_time_default_scheduling": rt,
        "real_time_sched_rr": rr,
        "sim_time_process_per_node": None if st is None else {
            "sim_s": st["duration_s"], "wall_s": st["wall_s"],
            "realtime_factor": st["duration_s"] / st["wall_s"],
            **{k: st[k] for k in keys},
        },
        "sim_time_composed": {
            "sim_s": sc["duration_s"], "wall_s": sc["wall_s"],
            "realtime_factor": sc["duration_s"] / sc["wall_s"],
            **{k: sc[k] for k in keys},
        },
        "cpu_count": os.cpu_count(),
        "load_average_1min": os.getloadavg()[0],
    }, indent=2, default=float))


if __name__ == "__main__":
    main()
