"""BagWriter / BagReader unit tests (no ROS graph): format, independent readers, splitting,
recovery of truncated / corrupt / unfinished files and the SIGKILL loss bound."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import pytest
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bag_helpers import rosbags_decode  # noqa: E402
from bag_pub import first_value, make_message  # noqa: E402

from dfls_ros.bag import BagError, BagReader, BagWriter  # noqa: E402
from dfls_ros.bag.metadata import BagMetadata, qos_dict  # noqa: E402
from dfls_ros.bag.reader import get_message_class  # noqa: E402

T0 = 1_700_000_000_000_000_000
MS = 1_000_000
SENSOR = qos_dict(reliability='best_effort', depth=5)
LATCHED = qos_dict(durability='transient_local', depth=1)
BENCH = {  # topic -> (type, qos)
    '/dfls/engine/shaft': ('sensor_msgs/msg/JointState', SENSOR),
    '/dfls/engine/lambda': ('std_msgs/msg/Float64', SENSOR),
    '/dfls/engine/manifold_pressure': ('sensor_msgs/msg/FluidPressure', SENSOR),
    '/dfls/fan/thrust': ('geometry_msgs/msg/WrenchStamped', SENSOR),
    '/dfls/cmd/actuators': ('std_msgs/msg/Float64MultiArray', qos_dict(depth=1)),
    '/dfls/reference': ('trajectory_msgs/msg/JointTrajectory', LATCHED),
}


def write_bench_bag(path: Path, seconds: float = 2.0, hz: float = 50.0, **kw) -> BagWriter:
    """A bag with every bench topic at ``hz``, message i carrying i; returns the closed writer."""
    w = BagWriter(path, custom_data={'profile': 'paper', 'seed': '7'},
                  run_metadata={'controller': 'ampc'}, **kw)
    for name, (t, q) in BENCH.items():
        w.add_topic(name, t, [q])
    n = int(seconds * hz)
    for i in range(n):
        for j, (name, (t, _q)) in enumerate(BENCH.items()):
            ts = T0 + int(i * 1e9 / hz) + j
            w.write_message(name, make_message(t, i, ts), ts)
    w.close()
    return w


@pytest.fixture(scope='module')
def bench_bag(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp('io') / 'bench'
    write_bench_bag(path)
    return path


def test_layout_and_metadata_yaml(bench_bag: Path):
    assert sorted(p.name for p in bench_bag.iterdir()) == ['bench_0.mcap', 'metadata.yaml']
    doc = yaml.safe_load((bench_bag / 'metadata.yaml').read_text())
    info = doc['rosbag2_bagfile_information']
    assert list(info) == ['version', 'storage_identifier', 'duration', 'starting_time',
                          'message_count', 'topics_with_message_count', 'compression_format',
                          'compression_mode', 'relative_file_paths', 'files', 'custom_data',
                          'ros_distro']
    assert info['version'] == 9 and info['storage_identifier'] == 'mcap'
    assert info['message_count'] == 100 * len(BENCH)
    assert info['starting_time']['nanoseconds_since_epoch'] == T0
    assert info['custom_data'] == {'profile': 'paper', 'seed': '7'}
    assert info['ros_distro'] == 'jazzy'
    topic = info['topics_with_message_count'][0]
    assert topic['message_count'] == 100
    tm = topic['topic_metadata']
    assert tm['serialization_format'] == 'cdr'
    assert tm['type_description_hash'].startswith('RIHS01_')
    assert tm['offered_qos_profiles'][0]['reliability'] == 'best_effort'
    assert info['files'][0]['message_count'] == info['message_count']


def test_mcap_records_with_the_mcap_package(bench_bag: Path):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    with open(bench_bag / 'bench_0.mcap', 'rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == 'ros2'
        summary = reader.get_summary()
        assert {s.encoding for s in summary.schemas.values()} == {'ros2msg'}
        assert {c.message_encoding for c in summary.channels.values()} == {'cdr'}
        assert all(set(c.metadata) == {'offered_qos_profiles', 'topic_type_hash'}
                   for c in summary.channels.values())
        ref = next(c for c in summary.channels.values() if c.topic == '/dfls/reference')
        assert yaml.safe_load(ref.metadata['offered_qos_profiles'])[0]['durability'] == \
            'transient_local'
        assert {ci.compression for ci in summary.chunk_indexes} == {'zstd'}
        assert summary.statistics.message_count == 600
        names = [m.name for m in reader.iter_metadata()]
        assert 'rosbag2' in names and 'dfls_run' in names
        run = next(m for m in reader.iter_metadata() if m.name == 'dfls_run').metadata
        assert run == {'controller': 'ampc', 'profile': 'paper', 'seed': '7'}
        n = sum(1 for _ in reader.iter_decoded_messages())
    assert n == 600


def test_rosbags_decodes_every_message_and_counts_match(bench_bag: Path):
    msgs, counts, types = rosbags_decode(bench_bag)
    meta = BagMetadata.load(bench_bag)
    assert counts == {t.name: t.message_count for t in meta.topics}
    for name, (t, _q) in BENCH.items():
        assert types[name] == t
        assert [first_value(m) for m in msgs[name]] == [float(i) for i in range(100)]


def test_reader_order_types_and_deserialise(bench_bag: Path):
    r = BagReader(bench_bag)
    assert not r.report.damaged
    assert {k: v.type for k, v in r.topics.items()} == {k: v[0] for k, v in BENCH.items()}
    assert r.message_count == 600 and r.start_time_ns == T0
    times = [m.log_time_ns for m in r]
    assert times == sorted(times) and len(times) == 600
    topic, type_, log, pub, data = next(iter(r))
    assert (topic, type_, log, pub) == ('/dfls/engine/shaft', 'sensor_msgs/msg/JointState', T0,
                                        T0)
    assert isinstance(data, bytes)
    decoded = [m.msg for m in r.read_messages(topics=['/dfls/fan/thrust'])]
    assert [m.wrench.force.z for m in decoded] == [float(i) for i in range(100)]
    assert r.run_metadata['controller'] == 'ampc'
    assert r.custom_data == {'profile': 'paper', 'seed': '7'}
    window = list(r.messages(start_ns=T0 + 1_000 * MS, end_ns=T0 + 1_100 * MS - 1))
    assert len(window) == 5 * len(BENCH)
    single = BagReader(bench_bag / 'bench_0.mcap')
    assert single.message_count == 600 and not single.report.damaged


def test_out_of_order_writes_come_back_in_log_time_order(tmp_path: Path):
    w = BagWriter(tmp_path / 'ooo', chunk_size=200)
    w.add_topic('/x', 'std_msgs/msg/Float64')
    Float64 = get_message_class('std_msgs/msg/Float64')
    stamps = [5, 1, 4, 2, 3, 9, 0, 8, 7, 6]
    for s in stamps:
        w.write_message('/x', Float64(data=float(s)), T0 + s * MS)
    w.close()
    r = BagReader(tmp_path / 'ooo')
    assert [m.msg.data for m in r.read_messages()] == [float(i) for i in range(10)]


def test_split_by_duration_and_size(tmp_path: Path):
    w = write_bench_bag(tmp_path / 'dur', seconds=3.0, hz=20.0, max_bag_duration=1.0)
    meta = BagMetadata.load(tmp_path / 'dur')
    assert meta.relative_file_paths == ['dur_0.mcap', 'dur_1.mcap', 'dur_2.mcap']
    assert sum(f.message_count for f in meta.files) == meta.message_count == 60 * len(BENCH)
    assert all(f.duration_ns < 1e9 for f in meta.files)
    assert w.file_paths[-1].name == 'dur_2.mcap'
    write_bench_bag(tmp_path / 'size', seconds=4.0, hz=50.0, max_bag_size=8_000,
                    chunk_size=4_000)
    meta = BagMetadata.load(tmp_path / 'size')
    assert len(meta.files) >= 3
    r = BagReader(tmp_path / 'size')
    assert r.message_count == meta.message_count == 200 * len(BENCH)
    values = [first_value(m.msg) for m in r.read_messages(topics=['/dfls/engine/lambda'])]
    assert values == [float(i) for i in range(200)]
    msgs, counts, _ = rosbags_decode(tmp_path / 'size')
    assert sum(len(v) for v in msgs.values()) == meta.message_count


def test_truncated_files_recover_a_clean_prefix(tmp_path: Path, bench_bag: Path):
    data = (bench_bag / 'bench_0.mcap').read_bytes()
    chunks = BagReader(bench_bag)._files[0].chunks
    data_end = chunks[-1].offset + chunks[-1].length
    last = -1
    for frac in (0.3, 0.5, 0.7, 0.9, 0.99):
        p = tmp_path / f'cut_{int(frac * 100)}.mcap'
        p.write_bytes(data[:int(data_end * frac)])
        r = BagReader(p)
        assert r.report.damaged and not r.report.files[0].intact
        text = r.report.describe()
        assert 'DAMAGED' in text and 'truncated' in text and 'recovered' in text
        msgs = list(r)
        assert len(msgs) == r.message_count >= max(last, 1)
        last = len(msgs)
        # what is recovered is exactly the first messages, in order
        values = [first_value(m.msg) for m in r.read_messages(topics=['/dfls/engine/lambda'])]
        assert values == [float(i) for i in range(len(values))]
    # cut inside the summary: every message is still there, the report says why it scanned
    p = tmp_path / 'cut_summary.mcap'
    p.write_bytes(data[:len(data) - 40])
    r = BagReader(p)
    assert r.message_count == 600 and not r.report.damaged
    assert 'index rebuilt by scanning' in r.report.describe()
    with pytest.raises(BagError, match='nothing is readable'):
        p = tmp_path / 'tiny.mcap'
        p.write_bytes(data[:200])
        BagReader(p)


def test_corrupt_chunk_is_skipped_and_reported(tmp_path: Path, bench_bag: Path):
    bag = tmp_path / 'corrupt'
    shutil.copytree(bench_bag, bag)
    f = bag / 'bench_0.mcap'
    data = bytearray(f.read_bytes())
    r0 = BagReader(bag)
    chunk = r0._files[0].chunks[1]
    mid = chunk.offset + chunk.length // 2
    data[mid:mid + 16] = b'\xa5' * 16
    f.write_bytes(bytes(data))
    r = BagReader(bag)
    n = sum(1 for _ in r)
    assert 0 < n < 600
    assert r.report.damaged and 'skipped chunk' in r.report.describe()
    assert 'CRC mismatch' in r.report.describe() or 'decompression' in r.report.describe()


def test_metadata_yaml_that_is_not_utf8_falls_back_to_the_mcap_files(tmp_path: Path,
                                                                     bench_bag: Path):
    """Found by a mutation fuzz of a recorded bag: one non-UTF-8 byte in metadata.yaml raised
    UnicodeDecodeError out of BagReader; it is an unusable metadata file like any other."""
    bag = tmp_path / 'bad_utf8'
    shutil.copytree(bench_bag, bag)
    with open(bag / 'metadata.yaml', 'ab') as f:
        f.write(b'\xe4\xff')
    r = BagReader(bag)
    assert 'not UTF-8' in r.report.describe() and r.report.damaged
    assert r.message_count == BagReader(bench_bag).message_count


def test_garbage_missing_and_empty(tmp_path: Path):
    (tmp_path / 'g.mcap').write_bytes(b'not an mcap file at all')
    with pytest.raises(BagError, match='not an MCAP file'):
        BagReader(tmp_path / 'g.mcap')
    with pytest.raises(BagError, match='does not exist'):
        BagReader(tmp_path / 'nope')
    (tmp_path / 'emptydir').mkdir()
    with pytest.raises(BagError, match='no .mcap'):
        BagReader(tmp_path / 'emptydir')
    w = BagWriter(tmp_path / 'empty')
    w.add_topic('/x', 'std_msgs/msg/Float64')
    w.close()
    r = BagReader(tmp_path / 'empty')
    assert r.message_count == 0 and not r.report.damaged and list(r) == []
    with pytest.raises(BagError, match='not empty'):
        BagWriter(tmp_path / 'empty')
    with pytest.raises(BagError, match='not declared'):
        BagWriter(tmp_path / 'other').write('/x', b'', T0)


def test_unfinished_writer_loses_at_most_one_chunk_interval(tmp_path: Path):
    """A writer that is never closed (as after SIGKILL): what reached the file is readable,
    and the unreadable tail is at most ``chunk_interval`` of log time."""
    bag = tmp_path / 'killed'
    w = BagWriter(bag, chunk_interval=0.5)
    w.add_topic('/fast', 'std_msgs/msg/Float64')
    Float64 = get_message_class('std_msgs/msg/Float64')
    n = 3000   # 3 s at 1 kHz
    for i in range(n):
        w.write_message('/fast', Float64(data=float(i)), T0 + i * MS)
    snapshot = tmp_path / 'snapshot'
    shutil.copytree(bag, snapshot)   # the bytes the OS holds now; the writer stays open
    r = BagReader(snapshot)
    assert 'metadata.yaml missing' in r.report.describe()
    values = [m.msg.data for m in r.read_messages()]
    assert values == [float(i) for i in range(len(values))]
    lost_s = (n - len(values)) * 1e-3
    assert lost_s <= 0.5 + 1e-9, r.report.describe()
    w.close()
    assert BagReader(bag).message_count == n


def test_metadata_roundtrip_and_old_qos_string():
    meta = BagMetadata.from_yaml(BagMetadata(message_count=3).to_yaml())
    assert meta.message_count == 3 and meta.version == 9
    old = """rosbag2_bagfile_information:
  version: 5
  storage_identifier: sqlite3
  duration: {nanoseconds: 10}
  starting_time: {nanoseconds_since_epoch: 1}
  message_count: 1
  topics_with_message_count:
    - topic_metadata:
        name: /a
        type: std_msgs/msg/Float64
        serialization_format: cdr
        offered_qos_profiles: "- history: 3\\n  depth: 0\\n  reliability: 2\\n  durability: 1\\n"
      message_count: 1
  relative_file_paths: [a.db3]
"""
    meta = BagMetadata.from_yaml(old)
    q = meta.topics[0].offered_qos_profiles[0]
    assert (q['reliability'], q['durability'], q['history']) == \
        ('best_effort', 'transient_local', 'unknown')
