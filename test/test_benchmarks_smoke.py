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


@pytest.mark.timeout(240)
@pytest.mark.parametrize("bench", BENCHMARKS, ids=[p.stem for p in BENCHMARKS])
def test_benchmark_smoke_run_prints_strict_json(bench: Path, ros_env: dict[str, str],
                                                tmp_path: Path) -> None:
    env = dict(ros_env, MPLBACKEND="Agg", TMPDIR=str(tmp_path))
    proc = subprocess.run([sys.executable, str(bench), "--smoke"], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=220)
    assert proc.returncode == 0, f"{bench.name} exited {proc.returncode}:\n{proc.stderr[-3000:]}"
    try:
        doc = json.loads(proc.stdout, parse_constant=_reject_constant)
    except ValueError as exc:
        pytest.fail(f"{bench.name} did not print one strict JSON document ({exc}):\n"
                    f"{proc.stdout[-2000:]}")
    assert isinstance(doc, dict) and doc, doc
    assert not _errors(doc), _errors(doc)
    assert not os.listdir(tmp_path), f"{bench.name} left files: {os.listdir(tmp_path)}"
