"""Exclusive ROS_DOMAIN_IDs for concurrent test runs on one machine: the package's
:mod:`dfls_ros.domain_lock` (the same lock files as ``dfls-sweep --graph``), importable as
``domain_lock`` from the tests and from the small scripts they start.

Entry point: :func:`acquire_domain`.
"""

from dfls_ros.domain_lock import (  # noqa: F401  (re-exported)
    DOMAIN_MAX,
    DOMAIN_MIN,
    LOCK_TEMPLATE,
    DomainLock,
    _try_lock,
    acquire_domain,
)
