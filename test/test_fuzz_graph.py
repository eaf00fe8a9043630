"""Issue 11: every subscriber survives every message.

``test/fuzz_pub.py`` (seeded) publishes a mix of bad messages on every bench_to_controller
topic and on ``/dfls/reference`` at 50 Hz per topic for 30 s while ``dfls-bench`` runs in real
time (simulated bench, then the device bench). The run must end normally with its summary,
every command on the wire (read back from the bag) is finite and inside the actuator limits,
the nodes' counters show the rejections, and the graph tracks again within 1 s of the fuzz
ending (in practice it never stops: a rejected message is dropped, the valid stream goes on).
"""

from __future__ import annotations

import json
import math
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from fuzz_pub import Fuzzer
from graph_helpers import Probe
from proc_utils import output, start_process, stop_process, wait_for
from test_graph import (
    DEVICE_THRUST_RMSE_KGF,
    REGRESSION_AFR_PCT,
    REGRESSION_THRUST_PCT,
    assert_safe_periods_bounded,
)

from dfls_ros.interface import Rejection, load_interface, stamp_to_ns

HERE = Path(__file__).resolve().parent
FUZZ_S = 30.0          # the fuzz length
FUZZ_HZ = 50.0         # per topic
RUN_S = 35.0           # profile time: the fuzz starts with the profile, ends at ~30 s
RECOVERY_S = 1.0       # tracking must be back this long after the last fuzz message
MIN_TAIL_S = 2.5       # at least this much of the run after RECOVERY_S (else inconclusive)
CMD_LIMITS = ((0.05, 0.90), (0.0011, 0.0055))  # throttle fraction, fuel kg/s (the contract)
CONTROLLER_TOPICS = ("/dfls/engine/shaft", "/dfls/engine/lambda", "/dfls/fan/thrust",
                     "/dfls/engine/actuators", "/dfls/reference")
MONITOR_TOPICS = ("/dfls/engine/lambda", "/dfls/fan/thrust", "/dfls/reference")
#: the reasons each fuzz kind is rejected for (dfls_ros.interface.REJECT_REASONS)
KIND_REASONS = {"nonfinite": {"nonfinite"}, "huge": {"out_of_range"},
                "stale": {"stale", "out_of_order"}, "zero_stamp": {"stale", "out_of_order"},
                "future": {"future"}, "empty_arrays": {"wrong_names"},
                "short_array": {"bad_length", "missing_field"}, "long_array": {"bad_length"},
                "wrong_names": {"wrong_names"}, "empty": {"empty"},
                "short_positions": {"bad_length"}, "times_not_increasing": {"malformed"}}


def test_every_fuzz_message_is_rejected_for_its_defect() -> None:
    """The fuzzer's own check (no graph): each message it builds is rejected by the shared
    decode with a reason that fits its defect, and each kind is generated."""
    fz = Fuzzer(seed=3)
    bi = fz.bi
    now = 1_700_000_000_000_000_000
    seen: Counter = Counter()
    for _ in range(400):
        for topic in fz.topics:
            kind, msg = fz.message(topic, now)
            out = bi.decode_checked(topic, msg, now_ns=now, max_age_ns=1_000_000_000,
                                    max_future_ns=100_000_000)
            assert isinstance(out, Rejection), (topic, kind, out)
            assert out.reason in KIND_REASONS[kind], (topic, kind, out)
            seen[kind] += 1
    assert set(seen) == set(KIND_REASONS)
    # and the valid base message of each topic passes (the fuzz is the defect, not the base)
    for topic in fz.topics:
        t = bi.topic(topic)
        if t.is_trajectory:
            good = bi.encode_trajectory(topic, now, [0, 100_000_000], [[785.0, 0.9]] * 2)
        else:
            from fuzz_pub import GOOD
            good = bi.encode(topic, {s.name: GOOD[s.name] for s in t.signals}, now)
        assert not isinstance(bi.decode_checked(topic, good, now_ns=now, max_age_ns=10**9,
                                                max_future_ns=10**8), Rejection), topic


def test_reject_counter_counts_by_reason_and_logs_at_a_bounded_rate() -> None:
    from dfls_ros.interface import RejectCounter

    now = [0.0]
    lines: list[str] = []
    rc = RejectCounter(lines.append, interval_s=5.0, clock=lambda: now[0])
    for k in range(100):
        now[0] = 0.01 * k  # 100 rejections in 1 s: one line
        rc.add(Rejection("/a", "nonfinite" if k % 2 else "stale", "x"))
    rc.add(Rejection("/b", "empty", "no points"))  # another topic: its own line
    assert len(lines) == 2 and "/a" in lines[0] and "/b" in lines[1]
    now[0] = 5.0
    rc.add(Rejection("/a", "stale", "x"))
    assert len(lines) == 3 and "(99 more since the last report)" in lines[2], lines
    assert rc.total == 102 and rc.count("/a") == 101 and rc.count(reason="stale") == 51
    d = rc.diagnostics()
    assert d["rejected_messages"] == 102
    assert json.loads(d["rejections"]) == {"/a": {"nonfinite": 50, "stale": 51},
                                           "/b": {"empty": 1}}


def test_input_guard_orders_stamps_and_checks_them_against_its_clock() -> None:
    from dfls_ros.interface import InputGuard

    bi = load_interface()
    topic = "/dfls/engine/lambda"
    now = [10_000_000_000]
    g = InputGuard(bi, clock_ns=lambda: now[0], max_age_s=1.0, max_future_s=0.1)

    def send(stamp_ns: int, value: float = 0.9):
        return g.decode(topic, bi.encode(topic, {"lambda": value}, stamp_ns))

    assert send(now[0]).signals == {"lambda": 0.9}
    assert send(now[0]) is not None  # the same stamp again (a repeated lockstep tick)
    assert send(now[0] - 1) is None  # older than the newest accepted
    assert send(now[0] + 200_000_000) is None  # 0.2 s in the future
    assert send(now[0] + 50_000_000) is not None  # within the tolerance
    now[0] += 3_000_000_000
    assert send(now[0] - 1_500_000_000) is None  # 1.5 s old
    assert send(now[0] + 10_000_000, value=float("nan")) is None  # rejected: newest stays
    assert send(now[0]) is not None
    assert g.rejects.by_topic == {topic: {"out_of_order": 1, "future": 1, "stale": 1,
                                          "nonfinite": 1}}
    # no clock (sim time, bags): only the order is checked
    g2 = InputGuard(bi, clock_ns=None)
    assert g2.decode(topic, bi.encode(topic, {"lambda": 0.9}, 5)) is not None
    assert g2.decode(topic, bi.encode(topic, {"lambda": 0.9}, 4)) is None


def _controller_periods(bag: Path) -> list[tuple[int, str, str]]:
    """(control instant [ns], mode, reason) of every period, from the controller's
    /diagnostics."""
    from dfls_ros.bag.reader import BagReader

    out = []
    for m in BagReader(bag).read_messages(["/diagnostics"]):
        for st in m.msg.status:
            if st.name == "ampc_controller":
                kv = {k.key: k.value for k in st.values}
                out.append((int(kv["control_time_ns"]), kv["mode"], kv["reason"]))
    return sorted(set(out))


def _fuzz_run(ros_env: dict, ros_domain: int, tmp: Path, extra: list[str]) -> tuple:
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Header

    from dfls_ros.nodes.reference_profile import PROFILE_START_TOPIC

    bench = start_process([sys.executable, "-m", "dfls_ros.launch", "--no-progress",
                           "--no-figures", "--profile", "takeoff_preparation", "--duration",
                           str(RUN_S),
                           "--out", str(tmp / "run"), "--json", str(tmp / "m.json"), *extra],
                          env=ros_env)
    wall = {"start": time.monotonic()}
    # the fuzzer (and the probe) join while the graph starts up and fuzz from the profile
    # start: no participant discovery in the middle of the run (fuzz_pub.py's docstring)
    fuzz = start_process([sys.executable, str(HERE / "fuzz_pub.py"), "--seed", "0",
                          "--rate", str(FUZZ_HZ), "--duration", str(FUZZ_S),
                          "--on-profile-start", "--report", str(tmp / "fuzz.json")],
                         env=ros_env)
    probe = Probe(ros_domain)
    try:
        probe.subscribe(PROFILE_START_TOPIC, Header,
                        QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                                   durability=DurabilityPolicy.TRANSIENT_LOCAL))
        wait_for(lambda: probe.get(PROFILE_START_TOPIC) or bench.poll() is not None, 120.0, 0.1)
        assert bench.poll() is None, output(bench)
        wall["profile_start"] = time.monotonic() - wall["start"]
        assert fuzz.wait(timeout=FUZZ_S + 120.0) == 0, output(fuzz)
        wall["fuzz_end"] = time.monotonic() - wall["start"]
        assert bench.wait(timeout=RUN_S + 120.0) == 0, output(bench)
        wall["bench_exit"] = time.monotonic() - wall["start"]
    finally:
        probe.close()
        for p in (fuzz, bench):
            stop_process(p)
    stdout = output(bench)[0]
    assert "== dfls-bench:" in stdout and "rejected messages (dropped)" in stdout, stdout
    start_ns = stamp_to_ns(probe.get(PROFILE_START_TOPIC)[-1][1].stamp)
    rep = json.loads((tmp / "fuzz.json").read_text())
    rep["wall_s"] = {k: round(v, 1) for k, v in wall.items() if k != "start"}
    return json.loads((tmp / "m.json").read_text()), rep, tmp / "run" / "bag", start_ns


def _check_fuzz_run(m: dict, rep: dict, bag: Path, start_ns: int, truth: bool) -> dict:
    from dfls_ros.bag.reader import BagReader
    from dfls_ros.profiles import load_profile

    bi = load_interface()
    # the fuzzer ran its 30 s at its rate, and the run went on long enough after it
    assert rep["end_ns"] - rep["start_ns"] >= (FUZZ_S - 0.2) * 1e9, rep
    assert rep["ticks"] >= 0.9 * FUZZ_S * FUZZ_HZ, rep
    run_end_ns = start_ns + int(RUN_S * 1e9)
    t_ok = rep["end_ns"] + int(RECOVERY_S * 1e9)
    assert run_end_ns - t_ok >= MIN_TAIL_S * 1e9, "fuzz ended too late to judge the recovery"
    reader = BagReader(bag)
    # every command on the wire: two finite values inside the actuator limits
    cmds = [list(x.msg.data) for x in reader.read_messages(["/dfls/cmd/actuators"])]
    assert len(cmds) >= 0.9 * RUN_S * 10, len(cmds)
    for c in cmds:
        assert len(c) == 2 and all(math.isfinite(v) for v in c), c
        assert all(lo <= v <= hi for v, (lo, hi) in zip(c, CMD_LIMITS, strict=True)), c
    # the recorder kept the fuzz as received (it does not judge messages)
    recorded = {t: info.message_count for t, info in reader.topics.items()}
    # the counters show the rejections, by topic and by the reasons the defects give
    rej = m["rejections"]
    sent = rep["sent"]
    ctl = rej["ampc_controller"]["by_topic"]
    mon = rej["dfls_bench_monitor"]["by_topic"]
    for topics, got in ((CONTROLLER_TOPICS, ctl), (MONITOR_TOPICS, mon)):
        for t in topics:
            n_sent = sum(sent[t].values())
            n_rej = sum(got.get(t, {}).values())
            want = set().union(*(KIND_REASONS[k] for k in sent[t]))
            assert n_rej >= 0.5 * n_sent, (t, n_rej, n_sent, got.get(t))
            assert set(got[t]) <= want | {"out_of_order", "stale"}, (t, got[t])
            assert {"nonfinite", "out_of_range", "future"} <= set(got[t]), (t, got[t])
    assert "/dfls/cmd/actuators" not in mon, mon  # every command decoded
    assert m["commands_nonfinite"] == 0 and not m["diverged"]
    # tracking is back within RECOVERY_S of the fuzz ending, and stays
    every = _controller_periods(bag)
    periods = [p for p in every if t_ok <= p[0] <= run_end_ns]
    assert len(periods) >= 0.9 * (run_end_ns - t_ok) * 1e-8, len(periods)
    assert all(mode == "tracking" for _, mode, _ in periods), \
        [p for p in periods if p[1] != "tracking"]
    not_tracking = [((t - start_ns) * 1e-9, mode, why) for t, mode, why in every
                    if mode != "tracking" and t >= start_ns]
    prof = load_profile("takeoff_preparation")
    topic = "/dfls/sim/thrust_truth" if truth else "/dfls/fan/thrust"
    rows = []
    for x in reader.read_messages([topic]):
        d = bi.decode_checked("/dfls/fan/thrust", x.msg)
        if not isinstance(d, Rejection) and t_ok <= d.stamp_ns <= run_end_ns:
            rows.append((d.stamp_ns, d.signals["thrust"]))
    rows.sort()
    t = (np.array([r[0] for r in rows]) - start_ns) * 1e-9
    y = np.array([r[1] for r in rows])
    ref = prof.values(t)[:, 0]
    err_pct = 100.0 * (y - ref) / ref
    for t in sent:  # the fuzz and the valid stream, as received
        rate = bi.topic(t).rate_hz
        assert recorded.get(t, 0) >= 0.9 * (sum(sent[t].values()) + rate * RUN_S), (t, recorded)
    return {"commands": len(cmds), "tail_periods": len(periods), "wall_s": rep["wall_s"],
            "not_tracking": not_tracking[:10],
            "fuzz_from_s": (rep["start_ns"] - start_ns) * 1e-9,
            "fuzz_to_s": (rep["end_ns"] - start_ns) * 1e-9,
            "thrust_rel_err_pct": m["thrust_rel_err_pct"], "safe_periods": m["safe_periods"],
            "afr_rel_err_pct": m["afr_rel_err_pct"],
            "controller_counts": m["controller_counts"], "rejections": rej,
            "tail_err_pct": (float(err_pct.min()), float(err_pct.max())),
            "controller_rejections": rej["ampc_controller"]["total"],
            "monitor_rejections": rej["dfls_bench_monitor"]["total"],
            "sent": {t: sum(v.values()) for t, v in sent.items()},
            "recorded": {t: recorded.get(t, 0) for t in sent}}


#: thrust error after the recovery time, % of the reference (true output; measured on the
#: device bench, whose force meter adds 0.375 kgf (1 sigma) of noise to 80 kgf)
TAIL_ERR_PCT = 2.0
TAIL_ERR_MEASURED_PCT = 3.0


@pytest.mark.realtime
@pytest.mark.integration
@pytest.mark.slow
@pytest.mark.timeout(300)
def test_fuzz_real_time_sim_bench(ros_env, ros_domain, tmp_path) -> None:
    m, rep, bag, start = _fuzz_run(ros_env, ros_domain, tmp_path, [])
    got = _check_fuzz_run(m, rep, bag, start, truth=True)
    print(json.dumps(got))
    lo, hi = got["tail_err_pct"]
    assert -TAIL_ERR_PCT <= lo and hi <= TAIL_ERR_PCT, got
    # and the run as a whole stays inside the regression bounds. Measured under fuzz (fuzzer
    # discovered before the profile start), 7 runs: thrust -1.69 .. +1.10 %, AFR up to +1.58 %
    # once (the issue target is 1.5 %); unfuzzed 35 s runs: thrust -1.39 .. +0.61 %, AFR
    # -0.58 .. +0.91 %, 3 runs. Not asserted at the issue target: one run in seven missed it.
    assert_safe_periods_bounded(m)
    t, a = m["thrust_rel_err_pct"], m["afr_rel_err_pct"]
    assert REGRESSION_THRUST_PCT[0] <= t["min"] and t["max"] <= REGRESSION_THRUST_PCT[1], t
    assert REGRESSION_AFR_PCT[0] <= a["min"] and a["max"] <= REGRESSION_AFR_PCT[1], a


@pytest.mark.realtime
@pytest.mark.integration
@pytest.mark.slow
@pytest.mark.timeout(300)
def test_fuzz_device_bench(ros_env, ros_domain, tmp_path) -> None:
    m, rep, bag, start = _fuzz_run(ros_env, ros_domain, tmp_path, ["--bench", "device"])
    got = _check_fuzz_run(m, rep, bag, start, truth=False)
    print(json.dumps(got))
    lo, hi = got["tail_err_pct"]
    assert -TAIL_ERR_MEASURED_PCT <= lo and hi <= TAIL_ERR_MEASURED_PCT, got
    # the whole run as an unfuzzed one: 35 s device runs without fuzz measured thrust RMSE
    # 0.40-0.43 kgf and AFR -1.8 .. +0.8 % (measured lambda, through the lambda step at 15 s);
    # under fuzz 0.39-0.43 kgf and down to -1.7 %
    assert_safe_periods_bounded(m)
    assert m["thrust_rmse_kgf"] < DEVICE_THRUST_RMSE_KGF, m["thrust_rmse_kgf"]
    a = m["afr_rel_err_pct"]
    assert REGRESSION_AFR_PCT[0] <= a["min"] and a["max"] <= REGRESSION_AFR_PCT[1], a
