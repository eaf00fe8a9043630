"""Reports of a conformance run: the stdout table, strict JSON and Markdown."""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from typing import Any

from dfls_ros.conformance.clauses import CLAUSES, VERDICTS, Result, mandatory_failures
from dfls_ros.metrics import dumps_strict


def document(results: Sequence[Result], meta: dict[str, Any]) -> dict[str, Any]:
    """The report as a JSON-able mapping (strict: no NaN)."""
    counts = Counter(r.verdict for r in results)
    failed = mandatory_failures(results)
    return {
        "tool": "dfls-conformance",
        **meta,
        "verdict": "fail" if failed else "pass",
        "counts": {v: counts.get(v, 0) for v in VERDICTS},
        "mandatory_failures": [f"{r.clause} {r.subject}".strip() for r in failed],
        "clauses": {c.id: {"title": c.title, "cites": c.cites, "mandatory": c.mandatory}
                    for c in CLAUSES.values()},
        "results": [r.as_dict() for r in results],
    }


def to_json(doc: dict[str, Any]) -> str:
    return dumps_strict(doc) + "\n"


def _short(text: str, n: int) -> str:
    return text if len(text) <= n else text[: n - 3] + "..."


def table(doc: dict[str, Any]) -> str:
    """Fixed-width table: clause, subject, verdict, measured, limit."""
    rows = [(r["clause"], r["subject"], r["verdict"].upper() if r["verdict"] == "fail"
             else r["verdict"], _short(r["measured"], 58), _short(r["limit"], 46))
            for r in doc["results"]]
    head = ("clause", "subject", "verdict", "measured", "limit")
    widths = [max(len(x[i]) for x in [head, *rows]) for i in range(5)]
    fmt = "  ".join(f"{{:<{w}}}" for w in widths)
    lines = [fmt.format(*head), fmt.format(*("-" * w for w in widths))]
    lines += [fmt.format(*r).rstrip() for r in rows]
    lines.append("")
    lines.append(summary_line(doc))
    return "\n".join(lines) + "\n"


def summary_line(doc: dict[str, Any]) -> str:
    c = doc["counts"]
    counts = ", ".join(f"{c[v]} {v}" for v in VERDICTS)
    if doc["verdict"] == "pass":
        return f"CONFORMS ({counts})"
    return (f"DOES NOT CONFORM ({counts}); mandatory failures: "
            + ", ".join(doc["mandatory_failures"]))


def _md(text: Any) -> str:
    return " ".join(str(text).split()).replace("|", "\\|")


def to_markdown(doc: dict[str, Any]) -> str:
    s = doc.get("settings", {})
    lines = [
        "# Bench conformance report (dfls-conformance)",
        "",
        f"- bench: {_md(doc.get('bench', 'unknown'))}",
        f"- contract: `{_md(doc.get('contract', ''))}` (version {doc.get('contract_version')})",
        f"- mode: {doc.get('mode')}; ROS_DOMAIN_ID {doc.get('domain_id')}; "
        f"observed {doc.get('duration_s', 0):.1f} s; started {doc.get('started', '')}",
        f"- command limits of this run: throttle <= {s.get('max_throttle')}, fuel <= "
        f"{s.get('max_fuel')} kg/s",
        f"- **{_md(summary_line(doc))}**",
        "",
        "| Clause | Subject | Verdict | Measured | Limit | Statement (contract) |",
        "|---|---|---|---|---|---|",
    ]
    for r in doc["results"]:
        verdict = f"**{r['verdict']}**" if r["verdict"] == "fail" else r["verdict"]
        detail = f" ({_md(r['detail'])})" if r["detail"] else ""
        lines.append(f"| {r['clause']} | `{_md(r['subject'])}` | {verdict} | "
                     f"{_md(r['measured'])}{detail} | {_md(r['limit'])} | "
                     f"{_md(r['title'])} (`{_md(r['cites'])}`) |")
    lines.append("")
    return "\n".join(lines)
