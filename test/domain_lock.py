"""Exclusive ROS_DOMAIN_IDs for concurrent test runs on one machine.

Entry point: :func:`acquire_domain`. A domain id is held by an ``fcntl.flock`` on
``/tmp/dfls_ros_domain_<id>.lock``; the kernel drops the lock when the holder closes the file or
dies, so a crashed test run never leaks a domain. ``flock`` locks belong to an open file
description, so two holders in one process exclude each other too.
"""

from __future__ import annotations

import fcntl
import os
import time
from dataclasses import dataclass, field
from typing import IO

DOMAIN_MIN = 1
DOMAIN_MAX = 100
LOCK_TEMPLATE = "/tmp/dfls_ros_domain_{}.lock"


@dataclass
class DomainLock:
    """A held ROS domain id; :meth:`release` (or garbage collection) frees it."""

    domain_id: int
    _file: IO[str] | None = field(default=None, repr=False)

    def release(self) -> None:
        """Unlock and close the lock file (idempotent)."""
        if self._file is not None:
            try:
                fcntl.flock(self._file.fileno(), fcntl.LOCK_UN)
            finally:
                self._file.close()
                self._file = None

    @property
    def held(self) -> bool:
        return self._file is not None

    def __enter__(self) -> DomainLock:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def _try_lock(domain_id: int) -> DomainLock | None:
    path = LOCK_TEMPLATE.format(domain_id)
    try:
        f = open(path, "a+")  # kept open while the lock is held
    except PermissionError:  # someone else's file: flock works on a read-only fd too
        try:
            f = open(path)
        except OSError:
            return None
    try:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        f.close()
        return None
    if f.writable():
        f.seek(0)
        f.truncate()
        f.write(f"{os.getpid()}\n")
        f.flush()
    return DomainLock(domain_id, f)


def acquire_domain(timeout: float = 60.0, interval: float = 0.1) -> DomainLock:
    """Lock a free domain id in ``DOMAIN_MIN..DOMAIN_MAX``.

    The search starts at an offset derived from the pid, so concurrent processes rarely probe
    the same ids first. If all are taken, retries every ``interval`` s up to ``timeout`` s.

    Raises
    ------
    TimeoutError
        If no domain became free within ``timeout`` seconds.
    """
    n = DOMAIN_MAX - DOMAIN_MIN + 1
    start = (os.getpid() * 7919) % n
    deadline = time.monotonic() + timeout
    while True:
        for k in range(n):
            lock = _try_lock(DOMAIN_MIN + (start + k) % n)
            if lock is not None:
                return lock
        if time.monotonic() >= deadline:
            raise TimeoutError(
                f"no free ROS_DOMAIN_ID in {DOMAIN_MIN}..{DOMAIN_MAX} after {timeout} s "
                f"(locks {LOCK_TEMPLATE.format('*')})"
            )
        time.sleep(interval)
