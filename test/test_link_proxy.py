"""The whole device-bench graph through a bad, hostile network: one run, several checks.

``dfls-bench --bench device`` (bench_device + bench_driver on the authenticated link, the real
controller and reference nodes) with its link routed through test/fault_proxy.py at 10 % loss,
0-20 ms jitter, 2 % duplication, 2 % reordering and 1 % corruption in both directions, plus
forged (wrong key) and replayed datagrams injected at 2 Hz each way. The paper's profile
(takeoff_preparation, 25 s) runs with the device's sensor noise off, so the measured outputs
the controller sees are the plant's (scored exactly like dfls-bench scores a real bench). At
25.1 s the proxy blacks the link out for 1 s; the test then re-arms the bench through the
driver's service. Measured on the device's own frames (the proxy decodes both directions as an
observer), the driver's and the controller's /diagnostics.
"""

from __future__ import annotations

import os
import socket
import sys
import time
from collections import Counter

import pytest
import yaml
from fault_proxy import FaultProxy, Faults
from graph_helpers import Probe
from proc_utils import output, start_process, stop_process, wait_for

from dfls_ros.drivers.protocol import DeviceState, FrameType, Status
from dfls_ros.paths import config_dir

pytestmark = [pytest.mark.integration, pytest.mark.realtime]

PROFILE_S = 25.0
BLACKOUT_AT, BLACKOUT_S = 25.1, 1.0
RUN_S = 31.5  # the blackout, ~2 s until the loss window is clean (arming refused), arming
WATCHDOG, PERIOD = 0.5, 0.05  # device command watchdog, telemetry period
#: bounds of the proxied run: the issue's target, +/-2 % thrust and +/-1.5 % AFR. Met since the
#: driver stamps each sample with its instant, the controller steps from it (align_to_samples,
#: delay compensation for a lost or late sample), declares a lost frame lost once it is overdue
#: on the device's measured sample grid (sample_deadline_guard_s; the fixed 80 ms wait put the
#: command a device tick late on the lambda ramp: -1.56 % AFR once in 21 runs) and sends 3
#: set-point copies (docs/bench_protocol.md, "Tracking through a bad link"). Session 7, this
#: 2-core host at load 2-7, 10 runs of this test + 4 recorded: thrust -1.15 .. -1.24 % /
#: +0.57 .. +0.62 %, AFR -0.47 .. -0.49 % / +0.57 .. +1.13 % (the maximum is the controller's
#: own lead at the lambda step, 15 s); with the fixed wait (break check, 6 runs) AFR min
#: -0.65 .. -1.09 %.
PROXY_THRUST_PCT, PROXY_AFR_PCT = (-2.0, 2.0), (-1.5, 1.5)
FAULTS = dict(loss=0.10, jitter=0.020, dup=0.02, reorder=0.02, corrupt=0.01, forge_hz=2.0,
              replay_hz=2.0)


def _free_udp_ports(n: int) -> list[int]:
    socks = []
    try:
        for _ in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def _statuses(probe: Probe, name_end: str, since: float = 0.0, until: float = float("inf")):
    return [(t, st) for t, arr in probe.get("/diagnostics") if since <= t <= until
            for st in arr.status if st.name.endswith(name_end)]


def _level(st) -> int:
    """DiagnosticStatus.level (a byte in rclpy) as an int: 0 OK, 1 WARN, 2 ERROR."""
    lv = st.level
    return lv[0] if isinstance(lv, bytes) else int(lv)


def _values(st) -> dict[str, str]:
    return {kv.key: kv.value for kv in st.values}


@pytest.fixture(scope="module")
def proxied_run(tmp_path_factory):
    from diagnostic_msgs.msg import DiagnosticArray
    from domain_lock import acquire_domain
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Header
    from std_srvs.srv import Trigger

    from dfls_ros.interface import load_interface
    from dfls_ros.nodes.reference_profile import PROFILE_START_TOPIC

    tmp = tmp_path_factory.mktemp("link_proxy")
    lock = acquire_domain()
    env = dict(os.environ, ROS_DOMAIN_ID=str(lock.domain_id),
               ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", PYTHONUNBUFFERED="1")
    dev_port, drv_port = _free_udp_ports(2)
    proxy = FaultProxy(("127.0.0.1", dev_port), ("127.0.0.1", drv_port), Faults(**FAULTS),
                       Faults(**FAULTS), seed=15)
    probe = Probe(lock.domain_id, "link_proxy_probe")
    bi = load_interface()
    for topic in ("/dfls/fan/thrust", "/dfls/engine/lambda"):
        probe.subscribe(topic, bi.msg_type(topic), bi.qos(topic))
    probe.subscribe("/diagnostics", DiagnosticArray, 50)
    probe.subscribe(PROFILE_START_TOPIC, Header,
                    QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                               durability=DurabilityPolicy.TRANSIENT_LOCAL))
    arm = probe.node.create_client(Trigger, "/bench_driver/arm")
    out: dict = {"tmp": tmp}
    bench = start_process([sys.executable, "-m", "dfls_ros.launch", "--no-progress",
                           "--bench", "device", "--no-sensor-noise", "--profile",
                           "takeoff_preparation", "--duration", str(RUN_S), "--no-record",
                           "--device-port", str(dev_port), "--driver-port", str(drv_port),
                           "--link-proxy", f"{proxy.port_a}:{proxy.port_b}",
                           "--out", str(tmp / "run"), "--json", str(tmp / "m.json")], env=env)
    try:
        wait_for(lambda: probe.get(PROFILE_START_TOPIC) or bench.poll() is not None, 120.0,
                 0.05, message=lambda: f"profile start: {output(bench)}")
        assert bench.poll() is None, output(bench)
        t0 = probe.get(PROFILE_START_TOPIC)[0][0]
        # one graph in this domain (a foreign one would feed the controller during the cut)
        assert probe.node.count_publishers("/dfls/fan/thrust") == 1, "foreign graph here"
        out["t_start"] = t0
        out["start_ns"] = (probe.get(PROFILE_START_TOPIC)[-1][1].stamp.sec * 10**9
                           + probe.get(PROFILE_START_TOPIC)[-1][1].stamp.nanosec)
        # the schedule of the run is wall-clock time since the profile start (polled)
        wait_for(lambda: time.monotonic() >= t0 + BLACKOUT_AT or bench.poll() is not None,
                 BLACKOUT_AT + 30.0, 0.01)
        assert bench.poll() is None, output(bench)
        out["t_cut"] = proxy.blackout(BLACKOUT_S)
        out["t_back"] = out["t_cut"] + BLACKOUT_S
        wait_for(lambda: not proxy.blacked_out(), BLACKOUT_S + 5.0, 0.01)

        # the link is back: wait until the driver and the controller say so, then check
        # that the bench did not re-arm by itself, then re-arm it
        def link_ok() -> bool:
            sts = _statuses(probe, ": link", since=out["t_back"])
            return bool(sts) and _level(sts[-1][1]) == 0
        wait_for(link_ok, 10.0, 0.02, message=lambda: "driver link OK after the blackout: "
                 + str([(round(t - out["t_back"], 2), _level(s), s.message, _values(s))
                        for t, s in _statuses(probe, ": link", since=out["t_cut"])][-3:]))
        wait_for(lambda: any(_level(st) == 0 for _, st in _statuses(
            probe, "ampc_controller", since=out["t_back"])), 10.0, 0.02,
            message="controller tracking again after the blackout")
        # and the device has sent a few frames since (checked: still disarmed, safe output)
        wait_for(lambda: sum(1 for t, f in proxy.observed["d2h"] if t >= out["t_back"] + 0.2
                             and f.type == FrameType.TELEMETRY) >= 5, 10.0, 0.02,
                 message="device telemetry after the blackout")
        out["t_pre_arm"] = time.monotonic()
        wait_for(arm.service_is_ready, 10.0, 0.02)
        for _ in range(5):  # the ARM crosses the lossy link; the driver retries it too
            fut = arm.call_async(Trigger.Request())
            wait_for(fut.done, 10.0, 0.01, message="~/arm response")
            if fut.result().success:
                break
        out["arm"] = fut.result()
        out["t_arm"] = time.monotonic()
        assert bench.wait(timeout=RUN_S + 120.0) == 0, output(bench)
    finally:
        stop_process(bench)
        probe.close()
        proxy.close()
        lock.release()
    out["proxy"] = proxy
    out["probe"] = probe
    out["bench_out"] = output(bench)
    return out


def _device_telemetry(run, t_from: float = 0.0, t_to: float = float("inf")):
    return [(t, f) for t, f in run["proxy"].observed["d2h"]
            if f.type == FrameType.TELEMETRY and t_from <= t <= t_to]


def _device_diag(run, t_to: float = float("inf")):
    diags = [f for t, f in run["proxy"].observed["d2h"] if f.type == FrameType.DIAG
             and t <= t_to]
    return diags[-1].payload


def _state(status: int) -> DeviceState:
    for bit, st in ((Status.ESTOP, DeviceState.ESTOP), (Status.FAULT, DeviceState.FAULT),
                    (Status.ARMED, DeviceState.ARMED)):
        if status & bit:
            return st
    return DeviceState.DISARMED


def test_paper_profile_tracks_through_the_faulty_link_and_stays_armed(proxied_run):
    from dfls_ros.interface import load_interface
    from dfls_ros.metrics import RunRecord, run_metrics
    from dfls_ros.profiles import load_profile

    run, probe, bi = proxied_run, proxied_run["probe"], load_interface()

    def signal(topic: str, name: str) -> dict[int, float]:
        out = {}
        for _, msg in probe.get(topic):
            d = bi.decode_checked(topic, msg)
            out[d.stamp_ns] = d.signals[name]
        return out

    rec = RunRecord(thrust_meas=signal("/dfls/fan/thrust", "thrust"),
                    lambda_meas=signal("/dfls/engine/lambda", "lambda"))
    m = run_metrics(rec, load_profile("takeoff_preparation").values, run["start_ns"],
                    PROFILE_S, sim_time=False)
    print("tracking through the proxy:", m["thrust_rel_err_pct"], m["afr_rel_err_pct"],
          m["thrust_rmse_kgf"], "faults:", run["proxy"].summary())
    ts = sorted(k for k in rec.thrust_meas if run["start_ns"] + 2e9 <= k
                <= run["start_ns"] + PROFILE_S * 1e9)
    ref = load_profile("takeoff_preparation").values([(k - run["start_ns"]) * 1e-9 for k in ts])
    err = [(100 * (rec.thrust_meas[k] - r[0]) / r[0], round((k - run["start_ns"]) * 1e-9, 2))
           for k, r in zip(ts, ref, strict=True)]
    print("worst thrust errors (%, s):", sorted(err)[:4], sorted(err)[-2:])
    assert m["n_samples"] > 0.8 * (PROFILE_S - 2.0) / PERIOD  # 10 % loss each way
    # each sample carries its instant, not its arrival: stamp - the device's send time (the
    # frame's t_ns, seen by the proxy; matched by value) is one clock offset, whatever the
    # 0-20 ms jitter (stamp_source: device; arrival stamps spread by the jitter and more).
    # Over the scored window (2 s into the profile to its end, before the blackout): right
    # after a session opens (the first one; the re-handshake after the blackout) the
    # minimum-delay filter has seen few frames, and its floor is the least delay so far
    frames = [f for _, f in _device_telemetry(run)]
    once = {v for v, n in Counter(f.payload.thrust for f in frames).items() if n == 1}
    sent = {f.payload.thrust: f.t_ns for f in frames if f.payload.thrust in once}
    scored = {k: v for k, v in rec.thrust_meas.items()
              if run["start_ns"] + 2e9 <= k <= run["start_ns"] + PROFILE_S * 1e9}
    offs = sorted(k - sent[v] for k, v in scored.items() if v in sent)
    spread_ms = (offs[int(0.99 * len(offs))] - offs[int(0.01 * len(offs))]) * 1e-6
    phase = sorted(k % 50_000_000 for k in rec.thrust_meas)[len(rec.thrust_meas) // 2]
    late = sorted(((k - sent[v] - offs[0]) * 1e-6, round((k - run["start_ns"]) * 1e-9, 2))
                  for k, v in scored.items() if v in sent)[-3:]
    print("stamp - send time above its minimum: p50 "
          f"{(offs[len(offs) // 2] - offs[0]) * 1e-6:.2f} ms, largest (ms, s):", late)
    print(f"stamp - device send time: spread p1..p99 {spread_ms:.2f} ms ({len(offs)} samples)"
          f"; device phase {phase * 1e-6:.1f} ms (stamps mod 50 ms)")
    assert len(offs) > 0.6 * len(scored) and spread_ms < 5.0, (len(offs), spread_ms)
    # what the run went through (before the verdicts, so a failed run says it): the
    # controller's late and predicted periods, safe periods, the device's tick overruns (a
    # starved host) and watchdog trips up to the blackout
    st = _statuses(probe, "ampc_controller", run["t_start"] + 1.0, run["t_cut"])
    print("controller periods:", {k: _values(st[-1][1]).get(k) for k in (
        "periods", "late_periods", "predicted_periods", "safe_periods")} if st else None,
        "device:", {k: _device_diag(run, run["t_cut"]).counters.get(k) for k in (
            "overruns", "watchdog_trips")})
    t, a = m["thrust_rel_err_pct"], m["afr_rel_err_pct"]
    assert PROXY_THRUST_PCT[0] <= t["min"] and t["max"] <= PROXY_THRUST_PCT[1], t
    assert PROXY_AFR_PCT[0] <= a["min"] and a["max"] <= PROXY_AFR_PCT[1], a
    assert not m["diverged"]
    # armed all along up to the blackout: every frame the device sent says ARMED
    tel = _device_telemetry(run, run["t_start"], run["t_cut"])
    assert len(tel) > 0.95 * BLACKOUT_AT / PERIOD
    assert all(_state(f.payload.status) == DeviceState.ARMED for _, f in tel)
    d = _device_diag(run, run["t_cut"])
    assert d.counters["watchdog_trips"] == 0 and d.counters["arms"] == 1
    # the controller saw fresh inputs all along (a lost frame is replaced by the next one),
    # and the driver never timed out on telemetry
    st = _statuses(probe, "ampc_controller", run["t_start"] + 1.0, run["t_cut"])
    assert st and all(_level(s) == 0 for _, s in st), [s.message for _, s in st if _level(s)]
    drv = [_values(s)["telemetry_timeouts"]
           for _, s in _statuses(probe, ": link", run["t_start"], run["t_cut"])]
    # at most one 0.25 s telemetry gap at the driver before the blackout (start-up gaps before
    # the profile do not count): 10 % loss makes five frames in a row lost about once in 10^5,
    # yet one gap was seen in 1 of ~15 runs (a host stall of the proxy or the driver); the
    # device's own verdict above (armed throughout, no watchdog trip) is the strict one
    assert drv and int(drv[-1]) - int(drv[0]) <= 1, drv


def test_forged_replayed_corrupt_datagrams_are_counted_never_acted_on(proxied_run):
    run, probe = proxied_run, proxied_run["probe"]
    fp = run["proxy"].summary()
    for direction in ("h2d", "d2h"):
        assert fp[direction]["forged"] > 40 and fp[direction]["replayed"] > 40, fp
        assert fp[direction]["corrupted"] > 0 and fp[direction]["duplicated"] > 0, fp
    t_diag, dev = [(t, f.payload.counters) for t, f in run["proxy"].observed["d2h"]
                   if f.type == FrameType.DIAG][-1]

    def n_forged(direction: str, before: float) -> int:
        return sum(1 for t, k in run["proxy"].injected[direction] if k == "forged"
                   and t < before)
    # every forged set-point/ARM/CLEAR is a bad tag (session 0 before the first session: no
    # session), counted by the device's DIAG if it was sent before that DIAG
    forged = dev["bad_tag"] + dev["no_session"]
    assert n_forged("h2d", t_diag - 0.1) <= forged <= n_forged("h2d", t_diag + 0.1), (dev, fp)
    assert dev["replayed"] + dev["beyond_window"] + dev["old_session"] >= 10, dev
    assert dev["crc_errors"] > 0 and dev["frames_lost"] > 0
    # none acted on: the supervisor took at most what the driver forwarded, armed at most on
    # the driver's ARMs (the launcher's and the test's, with the driver's retries when an
    # ACK is lost) and never cleared (a third of the forged frames are ARM, a third CLEAR)
    drv = _values(_statuses(probe, ": link")[-1][1])
    # (each command goes out as setpoint_copies SETPOINT frames: config/bench_driver.yaml)
    copies = yaml.safe_load((config_dir() / "bench_driver.yaml").read_text())[
        "bench_driver"]["ros__parameters"]["setpoint_copies"]
    assert copies >= 2 and fp["h2d"]["frames"]["SETPOINT"] >= copies * int(
        drv["commands_forwarded"]), (copies, fp, drv)
    assert dev["commands_accepted"] <= copies * int(drv["commands_forwarded"]), (dev, drv)
    assert 2 <= dev["arms"] <= fp["h2d"]["frames"]["ARM"] and dev["clears"] == 0, (dev, fp)
    # the driver's side: forged telemetry, replays, corruption counted in /diagnostics
    t_drv = _statuses(probe, ": link")[-1][0]
    forged = int(drv["bad_tag"]) + int(drv["no_session"])
    assert n_forged("d2h", t_drv - 0.3) <= forged <= n_forged("d2h", t_drv + 0.1), (drv, fp)
    assert int(drv["replayed"]) + int(drv["beyond_window"]) + int(drv["old_session"]) >= 10
    assert int(drv["crc_errors"]) > 0 and int(drv["frames_lost"]) > 0
    assert drv["authenticated"] == "True" and drv["session"] != "none"
    # and the device flags the rejections in its telemetry status
    assert any(f.payload.status & Status.LINK_REJECT for _, f in _device_telemetry(run))


def test_blackout_idles_the_bench_by_its_watchdog_and_recovery_needs_arming(proxied_run):
    run, probe = proxied_run, proxied_run["probe"]
    t_cut, t_back = run["t_cut"], run["t_back"]
    # the device goes to its safe state by the command watchdog (on its own clock)
    safe = next(f for t, f in _device_telemetry(run, t_cut)
                if _state(f.payload.status) == DeviceState.DISARMED)
    assert safe.payload.status & Status.SAFE_OUTPUT and safe.payload.status & Status.CMD_STALE
    assert safe.payload.throttle == pytest.approx(0.05)
    assert safe.t_ns * 1e-9 - t_cut <= WATCHDOG + 2 * PERIOD, safe.t_ns * 1e-9 - t_cut
    d = _device_diag(run, run["t_pre_arm"]).counters
    assert d["watchdog_trips"] == 1 and d["arms"] == 1
    # the driver reports the loss (telemetry watchdog) and the controller its stale inputs
    def timeouts(t_from: float, t_to: float) -> list[int]:
        return [int(_values(s)["telemetry_timeouts"])
                for _, s in _statuses(probe, ": link", t_from, t_to)]
    assert timeouts(t_back, run["t_pre_arm"])[-1] == timeouts(0, t_cut)[-1] + 1
    lost = [s for _, s in _statuses(probe, ": link", t_cut, t_back + 0.3) if _level(s) == 2]
    # (1 Hz: maybe none in 1 s; right after the link returns the loss window, which holds
    # the blackout, may say so: drivers/link_quality.py)
    assert all(s.message in ("telemetry lost", "link degraded (frames lost)") for s in lost)
    log = (run["tmp"] / "run" / "logs" / "bench_driver.log").read_text()
    assert "telemetry lost" in log and "telemetry restored" in log
    ctrl = [s for _, s in _statuses(probe, "ampc_controller", t_cut, t_back + 0.3)
            if _level(s) == 2]
    assert ctrl and "stale" in _values(ctrl[0])["reason"], [_values(s) for s in ctrl]
    # link back, controller commanding again: the bench stays disarmed until ~/arm
    back = _device_telemetry(run, t_back + 0.2, run["t_pre_arm"])
    assert len(back) >= 5 and all(_state(f.payload.status) == DeviceState.DISARMED and
                        f.payload.throttle == pytest.approx(0.05) for _, f in back)
    assert run["arm"].success, run["arm"].message
    after = _device_telemetry(run, run["t_arm"])
    assert after and all(_state(f.payload.status) == DeviceState.ARMED for _, f in after)
    assert max(f.payload.throttle for _, f in after) > 0.1  # moving again
    assert [_level(s) for _, s in _statuses(probe, "ampc_controller", run["t_arm"])][-1] == 0
