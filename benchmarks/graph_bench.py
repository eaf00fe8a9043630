"""The node graph's own overhead against its floors, in one run on one machine (issue 16).
Prints JSON.

Floors (what the graph cannot beat):

* ``dfls_sim``: the offline closed loop (plant + sensor noise + controller, no ROS) in this
  process: its *marginal* speed (sim seconds per wall second between a short and a long run,
  so start-up does not count) and its controller step (wall, p50/p99);
* ``dds_round_trip``: a ping-pong between two rclpy processes over the middleware
  (``Float64MultiArray``, reliable, the nodes' executor), SCHED_RR where permitted: pings
  2 ms apart (the issue's floor) and 50 ms apart (``idle_*``: both ends idle in between, as
  the hops of a control period come; ``latency_floor_idle_ms`` uses it).

Measured (``dfls-bench``, paper profile):

* ``lockstep``: sim time as fast as possible, WITH recording (the recorder is a lockstep
  participant), one process per node and ``--compose``d; speed = sim_clock's own count of
  sim time over the wall time from its first tick (``lockstep.wall_s``);
* ``real_time``: sensor->command latency, period start delay, jitter and step, default
  scheduling and SCHED_RR (``--realtime``, needs root or CAP_SYS_NICE); medians over
  ``--repeats`` runs of each run's p99.

``ratios`` sets them side by side with the issue-16 targets: lockstep >= 25 % (per process) and
>= 40 % (composed) of ``dfls_sim``'s marginal speed; latency p99 <= 2 x (round trip p50 +
controller step p50) and <= 3 ms. Every node is its own process; on a shared 2-core host these
numbers measure the scheduler as much as the code, so compare the ratios of one run.

With ``DFLS_RT_LOCK=FILE`` set, the wall-clock parts (the round trip, the lockstep runs, the
real-time runs) hold an flock on FILE, one section at a time, so that measurements of several
users of a shared host do not overlap (the lockstep runs are CPU-bound: another user's
real-time run would set their speed). ``--lockstep-nice -10`` runs the lockstep graph ahead of
the host's other (default-priority or niced) work, as SCHED_RR does for the real-time runs.
Unset (the default, and the test suite's smoke run): no lock, nothing to wait for.
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
PING_TOPIC, PONG_TOPIC = "/graph_bench/ping", "/graph_bench/pong"


def _env(domain: int) -> dict[str, str]:
    return dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")


def _cpu_of(tag: str) -> dict[str, int]:
    """CPU clock ticks (user + system) of the processes whose command line holds ``tag``,
    by role (the dfls_ros module each runs; the launcher is ``launch``)."""
    out: dict[str, int] = {}
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                argv = f.read().decode(errors="replace").split("\0")
            with open(f"/proc/{pid}/stat") as f:
                st = f.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if tag not in " ".join(argv):
            continue
        mod = next((a for a in argv if a.startswith("dfls_ros.")), None)
        if mod is not None:
            role = mod.rsplit(".", 1)[-1]
            out[role] = out.get(role, 0) + int(st[11]) + int(st[12])
    return out


def bench_run(extra: list[str], domain: int, duration: float, cpu: bool = False,
              nice: int = 0) -> dict:
    """One dfls-bench run's summary; with ``cpu``, ``cpu_samples``: (monotonic s, CPU ticks
    by process role) every 0.25 s while it runs. ``nice``: its processes' niceness change
    (negative: ahead of the host's other work; needs root)."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "m.json"
        log = Path(tmp) / "launch.log"
        with open(log, "w") as f:  # a file: nothing blocks on a full pipe meanwhile
            proc = subprocess.Popen([sys.executable, "-m", "dfls_ros.launch", "--no-progress",
                                     "--no-figures", "--duration", str(duration), "--out",
                                     str(Path(tmp) / "run"), "--json", str(out), *extra],
                                    env=_env(domain), stdout=f, stderr=subprocess.STDOUT,
                                    cwd=ROOT,
                                    preexec_fn=(lambda: os.nice(nice)) if nice else None)
            samples = []
            t_end = time.monotonic() + 900
            while cpu and proc.poll() is None and time.monotonic() < t_end:
                samples.append((time.monotonic(), _cpu_of(tmp)))
                time.sleep(0.25)
            try:
                proc.wait(timeout=max(t_end - time.monotonic(), 1))
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        stdout, stderr = log.read_text(), ""
        if proc.returncode != 0:
            raise RuntimeError(f"dfls-bench {extra} failed:\n{stdout[-2000:]}\n"
                               f"{stderr[-2000:]}")
        m = json.loads(out.read_text())
        if cpu:
            m["cpu_samples"] = samples
        if "--sim-time" in extra:
            m["steady_speed"] = _steady_speed(Path(tmp) / "run" / "bag")
        return m


def _steady_speed(bag: Path, skip_s: float = 2.0) -> float | None:
    """Sim seconds per wall second between the /clock tick at ``skip_s`` and the last one,
    from the ticks' publish times in the bag (the start-up's repeated ticks, discovery
    matching, are no part of the graph's speed, as dfls-sim's marginal speed leaves out its
    start-up; with a 25 s run at ~15x they were 10-50 % of the wall time)."""
    if not bag.exists():
        return None
    from dfls_ros.bag.reader import BagReader

    ticks: dict[int, int] = {}
    for msg in BagReader(bag).messages():
        if msg.topic == "/clock":
            d = bytes(msg.data)
            t = (int.from_bytes(d[4:8], "little", signed=True) * 1_000_000_000
                 + int.from_bytes(d[8:12], "little"))
            ticks.setdefault(t, msg.publish_time_ns)  # a repeated tick: its first publish
    run = sorted((t, w) for t, w in ticks.items() if t >= skip_s * 1e9)
    if len(run) < 10 or run[-1][1] <= run[0][1]:
        return None
    return (run[-1][0] - run[0][0]) / (run[-1][1] - run[0][1])


def _p(values: list[float], q: float) -> float | None:
    if not values:
        return None
    v = sorted(values)
    return v[min(len(v) - 1, int(math.ceil(q / 100.0 * len(v))) - 1)]


# ------------------------------------------------------------------------------- floors
def dfls_sim_floor(short_s: float, long_s: float) -> dict:
    """Marginal speed of the offline closed loop and its controller step."""
    from dfls_ros.sim import run_closed_loop

    run_closed_loop("takeoff_preparation", duration=1.0)  # imports, model load, caches
    walls = {}
    metrics = None
    for d in (short_s, long_s):
        t0 = time.perf_counter()
        r = run_closed_loop("takeoff_preparation", duration=d)
        walls[d] = time.perf_counter() - t0
        metrics = r.metrics
    marginal = (long_s - short_s) / max(walls[long_s] - walls[short_s], 1e-9)
    step = metrics["step_ms"] if metrics else {}
    return {"marginal_speed": marginal, "short_s": short_s, "long_s": long_s,
            "wall_s": [walls[short_s], walls[long_s]],
            "controller_step_ms": {"p50": step.get("p50"), "p99": step.get("p99")}}


def _realtime_threads(pid: int) -> bool:
    if os.geteuid() != 0:
        return False
    try:
        for tid in os.listdir(f"/proc/{pid}/task"):
            os.sched_setscheduler(int(tid), os.SCHED_RR, os.sched_param(20))
        return True
    except OSError:
        return False


def _default_threads(pid: int) -> None:
    try:
        for tid in os.listdir(f"/proc/{pid}/task"):
            os.sched_setscheduler(int(tid), os.SCHED_OTHER, os.sched_param(0))
    except OSError:
        pass


def echo_main() -> None:
    """``--echo``: answer every ping with the same message (the far end of the round trip)."""
    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Float64MultiArray

    from dfls_ros.nodes.common import make_executor

    rclpy.init()
    node = rclpy.create_node("graph_bench_echo")
    qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    pub = node.create_publisher(Float64MultiArray, PONG_TOPIC, qos)
    node.create_subscription(Float64MultiArray, PING_TOPIC, pub.publish, qos)
    ex = make_executor()
    ex.add_node(node)
    try:
        ex.spin()
    except BaseException:  # noqa: BLE001 - SIGINT / shutdown: just leave
        pass
    finally:
        rclpy.try_shutdown()


def dds_round_trip(domain: int, pings: int, idle_pings: int = 0) -> dict:
    """Ping-pong between this process and an echo process; RTT p50/p99 [ms], pings 2 ms
    apart (the path hot: the issue's floor) and, ``idle_*``, ``idle_pings`` 50 ms apart (as
    a control period's hops come: both ends idle in between; on this VM a wake-up from idle
    costs a few hundred us more per hop)."""
    os.environ.update(_env(domain))
    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Float64MultiArray

    from dfls_ros.nodes.common import make_executor

    echo = subprocess.Popen([sys.executable, __file__, "--echo"], env=_env(domain), cwd=ROOT)
    rclpy.init()
    node = rclpy.create_node("graph_bench_ping")
    qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    pub = node.create_publisher(Float64MultiArray, PING_TOPIC, qos)
    got: list[int] = []
    node.create_subscription(Float64MultiArray, PONG_TOPIC,
                             lambda m: got.append(time.perf_counter_ns()), qos)
    ex = make_executor()
    ex.add_node(node)
    rtts: list[float] = []
    rr = False
    try:
        deadline = time.monotonic() + 30.0
        while (pub.get_subscription_count() < 1 or node.count_publishers(PONG_TOPIC) < 1) \
                and time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.05)
        time.sleep(0.3)  # the echo's start-up threads exist now
        rr = _realtime_threads(echo.pid) and _realtime_threads(os.getpid())
        msg = Float64MultiArray()
        msg.data = [0.0] * 4
        idle: list[float] = []
        for i in range(pings + 10 + idle_pings):
            got.clear()
            t0 = time.perf_counter_ns()
            pub.publish(msg)
            t_end = time.monotonic() + 1.0
            while not got and time.monotonic() < t_end:
                ex.spin_once(timeout_sec=0.1)
            if got and 10 <= i < pings + 10:  # the first ones warm up the path
                rtts.append((got[0] - t0) * 1e-6)
            elif got and i >= pings + 10:
                idle.append((got[0] - t0) * 1e-6)
            time.sleep(0.002 if i < pings + 10 else 0.05)  # both ends sleep between pings
    finally:
        _default_threads(os.getpid())
        ex.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
        echo.terminate()
        try:
            echo.wait(timeout=10)
        except subprocess.TimeoutExpired:
            echo.kill()
    return {"p50_ms": _p(rtts, 50), "p99_ms": _p(rtts, 99), "pings": len(rtts),
            "lost": pings - len(rtts), "idle_p50_ms": _p(idle, 50), "idle_p99_ms": _p(idle, 99),
            "idle_pings": len(idle), "scheduling": "SCHED_RR" if rr else "default"}


# ------------------------------------------------------------------------------- graph
def cpu_per_tick(samples: list, speed: float | None) -> dict | None:
    """CPU per lockstep tick (0.1 s of sim time) and process [ms]: between the first and the
    last sample at which the clock runs (sim_clock or the container up, and still up),
    over the ticks run meanwhile (the run's speed times the window)."""
    clock = ("sim_clock", "container")
    run = [(t, c) for t, c in samples if any(k in c for k in clock)]
    if len(run) < 6 or not speed:
        return None
    (t0, c0), (t1, c1) = run[1], run[-2]  # the clock's start-up and stop are not the run's
    ticks = (t1 - t0) * speed * 10.0
    hz = os.sysconf("SC_CLK_TCK")
    out = {k: (c1[k] - c0.get(k, 0)) * 1e3 / hz / ticks for k in sorted(c1)}
    out["sum"] = sum(out.values())
    return {k: round(v, 2) for k, v in out.items()}


def lockstep(extra: list[str], domain: int, duration: float, nice: int = 0) -> dict:
    m = bench_run(["--sim-time", "--max-speed", *extra], domain, duration, cpu=True, nice=nice)
    ls = m.get("lockstep") or {}
    wall = ls.get("wall_s") or m.get("wall_s")
    sim = ls.get("sim_time_s") or m["duration_s"]
    speed = sim / wall if wall else None
    return {"sim_s": sim, "wall_s": wall, "speed": speed, "nice": nice,
            "steady_speed": m.get("steady_speed"),
            "cpu_ms_per_tick": cpu_per_tick(m.get("cpu_samples") or [], speed),
            "repeated_ticks": ls.get("repeated_ticks"), "ack_timeouts": ls.get("ack_timeouts"),
            "thrust_rel_err_pct": m.get("thrust_rel_err_pct"),
            "afr_rel_err_pct": m.get("afr_rel_err_pct")}


def timing(m: dict) -> dict:
    return {k: m.get(k) for k in ("sensor_to_command_ms", "period_start_delay_ms",
                                  "control_period_jitter_ms", "step_ms", "scheduling")}


def steal_ticks() -> int:
    """CPU time the hypervisor gave to other guests (field 8 of /proc/stat's cpu line)."""
    try:
        with open("/proc/stat") as f:
            return int(f.readline().split()[8])
    except (OSError, IndexError, ValueError):
        return -1


def real_time(extra: list[str], domain: int, duration: float, repeats: int) -> dict:
    runs, first = [], None
    for _ in range(repeats):
        s0 = steal_ticks()
        m = bench_run(["--no-record", *extra], domain, duration)
        runs.append({**timing(m), "steal_ticks": steal_ticks() - s0})
        first = first or m
    med = {k: statistics.median(r[k]["p99"] for r in runs)
           for k in ("sensor_to_command_ms", "period_start_delay_ms",
                     "control_period_jitter_ms")}
    med50 = {k: statistics.median(r[k]["p50"] for r in runs)
             for k in ("sensor_to_command_ms", "period_start_delay_ms")}
    keys = ("thrust_rel_err_pct", "afr_rel_err_pct")
    return {"median_p99_ms": med, "median_p50_ms": med50, "runs": runs,
            **{k: first.get(k) for k in keys}}


@contextlib.contextmanager
def rt_lock():
    """Hold the host's real-time measurement lock (flock on ``$DFLS_RT_LOCK``, if set) for
    one section."""
    path = os.environ.get("DFLS_RT_LOCK")
    if not path:
        yield
        return
    with open(path, "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _section(fn, *args, lock: bool = False) -> dict:
    if lock:
        with rt_lock():
            return _section(fn, *args)
    try:
        return fn(*args)
    except Exception as exc:  # noqa: BLE001 - reported in the JSON, the others still run
        return {"error": f"{type(exc).__name__}: {exc}"[:2000]}


def _ratio(a: float | None, b: float | None) -> float | None:
    return a / b if a is not None and b else None


def report(a: argparse.Namespace) -> dict:
    load0 = os.getloadavg()[0]
    floor = _section(dfls_sim_floor, *((1.0, 3.0) if a.smoke else (5.0, 25.0)))
    rtt = _section(dds_round_trip, a.domain, 30 if a.smoke else 300, 10 if a.smoke else 100,
                   lock=True)
    # the lockstep runs are CPU-bound: under the lock too (other users' real-time runs would
    # take their cores), ``--lockstep-nice`` ahead of the host's other work
    per_process = None if a.smoke else _section(lockstep, [], a.domain, a.duration,
                                                a.lockstep_nice, lock=True)
    composed = _section(lockstep, ["--compose"], a.domain, a.duration, a.lockstep_nice,
                        lock=True)
    rt = _section(real_time, ["--no-realtime"], a.domain, a.duration, a.repeats, lock=True)
    rr = (_section(real_time, ["--realtime"], a.domain, a.duration, a.repeats, lock=True)
          if os.geteuid() == 0 and not a.smoke else None)
    marginal = floor.get("marginal_speed")
    step50 = (floor.get("controller_step_ms") or {}).get("p50")
    rtt50 = rtt.get("p50_ms")
    lat_floor = rtt50 + step50 if rtt50 is not None and step50 is not None else None
    idle50 = rtt.get("idle_p50_ms")
    lat_floor_idle = idle50 + step50 if idle50 is not None and step50 is not None else None
    lat_rr = ((rr or {}).get("median_p99_ms") or {}).get("sensor_to_command_ms")
    ratios = {
        "lockstep_per_process_over_dfls_sim": _ratio((per_process or {}).get("speed"),
                                                     marginal),
        "lockstep_composed_over_dfls_sim": _ratio(composed.get("speed"), marginal),
        # the same from the second 2 s on (start-up's repeated ticks left out)
        "lockstep_steady_per_process_over_dfls_sim": _ratio(
            (per_process or {}).get("steady_speed"), marginal),
        "lockstep_steady_composed_over_dfls_sim": _ratio(composed.get("steady_speed"),
                                                         marginal),
        "latency_floor_ms": lat_floor,
        "latency_p99_sched_rr_over_floor": _ratio(lat_rr, lat_floor),
        # the same with the round trip of idle ends (50 ms apart, as the period's hops)
        "latency_floor_idle_ms": lat_floor_idle,
        "latency_p99_sched_rr_over_idle_floor": _ratio(lat_rr, lat_floor_idle),
        "latency_p99_sched_rr_ms": lat_rr,
    }
    return {
        "smoke": a.smoke,
        "duration_s": a.duration,
        "targets": {"lockstep_per_process_over_dfls_sim": 0.25,
                    "lockstep_composed_over_dfls_sim": 0.40,
                    "latency_p99_sched_rr_over_floor": 2.0, "latency_p99_sched_rr_ms": 3.0},
        "ratios": ratios,
        "floors": {"dfls_sim": floor, "dds_round_trip": rtt},
        "lockstep_with_recording": {"per_process": per_process, "composed": composed},
        "real_time_default_scheduling": rt,
        "real_time_sched_rr": rr,
        "cpu_count": os.cpu_count(),
        "load_average_1min": {"start": load0, "end": os.getloadavg()[0]},
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=25.0)
    ap.add_argument("--domain", type=int, default=None,
                    help="ROS_DOMAIN_ID (default: a free one, locked as the tests do)")
    ap.add_argument("--repeats", type=int, default=3, help="real-time runs per scheduling")
    ap.add_argument("--lockstep-nice", type=int, default=0,
                    help="niceness change of the lockstep runs (e.g. -10: ahead of the host's "
                         "other work, which otherwise sets their speed; needs root)")
    ap.add_argument("--smoke", action="store_true",
                    help="tiny run (3 s; floors, composed lockstep, one real-time run; SCHED_RR "
                         "and per-process lockstep skipped) to check that the benchmark works")
    ap.add_argument("--echo", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.echo:
        echo_main()
        return
    if a.smoke:
        a.duration, a.repeats = 3.0, 1
    lock = None
    if a.domain is None:
        from dfls_ros.domain_lock import acquire_domain

        lock = acquire_domain()
        a.domain = lock.domain_id
    try:
        doc = report(a)
    finally:
        if lock is not None:
            lock.release()
    print(json.dumps(_strict(doc), indent=2, allow_nan=False))


def _strict(v):
    """Strict JSON: non-finite floats -> null, numpy scalars -> float."""
    if isinstance(v, dict):
        return {k: _strict(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_strict(x) for x in v]
    if isinstance(v, (bool, int, str)) or v is None:
        return v
    try:
        f = float(v)
    except (TypeError, ValueError):
        return str(v)
    return f if math.isfinite(f) else None


if __name__ == "__main__":
    main()
