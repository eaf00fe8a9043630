"""Child processes for integration tests: start, wait on a condition, stop the whole group.

Entry points: :func:`start_process`, :func:`stop_process`, :func:`wait_for`, :func:`output`.
Every wait is bounded; nothing here sleeps as a means of synchronisation (``wait_for`` polls a
predicate).
"""

from __future__ import annotations

import os
import signal
import subprocess
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TypeVar

T = TypeVar("T")


def start_process(
    args: Sequence[str | os.PathLike[str]],
    env: Mapping[str, str] | None = None,
    cwd: str | os.PathLike[str] | None = None,
    stdin_pipe: bool = False,
) -> subprocess.Popen[bytes]:
    """Start ``args`` in a new session (its own process group), output to temp files.

    The returned ``Popen`` carries ``stdout_path`` and ``stderr_path`` (``pathlib.Path``);
    read them with :func:`output`. stdin is ``/dev/null``, or a pipe with ``stdin_pipe``.
    """
    out = tempfile.NamedTemporaryFile(prefix="dfls_proc_", suffix=".out", delete=False)
    err = tempfile.NamedTemporaryFile(prefix="dfls_proc_", suffix=".err", delete=False)
    try:
        proc = subprocess.Popen(
            [os.fspath(a) for a in args],
            env=dict(env) if env is not None else None,
            cwd=cwd,
            stdin=subprocess.PIPE if stdin_pipe else subprocess.DEVNULL,
            stdout=out,
            stderr=err,
            start_new_session=True,
        )
    finally:
        out.close()
        err.close()
    proc.stdout_path = Path(out.name)  # type: ignore[attr-defined]
    proc.stderr_path = Path(err.name)  # type: ignore[attr-defined]
    return proc


def output(proc: subprocess.Popen[bytes]) -> tuple[str, str]:
    """(stdout, stderr) written so far by a process from :func:`start_process`."""
    return (
        Path(proc.stdout_path).read_text(errors="replace"),  # type: ignore[attr-defined]
        Path(proc.stderr_path).read_text(errors="replace"),  # type: ignore[attr-defined]
    )


def _signal_group(proc: subprocess.Popen[bytes], sig: int) -> None:
    try:
        os.killpg(proc.pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def stop_process(proc: subprocess.Popen[bytes], timeout: float = 10.0) -> int:
    """Stop ``proc`` and its process group: SIGINT, then SIGTERM, then SIGKILL.

    ``timeout`` (s) bounds the SIGINT stage; SIGTERM gets half of it and SIGKILL a fixed 5 s.
    Whatever is left in the group after the leader exits is killed too.

    Returns
    -------
    int
        The leader's return code (negative signal number if killed by a signal).

    Raises
    ------
    TimeoutError
        If even SIGKILL did not end the leader within 5 s (should not happen).
    """
    for sig, wait_s in (
        (signal.SIGINT, timeout),
        (signal.SIGTERM, timeout / 2),
        (signal.SIGKILL, 5.0),
    ):
        if proc.poll() is not None:
            break
        _signal_group(proc, sig)
        try:
            proc.wait(timeout=wait_s)
            break
        except subprocess.TimeoutExpired:
            continue
    if proc.poll() is None:
        raise TimeoutError(f"process {proc.pid} ({proc.args!r}) survived SIGKILL")
    _signal_group(proc, signal.SIGKILL)  # stragglers of the group, if any
    return proc.returncode


def wait_for(
    predicate: Callable[[], T],
    timeout: float,
    interval: float = 0.05,
    message: str | Callable[[], str] | None = None,
) -> T:
    """Poll ``predicate`` until it returns a truthy value, and return that value.

    Raises
    ------
    TimeoutError
        After ``timeout`` s, with ``message`` (a string, or a callable evaluated then, e.g. to
        include a child's output) or the predicate's name.
    """
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() >= deadline:
            if callable(message):
                text = message()
            else:
                text = message or getattr(predicate, "__name__", repr(predicate))
            raise TimeoutError(f"timed out after {timeout} s waiting for: {text}")
        time.sleep(interval)
