"""Shared pytest fixtures: isolated ROS 2 domains for tests that run at the same time.

Fixtures
--------
ros_domain
    A ``ROS_DOMAIN_ID`` that no other test (in this or any concurrent pytest run) holds, with
    ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``, both set in ``os.environ`` for the test and
    restored afterwards. Returns the id.
ros_env
    A copy of ``os.environ`` for child processes: the ``ros_domain`` settings plus
    ``PYTHONUNBUFFERED=1``.

At import, the whole session gets its own locked default domain and LOCALHOST discovery, so any
stray rclpy use outside the fixture is isolated as well.

Markers (registered in pyproject.toml, ``--strict-markers``): ``integration`` (real processes,
DDS), ``realtime`` (its verdict depends on wall-clock timing: it runs alone, at SCHED_RR where
permitted, see test/realtime_lane.py) and ``slow``. Every test that uses ``ros_domain`` or
``ros_env`` is marked ``integration`` here automatically; a test that starts a child with
``proc_utils.start_process`` without being marked fails with a message saying so.
``make test-fast`` runs the rest.

Children's output (``proc_utils.start_process``) goes to the running test's ``tmp_path``
(outside a test: a session directory), so nothing is left in the system temp directory; with
``tmp_path_retention_policy = "failed"`` pytest keeps it only for failed tests.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

import proc_utils  # noqa: E402
from domain_lock import DomainLock, acquire_domain  # noqa: E402
from realtime_lane import RealtimeLane, lane_summary  # noqa: E402

DISCOVERY_RANGE = "LOCALHOST"

# Session default: held (file open) for the life of this pytest process.
_SESSION_DOMAIN: DomainLock = acquire_domain()
os.environ["ROS_DOMAIN_ID"] = str(_SESSION_DOMAIN.domain_id)
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = DISCOVERY_RANGE
os.environ.pop("ROS_LOCALHOST_ONLY", None)  # deprecated in Jazzy; would conflict

ROS_FIXTURES = frozenset({"ros_domain", "ros_env"})


#: modules scheduled first, in this order (``pytest_configure`` keeps it): modules with realtime
#: tests alternate with CPU-bound ones, so that the realtime lane (the suite's critical path,
#: test/realtime_lane.py) starts at once and always has a test waiting, while the other
#: workers keep both cores busy and no long module is left to run alone at the end; the rest
#: keep their (alphabetical) order
LONG_MODULES = (
    "test_fuzz_graph.py", "test_models_repro.py", "test_graph_sim_time.py", "test_graph.py",
    "test_graph_adaptation.py",
    "test_benchmarks_smoke.py", "test_link_proxy.py", "test_models_learn.py",
    "test_conformance.py", "test_analysis.py", "test_bench_device_driver.py", "test_sweep.py",
    "test_replay.py", "test_sim.py", "test_sim_recording.py", "test_models_data.py",
    "test_bag_tools.py", "test_bag_live.py", "test_bench_netns.py",
)


def pytest_configure(config: pytest.Config) -> None:
    """Keep the module order of :data:`LONG_MODULES`: pytest-xdist's ``loadfile`` otherwise
    hands modules out by number of tests, largest first (``--no-loadscope-reorder``), which
    left the realtime lane idle for the first minute."""
    if hasattr(config.option, "loadscopereorder"):
        config.option.loadscopereorder = False


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Mark every test that joins a ROS domain (``ros_domain``/``ros_env``) ``integration``;
    long modules first (xdist's ``loadfile`` hands modules out in this order)."""
    for item in items:
        if ROS_FIXTURES.intersection(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.integration)
    rank = {name: i for i, name in enumerate(LONG_MODULES)}
    items.sort(key=lambda it: rank.get(it.path.name, len(rank)))  # stable: order within kept


def _lane(item: pytest.Item) -> RealtimeLane:
    lane = item.config.stash.get(_LANE_KEY, None)
    if lane is None:
        base = item.config._tmp_path_factory.getbasetemp()  # noqa: SLF001 - pytest's own
        shared = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base
        lane = RealtimeLane(shared / "realtime_lane.lock")
        item.config.stash[_LANE_KEY] = lane
    return lane


_LANE_KEY = pytest.StashKey[RealtimeLane]()
#: DFLS_TEST_TIMELINE=FILE: one line per test, ``worker t_called t_lane t_done nodeid``
#: (CLOCK_MONOTONIC ns; t_lane - t_called is the wait for the realtime lane)
TIMELINE = os.environ.get("DFLS_TEST_TIMELINE", "")
if TIMELINE and not os.environ.get("PYTEST_XDIST_WORKER"):
    with open(TIMELINE, "a") as _f:
        _f.write(f"session {time.monotonic_ns()}\n")


@pytest.hookimpl(hookwrapper=True, tryfirst=True)
def pytest_runtest_protocol(item: pytest.Item, nextitem: pytest.Item | None) -> Iterator[None]:
    """A ``realtime`` test is in the realtime lane (test/realtime_lane.py) from before its
    setup (module fixtures included) to after its teardown. Outermost wrapper: the wait for the
    lane does not count against pytest-timeout's limit, which starts inside."""
    lane = _lane(item) if item.get_closest_marker("realtime") is not None else None
    t0 = time.monotonic_ns()
    if lane is not None:
        lane.enter(item.nodeid)
    t1 = time.monotonic_ns()
    try:
        yield
    finally:
        if lane is not None:
            lane.leave()
        if TIMELINE:  # tuning the suite's schedule: DFLS_TEST_TIMELINE=FILE
            with open(TIMELINE, "a") as f:
                f.write(f"{os.environ.get('PYTEST_XDIST_WORKER', 'main')} {t0} {t1} "
                        f"{time.monotonic_ns()} {item.nodeid}\n")


_SESSION_START_NS = time.monotonic_ns()


_LANE_SUMMARY_KEY = pytest.StashKey[str]()


@pytest.hookimpl(tryfirst=True)
def pytest_sessionfinish(session: pytest.Session) -> None:
    """Read the lane's log before pytest removes the session's temporary directory."""
    config = session.config
    if os.environ.get("PYTEST_XDIST_WORKER") or not hasattr(config, "_tmp_path_factory"):
        return
    base = config._tmp_path_factory.getbasetemp()  # noqa: SLF001 - pytest's own
    line = lane_summary(base / "realtime_lane.log", _SESSION_START_NS, time.monotonic_ns())
    if line:
        config.stash[_LANE_SUMMARY_KEY] = line


def pytest_terminal_summary(terminalreporter: Any, config: pytest.Config) -> None:
    """How busy the realtime lane was (test/realtime_lane.py): the suite's critical path."""
    line = config.stash.get(_LANE_SUMMARY_KEY, None)
    if line:
        terminalreporter.write_line(line)


@pytest.fixture(scope="session", autouse=True)
def _session_proc_logs(tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    """Children started by session/module fixtures write to one session directory."""
    holder: list[Path] = []

    def provider() -> Path:
        if not holder:
            holder.append(tmp_path_factory.mktemp("proc_session"))
        return holder[0]

    proc_utils.set_log_dir_provider(provider)
    yield
    proc_utils.set_log_dir_provider(None)


@pytest.fixture(autouse=True)
def _test_proc_logs(request: pytest.FixtureRequest) -> Iterator[None]:
    """Children started during a test write to its ``tmp_path`` (created only when needed)."""
    previous = proc_utils._log_dir_provider

    def provider() -> Path:
        if request.node.get_closest_marker("integration") is None:
            pytest.fail(f"{request.node.nodeid} starts a child process but is not marked "
                        "@pytest.mark.integration", pytrace=False)
        return request.getfixturevalue("tmp_path")

    proc_utils.set_log_dir_provider(provider)
    yield
    proc_utils.set_log_dir_provider(previous)


@pytest.fixture
def ros_domain(monkeypatch: pytest.MonkeyPatch) -> Iterator[int]:
    """Exclusive ROS_DOMAIN_ID (1..100) for this test, set in ``os.environ``."""
    lock = acquire_domain()
    try:
        monkeypatch.setenv("ROS_DOMAIN_ID", str(lock.domain_id))
        monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", DISCOVERY_RANGE)
        yield lock.domain_id
    finally:
        lock.release()


@pytest.fixture
def ros_env(ros_domain: int) -> dict[str, str]:
    """Environment for child processes that join this test's ROS domain."""
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(ros_domain)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = DISCOVERY_RANGE
    env["PYTHONUNBUFFERED"] = "1"
    return env
