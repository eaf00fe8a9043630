"""One run and one batch of runs, as a Dask task executes them in a worker process.

A run is :func:`dfls_ros.sim.run_closed_loop`, the code of ``dfls-sim``, given what a worker
keeps between runs (:data:`_KEPT`, this process's cache): the parsed profile and AMPC settings
(keyed by the sha256 of their text), the engine network and the controller's fan maps (keyed by
the file's path, size and mtime) and the simulated plants (keyed by the base file and the
overrides; a kept plant is reset by the run). Only the controller is built per run: OSQP
keeps warm-start state (the dual solution, the adapted rho) that no ``reset`` clears, so a
reused controller would not equal a fresh ``dfls-sim`` run.

A run that raises is a row with its ``error`` (type, message, where) and no metrics. A graph
run (``mode: graph``, :mod:`dfls_ros.sweep.graph`) is ``dfls-bench --sim-time`` instead.
"""

from __future__ import annotations

import json
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

import yaml

from dfls_ros.sweep.graph import run_graph
from dfls_ros.sweep.keys import ampc_settings, canonical

__all__ = ["flatten", "run_batch", "run_one"]

_KEPT: dict[tuple, Any] = {}
_KEPT_MAX = 256  # plants per scenario, fans, configs: bounded (cleared when full)


def _kept(key: tuple, build: Callable[[], Any]) -> Any:
    try:
        return _KEPT[key]
    except KeyError:
        pass
    value = build()
    if len(_KEPT) >= _KEPT_MAX:
        _KEPT.clear()
    _KEPT[key] = value
    return value


def _file_id(path: Path) -> tuple[str, int, int]:
    st = path.stat()
    return str(path.resolve()), st.st_size, st.st_mtime_ns


def flatten(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested dict -> {"a.b": value}; lists become their JSON text (one Parquet cell each)."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, key + "."))
        elif isinstance(v, (list, tuple)):
            out[key] = json.dumps(v)
        else:
            out[key] = v
    return out


def _text(resources: dict[str, str | None], key: str | None, what: str, ref: Any) -> str:
    text = resources.get(key) if key else None
    if text is None:
        raise FileNotFoundError(f"{what} not found: {ref}")
    return text


def _simulate(run: dict[str, Any], resources: dict[str, str | None]) -> dict[str, Any]:
    from dfls_ros.control.ampc import AMPCConfig
    from dfls_ros.metrics import dumps_strict
    from dfls_ros.models.rbf import RBFModel
    from dfls_ros.paths import config_dir, config_file
    from dfls_ros.plant import DFLSPlant, DuctedFan, load_plant_params
    from dfls_ros.profiles import profile_from_dict
    from dfls_ros.sim import run_closed_loop

    def cfg_path(p: str) -> Path:
        q = Path(p)
        return q if q.is_absolute() else config_dir() / q

    ptext = _text(resources, run["profile_sha"], "profile", run["profile"])
    prof = _kept(("profile", run["profile_sha"]),
                 lambda: profile_from_dict(yaml.safe_load(ptext), source=run["profile"]))
    btext = _text(resources, run["ampc_base_sha"], "AMPC settings", run["ampc_base"])
    cfg = _kept(("ampc", run["ampc_base_sha"], canonical(run["ampc"])),
                lambda: AMPCConfig.from_dict(ampc_settings(btext, run["ampc"])))
    model_path = cfg_path(cfg.model_file)
    model = _kept(("model", *_file_id(model_path)), lambda: RBFModel.load(model_path))
    fan_path = cfg_path(cfg.plant_file)
    fan = _kept(("fan", *_file_id(fan_path)),
                lambda: DuctedFan(load_plant_params(fan_path)))
    overrides = None
    if run["plant_params"] is not None:
        text = _text(resources, run["plant_params_sha"], "plant parameter file",
                     run["plant_params"])
        overrides = yaml.safe_load(text) or {}  # as dfls-sim --plant-params reads it
        if not isinstance(overrides, dict):
            raise ValueError(f"{run['plant_params']}: plant parameter overrides must be a "
                             f"mapping")
    base_id = _file_id(config_file("plant.yaml"))

    def plant_factory(ov: dict | None) -> Any:
        return _kept(("plant", *base_id, canonical(ov)),
                     lambda: DFLSPlant(load_plant_params(overrides=ov,
                                                         origin=run["plant_params"])))

    res = run_closed_loop(prof, run["controller"], run["seed"], run["duration_s"], overrides,
                          cfg, engine_model=model, noise=run["noise"],
                          plant_factory=plant_factory, fan=fan)
    return json.loads(dumps_strict(res.metrics))  # exactly what dfls-sim --json writes


def _worker_name() -> str:
    try:
        from distributed import get_worker

        return str(get_worker().address)
    except (ImportError, ValueError):
        return "local"


def settings_columns(run: dict[str, Any]) -> dict[str, Any]:
    """The row's settings part: the key, the hashes, the settings and the design point."""
    row = {"run_key": run["run_key"], "settings_hash": run["settings_hash"],
           "controller": run["controller"], "scenario": run["scenario"],
           "profile_ref": run["profile"], "plant_params": run["plant_params"],
           "seed": int(run["seed"]), "noise": bool(run["noise"]),
           "duration_req_s": run["duration_s"], "point": int(run["point"]),
           "ampc_base": run["ampc_base"], "mode": run.get("mode", "offline"),
           "offline_key": run.get("offline_key"), "settings_json": canonical(run)}
    row.update({f"set.{k}": v for k, v in run["design"].items()})
    return row


def run_one(run: dict[str, Any], resources: dict[str, str | None]) -> dict[str, Any]:
    """One closed loop (offline, or through the ROS graph for a graph run) -> one table row
    (settings, metrics or error, wall time, worker)."""
    from dfls_ros.models._optim import blas_threads

    t0 = time.perf_counter()
    row = settings_columns(run)
    error = None
    metrics: dict[str, Any] = {}
    try:
        if run.get("mode") == "graph":  # the ROS graph in sim time (dfls-bench, a subprocess)
            metrics = run_graph(run, resources)
        else:
            with blas_threads(1):
                metrics = _simulate(run, resources)
    except Exception as exc:  # a failing run is a row, the sweep goes on
        where = traceback.extract_tb(exc.__traceback__)[-1]
        error = f"{type(exc).__name__}: {exc} (at {Path(where.filename).name}:{where.lineno})"
    for k, v in flatten(metrics).items():
        row.setdefault(k, v)  # controller and seed: the settings' (equal) values
    row.update(error=error, wall_s=time.perf_counter() - t0, worker=_worker_name())
    return row


def run_batch(runs: list[dict[str, Any]], resources: dict[str, str | None]) -> list[dict]:
    """A Dask task: the runs of one batch, in order (rows come back to the client)."""
    return [run_one(r, resources) for r in runs]
