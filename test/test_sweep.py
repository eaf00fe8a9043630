"""dfls-sweep with real processes: LocalCluster, a separate scheduler + workers, a worker killed
with SIGKILL mid-campaign, an interrupted campaign resumed; every table equal to the
LocalCluster one (modulo the wall-clock columns); one run equal to ``dfls-sim --json``.

The campaign is 24 short runs (4 s of the take-off profile): 2 controllers x 3 scenarios (the
nominal plant, a heavier fan, a bad plant-parameter file) x 2 tuning points x 2 seeds.
"""

from __future__ import annotations

import json
import math
import os
import shlex
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq
import pytest

pytestmark = pytest.mark.integration

N_RUNS = 24
SPEC = """\
name: sweep-test
controllers: [ampc, linear-mpc]
scenarios: {nominal: null, heavy_fan: heavy_fan.yaml, bad: bad.yaml}
seeds: 2
duration_s: 4.0
settings: {design: grid, params: {mpc.xi: [0.25, 0.5]}}
"""
#: columns that are wall-clock (or where it ran), not results
TIMING = ("wall_s", "worker")
TIMING_PREFIX = ("step_ms.", "step_cpu_ms.")


def _env() -> dict[str, str]:
    return dict(os.environ, MPLBACKEND="Agg", PYTHONUNBUFFERED="1")


def _sweep_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "dfls_ros.sweep.cli", "spec.yaml", "--no-progress", *args]


def _stop(proc: subprocess.Popen) -> None:
    """Kill a process group we started (bounded wait)."""
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        pass


def _wait_for(cond, timeout: float, what: str, proc: subprocess.Popen | None = None) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"{what}: the process ended first ({proc.returncode})")
        if time.monotonic() > deadline:
            raise AssertionError(f"{what}: not within {timeout} s")
        time.sleep(0.01)


def _parts(out: Path) -> list[Path]:
    d = out / "parts"
    return sorted(d.glob("part-*.parquet")) if d.is_dir() else []


def _results(out: Path) -> list[dict[str, Any]]:
    rows = pq.read_table(out / "results.parquet").to_pylist()
    assert len({r["run_key"] for r in rows}) == len(rows), "duplicate run keys in the table"
    return rows


def _strip(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return sorted(({k: v for k, v in r.items() if k not in TIMING
                    and not k.startswith(TIMING_PREFIX)} for r in rows),
                  key=lambda r: r["run_key"])


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def campaign(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("sweep")
    (d / "heavy_fan.yaml").write_text("fan: {I_fan: 0.7}\n")
    (d / "bad.yaml").write_text("fan: {no_such_parameter: 1.0}\n")
    (d / "spec.yaml").write_text(SPEC)
    return d


@pytest.fixture(scope="module")
def reference(campaign: Path) -> list[dict[str, Any]]:
    """The campaign on a LocalCluster of 2 workers, with its report."""
    proc = subprocess.run(_sweep_cmd("--out", "ref", "--workers", "2", "--batch-size", "2"),
                          cwd=campaign, env=_env(), capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads(proc.stdout)
    assert summary["ran"] == N_RUNS and summary["skipped"] == 0, summary
    assert summary["workers"] == 2 and summary["tasks"] == N_RUNS // 2, summary
    return _results(campaign / "ref")


def test_local_cluster_table_and_report(campaign: Path, reference: list[dict]) -> None:
    rows = reference
    assert len(rows) == N_RUNS
    failed = [r for r in rows if r["error"] is not None]
    assert {r["scenario"] for r in failed} == {"bad"} and len(failed) == N_RUNS // 3
    for r in failed:  # recorded with its error, the sweep went on
        assert "unknown plant parameter 'fan.no_such_parameter'" in r["error"], r["error"]
        assert r["thrust_rel_err_pct.max"] is None
    ok = [r for r in rows if r["error"] is None]
    assert all(r["n_samples"] == 20 and r["duration_s"] == 4.0 for r in ok)
    assert {r["set.mpc.xi"] for r in rows} == {0.25, 0.5}
    # each setting (controller, scenario, point) has its own hash, shared by its seeds
    assert len({r["settings_hash"] for r in rows}) == N_RUNS // 2
    assert len({r["worker"] for r in rows}) == 2, "both workers ran"
    # the heavier fan changes the result, the tuning point too
    by = {(r["controller"], r["scenario"], r["set.mpc.xi"], r["seed"]): r for r in ok}
    a = by[("ampc", "nominal", 0.25, 0)]["thrust_rmse_kgf"]
    assert a != by[("ampc", "heavy_fan", 0.25, 0)]["thrust_rmse_kgf"]
    assert a != by[("ampc", "nominal", 0.5, 0)]["thrust_rmse_kgf"]
    assert a != by[("ampc", "nominal", 0.25, 1)]["thrust_rmse_kgf"]
    report = (campaign / "ref" / "report.md").read_text()
    assert "## Robustness table" in report and "--plant-params heavy_fan.yaml" in report
    assert (campaign / "ref" / "figures" / "sweep_boxplots.png").stat().st_size > 1000


def _flat(d: dict, prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def test_one_run_equals_dfls_sim(campaign: Path, reference: list[dict]) -> None:
    from dfls_ros.sweep.repro import command

    row = next(r for r in reference if r["controller"] == "ampc" and r["error"] is None
               and r["scenario"] == "heavy_fan" and r["set.mpc.xi"] == 0.5 and r["seed"] == 1)
    argv = shlex.split(command(row["settings_json"], campaign / "ref"))
    assert argv[0] == "dfls-sim" and "--ampc-config" in argv and "--plant-params" in argv
    proc = subprocess.run([sys.executable, "-m", "dfls_ros.sim", *argv[1:]], cwd=campaign,
                          env=_env(), capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr[-2000:]
    sim = _flat(json.loads(proc.stdout))
    assert len(sim) > 20
    for k, v in sim.items():
        assert k in row, f"dfls-sim key {k} missing from the sweep row"
        if k.startswith(TIMING_PREFIX):
            continue  # wall-clock step times
        if isinstance(v, float):
            assert math.isclose(row[k], v, rel_tol=1e-12, abs_tol=1e-12), (k, row[k], v)
        else:
            assert row[k] == v, (k, row[k], v)
    # a failed run: dfls-sim fails on the same file with the same message
    bad = next(r for r in reference if r["error"] is not None)
    argv = shlex.split(command(bad["settings_json"], campaign / "ref"))
    proc = subprocess.run([sys.executable, "-m", "dfls_ros.sim", *argv[1:]], cwd=campaign,
                          env=_env(), capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    message = proc.stderr.strip().removeprefix("dfls-sim: error: ")
    assert message and message in bad["error"], (message, bad["error"])


def test_remote_scheduler_worker_killed(campaign: Path, reference: list[dict]) -> None:
    from distributed import Client

    port = _free_port()
    addr = f"tcp://127.0.0.1:{port}"
    procs = [subprocess.Popen([sys.executable, "-m", "dask", "scheduler", "--host", "127.0.0.1",
                               "--port", str(port), "--no-dashboard"], cwd=campaign,
                              env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              start_new_session=True)]
    client = None
    try:
        for i in range(2):
            procs.append(subprocess.Popen(
                [sys.executable, "-m", "dask", "worker", addr, "--nthreads", "1",
                 "--no-dashboard", "--name", f"w{i}", "--local-directory",
                 str(campaign / "scratch")], cwd=campaign, env=_env(),
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True))
        client = Client(addr, timeout="30s")
        client.wait_for_workers(2, timeout=60)
        pids = client.run(os.getpid)
        sweep = subprocess.Popen(_sweep_cmd("--out", "remote", "--scheduler", addr,
                                            "--batch-size", "2", "--no-report"),
                                 cwd=campaign, env=_env(), stdout=subprocess.PIPE,
                                 stderr=subprocess.PIPE, text=True, start_new_session=True)
        procs.append(sweep)
        out = campaign / "remote"
        _wait_for(lambda: len(_parts(out)) >= 1, 90, "first batch written", sweep)
        busy = {w: ts for w, ts in client.processing().items() if ts}
        assert busy, "no task in flight: the campaign ended before the kill"
        victim = sorted(busy)[0]
        n_parts = len(_parts(out))
        os.kill(pids[victim], signal.SIGKILL)
        assert sweep.poll() is None and n_parts < N_RUNS // 2, "killed after the campaign"
        stdout, stderr = sweep.communicate(timeout=120)
        assert sweep.returncode == 0, stderr[-3000:]
        summary = json.loads(stdout)
        assert summary["ran"] == N_RUNS and summary["workers"] == 2, summary
        assert pids[victim] not in client.run(os.getpid).values(), "the worker was not killed"
        rows = _results(out)
        assert not any(r["error"] and "task failed" in r["error"] for r in rows)
        assert _strip(rows) == _strip(reference)
    finally:
        if client is not None:
            client.close()
        for p in reversed(procs):
            _stop(p)


def test_interrupted_campaign_resumed_on_one_worker(campaign: Path,
                                                    reference: list[dict]) -> None:
    out = campaign / "resumed"
    first = subprocess.Popen(_sweep_cmd("--out", "resumed", "--workers", "1", "--batch-size",
                                        "2", "--no-report"), cwd=campaign, env=_env(),
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             start_new_session=True)
    try:
        _wait_for(lambda: len(_parts(out)) >= 2, 90, "two batches written", first)
        first.send_signal(signal.SIGINT)
        first.communicate(timeout=60)
        assert first.returncode == 130, first.returncode
    finally:
        _stop(first)
    parts = _parts(out)
    assert not (out / "results.parquet").exists()
    before = {r["run_key"]: r for p in parts for r in pq.read_table(p).to_pylist()}
    assert 4 <= len(before) < N_RUNS, len(before)
    proc = subprocess.run(_sweep_cmd("--out", "resumed", "--workers", "1", "--batch-size", "2",
                                     "--no-report"), cwd=campaign, env=_env(),
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads(proc.stdout)
    assert summary["skipped"] == len(before), summary
    assert summary["ran"] == N_RUNS - len(before), summary
    rows = _results(out)
    for r in rows:  # the runs done before the interruption were not run again
        if r["run_key"] in before:
            assert r["wall_s"] == before[r["run_key"]]["wall_s"]
            assert r["worker"] == before[r["run_key"]]["worker"]
    assert _strip(rows) == _strip(reference)
