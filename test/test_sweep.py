"""dfls-sweep with real processes: LocalCluster, a separate scheduler + workers, a worker killed
with SIGKILL mid-campaign, an interrupted campaign resumed (with two graph runs added); every
table equal to the LocalCluster one (modulo the wall-clock columns); one run equal to
``dfls-sim --json``; graph runs (the ROS graph in sim time) close to their offline runs.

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
    """Rows without their wall-clock columns (and without empty cells: a table with graph runs
    has their extra columns, empty in the offline rows)."""
    return sorted(({k: v for k, v in r.items() if k not in TIMING and v is not None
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
    """The campaign on a LocalCluster of 2 workers (its report: the resumed campaign's)."""
    proc = subprocess.run(_sweep_cmd("--out", "ref", "--workers", "2", "--batch-size", "2",
                                     "--no-report"),
                          cwd=campaign, env=_env(), capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads(proc.stdout)
    assert summary["ran"] == N_RUNS and summary["skipped"] == 0, summary
    assert summary["workers"] == 2 and summary["tasks"] == N_RUNS // 2, summary
    return _results(campaign / "ref")


@pytest.mark.integration
def test_local_cluster_table(campaign: Path, reference: list[dict]) -> None:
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


def _flat(d: dict, prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


@pytest.mark.integration
def test_one_run_equals_dfls_sim(campaign: Path, reference: list[dict], capsys,
                                 monkeypatch) -> None:
    """The row of a run equals ``dfls-sim --json`` of its reproduce command (dfls-sim's main,
    run in this process: the same code as the console script, without a second start-up)."""
    from dfls_ros.sim import main as dfls_sim
    from dfls_ros.sweep.repro import command

    monkeypatch.chdir(campaign)  # the command's paths are as the spec wrote them
    row = next(r for r in reference if r["controller"] == "ampc" and r["error"] is None
               and r["scenario"] == "heavy_fan" and r["set.mpc.xi"] == 0.5 and r["seed"] == 1)
    argv = shlex.split(command(row["settings_json"], campaign / "ref"))
    assert argv[0] == "dfls-sim" and "--ampc-config" in argv and "--plant-params" in argv
    capsys.readouterr()
    assert dfls_sim(argv[1:]) == 0
    sim = _flat(json.loads(capsys.readouterr().out))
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
    assert dfls_sim(argv[1:]) == 2
    message = capsys.readouterr().err.strip().removeprefix("dfls-sim: error: ")
    assert message and message in bad["error"], (message, bad["error"])


@pytest.mark.integration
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


#: the graph sample's seed: with it, --graph 2 picks one run that works and one on bad.yaml
GRAPH_SEED = 11
#: graph vs offline tolerance (|graph - offline|) for these 4 s runs (errors over t = 2..4 s,
#: 10-25 kgf), about twice the largest difference measured over 16 graph/offline pairs of this
#: campaign's settings (ampc and linear-mpc, nominal and heavy fan, 8 seeds): worst thrust
#: 1.18 pp, worst AFR 0.57 pp, thrust RMSE 0.054 kgf (ampc; linear-mpc 0.27), AFR RMSE 0.0016
#: (docs/sweep_report.md, "Graph mode")
TOL = {"thrust_rel_err_pct": 2.0, "afr_rel_err_pct": 1.0, "thrust_rmse_kgf": 0.1,
       "afr_rmse": 0.003}


@pytest.fixture(scope="module")
def resumed(campaign: Path) -> dict[str, Any]:
    """The campaign on one worker, interrupted after two batches, then restarted with two graph
    runs added (``--graph 2``): the restart runs the rest offline and the graph runs."""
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
    proc = subprocess.run(_sweep_cmd("--out", "resumed", "--workers", "1", "--batch-size", "2",
                                     "--graph", "2", "--graph-seed", str(GRAPH_SEED),
                                     "--graph-compose"), cwd=campaign, env=_env(),
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return {"before": before, "summary": json.loads(proc.stdout), "rows": _results(out)}


@pytest.mark.integration
def test_interrupted_campaign_resumed_on_one_worker(resumed: dict[str, Any],
                                                    reference: list[dict]) -> None:
    before, summary = resumed["before"], resumed["summary"]
    assert 4 <= len(before) < N_RUNS, len(before)
    assert summary["skipped"] == len(before), summary
    assert summary["ran"] == N_RUNS - len(before) + 2 and summary["graph_runs"] == 2, summary
    rows = [r for r in resumed["rows"] if r["mode"] == "offline"]
    for r in rows:  # the runs done before the interruption were not run again
        if r["run_key"] in before:
            assert r["wall_s"] == before[r["run_key"]]["wall_s"]
            assert r["worker"] == before[r["run_key"]]["worker"]
    assert _strip(rows) == _strip(reference)


@pytest.mark.integration
def test_graph_runs_beside_offline(campaign: Path, resumed: dict[str, Any]) -> None:
    """Two sampled runs through the ROS graph in sim time (dfls-bench --sim-time --max-speed
    --compose) on a domain of their own: the one that works is close to its offline run, the
    one on a bad plant file is a row with dfls-bench's error."""
    rows = resumed["rows"]
    graph = [r for r in rows if r["mode"] == "graph"]
    assert len(graph) == 2 and len(rows) == N_RUNS + 2
    by_key = {r["run_key"]: r for r in rows}
    for g in graph:  # the offline run's settings, its own key
        off = by_key[g["offline_key"]]
        assert off["mode"] == "offline" and g["run_key"] != off["run_key"]
        for k in ("settings_hash", "controller", "scenario", "seed", "plant_params", "noise"):
            assert g[k] == off[k], k
        assert off["set.mpc.xi"] == 0.25  # only the shipped AMPC setting is sampled
    bad = [g for g in graph if g["scenario"] == "bad"]
    ok = [g for g in graph if g["scenario"] != "bad"]
    assert len(bad) == 1 and len(ok) == 1, [g["scenario"] for g in graph]
    assert bad[0]["error"].startswith("RuntimeError: dfls-bench exited with 1"), bad[0]["error"]
    assert "unknown plant parameter 'fan.no_such_parameter'" in bad[0]["error"]
    g = ok[0]
    off = by_key[g["offline_key"]]
    assert g["error"] is None and off["error"] is None, g["error"]
    # it went through the graph: lockstep sim time, 20 Hz samples from the bag, own domain
    assert g["summary_source"] == "bag" and g["lockstep.repeatable"] is True
    assert g["lockstep.ack_timeouts"] == 0 and g["duration_s"] == 4.0
    assert g["n_samples"] == 41 and off["n_samples"] == 20
    assert 1 <= g["domain_id"] <= 100 and g["domain_id"] != int(os.environ["ROS_DOMAIN_ID"])
    assert not g["diverged"] and not off["diverged"]
    for key, tol in TOL.items():  # close to the offline run, not bit-identical
        if key.endswith("_pct"):
            a = max(abs(off[f"{key}.min"]), abs(off[f"{key}.max"]))
            b = max(abs(g[f"{key}.min"]), abs(g[f"{key}.max"]))
        else:
            a, b = off[key], g[key]
        assert abs(b - a) <= tol, (key, a, b)
    report = (campaign / "resumed" / "report.md").read_text()
    assert "## Robustness table" in report and "--plant-params heavy_fan.yaml" in report
    assert (campaign / "resumed" / "figures" / "sweep_boxplots.png").stat().st_size > 1000
    graph_part = report[report.index("## Graph vs offline (2 sampled runs)"):]
    assert "dfls-bench --sim-time --max-speed" in graph_part and "--compose" in graph_part
    assert "dfls-bench exited with 1" in graph_part  # the failed graph run is listed
    assert f"| {g['scenario']} | {g['controller']} | {g['seed']} |" in graph_part


def test_graph_sample_seeded_and_only_what_dfls_bench_takes() -> None:
    """--graph K samples, seeded, from the runs dfls-bench can take (shipped AMPC settings,
    noise on, a graph controller), leaves the offline runs' keys alone, and says why not."""
    from dfls_ros.sweep.repro import command
    from dfls_ros.sweep.spec import build_campaign

    spec = {"controllers": ["ampc", "nmpc"], "seeds": 3, "duration_s": 2.0,
            "settings": {"design": "grid", "params": {"mpc.xi": [0.25, 0.5]}}}
    plain = build_campaign(spec)
    camp = build_campaign(dict(spec, graph={"runs": 2, "seed": 5}))
    graph = [r for r in camp.runs if r.get("mode") == "graph"]
    assert [r["run_key"] for r in camp.runs[:len(plain.runs)]] == \
        [r["run_key"] for r in plain.runs]
    assert len(graph) == 2 and len(camp.runs) == len(plain.runs) + 2
    offline = {r["run_key"]: r for r in plain.runs}
    for g in graph:  # ampc at the shipped xi (0.25): nmpc and xi 0.5 are not graph runs
        off = offline[g["offline_key"]]
        assert g["controller"] == "ampc" and g["ampc"] == {"mpc": {"xi": 0.25}}
        assert g["settings_hash"] == off["settings_hash"] and g["run_key"] not in offline
        argv = shlex.split(command(g, "out"))
        assert argv[:3] == ["dfls-bench", "--sim-time", "--max-speed"]
        assert argv[argv.index("--seed") + 1] == str(g["seed"]) and "--compose" not in argv
    again = build_campaign(dict(spec, graph={"runs": 2, "seed": 5}))
    assert [r["run_key"] for r in again.runs] == [r["run_key"] for r in camp.runs]
    other = build_campaign(dict(spec, graph={"runs": 2, "seed": 6}))
    assert {r["offline_key"] for r in other.runs if r.get("mode") == "graph"} != \
        {g["offline_key"] for g in graph}
    with pytest.raises(ValueError, match="only 3 of the campaign's 12 runs") as exc:
        build_campaign(dict(spec, graph=4))
    assert "nmpc" in str(exc.value) and "AMPC settings differ" in str(exc.value)
    with pytest.raises(ValueError, match="noise off"):
        build_campaign(dict(spec, noise=False, graph=1))


def test_a_bad_spec_is_a_value_error_and_a_typo_cannot_expand_past_max_runs() -> None:
    """Each leaf of the shipped specs (and of a random design) x config_fuzz.WRONG_VALUES: the
    campaign builds or raises ValueError / FileNotFoundError (a fuzz found TypeError,
    AttributeError, KeyError and OverflowError), and a number meant small cannot ask for the
    machine's memory: ``n: 1e12`` in a random design was killed by the OOM killer."""
    import yaml
    from config_fuzz import unexpected_errors

    from dfls_ros.paths import config_dir
    from dfls_ros.sweep.spec import MAX_RUNS, build_campaign

    specs = {n: yaml.safe_load((config_dir() / "sweeps" / f"{n}.yaml").read_text())
             for n in ("robustness", "tuning_grid", "graph_check")}
    specs["robustness"]["seeds"] = 1  # 100 runs, not 1000, per mutant (the test's time)
    specs["random"] = {"settings": {"design": "random", "n": 3, "params": {
        "mpc.xi": {"uniform": [0.1, 1.0]}, "mpc.nc": {"integers": [3, 8]},
        "mpc.n2": {"choice": [8, 10]}}}}
    for name, spec in specs.items():
        assert unexpected_errors(spec, build_campaign, (ValueError, FileNotFoundError)) == [], \
            name
    big = [{"seeds": MAX_RUNS + 1},
           {"settings": {"design": "random", "n": MAX_RUNS + 1, "params": {}}},
           {"settings": {"design": "grid", "params": {"mpc.xi": list(range(1000)),
                                                      "mpc.nc": list(range(1000))}}},
           {"seeds": list(range(MAX_RUNS // 2)), "controllers": ["ampc", "linear-mpc", "ampc"]}]
    for spec in big:
        with pytest.raises(ValueError, match=str(MAX_RUNS)):
            build_campaign(spec)
    # a design's value is named by its key
    for params, key in [({"mpc.xi": {"uniform": [0.1]}}, r"mpc\.xi\.uniform must be \[lo, hi\]"),
                        ({"mpc.xi": {"uniform": [1, 0.1]}}, r"mpc\.xi\.uniform: need lo < hi"),
                        ({"mpc.xi": {"loguniform": [-1, 1]}}, r"mpc\.xi\.loguniform: need"),
                        ({"mpc.nc": {"integers": [3.5, 8]}}, r"mpc\.nc\.integers must be"),
                        ({"mpc.xi": {"choice": []}}, r"mpc\.xi\.choice must be a non-empty")]:
        with pytest.raises(ValueError, match=key):
            build_campaign({"settings": {"design": "random", "n": 2, "params": params}})
    with pytest.raises(ValueError, match=r"settings\.params\.mpc\.xi: an empty list"):
        build_campaign({"settings": {"params": {"mpc.xi": []}}})
