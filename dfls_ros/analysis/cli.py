"""``dfls-analyze``: metrics, figures and a report of one recorded run, or two side by side.

::

    dfls-analyze BAG [BAG2] [--json PATH|-] [--out DIR] [--t-skip S] [--label A [B]]

``BAG`` is a bag directory (``metadata.yaml`` + ``.mcap``) or one ``.mcap`` file that follows the
bench interface contract. The JSON (strict: ``null`` for a missing number; one object for one
bag, a list of two for two bags, in command-line order) holds the run's metrics first, as
``dfls-bench`` summarised the run (on the true plant output when the bag holds the simulator's
truth: the same keys and values as the run's ``summary.json``), and the metrics of the measured
signals (the keys of ``dfls-sim --json``) as the block ``measured``; figures (``tracking.png``,
``timing.png``) and ``report.md`` go to ``--out`` (default ``<BAG name>_analysis/`` in the
current directory, not written when only ``--json -`` is asked for). Exit status 2 with a
message naming the problem when a bag is missing, unreadable or lacks the contract topics; a
damaged but partly readable bag is analysed with a warning that says what was recovered.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import Any

__all__ = ["main"]


def _summary(label: str, m: dict[str, Any]) -> str:
    def f(v: Any, spec: str) -> str:
        return "n/a" if v is None or (isinstance(v, float) and v != v) else format(v, spec)

    def block(b: dict[str, Any]) -> str:
        return (f"thrust err {f(b['thrust_rel_err_pct']['min'], '+.2f')} .. "
                f"{f(b['thrust_rel_err_pct']['max'], '+.2f')} %, lambda err "
                f"{f(b['afr_rel_err_pct']['min'], '+.2f')} .. "
                f"{f(b['afr_rel_err_pct']['max'], '+.2f')} %, thrust RMSE "
                f"{f(b['thrust_rmse_kgf'], '.3f')} kgf")

    lines = []
    if "measured" in m:
        lines.append(f"{label}: {m['outputs']}: {block(m)}, solve p99 "
                     f"{f(m['step_ms']['p99'], '.2f')} ms, fallbacks {m['fallbacks']}, "
                     f"diverged {m['diverged']}")
        lines.append(f"{label}: measured signals: {block(m['measured'])}")
    else:
        lines.append(f"{label}: measured signals: {block(m)}, solve p99 "
                     f"{f(m['step_ms']['p99'], '.2f')} ms, fallbacks {m['fallbacks']}, "
                     f"diverged {m['diverged']}")
    return "\n".join(lines)


def _default_out(bag: Path) -> Path:
    name = bag.resolve().name
    if name.endswith(".mcap"):
        name = name[:-5]
    return Path.cwd() / f"{name}_analysis"


def main(argv: list[str] | None = None) -> int:
    """CLI entry point (``dfls-analyze``); returns the exit status."""
    ap = argparse.ArgumentParser(prog="dfls-analyze", description=__doc__.split("\n\n")[0])
    ap.add_argument("bag", type=Path, help="bag directory or .mcap file")
    ap.add_argument("bag2", type=Path, nargs="?", default=None,
                    help="second bag, compared side by side (e.g. linear MPC)")
    ap.add_argument("--json", default=None, metavar="PATH|-",
                    help="write the metrics JSON here ('-' = stdout)")
    ap.add_argument("--out", type=Path, default=None, metavar="DIR",
                    help="directory for figures and report.md")
    ap.add_argument("--t-skip", type=float, default=2.0, metavar="S",
                    help="samples before S seconds after the profile start are not scored "
                         "(default 2, as dfls-sim)")
    ap.add_argument("--label", nargs="+", default=None, metavar="NAME",
                    help="legend/table names of the bags (default: controller + bag name)")
    a = ap.parse_args(argv)

    from dfls_ros.analysis.extract import AnalysisError
    from dfls_ros.analysis.report import analyze, write_report
    from dfls_ros.interface import InterfaceError, load_interface
    from dfls_ros.metrics import dumps_strict

    # we print the reader's recovery report ourselves (once, with the bag's name)
    logging.getLogger("dfls_ros.bag").addHandler(logging.NullHandler())
    bags = [a.bag] + ([a.bag2] if a.bag2 is not None else [])
    labels = list(a.label or [])
    if len(labels) > len(bags):
        ap.error(f"--label: {len(labels)} names for {len(bags)} bag(s)")
    log = sys.stderr if a.json == "-" else sys.stdout
    try:
        itf = load_interface()
        analyses = []
        for i, bag in enumerate(bags):
            an = analyze(bag, t_skip=a.t_skip, label=labels[i] if i < len(labels) else None,
                         interface=itf)
            analyses.append(an)
            for w in an.signals.warnings:
                print(f"dfls-analyze: warning: {w}", file=sys.stderr)
    except (AnalysisError, InterfaceError) as exc:
        print(f"dfls-analyze: error: {exc}", file=sys.stderr)
        return 2
    if len(analyses) == 2 and analyses[0].label == analyses[1].label:
        for i, an in enumerate(analyses):
            an.signals.label = f"{an.signals.label} [{i + 1}]"

    metrics: Any = analyses[0].metrics if len(analyses) == 1 else [x.metrics for x in analyses]
    text = dumps_strict(metrics)
    if a.json == "-":
        print(text)
    elif a.json is not None:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(text + "\n", encoding="utf-8")
    for an in analyses:
        print(_summary(an.label, an.metrics), file=log)
    if a.out is not None or a.json is None:
        out = a.out if a.out is not None else _default_out(a.bag)
        try:
            paths = write_report(analyses, out, t_skip=a.t_skip)
        except OSError as exc:
            print(f"dfls-analyze: error: cannot write the report to {out}: {exc}",
                  file=sys.stderr)
            return 2
        print(f"report: {paths['report']}", file=log)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
