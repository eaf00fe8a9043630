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
"""

from __future__ import annotations

import os
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from domain_lock import DomainLock, acquire_domain  # noqa: E402

DISCOVERY_RANGE = "LOCALHOST"

# Session default: held (file open) for the life of this pytest process.
_SESSION_DOMAIN: DomainLock = acquire_domain()
os.environ["ROS_DOMAIN_ID"] = str(_SESSION_DOMAIN.domain_id)
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = DISCOVERY_RANGE
os.environ.pop("ROS_LOCALHOST_ONLY", None)  # deprecated in Jazzy; would conflict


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
