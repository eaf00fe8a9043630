"""Every benchmark runs: ``benchmarks/*_bench.py --smoke`` prints one strict JSON document.

Convention (also in benchmarks/README.md): each ``benchmarks/*_bench.py`` accepts ``--smoke``
(tiny sizes, a few seconds, the same code paths), prints exactly one JSON document on stdout
(strict: no NaN/Infinity; a missing value is null), exits 0, and reports a failed section as an
``"error"`` key, which this test rejects. Benchmarks are found by glob, so a new one is covered
without editing this file. Numbers from a smoke run mean nothing and are not checked.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[1]
BENCHMARKS = sorted((ROOT / "benchmarks").glob("*_bench.py"))

pytestmark = [pytest.mark.integration, pytest.mark.slow]


def _reject_constant(name: str) -> Any:
    raise ValueError(f"non-strict JSON constant {name}")


def _errors(doc: Any, path: str = "") -> list[str]:
    """Paths of every ``error`` key in the document."""
    if isinstance(doc, dict):
        found = [f"{path}/error: {doc['error']}"] if "error" in doc else []
        for k, v in doc.items():
            found += _errors(v, f"{path}/{k}")
        return found
    if isinstance(doc, list):
        return [e for i, v in enumerate(doc) for e in _errors(v, f"{path}[{i}]")]
    return []


def test_benchmarks_are_found():
    names = {p.name for p in BENCHMARKS}
    assert {"plant_bench.py", "recorder_bench.py", "graph_bench.py"} <= names, names


@pytest.fixture(scope="module")
def smoke_runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[int, str, str, Path]]:
    """Every benchmark's ``--smoke`` run, all at once (their numbers are not checked, so the
    load they put on each other does not matter; one at a time took 73 s, mostly process
    start-up), each in its own ROS domain and temp directory: {name: (rc, stdout, stderr,
    dir)}."""
    from domain_lock import acquire_domain

    runs, locks = {}, []
    try:
        for bench in BENCHMARKS:
            lock = acquire_domain()
            locks.append(lock)
            tmp = tmp_path_factory.mktemp(bench.stem)
            env = dict(os.environ, MPLBACKEND="Agg", TMPDIR=str(tmp), PYTHONUNBUFFERED="1",
                       ROS_DOMAIN_ID=str(lock.domain_id),
                       ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
            out, err = open(tmp.parent / f"{bench.stem}.out", "w+"), \
                open(tmp.parent / f"{bench.stem}.err", "w+")
            runs[bench.name] = (subprocess.Popen(  # (a --domain benchmark locks its own)
                [sys.executable, str(bench), "--smoke"], cwd=tmp, env=env, stdout=out,
                stderr=err), out, err, tmp)
        done = {}
        for name, (proc, out, err, tmp) in runs.items():
            try:
                rc = proc.wait(timeout=280)
            except subprocess.TimeoutExpired:
                proc.kill()
                rc = proc.wait(timeout=10)
            out.seek(0)
            err.seek(0)
            done[name] = (rc, out.read(), err.read(), tmp)
        return done
    finally:
        for proc, out, err, _ in runs.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait(timeout=10)
            out.close()
            err.close()
        for lock in locks:
            lock.release()


@pytest.mark.timeout(320)
@pytest.mark.parametrize("bench", BENCHMARKS, ids=[p.stem for p in BENCHMARKS])
def test_benchmark_smoke_run_prints_strict_json(bench: Path, smoke_runs) -> None:
    rc, stdout, stderr, tmp_path = smoke_runs[bench.name]
    assert rc == 0, f"{bench.name} exited {rc}:\n{stderr[-3000:]}"
    try:
        doc = json.loads(stdout, parse_constant=_reject_constant)
    except ValueError as exc:
        pytest.fail(f"{bench.name} did not print one strict JSON document ({exc}):\n"
                    f"{stdout[-2000:]}")
    assert isinstance(doc, dict) and doc, doc
    assert not _errors(doc), _errors(doc)
    assert not os.listdir(tmp_path), f"{bench.name} left files: {os.listdir(tmp_path)}"
