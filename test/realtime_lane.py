"""The ``realtime`` lane of ``make test``: one wall-clock-timed test at a time, at SCHED_RR.

``make test`` runs every module at once on several pytest-xdist workers. A ``realtime`` test
judges wall-clock timing (real-time graph runs, watchdogs, rates), so it must neither share the
cores with another such test nor queue behind CPU-bound unit tests. From the start of its setup
(module fixtures included) to the end of its teardown it

* holds the session's realtime lock (a file lock in the session's shared temporary directory,
  so workers of one pytest session take turns, while separate sessions do not wait for each
  other); the wait is bounded by ``LOCK_WAIT_S``;
* runs at SCHED_RR, ``REALTIME_TEST_PRIORITY``, where permitted (root or CAP_SYS_NICE), with
  everything it starts (children inherit the policy): below the graph's control path, which
  dfls-bench raises to 20, and above every SCHED_OTHER test beside it. Where not permitted it
  runs at default scheduling.
"""

from __future__ import annotations

import fcntl
import os
import time
from pathlib import Path
from typing import IO

#: SCHED_RR priority of a realtime test's process and of its children
REALTIME_TEST_PRIORITY = 10
#: longest wait for the lock: the other realtime tests of the session, one after another
LOCK_WAIT_S = 1800.0


def set_policy(policy: int, priority: int) -> None:
    """Scheduling policy of every thread of this process (new threads and children inherit)."""
    for tid in (int(t) for t in os.listdir("/proc/self/task")):
        try:
            os.sched_setscheduler(tid, policy, os.sched_param(priority))
        except ProcessLookupError:  # the thread ended meanwhile
            pass


class RealtimeLane:
    """Enter / leave the lane (the lock, then SCHED_RR); see the module docstring."""

    def __init__(self, lock_path: Path) -> None:
        self.lock_path = lock_path
        self._fh: IO[str] | None = None
        self._label = ""
        self._rr = False

    @property
    def log_path(self) -> Path:
        """One line per entry and exit: ``enter|leave <CLOCK_MONOTONIC ns> <test id>``."""
        return self.lock_path.with_suffix(".log")

    def _log(self, what: str, label: str) -> None:
        with open(self.log_path, "a") as f:
            f.write(f"{what} {time.monotonic_ns()} {label}\n")

    def enter(self, label: str = "") -> None:
        fh = open(self.lock_path, "a")
        deadline = time.monotonic() + LOCK_WAIT_S
        while True:
            try:
                fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() > deadline:
                    fh.close()
                    raise TimeoutError(f"realtime lane busy for {LOCK_WAIT_S:.0f} s "
                                       f"({self.lock_path})") from None
                time.sleep(0.05)  # polling a lock, bounded by the deadline above
        self._fh = fh
        self._label = label
        self._log("enter", label)
        try:
            set_policy(os.SCHED_RR, REALTIME_TEST_PRIORITY)
            self._rr = True
        except PermissionError:
            self._rr = False

    def leave(self) -> None:
        if self._rr:
            set_policy(os.SCHED_OTHER, 0)
            self._rr = False
        if self._fh is not None:
            self._log("leave", self._label)
            fcntl.flock(self._fh, fcntl.LOCK_UN)
            self._fh.close()
            self._fh = None


def lane_summary(log_path: Path, session_start_ns: int, session_end_ns: int) -> str | None:
    """One line on how busy the lane was (it is ``make test``'s critical path), or None
    without a log: tests, busy time, idle time inside the session, the longest test."""
    try:
        lines = log_path.read_text().splitlines()
    except OSError:
        return None
    spans, open_at = [], {}
    for line in lines:
        what, t, label = (line.split(" ", 2) + [""])[:3]
        if what == "enter":
            open_at[label] = int(t)
        elif what == "leave" and label in open_at:
            spans.append((open_at.pop(label), int(t), label))
    if not spans:
        return None
    busy = sum(t1 - t0 for t0, t1, _ in spans) * 1e-9
    session = (session_end_ns - session_start_ns) * 1e-9
    longest = max(spans, key=lambda s: s[1] - s[0])
    return (f"realtime lane: {len(spans)} tests, busy {busy:.0f} s of the {session:.0f} s "
            f"session ({100 * busy / session:.0f} %), first entered at "
            f"{(min(s[0] for s in spans) - session_start_ns) * 1e-9:.0f} s, left for the last "
            f"time at {(max(s[1] for s in spans) - session_start_ns) * 1e-9:.0f} s; longest "
            f"{(longest[1] - longest[0]) * 1e-9:.0f} s ({longest[2]})")

