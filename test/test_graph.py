"""The live node graph (issue 7): real processes, real DDS, one isolated domain per test."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from graph_helpers import Probe, start_node
from proc_utils import output, stop_process, wait_for

from dfls_ros.interface import load_interface
from dfls_ros.paths import config_dir

pytestmark = [pytest.mark.timeout(400), pytest.mark.integration, pytest.mark.slow]

IDLE = (0.05, 0.0011)  # throttle fraction, fuel kg/s on the wire
#: issue 4 / 7 targets for the AMPC on the paper profile (true output vs reference, after 2 s)
THRUST_BOUND_PCT = 2.0
AFR_BOUND_PCT = 1.5
#: looser bounds the graph must never leave (the paper's Nc = 3 setting measured -3.2 .. +5.2 %
#: thrust offline; the shipped Nc = 8 setting -1.4 .. +1.7 %, through the graph -1.4 .. +0.6 %)
REGRESSION_THRUST_PCT = (-4.0, 7.0)
REGRESSION_AFR_PCT = (-3.0, 6.0)


def _bench(args: list[str], env: dict[str, str], timeout: float = 300.0) -> dict:
    proc = subprocess.run([sys.executable, "-m", "dfls_ros.launch", "--no-progress",
                           "--no-figures", *args],
                          env=env, capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, f"dfls-bench failed:\n{proc.stdout}\n{proc.stderr}"
    return proc


def _commands_ok(probe: Probe) -> list:
    cmds = [list(m.data) for _, m in probe.get("/dfls/cmd/actuators")]
    for c in cmds:
        assert len(c) == 2 and all(math.isfinite(v) for v in c), c
        assert 0.05 <= c[0] <= 0.90 and 0.0011 <= c[1] <= 0.0055, c
    return cmds


@pytest.mark.realtime
def test_real_time_run_and_contract_matches_live_graph(ros_env, ros_domain, tmp_path) -> None:
    """A real-time bench run of a short profile; meanwhile the live graph is checked against
    config/bench_interface.yaml (every topic, its type, its publisher's QoS)."""
    from proc_utils import start_process
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy

    bench = start_process([sys.executable, "-m", "dfls_ros.launch", "--no-progress",
                           "--profile", "takeoff_preparation", "--duration", "12",
                           "--no-record", "--out", str(tmp_path / "rt"), "--json",
                           str(tmp_path / "rt.json")], env=ros_env)
    probe = Probe(ros_domain)
    try:
        bi = load_interface()
        node = probe.node

        def graph_complete() -> bool:  # every contract topic has its graph-side publisher
            names = dict(node.get_topic_names_and_types())
            return all(t in names and any(i.node_name != "dfls_bench_monitor"
                                          for i in node.get_publishers_info_by_topic(t))
                       for t in bi.topics)

        wait_for(graph_complete, 90.0, 0.2, lambda: f"contract topics missing; bench output:\n"
                 f"{output(bench)}")
        names = dict(node.get_topic_names_and_types())
        for topic in bi.topics.values():
            assert names[topic.name] == [topic.type], topic.name
            infos = node.get_publishers_info_by_topic(topic.name)
            assert infos, f"no publisher on {topic.name}"
            for info in infos:
                if info.node_name == "dfls_bench_monitor":
                    continue
                qos = info.qos_profile
                want_rel = (ReliabilityPolicy.BEST_EFFORT if topic.qos == "sensor"
                            else ReliabilityPolicy.RELIABLE)
                want_dur = (DurabilityPolicy.TRANSIENT_LOCAL if topic.qos == "latched"
                            else DurabilityPolicy.VOLATILE)
                assert qos.reliability == want_rel, (topic.name, info.node_name, qos)
                assert qos.durability == want_dur, (topic.name, info.node_name, qos)
        # no /dfls topic outside the contract except the simulated bench's internals
        extra = [t for t in names if t.startswith("/dfls/") and t not in bi.topics
                 and not t.startswith("/dfls/sim/")]
        assert not extra, f"topics not in the contract: {extra}"
        assert bench.wait(timeout=120) == 0, output(bench)
    finally:
        probe.close()
        stop_process(bench)
    m = json.loads((tmp_path / "rt.json").read_text())
    assert m["mode"] == "real_time" and not m["diverged"] and m["commands_nonfinite"] == 0
    assert_safe_periods_bounded(m)
    assert_tracks(m)
    # engine_sim samples on the control instants' grid, so a period normally runs a few ms
    # after its instant (a sampler off the grid makes it up to one sample period, 50 ms)
    assert m["period_start_delay_ms"]["p50"] < 25.0, m["period_start_delay_ms"]


#: safe periods a real-time run may have, as a fraction of its periods: a sensor stream the
#: shared host stalls for longer than the controller's stale limit (0.3 s) rightly puts the
#: command at the safe state. Measured here (2 cores, load 2-10, SCHED_RR and default
#: scheduling, with and without a CPU hog): 0 in 13 runs of 80-123 periods.
SAFE_PERIOD_FRACTION = 0.02
#: real-time tracking (true output, after 2 s of the 12 s run). SCHED_RR, 5 runs (one under a
#: CPU hog): thrust -1.15 .. +0.61 %, AFR -0.57 .. +0.70 %: the issue target holds. With default
#: scheduling the host's load shows (late periods): 3 runs under a hog at load 9 gave thrust
#: -1.5 .. +0.8 % in the best and -7.8 .. +5.1 % (AFR +5.7 %, 50 late periods) in the worst,
#: outside even the regression bounds that apply there: on such a host use SCHED_RR.
#: the device bench is judged on the measured thrust (its force meter adds 0.375 kgf, 1 sigma):
#: RMSE 0.34-0.46 kgf in 7 runs (SCHED_RR and default, with and without a hog), AFR within
#: -0.99 .. +0.65 %
DEVICE_THRUST_RMSE_KGF = 0.7


def assert_safe_periods_bounded(m: dict) -> None:
    """A few safe periods (<= 2 % of the periods), each blamed on a stale input or reference
    (host stalls), never on an invalid input (the sim-time runs assert zero)."""
    c = m["controller_counts"]
    assert c["periods"] > 50, c
    assert c["invalid_inputs"] == 0, c
    assert m["safe_periods"] <= SAFE_PERIOD_FRACTION * c["periods"], c
    assert m["safe_periods"] <= c["stale_inputs"] + c["reference_faults"], c


def assert_tracks(m: dict) -> None:
    """The issue target under SCHED_RR, the regression bounds under default scheduling."""
    sched_rr = m.get("scheduling") == "SCHED_RR"
    thrust = (-THRUST_BOUND_PCT, THRUST_BOUND_PCT) if sched_rr else REGRESSION_THRUST_PCT
    afr = (-AFR_BOUND_PCT, AFR_BOUND_PCT) if sched_rr else REGRESSION_AFR_PCT
    t, a = m["thrust_rel_err_pct"], m["afr_rel_err_pct"]
    assert thrust[0] <= t["min"] and t["max"] <= thrust[1], (m["scheduling"], t)
    assert afr[0] <= a["min"] and a["max"] <= afr[1], (m["scheduling"], a)


@pytest.mark.realtime
def test_controller_killed_bench_idles_then_restart_resumes(ros_env, ros_domain, tmp_path):
    """SIGKILL the controller: the bench is at idle within the 0.5 s command watchdog (plus one
    sensor period); a restarted controller takes over and the bench leaves idle again."""
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import JointState

    procs = [start_node("engine_sim", ros_env, tmp_path, initial_tps_pct=20.0,
                        initial_fuel_kg_s=0.002),
             start_node("fan_sim", ros_env, tmp_path),
             start_node("reference_profile", ros_env, tmp_path, profile="hover_hold")]
    ctl = start_node("ampc_controller", ros_env, tmp_path, initial_tps_pct=20.0,
                     initial_fuel_kg_s=0.002)
    probe = Probe(ros_domain)
    try:
        probe.subscribe("/dfls/engine/actuators", JointState, qos_profile_sensor_data)

        def applied() -> list[tuple[float, float, float]]:
            return [(t, m.position[0], m.velocity[1]) for t, m in
                    probe.get("/dfls/engine/actuators")]

        def is_idle(s) -> bool:
            return abs(s[1] - IDLE[0]) < 1e-9 and abs(s[2] - IDLE[1]) < 1e-12

        wait_for(lambda: len(applied()) > 0 and not is_idle(applied()[-1])
                 and any(abs(s[1] - 0.20) > 1e-6 for s in applied()), 90.0, 0.1,
                 lambda: f"controller never moved the throttle:\n{output(ctl)}")
        wait_for(lambda: sum(1 for s in applied() if abs(s[1] - 0.20) > 1e-6) > 10, 30.0)
        t_kill = time.monotonic()
        ctl.kill()
        ctl.wait(timeout=10)
        first_idle = wait_for(lambda: next((s for s in applied() if s[0] > t_kill
                                            and is_idle(s)), None), 10.0, 0.02)
        assert first_idle[0] - t_kill <= 0.5 + 0.05 + 0.1  # watchdog + sensor period + slack
        ctl = start_node("ampc_controller", ros_env, tmp_path)
        t_restart = time.monotonic()
        wait_for(lambda: any(s[0] > t_restart and not is_idle(s) for s in applied()), 90.0,
                 0.1, lambda: f"restarted controller did not take over:\n{output(ctl)}")
    finally:
        probe.close()
        for p in [ctl, *procs]:
            stop_process(p)


@pytest.mark.realtime
def test_garbage_on_every_sensor_never_gives_a_bad_command(ros_env, ros_domain, tmp_path):
    """The controller alone, fed NaN/inf/absurd values and stale stamps on every sensor topic:
    every command is finite and inside the actuator limits, and it is the safe state."""
    from diagnostic_msgs.msg import DiagnosticArray
    from std_msgs.msg import Float64MultiArray

    bi = load_interface()
    ref = start_node("reference_profile", ros_env, tmp_path, profile="hover_hold")
    ctl = start_node("ampc_controller", ros_env, tmp_path)
    probe = Probe(ros_domain)
    try:
        probe.subscribe("/dfls/cmd/actuators", Float64MultiArray, bi.qos("/dfls/cmd/actuators"))
        probe.subscribe("/diagnostics", DiagnosticArray, 50)
        signals = {"/dfls/engine/shaft": ("engine_speed", "engine_torque"),
                   "/dfls/engine/lambda": ("lambda",), "/dfls/fan/thrust": ("thrust",),
                   "/dfls/engine/actuators": ("throttle_actual", "fuel_flow_actual")}
        pubs = {t: probe.publisher(t, bi.msg_type(t), bi.qos(t)) for t in signals}
        good = {"engine_speed": 480.0, "engine_torque": 37.0, "lambda": 0.85, "thrust": 785.0,
                "throttle_actual": 0.3, "fuel_flow_actual": 0.003}
        bad_values = [math.nan, math.inf, -math.inf, 1e12, -1e12, -1.0]
        rng = np.random.default_rng(0)
        wait_for(lambda: all(p.get_subscription_count() > 0 for p in pubs.values()), 60.0, 0.1,
                 lambda: f"controller did not subscribe:\n{output(ctl)}")
        t_end = time.monotonic() + 6.0
        while time.monotonic() < t_end:
            now = probe.node.get_clock().now().nanoseconds
            for topic, names in signals.items():
                vals = {n: good[n] for n in names}
                victim = names[int(rng.integers(len(names)))]
                vals[victim] = bad_values[int(rng.integers(len(bad_values)))]
                stamp = now - int(rng.choice([0, 0, 5e9]))  # sometimes 5 s stale
                pubs[topic].publish(bi.encode(topic, vals, stamp))
            time.sleep(0.01)  # paces the injector (20 sets per 0.2 s); not a synchronisation
        cmds = wait_for(lambda: _commands_ok(probe) if len(probe.get(
            "/dfls/cmd/actuators")) >= 20 else None, 30.0)
        assert all(abs(c[0] - IDLE[0]) < 1e-12 and abs(c[1] - IDLE[1]) < 1e-12 for c in cmds)
        levels = [st.level for _, m in probe.get("/diagnostics") for st in m.status
                  if st.name == "ampc_controller"]
        assert levels and all(lv == b"\x02" for lv in levels)
        # the counters: every sensor topic's garbage rejected by the shared decode, by reason
        t_bad = time.monotonic()
        kv = wait_for(lambda: (d := _diag_values(probe, "ampc_controller")) and d[0] > t_bad
                      and d[1], 10.0, 0.05)
        rejections = json.loads(kv["rejections"])
        for topic in signals:
            assert {"nonfinite", "out_of_range"} <= set(rejections[topic]), rejections
        assert "stale" in set().union(*rejections.values()) or "out_of_order" in set().union(
            *rejections.values()), rejections
        # positive control: with valid samples the same controller leaves idle and tracks
        n_before = len(probe.get("/dfls/cmd/actuators"))

        def leaves_idle() -> bool:  # (publishing valid samples at the poll rate)
            now = probe.node.get_clock().now().nanoseconds
            for topic, names in signals.items():
                pubs[topic].publish(bi.encode(topic, {n: good[n] for n in names}, now))
            d = _diag_values(probe, "ampc_controller")
            moved = any(abs(c[0] - IDLE[0]) > 1e-6 for c in _commands_ok(probe)[n_before:])
            return d is not None and d[1]["mode"] == "tracking" and moved

        wait_for(leaves_idle, 30.0, 0.02, lambda: f"no tracking on valid data:\n{output(ctl)}")
    finally:
        probe.close()
        for p in (ctl, ref):
            stop_process(p)


def _diag_values(probe: Probe, name: str) -> tuple[float, dict[str, str]] | None:
    """(receive time, key/values) of the newest /diagnostics status ``name``."""
    for t, m in reversed(probe.get("/diagnostics")):
        for st in m.status:
            if st.name == name:
                return t, {k.key: k.value for k in st.values}
    return None


@pytest.mark.realtime
def test_garbage_commands_are_rejected_by_the_bench(ros_env, ros_domain, tmp_path) -> None:
    """engine_sim follows a valid command (the positive control), rejects NaN/inf/short/long
    commands (counted by reason; the applied input stays) and clamps an out-of-limit one to
    the actuator limits (counted as clamped, not as rejected): the counters tell the two
    apart, and every applied value is finite and inside the limits."""
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray

    bi = load_interface()
    # a long command watchdog: the applied input is the last accepted command all along
    eng = start_node("engine_sim", ros_env, tmp_path, command_timeout_s=60.0)
    probe = Probe(ros_domain)
    try:
        probe.subscribe("/dfls/engine/actuators", JointState, qos_profile_sensor_data)
        probe.subscribe("/diagnostics", DiagnosticArray, 50)
        pub = probe.publisher("/dfls/cmd/actuators", Float64MultiArray,
                              bi.qos("/dfls/cmd/actuators"))
        wait_for(lambda: pub.get_subscription_count() > 0, 60.0, 0.1,
                 lambda: output(eng))

        def counts() -> dict[str, int]:
            d = _diag_values(probe, "engine_sim")
            return {} if d is None else {k: int(d[1][k]) for k in (
                "commands", "rejected_commands", "clamped_commands")}

        def applied_after(t0: float) -> list[tuple[float, float]]:
            return [(m.position[0], m.velocity[1]) for t, m in
                    probe.get("/dfls/engine/actuators") if t > t0]

        def send_and_count(data: list[float], key: str, n: int) -> float:
            pub.publish(Float64MultiArray(data=data))
            wait_for(lambda: counts().get(key) == n, 15.0, 0.05,
                     lambda: f"{key} != {n} after {data}: {counts()}\n{output(eng)}")
            return _diag_values(probe, "engine_sim")[0]

        # positive control: the bench follows a valid command
        t_ok = send_and_count([0.3, 0.002], "commands", 1)
        wait_for(lambda: applied_after(t_ok), 10.0, 0.05)
        assert applied_after(t_ok)[-1] == pytest.approx((0.3, 0.002), abs=1e-12)
        # rejected: the applied input stays at the valid command
        bad = ([math.nan, 0.002], [0.3, math.inf], [0.3], [0.3, 0.002, 1.0])
        for k, data in enumerate(bad, 1):
            t_rej = send_and_count(data, "rejected_commands", k)
        wait_for(lambda: applied_after(t_rej), 10.0, 0.05)
        assert all(u == pytest.approx((0.3, 0.002), abs=1e-12) for u in applied_after(t_rej))
        # clamped: accepted, limited to the actuator limits
        t_cl = send_and_count([5.0, -1.0], "clamped_commands", 1)
        wait_for(lambda: applied_after(t_cl), 10.0, 0.05)
        assert applied_after(t_cl)[-1] == pytest.approx((0.90, 0.0011), abs=1e-12)
        assert counts() == {"commands": 2, "rejected_commands": 4, "clamped_commands": 1}
        kv = _diag_values(probe, "engine_sim")[1]
        assert json.loads(kv["rejections"]) == {
            "/dfls/cmd/actuators": {"bad_length": 2, "nonfinite": 2}}, kv["rejections"]
        for _, m in probe.get("/dfls/engine/actuators"):
            thr, fuel = m.position[0], m.velocity[1]
            assert math.isfinite(thr) and math.isfinite(fuel)
            assert 0.05 <= thr <= 0.90 and 0.0011 <= fuel <= 0.0055
    finally:
        probe.close()
        stop_process(eng)


@pytest.mark.realtime
def test_device_bench_runs_the_graph(ros_env, tmp_path: Path) -> None:
    """The whole graph on the device transport: bench_device (UDP wire protocol, safety
    supervisor) behind the bench_driver lifecycle node, armed by the launcher. It takes free
    UDP ports: the defaults (47810/47811) are held by this test meanwhile, as a user's
    ``make bench ARGS="--bench device"`` or a second run would hold them."""
    import socket

    held = []
    for port in (47810, 47811):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:  # someone else holds it: busy either way
            s.close()
            continue
        held.append(s)
    try:
        _bench(["--bench", "device", "--profile", "takeoff_preparation", "--duration", "8",
                "--no-record", "--out", str(tmp_path / "dev"), "--json",
                str(tmp_path / "d.json")], ros_env)
    finally:
        for s in held:
            s.close()
    m = json.loads((tmp_path / "d.json").read_text())
    assert m["outputs"].startswith("measured") and m["commands_nonfinite"] == 0
    assert not m["diverged"]
    assert_safe_periods_bounded(m)
    assert m["thrust_rmse_kgf"] < DEVICE_THRUST_RMSE_KGF, m["thrust_rmse_kgf"]
    a = m["afr_rel_err_pct"]
    assert -AFR_BOUND_PCT <= a["min"] and a["max"] <= AFR_BOUND_PCT, a
    ports = yaml.safe_load((tmp_path / "dev" / "params" / "bench_driver.yaml").read_text())
    ports = ports["bench_driver"]["ros__parameters"]
    assert {ports["device_port"], ports["local_port"]}.isdisjoint({47810, 47811}), ports


@pytest.mark.parametrize("node, bad, needle", [
    ("engine_sim", {"publish_rate_hz": -5.0}, "publish_rate_hz"),
    ("fan_sim", {"nois_thrust_n": 1.0}, "nois_thrust_n"),
    ("fan_sim", {"plant_params": str(config_dir() / "plant_paper.yaml")}, "absorbed_power"),
    ("reference_profile", {"profile": "no_such_profile"}, "profile"),
    ("ampc_controller", {"controller": "telepathy"}, "telepathy"),
])
def test_bad_parameters_exit_with_a_clear_error(ros_env, tmp_path, node, bad, needle) -> None:
    proc = start_node(node, ros_env, tmp_path, **bad)
    try:
        code = proc.wait(timeout=60)
    finally:
        stop_process(proc)
    out, err = output(proc)
    assert code == 2, (out, err)
    assert needle in err
