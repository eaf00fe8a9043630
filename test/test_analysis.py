"""dfls-analyze: bag -> signals -> the dfls-sim metrics, figures, report; errors on bad bags.

Bags are written with :class:`dfls_ros.bag.writer.BagWriter` from a closed-loop run (the offline
``dfls_ros.sim.run_closed_loop`` with the cheap PI controller, a few seconds, or a synthetic run),
every message built by :meth:`BenchInterface.encode` and serialised by rclpy, as a recorder
would store them.

Timing of a control period k in these bags (as on the graph): sensors at t_k, the reference
preview stamped t_k with points at t_k + j dt (j = 1 .. N2, as ``Profile.preview``), the command
and the controller's diagnostics 2 ms later. So the analysis grid starts at t_1 (first instant
with a command in force), the command in force at t_k is the one computed at t_{k-1}, and the
reference at t_k is the profile's value at t_k (the previous preview's first point).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from bag_helpers import assert_close_tree

from dfls_ros.analysis import AnalysisError, analyze, extract_bag
from dfls_ros.analysis.cli import main as analyze_main
from dfls_ros.analysis.extract import (
    Preview,
    parse_controller_status,
    reference_at,
    total_fallbacks,
)
from dfls_ros.bag.writer import BagWriter
from dfls_ros.interface import load_interface
from dfls_ros.metrics import TRUTH_FIELDS, tracking_metrics
from dfls_ros.units import KGF

T0_NS = 1_700_000_000 * 1_000_000_000
DT = 0.1
N2 = 10
ITF = load_interface()


def _ns(t: float) -> int:
    return T0_NS + int(round(t * 1e9))


def _diag_msg(solve_ms: float, fallbacks: int, name: str = "ampc_controller",
              control_ns: int | None = None, u: tuple[float, float] | None = None,
              latency_ms: float = float("nan"), periods: int = 0):
    """The controller's diagnostics entry; with ``control_ns`` the period keys the real
    controller reports (its instant, start, latency, command, counters)."""
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

    st = DiagnosticStatus(name=name, hardware_id="dfls", message="ok")
    kv = {"solve_ms": repr(float(solve_ms)), "fallbacks": str(int(fallbacks)),
          "qp_status": "solved", "level": "0"}
    if control_ns is not None:
        kv.update(control_time_ns=str(control_ns), period_start_ns=str(control_ns + 1_000_000),
                  latency_ms=repr(float(latency_ms)), periods=str(periods), safe_periods="0")
        if u is not None:
            kv.update(tps_pct=repr(float(u[0])), fuel_kg_s=repr(float(u[1])))
    st.values = [KeyValue(key=k, value=v) for k, v in kv.items()]
    return DiagnosticArray(status=[st])


def write_run_bag(path: Path, run: dict, topics: set[str] | None = None,
                  diagnostics: bool = True, run_metadata: dict | None = None,
                  idle_periods: int = 0, truth: bool = False, period_keys: bool = True,
                  preview_every: int = 1) -> Path:
    """A bag of one run. ``run``: t (N,), reference(t) callable -> (n, 2), measured (N, 2)
    [N, -], inputs (N, 2) [TPS %, kg/s], engine (N, 2) [rad/s, N.m], step_s (N,), fallback (N,)
    (and for ``truth``: true (N, 2) [N, -], the simulator's true outputs).

    ``idle_periods`` > 0: the graph idles that many periods before the profile starts (sensors,
    commands and previews holding the initial values, no diagnostics), and the start is latched
    on ``/dfls/sim/profile_start`` as ``reference_profile`` does. ``truth``: also
    ``/dfls/sim/truth`` and ``/dfls/sim/thrust_truth`` as the simulated bench publishes them.
    ``period_keys``: diagnostics carry the controller's period keys (instant, command).
    ``preview_every`` > 1: only every n-th preview is recorded (a lossy recording)."""
    want = set(ITF.topics) if topics is None else topics
    w = BagWriter(path, run_metadata=run_metadata or {"profile": "takeoff_preparation",
                                                      "controller": "pi-lut", "seed": "0"})
    for name, topic in ITF.topics.items():
        if name in want:
            w.add_topic(name, topic.type)
    if diagnostics:
        w.add_topic("/diagnostics", "diagnostic_msgs/msg/DiagnosticArray")
    offsets = [int(round(j * DT * 1e9)) for j in range(1, N2 + 1)]
    for i in range(idle_periods, 0, -1):
        ns = T0_NS - int(round(i * DT * 1e9))
        y, u, e = run["measured"][0], run["inputs"][0], run["engine"][0]
        for name, values in {
                "/dfls/engine/shaft": {"engine_speed": e[0], "engine_torque": e[1]},
                "/dfls/engine/lambda": {"lambda": y[1]},
                "/dfls/fan/thrust": {"thrust": y[0]},
                "/dfls/engine/actuators": {"throttle_actual": u[0] / 100.0,
                                           "fuel_flow_actual": u[1]}}.items():
            w.write_message(name, ITF.encode(name, values, stamp_ns=ns), ns)
        hold = np.repeat(run["reference"](np.array([0.0])), N2, axis=0)
        w.write_message("/dfls/reference",
                        ITF.encode_trajectory("/dfls/reference", ns, offsets, hold), ns)
        w.write_message("/dfls/cmd/actuators", ITF.encode(
            "/dfls/cmd/actuators", {"throttle_cmd": u[0] / 100.0, "fuel_flow_cmd": u[1]}),
            ns + 2_000_000)
        if diagnostics:  # the controller reports its idle periods too (no compute time)
            w.write_message("/diagnostics", _diag_msg(
                float("nan"), 0, control_ns=ns if period_keys else None, u=(u[0], u[1])),
                ns + 2_000_000)
    if idle_periods:
        from std_msgs.msg import Header

        start = Header(frame_id="takeoff_preparation")
        start.stamp.sec, start.stamp.nanosec = divmod(T0_NS, 1_000_000_000)
        w.write_message("/dfls/sim/profile_start", start, T0_NS)
    cum = 0
    for k, tk in enumerate(run["t"]):
        ns = _ns(tk)
        y, u, e = run["measured"][k], run["inputs"][k], run["engine"][k]
        sensors = {
            "/dfls/engine/shaft": {"engine_speed": e[0], "engine_torque": e[1]},
            "/dfls/engine/lambda": {"lambda": y[1]},
            "/dfls/engine/manifold_pressure": {"manifold_pressure": 60e3},
            "/dfls/fan/thrust": {"thrust": y[0]},
        }
        if k > 0:  # the actuators follow the previous period's command
            up = run["inputs"][k - 1]
            sensors["/dfls/engine/actuators"] = {"throttle_actual": up[0] / 100.0,
                                                 "fuel_flow_actual": up[1]}
        for name, values in sensors.items():
            if name in want:
                w.write_message(name, ITF.encode(name, values, stamp_ns=ns), ns)
        if truth:
            from geometry_msgs.msg import WrenchStamped
            from sensor_msgs.msg import JointState

            y_true = run["true"][k]
            js = JointState(name=list(TRUTH_FIELDS))
            js.header.stamp.sec, js.header.stamp.nanosec = divmod(ns, 1_000_000_000)
            # the fan map's thrust differs from fan_sim's: the analysis must take fan_sim's
            js.position = [e[0], e[1], y_true[1], 0.9 * y_true[0], u[0], u[1]]
            w.write_message("/dfls/sim/truth", js, ns)
            ws = WrenchStamped()
            ws.header.stamp = js.header.stamp
            ws.wrench.force.z = float(y_true[0])
            w.write_message("/dfls/sim/thrust_truth", ws, ns)
        if "/dfls/reference" in want and k % preview_every == 0:
            vals = run["reference"](tk + DT * np.arange(1, N2 + 1))
            w.write_message("/dfls/reference",
                            ITF.encode_trajectory("/dfls/reference", ns, offsets, vals), ns)
        cmd_ns = ns + 2_000_000
        if "/dfls/cmd/actuators" in want:
            w.write_message("/dfls/cmd/actuators", ITF.encode(
                "/dfls/cmd/actuators", {"throttle_cmd": u[0] / 100.0, "fuel_flow_cmd": u[1]}),
                cmd_ns)
        if diagnostics:
            cum += int(run["fallback"][k])
            w.write_message("/diagnostics", _diag_msg(
                run["step_s"][k] * 1e3, cum, control_ns=ns if period_keys else None,
                u=(u[0], u[1]), latency_ms=1.0 + 0.01 * k, periods=k + 1), cmd_ns)
    w.close()
    return path


def synthetic_run(duration: float = 6.0, seed: int = 1, thrust_gain: float = 1.0) -> dict:
    """A plausible closed loop without the plant: first-order tracking of the paper's profile
    plus noise (thrust_gain != 1 biases the thrust, for a worse 'controller')."""
    from dfls_ros.profiles import load_profile

    prof = load_profile("takeoff_preparation")
    t = np.arange(int(round(duration / DT))) * DT
    ref = prof.values(t)
    rng = np.random.default_rng(seed)
    y = np.empty_like(ref)
    y[0] = ref[0]
    for k in range(1, t.size):
        y[k] = y[k - 1] + 0.6 * (ref[k] - y[k - 1])
    y[:, 0] *= thrust_gain
    true = y.copy()
    y += rng.normal(0.0, [0.375 * KGF, 0.00145], size=y.shape)
    tps = 8.0 + 60.0 * (ref[:, 0] / (80 * KGF))
    fuel = 0.0012 + 0.002 * (ref[:, 0] / (80 * KGF)) / ref[:, 1]
    speed = 300.0 + 400.0 * ref[:, 0] / (80 * KGF)
    torque = 2.0 + 10.0 * ref[:, 0] / (80 * KGF)
    fb = np.zeros(t.size, dtype=bool)
    fb[[t.size // 3, 2 * t.size // 3]] = True
    return {"t": t, "reference": prof.values, "ref": ref, "measured": y, "true": true,
            "inputs": np.column_stack([tps, fuel]), "engine": np.column_stack([speed, torque]),
            "step_s": 1e-3 * (1.0 + 0.1 * rng.random(t.size)), "fallback": fb}


def expected_reference(run: dict) -> np.ndarray:
    """Reference at t_1 .. t_N-1: the run's profile (named in the bag's run metadata)."""
    return run["reference"](run["t"][1:])


def expected_metrics(run: dict, t_skip: float = 2.0) -> dict:
    """tracking_metrics on the arrays the analysis must reconstruct (see the module doc)."""
    return tracking_metrics(run["t"][1:], expected_reference(run), run["measured"][1:],
                            run["inputs"][:-1], step_s=run["step_s"],
                            fallbacks=int(np.sum(run["fallback"])), t_skip=t_skip)


def _assert_metrics_equal(got: dict, want: dict) -> None:
    for key, w in want.items():
        g = got[key]
        if isinstance(w, dict):
            assert set(g) == set(w), key
            for sub in w:
                assert g[sub] == pytest.approx(w[sub], rel=1e-12, abs=1e-12, nan_ok=True), \
                    (key, sub)
        elif isinstance(w, float):
            assert g == pytest.approx(w, rel=1e-12, abs=1e-12, nan_ok=True), key
        else:
            assert g == w, key


@pytest.fixture(scope="module")
def synth_bag(tmp_path_factory) -> tuple[Path, dict]:
    run = synthetic_run()
    return write_run_bag(tmp_path_factory.mktemp("bags") / "synth", run), run


@pytest.fixture(scope="module")
def sim_run():
    """A 5 s closed loop of dfls-sim (the shipped AMPC; the PI + LUT baseline would spend ~15 s
    building its inverse LUT). A broken simulator fails the tests that use it (it is part of
    this package, not an optional peer)."""
    from dfls_ros.sim import run_closed_loop

    return run_closed_loop("takeoff_preparation", "ampc", seed=3, duration=5.0)


# ------------------------------------------------------------------------ pieces
def test_reference_at_first_point_at_stamp_plus_dt_gives_profile_value_now():
    s = [Preview(int(k * 1e8), np.array([int((k + j) * 1e8) for j in (1, 2, 3)]),
                 np.array([[k + j, 0.0] for j in (1, 2, 3)], dtype=float)) for k in range(5)]
    t = np.array([-1, 0, 1e8, 1.5e8, 2e8, 4e8, 9e8], dtype=np.int64)
    r = reference_at(s, t)[:, 0]
    # before any preview: NaN; at 0 only preview 0 (first point at 1e8): its first point;
    # then the value at t itself (held between points); beyond the last preview: held
    assert math.isnan(r[0])
    assert list(r[1:]) == [1.0, 1.0, 1.0, 2.0, 4.0, 7.0]
    # previews whose first point is at the stamp (offset 0): the latest preview's first point
    s0 = [Preview(int(k * 1e8), np.array([int((k + j) * 1e8) for j in (0, 1)]),
                  np.array([[10.0 * k, 0.0], [10.0 * k + 5, 0.0]])) for k in range(3)]
    assert list(reference_at(s0, np.array([0, 5e7, 1e8, 2.5e8], dtype=np.int64))[:, 0]) == \
        [0.0, 0.0, 10.0, 20.0]


def test_parse_controller_status_is_defensive():
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

    other = DiagnosticStatus(name="bench_driver: link", values=[KeyValue(key="x", value="1")])
    for name in ("ampc_controller", "ampc_controller: AMPC", "/dfls/ampc_controller"):
        st = DiagnosticStatus(name=name, level=DiagnosticStatus.WARN,
                              values=[KeyValue(key="solve_ms", value="2.5")])
        cs = parse_controller_status(DiagnosticArray(status=[other, st]))
        assert cs is not None and cs.solve_ms == 2.5, name
        assert cs.fallbacks == -1 and cs.qp_status == "" and cs.level == 1
    bad = DiagnosticStatus(name="ampc_controller",
                           values=[KeyValue(key="solve_ms", value="n/a"),
                                   KeyValue(key="fallbacks", value="7"),
                                   KeyValue(key="level", value="2")])
    cs = parse_controller_status(DiagnosticArray(status=[bad]))
    assert math.isnan(cs.solve_ms) and cs.fallbacks == 7 and cs.level == 2
    assert parse_controller_status(DiagnosticArray(status=[other])) is None
    # unnamed but recognisable by its keys
    anon = DiagnosticStatus(name="mpc", values=[KeyValue(key="solve_ms", value="1")])
    assert parse_controller_status(DiagnosticArray(status=[other, anon])).solve_ms == 1.0
    assert total_fallbacks([0, 0, 1, 3, 3]) == 3
    assert total_fallbacks([2, 4, 1, 2]) == 4 + 1 + 1   # restart after 4
    assert total_fallbacks([-1, -1]) == 0 and total_fallbacks([]) == 0


# ------------------------------------------------------------------------ metrics
def test_synthetic_bag_signals_and_metrics(synth_bag):
    path, run = synth_bag
    sig = extract_bag(path)
    np.testing.assert_allclose(sig.t, run["t"][1:], atol=1e-9)
    np.testing.assert_allclose(sig.reference, expected_reference(run), rtol=1e-12)
    np.testing.assert_allclose(sig.reference, run["ref"][1:], rtol=1e-12)
    np.testing.assert_array_equal(sig.output, run["measured"][1:])
    np.testing.assert_allclose(sig.inputs, run["inputs"][:-1], rtol=1e-12)
    np.testing.assert_allclose(sig.get("throttle_actual") * 100, run["inputs"][:-1, 0])
    np.testing.assert_array_equal(sig.get("engine_speed"), run["engine"][1:, 0])
    np.testing.assert_array_equal(sig.get("engine_torque"), run["engine"][1:, 1])
    assert sig.fallbacks == 2 and sig.controller_diag["qp_status"] == {"solved": run["t"].size}
    assert sig.recovery == "" and sig.inputs_source == "command"
    an = analyze(path)
    _assert_metrics_equal(an.metrics["measured"], expected_metrics(run))
    assert an.metrics["profile"] == "takeoff_preparation" and an.metrics["seed"] == 0
    assert an.metrics["measured"]["profile"] == "takeoff_preparation"


def test_sim_run_bag_metrics_match_tracking_metrics_and_dfls_sim_keys(sim_run, tmp_path):
    r = sim_run
    run = {"t": r.t, "reference": __import__("dfls_ros.profiles", fromlist=["x"])
           .load_profile(r.profile).values, "ref": r.reference, "measured": r.measured,
           "inputs": r.inputs, "engine": r.engine, "step_s": r.step_s, "fallback": r.fallback}
    bag = write_run_bag(tmp_path / "sim", run,
                        run_metadata={"profile": r.profile, "controller": r.controller,
                                      "seed": str(r.seed)})
    an = analyze(bag)
    meas = an.metrics["measured"]
    _assert_metrics_equal(meas, expected_metrics(run))
    # the measured block has the keys of `dfls-sim --json` (SimResult.metrics), nested too
    assert set(meas) == set(r.metrics)
    for k, v in r.metrics.items():
        if isinstance(v, dict) and k != "controller_stats":
            assert set(meas[k]) == set(v), k
    assert {"steps", "fallbacks"} <= set(meas["controller_stats"])
    # the bag's (measured) errors vs the simulator's (true output) errors: same loop, so close
    assert meas["thrust_rmse_kgf"] == pytest.approx(r.metrics["thrust_rmse_kgf"], abs=0.6)
    out = tmp_path / "m.json"
    assert analyze_main([str(bag), "--json", str(out), "--out", str(tmp_path / "rep")]) == 0
    assert set(json.loads(out.read_text())["measured"]) == set(r.metrics)


# ------------------------------------------------------------------------ CLI / report
def test_cli_two_bags_side_by_side(synth_bag, tmp_path, capsys):
    path, run = synth_bag
    worse = synthetic_run(seed=2, thrust_gain=1.03)
    bag2 = write_run_bag(tmp_path / "linear", worse,
                         run_metadata={"profile": "takeoff_preparation",
                                       "controller": "linear-mpc", "seed": "2"})
    out = tmp_path / "report"
    rc = analyze_main([str(path), str(bag2), "--json", "-", "--out", str(out), "--t-skip", "3"])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    data = json.loads(cap.out)
    assert isinstance(data, list) and len(data) == 2
    assert [d["controller"] for d in data] == ["pi-lut", "linear-mpc"]
    _assert_metrics_equal(data[0]["measured"], expected_metrics(run, t_skip=3.0))
    _assert_metrics_equal(data[1]["measured"], expected_metrics(worse, t_skip=3.0))
    assert data[1]["thrust_rel_err_pct"]["max"] > data[0]["thrust_rel_err_pct"]["max"]
    assert (out / "tracking.png").stat().st_size > 10_000
    assert (out / "timing.png").is_file()
    md = (out / "report.md").read_text()
    assert "pi-lut (synth)" in md and "linear-mpc (linear)" in md
    assert "measured" in md and "![tracking](tracking.png)" in md
    assert "| thrust RMSE [kgf] |" in md and "(t >= 3 s)" in md


def test_bag_without_diagnostics_or_commands(tmp_path):
    run = synthetic_run(duration=4.0)
    topics = set(ITF.topics) - {"/dfls/cmd/actuators"}
    bag = write_run_bag(tmp_path / "nodiag", run, topics=topics, diagnostics=False)
    an = analyze(bag)
    assert an.signals.inputs_source == "actuators"
    meas = an.metrics["measured"]
    assert math.isnan(meas["step_ms"]["p99"]) and meas["fallbacks"] == 0
    assert any("/diagnostics" in w for w in an.signals.warnings)
    assert any("/dfls/cmd/actuators absent" in w for w in an.signals.warnings)
    np.testing.assert_allclose(an.signals.inputs, run["inputs"][:-1], rtol=1e-12)


# ------------------------------------------------------------------------ errors
def test_missing_bag_is_a_clear_error(tmp_path, capsys):
    assert analyze_main([str(tmp_path / "nope"), "--json", "-"]) == 2
    err = capsys.readouterr().err
    assert "error" in err and "nope" in err and "does not exist" in err


def test_garbage_bag_is_a_clear_error(tmp_path, capsys):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"this is not an mcap file" * 100)
    assert analyze_main([str(bad), "--json", "-"]) == 2
    err = capsys.readouterr().err
    assert "bad.mcap" in err and "readable" in err


def test_bag_lacking_contract_topics(tmp_path, capsys):
    from std_msgs.msg import String

    w = BagWriter(tmp_path / "other")
    w.write_message("/chatter", String(data="hi"), T0_NS)
    w.close()
    assert analyze_main([str(tmp_path / "other"), "--json", "-"]) == 2
    err = capsys.readouterr().err
    assert "none of the bench interface topics" in err and "/chatter" in err
    run = synthetic_run(duration=3.0)
    bag = write_run_bag(tmp_path / "nolambda", run, topics=set(ITF.topics) - {
        "/dfls/engine/lambda"})
    with pytest.raises(AnalysisError, match="lacks the contract topic.*/dfls/engine/lambda"):
        extract_bag(bag)


def test_truncated_bag_is_analysed_with_recovery_message(tmp_path, capsys):
    run = synthetic_run(duration=8.0)
    bag = write_run_bag(tmp_path / "cut", run)
    mcap = next(bag.glob("*.mcap"))
    data = mcap.read_bytes()
    mcap.write_bytes(data[: int(len(data) * 0.6)])       # as if the recorder was killed
    (bag / "metadata.yaml").unlink()
    rc = analyze_main([str(bag), "--json", str(tmp_path / "m.json"),
                       "--out", str(tmp_path / "rep")])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    assert "damaged" in cap.err and "recovered" in cap.err
    m = json.loads((tmp_path / "m.json").read_text())
    assert 0 < m["measured"]["duration_s"] < 8.0
    assert "DAMAGED" in (tmp_path / "rep" / "report.md").read_text()


def test_profile_start_marker_sets_time_origin_after_idling(tmp_path):
    from dfls_ros.analysis.extract import PROFILE_START_TOPIC
    from dfls_ros.nodes.reference_profile import PROFILE_START_TOPIC as NODE_START_TOPIC

    assert PROFILE_START_TOPIC == NODE_START_TOPIC
    run = synthetic_run(duration=5.0)
    an = analyze(write_run_bag(tmp_path / "idle", run, idle_periods=30))
    # t = 0 at the marker, not at the first (idle) preview 3 s earlier; the idle command is in
    # force at t_0, so the grid starts at t_0 here
    sig = an.signals
    np.testing.assert_allclose(sig.t, run["t"], atol=1e-9)
    ref = np.vstack([run["reference"](np.array([0.0])), expected_reference(run)])
    np.testing.assert_allclose(sig.reference, ref, rtol=1e-12)
    inputs = np.vstack([run["inputs"][:1], run["inputs"][:-1]])
    np.testing.assert_allclose(sig.inputs, inputs, rtol=1e-12)
    want = tracking_metrics(run["t"], ref, run["measured"], inputs, step_s=run["step_s"],
                            fallbacks=int(np.sum(run["fallback"])))
    _assert_metrics_equal(an.metrics["measured"], want)


# ------------------------------------------------------------------------ analysis = run
RUN_INFO_KEYS = ("profile", "controller", "seed", "duration_s", "mode")


def monitor_data(run: dict):
    """What dfls-bench's monitor collects of the run ``write_run_bag(truth=True)`` records."""
    from dfls_ros.launch import RunData
    from dfls_ros.metrics import parse_period

    data = RunData(profile_start_ns=T0_NS)
    cum = 0
    for k, tk in enumerate(run["t"]):
        ns = _ns(tk)
        y, u, e, yt = run["measured"][k], run["inputs"][k], run["engine"][k], run["true"][k]
        data.truth.append((ns, e[0], e[1], yt[1], 0.9 * yt[0], u[0], u[1]))
        data.thrust_truth[ns] = float(yt[0])
        data.thrust_meas[ns], data.lambda_meas[ns] = float(y[0]), float(y[1])
        data.reference[ns] = (0.0, 0.0)
        data.commands.append((ns, u[0], u[1]))
        cum += int(run["fallback"][k])
        kv = {v.key: v.value for v in _diag_msg(run["step_s"][k] * 1e3, cum, control_ns=ns,
                                                latency_ms=1.0 + 0.01 * k,
                                                periods=k + 1).status[0].values}
        ct, rec = parse_period(kv)
        data.periods[ct] = rec
    return data


@pytest.fixture(scope="module")
def truth_bag(tmp_path_factory) -> tuple[Path, dict]:
    run = synthetic_run(duration=8.0, seed=5)
    return write_run_bag(tmp_path_factory.mktemp("truth") / "truth", run, truth=True), run


@pytest.mark.parametrize("sim_time", [False, True])
def test_truth_bag_analyses_to_the_run_summary(truth_bag, tmp_path, sim_time):
    from dfls_ros.launch import summarise
    from dfls_ros.metrics import WALL_CLOCK_KEYS, dumps_strict
    from dfls_ros.profiles import load_profile

    path, run = truth_bag
    if sim_time:  # the same run recorded as a sim-time run (its start latched)
        def start(w: BagWriter) -> None:
            from std_msgs.msg import Header

            h = Header(frame_id="takeoff_preparation")
            h.stamp.sec, h.stamp.nanosec = divmod(T0_NS, 1_000_000_000)
            w.write_message("/dfls/sim/profile_start", h, T0_NS)

        path = _rewrite(path, tmp_path / "sim", lambda i, lt: lt,
                        meta={"mode": "sim_time", "duration_s": "25.0"}, extra=start)
    prof = load_profile("takeoff_preparation")
    want = json.loads(dumps_strict(summarise(monitor_data(run), prof, duration_s=25.0,
                                             sim_time=sim_time)))
    an = analyze(path)
    got = json.loads(dumps_strict(an.metrics))
    assert got["outputs"] == "true plant output" and an.signals.has_truth
    measured = got.pop("measured")
    info = {k: got.pop(k) for k in RUN_INFO_KEYS}
    assert info == {"profile": "takeoff_preparation", "controller": "pi-lut", "seed": 0,
                    "duration_s": 25.0, "mode": "sim_time" if sim_time else "real_time"}
    assert_close_tree(got, want)
    # sim time: no wall-clock figure at all; real time: latency from the diagnostics
    assert all((k in got) != sim_time for k in WALL_CLOCK_KEYS)
    if not sim_time:
        assert got["sensor_to_command_ms"]["max"] == pytest.approx(1.0 + 0.01 * 79)
    # the truth block scores fan_sim's thrust (not the fan map's 0.9x) and the true lambda
    true_t = tracking_metrics(run["t"], run["ref"], run["true"], run["inputs"])
    assert got["thrust_rel_err_pct"] == pytest.approx(true_t["thrust_rel_err_pct"], rel=1e-9)
    # the measured block is the noisy one, labelled
    assert measured["thrust_rmse_kgf"] > got["thrust_rmse_kgf"]


def _rewrite(src: Path, dst: Path, log_time, meta: dict | None = None, extra=None) -> Path:
    """``src`` rewritten by our writer with log time ``log_time(i, lt)`` of message i (and run
    metadata updated with ``meta``; ``extra(writer)`` adds messages)."""
    from dfls_ros.bag.reader import BagReader

    with BagReader(src) as r:
        w = BagWriter(dst, custom_data={**r.custom_data, **(meta or {})},
                      run_metadata={**r.run_metadata, **(meta or {})})
        for t in r.topics.values():
            w.add_topic(t.name, t.type, t.offered_qos_profiles)
        for i, m in enumerate(r.messages()):
            w.write(m.topic, m.data, int(log_time(i, m.log_time_ns)), m.publish_time_ns)
        if extra is not None:
            extra(w)
        w.close()
    return dst


def test_log_times_shuffled_or_delayed_analyse_the_same(truth_bag, tmp_path):
    from dfls_ros.bag.reader import BagReader
    from dfls_ros.metrics import dumps_strict

    path, _ = truth_bag
    base = dumps_strict(analyze(path).metrics)
    with BagReader(path) as r:
        order = [(m.topic, m.data) for m in r.messages()]
        logs = [m.log_time_ns for m in r.messages()]
    rng = np.random.default_rng(7)
    # shuffled: the log times permuted among messages logged within 0.25 s of each other (the
    # analysis uses log times only as receive times for stamp sanity, bounds 0.5 s / 5 s)
    perm = np.argsort(np.asarray(logs) + rng.integers(0, 250_000_000, size=len(logs)),
                      kind="stable")
    delay = rng.integers(0, 400_000_000, size=len(logs))   # up to 0.4 s, per message
    shuffled = _rewrite(path, tmp_path / "shuffled", lambda i, lt: logs[perm[i]])
    delayed = _rewrite(path, tmp_path / "delayed", lambda i, lt: lt + delay[i])
    with BagReader(shuffled) as r:   # the rewrite really reordered the messages
        assert [(m.topic, m.data) for m in r.messages()] != order
    for bag in (shuffled, delayed):
        an = analyze(bag)
        assert dumps_strict(an.metrics) == base, bag.name


def test_forged_stale_and_future_stamps_are_rejected(truth_bag, tmp_path):
    """A fuzzer's valid-looking samples with forged stamps (as test/fuzz_pub.py sends: 1.5-30 s
    stale, 1-30 s in the future, zero) are counted and skipped, not scored: the analysis
    equals that of the clean bag (measured block included)."""
    from dfls_ros.bag.reader import BagReader
    from dfls_ros.interface import load_interface
    from dfls_ros.metrics import dumps_strict

    path, _ = truth_bag
    bi = load_interface()
    base = dumps_strict(analyze(path).metrics)
    with BagReader(path) as r:
        logs = [m.log_time_ns for m in r.messages(["/dfls/fan/thrust"])]
    rng = np.random.default_rng(3)
    forged = []
    for lt in logs[::3]:
        stamp = int(rng.choice([lt - int(rng.uniform(1.5, 30.0) * 1e9),
                                lt + int(rng.uniform(1.0, 30.0) * 1e9), 0]))
        forged.append((lt + 1, bi.encode("/dfls/fan/thrust", {"thrust": 700.0},
                                         max(stamp, 0))))

    def add(w: BagWriter) -> None:
        for lt, msg in forged:
            w.write_message("/dfls/fan/thrust", msg, lt)

    fuzzed = _rewrite(path, tmp_path / "fuzzed", lambda i, lt: lt, extra=add)
    an = analyze(fuzzed)
    assert dumps_strict(an.metrics) == base
    assert an.signals.topics["/dfls/fan/thrust"].decode_errors == len(forged)


def test_profile_from_the_run_metadata_not_the_received_previews(truth_bag, tmp_path):
    from dfls_ros.metrics import dumps_strict

    path, run = truth_bag
    lossy = write_run_bag(tmp_path / "lossy", run, truth=True, preview_every=7)
    full = analyze(path)
    got = analyze(lossy)
    assert dumps_strict(got.metrics) == dumps_strict(full.metrics)
    assert "profile 'takeoff_preparation'" in got.signals.profile_note
    # no profile in the run metadata: the previews (and a warning that says so)
    nameless = write_run_bag(tmp_path / "nameless", run, truth=True,
                             run_metadata={"controller": "pi-lut"})
    an = analyze(nameless)
    assert any("reference from the recorded previews" in w for w in an.signals.warnings)
    assert_close_tree(json.loads(dumps_strict(an.metrics["thrust_rel_err_pct"])),
                       json.loads(dumps_strict(full.metrics["thrust_rel_err_pct"])))


def test_profile_text_stored_in_the_bag_wins_over_the_name(truth_bag, tmp_path):
    """dfls-bench stores the profile's text (parameter files record): a later edit of the
    profile file, or a machine without it, analyses the same run the same way."""
    import yaml

    from dfls_ros.analysis.extract import PARAMETER_FILES_RECORD
    from dfls_ros.bag.recorder import PARAMETER_FILES_RECORD as RECORDER_RECORD
    from dfls_ros.profiles import profiles_dir

    assert PARAMETER_FILES_RECORD == RECORDER_RECORD
    path, _ = truth_bag
    text = yaml.safe_load((profiles_dir() / "takeoff_preparation.yaml").read_text())
    text["thrust_kgf"] = [[t, 1.1 * v] for t, v in text["thrust_kgf"]]   # 10 % more
    src = "/elsewhere/my_profile.yaml"
    w_meta = {"profile_file": src}
    bag = _rewrite(path, tmp_path / "stored", lambda i, lt: lt, meta=w_meta,
                   extra=lambda w: w.add_metadata(PARAMETER_FILES_RECORD,
                                                  {src: yaml.safe_dump(text)}))
    an = analyze(bag)
    assert an.signals.profile_note.startswith("the profile text stored in the bag")
    assert an.signals.profile is not None and an.signals.profile.source == src
    np.testing.assert_allclose(an.signals.get("thrust_ref"),
                               1.1 * analyze(path).signals.get("thrust_ref"), rtol=1e-12)


def test_malformed_messages_are_counted_and_skipped(truth_bag, tmp_path):
    from geometry_msgs.msg import WrenchStamped
    from sensor_msgs.msg import JointState

    from dfls_ros.metrics import dumps_strict

    path, _ = truth_bag

    def junk(w: BagWriter) -> None:
        ns = _ns(3.05)
        w.write("/dfls/fan/thrust", b"\x00\x01\x00\x00garbage", ns)      # not CDR
        w.write_message("/dfls/engine/lambda", JointState(), ns)           # no position
        short = JointState(position=[1.0, 2.0])
        short.header.stamp.sec, short.header.stamp.nanosec = divmod(ns, 1_000_000_000)
        w.write_message("/dfls/sim/truth", short, ns)                       # 2 of 6 values
        nan = WrenchStamped()
        nan.header.stamp = short.header.stamp
        nan.wrench.force.z = float("nan")
        w.write_message("/dfls/sim/thrust_truth", nan, ns)
        w.write("/dfls/reference", b"\xff" * 7, ns)

    bag = _rewrite(path, tmp_path / "junk", lambda i, lt: lt, extra=junk)
    an = analyze(bag)
    st = an.signals.topics
    assert {n: st[n].decode_errors for n in ("/dfls/fan/thrust", "/dfls/engine/lambda",
                                             "/dfls/sim/truth", "/dfls/sim/thrust_truth",
                                             "/dfls/reference")} == dict.fromkeys(
        ("/dfls/fan/thrust", "/dfls/engine/lambda", "/dfls/sim/truth",
         "/dfls/sim/thrust_truth", "/dfls/reference"), 1)
    assert sum("could not be decoded" in w for w in an.signals.warnings) == 5
    assert dumps_strict(an.metrics) == dumps_strict(analyze(path).metrics)


def test_cli_json_is_strict(tmp_path):
    run = synthetic_run(duration=4.0)
    bag = write_run_bag(tmp_path / "nodiag", run, diagnostics=False)
    out = tmp_path / "m.json"
    assert analyze_main([str(bag), "--json", str(out), "--out", str(tmp_path / "rep")]) == 0

    def reject(name: str):
        raise ValueError(f"non-standard JSON constant {name}")

    m = json.loads(out.read_text(), parse_constant=reject)
    assert m["measured"]["step_ms"]["p99"] is None and m["step_ms"]["p50"] is None


def test_run_span_ends_at_the_run_duration(truth_bag, tmp_path):
    """Real time: the bag goes on after the run (the recorder stops last), the monitor stops
    listening ~0.3 s after the end; both score the run's span only, so they agree."""
    from dfls_ros.launch import summarise
    from dfls_ros.metrics import dumps_strict
    from dfls_ros.profiles import load_profile

    path, run = truth_bag
    bag = _rewrite(path, tmp_path / "short", lambda i, lt: lt, meta={"duration_s": "5.0"})
    data = monitor_data(run)
    late = T0_NS + 5_300_000_000
    data.truth = [r for r in data.truth if r[0] <= late]
    data.periods = {k: v for k, v in data.periods.items() if k <= late}
    want = json.loads(dumps_strict(summarise(data, load_profile("takeoff_preparation"),
                                             duration_s=5.0)))
    got = json.loads(dumps_strict(analyze(bag).metrics))
    assert got["n_samples"] == 31 and got["duration_s"] == 5.0   # 2.0 .. 5.0 s at 10 Hz
    assert got["controller_counts"]["periods"] == 51
    assert_close_tree({k: got[k] for k in want}, want)
