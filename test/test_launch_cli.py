"""dfls-bench's front end without a graph: plant parameters by scenario name, and stopping
its children (SIGINT to a whole stop rank at once, escalation to SIGKILL, bounded)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from dfls_ros.launch import Child, main, stop_children

#: a child that records when SIGINT reached it, then takes 0.3 s to shut down
SLOW_EXIT = """
import signal, sys, time
def on_int(*_):
    with open(sys.argv[1], "a") as f:
        f.write(f"int {time.monotonic_ns()}\\n")
    time.sleep(0.3)
    with open(sys.argv[1], "a") as f:
        f.write(f"exit {time.monotonic_ns()}\\n")
    sys.exit(0)
signal.signal(signal.SIGINT, on_int)
print("ready", flush=True)
while True:
    time.sleep(1)
"""
#: a child that ignores SIGINT and SIGTERM (only SIGKILL stops it)
STUBBORN = """
import signal, time
signal.signal(signal.SIGINT, signal.SIG_IGN)
signal.signal(signal.SIGTERM, signal.SIG_IGN)
print("ready", flush=True)
while True:
    time.sleep(1)
"""


def _child(name: str, code: str, tmp_path: Path, *args: str) -> Child:
    proc = subprocess.Popen([sys.executable, "-c", code, *args], stdout=subprocess.PIPE,
                            text=True, start_new_session=True)
    assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
    return Child(name, proc, tmp_path / f"{name}.log")


def test_unknown_plant_params_name_is_a_clear_error_before_anything_starts(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["--no-progress", "--sim-time", "--plant-params", "no_such_scenario",
                 "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "no_such_scenario" in err and "thin_air" in err  # the library is listed
    assert not out.exists()


@pytest.mark.integration
def test_a_stop_rank_gets_sigint_at_once(tmp_path):
    """Every child of a rank has SIGINT before the first one finishes its shutdown (stopping
    them one after another cost each one's shutdown time in turn)."""
    logs = [tmp_path / f"c{i}.txt" for i in range(3)]
    kids = [_child(f"c{i}", SLOW_EXIT, tmp_path, str(log)) for i, log in enumerate(logs)]
    try:
        assert stop_children(kids, timeout=10.0) == [0, 0, 0]
    finally:
        for k in kids:
            k.proc.kill()
            k.proc.wait(timeout=10)
    events = [line.split() for log in logs for line in log.read_text().splitlines()]
    ints = [int(t) for what, t in events if what == "int"]
    exits = [int(t) for what, t in events if what == "exit"]
    assert len(ints) == 3 and len(exits) == 3
    assert max(ints) < min(exits), events


@pytest.mark.integration
def test_stop_escalates_to_sigkill_and_stops_the_others(tmp_path):
    stubborn = _child("stubborn", STUBBORN, tmp_path)
    polite = _child("polite", SLOW_EXIT, tmp_path, str(tmp_path / "p.txt"))
    try:
        codes = stop_children([stubborn, polite], timeout=1.0)
    finally:
        for k in (stubborn, polite):
            k.proc.kill()
            k.proc.wait(timeout=10)
    assert codes == [-9, 0], codes
