"""The ``dfls-sim`` command line that reproduces one run of a campaign (``dfls-bench
--sim-time`` for a graph run).

A run with a design point (or a non-default base AMPC file) needs its AMPC settings as a file:
:func:`write_configs` writes each distinct merged settings mapping once, as
``OUT/configs/<sha>.yaml``, before the campaign runs; :func:`command` names that file.
"""

from __future__ import annotations

import json
import shlex
from pathlib import Path
from typing import Any

import yaml

from dfls_ros.sweep.keys import ampc_settings, canonical, sha
from dfls_ros.sweep.spec import Campaign

__all__ = ["command", "config_path", "write_configs"]


def _needs_file(settings: dict[str, Any]) -> bool:
    return bool(settings["ampc"]) or settings["ampc_base"] is not None


def config_path(settings: dict[str, Any], out: str | Path) -> Path:
    """Where the run's AMPC settings file is (named by the design point and base file)."""
    name = sha(canonical([settings["ampc_base_sha"], settings["ampc"]]))[:16]
    return Path(out) / "configs" / f"{name}.yaml"


def write_configs(campaign: Campaign, out: str | Path) -> int:
    """Write the AMPC settings files the runs' commands name; returns how many."""
    written = set()
    for r in campaign.runs:
        if not _needs_file(r):
            continue
        path = config_path(r, out)
        if path in written:
            continue
        text = campaign.resources[r["ampc_base_sha"]] or ""
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(yaml.safe_dump(ampc_settings(text, r["ampc"]), sort_keys=False))
        written.add(path)
    return len(written)


def _shown(path: str | Path) -> str:
    """A path as a command shows it: relative to the working directory when inside it."""
    p = Path(path)
    if p.is_absolute():
        try:
            return str(p.relative_to(Path.cwd()))
        except ValueError:
            pass
    return str(path)


def command(settings: dict[str, Any] | str, out: str | Path) -> str:
    """``dfls-sim ... --json -`` for a run's settings (a dict or the row's ``settings_json``);
    ``dfls-bench --sim-time --max-speed ... --json -`` for a graph run."""
    s = json.loads(settings) if isinstance(settings, str) else settings
    if s.get("mode") == "graph":  # the ROS graph in sim time (dfls_ros.sweep.graph)
        from dfls_ros.sweep.graph import bench_argv

        plant = None if s["plant_params"] is None else _shown(s["plant_params"])
        return shlex.join(["dfls-bench", *bench_argv(s, _shown(s["profile"]), plant),
                           "--json", "-"])
    argv = ["dfls-sim", "--profile", _shown(s["profile"]), "--controller", s["controller"],
            "--seed", str(s["seed"])]
    if s["duration_s"] is not None:
        argv += ["--duration", repr(float(s["duration_s"]))]
    if s["plant_params"] is not None:
        argv += ["--plant-params", _shown(s["plant_params"])]
    if _needs_file(s):
        argv += ["--ampc-config", _shown(config_path(s, out))]
    if not s["noise"]:
        argv.append("--no-noise")
    return shlex.join(argv + ["--json", "-"])
