"""The whole graph in lockstep sim time (issues 7 and 11): one pair of runs, checked for
tracking, repeatability, lossless recording and analysis = run.

The pair: the paper profile (take-off preparation, 25 s, seed 0) through ``dfls-bench
--sim-time --max-speed``, recorded, once with a process per node (``"a"``) and once composed
(``--compose``), beside a CPU hog (the lockstep must not depend on load: the hog keeps a
runnable competitor on every idle cycle; at nice 19 it takes little from the other tests that
``make test`` runs beside it, which load the host as well). Made once per module; every test
checks another property.

* Tracking: the closed loop through the graph meets the issue target, and never leaves the
  regression bounds of docs/control_report.md.
* Repeatability: identical plant trajectories and commands in both runs, and identical bags:
  the (topic, log time, payload) sequences of every ``/dfls/`` topic. Bit-exact comparison is
  right here: the same machine and the same code, and in lockstep every payload is a
  deterministic function of the seed (the middleware's timing can reorder deliveries, never
  change what is computed).
* Lossless recording (the recorder takes part in the lockstep): per tick, the samples,
  reference, command, prediction and acknowledgements the graph publishes in that tick, each
  logged at the tick of its publication; checked independently of the recorder's accounting.
* Analysis = run: summary.json is strict JSON without wall-clock figures, and dfls-analyze of
  the bag gives the summary's keys and values (1e-9).
"""

from __future__ import annotations

import collections
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from bag_helpers import assert_close_tree
from domain_lock import acquire_domain
from proc_utils import start_process, stop_process
from test_graph import (
    AFR_BOUND_PCT,
    REGRESSION_AFR_PCT,
    REGRESSION_THRUST_PCT,
    THRUST_BOUND_PCT,
)

from dfls_ros.analysis import analyze
from dfls_ros.bag import BagReader
from dfls_ros.bag.recorder import recorded_sequence
from dfls_ros.metrics import WALL_CLOCK_KEYS, dumps_strict

pytestmark = [pytest.mark.integration, pytest.mark.slow, pytest.mark.timeout(600)]

RUNS = {"a": [], "composed": ["--compose"]}
STEP_NS = 100_000_000      # sim_clock step = control period
SAMPLE_NS = 50_000_000     # engine_sim's 20 Hz samples (two per tick)
SAMPLE_TOPICS = ("/dfls/engine/shaft", "/dfls/engine/lambda", "/dfls/engine/actuators",
                 "/dfls/engine/manifold_pressure", "/dfls/sim/fan_shaft", "/dfls/sim/truth",
                 "/dfls/fan/thrust", "/dfls/sim/thrust_truth")
ACKING = ["engine_sim", "mcap_recorder", "reference_profile"]
#: a CPU hog at default scheduling (a realtime test's SCHED_RR is not inherited), nice 19
HOG = ("import os; os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0)); os.nice(19)"
       "\nwhile 1: pass")


class Run:
    """One finished dfls-bench run: its directory, summary (``--json``) and stdout."""

    def __init__(self, out: Path, metrics: dict, stdout: str) -> None:
        self.out, self.metrics, self.stdout = out, metrics, stdout
        self.bag = out / "bag"

    def signals(self) -> dict[str, np.ndarray]:
        with np.load(self.out / "signals.npz") as z:
            return {k: z[k] for k in z.files}


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Run]:
    tmp = tmp_path_factory.mktemp("simtime")
    lock = acquire_domain()
    env = dict(os.environ, ROS_DOMAIN_ID=str(lock.domain_id),
               ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", PYTHONUNBUFFERED="1")
    hog = start_process([sys.executable, "-c", HOG])
    out = {}
    try:
        for name, extra in RUNS.items():
            p = subprocess.run([sys.executable, "-m", "dfls_ros.launch", "--no-progress",
                                "--sim-time", "--max-speed", "--out", str(tmp / name),
                                "--json", str(tmp / f"{name}.json"), *extra],
                               env=env, capture_output=True, text=True, timeout=300)
            assert p.returncode == 0, f"dfls-bench {extra} failed:\n{p.stdout}\n{p.stderr}"
            out[name] = Run(tmp / name, json.loads((tmp / f"{name}.json").read_text()),
                            p.stdout)
    finally:
        stop_process(hog, timeout=5)
        lock.release()
    return out


# ---------------------------------------------------------------------------- tracking
def test_sim_time_run_meets_the_issue_target(runs) -> None:
    for name, run in runs.items():
        m = run.metrics
        t, a = m["thrust_rel_err_pct"], m["afr_rel_err_pct"]
        assert -THRUST_BOUND_PCT <= t["min"] and t["max"] <= THRUST_BOUND_PCT, (name, t)
        assert -AFR_BOUND_PCT <= a["min"] and a["max"] <= AFR_BOUND_PCT, (name, a)
        lo, hi = REGRESSION_THRUST_PCT
        assert lo <= t["min"] and t["max"] <= hi
        lo, hi = REGRESSION_AFR_PCT
        assert lo <= a["min"] and a["max"] <= hi
        assert m["safe_periods"] == 0 and not m["diverged"] and m["fallbacks"] == 0, name


# ---------------------------------------------------------------------------- repeatability
def test_trajectories_and_commands_are_identical(runs) -> None:
    s0, s1 = (runs[k].signals() for k in RUNS)
    n = 501  # 25 s at 20 Hz (a run may hold one more sample taken while stopping)
    assert s0["truth"].shape[0] >= n and s1["truth"].shape[0] >= n
    assert np.array_equal(s0["truth"][:n], s1["truth"][:n])
    # commands carry no stamp; a repeated lockstep tick may resend one: compare them with
    # consecutive repeats collapsed (the same rule for both runs)
    c0, c1 = (c[np.r_[True, np.any(np.diff(c, axis=0) != 0, axis=1)]]
              for c in (s0["commands"], s1["commands"]))
    assert len(c0) > 200 and np.array_equal(c0[:200], c1[:200])


def _first_difference(x: list, y: list) -> str:
    for i, (p, q) in enumerate(zip(x, y, strict=False)):
        if p != q:
            return f"message {i}: {p[:2]} vs {q[:2]}"
    return f"lengths {len(x)} vs {len(y)}"


def test_same_seed_gives_identical_bags_with_or_without_compose(runs) -> None:
    seqs = {k: recorded_sequence(v.bag) for k, v in runs.items()}
    ticks = runs["a"].metrics["duration_s"] * 1e9 / STEP_NS
    assert len(seqs["a"]) > 20 * ticks  # ~22 messages per tick
    assert seqs["composed"] == seqs["a"], _first_difference(seqs["a"], seqs["composed"])


# ---------------------------------------------------------------------------- lossless
def _stamp(data: bytes) -> int:
    """header.stamp of a CDR message whose first field is a std_msgs/Header."""
    return (int.from_bytes(data[4:8], "little", signed=True) * 1_000_000_000
            + int.from_bytes(data[8:12], "little"))


def _frame_id(data: bytes) -> str:
    n = int.from_bytes(data[12:16], "little")
    return data[16:16 + n - 1].decode()


@pytest.mark.parametrize("name", list(RUNS))
def test_every_tick_is_complete_and_logged_at_its_publication(runs, name) -> None:
    """Per tick t (log time t): both 20 Hz samples of (t - 0.1 s, t] on every sample topic, one
    reference preview stamped t, one command, the prediction for t once tracking, and the
    acknowledgements of t; nothing off the tick grid; the recorder reports no loss."""
    run = runs[name]
    by = collections.defaultdict(list)
    for topic, log, data in recorded_sequence(run.bag):
        assert log % STEP_NS == 0, f"{topic}: log time {log} off the tick grid"
        by[(topic, log)].append(data)
    last = int(round(run.metrics["duration_s"] * 1e9))
    predicting = False
    for t in range(0, last + 1, STEP_NS):
        want = [0] if t == 0 else [t - SAMPLE_NS, t]
        for topic in SAMPLE_TOPICS:
            got = sorted(_stamp(d) for d in by[(topic, t)])
            assert got == want, f"{topic} at tick {t}: stamps {got}"
        assert [_stamp(d) for d in by[("/dfls/reference", t)]] == [t], f"reference at {t}"
        assert len(by[("/dfls/cmd/actuators", t)]) == 1, f"command at tick {t}"
        pred = [_stamp(d) for d in by[("/dfls/controller/prediction", t)]]
        predicting = predicting or bool(pred)
        assert pred == ([t] if predicting else []), f"prediction at tick {t}: {pred}"
        acks = by[("/dfls/sim/ready", t)]
        assert sorted(_frame_id(d) for d in acks) == ACKING, f"acks at tick {t}"
        assert {_stamp(d) for d in acks} == {t}
    assert predicting
    assert len(by[("/dfls/sim/profile_start", 0)]) == 1
    beyond = [k for k in by if k[1] > last]
    assert not beyond, f"messages after the last tick: {beyond[:5]}"
    custom = BagReader(run.bag).custom_data
    assert custom["recorder_lost_messages"] == "0", custom.get("recorder_lost_by_topic")


# ---------------------------------------------------------------------------- analysis = run
@pytest.mark.parametrize("name", list(RUNS))
def test_summary_is_strict_json_and_the_analysis_of_its_bag(runs, name) -> None:
    run = runs[name]
    assert "n/a (sim time)" in run.stdout and "jitter  p50" not in run.stdout

    def reject(const: str):
        raise ValueError(f"non-standard JSON constant {const}")

    summary = json.loads((run.out / "summary.json").read_text(), parse_constant=reject)
    assert not set(WALL_CLOCK_KEYS) & set(summary)
    assert summary["n_samples"] > 50 and "analysis_error" not in summary
    # the sim-time summary is the lossless bag's (the monitor is outside the lockstep), and
    # every tick was acknowledged (else the run would not be repeatable)
    assert summary["summary_source"] == "bag"
    assert summary["lockstep"]["ack_timeouts"] == 0 and summary["lockstep"]["repeatable"]
    assert summary["lockstep"]["ticks"] >= 50
    got = json.loads(dumps_strict(analyze(run.bag).metrics))
    got.pop("measured")
    assert got["outputs"] == "true plant output"
    assert_close_tree(got, {k: summary[k] for k in got})
    # the run's own analysis: the report with its figures (the default; --no-figures skips
    # them, test_replay.py)
    figures = summary["figures"]
    for key in ("tracking", "timing", "report"):
        assert Path(figures[key]).stat().st_size > (10_000 if key != "report" else 500), key
    assert "![tracking](tracking.png)" in Path(figures["report"]).read_text()
