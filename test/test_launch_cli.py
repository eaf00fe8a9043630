"""dfls-bench's front end: plant parameters by scenario name, stopping its children (SIGINT to
a whole stop rank at once, escalation to SIGKILL, bounded), and a short sim-time run whose bag
analysis fails (the summary and the bag are kept)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from dfls_ros.launch import Child, main, stop_children

#: a child that, on SIGINT, writes ``<dir>/<name>.int`` and exits once all ``n`` children of
#: its rank have written theirs (exit code 0), or after 10 s without (exit code 3): only a
#: stop that signals the whole rank before waiting lets every child exit 0; no timing assumed
RANK_CHILD = """
import pathlib, signal, sys, time
d, name, n = pathlib.Path(sys.argv[1]), sys.argv[2], int(sys.argv[3])
def on_int(*_):
    (d / (name + ".int")).write_text("")
    deadline = time.monotonic() + 10.0
    while len(list(d.glob("*.int"))) < n:
        if time.monotonic() > deadline:
            sys.exit(3)
        time.sleep(0.01)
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


@pytest.mark.parametrize("duration", ["inf", "1e12", "0", "nan"])
def test_an_impossible_duration_is_a_clear_error_before_anything_starts(duration, tmp_path,
                                                                        capsys):
    """``--duration inf`` passed the old ``> 0`` check and the run would wait for ever."""
    out = tmp_path / "run"
    assert main(["--no-progress", "--sim-time", "--duration", duration, "--out", str(out)]) == 1
    assert "--duration must be positive and at most 86400 s" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.integration
def test_a_stop_rank_gets_sigint_at_once(tmp_path):
    """Every child of a rank gets SIGINT before the stop waits for any of them (stopping them
    one after another cost each one's shutdown time in turn)."""
    rank = tmp_path / "rank"
    rank.mkdir()
    kids = [_child(f"c{i}", RANK_CHILD, tmp_path, str(rank), f"c{i}", "3") for i in range(3)]
    try:
        assert stop_children(kids, timeout=20.0) == [0, 0, 0]
    finally:
        for k in kids:
            k.proc.kill()
            k.proc.wait(timeout=10)
    assert sorted(p.name for p in rank.iterdir()) == ["c0.int", "c1.int", "c2.int"]


@pytest.mark.integration
def test_stop_escalates_to_sigkill_and_stops_the_others(tmp_path):
    stubborn = _child("stubborn", STUBBORN, tmp_path)
    (tmp_path / "rank").mkdir()
    polite = _child("polite", RANK_CHILD, tmp_path, str(tmp_path / "rank"), "polite", "1")
    try:
        codes = stop_children([stubborn, polite], timeout=1.0)
    finally:
        for k in (stubborn, polite):
            k.proc.kill()
            k.proc.wait(timeout=10)
    assert codes == [-9, 0], codes


@pytest.mark.timeout(120)
def test_a_failed_bag_analysis_keeps_the_bag_and_a_summary(ros_domain, tmp_path, monkeypatch,
                                                           capsys) -> None:
    """In sim time with a bag the summary is the bag's analysis (the monitor reads no
    signals); if that analysis fails, dfls-bench says so and exits 1, but keeps the bag and a
    summary.json naming the error (the analysis itself is the only thing replaced here)."""
    import json

    import dfls_ros.launch as launch

    monkeypatch.setattr(launch, "_analyse_bag", lambda run_dir, figures=True: (
        None, {"analysis_error": "OSError: disk full (injected)"}))
    out = tmp_path / "run"
    rc = main(["--sim-time", "--max-speed", "--compose", "--no-progress", "--no-figures",
               "--duration", "1.0", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 1 and "the bag's analysis failed (OSError: disk full (injected))" in err, err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["summary_source"] == "none"
    assert summary["analysis_error"] == "OSError: disk full (injected)"
    assert summary["lockstep"]["ticks"] >= 10 and summary["bag"] == str(out / "bag")
    assert any((out / "bag").glob("*.mcap"))
