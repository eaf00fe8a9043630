"""dfls-bench's scheduling: SCHED_RR for the control path where permitted, a clear fallback."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from dfls_ros.launch import Child, LaunchError, _make_realtime


def _child(name: str, tmp_path: Path) -> Child:
    proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    return Child(name, proc, tmp_path / f"{name}.log")


@pytest.mark.integration
def test_gone_process_falls_back_to_default_or_fails_when_required(tmp_path, capsys):
    ok, gone = _child("engine_sim", tmp_path), _child("ampc_controller", tmp_path)
    gone.proc.kill()
    gone.proc.wait(timeout=10)
    try:
        assert _make_realtime([ok, gone], required=False) == "default"
        assert "default scheduling" in capsys.readouterr().err
        # the process that had been switched is back on default scheduling
        assert os.sched_getscheduler(ok.proc.pid) == os.SCHED_OTHER
        with pytest.raises(LaunchError, match="ampc_controller"):
            _make_realtime([gone], required=True)
    finally:
        ok.proc.kill()
        ok.proc.wait(timeout=10)


@pytest.mark.skipif(os.geteuid() != 0, reason="SCHED_RR needs root or CAP_SYS_NICE")
@pytest.mark.integration
def test_control_path_gets_sched_rr_and_the_recorder_does_not(tmp_path):
    ctl, rec = _child("ampc_controller", tmp_path), _child("mcap_recorder", tmp_path)
    try:
        assert _make_realtime([ctl, rec], required=True) == "SCHED_RR"
        assert os.sched_getscheduler(ctl.proc.pid) == os.SCHED_RR
        assert os.sched_getscheduler(rec.proc.pid) == os.SCHED_OTHER
    finally:
        for c in (ctl, rec):
            c.proc.kill()
            c.proc.wait(timeout=10)
