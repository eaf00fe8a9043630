"""Graph runs that several test modules check, made once per pytest session (all workers).

``sim_time_pair``: the paper profile (take-off preparation, 25 s, seed 0) through the whole
graph in lockstep sim time at ``--max-speed``, recorded, twice: ``"a"`` with a process per node
and ``"composed"`` (``--compose``), under a CPU hog (the lockstep must not depend on load).
test_graph checks tracking and repeatability on it, test_sim_recording the bags (lossless,
identical), test_analysis the summary against its bag. One pair instead of three saves about
a minute of ``make test``.

Under ``pytest -n N`` each worker is its own process: the first worker that needs the pair makes
it under a file lock in the session's shared temporary directory, the others wait on the lock
and read the files. A failed run is written down there, so every test that needs it fails with
the same message instead of running the graph again.
"""

from __future__ import annotations

import fcntl
import json
import os
import subprocess
import sys
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from domain_lock import acquire_domain
from proc_utils import start_process, stop_process

PAIR_RUNS = {"a": [], "composed": ["--compose"]}
#: dfls-bench arguments of both runs (the defaults: paper profile, seed 0, recording on)
PAIR_ARGS = ["--sim-time", "--max-speed", "--no-progress"]


@dataclass(frozen=True)
class BenchRun:
    """One finished ``dfls-bench`` run: its directory, summary JSON, stdout and signals."""

    out: Path
    metrics: dict
    stdout: str

    @property
    def bag(self) -> Path:
        return self.out / "bag"

    def signals(self) -> dict[str, np.ndarray]:
        with np.load(self.out / "signals.npz") as z:
            return {k: z[k] for k in z.files}


@contextmanager
def cpu_hogs(n: int = 1):
    """``n`` busy-looping Python processes at default scheduling, stopped on exit."""
    code = "import os; os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))\nwhile 1: pass"
    hogs = [start_process([sys.executable, "-c", code]) for _ in range(n)]
    try:
        yield hogs
    finally:
        for h in hogs:
            stop_process(h, timeout=5)


def _shared_dir(tmp_path_factory: pytest.TempPathFactory, worker_id: str) -> Path:
    base = tmp_path_factory.getbasetemp()
    return base if worker_id == "master" else base.parent  # xdist: one basetemp per worker


@contextmanager
def _locked(path: Path):
    with open(path, "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)  # bounded: the holder's runs have their own timeouts
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def _make_pair(root: Path) -> None:
    lock = acquire_domain()
    env = dict(os.environ, ROS_DOMAIN_ID=str(lock.domain_id),
               ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", PYTHONUNBUFFERED="1")
    try:
        with cpu_hogs():
            for name, extra in PAIR_RUNS.items():
                out = root / name
                p = subprocess.run([sys.executable, "-m", "dfls_ros.launch", *PAIR_ARGS,
                                    "--out", str(out), "--json", str(root / f"{name}.json"),
                                    *extra], env=env, capture_output=True, text=True,
                                   timeout=300)
                (root / f"{name}.stdout").write_text(p.stdout)
                if p.returncode != 0:
                    raise RuntimeError(f"dfls-bench {' '.join(extra)} failed "
                                       f"({p.returncode}):\n{p.stdout[-3000:]}\n"
                                       f"{p.stderr[-3000:]}")
    finally:
        lock.release()


@pytest.fixture(scope="session")
def sim_time_pair(tmp_path_factory: pytest.TempPathFactory, worker_id: str
                  ) -> dict[str, BenchRun]:
    """The pair of sim-time runs of the module docstring, keyed ``"a"`` and ``"composed"``."""
    shared = _shared_dir(tmp_path_factory, worker_id)
    root = shared / "sim_time_pair"
    with _locked(shared / "sim_time_pair.lock"):
        if not (root / "done").exists() and not (root / "error.txt").exists():
            root.mkdir(exist_ok=True)
            try:
                _make_pair(root)
                (root / "done").touch()
            except Exception as exc:  # noqa: BLE001 - written down for every waiting test
                (root / "error.txt").write_text(f"{type(exc).__name__}: {exc}")
    if (root / "error.txt").exists():
        pytest.fail(f"the shared sim-time runs failed: {(root / 'error.txt').read_text()}",
                    pytrace=False)
    return {name: BenchRun(root / name, json.loads((root / f"{name}.json").read_text()),
                           (root / f"{name}.stdout").read_text()) for name in PAIR_RUNS}
