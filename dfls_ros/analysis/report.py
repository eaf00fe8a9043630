"""Metrics, figures and a Markdown report of one bag or two bags side by side.

Entry points: :func:`analyze` (bag -> :class:`Analysis`: signals + metrics), :func:`bag_metrics`,
:func:`plot_tracking` / :func:`plot_timing` (figures like the paper's figs. 23-26),
:func:`markdown_report`, :func:`write_report` (everything into one directory).

The metrics are :func:`dfls_ros.metrics.tracking_metrics` (the implementation ``dfls-sim`` uses)
on the bag's time-aligned signals, plus the same extra keys as ``dfls-sim --json``
(``step_cpu_ms``, ``profile``, ``controller``, ``seed``, ``duration_s``, ``controller_stats``), so
a bench run and the offline study compare key for key. One difference in meaning: ``dfls-sim``
scores the *true* plant output, a bag only holds the *measured* thrust and lambda (what a real
bench gives), so sensor noise is part of the bag's errors.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from dfls_ros.analysis.extract import BagSignals, extract_bag
from dfls_ros.metrics import percentiles_ms, run_metrics, tracking_metrics
from dfls_ros.plots import pyplot, save_figure
from dfls_ros.units import KGF, RPM_PER_RAD_S

__all__ = ["MEASURED_NOTE", "Analysis", "analyze", "bag_metrics", "markdown_report",
           "plot_timing", "plot_tracking", "run_block", "write_report"]

MEASURED_NOTE = (
    "The **measured** block is computed on the measured thrust (force meter) and lambda "
    "(wide-band sensor) recorded in the bag, which is all a real bench gives, so sensor noise "
    "enters these errors (in `dfls-sim` about 0.375 kgf and 0.00145 lambda, 1 sigma) and they "
    "read wider than the true-output errors of the same closed loop. Definitions and keys are "
    "those of `dfls-sim --json` (`dfls_ros.metrics.tracking_metrics`).")
RUN_NOTE = (
    "The **run** block is `dfls_ros.metrics.run_metrics`, the function behind the "
    "`dfls-bench` summary, on the bag's stamped signals: the true plant output when the bag "
    "holds the simulator's truth (`/dfls/sim/truth`, `/dfls/sim/thrust_truth`), against the "
    "run's profile; it equals the run's `summary.json`.")


@dataclass
class Analysis:
    """One analysed bag."""

    signals: BagSignals
    metrics: dict[str, Any]

    @property
    def label(self) -> str:
        return self.signals.label


def _meta_value(meta: dict[str, str], *keys: str) -> str | None:
    for k in keys:
        v = meta.get(k)
        if v not in (None, ""):
            return str(v)
    return None


def _run_info(sig: BagSignals) -> dict[str, Any]:
    meta = sig.run_metadata
    seed_text = _meta_value(meta, "seed")
    try:
        seed: int | None = int(seed_text) if seed_text is not None else None
    except ValueError:
        seed = None
    return {"profile": _meta_value(meta, "profile", "profile_name"),
            "controller": _meta_value(meta, "controller", "controller_name"),
            "seed": seed}


def bag_metrics(sig: BagSignals, t_skip: float = 2.0) -> dict[str, Any]:
    """The ``dfls-sim --json`` dictionary for a bag's **measured** signals (the block
    ``measured`` of :func:`analyze`'s metrics)."""
    m = tracking_metrics(sig.t, sig.reference, sig.output, sig.inputs, step_s=sig.solve_s,
                         fallbacks=sig.fallbacks, t_skip=t_skip)
    m["step_cpu_ms"] = percentiles_ms(sig.solve_cpu_s)
    m.update(_run_info(sig), duration_s=float(sig.t[-1]) if sig.t.size else 0.0,
             controller_stats=dict(sig.controller_diag))
    return m


def run_block(sig: BagSignals, t_skip: float = 2.0) -> dict[str, Any] | None:
    """The run's metrics as ``dfls-bench`` summarised them (:func:`run_metrics` on the bag's
    stamped truth, else measurements, against the run's profile), with ``profile``,
    ``controller``, ``seed``, ``duration_s`` and ``mode``; None (and a warning) if the bag
    has no sample in the run's span."""
    try:
        m = run_metrics(sig.run, sig.reference_fn, sig.t0_ns, sig.duration_s, sig.sim_time,
                        t_skip=t_skip)
    except ValueError as exc:
        sig.warnings.append(f"no run metrics: {exc}")
        return None
    mode = sig.run_metadata.get("mode") or ("sim_time" if sig.sim_time else "real_time")
    m.update(_run_info(sig), duration_s=sig.duration_s, mode=mode)
    return m


def analyze(path: str | Path, t_skip: float = 2.0, label: str | None = None,
            interface: Any = None) -> Analysis:
    """Extract a bag and compute its metrics (raises :class:`AnalysisError`).

    ``metrics``: the run's metrics first (:func:`run_block`: on the true plant output when
    the bag holds the simulator's truth, equal to the ``dfls-bench`` summary of the run), with
    the measured-signal metrics (:func:`bag_metrics`) as the block ``measured``; a bag
    without a scoreable run span has the measured metrics only."""
    sig = extract_bag(path, interface=interface, label=label)
    measured = bag_metrics(sig, t_skip)
    run = run_block(sig, t_skip)
    return Analysis(sig, measured if run is None else {**run, "measured": measured})


# ------------------------------------------------------------------------ figures
def _rel_err(y: np.ndarray, r: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore", divide="ignore"):
        return 100.0 * (y - r) / r


def plot_tracking(analyses: Sequence[Analysis], path: str | Path, t_skip: float = 2.0,
                  title: str | None = None) -> Path:
    """Paper-style figure: thrust and lambda tracking with relative errors, TPS and fuel
    (commanded solid, measured dashed), engine speed and torque; kgf / % / g/s / rpm axes."""
    plt = pyplot()

    fig, ax = plt.subplots(4, 2, figsize=(12, 11), sharex=True)
    for i, a in enumerate(analyses):
        s, c, lab = a.signals, f"C{i}", a.label
        t = s.t
        ref_style = dict(color="k" if i == 0 else "0.45", ls="--" if i == 0 else ":", lw=1.1)
        ref_lab = "reference" if len(analyses) == 1 else f"reference ({lab})"
        ax[0, 0].plot(t, s.get("thrust_ref") / KGF, label=ref_lab, **ref_style)
        ax[0, 0].plot(t, s.get("thrust") / KGF, color=c, lw=1, label=f"{lab} (measured)")
        ax[1, 0].plot(t, s.get("lambda_ref"), label=ref_lab, **ref_style)
        ax[1, 0].plot(t, s.get("lambda"), color=c, lw=1, label=f"{lab} (measured)")
        if "thrust_true" in s.signals:  # the simulator's true outputs
            ax[0, 0].plot(t, s.get("thrust_true") / KGF, color=c, lw=1.4, alpha=0.6,
                          label=f"{lab} (true)")
            ax[1, 0].plot(t, s.get("lambda_true"), color=c, lw=1.4, alpha=0.6,
                          label=f"{lab} (true)")
        e_t = _rel_err(s.get("thrust"), s.get("thrust_ref"))
        e_t[s.get("thrust_ref") < KGF] = np.nan  # as the metrics: no rel. error below 1 kgf
        ax[0, 1].plot(t, e_t, color=c, lw=0.8, label=lab)
        ax[1, 1].plot(t, _rel_err(s.get("lambda"), s.get("lambda_ref")), color=c, lw=0.8,
                      label=lab)
        ax[2, 0].plot(t, 100 * s.get("throttle_cmd"), color=c, lw=1, label=f"{lab} command")
        ax[2, 0].plot(t, 100 * s.get("throttle_actual"), color=c, lw=0.8, ls="--",
                      label=f"{lab} measured")
        ax[2, 1].plot(t, 1e3 * s.get("fuel_flow_cmd"), color=c, lw=1, label=f"{lab} command")
        ax[2, 1].plot(t, 1e3 * s.get("fuel_flow_actual"), color=c, lw=0.8, ls="--",
                      label=f"{lab} measured")
        ax[3, 0].plot(t, s.get("engine_speed") * RPM_PER_RAD_S, color=c, lw=1, label=lab)
        ax[3, 1].plot(t, s.get("engine_torque"), color=c, lw=1, label=lab)
    for a in (ax[0, 1], ax[1, 1]):
        a.axhline(0, color="k", lw=0.5)
        a.axvspan(min(0.0, t_skip), t_skip, color="0.9", label=f"t < {t_skip:g} s (not scored)")
    ax[0, 0].set_ylabel("thrust [kgf]")
    ax[0, 1].set_ylabel("thrust rel. error [%]")
    ax[1, 0].set_ylabel("lambda [-]")
    ax[1, 1].set_ylabel("lambda rel. error [%]")
    ax[2, 0].set_ylabel("throttle TPS [%]")
    ax[2, 1].set_ylabel("fuel flow [g/s]")
    ax[3, 0].set_ylabel("engine speed [rpm]")
    ax[3, 1].set_ylabel("engine torque [N.m]")
    for a in ax[3]:
        a.set_xlabel("time [s]")
    for a in ax.flat:
        a.grid(True, lw=0.3)
        a.legend(fontsize=6, loc="best")
    fig.suptitle(title or "dfls-analyze: " + " vs ".join(a.label for a in analyses))
    fig.tight_layout()
    return save_figure(fig, path)


def plot_timing(analyses: Sequence[Analysis], path: str | Path) -> Path | None:
    """Controller compute time per diagnostics entry over time and its distribution [ms];
    None (no file) if no bag has any."""
    if not any(np.isfinite(a.signals.solve_s).any() for a in analyses if a.signals.solve_s.size):
        return None
    plt = pyplot()

    fig, ax = plt.subplots(1, 2, figsize=(11, 3.5))
    for i, a in enumerate(analyses):
        ms = a.signals.solve_s * 1e3
        ok = np.isfinite(ms)
        if not ok.any():
            continue
        ax[0].plot(a.signals.solve_t[ok], ms[ok], ".", ms=2, color=f"C{i}", label=a.label)
        ax[1].hist(ms[ok], bins=40, histtype="step", color=f"C{i}", label=a.label)
    ax[0].set_xlabel("time [s]")
    ax[0].set_ylabel("QP solve time [ms]")
    ax[1].set_xlabel("QP solve time [ms]")
    ax[1].set_ylabel("count")
    for a in ax:
        a.grid(True, lw=0.3)
        a.legend(fontsize=7)
    fig.tight_layout()
    return save_figure(fig, path)


# ------------------------------------------------------------------------ Markdown
def _fmt(v: Any, spec: str = ".3f") -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return "NaN" if math.isnan(v) else format(v, spec)
    return str(v)


def _metric_rows(ms: Sequence[dict[str, Any] | None]) -> list[str]:
    """Table rows of metric blocks side by side (None: '-')."""
    def cells(get: Any) -> list[str]:
        return [get(m) if m is not None else "-" for m in ms]

    return [
        _row("thrust rel. error min [%]",
             cells(lambda m: _fmt(m["thrust_rel_err_pct"]["min"], "+.2f"))),
        _row("thrust rel. error max [%]",
             cells(lambda m: _fmt(m["thrust_rel_err_pct"]["max"], "+.2f"))),
        _row("lambda rel. error min [%]",
             cells(lambda m: _fmt(m["afr_rel_err_pct"]["min"], "+.2f"))),
        _row("lambda rel. error max [%]",
             cells(lambda m: _fmt(m["afr_rel_err_pct"]["max"], "+.2f"))),
        _row("thrust RMSE [kgf]", cells(lambda m: _fmt(m["thrust_rmse_kgf"]))),
        _row("lambda RMSE [-]", cells(lambda m: _fmt(m["afr_rmse"], ".4f"))),
        _row("diverged", cells(lambda m: _fmt(m["diverged"]))),
        _row("QP solve p50 / p99 / max [ms]", cells(lambda m: " / ".join(
            _fmt(m["step_ms"][k], ".2f") for k in ("p50", "p99", "max")))),
        _row("fallbacks", cells(lambda m: str(m["fallbacks"]))),
        _row("max constraint violation [range fraction]",
             cells(lambda m: _fmt(m["constraint_violation_max"], ".4f"))),
        _row("scored samples", cells(lambda m: str(m["n_samples"]))),
    ]


def _row(name: str, cells: Sequence[str]) -> str:
    return "| " + " | ".join([name, *cells]) + " |"


def _md_escape(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", "<br>")


def markdown_report(analyses: Sequence[Analysis], figures: Sequence[Path] = (),
                    base: Path | None = None) -> str:
    """The Markdown report (runs, metrics side by side, topics, warnings, figures)."""
    from dfls_ros import __version__ as version

    labels = [a.label for a in analyses]
    head = _row("", labels)
    sep = "|" + "---|" * (len(analyses) + 1)
    ms = [a.metrics for a in analyses]
    ss = [a.signals for a in analyses]
    lines = [
        "# dfls-analyze report",
        "",
        f"Generated {datetime.now(UTC).strftime('%Y-%m-%d %H:%M UTC')} by `dfls-analyze` "
        f"(dfls_ros {version}).",
        "",
        "## Runs",
        "",
        head, sep,
        _row("bag", [f"`{s.path}`" for s in ss]),
        _row("profile", [_fmt(m["profile"]) for m in ms]),
        _row("controller", [_fmt(m["controller"]) for m in ms]),
        _row("seed", [_fmt(m["seed"]) for m in ms]),
        _row("analysed span [s]", [f"{s.t[0]:.2f} .. {s.t[-1]:.2f}" for s in ss]),
        _row("grid samples (thrust)", [str(s.t.size) for s in ss]),
        _row("inputs in the metrics", [
            {"command": "commands in force", "actuators": "measured actuators",
             "": "none"}[s.inputs_source] for s in ss]),
        _row("bag integrity", [_md_escape("DAMAGED: " + s.recovery) if s.recovery else "intact"
                               for s in ss]),
        _row("reference", [_md_escape(s.profile_note) for s in ss]),
        "",
    ]
    runs = [a.metrics if "measured" in a.metrics else None for a in analyses]
    meas = [a.metrics.get("measured", a.metrics) for a in analyses]
    if any(r is not None for r in runs):
        lines += [f"## Run metrics (t >= {ms[0]['t_skip_s']:g} s)", "", f"> {RUN_NOTE}", "",
                  head, sep,
                  _row("scored on", [_fmt(r["outputs"]) if r else "-" for r in runs]),
                  *_metric_rows(runs), ""]
    lines += [f"## Measured-signal metrics (t >= {ms[0]['t_skip_s']:g} s)", "",
              f"> {MEASURED_NOTE}", "", head, sep, *_metric_rows(meas),
              _row("controller diagnostics", [_md_escape(", ".join(
                  f"{k}: {v}" for k, v in m["controller_stats"].items())) for m in meas]),
              ""]
    if figures:
        lines += ["## Figures", ""]
        for f in figures:
            rel = f.relative_to(base) if base is not None and f.is_relative_to(base) else f
            lines += [f"![{f.stem}]({rel.as_posix()})", ""]
    lines += ["## Topics", ""]
    for s in ss:
        lines += [f"**{s.label}**", "",
                  "| topic | type | messages | rate [Hz] | max gap [s] | decode errors |",
                  "|---|---|---|---|---|---|"]
        for st in s.topics.values():
            lines.append(f"| `{st.topic}` | {st.type} | {st.count} | {_fmt(st.rate_hz, '.1f')} "
                         f"| {_fmt(st.max_gap_s, '.3f')} | {st.decode_errors} |")
        lines.append("")
    warn = [(s.label, w) for s in ss for w in s.warnings]
    if warn:
        lines += ["## Warnings", ""]
        lines += [f"- {lab}: {_md_escape(w)}" for lab, w in warn]
        lines.append("")
    return "\n".join(lines)


def write_report(analyses: Sequence[Analysis], out_dir: str | Path,
                 t_skip: float = 2.0, figures: bool = True) -> dict[str, Path]:
    """Write ``tracking.png``, ``timing.png`` (if compute times exist) and ``report.md``
    (``figures=False``: the report only; the figures take ~3 s of CPU, mostly matplotlib)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths: dict[str, Path] = {}
    if figures:
        paths["tracking"] = plot_tracking(analyses, out / "tracking.png", t_skip=t_skip)
        timing = plot_timing(analyses, out / "timing.png")
        if timing is not None:
            paths["timing"] = timing
    report = out / "report.md"
    report.write_text(markdown_report(analyses, list(paths.values()), base=out) + "\n",
                      encoding="utf-8")
    paths["report"] = report
    return paths
