"""dfls-bag: ``info`` (what ``ros2 bag info`` prints) and ``recover`` (an unfinished or damaged
bag -> a complete one that rosbags and the ``mcap`` library open, with a report of what was
lost); and dfls-bench when its recorder is SIGKILLed mid-run."""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import pytest
from proc_utils import output, start_process, stop_process, wait_for

from dfls_ros.bag.metadata import BagMetadata
from dfls_ros.bag.reader import BagError, BagReader
from dfls_ros.bag.tools import main as bag_main
from dfls_ros.bag.tools import recover
from dfls_ros.bag.writer import BagWriter
from dfls_ros.paths import repo_root

REFERENCE = repo_root() / "bags" / "reference" / "takeoff_preparation_ampc"


def rosbags_counts(bag: Path) -> Counter[str]:
    """Messages per topic as rosbags reads and deserialises them."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    counts: Counter[str] = Counter()
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        for con, _, raw in reader.messages():
            reader.deserialize(raw, con.msgtype)
            counts[con.topic] += 1
    return counts


def mcap_counts(bag: Path) -> Counter[str]:
    """Messages per topic as the ``mcap`` library decodes them; requires a summary."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    counts: Counter[str] = Counter()
    for f in sorted(bag.glob("*.mcap")):
        with open(f, "rb") as fh:
            r = make_reader(fh, decoder_factories=[DecoderFactory()])
            summary = r.get_summary()
            assert summary is not None and summary.statistics is not None, f"{f}: no summary"
            n = 0
            for _, channel, _, _ in r.iter_decoded_messages():
                counts[channel.topic] += 1
                n += 1
            assert n == summary.statistics.message_count
    return counts


def small_bag(path: Path, n: int = 400) -> Path:
    """A two-topic bag in many small chunks (a cut loses only its tail)."""
    from std_msgs.msg import Float64, String

    with BagWriter(path, chunk_size=2000, custom_data={"profile": "p"}) as w:
        for i in range(n):
            w.write_message("/a", Float64(data=float(i)), 1_000_000_000 + i * 10_000_000)
            if i % 4 == 0:
                w.write_message("/b", String(data=f"s{i}"), 1_000_000_000 + i * 10_000_000)
    return path


def test_info_prints_what_ros2_bag_info_prints(capsys):
    assert bag_main(["info", str(REFERENCE)]) == 0
    text = capsys.readouterr().out
    meta = BagMetadata.load(REFERENCE)
    labels = [line.split(":", 1)[0] + ":" for line in text.splitlines() if line[:1].strip()]
    assert labels == ["Files:", "Bag size:", "Storage id:", "ROS Distro:", "Duration:",
                      "Start:", "End:", "Messages:", "Topic information:", "Service:",
                      "Service information:"]
    assert re.search(r"^Files: +bag_0\.mcap$", text, re.M)
    assert re.search(r"^Storage id: +mcap$", text, re.M)
    assert re.search(r"^Duration: +25\.000000000s$", text, re.M)
    assert re.search(rf"^Messages: +{meta.message_count}$", text, re.M)
    assert re.search(r"^Start: +\w{3} [ \d]\d \d{4} \d\d:\d\d:\d\d\.\d{9} \(0\.000000000\)$",
                     text, re.M)
    topics = dict(re.findall(r"Topic: (\S+) \| Type: \S+ \| Count: (\d+) \| "
                             r"Serialization Format: cdr", text))
    assert {k: int(v) for k, v in topics.items()} == {t.name: t.message_count
                                                      for t in meta.topics}
    assert "DAMAGED" not in text


def test_recover_a_bag_without_metadata_in_place(tmp_path, capsys):
    bag = small_bag(tmp_path / "run")
    f = next(bag.glob("*.mcap"))
    f.write_bytes(f.read_bytes()[: int(f.stat().st_size * 0.7)])   # a killed recorder
    (bag / "metadata.yaml").unlink()
    assert bag_main(["info", str(bag)]) == 0
    assert "DAMAGED" in capsys.readouterr().out
    with BagReader(bag) as r:
        readable = Counter({t.name: t.message_count for t in r.topics.values()})
    assert 0 < readable["/a"] < 400
    assert bag_main(["recover", str(bag)]) == 0
    report = capsys.readouterr().out
    total = sum(readable.values())
    assert f"recovered {total} messages on 2 topics" in report and "lost:" in report
    assert "truncated" in report
    # in place: the repaired bag where the old one was, the damaged original kept beside it
    assert (tmp_path / "run.damaged").is_dir() and (bag / "metadata.yaml").is_file()
    assert [p.name for p in bag.iterdir() if p.suffix == ".mcap"] == ["run_0.mcap"]
    assert rosbags_counts(bag) == readable == mcap_counts(bag)
    assert BagMetadata.load(bag).custom_data == {"profile": "p"}
    with BagReader(bag) as r:   # what was readable, in order
        values = [m.msg.data for m in r.read_messages(["/a"])]
        assert not r.report.damaged
    assert values == [float(i) for i in range(len(values))]
    assert bag_main(["recover", str(bag)]) == 1   # intact now: nothing to do
    assert "intact" in capsys.readouterr().out


def test_recover_counts_what_was_lost_when_metadata_lists_it(tmp_path):
    bag = small_bag(tmp_path / "run")
    f = next(bag.glob("*.mcap"))
    f.write_bytes(f.read_bytes()[: int(f.stat().st_size * 0.5)])   # metadata.yaml kept
    res = recover(bag, tmp_path / "fixed")
    got = {t.name: t.message_count for t in res.meta.topics}
    assert res.lost == {"/a": 400 - got["/a"], "/b": 100 - got["/b"]}
    assert f"(total {500 - sum(got.values())} messages)" in res.describe()
    assert rosbags_counts(tmp_path / "fixed") == Counter(got) == mcap_counts(tmp_path / "fixed")
    with pytest.raises(BagError, match="exists"):
        recover(bag, tmp_path / "fixed")


def test_recover_errors(tmp_path, capsys):
    assert bag_main(["recover", str(tmp_path / "nope")]) == 2
    assert "does not exist" in capsys.readouterr().err
    garbage = tmp_path / "g"
    garbage.mkdir()
    (garbage / "g_0.mcap").write_bytes(b"not an mcap file" * 50)
    assert bag_main(["info", str(garbage)]) == 2
    assert "readable" in capsys.readouterr().err


def _children(pid: int) -> dict[int, str]:
    """Direct child processes of ``pid``: {pid: command line}."""
    out = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
            ppid = int(stat.rsplit(")", 1)[1].split()[1])
            if ppid == pid:
                out[int(d.name)] = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except (OSError, ValueError, IndexError):
            continue
    return out


def _alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


@pytest.mark.realtime
@pytest.mark.integration
@pytest.mark.slow
def test_sigkilled_recorder_stops_the_run_and_the_bag_is_recovered(ros_env, tmp_path):
    run_dir = tmp_path / "run"
    bag = run_dir / "bag"
    bench = start_process([sys.executable, "-m", "dfls_ros.launch", "--no-figures", "--sim-time",
                           "--speed", "1", "--duration", "60", "--no-progress", "--out",
                           str(run_dir)],
                          env=ros_env)
    kids: dict[int, str] = {}
    try:
        def recorded() -> bool:   # the run is under way and chunks are on disk
            try:
                with BagReader(bag) as r:
                    t = r.topics.get("/dfls/sim/truth")
                    return t is not None and t.message_count >= 40
            except BagError:
                return False

        wait_for(recorded, 120, 0.2, lambda: "\n".join(output(bench)))
        kids = _children(bench.pid)
        rec = [p for p, cmd in kids.items() if "dfls_ros.bag.recorder" in cmd]
        assert len(rec) == 1, kids
        os.kill(rec[0], signal.SIGKILL)
        t_kill = time.monotonic()
        rc = bench.wait(timeout=90)
        out, err = output(bench)
        assert rc == 1, out + err
        assert "mcap_recorder exited with code -9" in err
        assert f"dfls-bag recover {bag}" in err and "brought to idle" in err
        assert time.monotonic() - t_kill < 60
        # every node is stopped
        wait_for(lambda: not any(_alive(p) for p in kids), 10, 0.1,
                 lambda: str({p: c for p, c in kids.items() if _alive(p)}))
    finally:
        stop_process(bench)
        for p in kids:
            if _alive(p):
                os.killpg(p, signal.SIGKILL)
    with BagReader(bag) as r:
        assert r.report.damaged and "metadata.yaml missing" in r.report.describe()
        readable = Counter({t.name: t.message_count for t in r.topics.values()})
    tool = shutil.which("dfls-bag", path=str(Path(sys.executable).parent)) or ""
    argv = [tool] if tool else [sys.executable, "-m", "dfls_ros.bag.tools"]
    p = subprocess.run([*argv, "recover", str(bag)], capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 0, p.stdout + p.stderr
    assert "recovered" in p.stdout and "lost:" in p.stdout
    print(p.stdout)
    counts = rosbags_counts(bag)
    assert counts == mcap_counts(bag) == readable
    assert counts["/dfls/sim/truth"] >= 40 and (bag.parent / "bag.damaged").is_dir()
    # what the analysis sees of the recovered run: the stored profile, the run block
    from dfls_ros.analysis.report import analyze

    an = analyze(bag)
    assert an.signals.profile_note.startswith("the profile text stored in the bag")
    assert an.metrics["n_samples"] > 0
