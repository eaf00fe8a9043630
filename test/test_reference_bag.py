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
from dfls_ros.metrics import dumps_strict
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


def _close(got, want, path=""):
    """Same keys and values; floats to 1e-9 relative (strict JSON: null for NaN)."""
    if isinstance(want, dict):
        assert isinstance(got, dict) and set(got) == set(want), (path, got, want)
        for k in want:
            _close(got[k], want[k], f"{path}.{k}")
    elif isinstance(want, float):
        assert got == pytest.approx(want, rel=1e-9, abs=1e-12), path
    else:
        assert got == want, path


def test_analysis_of_the_reference_bag_is_its_summary() -> None:
    """The committed bag is deterministic: dfls-analyze gives the run's summary.json (same
    keys, same values to 1e-9), its truth block first; the measured block is pinned too."""
    def reject(name: str):
        raise ValueError(f"summary.json is not strict JSON: {name}")

    summary = json.loads((BAG.parent / (BAG.name + ".summary.json")).read_text(),
                         parse_constant=reject)
    m = json.loads(dumps_strict(analyze(BAG).metrics))
    measured = m.pop("measured")
    assert m["outputs"] == "true plant output" and m["mode"] == "sim_time"
    _close(m, {k: summary[k] for k in m})
    # what the summary has beyond the analysis: the run's own facts, none a bag holds
    assert set(summary) - set(m) <= {"scheduling", "wall_s", "run_dir", "bag", "analysis",
                                     "figures", "rejections", "analysis_error",
                                     "summary_source", "lockstep"}
    assert summary["summary_source"] == "bag" and summary["lockstep"]["repeatable"]
    assert not {"sensor_to_command_ms", "control_period_jitter_ms"} & set(summary)
    # the measured (force meter, lambda sensor) errors of the same run, pinned
    _close({k: measured[k] for k in ("thrust_rel_err_pct", "afr_rel_err_pct",
                                     "thrust_rmse_kgf", "afr_rmse", "n_samples")},
           {"thrust_rel_err_pct": {"min": -5.9779570979992345, "max": 5.943618165851466},
            "afr_rel_err_pct": {"min": -1.069579380733111, "max": 0.6749697485759709},
            "thrust_rmse_kgf": 0.39870002870547255, "afr_rmse": 0.0020648698954464574,
            "n_samples": 461})
    assert math.isfinite(measured["step_ms"]["p50"])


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
