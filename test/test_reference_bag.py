"""The committed reference bag (bags/reference/): independent readers, analysis and playback."""

from __future__ import annotations

import json
import math
import sys
from collections import Counter
from pathlib import Path

import pytest
from graph_helpers import Probe
from proc_utils import output, start_process, stop_process, wait_for

from dfls_ros.analysis.report import analyze
from dfls_ros.bag.metadata import BagMetadata
from dfls_ros.interface import load_interface
from dfls_ros.paths import repo_root

BAG = repo_root() / "bags" / "reference" / "takeoff_preparation_ampc"


def test_rosbags_decodes_the_reference_bag_and_counts_match_metadata() -> None:
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    counts: Counter[str] = Counter()
    with AnyReader([BAG], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        for con, _, raw in reader.messages():
            reader.deserialize(raw, con.msgtype)
            counts[con.topic] += 1
    want = _counts(BAG)
    assert dict(counts) == {k: v for k, v in want.items() if v}
    assert set(load_interface().topics) <= set(counts)
    assert BagMetadata.load(BAG).message_count == sum(counts.values())


def test_analysis_of_the_reference_bag() -> None:
    a = analyze(BAG)
    m = a.metrics
    summary = json.loads((BAG.parent / (BAG.name + ".summary.json")).read_text())
    assert not m["diverged"] and m["fallbacks"] == 0
    assert m["n_samples"] > 400
    # the bag holds measured thrust: its RMSE is the run's true-output RMSE combined with the
    # force meter's noise (sigma 3.678 N = 0.375 kgf), sqrt(true^2 + sigma^2)
    sigma_kgf = 3.678 / 9.80665
    assert m["thrust_rmse_kgf"] == pytest.approx(
        math.hypot(summary["thrust_rmse_kgf"], sigma_kgf), rel=0.2)
    assert abs(m["afr_rel_err_pct"]["max"]) < 10.0 and abs(m["thrust_rel_err_pct"]["min"]) < 15.0
    assert math.isfinite(m["step_ms"]["p50"])


def test_player_replays_the_reference_bag(ros_env, ros_domain) -> None:
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    bi = load_interface()
    topics = ["/dfls/engine/shaft", "/dfls/fan/thrust", "/dfls/cmd/actuators"]
    probe = Probe(ros_domain)
    player = None
    try:
        for t in topics:
            probe.subscribe(t, bi.msg_type(t),
                            QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE))
        player = start_process([sys.executable, "-m", "dfls_ros.bag.player", str(BAG),
                                "--rate", "5", "--topics", *topics, "--wait-for-subscribers",
                                "60"], env=ros_env)
        assert player.wait(timeout=120) == 0, output(player)
        info = {t: n for t, n in _counts(BAG).items() if t in topics}
        wait_for(lambda: all(len(probe.get(t)) >= info[t] for t in topics), 20.0, 0.05,
                 lambda: str({t: len(probe.get(t)) for t in topics}))
    finally:
        probe.close()
        if player is not None:
            stop_process(player)


def _counts(bag: Path) -> dict[str, int]:
    import yaml

    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    return {t["topic_metadata"]["name"]: t["message_count"]
            for t in info["topics_with_message_count"]}
