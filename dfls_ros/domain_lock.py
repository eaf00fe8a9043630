"""Exclusive ROS_DOMAIN_IDs for concurrent graph runs on one machine: tests, ``dfls-sweep
--graph``, anything that starts a graph beside others.

A domain id is held by an ``fcntl.flock`` on ``/tmp/dfls_ros_domain_<id>.lock`` (ids 1..100),
so sweeps, tests and other sweeps never share a domain (test/domain_lock.py re-exports this
module). The kernel drops the lock when every holder of the open file has closed it or died,
so a crashed run never leaks a domain; a graph run hands the descriptor to its ``dfls-bench``
process (``pass_fds``), so the domain stays held while that process lives, even if the Dask
worker that started it was killed. ``flock`` locks belong to an open file description, so two
holders in one process exclude each other too.
"""

from __future__ import annotations

import fcntl
import os
import time
from typing import IO

__all__ = ["DOMAIN_MAX", "DOMAIN_MIN", "LOCK_TEMPLATE", "DomainLock", "acquire_domain"]

DOMAIN_MIN = 1
DOMAIN_MAX = 100
LOCK_TEMPLATE = "/tmp/dfls_ros_domain_{}.lock"


class DomainLock:
    """A held ROS domain id (a context manager; :meth:`release` frees it)."""

    def __init__(self, domain_id: int, file: IO[str]) -> None:
        self.domain_id = domain_id
        self._file: IO[str] | None = file

    def fileno(self) -> int:
        """The lock file's descriptor (to pass to a child process that must hold the lock)."""
        if self._file is None:
            raise ValueError("the domain lock was released")
        return self._file.fileno()

    def release(self) -> None:
        """Unlock and close the lock file (idempotent)."""
        if self._file is not None:
            try:
                fcntl.flock(self._file.fileno(), fcntl.LOCK_UN)
            finally:
                self._file.close()
                self._file = None

    def __enter__(self) -> DomainLock:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def _try_lock(domain_id: int) -> DomainLock | None:
    path = LOCK_TEMPLATE.format(domain_id)
    try:
        f = open(path, "a+")  # kept open while the lock is held
    except PermissionError:  # another user's file: flock works on a read-only fd too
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


def acquire_domain(timeout: float = 120.0, interval: float = 0.1) -> DomainLock:
    """Lock a free domain id in ``DOMAIN_MIN..DOMAIN_MAX`` (retrying up to ``timeout`` s).

    Raises
    ------
    TimeoutError
        If no domain became free within ``timeout`` seconds.
    """
    n = DOMAIN_MAX - DOMAIN_MIN + 1
    start = (os.getpid() * 7919) % n  # concurrent processes rarely probe the same ids first
    deadline = time.monotonic() + timeout
    while True:
        for k in range(n):
            lock = _try_lock(DOMAIN_MIN + (start + k) % n)
            if lock is not None:
                return lock
        if time.monotonic() >= deadline:
            raise TimeoutError(f"no free ROS_DOMAIN_ID in {DOMAIN_MIN}..{DOMAIN_MAX} after "
                               f"{timeout} s (locks {LOCK_TEMPLATE.format('*')})")
        time.sleep(interval)
