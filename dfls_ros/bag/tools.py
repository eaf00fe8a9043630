"""``dfls-bag``: the bag commands a ROS user expects, for our MCAP bags.

::

    dfls-bag info BAG            what ``ros2 bag info`` prints (+ a damage report, if any)
    dfls-bag recover BAG [-o OUT]

``recover`` turns an unfinished or damaged bag (a recorder killed mid-run leaves no summary,
no index and no ``metadata.yaml``) into a complete one (indexed ``.mcap`` with a summary, and
``metadata.yaml``) that ``ros2 bag``, ``rosbags`` and the ``mcap`` library open, and prints what
was recovered and what was lost. Without ``-o`` the bag is repaired in place: the damaged
original is kept beside it as ``BAG.damaged``. Exit status 0 on success, 2 with a message when
the bag is missing or nothing is readable, 1 when ``recover`` finds nothing to repair.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

from dfls_ros.bag.metadata import BagMetadata
from dfls_ros.bag.reader import BagError, BagReader, RecoveryReport, recover_bag

__all__ = ["RecoverResult", "format_info", "main", "recover"]

_INDENT = 19  # ros2 bag info's column of values


def _size(n: int) -> str:
    size, units, i = float(n), ("B", "KiB", "MiB", "GiB", "TiB"), 0
    while size >= 1024 and i < 4:
        size /= 1024
        i += 1
    return f"{size:.0f} {units[i]}" if i == 0 else f"{size:.1f} {units[i]}"


def _time_point(ns: int) -> str:
    sec, frac = divmod(int(ns), 1_000_000_000)
    date = time.strftime("%b %e %Y %H:%M:%S", time.localtime(sec))
    return f"{date}.{frac:09d} ({sec}.{frac:09d})"


def _duration(ns: int) -> str:
    sec, frac = divmod(int(ns), 1_000_000_000)
    return f"{sec}.{frac:09d}s"


def _column(label: str, lines: list[str]) -> list[str]:
    head = f"{label:<{_INDENT}}"
    if not lines:
        return [head.rstrip() + " "]
    return [head + lines[0]] + [" " * _INDENT + line for line in lines[1:]]


def format_info(reader: BagReader) -> str:
    """The text of ``ros2 bag info`` (Jazzy layout) for an open bag; a damaged bag's counts
    are what is readable, followed by the reader's damage report."""
    meta = reader.metadata
    files = [Path(p).name for p in meta.relative_file_paths] or [f.name for f in reader.files]
    size = sum(f.stat().st_size for f in reader.files if f.exists())
    topics = [f"Topic: {t.name} | Type: {t.type} | Count: {t.message_count} | "
              f"Serialization Format: {t.serialization_format or 'cdr'}"
              for t in meta.topics]
    lines = [""]
    lines += _column("Files:", files)
    lines += [
        f"{'Bag size:':<{_INDENT}}{_size(size)}",
        f"{'Storage id:':<{_INDENT}}{meta.storage_identifier or 'mcap'}",
        f"{'ROS Distro:':<{_INDENT}}{meta.ros_distro or 'unknown'}",
        f"{'Duration:':<{_INDENT}}{_duration(meta.duration_ns)}",
        f"{'Start:':<{_INDENT}}{_time_point(meta.starting_time_ns)}",
        f"{'End:':<{_INDENT}}{_time_point(meta.starting_time_ns + meta.duration_ns)}",
        f"{'Messages:':<{_INDENT}}{meta.message_count}",
    ]
    lines += _column("Topic information:", topics)
    lines += [f"{'Service:':<{_INDENT}}0", "Service information: "]
    if reader.report.damaged:
        lines += ["", "DAMAGED (counts are what is readable; repair with "
                      f"`dfls-bag recover {reader.path}`):", reader.report.describe()]
    return "\n".join(lines) + "\n"


class RecoverResult:
    """Outcome of :func:`recover`: the new bag's metadata, the source's damage report, the
    per-topic counts of the source's ``metadata.yaml`` (when it had one) and the text report."""

    def __init__(self, out: Path, meta: BagMetadata, report: RecoveryReport,
                 expected: dict[str, int] | None) -> None:
        self.out = out
        self.meta = meta
        self.report = report
        self.expected = expected

    @property
    def lost(self) -> dict[str, int] | None:
        """Messages per topic the source's ``metadata.yaml`` lists but that were not readable
        (None: the source had no ``metadata.yaml``, so the loss is bounded by time only)."""
        if self.expected is None:
            return None
        got = {t.name: t.message_count for t in self.meta.topics}
        return {n: c - got.get(n, 0) for n, c in self.expected.items() if c > got.get(n, 0)}

    def describe(self) -> str:
        """Human-readable report: what was recovered, what was lost."""
        m = self.meta
        lines = [f"recovered {m.message_count} messages on {len(m.topics)} topics, log time "
                 f"{m.starting_time_ns / 1e9:.3f} .. {m.end_time_ns / 1e9:.3f} s, into {self.out}"]
        lines.append("source: " + self.report.describe().replace("\n", "\n        "))
        lost = self.lost
        if lost is None:
            lines.append("lost: whatever was not yet on disk when the recording stopped "
                         "(the source has no metadata.yaml to count it; the recorder's chunk "
                         "interval bounds it, 0.5 s by default) and the unreadable bytes above")
        elif lost:
            lines.append("lost: " + ", ".join(f"{n}: {c}" for n, c in sorted(lost.items()))
                         + f" (total {sum(lost.values())} messages)")
        else:
            lines.append("lost: nothing (every message metadata.yaml lists was recovered)")
        return "\n".join(lines)


def recover(bag: str | Path, out: str | Path | None = None) -> RecoverResult:
    """Rewrite what is readable of ``bag`` as a complete bag (``out``; default: in place, the
    original kept as ``<bag>.damaged``). Raises :class:`BagError` if nothing is readable or the
    target exists."""
    src = Path(bag)
    with BagReader(src) as r:
        r.verify()   # read every chunk once: the report is complete
        report = r.report
        expected = None
        if src.is_dir() and (src / "metadata.yaml").is_file():
            try:
                expected = {t.name: t.message_count for t in BagMetadata.load(src).topics}
            except ValueError:
                expected = None
    if out is not None:
        dst = Path(out)
        meta = recover_bag(src, dst)
        return RecoverResult(dst, meta, report, expected)
    if not src.is_dir():
        raise BagError(f"{src} is a single .mcap file: give -o OUT for the repaired bag")
    kept = src.with_name(src.name + ".damaged")
    if kept.exists():
        raise BagError(f"{kept} exists (an earlier recovery?); move it away or give -o OUT")
    work = src.with_name(f".{src.name}.recovering")   # the new files carry the bag's name
    if work.exists():
        shutil.rmtree(work)
    work.mkdir()
    try:
        meta = recover_bag(src, work / src.name)
        src.rename(kept)
        (work / src.name).rename(src)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return RecoverResult(src, meta, report, expected)


def main(argv: list[str] | None = None) -> int:
    """CLI entry point (``dfls-bag``); returns the exit status."""
    ap = argparse.ArgumentParser(prog="dfls-bag", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    p_info = sub.add_parser("info", help="what `ros2 bag info` prints")
    p_info.add_argument("bag", type=Path)
    p_rec = sub.add_parser("recover", help="repair an unfinished or damaged bag")
    p_rec.add_argument("bag", type=Path)
    p_rec.add_argument("-o", "--output", type=Path, default=None,
                       help="write the repaired bag here (default: in place, the original "
                            "kept as BAG.damaged)")
    a = ap.parse_args(argv)
    import logging

    logging.getLogger("dfls_ros.bag").addHandler(logging.NullHandler())
    logging.getLogger("dfls_ros.bag").propagate = False  # the report is printed once, below
    try:
        if a.cmd == "info":
            with BagReader(a.bag) as r:
                sys.stdout.write(format_info(r))
            return 0
        with BagReader(a.bag) as r:
            r.verify()
            if not r.report.damaged:
                print(f"dfls-bag: {a.bag} is intact; nothing to recover")
                return 1
        res = recover(a.bag, a.output)
    except (BagError, OSError) as exc:
        print(f"dfls-bag: error: {exc}", file=sys.stderr)
        return 2
    print(res.describe())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
