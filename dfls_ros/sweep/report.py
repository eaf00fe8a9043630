"""The campaign report: robustness table, box plots, tuning heat map, worst runs (Markdown).

A run's score is its worst thrust relative error, ``max(|min|, |max|)`` over t >= 2 s (the
metric ``dfls-sim`` reports); a diverged or failed run ranks worst. Graph runs (``--graph``) are
not in the robustness table: they have their own section beside their offline runs.
"""

from __future__ import annotations

import math
import os
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from dfls_ros.plots import pyplot, save_figure
from dfls_ros.sweep.repro import command

__all__ = ["GRAPH_METRICS", "graph_pairs", "score", "write_report"]


def _abs_worst(row: dict[str, Any], key: str) -> float:
    lo, hi = row.get(f"{key}.min"), row.get(f"{key}.max")
    if lo is None or hi is None:
        return math.inf
    return max(abs(lo), abs(hi))


def score(row: dict[str, Any]) -> float:
    """Worst |thrust rel. error| [%] (inf: failed or diverged)."""
    if row.get("error") is not None or row.get("diverged"):
        return math.inf
    return _abs_worst(row, "thrust_rel_err_pct")


def _fmt(x: float | None, spec: str = "+.2f") -> str:
    return "n/a" if x is None or not math.isfinite(x) else format(x, spec)


def _summary(rows: list[dict[str, Any]]) -> list[str]:
    groups: dict[tuple[str, str], list[dict]] = defaultdict(list)
    for r in rows:
        groups[(r["scenario"], r["controller"])].append(r)
    lines = ["| scenario | controller | runs | failed | diverged | thrust rel. err [%] "
             "(min .. max) | median worst thrust [%] | AFR rel. err [%] (min .. max) |",
             "|---|---|---|---|---|---|---|---|"]
    for (scen, ctl), rs in sorted(groups.items()):
        ok = [r for r in rs if r.get("error") is None and not r.get("diverged")]
        fail = sum(r.get("error") is not None for r in rs)
        div = sum(bool(r.get("diverged")) for r in rs)

        def rng(key: str, ok: list[dict] = ok) -> str:
            lo = [r[f"{key}.min"] for r in ok if r.get(f"{key}.min") is not None]
            hi = [r[f"{key}.max"] for r in ok if r.get(f"{key}.max") is not None]
            return f"{_fmt(min(lo))} .. {_fmt(max(hi))}" if lo and hi else "n/a"

        med = float(np.median([score(r) for r in ok])) if ok else None
        lines.append(f"| {scen} | {ctl} | {len(rs)} | {fail} | {div} | "
                     f"{rng('thrust_rel_err_pct')} | {_fmt(med, '.2f')} | "
                     f"{rng('afr_rel_err_pct')} |")
    return lines


def _boxplots(rows: list[dict[str, Any]], path: Path) -> None:
    plt = pyplot()

    scens = sorted({r["scenario"] for r in rows})
    ctls = sorted({r["controller"] for r in rows})
    fig, axes = plt.subplots(2, 1, figsize=(max(8.0, 0.5 * len(scens) * len(ctls) + 3), 8))
    width = 0.8 / max(1, len(ctls))
    for ax, key, label in ((axes[0], "thrust_rel_err_pct", "worst |thrust rel. err| [%]"),
                           (axes[1], "afr_rel_err_pct", "worst |AFR rel. err| [%]")):
        for j, ctl in enumerate(ctls):
            data, pos = [], []
            for i, sc in enumerate(scens):
                v = [_abs_worst(r, key) for r in rows if r["scenario"] == sc
                     and r["controller"] == ctl and r.get("error") is None]
                v = [x for x in v if math.isfinite(x)]
                if v:
                    data.append(v)
                    pos.append(i + (j - (len(ctls) - 1) / 2) * width)
            if data:
                bp = ax.boxplot(data, positions=pos, widths=width * 0.9, patch_artist=True,
                                manage_ticks=False)
                color = plt.cm.tab10(j % 10)
                for b in bp["boxes"]:
                    b.set_facecolor(color)
                ax.plot([], [], color=color, lw=6, label=ctl)
        ax.set_xticks(range(len(scens)))
        ax.set_xticklabels(scens, rotation=30, ha="right", fontsize=8)
        ax.set_yscale("log")
        ax.set_ylabel(label)
        ax.grid(axis="y", alpha=0.3)
    axes[0].legend(fontsize=8, ncol=min(4, len(ctls)))
    axes[0].set_title("per scenario and controller (all seeds and settings)")
    fig.tight_layout()
    save_figure(fig, path, dpi=100)


def _heatmap(rows: list[dict[str, Any]], params: list[str], path: Path) -> bool:
    """Median score over seeds (and scenarios, other parameters) on the first two parameters."""
    if len(params) < 2:
        return False
    plt = pyplot()

    px, py = (f"set.{p}" for p in params[:2])
    xs = sorted({r[px] for r in rows if r.get(px) is not None})
    ys = sorted({r[py] for r in rows if r.get(py) is not None})
    ctls = sorted({r["controller"] for r in rows})
    fig, axes = plt.subplots(1, len(ctls), figsize=(4.5 * len(ctls) + 1, 4), squeeze=False)
    for ax, ctl in zip(axes[0], ctls, strict=True):
        m = np.full((len(ys), len(xs)), np.nan)
        for iy, y in enumerate(ys):
            for ix, x in enumerate(xs):
                v = [score(r) for r in rows if r["controller"] == ctl and r.get(px) == x
                     and r.get(py) == y]
                if v:
                    med = float(np.median(v))
                    m[iy, ix] = med if math.isfinite(med) else np.nan
        im = ax.imshow(m, origin="lower", aspect="auto", cmap="viridis")
        for iy in range(len(ys)):
            for ix in range(len(xs)):
                ax.text(ix, iy, "div" if np.isnan(m[iy, ix]) else f"{m[iy, ix]:.2f}",
                        ha="center", va="center", fontsize=7, color="w")
        ax.set_xticks(range(len(xs)), [str(x) for x in xs])
        ax.set_yticks(range(len(ys)), [str(y) for y in ys])
        ax.set_xlabel(params[0])
        ax.set_ylabel(params[1])
        ax.set_title(f"{ctl}: median worst |thrust err| [%]", fontsize=9)
        fig.colorbar(im, ax=ax)
    fig.tight_layout()
    save_figure(fig, path, dpi=100)
    return True


#: (column, row key, format): the metrics graph mode compares
GRAPH_METRICS = (("worst thrust [%]", "thrust_rel_err_pct", ".2f"),
                 ("worst AFR [%]", "afr_rel_err_pct", ".2f"),
                 ("thrust RMSE [kgf]", "thrust_rmse_kgf", ".3f"),
                 ("AFR RMSE", "afr_rmse", ".4f"))


def _metric(row: dict[str, Any], key: str) -> float:
    if row.get("error") is not None:
        return math.nan
    if key.endswith("_pct"):
        return _abs_worst(row, key)
    v = row.get(key)
    return math.nan if v is None else float(v)


def graph_pairs(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Each graph run beside its offline run: {key: (offline, graph, graph - offline)} for the
    metrics of :data:`GRAPH_METRICS` (NaN where a run failed or its pair is missing)."""
    by_key = {r["run_key"]: r for r in rows}
    out = []
    graph = [r for r in rows if r.get("mode") == "graph"]
    for g in sorted(graph, key=lambda r: (str(r["scenario"]), str(r["controller"]),
                                          int(r["seed"]), r["run_key"])):
        off = by_key.get(g.get("offline_key"), {"error": "no offline run in the table"})
        pair: dict[str, Any] = {"graph": g, "offline": off}
        for _, key, _ in GRAPH_METRICS:
            a, b = _metric(off, key), _metric(g, key)
            pair[key] = (a, b, b - a)
        out.append(pair)
    return out


def _graph_section(graph: list[dict[str, Any]], offline: list[dict[str, Any]],
                   campaign_dir: str | Path) -> list[str]:
    pairs = graph_pairs(graph + offline)
    head = " | ".join(f"{c}: offline / graph / diff" for c, _, _ in GRAPH_METRICS)
    lines = [f"## Graph vs offline ({len(graph)} sampled runs)", "",
             "Each sampled run again through the ROS graph in sim time (`dfls-bench --sim-time "
             "--max-speed`, every node its own process, the errors from the bag at 20 Hz) "
             "beside its offline `dfls-sim` run; diff = graph - offline. Not bit-identical: "
             "the graph's sensors sample at 20 Hz on their own noise streams (plus speed and "
             "torque noise), so the runs differ by about one noise realisation.", "",
             f"| scenario | controller | seed | {head} | lockstep | error |",
             "|---|---|---|" + "---|" * len(GRAPH_METRICS) + "---|---|"]
    for p in pairs:
        g = p["graph"]
        cells = [" / ".join(_fmt(x, f) if i < 2 else _fmt(x, "+" + f)
                            for i, x in enumerate(p[key])) for _, key, f in GRAPH_METRICS]
        ls = ("n/a" if g.get("lockstep.repeatable") is None else
              "repeatable" if g["lockstep.repeatable"] else "NOT repeatable")
        err = (g.get("error") or ("diverged" if g.get("diverged") else "")).replace("|", "/")
        lines.append(f"| {g['scenario']} | {g['controller']} | {g['seed']} | "
                     + " | ".join(cells) + f" | {ls} | {err[:200]} |")
    ok = [p for p in pairs if all(math.isfinite(p[k][2]) for _, k, _ in GRAPH_METRICS)]
    lines.append("")
    if ok:
        lines.append(f"Largest |diff| over the {len(ok)} runs with both results: " + ", ".join(
            f"{c} {_fmt(max(abs(p[k][2]) for p in ok), f)}" for c, k, f in GRAPH_METRICS)
            + ".")
    lines += ["", "Reproduce a graph run: "
              f"`{command(pairs[0]['graph']['settings_json'], campaign_dir)}` (the first row)."
              if pairs else "", ""]
    return lines


def write_report(rows: list[dict[str, Any]], md_path: str | Path, fig_dir: str | Path,
                 campaign_dir: str | Path, params: list[str] | None = None,
                 title: str = "sweep", worst: int = 10, prefix: str = "sweep_",
                 preamble: str = "") -> Path:
    """Write the Markdown report and its figures; returns the report's path."""
    md_path, fig_dir = Path(md_path), Path(fig_dir)
    fig_dir.mkdir(parents=True, exist_ok=True)
    md_path.parent.mkdir(parents=True, exist_ok=True)

    def rel(p: Path) -> str:
        return os.path.relpath(p, md_path.parent)

    graph = [r for r in rows if r.get("mode") == "graph"]
    rows = [r for r in rows if r.get("mode") != "graph"]  # the offline runs
    n_fail = sum(r.get("error") is not None for r in rows)
    n_div = sum(bool(r.get("diverged")) for r in rows)
    walls = [r["wall_s"] for r in rows if r.get("wall_s") is not None]
    lines = [f"# {title}", "", preamble, "" if preamble else "",
             f"{len(rows)} runs, {n_fail} failed, {n_div} diverged; run wall time "
             f"median {_fmt(float(np.median(walls)) if walls else None, '.3f')} s."
             + (f" {len(graph)} of them also through the ROS graph (below)." if graph else ""),
             "", "## Robustness table", "", *_summary(rows), ""]
    if graph:
        lines += _graph_section(graph, rows, campaign_dir)
    box = fig_dir / f"{prefix}boxplots.png"
    _boxplots(rows, box)
    lines += ["## Spread per scenario and controller", "", f"![box plots]({rel(box)})", ""]
    heat = fig_dir / f"{prefix}heatmap.png"
    if params and _heatmap(rows, params, heat):
        lines += ["## Tuning grid", "", f"![heat map]({rel(heat)})", ""]
    def table(title: str, sel: list[dict[str, Any]]) -> list[str]:
        out = [title, "", "| scenario | controller | seed | settings | worst thrust [%] | "
               "error | reproduce |", "|---|---|---|---|---|---|---|"]
        for r in sel:
            design = ", ".join(f"{k[4:]}={r[k]}" for k in sorted(r)
                               if k.startswith("set.")) or "-"
            err = (r.get("error") or ("diverged" if r.get("diverged") else "")).replace("|", "/")
            out.append(f"| {r['scenario']} | {r['controller']} | {r['seed']} | {design} | "
                       f"{_fmt(_abs_worst(r, 'thrust_rel_err_pct'), '.2f')} | {err} | "
                       f"`{command(r['settings_json'], campaign_dir)}` |")
        return out + [""]

    ran = [r for r in rows if r.get("error") is None]
    ranked = sorted(ran, key=lambda r: (not r.get("diverged"),
                                        -_abs_worst(r, "thrust_rel_err_pct"), r["run_key"]))
    lines += table(f"## Worst {min(worst, len(ranked))} runs (diverged first)", ranked[:worst])
    failed = sorted((r for r in rows if r.get("error") is not None), key=lambda r: r["run_key"])
    if failed:
        lines += table(f"## Failed runs ({len(failed)}, the first {min(worst, len(failed))})",
                       failed[:worst])
    md_path.write_text("\n".join(lines) + "\n")
    return md_path
