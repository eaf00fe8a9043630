"""Open-loop replay (issue 5): a recorded run's sensor and reference topics, played back onto
the graph with its clock, drive a fresh ampc_controller to the very same commands."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from graph_helpers import Probe
from proc_utils import output, start_process, stop_process, wait_for

from dfls_ros.bag import BagReader
from dfls_ros.paths import config_dir

# realtime: the player paces the bag on the wall clock; a controller the host delays misses
# a period (the recording before it is in sim time)
pytestmark = [pytest.mark.timeout(300), pytest.mark.integration, pytest.mark.slow,
              pytest.mark.realtime]

PLAYED = ["/dfls/engine/shaft", "/dfls/engine/lambda", "/dfls/fan/thrust",
          "/dfls/engine/actuators", "/dfls/reference"]


def test_open_loop_replay_reproduces_the_recorded_commands(ros_env, ros_domain, tmp_path):
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Float64MultiArray

    run = tmp_path / "run"
    rec = subprocess.run([sys.executable, "-m", "dfls_ros.launch", "--no-progress", "--no-figures",
                          "--sim-time", "--speed", "3", "--compose", "--duration", "6",
                          "--out", str(run)], env=ros_env, capture_output=True, text=True,
                         timeout=240)
    assert rec.returncode == 0, rec.stdout + rec.stderr
    # --no-figures: the run's analysis is its report alone
    assert (run / "analysis" / "report.md").is_file()
    assert not list((run / "analysis").glob("*.png"))
    recorded = np.array([list(m.msg.data) for m in BagReader(run / "bag").read_messages(
        topics=["/dfls/cmd/actuators"])])
    assert len(recorded) >= 60
    # a fresh controller with the run's parameters (sim time, lockstep, initial input)
    ctl = start_process([sys.executable, "-m", "dfls_ros.nodes.ampc_controller", "--ros-args",
                         "--params-file", str(config_dir() / "ampc_controller.yaml"),
                         "--params-file", str(run / "params" / "ampc_controller.yaml")],
                        env=ros_env)
    probe = Probe(ros_domain)
    player = None
    try:
        probe.subscribe("/dfls/cmd/actuators", Float64MultiArray,
                        QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE))
        player = start_process([sys.executable, "-m", "dfls_ros.bag.player", str(run / "bag"),
                                "--topics", *PLAYED, "--clock", "--wait-for-subscribers", "60"],
                               env=ros_env)
        assert player.wait(timeout=120) == 0, output(player)
        wait_for(lambda: len(probe.get("/dfls/cmd/actuators")) >= len(recorded), 30.0, 0.05,
                 lambda: f"{len(probe.get('/dfls/cmd/actuators'))} of {len(recorded)} "
                         f"commands; controller:\n{output(ctl)}")
    finally:
        probe.close()
        stop_process(ctl)
        if player is not None:
            stop_process(player)
    replayed = np.array([list(m.data) for _, m in probe.get("/dfls/cmd/actuators")])
    assert replayed.shape == recorded.shape
    assert np.array_equal(replayed, recorded)
