"""Campaign spec (YAML and/or flags) -> the list of runs, each a JSON-able dict with a stable key.

Spec keys (all optional; flags of ``dfls-sweep`` override them)::

    name: robustness
    profiles: [takeoff_preparation]       # names in config/profiles or YAML paths
    duration_s: null                      # [s], default each profile's
    controllers: [ampc, linear-mpc]
    scenarios: {nominal: null, hot_day: config/sweeps/plant_hot_day.yaml}  # --plant-params
    # a scenario may also be a name of config/scenarios (thin_air), and `scenarios: library`
    # is nominal + every scenario of config/scenarios (drift and faults, dfls_ros.plant.drift)
    seeds: 10                             # n -> 0 .. n-1, or a list
    noise: true
    ampc_config: null                     # base AMPC settings file (default config/ampc.yaml)
    settings:                             # controller settings design (dotted AMPC keys)
      design: grid                        # grid: every combination of the lists
      params: {mpc.nc: [3, 5, 8], mpc.xi: [0.1, 0.25, 0.5]}
    # or: {design: random, n: 20, seed: 0,
    #      params: {mpc.xi: {uniform: [0.1, 1.0]}, mpc.nc: {integers: [3, 8]},
    #               mpc.epsilon: {loguniform: [0.2, 2.0]}, mpc.n2: {choice: [8, 10]}}}
    graph: {runs: 0, seed: 0, compose: false}  # --graph K: K seeded samples of the runs also
                                          # through the ROS graph in sim time (dfls-bench);
                                          # `graph: K` is short for {runs: K}

Every file the runs need (profile, plant-params, base AMPC config) is read here, once, into
``resources`` (sha256 -> text): workers get the text, so a remote cluster needs no shared
files, and the run key changes when a file's content changes.
"""

from __future__ import annotations

import itertools
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from dfls_ros.profiles import check_duration
from dfls_ros.sweep.graph import graph_runs
from dfls_ros.sweep.keys import canonical, sha

__all__ = ["Campaign", "build_campaign", "load_spec"]


@dataclass
class Campaign:
    """The expanded campaign: runs (settings dicts with ``run_key``) and the file texts."""

    name: str
    runs: list[dict[str, Any]]
    resources: dict[str, str | None]
    design_params: list[str] = field(default_factory=list)
    design: str = "none"


def load_spec(path: str | Path | None) -> dict[str, Any]:
    """The spec mapping from YAML (``{}`` for None); keeps the file's folder for its paths."""
    if path is None:
        return {}
    p = Path(path)
    data = yaml.safe_load(p.read_text()) or {}
    if not isinstance(data, dict):
        raise ValueError(f"{p}: a sweep spec must be a mapping")
    known = {"name", "profiles", "duration_s", "controllers", "scenarios", "seeds", "noise",
             "ampc_config", "settings", "graph"}
    unknown = set(data) - known
    if unknown:
        raise ValueError(f"{p}: unknown sweep spec keys {sorted(unknown)}; known {sorted(known)}")
    data["_dir"] = str(p.resolve().parent)
    return data


def _resolve(ref: str, spec_dir: str | None) -> Path:
    """A path as written: relative to the working directory if it exists, else the spec's."""
    p = Path(ref)
    if p.is_absolute() or p.exists() or spec_dir is None:
        return p
    q = Path(spec_dir) / p
    return q if q.exists() else p


def _read(path: Path) -> str | None:
    try:
        return path.read_text()
    except OSError:
        return None  # the run records the error (file not found) and the sweep goes on


def _profile_text(ref: str, spec_dir: str | None) -> str:
    from dfls_ros.profiles import profiles_dir

    p = _resolve(ref, spec_dir)
    if p.is_file():
        return p.read_text()
    cand = profiles_dir() / f"{ref}.yaml"
    if cand.is_file():
        return cand.read_text()
    from dfls_ros.profiles import list_profiles

    raise FileNotFoundError(f"profile {ref!r} is neither a file nor one of {list_profiles()}")


def _design(settings: dict[str, Any] | None) -> tuple[str, list[str], list[dict[str, Any]]]:
    """(design, parameter names, points): each point a flat {dotted key: value}."""
    if not settings:
        return "none", [], [{}]
    design = str(settings.get("design", "grid"))
    params = dict(settings.get("params") or {})
    names = list(params)
    if design == "grid":
        lists = []
        for k in names:
            v = params[k]
            lists.append(list(v) if isinstance(v, (list, tuple)) else [v])
            if not lists[-1]:
                raise ValueError(f"settings.params.{k}: an empty list (a grid of no points)")
        if math.prod(len(v) for v in lists) > MAX_RUNS:
            raise ValueError(f"grid design: more than {MAX_RUNS} points")
        combos = itertools.product(*lists)
        return design, names, [dict(zip(names, c, strict=True)) for c in combos]
    if design == "random":
        n = settings.get("n", 10)
        if not (_is_int(n) and 1 <= n <= MAX_RUNS):
            raise ValueError(f"random design: n must be an integer in 1..{MAX_RUNS}, got {n!r}")
        dseed = settings.get("seed", 0)
        if not (_is_int(dseed) and dseed >= 0):
            raise ValueError(f"random design: seed must be an integer >= 0, got {dseed!r}")
        rng = np.random.default_rng(dseed)
        points: list[dict[str, Any]] = [{} for _ in range(n)]
        for k in names:  # one parameter at a time, in spec order: a seeded, stable design
            dist = params[k]
            if not isinstance(dist, dict) or len(dist) != 1:
                raise ValueError(f"random design: {k} needs one of uniform/loguniform/integers/"
                                 f"choice, got {dist!r}")
            (kind, arg), = dist.items()
            _check_distribution(f"settings.params.{k}.{kind}", kind, arg)
            if kind == "uniform":
                vals = [float(x) for x in rng.uniform(float(arg[0]), float(arg[1]), n)]
            elif kind == "loguniform":
                lo, hi = np.log(float(arg[0])), np.log(float(arg[1]))
                vals = [float(x) for x in np.exp(rng.uniform(lo, hi, n))]
            elif kind == "integers":
                vals = [int(x) for x in rng.integers(int(arg[0]), int(arg[1]) + 1, n)]
            elif kind == "choice":
                vals = [arg[int(i)] for i in rng.integers(0, len(arg), n)]
            else:
                raise ValueError(f"random design: unknown distribution {kind!r} for {k}")
            for p, v in zip(points, vals, strict=True):
                p[k] = v
        return design, names, points
    raise ValueError(f"settings.design must be 'grid' or 'random', got {design!r}")


def _check_distribution(where: str, kind: str, arg: Any) -> None:
    """A random design's distribution argument: [lo, hi] numbers (lo < hi; lo > 0 for
    loguniform), [lo, hi] integers (lo <= hi), or a non-empty list for choice."""
    if kind == "choice":
        if not (isinstance(arg, list) and arg):
            raise ValueError(f"{where} must be a non-empty list of values, got {arg!r}")
        return
    if kind not in ("uniform", "loguniform", "integers"):
        return  # named by the caller
    num = _is_int if kind == "integers" else (
        lambda v: isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v))
    if not (isinstance(arg, list) and len(arg) == 2 and all(num(v) for v in arg)):
        what = "integers" if kind == "integers" else "numbers"
        raise ValueError(f"{where} must be [lo, hi] ({what}), got {arg!r}")
    lo, hi = arg
    if lo > hi or (kind != "integers" and lo == hi) or (kind == "loguniform" and lo <= 0):
        raise ValueError(f"{where}: need lo {'<=' if kind == 'integers' else '<'} hi"
                         f"{' and lo > 0' if kind == 'loguniform' else ''}, got {arg!r}")


def _nested(flat: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in flat.items():
        d = out
        *head, last = k.split(".")
        for h in head:
            d = d.setdefault(h, {})
        d[last] = v
    return out


#: the most runs one campaign may expand to (a spec typo such as ``seeds: 1e9`` must be an
#: error, not the memory of the machine)
MAX_RUNS = 200_000


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _names(spec: dict[str, Any], key: str, default: str) -> list[str]:
    """A list of names (one name alone is a list of one); the default when absent or empty."""
    v = spec.get(key) or [default]
    if isinstance(v, str):
        v = [v]
    if not isinstance(v, list) or not all(isinstance(x, str) and x for x in v):
        raise ValueError(f"{key} must be a list of names, got {v!r}")
    return v


def build_campaign(spec: dict[str, Any]) -> Campaign:
    """Expand a spec (see the module docstring) into its runs, in a fixed order."""
    from dfls_ros.control.baselines import CONTROLLERS
    from dfls_ros.paths import config_file

    spec_dir = spec.get("_dir")
    resources: dict[str, str | None] = {}

    def add(text: str | None) -> str:
        key = sha(text) if text is not None else "missing"
        resources[key] = text
        return key

    profiles = _names(spec, "profiles", "takeoff_preparation")
    controllers = _names(spec, "controllers", "ampc")
    for c in controllers:
        if c not in CONTROLLERS:
            raise ValueError(f"unknown controller {c!r}; known: {sorted(CONTROLLERS)}")
    scenarios = spec.get("scenarios") or {"nominal": None}
    if scenarios == "library":
        from dfls_ros.plant.drift import list_scenarios

        scenarios = {"nominal": None, **{n: n for n in list_scenarios()}}
    if isinstance(scenarios, (list, tuple)):
        scenarios = [os.fspath(s) if isinstance(s, os.PathLike) else s for s in scenarios]
    elif isinstance(scenarios, dict):
        scenarios = {k: os.fspath(v) if isinstance(v, os.PathLike) else v
                     for k, v in scenarios.items()}
    if isinstance(scenarios, list) and all(isinstance(s, str) or s is None for s in scenarios):
        scenarios = {Path(s).stem if s else "nominal": s for s in scenarios}  # named by stems
    if not isinstance(scenarios, dict) or not all(
            isinstance(v, str) or v is None for v in scenarios.values()):
        raise ValueError(f"scenarios must be a mapping name -> file, a list of files or "
                         f"'library', got {scenarios!r}")
    seeds = spec.get("seeds", 1)
    if _is_int(seeds) and 0 <= seeds <= MAX_RUNS:
        seeds = list(range(seeds))
    elif isinstance(seeds, (list, tuple)) and all(_is_int(x) and x >= 0 for x in seeds):
        seeds = [int(x) for x in seeds]
    else:
        raise ValueError(f"seeds must be a count (at most {MAX_RUNS}) or a list of seeds "
                         f"(integers >= 0), got {seeds!r}")
    duration = spec.get("duration_s")
    duration = None if duration is None else check_duration(duration, "duration_s")
    noise = spec.get("noise", True)
    if not isinstance(noise, bool):
        raise ValueError(f"noise must be true or false, got {noise!r}")
    base_ref = spec.get("ampc_config")
    base_path = _resolve(base_ref, spec_dir) if base_ref else config_file("ampc.yaml")
    base_sha = add(base_path.read_text())
    settings = spec.get("settings")
    if settings is not None and not (isinstance(settings, dict)
                                     and isinstance(settings.get("params") or {}, dict)):
        raise ValueError(f"settings must be a mapping with a mapping 'params', got {settings!r}")
    try:
        design, names, points = _design(settings)
    except (TypeError, IndexError, KeyError, OverflowError) as exc:
        raise ValueError(f"settings: a design value is not what it needs to be: {exc}") from None

    prof_sha = {p: add(_profile_text(p, spec_dir)) for p in profiles}
    scen: dict[str, tuple[str | None, str | None]] = {}
    for name, ref in scenarios.items():
        if ref is None:
            scen[str(name)] = (None, None)
        else:
            path = _resolve(str(ref), spec_dir)
            if not path.exists():  # a name of the scenario library (config/scenarios)?
                from dfls_ros.plant.drift import scenarios_dir

                lib = scenarios_dir() / f"{ref}.yaml"
                if Path(str(ref)).suffix == "" and lib.is_file():
                    path = lib
            scen[str(name)] = (str(path), add(_read(path)))

    n_runs = len(profiles) * len(controllers) * len(scen) * len(points) * len(seeds)
    if n_runs > MAX_RUNS:
        raise ValueError(f"the spec expands to {n_runs} runs, more than {MAX_RUNS}")
    runs = []
    for prof, ctl, (sname, (ppath, psha)), (ip, point), seed in itertools.product(
            profiles, controllers, scen.items(), enumerate(points), seeds):
        setting = {
            "controller": ctl, "profile": prof, "profile_sha": prof_sha[prof],
            "scenario": sname, "plant_params": ppath, "plant_params_sha": psha,
            "duration_s": duration, "noise": noise,
            "ampc_base": str(base_ref) if base_ref else None, "ampc_base_sha": base_sha,
            "ampc": _nested(point), "point": ip, "design": {k: point[k] for k in names},
        }
        settings_hash = sha(canonical(setting))[:16]
        run = dict(setting, seed=int(seed), settings_hash=settings_hash)
        run["run_key"] = sha(canonical(run))[:16]
        runs.append(run)
    keys = [r["run_key"] for r in runs]
    if len(set(keys)) != len(keys):
        raise ValueError("the spec lists the same run twice (repeated controller, seed, ...)")
    graph = spec.get("graph") or {}
    if not isinstance(graph, dict):
        graph = {"runs": graph}
    unknown = set(graph) - {"runs", "seed", "compose"}
    if unknown:
        raise ValueError(f"graph: unknown keys {sorted(unknown)}; known runs, seed, compose")
    k, gseed, compose = graph.get("runs") or 0, graph.get("seed") or 0, graph.get("compose", False)
    if not (_is_int(k) and k >= 0 and _is_int(gseed) and isinstance(compose, bool)):
        raise ValueError(f"graph: runs and seed must be integers >= 0 and compose true or "
                         f"false, got {graph!r}")
    if k:
        runs += graph_runs(runs, resources, k, gseed, compose)
    return Campaign(str(spec.get("name", "sweep")), runs, resources, names, design)
