"""Child processes for integration tests: start, wait on a condition, stop the whole group.

Entry points: :func:`start_process`, :func:`stop_process`, :func:`wait_for`, :func:`output`.
Every wait is bounded; nothing here sleeps as a means of synchronisation (``wait_for`` polls a
predicate).

Where the children's output goes: ``log_dir`` if given, else the directory that
:func:`set_log_dir_provider` installed (test/conftest.py installs the running test's
``tmp_path``, so pytest removes the files with the test's other temp files), else a private
temp directory removed when this process exits. Nothing is left in the system temp directory.
"""

from __future__ import annotations

import atexit
import itertools
import os
import re
import shutil
import signal
import subprocess
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TypeVar

T = TypeVar("T")

_log_dir_provider: Callable[[], Path] | None = None
_fallback_dir: Path | None = None
_counter = itertools.count()


def set_log_dir_provider(provider: Callable[[], Path] | None) -> None:
    """Install the callable giving the default directory for children's output (or None)."""
    global _log_dir_provider
    _log_dir_provider = provider


def _default_log_dir() -> Path:
    global _fallback_dir
    if _log_dir_provider is not None:
        return Path(_log_dir_provider())
    if _fallback_dir is None:
        _fallback_dir = Path(tempfile.mkdtemp(prefix="dfls_proc_"))
        atexit.register(shutil.rmtree, _fallback_dir, ignore_errors=True)
    return _fallback_dir


def _log_stem(args: Sequence[str | os.PathLike[str]]) -> str:
    """``proc_<n>_<module or script>``: which child wrote a file, readable in a failed test."""
    words = [os.fspath(a) for a in args]
    name = words[0] if words else "proc"
    if "-m" in words[:-1]:
        name = words[words.index("-m") + 1]
    elif len(words) > 1 and words[1].endswith(".py"):
        name = words[1]
    name = re.sub(r"[^A-Za-z0-9_.-]", "_", os.path.basename(name))[:40]
    return f"proc_{next(_counter):03d}_{name}"


def start_process(
    args: Sequence[str | os.PathLike[str]],
    env: Mapping[str, str] | None = None,
    cwd: str | os.PathLike[str] | None = None,
    stdin_pipe: bool = False,
    log_dir: str | os.PathLike[str] | None = None,
) -> subprocess.Popen[bytes]:
    """Start ``args`` in a new session (its own process group), output to files in ``log_dir``.

    The returned ``Popen`` carries ``stdout_path`` and ``stderr_path`` (``pathlib.Path``);
    read them with :func:`output`. stdin is ``/dev/null``, or a pipe with ``stdin_pipe``.
    ``log_dir`` defaults to the running test's ``tmp_path`` (module docstring).
    """
    directory = Path(log_dir) if log_dir is not None else _default_log_dir()
    directory.mkdir(parents=True, exist_ok=True)
    stem = _log_stem(args)
    out = open(directory / f"{stem}.out", "wb")  # closed below; the child keeps its copy
    err = open(directory / f"{stem}.err", "wb")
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
    proc.stdout_path = directory / f"{stem}.out"  # type: ignore[attr-defined]
    proc.stderr_path = directory / f"{stem}.err"  # type: ignore[attr-defined]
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
