"""Live-graph tests of mcap_recorder and bag_player: real publisher processes, real DDS, an
isolated domain per test; the bags are checked with an independent reader (rosbags)."""

from __future__ import annotations

import os
import shutil
import signal
import sys
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bag_helpers import (  # noqa: E402
    rosbags_decode,
    start_player,
    start_publisher,
    start_recorder,
    wait_exit,
    wait_output,
)
from bag_pub import SIM_T0_S, first_value, make_message  # noqa: E402
from domain_lock import acquire_domain  # noqa: E402
from proc_utils import output, stop_process, wait_for  # noqa: E402

from dfls_ros.bag import BagError, BagReader, BagWriter  # noqa: E402
from dfls_ros.bag.metadata import BagMetadata, qos_dict  # noqa: E402
from dfls_ros.bag.reader import recover_bag  # noqa: E402

pytestmark = [pytest.mark.timeout(120), pytest.mark.integration]

LATCHED = '/bagtest/reference'
SENSOR = '/bagtest/shaft'
LATE = '/bagtest/cmd'
N_SENSOR, N_LATE = 100, 200


def _env(domain: int) -> dict[str, str]:
    env = dict(os.environ)
    env.update(ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
               PYTHONUNBUFFERED='1')
    return env


def _stop_all(procs) -> None:
    for p in procs:
        if p.poll() is None:
            stop_process(p, timeout=10)


@pytest.fixture(scope='module')
def live_bag(tmp_path_factory):
    """Record a live graph: a latched topic published *before* the recorder starts, a
    best-effort sensor topic, and a reliable topic that appears only after recording began."""
    lock = acquire_domain()
    env = _env(lock.domain_id)
    out = tmp_path_factory.mktemp('live') / 'run1'
    procs = []
    try:
        latched = start_publisher(env, LATCHED, 'trajectory_msgs/msg/JointTrajectory',
                                  'latched', count=1, wait_subs=0, linger=90)
        procs.append(latched)
        wait_output(latched, 'PUBLISHED 1')
        params = out.parent / 'ampc_controller.yaml'
        params.write_text('ampc_controller:\n  ros__parameters:\n    horizon: 10\n')
        rec = start_recorder(env, out, custom_data=['profile=paper', 'seed=11'],
                             parameter_files=[str(params)])
        procs.append(rec)
        wait_output(rec, f'recording {LATCHED}')
        sensor = start_publisher(env, SENSOR, 'sensor_msgs/msg/JointState', 'sensor',
                                 rate=50, count=N_SENSOR)
        procs.append(sensor)
        wait_output(rec, f'recording {SENSOR}')
        late = start_publisher(env, LATE, 'std_msgs/msg/Float64MultiArray', 'reliable',
                               rate=200, count=N_LATE)
        procs.append(late)
        wait_output(sensor, 'ACKED', 60)
        wait_output(late, 'ACKED', 60)
        assert stop_process(rec, timeout=15) == 0, output(rec)
        yield out, output(rec)
    finally:
        _stop_all(procs)
        lock.release()


def test_recorded_live_graph_decodes_with_rosbags_and_matches_metadata(live_bag):
    out, (_stdout, stderr) = live_bag
    assert f'recording {LATE}' in stderr
    msgs, counts, types = rosbags_decode(out)
    meta = BagMetadata.load(out)
    # counts match metadata.yaml for every topic, and rosbags decoded every message
    assert counts == {t.name: t.message_count for t in meta.topics}
    assert {k: len(v) for k, v in msgs.items() if v} == {k: v for k, v in counts.items() if v}
    assert sum(counts.values()) == meta.message_count
    assert types[LATCHED] == 'trajectory_msgs/msg/JointTrajectory'
    # transient-local message published before the recorder started was caught
    assert [first_value(m) for m in msgs[LATCHED]] == [0.0]
    # late-joining reliable topic: every message, in order
    assert [first_value(m) for m in msgs[LATE]] == [float(i) for i in range(N_LATE)]
    # best-effort sensor topic: in order, no duplicates, (almost) nothing lost on localhost
    values = [first_value(m) for m in msgs[SENSOR]]
    assert values == sorted(set(values)) and len(values) >= 0.9 * N_SENSOR
    topic = meta.topic(SENSOR)
    assert topic.offered_qos_profiles[0]['reliability'] == 'best_effort'
    assert meta.topic(LATCHED).offered_qos_profiles[0]['durability'] == 'transient_local'
    # the user's custom data, plus the recorder's loss report (nothing lost here)
    assert meta.custom_data == {'profile': 'paper', 'seed': '11', 'recorder_lost_messages': '0',
                                'recorder_lost_by_topic': '{}'}
    r = BagReader(out)
    assert not r.report.damaged
    assert r.run_metadata['git_revision'] and r.run_metadata['profile'] == 'paper'
    files = dict(r.mcap_metadata)['dfls_parameter_files']
    assert [Path(k).name for k in files] == ['ampc_controller.yaml']
    assert 'horizon: 10' in next(iter(files.values()))
    # publish_time is the sender's (middleware) timestamp: never after the receive time
    for m in r.messages(topics=[LATE]):
        assert 0 < m.publish_time_ns <= m.log_time_ns


@pytest.mark.realtime  # the player paces on the wall clock (the span ratio below)
def test_record_play_record_gives_identical_payloads(live_bag, ros_env, tmp_path):
    src, _ = live_bag
    out = tmp_path / 'replayed'
    played = [LATCHED, SENSOR, LATE]
    rec = start_recorder(ros_env, out, regex='^/(bagtest|clock)',
                         exclude_regex='^/bagtest/cmd$')
    procs = [rec]
    try:
        wait_output(rec, 'recording to')
        player = start_player(ros_env, src, '--topics', *played, '--rate', '2', '--clock', '50',
                              '--remap', f'{LATE}:=/bagtest/cmd_replayed',
                              '--wait-for-subscribers', '30')
        procs.append(player)
        assert wait_exit(player, 60) == 0, output(player)
        assert stop_process(rec, timeout=15) == 0, output(rec)
    finally:
        _stop_all(procs)
    a, b = BagReader(src), BagReader(out)
    assert '/bagtest/cmd' not in b.topics and '/bagtest/cmd_replayed' in b.topics

    def payloads(reader, topic):
        return [m.msg for m in reader.read_messages(topics=[topic])]

    assert payloads(b, LATCHED) == payloads(a, LATCHED)
    assert payloads(b, '/bagtest/cmd_replayed') == payloads(a, LATE)
    sent, got = payloads(a, SENSOR), payloads(b, SENSOR)   # best effort: allow a rare drop
    assert len(got) >= 0.9 * len(sent) and all(m in sent for m in got)
    if len(got) == len(sent):
        assert got == sent
    # original timing at --rate 2: half the recorded span (loose bound: busy machine)
    span_a = [m.log_time_ns for m in a.messages(topics=[LATE])]
    span_b = [m.log_time_ns for m in b.messages(topics=['/bagtest/cmd_replayed'])]
    ratio = (span_b[-1] - span_b[0]) / (span_a[-1] - span_a[0])
    assert 0.35 < ratio < 0.75, ratio
    # --clock published bag time
    clock = [m.msg.clock for m in b.read_messages(topics=['/clock'])]
    assert clock, 'no /clock recorded'
    ns = [c.sec * 1_000_000_000 + c.nanosec for c in clock]
    assert ns == sorted(ns) and a.start_time_ns <= ns[0] <= a.end_time_ns
    _, counts, _ = rosbags_decode(out)
    assert counts == {t.name: t.message_count for t in BagMetadata.load(out).topics}


@pytest.mark.realtime
def test_sigkill_loses_at_most_the_chunk_bound(ros_env, tmp_path):
    out = tmp_path / 'killed'
    rec = start_recorder(ros_env, out, regex='^/bagtest/')
    pub = start_publisher(ros_env, '/bagtest/fast', rate=500, count=100_000)
    try:
        wait_output(pub, 'STARTED')

        def recorded() -> int:
            try:
                return BagReader(out).topics.get('/bagtest/fast').message_count >= 500
            except (BagError, AttributeError):
                return 0

        wait_for(recorded, 30, interval=0.1, message='500 messages on disk')
        os.killpg(rec.pid, signal.SIGKILL)
        t_kill = time.time_ns()
        rec.wait(timeout=10)
    finally:
        _stop_all([pub, rec])
    r = BagReader(out)
    assert r.report.damaged and 'metadata.yaml missing' in r.report.describe()
    msgs = list(r.read_messages(topics=['/bagtest/fast']))
    values = [m.msg.data for m in msgs]
    assert values == [float(i) for i in range(len(values))]   # a clean prefix, no gap
    lost_s = (t_kill - msgs[-1].log_time_ns) / 1e9
    assert lost_s < 1.0, f'lost {lost_s:.3f} s of data:\n{r.report.describe()}'
    # the recovered part can be rewritten as a complete bag that rosbags opens
    meta = recover_bag(out, tmp_path / 'recovered')
    decoded, counts, _ = rosbags_decode(tmp_path / 'recovered')
    assert counts['/bagtest/fast'] == len(values) == meta.topic('/bagtest/fast').message_count
    assert [first_value(m) for m in decoded['/bagtest/fast']] == values


def test_player_on_damaged_bags(ros_env, tmp_path):
    bag = tmp_path / 'tocut'
    with BagWriter(bag) as w:
        w.add_topic('/bagtest/a', 'std_msgs/msg/Float64', [qos_dict()])
        t0 = time.time_ns()
        for i in range(200):
            w.write_message('/bagtest/a', make_message('std_msgs/msg/Float64', i, 0),
                            t0 + i * 5_000_000)
    intact = tmp_path / 'intact'
    shutil.copytree(bag, intact)
    window = start_player(ros_env, intact, '--start-offset', '0.25', '--playback-duration',
                          '0.25', '--rate', '4')
    f = bag / 'tocut_0.mcap'
    last_chunk = BagReader(bag)._files[0].chunks[-1]
    f.write_bytes(f.read_bytes()[:last_chunk.offset + 100])   # cut inside the last chunk
    recovered = BagReader(bag).message_count
    assert 0 < recovered < 200
    player = start_player(ros_env, bag, '--rate', '4')
    garbage = tmp_path / 'garbage.mcap'
    garbage.write_bytes(b'\x00' * 100)
    bad = start_player(ros_env, garbage)
    try:
        assert wait_exit(player, 60) == 0, output(player)
        assert wait_exit(bad, 60) == 1, output(bad)
        assert wait_exit(window, 60) == 0, output(window)
    finally:
        _stop_all([player, bad, window])
    # messages 50..100 (5 ms apart) lie in [start + 0.25 s, start + 0.5 s]
    assert 'played 51 messages' in output(window)[1]
    _out, err = output(player)
    assert 'damaged' in err and 'truncated' in err and f'recovered {recovered} messages' in err
    assert f'played {recovered} messages' in err
    _out, err = output(bad)
    assert 'bag_player: error:' in err and 'not an MCAP file' in err


@pytest.mark.realtime  # the /clock lag bound below is wall-clock timing
def test_use_sim_time_logs_on_the_clock_topic(ros_env, tmp_path):
    out = tmp_path / 'sim'
    rec = start_recorder(ros_env, out, regex='^/clock$', use_sim_time='true')
    clock = start_publisher(ros_env, '/clock', 'rosgraph_msgs/msg/Clock', 'reliable', rate=100,
                            count=300, wait_subs=2)   # the recorder's take loop + TimeSource
    try:
        wait_output(clock, 'ACKED', 60)
        assert stop_process(rec, timeout=15) == 0, output(rec)
    finally:
        _stop_all([clock, rec])
    r = BagReader(out)
    assert r.run_metadata['use_sim_time'] == 'true'
    msgs = list(r.read_messages(topics=['/clock']))
    assert len(msgs) == 300
    sim = [m for m in msgs if SIM_T0_S * 10**9 <= m.log_time_ns <= (SIM_T0_S + 4) * 10**9]
    assert len(sim) >= 0.9 * len(msgs)            # log time is the /clock time ...
    assert all(m.log_time_ns < 10**17 for m in msgs)   # ... never the wall clock (~1.7e18)
    # receive time on the sim clock lags the stamp it carries by at most a few ticks
    lags = [m.log_time_ns - (m.msg.clock.sec * 10**9 + m.msg.clock.nanosec) for m in sim]
    assert max(abs(x) for x in lags) <= 200_000_000


def test_resubscribes_when_an_incompatible_publisher_joins(ros_env, tmp_path):
    """A latched (reliable, transient-local) publisher first, then a best-effort one on the same
    topic: the recorder must switch to a best-effort, volatile subscription to hear both."""
    out = tmp_path / 'mixed'
    topic = '/bagtest/mixed'
    first = start_publisher(ros_env, topic, 'std_msgs/msg/Float64', 'latched', count=1,
                            wait_subs=0, linger=60)
    procs = [first]
    try:
        wait_output(first, 'PUBLISHED 1')
        rec = start_recorder(ros_env, out, regex='^/bagtest/')
        procs.append(rec)
        wait_output(rec, f'recording {topic}')
        second = start_publisher(ros_env, topic, 'std_msgs/msg/Float64', 'sensor', rate=50,
                                 count=50)
        procs.append(second)
        wait_output(second, 'ACKED', 60)
        wait_output(rec, 'resubscribing')
        assert stop_process(rec, timeout=15) == 0, output(rec)
    finally:
        _stop_all(procs)
    r = BagReader(out)
    n = r.topics[topic].message_count
    assert 1 + 45 <= n <= 51, n
