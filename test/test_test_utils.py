"""Tests of the shared test machinery: domain locks, the ros_domain/ros_env fixtures, processes."""

from __future__ import annotations

import os
import select
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from domain_lock import DOMAIN_MAX, DOMAIN_MIN, _try_lock, acquire_domain
from proc_utils import output, start_process, stop_process, wait_for

TEST_DIR = Path(__file__).resolve().parent

_LOCKER = textwrap.dedent(
    """
    import sys
    sys.path.insert(0, sys.argv[1])
    from domain_lock import acquire_domain
    lock = acquire_domain(timeout=20.0)
    print(lock.domain_id, flush=True)
    sys.stdin.read()  # hold the lock until the parent closes our stdin
    """
)


def _readline(proc: subprocess.Popen[str], timeout: float) -> str:
    ready, _, _ = select.select([proc.stdout], [], [], timeout)
    assert ready, "locker process printed nothing in time"
    assert proc.stdout is not None
    return proc.stdout.readline()


@pytest.mark.integration
def test_concurrent_lockers_get_distinct_domains() -> None:
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", _LOCKER, str(TEST_DIR)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        for _ in range(4)
    ]
    try:
        ids = [int(_readline(p, timeout=30.0)) for p in procs]
        # while the children hold theirs, this process gets yet another one
        with acquire_domain(timeout=10.0) as mine:
            ids.append(mine.domain_id)
        assert len(set(ids)) == len(ids), ids
        assert all(DOMAIN_MIN <= i <= DOMAIN_MAX for i in ids)
    finally:
        for p in procs:
            assert p.stdin is not None
            p.stdin.close()
        for p in procs:
            p.wait(timeout=10.0)


def test_lock_excludes_within_one_process_and_is_released() -> None:
    a = acquire_domain(timeout=10.0)
    b = acquire_domain(timeout=10.0)
    try:
        assert a.domain_id != b.domain_id
        assert _try_lock(a.domain_id) is None  # held
    finally:
        b.release()
    a_id = a.domain_id
    a.release()
    again = _try_lock(a_id)
    assert again is not None, "released domain should be free again"
    again.release()


def test_ros_domain_fixture_sets_env(ros_domain: int, ros_env: dict[str, str]) -> None:
    assert DOMAIN_MIN <= ros_domain <= DOMAIN_MAX
    assert os.environ["ROS_DOMAIN_ID"] == str(ros_domain)
    assert os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    assert _try_lock(ros_domain) is None, "fixture's domain must stay locked during the test"
    assert ros_env["ROS_DOMAIN_ID"] == str(ros_domain)
    assert ros_env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    assert ros_env["PYTHONUNBUFFERED"] == "1"
    ros_env["X_DFLS_PROBE"] = "1"
    assert "X_DFLS_PROBE" not in os.environ, "ros_env must be a copy"


@pytest.mark.integration
def test_fixture_restores_env_after_test(tmp_path: Path) -> None:
    """Run an inner pytest session with the real conftest: env is restored after each test."""
    for name in ("conftest.py", "domain_lock.py", "proc_utils.py", "realtime_lane.py"):
        shutil.copy(TEST_DIR / name, tmp_path / name)
    (tmp_path / "pytest.ini").write_text("[pytest]\n")
    (tmp_path / "test_inner.py").write_text(
        textwrap.dedent(
            """
            import os
            SESSION = os.environ["ROS_DOMAIN_ID"]

            def test_a(ros_domain):
                assert os.environ["ROS_DOMAIN_ID"] == str(ros_domain) != SESSION

            def test_b():
                assert os.environ["ROS_DOMAIN_ID"] == SESSION
                assert os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
            """
        )
    )
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTEST_")}
    res = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", str(tmp_path)],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 0, res.stdout + res.stderr
    assert "2 passed" in res.stdout


_INNER_MARKS = textwrap.dedent(
    """
    import sys
    import pytest
    from proc_utils import output, start_process, stop_process

    def test_ros(ros_env):
        pass

    def test_unit():
        pass

    def test_unmarked_child():
        start_process([sys.executable, "-c", "pass"])

    @pytest.mark.integration
    def test_marked_child(tmp_path):
        proc = start_process([sys.executable, "-c", "print('hi')"])
        proc.wait(timeout=30)
        stop_process(proc)
        assert proc.stdout_path.parent == tmp_path and output(proc)[0] == "hi\\n"
    """
)


@pytest.mark.integration
def test_conftest_marks_ros_tests_and_keeps_child_output_in_tmp_path(tmp_path: Path) -> None:
    """ros_domain/ros_env tests are marked integration; a child of an unmarked test is an
    error; a child's output goes to the test's tmp_path, removed when the test passes."""
    for name in ("conftest.py", "domain_lock.py", "proc_utils.py", "realtime_lane.py"):
        shutil.copy(TEST_DIR / name, tmp_path / name)
    (tmp_path / "pytest.ini").write_text(
        "[pytest]\nmarkers =\n    integration: x\n    slow: x\n"
        "tmp_path_retention_policy = failed\n")
    (tmp_path / "test_inner.py").write_text(_INNER_MARKS)
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTEST_")}
    base = tmp_path / "basetemp"

    def inner(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-rA",
             "--strict-markers", *args, str(tmp_path / "test_inner.py")],
            cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)

    fast = inner("-m", "not integration")
    assert "1 failed, 1 passed, 2 deselected" in fast.stdout, fast.stdout + fast.stderr
    assert "test_unmarked_child starts a child process but is not marked" in fast.stdout
    full = inner("--basetemp", str(base), "-k", "marked_child and not unmarked")
    assert full.returncode == 0, full.stdout + full.stderr
    assert not list(base.rglob("proc_*")), "a passing test's child output was kept"


@pytest.mark.integration
def test_stop_process_escalates_and_kills_group(tmp_path: Path) -> None:
    """A leader that ignores SIGINT/SIGTERM and has a child: both end, within the bound."""
    child_pid_file = tmp_path / "child.pid"
    script = textwrap.dedent(
        f"""
        import signal, subprocess, sys, time
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)"])
        open({str(child_pid_file)!r}, "w").write(str(child.pid))
        print("ready", flush=True)
        time.sleep(600)
        """
    )
    proc = start_process([sys.executable, "-c", script], env=dict(os.environ))
    wait_for(lambda: "ready" in output(proc)[0], timeout=30.0, message=lambda: str(output(proc)))
    child_pid = int(child_pid_file.read_text())
    t0 = time.monotonic()
    rc = stop_process(proc, timeout=1.0)
    assert time.monotonic() - t0 < 10.0
    assert rc == -signal.SIGKILL

    def child_gone() -> bool:
        try:
            os.kill(child_pid, 0)
        except ProcessLookupError:
            return True
        # a killed child reparented to init may linger as a zombie for a moment
        stat = Path(f"/proc/{child_pid}/stat")
        return not stat.exists() or stat.read_text().split(") ")[-1].startswith("Z")

    wait_for(child_gone, timeout=10.0, message="child of the stopped group to die")


@pytest.mark.integration
def test_stop_process_sigint_is_enough_for_a_polite_process() -> None:
    script = textwrap.dedent(
        """
        import time
        try:
            print("up", flush=True)
            time.sleep(600)
        except KeyboardInterrupt:
            print("bye", flush=True)
        """
    )
    proc = start_process([sys.executable, "-c", script])
    wait_for(lambda: "up" in output(proc)[0], timeout=30.0)
    assert stop_process(proc, timeout=10.0) == 0
    assert "bye" in output(proc)[0]


def test_wait_for_returns_value_and_times_out_with_message() -> None:
    assert wait_for(lambda: 42, timeout=1.0) == 42
    with pytest.raises(TimeoutError, match="the moon"):
        wait_for(lambda: False, timeout=0.2, interval=0.01, message="the moon")


_INNER_REALTIME = textwrap.dedent(
    """
    import os, time
    import pytest

    def _span(tmp_path_factory, name):
        t0 = time.monotonic_ns()
        time.sleep(1.0)  # the test's "work"; what is checked is who else runs meanwhile
        t1 = time.monotonic_ns()
        out = tmp_path_factory.getbasetemp().parent / f"span_{name}"
        worker = os.environ["PYTEST_XDIST_WORKER"]
        out.write_text(f"{t0} {t1} {os.sched_getscheduler(0)} {worker}")

    @pytest.mark.realtime
    def test_a(tmp_path_factory):
        _span(tmp_path_factory, "a")

    @pytest.mark.realtime
    def test_b(tmp_path_factory):
        _span(tmp_path_factory, "b")
    """
)


@pytest.mark.integration
def test_realtime_tests_take_turns_at_sched_rr(tmp_path: Path) -> None:
    """Two ``realtime`` tests on two xdist workers never overlap, and run at
    SCHED_RR where this process may set it (test/realtime_lane.py)."""
    for name in ("conftest.py", "domain_lock.py", "proc_utils.py", "realtime_lane.py"):
        shutil.copy(TEST_DIR / name, tmp_path / name)
    (tmp_path / "pytest.ini").write_text(
        "[pytest]\nmarkers =\n    integration: x\n    slow: x\n    realtime: x\n")
    (tmp_path / "test_inner.py").write_text(_INNER_REALTIME)
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTEST_")}
    base = tmp_path / "basetemp"
    proc = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "--strict-markers",
         "-n", "2", "--dist", "load", "--basetemp", str(base), "test_inner.py"],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    spans, workers = {}, set()
    for name in ("a", "b"):
        t0, t1, policy, worker = (base / f"span_{name}").read_text().split()
        spans[name] = (int(t0), int(t1))
        workers.add(worker)
        if os.geteuid() == 0:  # root may set SCHED_RR
            assert int(policy) == os.SCHED_RR, f"test_{name} ran at policy {policy}"
    assert len(workers) == 2, f"both tests ran on {workers}: nothing shown"
    (a0, a1), (b0, b1) = spans["a"], spans["b"]
    assert a1 <= b0 or b1 <= a0, f"realtime tests overlapped: {spans}"
