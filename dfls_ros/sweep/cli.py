"""``dfls-sweep``: run a campaign of offline closed loops on Dask, write its table and report.

    dfls-sweep SPEC.yaml [--out DIR] [--scheduler tcp://HOST:8786 | --workers N]
    dfls-sweep --controllers ampc,linear-mpc --plant-params nominal a.yaml --seeds 10 \\
               --grid mpc.nc=3,5,8 --grid mpc.xi=0.1,0.25,0.5 --duration 10
    dfls-sweep SPEC.yaml --graph 8     # + 8 sampled runs through the ROS graph (sim time)

Flags override the spec's keys (see :mod:`dfls_ros.sweep.spec`). The table is
``OUT/results.parquet`` (one row per run; while running, ``OUT/parts/``); the report
``OUT/report.md`` with ``OUT/figures/``. A restarted campaign skips the runs in the table.
Prints a strict JSON summary on stdout.
"""

from __future__ import annotations

import argparse
import signal
import sys
from pathlib import Path
from typing import Any

import yaml

__all__ = ["main"]


def _grid_values(text: str) -> list[Any]:
    if text.strip().startswith("["):
        vals = yaml.safe_load(text)
        return vals if isinstance(vals, list) else [vals]
    return [yaml.safe_load(v) for v in text.split(",")]


def _apply_flags(spec: dict[str, Any], a: argparse.Namespace) -> dict[str, Any]:
    spec = dict(spec)
    if a.name:
        spec["name"] = a.name
    if a.controllers:
        spec["controllers"] = [c for c in a.controllers.split(",") if c]
    if a.profiles:
        spec["profiles"] = [p for p in a.profiles.split(",") if p]
    if a.plant_params:
        spec["scenarios"] = {("nominal" if f == "nominal" else Path(f).stem):
                             (None if f == "nominal" else f) for f in a.plant_params}
    if a.seeds is not None:
        spec["seeds"] = a.seeds
    if a.duration is not None:
        spec["duration_s"] = a.duration
    if a.no_noise:
        spec["noise"] = False
    if a.ampc_config:
        spec["ampc_config"] = a.ampc_config
    if a.grid:
        params = {}
        for g in a.grid:
            key, sep, vals = g.partition("=")
            if not sep:
                raise ValueError(f"--grid needs KEY=v1,v2,..., got {g!r}")
            params[key.strip()] = _grid_values(vals)
        spec["settings"] = {"design": "grid", "params": params}
    if a.graph is not None or a.graph_seed is not None or a.graph_compose:
        graph = spec.get("graph") or {}
        graph = dict(graph) if isinstance(graph, dict) else {"runs": graph}
        if a.graph is not None:
            graph["runs"] = a.graph
        if a.graph_seed is not None:
            graph["seed"] = a.graph_seed
        if a.graph_compose:
            graph["compose"] = True
        spec["graph"] = graph
    if a.random is not None:
        settings = dict(spec.get("settings") or {})
        settings.update(design="random", n=a.random, seed=a.design_seed)
        spec["settings"] = settings
    return spec


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="dfls-sweep", description=__doc__.split("\n\n")[0])
    ap.add_argument("spec", nargs="?", help="campaign spec YAML (optional with flags)")
    ap.add_argument("--out", help="campaign folder (default sweeps/<name>)")
    ap.add_argument("--name", help="campaign name (default the spec's, else 'sweep')")
    ap.add_argument("--controllers", help="comma-separated controller names")
    ap.add_argument("--profiles", help="comma-separated profile names or YAML files")
    ap.add_argument("--plant-params", nargs="+", metavar="FILE",
                    help="scenarios: plant-parameter override files ('nominal' = none)")
    ap.add_argument("--seeds", type=int, help="seeds 0 .. N-1")
    ap.add_argument("--duration", type=float, help="[s] per run, default each profile's")
    ap.add_argument("--no-noise", action="store_true", help="noise-free measurements")
    ap.add_argument("--ampc-config", help="base AMPC settings file (default config/ampc.yaml)")
    ap.add_argument("--grid", action="append", metavar="KEY=V1,V2",
                    help="tuning grid over a dotted AMPC key (repeat for more keys)")
    ap.add_argument("--random", type=int, metavar="N",
                    help="N seeded random design points over the spec's settings.params")
    ap.add_argument("--design-seed", type=int, default=0, help="seed of the random design")
    ap.add_argument("--graph", type=int, metavar="K",
                    help="also run K seeded samples of the runs through the ROS graph in sim "
                         "time (dfls-bench --sim-time --max-speed), mode 'graph' in the table")
    ap.add_argument("--graph-seed", type=int, help="seed of the graph sample (default 0)")
    ap.add_argument("--graph-compose", action="store_true",
                    help="graph runs with dfls-bench --compose (the nodes in one process)")
    ap.add_argument("--scheduler", help="run on this Dask scheduler (tcp://HOST:8786)")
    ap.add_argument("--workers", type=int, help="LocalCluster worker processes (default cores)")
    ap.add_argument("--batch-size", type=int, help="runs per task (default ~4 tasks/worker)")
    ap.add_argument("--retry-failed", action="store_true", help="re-run the failed runs")
    ap.add_argument("--no-report", action="store_true", help="write the table only")
    ap.add_argument("--report-only", action="store_true",
                    help="(re)write the report from the table in --out, run nothing")
    ap.add_argument("--report", help="report path (default OUT/report.md)")
    ap.add_argument("--figures", help="figure folder (default OUT/figures)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    return ap


def _sigterm(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt  # the same clean stop as Ctrl-C: parts written so far stay


def main(argv: list[str] | None = None) -> int:
    """CLI entry point (``dfls-sweep``)."""
    from dfls_ros.metrics import dumps_strict
    from dfls_ros.sweep import engine, report, repro, store
    from dfls_ros.sweep.spec import build_campaign, load_spec

    a = _parser().parse_args(argv)
    try:
        spec = _apply_flags(load_spec(a.spec), a)
        campaign = build_campaign(spec)
    except (OSError, ValueError, yaml.YAMLError) as exc:
        print(f"dfls-sweep: error: {exc}", file=sys.stderr)
        return 2
    out = Path(a.out or Path("sweeps") / campaign.name)
    summary: dict[str, Any] = {"campaign": campaign.name, "out": str(out)}
    if not a.report_only:
        repro.write_configs(campaign, out)
        signal.signal(signal.SIGTERM, _sigterm)
        try:
            with engine.dask_client(a.scheduler, a.workers) as client:
                summary.update(engine.run_campaign(campaign, out, client, a.batch_size,
                                                   a.retry_failed, not a.no_progress))
        except KeyboardInterrupt:
            print("dfls-sweep: interrupted; a restart skips the runs written so far",
                  file=sys.stderr)
            return 130
        except OSError as exc:  # e.g. no scheduler at that address
            print(f"dfls-sweep: error: {exc}", file=sys.stderr)
            return 2
        summary["table"] = str(store.compact(out))
    table = store.read_table(out)
    if table is None:
        print(f"dfls-sweep: error: no results in {out}", file=sys.stderr)
        return 2
    keys = {r["run_key"] for r in campaign.runs}
    rows = [r for r in table.to_pylist() if r["run_key"] in keys]
    if not rows:  # e.g. --report-only after a file the runs read changed (new run keys)
        print(f"dfls-sweep: error: none of this campaign's runs is in {out} (a file the runs "
              f"read, e.g. config/ampc.yaml, changed since: the run keys hash its text)",
              file=sys.stderr)
        return 2
    summary.update(rows=len(rows), failed_rows=sum(r["error"] is not None for r in rows),
                   graph_rows=sum(r.get("mode") == "graph" for r in rows))
    if not a.no_report:
        md = report.write_report(rows, a.report or out / "report.md",
                                 a.figures or out / "figures", out,
                                 params=campaign.design_params, title=f"dfls-sweep: "
                                 f"{campaign.name}")
        summary["report"] = str(md)
    print(dumps_strict(summary))
    return 0 if summary["rows"] == len(campaign.runs) else 1


if __name__ == "__main__":
    raise SystemExit(main())
