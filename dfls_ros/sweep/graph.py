"""Graph mode (``dfls-sweep --graph K``): K seeded samples of a campaign's runs through the real
ROS graph in sim time, beside their offline runs in the same table.

A graph run is ``dfls-bench --sim-time --max-speed`` (``python -m dfls_ros.launch``: every node
in its own process, lockstep ``/clock``, the bag recorded and its run block as the summary)
with the offline run's settings: profile, controller, seed, duration and plant parameters /
scenario (the files' text from the campaign, written to a temporary folder, so a remote worker
needs no shared files). Each graph run holds a ROS domain no other process holds
(:mod:`dfls_ros.domain_lock`, the lock files of the tests) and discovers on this host only
(``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``). A graph run that fails (dfls-bench exits
non-zero, times out, writes no summary) is a row with its error, as any run.

What dfls-bench cannot take, so such runs are never sampled (:func:`graph_unsupported`):
AMPC settings other than the shipped ``config/ampc.yaml`` (a design point that changes them, or
another base file: dfls-bench has no ``--ampc-config``), noise-free runs (the simulated bench
always adds its sensor noise) and the ``nmpc`` controller (not a graph controller).

Graph and offline runs of one setting are close, not equal: the graph's sensors sample at 20 Hz
on their own noise streams (engine_sim ``seed``, fan_sim ``seed + 1000``, plus speed and torque
noise that ``dfls-sim`` leaves exact), and its metrics are taken at 20 Hz from the bag.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from dfls_ros.sweep.keys import ampc_settings, canonical, sha

__all__ = ["bench_argv", "graph_runs", "graph_unsupported", "run_graph"]

#: keys of dfls-bench's summary that are paths in the run's (temporary) folder or restate the
#: mode; ``wall_s`` (the lockstep run's wall time) becomes ``graph_run_wall_s``
_DROP = ("analysis", "bag", "figures", "run_dir", "mode")
STARTUP_TIMEOUT_S = 120.0


def _shipped_ampc() -> dict[str, Any]:
    from dfls_ros.paths import config_file

    return yaml.safe_load(config_file("ampc.yaml").read_text()) or {}


def graph_unsupported(run: dict[str, Any], resources: dict[str, str | None],
                      shipped: dict[str, Any] | None = None) -> str | None:
    """Why dfls-bench cannot run these settings (None: it can)."""
    if run["controller"] == "nmpc":
        return "controller nmpc (not a graph controller)"
    if not run["noise"]:
        return "noise off (the simulated bench always adds its sensor noise)"
    base = resources.get(run["ampc_base_sha"])
    if base is None:
        return "AMPC settings file not found"
    if ampc_settings(base, run["ampc"]) != (shipped if shipped is not None
                                            else _shipped_ampc()):
        return "AMPC settings differ from config/ampc.yaml (dfls-bench has no --ampc-config)"
    return None


def graph_runs(runs: list[dict[str, Any]], resources: dict[str, str | None], k: int,
               seed: int = 0, compose: bool = False) -> list[dict[str, Any]]:
    """K runs sampled (seeded, without replacement) from the runs dfls-bench can take, as graph
    runs: the offline settings plus ``mode: graph``, ``offline_key`` and the graph options; the
    same ``settings_hash``, their own ``run_key``."""
    if k <= 0:
        return []
    shipped = _shipped_ampc()
    why: dict[str, int] = {}
    ok = []
    for r in runs:
        reason = graph_unsupported(r, resources, shipped)
        if reason is None:
            ok.append(r)
        else:
            why[reason] = why.get(reason, 0) + 1
    if k > len(ok):
        raise ValueError(f"--graph {k}: only {len(ok)} of the campaign's {len(runs)} runs can "
                         f"go through dfls-bench; the others: {why}")
    pick = sorted(int(i) for i in np.random.default_rng(seed).choice(len(ok), k, replace=False))
    out = []
    for i in pick:
        g = {key: v for key, v in ok[i].items() if key != "run_key"}
        g.update(mode="graph", offline_key=ok[i]["run_key"], graph={"compose": bool(compose)})
        g["run_key"] = sha(canonical(g))[:16]
        out.append(g)
    return out


def bench_argv(run: dict[str, Any], profile: str, plant_params: str | None) -> list[str]:
    """dfls-bench's arguments for a graph run's settings (the files as given)."""
    argv = ["--sim-time", "--max-speed", "--profile", profile, "--controller",
            run["controller"], "--seed", str(int(run["seed"]))]
    if run["duration_s"] is not None:
        argv += ["--duration", repr(float(run["duration_s"]))]
    if plant_params is not None:
        argv += ["--plant-params", plant_params]
    if run.get("graph", {}).get("compose"):
        argv.append("--compose")
    return argv


def _write(folder: Path, ref: str, text: str | None, what: str) -> Path:
    if text is None:
        raise FileNotFoundError(f"{what} not found: {ref}")
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{Path(ref).stem or 'file'}.yaml"
    path.write_text(text)
    return path


def _tail(path: Path, n: int = 600) -> str:
    try:
        text = path.read_text(errors="replace").strip()
    except OSError:
        return ""
    lines = [ln for ln in text.splitlines() if ln.startswith("dfls-bench:")]
    return (lines[-1] if lines else text)[-n:]


def _stop(proc: subprocess.Popen) -> None:
    """SIGINT (dfls-bench stops its nodes), then SIGKILL of its process group; bounded."""
    for sig, wait in ((signal.SIGINT, 30.0), (signal.SIGKILL, 10.0)):
        if proc.poll() is not None:
            return
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(timeout=wait)
        except subprocess.TimeoutExpired:
            continue


def _timeout(run: dict[str, Any], profile_duration: float) -> float:
    d = float(run["duration_s"] if run["duration_s"] is not None else profile_duration)
    return STARTUP_TIMEOUT_S + 4.0 * d + 180.0  # dfls-bench's own bounds, its analysis, slack


def _scratch() -> str | None:
    """The Dask worker's local directory (a LocalCluster's is removed with it, so a worker
    killed mid-run leaves nothing behind), else the system's temporary directory."""
    try:
        from distributed import get_worker

        return str(get_worker().local_directory)
    except (ImportError, ValueError, AttributeError):
        return None


def run_graph(run: dict[str, Any], resources: dict[str, str | None]) -> dict[str, Any]:
    """One graph run in this (worker) process: dfls-bench on a domain of its own -> metrics."""
    from dfls_ros.domain_lock import acquire_domain
    base = resources.get(run["ampc_base_sha"])
    if base is None or ampc_settings(base, run["ampc"]) != _shipped_ampc():
        raise ValueError("this worker's config/ampc.yaml is not the campaign's AMPC settings; "
                         "dfls-bench would run another controller setting")
    with tempfile.TemporaryDirectory(prefix="dfls-graph-", dir=_scratch()) as tmp, \
            acquire_domain() as lock:
        d = Path(tmp)
        ptext = resources.get(run["profile_sha"])
        profile = _write(d / "profile", run["profile"], ptext, "profile")
        plant = None
        if run["plant_params"] is not None:
            plant = str(_write(d / "plant", run["plant_params"],
                               resources.get(run["plant_params_sha"]), "plant parameter file"))
        summary = d / "summary.json"
        argv = [sys.executable, "-m", "dfls_ros.launch", *bench_argv(run, str(profile), plant),
                "--domain-id", str(lock.domain_id), "--out", str(d / "run"), "--json",
                str(summary), "--no-progress", "--no-figures", "--startup-timeout",
                str(STARTUP_TIMEOUT_S)]
        env = dict(os.environ, ROS_DOMAIN_ID=str(lock.domain_id),
                   ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", PYTHONUNBUFFERED="1")
        env.pop("ROS_STATIC_PEERS", None)
        prof_dur = float((yaml.safe_load(ptext or "") or {}).get("duration_s", 60.0))
        t0 = time.monotonic()
        with open(d / "stdout.txt", "wb") as out, open(d / "stderr.txt", "wb") as err:
            # the lock's descriptor goes with it: the domain stays held while dfls-bench lives
            proc = subprocess.Popen(argv, env=env, stdout=out, stderr=err,
                                    stdin=subprocess.DEVNULL, start_new_session=True,
                                    pass_fds=(lock.fileno(),), cwd=tmp)
            try:
                rc = proc.wait(timeout=_timeout(run, prof_dur))
            except subprocess.TimeoutExpired:
                _stop(proc)
                raise TimeoutError(f"dfls-bench did not finish within "
                                   f"{time.monotonic() - t0:.0f} s: "
                                   f"{_tail(d / 'stderr.txt')}") from None
            finally:
                _stop(proc)
        if rc != 0:
            raise RuntimeError(f"dfls-bench exited with {rc}: {_tail(d / 'stderr.txt')}")
        try:
            metrics = json.loads(summary.read_text())
        except (OSError, ValueError) as exc:
            raise RuntimeError(f"dfls-bench wrote no summary: {exc}") from None
    out_m = {k: v for k, v in metrics.items() if k not in _DROP}
    out_m["graph_run_wall_s"] = out_m.pop("wall_s", None)
    out_m["domain_id"] = lock.domain_id
    if isinstance(out_m.get("rejections"), dict):  # per node: the total (by topic is in logs)
        out_m["rejections"] = {n: (v.get("total") if isinstance(v, dict) else v)
                               for n, v in out_m["rejections"].items()}
    return out_m
