"""Benchmark of lossless, repeatable sim-time recording (issue 11); prints one JSON document.

``--runs`` (default 10) ``dfls-bench --sim-time --max-speed`` runs, ``--seeds`` (default 2)
seeds in turn, alternately with a process per node and composed (``--compose``), all while
two CPU hogs (``python -c 'while True: pass'``) run beside them. Reported:

* ``messages_lost`` (target 0): per run, the recorder's own count (``recorder_lost_messages``
  in the bag's metadata) and an independent one: what the lockstep graph publishes per tick
  (two 20 Hz samples on each sample topic, one reference preview, one command, the three
  acknowledgements) minus what the bag holds, logged at that tick;
* ``distinct_digests_per_seed`` (target 1): SHA-256 of the bag's (topic, log time, payload)
  sequence over every ``/dfls/`` topic (:func:`dfls_ros.bag.recorder.sequence_digest`);
* ``analysis_vs_summary_max_abs_diff`` (target <= 1e-9): max |dfls-analyze's run metrics -
  the run's summary.json| over the numeric keys both have (nested keys flattened);
* wall time of each run's lockstep phase (``wall_s``) and sim_clock's repeated ticks.

Usage: ``python benchmarks/sim_recording_bench.py [--runs N] [--seeds K] [--profile P]
[--duration S] [--smoke]`` (``--smoke``: two 2 s runs of one seed, no hogs; numbers mean nothing).
"""

from __future__ import annotations

import argparse
import collections
import json
import math
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "test"))

STEP_NS = 100_000_000
SAMPLE_NS = 50_000_000
SAMPLE_TOPICS = ("/dfls/engine/shaft", "/dfls/engine/lambda", "/dfls/engine/actuators",
                 "/dfls/engine/manifold_pressure", "/dfls/sim/fan_shaft", "/dfls/sim/truth",
                 "/dfls/fan/thrust", "/dfls/sim/thrust_truth")
ACKS = 3  # engine_sim, reference_profile, mcap_recorder


def _stamp(data: bytes) -> int:
    return (int.from_bytes(data[4:8], "little", signed=True) * 1_000_000_000
            + int.from_bytes(data[8:12], "little"))


def missing_per_tick(seq: list[tuple[str, int, bytes]], duration_s: float) -> int:
    """Messages the lockstep graph publishes per tick that the bag lacks at that tick."""
    by = collections.defaultdict(list)
    for topic, log, data in seq:
        by[(topic, log)].append(data)
    missing = 0
    for t in range(0, int(round(duration_s * 1e9)) + 1, STEP_NS):
        want = {0} if t == 0 else {t - SAMPLE_NS, t}
        for topic in SAMPLE_TOPICS:
            missing += len(want - {_stamp(d) for d in by[(topic, t)]})
        missing += int(t not in {_stamp(d) for d in by[("/dfls/reference", t)]})
        missing += max(0, 1 - len(by[("/dfls/cmd/actuators", t)]))
        missing += max(0, ACKS - len(by[("/dfls/sim/ready", t)]))
    return missing


def _flatten(d: Any, prefix: str = "") -> dict[str, float]:
    out: dict[str, float] = {}
    if isinstance(d, dict):
        for k, v in d.items():
            out.update(_flatten(v, f"{prefix}{k}."))
    elif isinstance(d, (int, float)) and not isinstance(d, bool):
        out[prefix[:-1]] = float(d)
    return out


def analysis_vs_summary(run_dir: Path) -> tuple[float | None, int, str | None]:
    """(max abs difference, keys compared, why None) between dfls-analyze's run metrics of
    the bag and the run's summary.json."""
    try:
        from dfls_ros.analysis.report import analyze
    except ImportError as exc:
        return None, 0, f"dfls-analyze not importable: {exc}"
    summary = json.loads((run_dir / "summary.json").read_text())
    metrics = dict(analyze(run_dir / "bag").metrics)
    metrics.pop("measured", None)
    a, s = _flatten(metrics), _flatten(summary)
    keys = sorted(set(a) & set(s))
    if not keys:
        return None, 0, "no numeric key in both the analysis and the summary"
    diffs = [abs(a[k] - s[k]) for k in keys
             if not (math.isnan(a[k]) and math.isnan(s[k]))]
    bad = [k for k in keys if math.isnan(a[k]) != math.isnan(s[k])]
    if bad:
        return math.inf, len(keys), f"NaN in one only: {bad[:5]}"
    return (max(diffs) if diffs else 0.0), len(keys), None


def bench_run(out: Path, seed: int, compose: bool, profile: str, duration: float,
              env: dict[str, str]) -> dict[str, Any]:
    from dfls_ros.bag import BagReader
    from dfls_ros.bag.recorder import recorded_sequence, sequence_digest

    args = [sys.executable, "-m", "dfls_ros.launch", "--no-progress", "--no-figures", "--sim-time",
            "--max-speed", "--profile", profile, "--duration", str(duration), "--seed",
            str(seed), "--out", str(out)] + (["--compose"] if compose else [])
    t0 = time.monotonic()
    proc = subprocess.run(args, env=env, capture_output=True, text=True, timeout=900)
    res: dict[str, Any] = {"seed": seed, "compose": compose,
                           "total_s": round(time.monotonic() - t0, 1)}
    if proc.returncode != 0:
        res["error"] = f"dfls-bench exited {proc.returncode}: {proc.stderr[-1500:]}"
        return res
    seq = recorded_sequence(out / "bag")
    custom = BagReader(out / "bag").custom_data
    lost = custom.get("recorder_lost_messages")
    res.update(digest=sequence_digest(seq), messages=len(seq),
               recorder_lost=None if lost is None else int(lost),
               missing_per_tick=missing_per_tick(seq, duration),
               wall_s=json.loads((out / "summary.json").read_text()).get("wall_s"))
    logs = out / "logs"
    text = "".join(p.read_text(errors="replace") for p in logs.glob("*.log"))
    m = re.search(r"(\d+) repeated ticks, (\d+) acknowledgement timeouts", text)
    if m:
        res.update(repeated_ticks=int(m.group(1)), ack_timeouts=int(m.group(2)))
    diff, n, why = analysis_vs_summary(out)
    res.update(analysis_vs_summary=diff if diff is None or math.isfinite(diff) else None,
               keys_compared=n)
    if why:
        res["analysis_note"] = why
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--profile", default="takeoff_preparation")
    ap.add_argument("--duration", type=float, default=25.0)
    ap.add_argument("--hogs", type=int, default=2)
    ap.add_argument("--domain", type=int,
                    help="ROS_DOMAIN_ID (default: a free one, locked as the tests do)")
    ap.add_argument("--smoke", action="store_true")
    a = ap.parse_args()
    if a.smoke:
        a.runs, a.seeds, a.duration, a.profile, a.hogs = 2, 1, 2.0, "hover_hold", 0
    lock = None
    env = dict(os.environ, PYTHONUNBUFFERED="1", MPLBACKEND="Agg")
    if a.domain is None:
        from domain_lock import acquire_domain

        lock = acquire_domain()
        a.domain = lock.domain_id
    env.update(ROS_DOMAIN_ID=str(a.domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"],
                             stdin=subprocess.DEVNULL) for _ in range(a.hogs)]
    runs = []
    try:
        with tempfile.TemporaryDirectory(prefix="sim_recording_bench_") as tmp:
            for i in range(a.runs):
                runs.append(bench_run(Path(tmp) / f"run{i}", i % a.seeds, bool(i // a.seeds % 2),
                                      a.profile, a.duration, env))
    finally:
        for h in hogs:
            h.kill()
            h.wait()
        if lock is not None:
            lock.release()
    ok = [r for r in runs if "error" not in r]
    digests = collections.defaultdict(set)
    for r in ok:
        digests[r["seed"]].add(r["digest"])
    diffs = [r["analysis_vs_summary"] for r in ok]
    doc: dict[str, Any] = {
        "smoke": a.smoke, "profile": a.profile, "duration_s": a.duration, "hogs": a.hogs,
        "runs": len(runs), "failed_runs": len(runs) - len(ok),
        "messages_lost": {
            "recorder_reported": sum(r["recorder_lost"] or 0 for r in ok),
            "missing_per_tick": sum(r["missing_per_tick"] for r in ok),
            "target": 0},
        "distinct_digests_per_seed": {str(k): len(v) for k, v in sorted(digests.items())},
        "analysis_vs_summary_max_abs_diff": (max(diffs) if diffs and None not in diffs
                                             else None),
        "analysis_vs_summary_target": 1e-9,
        # sim_clock advancing without an acknowledgement (ack_timeout_s) breaks the lockstep
        # itself (the bench keeps the old command): such runs differ in the graph, not the bag
        "ack_timeouts_total": sum(r.get("ack_timeouts", 0) for r in ok),
        "repeated_ticks_total": sum(r.get("repeated_ticks", 0) for r in ok),
        "per_run": runs,
    }
    if ok and None in diffs:
        doc["analysis_vs_summary_note"] = next((r.get("analysis_note") for r in ok
                                                if r["analysis_vs_summary"] is None), None)
    if len(ok) < len(runs):
        doc["error"] = f"{len(runs) - len(ok)} run(s) failed (see per_run)"
    print(json.dumps(doc, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
