"""Render the bench interface contract (``config/bench_interface.yaml``) as a Markdown table.

Entry point: :func:`main` (``python -m dfls_ros.interface_table [--update README.md]``).
:func:`render` returns the table; ``--update`` rewrites the block between the
``<!-- interface-table:begin -->`` and ``<!-- interface-table:end -->`` markers of a Markdown
file, and ``--check`` exits with status 1 when that block is stale (the README test uses it).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import yaml

from dfls_ros.paths import config_file

BEGIN = "<!-- interface-table:begin -->"
END = "<!-- interface-table:end -->"

_COLUMNS = ("Topic", "Type", "Direction", "Rate [Hz]", "QoS", "Signal", "Field", "Unit",
            "Meaning")


def _cell(value: Any) -> str:
    text = "" if value is None else str(value)
    return " ".join(text.split()).replace("|", "\\|")


def load_spec(path: str | Path | None = None) -> dict[str, Any]:
    """Parse the interface YAML (default: the installed/source ``bench_interface.yaml``)."""
    p = Path(path) if path is not None else config_file("bench_interface.yaml")
    with p.open(encoding="utf-8") as f:
        spec = yaml.safe_load(f)
    if not isinstance(spec, Mapping) or not isinstance(spec.get("topics"), list):
        raise ValueError(f"{p}: expected a mapping with a 'topics' list")
    return dict(spec)


_SIGNAL_KEYS = frozenset({"name", "field", "unit", "meaning", "range"})


def render(spec: Mapping[str, Any]) -> str:
    """One row per signal; the topic's own columns are filled on its first row only.

    Raises
    ------
    ValueError
        If a signal has keys other than name/field/unit/meaning/range: in a YAML flow mapping an
        unquoted ``,`` or ``[`` inside ``meaning`` silently splits it into stray keys.
    """
    lines = [
        "| " + " | ".join(_COLUMNS) + " |",
        "|" + "|".join("---" for _ in _COLUMNS) + "|",
    ]
    for topic in spec["topics"]:
        head = [
            f"`{_cell(topic.get('name'))}`",
            f"`{_cell(topic.get('type'))}`",
            _cell(topic.get("direction")),
            _cell(topic.get("rate_hz")),
            _cell(topic.get("qos")),
        ]
        for i, sig in enumerate(topic.get("signals") or [{}]):
            stray = set(sig) - _SIGNAL_KEYS
            if stray:
                raise ValueError(
                    f"topic {topic.get('name')!r} signal {sig.get('name')!r}: unexpected keys "
                    f"{sorted(map(str, stray))} (quote values that contain ',' or brackets)"
                )
            cols = head if i == 0 else [""] * len(head)
            cols = cols + [
                f"`{_cell(sig.get('name'))}`",
                f"`{_cell(sig.get('field'))}`",
                _cell(sig.get("unit")),
                _cell(sig.get("meaning")),
            ]
            lines.append("| " + " | ".join(cols) + " |")
    return "\n".join(lines) + "\n"


def splice(document: str, table: str) -> str:
    """``document`` with the text between the markers replaced by ``table``."""
    try:
        start = document.index(BEGIN) + len(BEGIN)
        stop = document.index(END, start)
    except ValueError as exc:
        raise ValueError(f"markers {BEGIN!r} ... {END!r} not found") from exc
    return document[:start] + "\n" + table + document[stop:]


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m dfls_ros.interface_table", description=__doc__.splitlines()[0]
    )
    parser.add_argument("--spec", type=Path, default=None,
                        help="interface YAML (default: config/bench_interface.yaml)")
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--update", type=Path, metavar="MARKDOWN",
                       help="rewrite the marked table block of this file in place")
    group.add_argument("--check", type=Path, metavar="MARKDOWN",
                       help="exit 1 if the marked table block of this file is stale")
    args = parser.parse_args(argv)

    table = render(load_spec(args.spec))
    target = args.update or args.check
    if target is None:
        sys.stdout.write(table)
        return 0
    doc = target.read_text(encoding="utf-8")
    new = splice(doc, table)
    if args.check:
        if new != doc:
            print(f"{target}: interface table is stale; run "
                  f"python -m dfls_ros.interface_table --update {target}", file=sys.stderr)
            return 1
        return 0
    target.write_text(new, encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
