"""Benchmark of the MCAP recorder and player; prints one JSON document.

Measures, each with publishers in separate processes over real DDS (own ROS domain):

* ``sustained_rate``: small messages (std_msgs/Float64, reliable) at increasing rates; the
  highest rate recorded without loss (every sequence value present).  Target >= 10,000 msg/s.
* ``khz_topic``: a 1 kHz sensor topic (sensor_msgs/JointState, best effort) for 60 s
  (``--quick``: 10 s); drops = published - recorded.  Target 0.
* ``bench_load_cpu``: recorder CPU %% (of one core) with every topic of
  config/bench_interface.yaml published at its contract rate (10-20 Hz).
* ``player_timing``: replay of a bench-load bag plus a 1 kHz topic; publish time minus scheduled
  time inside the player, and at a receiving recorder (inter-arrival vs. recorded spacing).
  Target p99 <= 2 ms.  Run twice: default scheduling and ``--realtime`` (SCHED_RR).

Usage: ``python benchmarks/recorder_bench.py [--quick | --smoke]`` (``--smoke``: every section
for about a second, to check the benchmark runs; its numbers mean nothing).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / 'test'))

PY = sys.executable
#: Publisher history and recorder queue depth for the sustained-rate test: at 15 k msg/s a
#: depth of 1000 buffers only 66 ms, less than a scheduling stall on a loaded 2-core machine.
FAST_DEPTH = 10_000


# ---------------------------------------------------------------------- worker processes
def worker_fast(topic: str, rate: float, seconds: float) -> None:
    """Publish pre-serialized Float64 i (reliable, depth 1000) at ``rate`` for ``seconds``."""
    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Float64
    rclpy.init()
    node = rclpy.create_node('bench_fast')
    pub = node.create_publisher(Float64, topic, QoSProfile(
        depth=FAST_DEPTH, reliability=ReliabilityPolicy.RELIABLE))
    _wait_subs(pub)
    n = int(rate * seconds)
    head = b'\x00\x01\x00\x00'
    pack = struct.Struct('<d').pack
    t0 = time.perf_counter()
    for i in range(n):
        pub.publish(head + pack(float(i)))
        if i % 50 == 49:
            delay = t0 + (i + 1) / rate - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
    dt = time.perf_counter() - t0
    pub.wait_for_all_acked(rclpy.duration.Duration(seconds=10))
    print(json.dumps({'published': n, 'seconds': dt}), flush=True)
    node.destroy_node()
    rclpy.try_shutdown()


def worker_khz(topic: str, rate: float, seconds: float) -> None:
    """Publish JointState (best effort, sensor QoS) with position[0] = i."""
    import rclpy
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import JointState
    rclpy.init()
    node = rclpy.create_node('bench_khz')
    pub = node.create_publisher(JointState, topic, qos_profile_sensor_data)
    _wait_subs(pub)
    msg = JointState(name=['crankshaft'], position=[0.0], velocity=[300.0], effort=[40.0])
    n = int(rate * seconds)
    t0 = time.perf_counter()
    for i in range(n):
        msg.header.stamp = node.get_clock().now().to_msg()
        msg.position[0] = float(i)
        pub.publish(msg)
        delay = t0 + (i + 1) / rate - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
    dt = time.perf_counter() - t0
    time.sleep(0.5)
    print(json.dumps({'published': n, 'seconds': dt}), flush=True)
    node.destroy_node()
    rclpy.try_shutdown()


def worker_bench(seconds: float) -> None:
    """Publish every bench_interface.yaml topic at its rate_hz (its QoS class) for ``seconds``."""
    import rclpy
    import yaml
    from bag_pub import QOS, make_message

    from dfls_ros.bag.reader import get_message_class
    spec = yaml.safe_load((ROOT / 'config' / 'bench_interface.yaml').read_text())
    rclpy.init()
    node = rclpy.create_node('bench_load')
    pubs = []
    for t in spec['topics']:
        cls = get_message_class(t['type'])
        pubs.append((node.create_publisher(cls, t['name'], QOS[t['qos']]), t['type'],
                     float(t['rate_hz'])))
    for p, _t, _r in pubs:
        _wait_subs(p)
    t0 = time.perf_counter()
    nxt = [t0] * len(pubs)
    count = [0] * len(pubs)
    end = t0 + seconds
    while True:
        now = time.perf_counter()
        if now >= end:
            break
        for k, (p, tname, rate) in enumerate(pubs):
            if now >= nxt[k]:
                p.publish(make_message(tname, count[k], time.time_ns()))
                count[k] += 1
                nxt[k] += 1.0 / rate
        time.sleep(max(0.0, min(nxt) - time.perf_counter()))
    print(json.dumps({'published': sum(count), 'seconds': seconds}), flush=True)
    node.destroy_node()
    rclpy.try_shutdown()


def _wait_subs(pub, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while pub.get_subscription_count() < 1:
        if time.monotonic() > deadline:
            raise SystemExit('no subscriber')
        time.sleep(0.01)
    time.sleep(0.3)  # let the recorder's other endpoints match too (benchmark only)


# ---------------------------------------------------------------------- orchestration
class Procs:
    """Child processes in their own sessions, stopped by pid (group) at the end."""

    def __init__(self, env: dict[str, str]) -> None:
        self.env = env
        self.procs: list[subprocess.Popen] = []

    def start(self, args: list[str], **kw) -> subprocess.Popen:
        p = subprocess.Popen(args, env=self.env, start_new_session=True,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)
        self.procs.append(p)
        return p

    def stop(self, p: subprocess.Popen, sig: int = signal.SIGINT, timeout: float = 20.0):
        if p.poll() is None:
            try:
                os.killpg(p.pid, sig)
                p.wait(timeout=timeout)
            except (ProcessLookupError, subprocess.TimeoutExpired):
                with_kill(p)
        out, err = p.communicate(timeout=10)
        return p.returncode, out, err

    def close(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                with_kill(p)


def with_kill(p: subprocess.Popen) -> None:
    try:
        os.killpg(p.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    try:
        p.wait(timeout=5)
    except subprocess.TimeoutExpired:
        pass


def recorder_args(out: Path, **params) -> list[str]:
    args = [PY, '-m', 'dfls_ros.bag.recorder', '--ros-args', '-p', f'output:={out}']
    for k, v in params.items():
        args += ['-p', f'{k}:={v}']
    return args


def wait_recording(p: subprocess.Popen, timeout: float = 30.0) -> None:
    """Wait for the recorder's 'recording to' line (it logs to stderr)."""
    import selectors
    sel = selectors.DefaultSelector()
    sel.register(p.stderr, selectors.EVENT_READ)
    deadline = time.monotonic() + timeout
    buf = ''
    while time.monotonic() < deadline:
        if sel.select(timeout=0.2):
            line = p.stderr.readline()
            buf += line
            if 'recording to' in line:
                return
        if p.poll() is not None:
            break
    raise RuntimeError(f'recorder did not start: {buf}')


def cpu_seconds(pid: int) -> float:
    fields = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def run_publisher(procs: Procs, args: list[str], out: Path, rec_params: dict) -> tuple:
    rec = procs.start(recorder_args(out, **rec_params))
    wait_recording(rec)
    pub = procs.start([PY, __file__, '--worker', *args])
    pout, perr = pub.communicate(timeout=600)
    if pub.returncode != 0:
        raise RuntimeError(f'publisher failed: {perr[-2000:]}')
    code, _o, rerr = procs.stop(rec)
    if code != 0:
        raise RuntimeError(f'recorder exited {code}: {rerr[-2000:]}')
    return json.loads(pout.strip().splitlines()[-1]), rec


def bench_sustained(procs: Procs, tmp: Path, size: str) -> dict:
    from dfls_ros.bag import BagReader
    seconds = {'smoke': 0.5, 'quick': 3.0}.get(size, 5.0)
    rates = (1_000,) if size == 'smoke' else (5_000, 10_000, 15_000, 20_000, 30_000)
    trials = []
    best = 0
    for rate in rates:
        out = tmp / f'sustained_{rate}'
        info, _ = run_publisher(procs, ['fast', '/bench/fast', str(rate), str(seconds)], out,
                                {'regex': '^/bench/', 'queue_depth': FAST_DEPTH})
        values = [struct.unpack_from('<d', m.data, 4)[0]
                  for m in BagReader(out).messages(topics=['/bench/fast'])]
        recorded = len(values)
        gaps = info['published'] - len(set(values))
        achieved = info['published'] / info['seconds']
        lossless = gaps == 0 and recorded == info['published']
        trials.append({'target_rate': rate, 'published': info['published'],
                       'publisher_rate': round(achieved), 'recorded': recorded,
                       'lost': info['published'] - recorded, 'lossless': lossless})
        if lossless:
            best = max(best, round(achieved))
        else:
            break
        if achieved < 0.9 * rate:   # the publisher itself cannot go faster
            break
    return {'target_msg_s': 10_000, 'max_lossless_msg_s': best, 'seconds_per_trial': seconds,
            'queue_depth': FAST_DEPTH, 'trials': trials}


def bench_khz(procs: Procs, tmp: Path, size: str) -> dict:
    from dfls_ros.bag import BagReader
    seconds = {'smoke': 0.5, 'quick': 10.0}.get(size, 60.0)
    out = tmp / 'khz'
    info, _ = run_publisher(procs, ['khz', '/bench/khz', '1000', str(seconds)], out,
                            {'regex': '^/bench/'})
    r = BagReader(out)
    values = [m.msg.position[0] for m in r.read_messages(topics=['/bench/khz'])]
    return {'rate_hz': 1000, 'duration_s': seconds, 'published': info['published'],
            'recorded': len(values), 'drops': info['published'] - len(set(values)),
            'duplicates': len(values) - len(set(values)),
            'publisher_rate': round(info['published'] / info['seconds'])}


def bench_cpu(procs: Procs, tmp: Path, size: str) -> dict:
    window = {'smoke': 0.5, 'quick': 5.0}.get(size, 15.0)
    settle = 0.5 if size == 'smoke' else 3.0
    out = tmp / 'cpu'
    rec = procs.start(recorder_args(out))
    wait_recording(rec)
    pub = procs.start([PY, __file__, '--worker', 'bench', str(window + settle + 1.0)])
    # measure over a window that starts once the publisher is publishing
    time.sleep(settle)
    c0, t0 = cpu_seconds(rec.pid), time.monotonic()
    time.sleep(window)
    c1, t1 = cpu_seconds(rec.pid), time.monotonic()
    pout, _ = pub.communicate(timeout=120)
    code, _o, rerr = procs.stop(rec)
    if code != 0:
        raise RuntimeError(f'recorder exited {code}: {rerr[-2000:]}')
    from dfls_ros.bag import BagReader
    r = BagReader(out)
    info = json.loads(pout.strip().splitlines()[-1])
    return {'topics': sum(1 for t in r.topics if t.startswith('/dfls/')),
            'published_msgs_per_s': round(info['published'] / info['seconds'], 1),
            'recorder_cpu_percent': round(100.0 * (c1 - c0) / (t1 - t0), 2),
            'window_s': window}


def bench_player(procs: Procs, tmp: Path, size: str) -> dict:
    """Player timing, default scheduling and ``--realtime`` (SCHED_RR)."""
    src = make_player_bag(tmp, {'smoke': 0.5, 'quick': 5.0}.get(size, 15.0))
    return {'default': play_once(procs, tmp, src, ['--no-realtime']),
            'realtime': play_once(procs, tmp, src, ['--realtime']),
            'target_p99_ms': 2.0}


def make_player_bag(tmp: Path, seconds: float) -> Path:
    import yaml
    from bag_pub import make_message

    from dfls_ros.bag import BagWriter
    from dfls_ros.bag.metadata import qos_dict
    spec = yaml.safe_load((ROOT / 'config' / 'bench_interface.yaml').read_text())
    src = tmp / 'player_src'
    t0 = time.time_ns()
    events = []
    for t in spec['topics']:
        period = int(1e9 / t['rate_hz'])
        events += [(t0 + k * period, t['name'], t['type']) for k in range(int(seconds *
                                                                             t['rate_hz']))]
    events += [(t0 + k * 1_000_000 + 137, '/bench/khz', 'std_msgs/msg/Float64')
               for k in range(int(seconds * 1000))]
    events.sort()
    qos = {'sensor': qos_dict(reliability='best_effort', depth=5),
           'command': qos_dict(depth=1), 'latched': qos_dict(durability='transient_local',
                                                             depth=1)}
    with BagWriter(src) as w:
        for t in spec['topics']:
            w.add_topic(t['name'], t['type'], [qos[t['qos']]])
        w.add_topic('/bench/khz', 'std_msgs/msg/Float64', [qos_dict(depth=100)])
        for k, (ts, name, tname) in enumerate(events):
            w.write_message(name, make_message(tname, k, ts), ts)
    return src


def play_once(procs: Procs, tmp: Path, src: Path, extra: list[str]) -> dict:
    from dfls_ros.bag import BagReader
    tag = 'rt' if '--realtime' in extra else 'default'  # each run records to its own bag
    out = tmp / f'player_rec_{tag}'
    rec = procs.start(recorder_args(out, regex='^/(dfls|bench)/'))
    wait_recording(rec)
    stats = tmp / f'player_stats_{tag}.json'
    player = procs.start([PY, '-m', 'dfls_ros.bag.player', str(src), '--wait-for-subscribers',
                          '30', '--stats', str(stats), *extra])
    _o, perr = player.communicate(timeout=600)
    if player.returncode != 0:
        raise RuntimeError(f'player failed: {perr[-2000:]}')
    code, _o, rerr = procs.stop(rec)
    internal = json.loads(stats.read_text())
    # receiver side: arrival time minus the recorded schedule, after removing the median latency
    a = {(m.topic, m.data): m.log_time_ns for m in BagReader(src).messages()}
    errs = []
    recv = list(BagReader(out).messages())
    pairs = [(m.log_time_ns, a[(m.topic, m.data)]) for m in recv if (m.topic, m.data) in a]
    if pairs:
        r0, s0 = pairs[0]
        raw = sorted((r - r0) - (s - s0) for r, s in pairs)
        med = raw[len(raw) // 2]
        errs = sorted(abs(x - med) for x in raw)

    def pct(v, q):
        return round(v[min(len(v) - 1, int(q / 100 * (len(v) - 1)))] / 1e6, 3) if v else None

    src_reader = BagReader(src)
    return {'messages': internal['published'],
            'bag_seconds': round(src_reader.duration_ns / 1e9, 3),
            'msgs_per_s': round(src_reader.message_count / (src_reader.duration_ns / 1e9)),
            'internal_timing_error_ms': {k: round(v, 3) for k, v in
                                         internal['timing_error_ms'].items()},
            'receiver_timing_error_ms': {'p50': pct(errs, 50), 'p99': pct(errs, 99),
                                         'max': pct(errs, 100)},
            'received': len(recv)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--quick', action='store_true', help='shorter runs (1 kHz test: 10 s)')
    ap.add_argument('--smoke', action='store_true',
                    help='tiny runs (about 1 s each) to check that the benchmark works')
    ap.add_argument('--only', nargs='+', default=None,
                    choices=['sustained', 'khz', 'cpu', 'player'])
    ap.add_argument('--worker', nargs='+', default=None, help=argparse.SUPPRESS)
    ns = ap.parse_args()
    if ns.worker:
        kind, *rest = ns.worker
        if kind == 'fast':
            worker_fast(rest[0], float(rest[1]), float(rest[2]))
        elif kind == 'khz':
            worker_khz(rest[0], float(rest[1]), float(rest[2]))
        elif kind == 'bench':
            worker_bench(float(rest[0]))
        return
    from domain_lock import acquire_domain
    lock = acquire_domain()
    env = dict(os.environ, ROS_DOMAIN_ID=str(lock.domain_id),
               ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', PYTHONUNBUFFERED='1')
    procs = Procs(env)
    size = 'smoke' if ns.smoke else ('quick' if ns.quick else 'full')
    result: dict = {'quick': ns.quick, 'smoke': ns.smoke, 'cpus': os.cpu_count(),
                    'loadavg_start': os.getloadavg()[0]}
    wanted = ns.only or ['sustained', 'khz', 'cpu', 'player']
    funcs = {'sustained': bench_sustained, 'khz': bench_khz, 'cpu': bench_cpu,
             'player': bench_player}
    try:
        with tempfile.TemporaryDirectory(prefix='recorder_bench_') as tmpdir:
            for name in wanted:
                t = time.monotonic()
                try:
                    result[name] = funcs[name](procs, Path(tmpdir), size)
                except Exception as exc:  # noqa: BLE001 - report and go on
                    result[name] = {'error': repr(exc)}
                result[name]['wall_s'] = round(time.monotonic() - t, 1)
    finally:
        procs.close()
        lock.release()
    result['loadavg_end'] = os.getloadavg()[0]
    print(json.dumps(result, indent=2))


if __name__ == '__main__':
    main()
