"""``dfls-bench``: the emulated bench run (the main job behind ``make bench``).

Starts every node as its own OS process with its ``config/<node>.yaml`` (plus a generated
params file with this run's settings), waits until the graph is up, runs a profile (default:
the paper's take-off preparation), records every topic to ``bags/<profile>_<timestamp>/``,
stops everything cleanly and prints a summary: tracking error ranges beside the paper's, loop
timing, the bag and the plots.

Modes: real time (default; the profile starts by the reference node's ``~/start`` service once
the graph is up) or ``--sim-time`` (lockstep ``/clock`` from ``sim_clock``; ``--speed X`` paces
it, ``--max-speed`` runs as fast as the graph allows; two runs with the same seed give the same
messages). Discovery defaults to this host only (``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``)
on a non-default domain (``--domain-id``, default 42), see ``docs/security.md``.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from dfls_ros.cli_args import seed as seed_arg
from dfls_ros.metrics import CONTROLLER_COUNTS as _CONTROLLER_COUNTS
from dfls_ros.metrics import LINK_COUNTS, PeriodRecord, RunRecord, dumps_strict, run_metrics
from dfls_ros.paths import bags_dir, config_dir

BENCH_NODES = ("engine_sim", "fan_sim")
GRAPH_NODES = (*BENCH_NODES, "reference_profile", "ampc_controller")
PAPER_RANGES = {"thrust_rel_err_pct": (-3.5, 1.0), "afr_rel_err_pct": (-2.1, 2.2)}
DEFAULT_DOMAIN_ID = 42


class LaunchError(RuntimeError):
    """The graph could not be started or a node died (the message says which and why)."""


# ---------------------------------------------------------------------------- processes
@dataclass
class Child:
    name: str
    proc: subprocess.Popen
    log: Path

    def tail(self, n: int = 15) -> str:
        try:
            lines = self.log.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join(lines[-n:])


def start_child(name: str, argv: list[str], env: dict[str, str], log_dir: Path) -> Child:
    log = log_dir / f"{name}.log"
    fh = open(log, "wb")
    proc = subprocess.Popen(argv, env=env, stdout=fh, stderr=subprocess.STDOUT,
                            stdin=subprocess.DEVNULL, start_new_session=True)
    fh.close()
    return Child(name, proc, log)


def stop_child(child: Child, timeout: float = 8.0) -> int | None:
    """SIGINT (clean shutdown), then SIGTERM, then SIGKILL of its process group; bounded."""
    return stop_children([child], timeout)[0]


def stop_children(children: list[Child], timeout: float = 8.0) -> list[int | None]:
    """:func:`stop_child` for several children at once (each signal goes to every one still
    running, then all are awaited: a node's clean shutdown takes ~0.15 s, so stopping five in
    turn took ~0.8 s); the return codes, in order."""
    for sig, wait in ((signal.SIGINT, timeout), (signal.SIGTERM, 3.0), (signal.SIGKILL, 3.0)):
        running = [c for c in children if c.proc.poll() is None]
        if not running:
            break
        for child in running:
            try:
                os.killpg(child.proc.pid, sig)
            except ProcessLookupError:
                pass
        deadline = time.monotonic() + wait
        for child in running:
            try:
                child.proc.wait(timeout=max(deadline - time.monotonic(), 0.0))
            except subprocess.TimeoutExpired:
                pass
    return [c.proc.poll() for c in children]


def node_argv(module: str, param_files: list[Path], log_level: str = "") -> list[str]:
    argv = [sys.executable, "-m", module, "--ros-args"]
    for f in param_files:
        argv += ["--params-file", str(f)]
    if log_level:
        argv += ["--log-level", log_level]
    return argv


# ---------------------------------------------------------------------------- the monitor
# counters the controller reports in /diagnostics, carried into the summary
CONTROLLER_COUNTS = _CONTROLLER_COUNTS


@dataclass
class RunData:
    """What the launcher's monitor node saw (for the summary; the bag has everything)."""

    truth: list[tuple[int, float, float, float, float, float, float]] = field(
        default_factory=list)   # t_ns, speed, torque, lambda, thrust(map), tps, fuel
    thrust_truth: dict[int, float] = field(default_factory=dict)
    thrust_meas: dict[int, float] = field(default_factory=dict)
    lambda_meas: dict[int, float] = field(default_factory=dict)
    newest_sample_ns: int = 0  # the newest truth / measured-thrust stamp (run progress)
    reference: dict[int, tuple[float, float]] = field(default_factory=dict)
    commands: list[tuple[int, float, float]] = field(default_factory=list)  # recv ns, u
    # one record per control period from the controller's /diagnostics, by the instant it
    # controls: when it ran (node clock), compute time, latency, cumulative counters
    periods: dict[int, PeriodRecord] = field(default_factory=dict)
    fallbacks: int = 0
    # the controller's own counters, from its /diagnostics (why a period was safe, late...)
    controller_counts: dict[str, int] = field(default_factory=dict)
    profile_start_ns: int | None = None
    # rejected messages: the monitor's own (a RejectCounter) and every node's, from the
    # rejected_messages / rejections keys of its /diagnostics status
    monitor_rejects: Any = None
    node_rejections: dict[str, dict[str, Any]] = field(default_factory=dict)
    clock_ns: int = 0
    wall_run_s: float = float("nan")
    first_tick_wall: float | None = None  # time.monotonic() at the first /clock (sim time)


def make_monitor(data: RunData, sim_time: bool = False, signals: bool = True):
    """An rclpy node in the launcher's process that collects the summary's signals. Without
    ``signals`` (sim time with a bag: the summary and signals.npz come from the bag) it reads
    only /clock, /diagnostics and the profile start: each subscriber costs every publisher
    and the run ~1 ms of CPU per lockstep tick (docs/graph.md, "Overhead budget")."""
    import json

    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.node import Node
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Header

    from dfls_ros.interface import InputGuard, load_interface, stamp_to_ns
    from dfls_ros.metrics import parse_period
    from dfls_ros.nodes.engine_sim import TRUTH_TOPIC
    from dfls_ros.nodes.fan_sim import THRUST_TRUTH_TOPIC
    from dfls_ros.nodes.reference_profile import PROFILE_START_TOPIC

    bi = load_interface()
    node = Node("dfls_bench_monitor")
    reliable = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    # every message through the contract's guarded decode: a bad one is counted and dropped
    # (wall-clock stamp checks in real time; sim-time stamps are not comparable with it)
    guard = InputGuard(bi, log=node.get_logger().warning, max_age_s=5.0,
                       clock_ns=None if sim_time else (lambda: time.time_ns()))
    data.monitor_rejects = guard.rejects

    def truth_cb(msg: JointState) -> None:  # internal to the simulated bench
        p, t = list(msg.position), stamp_to_ns(msg.header.stamp)
        if len(p) < 6 or not all(math.isfinite(v) for v in p[:6]):
            guard.reject(TRUTH_TOPIC, "bad_length" if len(p) < 6 else "nonfinite",
                         f"{len(p)} positions")
            return
        if data.truth and data.truth[-1][0] == t:
            return  # a repeated lockstep tick resends the identical sample
        data.truth.append((t, p[0], p[1], p[2], p[3], p[4], p[5]))
        data.newest_sample_ns = max(data.newest_sample_ns, t)

    def thrust_truth_cb(msg: Any) -> None:
        v = float(msg.wrench.force.z)
        if not math.isfinite(v):
            guard.reject(THRUST_TRUTH_TOPIC, "nonfinite", f"thrust={v!r}")
            return
        data.thrust_truth[stamp_to_ns(msg.header.stamp)] = v

    def thrust_cb(msg: Any) -> None:
        d = guard.decode("/dfls/fan/thrust", msg)
        if d is not None:
            data.thrust_meas[d.stamp_ns] = d.signals["thrust"]
            data.newest_sample_ns = max(data.newest_sample_ns, d.stamp_ns)

    def lambda_cb(msg: Any) -> None:
        d = guard.decode("/dfls/engine/lambda", msg)
        if d is not None:
            data.lambda_meas[d.stamp_ns] = d.signals["lambda"]

    def ref_cb(msg: Any) -> None:
        d = guard.decode("/dfls/reference", msg)
        if d is not None:
            for t, v in zip(d.times.tolist(), d.values.tolist(), strict=True):
                data.reference[int(t)] = (v[0], v[1])

    def cmd_cb(msg: Any) -> None:
        d = guard.decode("/dfls/cmd/actuators", msg)
        if d is not None:
            data.commands.append((time.monotonic_ns(), 100.0 * d.signals["throttle_cmd"],
                                  d.signals["fuel_flow_cmd"]))

    def diag_cb(msg: DiagnosticArray) -> None:
        for st in msg.status:
            try:  # every node's rejection counters (dfls_ros.interface.RejectCounter)
                kv = {k.key: k.value for k in st.values}
                if "rejected_messages" in kv:
                    data.node_rejections[st.name] = {
                        "total": int(kv["rejected_messages"]),
                        "by_topic": json.loads(kv.get("rejections") or "{}")}
            except (ValueError, TypeError):
                pass
            if st.name != "ampc_controller":
                continue
            kv = {k.key: k.value for k in st.values}
            period = parse_period(kv)
            if period is not None:
                data.periods[period[0]] = period[1]
            try:
                data.fallbacks = int(kv.get("fallbacks", data.fallbacks))
                data.controller_counts.update(
                    {k: int(kv[k]) for k in CONTROLLER_COUNTS + LINK_COUNTS if k in kv})
            except (KeyError, ValueError):
                pass

    def start_cb(msg: Header) -> None:
        data.profile_start_ns = stamp_to_ns(msg.stamp)

    def clock_cb(msg: Clock) -> None:
        data.clock_ns = stamp_to_ns(msg.clock)
        if data.first_tick_wall is None:
            data.first_tick_wall = time.monotonic()

    node.create_subscription(DiagnosticArray, "/diagnostics", diag_cb, 50)
    node.create_subscription(Header, PROFILE_START_TOPIC, start_cb,
                             QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                                        durability=DurabilityPolicy.TRANSIENT_LOCAL))
    node.create_subscription(Clock, "/clock", clock_cb, reliable)
    if not signals:  # sim time with a bag: the summary's signals come from the bag
        return node
    node.create_subscription(JointState, TRUTH_TOPIC, truth_cb, reliable)
    node.create_subscription(bi.msg_type("/dfls/fan/thrust"), THRUST_TRUTH_TOPIC,
                             thrust_truth_cb, reliable)
    node.create_subscription(bi.msg_type("/dfls/fan/thrust"), "/dfls/fan/thrust", thrust_cb,
                             bi.qos("/dfls/fan/thrust"))
    node.create_subscription(bi.msg_type("/dfls/engine/lambda"), "/dfls/engine/lambda",
                             lambda_cb, bi.qos("/dfls/engine/lambda"))
    node.create_subscription(bi.msg_type("/dfls/reference"), "/dfls/reference", ref_cb,
                             bi.qos("/dfls/reference"))
    node.create_subscription(bi.msg_type("/dfls/cmd/actuators"), "/dfls/cmd/actuators",
                             cmd_cb, reliable)
    return node


def run_record(data: RunData) -> RunRecord:
    """The monitor's signals keyed by stamp (a stamp seen twice: its first sample)."""
    truth: dict[int, tuple[float, ...]] = {}
    for row in data.truth:
        truth.setdefault(int(row[0]), tuple(row[1:]))
    return RunRecord(
        truth=truth, thrust_truth=dict(data.thrust_truth), thrust_meas=dict(data.thrust_meas),
        lambda_meas=dict(data.lambda_meas), periods=dict(data.periods),
        commands_nonfinite=sum(not (math.isfinite(c[1]) and math.isfinite(c[2]))
                               for c in data.commands))


def summarise(data: RunData, profile: Any, t_skip: float = 2.0, duration_s: float | None = None,
              sim_time: bool = False) -> dict[str, Any]:
    """Tracking metrics of the run: :func:`dfls_ros.metrics.run_metrics`, the function
    ``dfls-analyze`` applies to the bag, so a recorded run analyses to this summary.

    The reference is the profile the reference node serves, evaluated at each sample's time
    since the profile start (as dfls-sim does): the previews the monitor received are only
    the proof that the node ran. A latched preview topic keeps one message, so a monitor
    that falls behind a fast sim-time run (2 s of preview is 90 ms of wall time at 23x) would
    see gaps, and interpolating across a gap at a ramp corner made errors of several %.
    Without the simulator's truth topics (a real bench) the errors are on the measurements."""
    if data.profile_start_ns is None or not data.reference:
        raise LaunchError("the run produced no data to summarise (see the node logs)")
    if not data.truth and (not data.thrust_meas or not data.lambda_meas):
        raise LaunchError("no thrust/lambda data to summarise (see the node logs)")
    try:
        return run_metrics(run_record(data), profile.values, data.profile_start_ns,
                           duration_s, sim_time, t_skip=t_skip)
    except ValueError as exc:
        raise LaunchError(f"cannot summarise the run: {exc} (see the node logs)") from None


def print_summary(m: dict[str, Any], args: argparse.Namespace, run_dir: Path | None) -> None:
    def rng(key: str) -> str:
        v = m.get(key, {})
        return f"{v.get('min', float('nan')):+.2f} % .. {v.get('max', float('nan')):+.2f} %"

    p_t, p_a = PAPER_RANGES["thrust_rel_err_pct"], PAPER_RANGES["afr_rel_err_pct"]
    lines = [
        "",
        f"== dfls-bench: {args.profile} / {args.controller} / "
        f"{'sim time' if args.sim_time else 'real time'} ({m.get('scheduling', 'default')} "
        "scheduling) ==",
        f"thrust relative error  {rng('thrust_rel_err_pct'):>22}   paper {p_t[0]:+.1f} % .. "
        f"{p_t[1]:+.1f} %",
        f"AFR relative error     {rng('afr_rel_err_pct'):>22}   paper {p_a[0]:+.1f} % .. "
        f"{p_a[1]:+.1f} %",
        f"thrust RMSE {m['thrust_rmse_kgf']:.3f} kgf, AFR RMSE {m['afr_rmse']:.4f}, "
        f"diverged: {m['diverged']}, fallbacks: {m['fallbacks']}, "
        f"safe periods: {m['safe_periods']}" + (
            " (stale inputs {stale_inputs}, invalid inputs {invalid_inputs}, reference faults "
            "{reference_faults})".format(**m["controller_counts"])
            if m["safe_periods"] else ""),
        f"controller step  p50 {m['step_ms']['p50']:.2f} ms  p99 {m['step_ms']['p99']:.2f} ms",
    ]
    if "sensor_to_command_ms" in m:
        lt = m["sensor_to_command_ms"]
        lines.append(f"sensor->command  p50 {lt['p50']:.2f} ms  p99 {lt['p99']:.2f} ms")
    else:  # sim time: latency and jitter are wall-clock figures
        lines.append("sensor->command, control period jitter: n/a (sim time)")
    if "control_period_jitter_ms" in m:
        j = m["control_period_jitter_ms"]
        lines.append(f"control period jitter  p50 {j['p50']:.2f} ms  p99 {j['p99']:.2f} ms")
        d = m["period_start_delay_ms"]
        lines.append(f"period start after its instant  p50 {d['p50']:.2f} ms  "
                     f"p99 {d['p99']:.2f} ms")
    lines.append(f"errors computed on the {m.get('outputs', 'true plant output')}"
                 + (" (from the bag)" if m.get("summary_source") == "bag" else ""))
    ls = m.get("lockstep")
    if ls:
        lines.append(
            f"lockstep: {ls['error']}" if "error" in ls else
            f"lockstep: {ls['ticks']} ticks, {ls['repeated_ticks']} repeated, "
            f"{ls['ack_timeouts']} acknowledgement timeouts" + (
                "" if ls["repeatable"] else
                " (ticks advanced without every acknowledgement: NOT repeatable)"))
    rej = {k: v["total"] for k, v in m.get("rejections", {}).items() if v.get("total")}
    if rej:
        lines.append("rejected messages (dropped): " + ", ".join(
            f"{k} {n}" for k, n in sorted(rej.items())))
    if run_dir is not None:
        lines.append(f"run directory: {run_dir}")
    if "bag" in m:
        lines.append(f"bag: {m['bag']}  (dfls-analyze {m['bag']})")
    if "analysis" in m:
        lines.append(f"plots and report: {m['analysis']}")
    if "analysis_error" in m:
        lines.append(f"analysis of the bag failed: {m['analysis_error']}")
    print("\n".join(lines), flush=True)


# ---------------------------------------------------------------------------- the run
def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="dfls-bench",
        description="Run the emulated DFLS bench: every node in its own process, a reference "
                    "profile, all traffic recorded to an MCAP bag, a summary at the end.")
    ap.add_argument("--profile", default="takeoff_preparation",
                    help="profile name in config/profiles/ or a YAML file")
    ap.add_argument("--controller", default="ampc",
                    help="ampc | ampc-paper | ampc-speed | linear-mpc | sl-mpc | pi-lut")
    ap.add_argument("--duration", type=float, help="run length [s] (default: the profile's)")
    ap.add_argument("--plant-params", help="YAML overriding the simulated plant's parameters, "
                                           "or a scenario name of config/scenarios (dfls-sim "
                                           "--list-scenarios; the controller keeps its model)")
    ap.add_argument("--seed", type=seed_arg, default=0, help="sensor noise seed")
    ap.add_argument("--adaptation", action="store_true",
                    help="the AMPC adapts its model online (adaptation.enabled; issue 12)")
    ap.add_argument("--no-record", action="store_true", help="do not record a bag")
    ap.add_argument("--no-figures", action="store_true",
                    help="the run's analysis without its figures (report.md only; ~3 s less "
                         "per run; `dfls-analyze BAG` draws them later)")
    ap.add_argument("--sim-time", action="store_true", help="lockstep simulated time (/clock)")
    speed = ap.add_mutually_exclusive_group()
    speed.add_argument("--speed", type=float, default=1.0,
                       help="sim-time pacing: sim seconds per wall second (default 1)")
    speed.add_argument("--max-speed", action="store_true",
                       help="sim time as fast as the graph allows")
    ap.add_argument("--compose", action="store_true",
                    help="with --sim-time: run the simulated graph's nodes in one process "
                         "(a component container; much faster lockstep on small machines)")
    ap.add_argument("--out", help="run directory (default bags/<profile>_<timestamp>)")
    ap.add_argument("--json", help="write the summary metrics JSON here ('-' = stdout)")
    ap.add_argument("--domain-id", type=int,
                    help=f"ROS_DOMAIN_ID (default: $ROS_DOMAIN_ID or {DEFAULT_DOMAIN_ID})")
    ap.add_argument("--live", action="store_true", help="also start the Foxglove bridge")
    ap.add_argument("--bench", choices=("sim", "device"), default="sim",
                    help="sim: engine_sim + fan_sim nodes; device: the emulated bench "
                         "electronics (bench_device, UDP wire protocol) behind bench_driver")
    ap.add_argument("--device-port", type=int, default=0,
                    help="--bench device: bench_device's UDP port (default: a free port)")
    ap.add_argument("--driver-port", type=int, default=0,
                    help="--bench device: bench_driver's UDP port for telemetry (default: a "
                         "free port)")
    ap.add_argument("--link-proxy", default=None, metavar="DRIVER_SIDE:DEVICE_SIDE",
                    help="--bench device, tests: route the link through a proxy on loopback "
                         "(test/fault_proxy.py): the driver sends to port DRIVER_SIDE, the "
                         "device to port DEVICE_SIDE; the proxy forwards to --device-port and "
                         "--driver-port")
    ap.add_argument("--no-sensor-noise", action="store_true",
                    help="--bench device: the emulated electronics add no sensor noise "
                         "(measured = true output, so tracking is scored on the plant)")
    ap.add_argument("--startup-timeout", type=float, default=60.0,
                    help="wall-clock bound on the graph coming up [s]")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    ap.add_argument("--log-level", default="", help="ROS log level of the nodes (e.g. debug)")
    rt = ap.add_mutually_exclusive_group()
    rt.add_argument("--realtime", action="store_true",
                    help="require SCHED_RR for the bench and controller processes (needs root "
                         "or CAP_SYS_NICE; error if not permitted). Real-time runs use it by "
                         "default where permitted: it removes the jitter a shared host adds")
    rt.add_argument("--no-realtime", action="store_true",
                    help="default scheduling even where SCHED_RR is permitted")
    return ap


def _write_params(path: Path, node: str, params: dict[str, Any]) -> Path:
    path.write_text(yaml.safe_dump({node: {"ros__parameters": params}}, sort_keys=False))
    return path


def _env(args: argparse.Namespace) -> dict[str, str]:
    env = dict(os.environ)
    if args.domain_id is not None:
        env["ROS_DOMAIN_ID"] = str(args.domain_id)
    env.setdefault("ROS_DOMAIN_ID", str(DEFAULT_DOMAIN_ID))
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    env["PYTHONUNBUFFERED"] = "1"
    return env


def run(args: argparse.Namespace) -> dict[str, Any]:
    import rclpy

    from dfls_ros.nodes.common import make_executor
    from dfls_ros.plant import DFLSPlant, load_plant_params
    from dfls_ros.plant.trim import steady_state_inputs
    from dfls_ros.profiles import check_duration, load_profile

    profile = load_profile(args.profile)
    try:
        duration = check_duration(args.duration if args.duration is not None
                                  else profile.duration_s, "--duration")
    except ValueError as exc:
        raise LaunchError(str(exc)) from None
    plant_file = ""
    if args.plant_params:  # a file, or a scenario of config/scenarios by name (as dfls-sim)
        from dfls_ros.plant.drift import resolve_scenario

        try:
            plant_file = str(resolve_scenario(args.plant_params).resolve())
        except ValueError as exc:
            raise LaunchError(str(exc)) from None
    bench = DFLSPlant(load_plant_params(overrides=plant_file or None))
    u0 = steady_state_inputs(bench, *profile.value(0.0))
    stamp = datetime.now().strftime("%Y%m%d_%H%M%S")
    run_dir = Path(args.out) if args.out else bags_dir() / f"{profile.name}_{stamp}"
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "logs").mkdir(exist_ok=True)
    pdir = run_dir / "params"
    pdir.mkdir(exist_ok=True)
    sim = bool(args.sim_time)
    common = {"use_sim_time": sim}
    overrides = {
        "engine_sim": {**common, "plant_params": plant_file, "initial_tps_pct": float(u0[0]),
                       "initial_fuel_kg_s": float(u0[1]), "lockstep": sim,
                       "seed": int(args.seed)},
        "fan_sim": {**common, "plant_params": plant_file, "seed": int(args.seed) + 1000,
                    "profile": args.profile, "lockstep": sim},
        "reference_profile": {**common, "profile": args.profile, "autostart": sim,
                              "lockstep": sim},
        "ampc_controller": {**common, "controller": args.controller, "lockstep": sim,
                            "initial_tps_pct": float(u0[0]),
                            "initial_fuel_kg_s": float(u0[1]),
                            **({"adaptation.enabled": "true"} if args.adaptation else {})},
    }
    env = _env(args)
    children: list[Child] = []
    scheduling = "default"
    rclpy.init(args=None, domain_id=int(env["ROS_DOMAIN_ID"]))
    os.environ.update({k: env[k] for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")})
    data = RunData()
    # sim time with a bag: the bag is the summary's and signals.npz's source (lossless)
    from_bag = sim and not args.no_record
    monitor = make_monitor(data, sim_time=sim, signals=not from_bag)
    executor = make_executor()  # the lean executor (nodes/common.py): less CPU per callback
    executor.add_node(monitor)
    try:
        if not args.no_record:
            if importlib.util.find_spec("dfls_ros.bag.recorder") is None:
                print("dfls-bench: recorder not available; running without a bag",
                      file=sys.stderr)
                args.no_record = True
            else:
                rec = _write_params(pdir / "mcap_recorder.yaml", "mcap_recorder", {
                    **common, "output": str(run_dir / "bag"),
                    "custom_data": [f"profile={profile.name}", f"controller={args.controller}",
                                    f"seed={args.seed}",
                                    f"plant_params={plant_file or 'nominal'}",
                                    f"mode={'sim_time' if sim else 'real_time'}",
                                    f"duration_s={duration!r}",
                                    f"profile_file={profile.source}",
                                    f"package_version={_version()}"],
                    # the profile's text goes into the bag: dfls-analyze scores against it
                    "parameter_files": [profile.source] if profile.source else [""],
                    # sim time: the recorder is a lockstep participant (lossless, log time =
                    # the tick of publication; dfls_ros.bag.recorder, docs/graph.md)
                    "lockstep": sim, "lockstep_nodes": list(GRAPH_NODES)})
                children.append(start_child("mcap_recorder",
                                            node_argv("dfls_ros.bag.recorder", [rec]), env,
                                            run_dir / "logs"))
        if args.bench == "device":
            children.extend(_start_device(args, env, run_dir, plant_file, pdir, u0))
        composed = args.compose and sim and args.bench == "sim"
        if args.compose and not composed:
            raise LaunchError("--compose needs --sim-time and the simulated bench")
        clock_status = run_dir / "logs" / "sim_clock_status.json"
        participants = ["engine_sim", "reference_profile"] + (
            [] if args.no_record else ["mcap_recorder"])
        files_of = {}
        for name in (GRAPH_NODES if args.bench == "sim" else GRAPH_NODES[2:]):
            files_of[name] = [config_dir() / f"{name}.yaml",
                              _write_params(pdir / f"{name}.yaml", name, overrides[name])]
            if not composed:
                children.append(start_child(name, node_argv(f"dfls_ros.nodes.{name}",
                                                            files_of[name], args.log_level),
                                            env, run_dir / "logs"))
        if sim and not composed:
            # started with the others (its start-up and discovery overlap theirs), it waits
            # for the ~/start call once the graph is up
            clock = _write_params(pdir / "sim_clock.yaml", "sim_clock", {
                "speed": 0.0 if args.max_speed else float(args.speed),
                "duration_s": duration, "participants": participants,
                "status_file": str(clock_status),
                "start_timeout_s": args.startup_timeout + 30.0, "autostart": False})
            children.append(start_child("sim_clock", node_argv(
                "dfls_ros.nodes.sim_clock", [config_dir() / "sim_clock.yaml", clock]), env,
                run_dir / "logs"))
        if args.live:
            children.append(start_child("foxglove_bridge", [sys.executable, "-m",
                                                            "dfls_ros.live"], env,
                                        run_dir / "logs"))
        if composed:
            clock = _write_params(pdir / "sim_clock.yaml", "sim_clock", {
                "speed": 0.0 if args.max_speed else float(args.speed), "duration_s": duration,
                "participants": participants, "status_file": str(clock_status),
                "start_timeout_s": args.startup_timeout + 30.0, "autostart": False})
            files = [f for name in GRAPH_NODES for f in files_of[name]]
            files += [config_dir() / "sim_clock.yaml", clock]
            children.append(start_child("container", node_argv(
                "dfls_ros.nodes.container", files, args.log_level) + ["--sim-clock"], env,
                run_dir / "logs"))
        if args.realtime or not (sim or args.no_realtime):
            scheduling = _make_realtime(children, required=args.realtime)
        _wait_for_graph(monitor, executor, children, args.startup_timeout, sim,
                        recording=not args.no_record)
        if sim:  # the clock waits for us: nothing is missed by the recorder or the monitor
            _call_trigger(monitor, executor, children, "/sim_clock/start")
        elif not sim:
            if args.bench == "device":
                _call_trigger(monitor, executor, children, "/bench_driver/arm",
                              retry_s=ARM_RETRY_S)
            _call_trigger(monitor, executor, children, "/reference_profile/start")
        if data.profile_start_ns is None and (sim or composed):
            data.profile_start_ns = 0  # lockstep profiles start at sim time 0 (autostart)
        elif data.profile_start_ns is None:  # the latched start may still be on its way
            data.profile_start_ns = monitor.get_clock().now().nanoseconds
        wall0 = time.monotonic()
        _run_until(monitor, executor, children, data, duration, sim, args, wall0)
    except LaunchError as exc:
        recorder = next((c for c in children if c.name == "mcap_recorder"), None)
        if recorder is None or recorder.proc.poll() is None:
            raise
        # the recorder died: stop the run (below: the clock, then the controller, so the
        # bench idles on its command watchdog, then the rest) and say how to repair the bag
        bag = run_dir / "bag"
        raise LaunchError(f"{exc}\nthe recorder died during the run: the bench was brought "
                          f"to idle and every node stopped; the bag is unfinished, repair it "
                          f"with:\n  dfls-bag recover {bag}") from None
    finally:
        # the clock first, then the controller (the bench idles on its command watchdog rather
        # than the controller seeing its sensors go stale), the recorder last (it sees the
        # final messages)
        order = {"sim_clock": 0, "ampc_controller": 1, "mcap_recorder": 3}
        for rank in sorted({order.get(c.name, 2) for c in children}):
            stop_children([c for c in children if order.get(c.name, 2) == rank])
        remove_link_keys()  # --bench device: the run's key (a private temp directory)
        executor.shutdown()
        monitor.destroy_node()
        rclpy.try_shutdown()
    failed = [c for c in children if c.proc.returncode not in (0, -2, None)]
    for c in failed:
        print(f"dfls-bench: {c.name} exited with {c.proc.returncode}; log {c.log}",
              file=sys.stderr)
    analysis, report = (None, {}) if args.no_record else _analyse_bag(
        run_dir, figures=not args.no_figures)
    if sim and analysis is not None and "outputs" in analysis.metrics:
        # sim time: the bag is the lossless record (the recorder is in the lockstep; the
        # monitor is not and can miss messages at --max-speed), so the summary is its run
        # block: what dfls-analyze reports for this bag, by construction
        metrics = {k: v for k, v in analysis.metrics.items() if k != "measured"}
        metrics["summary_source"] = "bag"
    elif from_bag:  # the lean monitor collected no signals: without the bag's analysis there
        metrics = {"summary_source": "none"}  # is nothing to score; the rest is still kept
    else:
        metrics = summarise(data, profile, duration_s=duration, sim_time=sim)
        metrics["summary_source"] = "monitor"
    metrics.update(profile=profile.name, controller=args.controller, seed=args.seed,
                   duration_s=duration, mode="sim_time" if sim else "real_time",
                   scheduling=scheduling,
                   wall_s=data.wall_run_s, run_dir=str(run_dir))
    metrics["rejections"] = {"dfls_bench_monitor": data.monitor_rejects.as_dict(),
                             **data.node_rejections}
    if sim:
        metrics["lockstep"] = _read_clock_status(clock_status)
    if not args.no_record:
        metrics["bag"] = str(run_dir / "bag")
        metrics.update(report)
    (run_dir / "summary.json").write_text(dumps_strict(metrics) + "\n")
    if metrics["summary_source"] == "none":
        why = report.get("analysis_error", "no run block")
        raise LaunchError(f"the bag's analysis failed ({why}), so the run has no tracking "
                          f"summary; the bag and {run_dir / 'summary.json'} are kept "
                          f"(dfls-analyze {run_dir / 'bag'})")
    if from_bag and analysis is not None:
        data.truth, data.commands, data.thrust_meas = _bag_signals(run_dir / "bag", analysis)
    np.savez(run_dir / "signals.npz", truth=np.array(data.truth, dtype=float),
             commands=np.array([c[1:] for c in data.commands], dtype=float),
             thrust_meas=np.array(sorted(data.thrust_meas.items()), dtype=float))
    return metrics


def _bag_signals(bag: Path, analysis: Any) -> tuple[list, list, dict]:
    """signals.npz's truth rows, commands (in publication order) and measured thrust from
    the bag (and its analysis), as the monitor would have collected them."""
    from rclpy.serialization import deserialize_message

    from dfls_ros.bag.reader import BagReader
    from dfls_ros.interface import load_interface

    rec = analysis.signals.run
    truth = [(t, *v[:6]) for t, v in sorted(rec.truth.items())]
    bi = load_interface()
    topic = "/dfls/cmd/actuators"
    mtype = bi.msg_type(topic)
    commands = []
    with BagReader(bag) as reader:  # that topic only (the analysis read the rest)
        for m in reader.messages(topics=[topic]):
            d = getattr(bi.decode_checked(topic, deserialize_message(bytes(m.data), mtype)),
                        "signals", None)  # None: rejected, as the monitor's guard would
            if d is not None:
                commands.append((m.log_time_ns, 100.0 * d["throttle_cmd"], d["fuel_flow_cmd"]))
    return truth, commands, dict(rec.thrust_meas)


def _analyse_bag(run_dir: Path, figures: bool = True) -> tuple[Any, dict[str, Any]]:
    """(the bag's dfls-analyze Analysis or None, {figures and report | analysis_error}):
    problems are reported, never raised (the run's own summary must not be lost)."""
    analysis = None
    try:
        from dfls_ros.analysis.report import analyze, write_report

        analysis = analyze(run_dir / "bag")
        written = write_report([analysis], run_dir / "analysis", figures=figures)
        return analysis, {"analysis": str(run_dir / "analysis"),
                          "figures": {k: str(v) for k, v in written.items()}}
    except Exception as exc:  # noqa: BLE001 - a plotting or bag problem is reported
        return analysis, {"analysis_error": f"{type(exc).__name__}: {exc}"}


def _read_clock_status(path: Path) -> dict[str, Any]:
    """sim_clock's lockstep counters (its ``status_file``); ``ack_timeouts`` > 0 means ticks
    advanced without every acknowledgement, so the run is not repeatable."""
    try:
        status = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        return {"error": f"no lockstep status from sim_clock ({path}): {exc}"}
    status["repeatable"] = status.get("ack_timeouts", 1) == 0
    return status


def _version() -> str:
    from dfls_ros import __version__

    try:
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, timeout=5, cwd=Path(__file__).parent).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        rev = ""
    return f"{__version__}+{rev}" if rev else __version__


def _make_realtime(children: list[Child], required: bool, priority: int = 20) -> str:
    """SCHED_RR for the processes on the control path (all threads of each process); returns
    the scheduling in use. Not permitted: an error if ``required``, else every process goes
    back to default scheduling and a note says so."""
    done: list[int] = []
    for c in children:
        if c.name in ("mcap_recorder", "foxglove_bridge"):
            continue
        try:
            for tid in [int(t) for t in os.listdir(f"/proc/{c.proc.pid}/task")]:
                os.sched_setscheduler(tid, os.SCHED_RR, os.sched_param(priority))
                done.append(tid)
        except (PermissionError, FileNotFoundError, OSError) as exc:
            if required:
                raise LaunchError(f"--realtime: cannot set SCHED_RR for {c.name}: {exc}") \
                    from None
            for tid in done:
                try:
                    os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
                except OSError:
                    pass
            print(f"dfls-bench: default scheduling (SCHED_RR not permitted: {exc}); control "
                  "timing follows the host's load", file=sys.stderr)
            return "default"
    return "SCHED_RR"


def _check_children(children: list[Child]) -> None:
    for c in children:
        if c.proc.poll() is not None:
            raise LaunchError(f"{c.name} exited with code {c.proc.returncode} during the run:\n"
                              f"{c.tail()}")


def _wait_for_graph(monitor, executor, children, timeout: float, sim: bool,
                    recording: bool) -> None:
    """Until every contract topic has its publisher, the controller listens and (when
    recording) the recorder has subscribed to every contract topic (bounded)."""
    from dfls_ros.interface import load_interface

    bi = load_interface()
    need = [t.name for t in bi.topics.values() if t.direction != "controller_to_observer"]
    deadline = time.monotonic() + timeout

    def recorded(topic: str) -> bool:
        return any(i.node_name == "mcap_recorder"
                   for i in monitor.get_subscriptions_info_by_topic(topic))

    while True:
        _check_children(children)
        missing = [t for t in need if monitor.count_publishers(t) == 0]
        if recording:
            missing += [f"{t} (recorder)" for t in need if not recorded(t)]
        if not missing and monitor.count_subscribers("/dfls/fan/thrust") >= 2:
            if not sim or monitor.count_subscribers("/clock") >= len(GRAPH_NODES):
                return
        if time.monotonic() > deadline:
            raise LaunchError(f"graph not up after {timeout:.0f} s; no publisher on {missing}")
        executor.spin_once(timeout_sec=0.1)


#: how long the launcher retries arming a device bench whose driver is not ready yet (link
#: handshake, first telemetry) [s]
ARM_RETRY_S = 10.0


def _call_trigger(monitor, executor, children, service: str, retry_s: float = 0.0) -> None:
    """Call a Trigger service; a refusal is retried for ``retry_s`` (e.g. arming before the
    driver's first telemetry after its link handshake), then reported with its reason."""
    from std_srvs.srv import Trigger

    client = monitor.create_client(Trigger, service)
    deadline = time.monotonic() + 20.0
    while not client.wait_for_service(timeout_sec=0.2):
        _check_children(children)
        if time.monotonic() > deadline:
            raise LaunchError(f"service {service} did not appear")
    retry_until = time.monotonic() + retry_s
    while True:
        future = client.call_async(Trigger.Request())
        executor.spin_until_future_complete(future, timeout_sec=10.0)
        if future.done() and future.result().success:
            return
        why = future.result().message if future.done() else "no answer"
        if time.monotonic() >= retry_until:
            raise LaunchError(f"{service} failed: {why}")
        _check_children(children)
        again = time.monotonic() + 0.2
        while (left := again - time.monotonic()) > 0:
            executor.spin_once(timeout_sec=left)  # the graph runs on meanwhile


def _start_device(args, env, run_dir: Path, plant_file: str, pdir: Path, u0) -> list[Child]:
    """The emulated bench electronics (a plain process on UDP) and its ROS driver."""
    if args.sim_time:
        raise LaunchError("--bench device runs on the wall clock (a real transport); "
                          "it cannot be combined with --sim-time")
    def sensor_noise(node: str) -> dict[str, float]:  # the simulated bench's sensor models
        return yaml.safe_load((config_dir() / f"{node}.yaml").read_text())[node][
            "ros__parameters"]

    eng, fan = sensor_noise("engine_sim"), sensor_noise("fan_sim")
    device = [sys.executable, "-m", "dfls_ros.drivers.bench_device", "--seed", str(args.seed)]
    if not args.no_sensor_noise:
        device += ["--noise-thrust", str(fan["noise_thrust_n"]),
                   "--noise-lambda", str(eng["noise_lambda"]),
                   "--noise-speed", str(eng["noise_speed_rad_s"]),
                   "--noise-torque", str(eng["noise_torque_nm"]),
                   "--noise-pressure", str(eng["noise_pressure_pa"])]
    if plant_file:
        device += ["--plant-params", plant_file]
    # free UDP ports unless named: a second run (or a test) on this host must not collide
    dev_port, drv_port = _udp_ports(args.device_port, args.driver_port)
    to_device, to_driver = dev_port, drv_port
    if args.link_proxy:
        try:
            to_device, to_driver = (int(x) for x in args.link_proxy.split(":"))
        except ValueError:
            raise LaunchError(f"--link-proxy must be DRIVER_SIDE:DEVICE_SIDE ports, got "
                              f"{args.link_proxy!r}") from None
    # the link key: a fresh random key per run in a 0600 file in a private (0700) temporary
    # directory, named to both sides (never on a command line, never next to the bag; removed
    # at the end of the run, on an error, and at exit)
    key_file = make_link_key()
    try:
        device += ["--port", str(dev_port), "--peer", f"127.0.0.1:{to_driver}",
                   "--key-file", str(key_file)]
        ports = _write_params(pdir / "bench_driver.yaml", "bench_driver", {
            "device_host": "127.0.0.1", "device_port": to_device, "local_host": "127.0.0.1",
            "local_port": drv_port, "key_file": str(key_file)})
        driver = node_argv("dfls_ros.drivers.bench_driver",
                           [config_dir() / "bench_driver.yaml", ports], args.log_level)
        return [start_child("bench_device", device, env, run_dir / "logs"),
                start_child("bench_driver", driver, env, run_dir / "logs")]
    except BaseException:
        remove_link_keys()
        raise


LINK_KEY_FILE = "link.key"
_LINK_KEY_DIRS: list[Path] = []  # the private directories of this process's run keys


def make_link_key() -> Path:
    """A fresh random link key: ``link.key`` (0600) in a new private ``tempfile.mkdtemp``
    directory (0700), removed by :func:`remove_link_keys` (also registered at exit)."""
    import atexit
    import tempfile

    from dfls_ros.drivers.link_auth import write_key_file as write

    d = Path(tempfile.mkdtemp(prefix="dfls-link-"))
    if not _LINK_KEY_DIRS:
        atexit.register(remove_link_keys)
    _LINK_KEY_DIRS.append(d)
    try:
        return write(d / LINK_KEY_FILE)
    except BaseException:
        remove_link_keys()
        raise


def remove_link_keys() -> None:
    """Delete every run key directory made by :func:`make_link_key` in this process."""
    import shutil

    while _LINK_KEY_DIRS:
        shutil.rmtree(_LINK_KEY_DIRS.pop(), ignore_errors=True)


def _udp_ports(*wanted: int) -> list[int]:
    """The named UDP ports, a free loopback port for each 0 (bound together, so distinct;
    released just before the processes bind them)."""
    import socket

    socks, out = [], []
    try:
        for port in wanted:
            if not 0 <= port < 65536:
                raise LaunchError(f"UDP port out of range: {port}")
            if port:
                out.append(port)
                continue
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", 0))
            socks.append(s)
            out.append(s.getsockname()[1])
    finally:
        for s in socks:
            s.close()
    if len(set(out)) != len(out):
        raise LaunchError(f"--device-port and --driver-port must differ, got {out}")
    return out


def _run_until(monitor, executor, children, data: RunData, duration: float, sim: bool,
               args: argparse.Namespace, wall0: float) -> None:
    bar = None
    if not args.no_progress:
        from tqdm import tqdm

        mode = "sim" if sim else "real"
        bar = tqdm(total=round(duration, 1), unit="s", desc=f"{args.profile} ({mode})",
                   mininterval=0.5 if sys.stderr.isatty() else 5.0,
                   bar_format="{l_bar}{bar}| {n:.1f}/{total:.1f} s [{elapsed}<{remaining}]")
    limit = wall0 + duration * (1.0 if not sim or args.max_speed else 1.0 / args.speed) * 4 + 60
    try:
        while True:
            executor.spin_once(timeout_sec=0.05)
            _check_children(children)
            if data.profile_start_ns is None:
                elapsed = 0.0
            elif sim:  # sim time as far as any stream has got (the clock or the samples)
                elapsed = (max(data.clock_ns, data.newest_sample_ns)
                           - data.profile_start_ns) * 1e-9
            else:
                elapsed = time.monotonic() - wall0
            if bar is not None:  # update() honours tqdm's mininterval (no flood in logs)
                shown = round(min(max(elapsed, 0.0), duration), 1)
                if shown > bar.n:
                    bar.update(shown - bar.n)
            if elapsed >= duration:
                # the run itself: from the first tick in sim time (not the clock process's
                # start-up, 1-4 s here), and not the drain below
                data.wall_run_s = time.monotonic() - (data.first_tick_wall or wall0)
                break
            if time.monotonic() > limit:
                raise LaunchError(
                    f"the run took far longer than its duration; stopping (clock at "
                    f"{data.clock_ns * 1e-9:.2f} s, profile start {data.profile_start_ns}, "
                    f"{len(data.truth)} samples)")
        # let the last messages arrive: until the truth (or thrust) stream reaches the end of
        # the run, bounded (a fast sim-time run may still be in the middleware's queues)
        end_ns = (data.profile_start_ns or 0) + int((duration - 0.06) * 1e9)
        t_end = time.monotonic() + 10.0

        def behind() -> bool:  # every stream the summary reads has reached the end
            if not (data.thrust_meas or data.lambda_meas or data.truth):
                return False  # a monitor without signals (sim time: the bag has them)
            streams = [max(data.thrust_meas, default=0), max(data.lambda_meas, default=0)]
            if data.truth:  # the simulated bench's truth (none from a device bench)
                streams.append(data.truth[-1][0])
            return min(streams) < end_ns

        while time.monotonic() < t_end and behind():
            executor.spin_once(timeout_sec=0.05)
        t_tail = time.monotonic() + 0.3
        while time.monotonic() < t_tail:
            executor.spin_once(timeout_sec=0.05)
    finally:
        if bar is not None:
            bar.close()


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.speed is not None and not args.speed > 0:
        print("dfls-bench: --speed must be > 0", file=sys.stderr)
        return 2
    try:
        metrics = run(args)
    except KeyboardInterrupt:
        print("\ndfls-bench: interrupted; nodes stopped, the bag is finalised", file=sys.stderr)
        return 130
    except (LaunchError, ValueError, OSError) as exc:
        print(f"dfls-bench: {exc}", file=sys.stderr)
        return 1
    print_summary(metrics, args, Path(metrics["run_dir"]))
    if args.json:
        text = dumps_strict(metrics)
        if args.json == "-":
            print(text)
        else:
            Path(args.json).write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

