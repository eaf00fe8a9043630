"""QoS conversions between rclpy profiles and rosbag2 v9 ``offered_qos_profiles`` maps.

Entry points: :func:`qos_to_dict`, :func:`dict_to_qos`, :func:`adapt_subscription_qos` (the
recorder's subscription QoS from the publishers' offers), :func:`is_compatible`,
:func:`playback_qos` (the player's publisher QoS from the recorded offers).

Adaptation rule (as ``ros2 bag record``): subscribe *reliable* only if every publisher offers
reliable, else best effort (a reliable request does not match a best-effort offer); subscribe
*transient local* only if every publisher offers it, else volatile (same reason).  History is
keep-last with a deep queue so bursts are not dropped while the recorder is busy.
"""

from __future__ import annotations

from typing import Any

from rclpy.duration import Duration
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    LivelinessPolicy,
    QoSProfile,
    ReliabilityPolicy,
)

from dfls_ros.bag.metadata import (
    DURABILITY_NAMES,
    HISTORY_NAMES,
    LIVELINESS_NAMES,
    RELIABILITY_NAMES,
    duration_dict,
)

__all__ = ['adapt_subscription_qos', 'dict_to_qos', 'is_compatible', 'playback_qos',
           'qos_to_dict']

#: Default recorder subscription depth (messages).
DEFAULT_DEPTH = 1000
_INF_NS = 2**63 - 1


def _ns(d: Any) -> int:
    try:
        return int(d.nanoseconds)
    except AttributeError:
        return 0


def _name(table: dict[int, str], policy: Any) -> str:
    return table.get(int(getattr(policy, 'value', policy)), 'unknown')


def qos_to_dict(qos: QoSProfile) -> dict[str, Any]:
    """v9 ``offered_qos_profiles`` map of an rclpy profile (e.g. from a TopicEndpointInfo)."""
    return {
        'history': _name(HISTORY_NAMES, qos.history),
        'depth': int(qos.depth),
        'reliability': _name(RELIABILITY_NAMES, qos.reliability),
        'durability': _name(DURABILITY_NAMES, qos.durability),
        'deadline': duration_dict(_ns(qos.deadline)),
        'lifespan': duration_dict(_ns(qos.lifespan)),
        'liveliness': _name(LIVELINESS_NAMES, qos.liveliness),
        'liveliness_lease_duration': duration_dict(_ns(qos.liveliness_lease_duration)),
        'avoid_ros_namespace_conventions': bool(qos.avoid_ros_namespace_conventions),
    }


def _policy(enum: Any, table: dict[int, str], name: str, default: Any) -> Any:
    for value, text in table.items():
        if text == name:
            try:
                return enum(value)
            except ValueError:
                return default
    return default


def _dur(d: dict[str, int] | None) -> Duration:
    if not d:
        return Duration()
    ns = int(d.get('sec', 0)) * 1_000_000_000 + int(d.get('nsec', 0))
    return Duration(nanoseconds=min(ns, _INF_NS))


def dict_to_qos(d: dict[str, Any], *, default_depth: int = 10) -> QoSProfile:
    """rclpy profile of a v9 map; unknown/system-default policies become ROS defaults."""
    history = _policy(HistoryPolicy, HISTORY_NAMES, d.get('history', ''), HistoryPolicy.KEEP_LAST)
    if history not in (HistoryPolicy.KEEP_LAST, HistoryPolicy.KEEP_ALL):
        history = HistoryPolicy.KEEP_LAST
    depth = int(d.get('depth', 0)) or default_depth
    rel = _policy(ReliabilityPolicy, RELIABILITY_NAMES, d.get('reliability', ''),
                  ReliabilityPolicy.RELIABLE)
    if rel not in (ReliabilityPolicy.RELIABLE, ReliabilityPolicy.BEST_EFFORT):
        rel = ReliabilityPolicy.RELIABLE
    dur = _policy(DurabilityPolicy, DURABILITY_NAMES, d.get('durability', ''),
                  DurabilityPolicy.VOLATILE)
    if dur not in (DurabilityPolicy.VOLATILE, DurabilityPolicy.TRANSIENT_LOCAL):
        dur = DurabilityPolicy.VOLATILE
    live = _policy(LivelinessPolicy, LIVELINESS_NAMES, d.get('liveliness', ''),
                   LivelinessPolicy.AUTOMATIC)
    if live not in (LivelinessPolicy.AUTOMATIC, LivelinessPolicy.MANUAL_BY_TOPIC):
        live = LivelinessPolicy.AUTOMATIC
    return QoSProfile(
        history=history, depth=depth, reliability=rel, durability=dur, liveliness=live,
        deadline=_dur(d.get('deadline')), lifespan=_dur(d.get('lifespan')),
        liveliness_lease_duration=_dur(d.get('liveliness_lease_duration')),
        avoid_ros_namespace_conventions=bool(d.get('avoid_ros_namespace_conventions', False)))


def adapt_subscription_qos(offered: list[QoSProfile], depth: int = DEFAULT_DEPTH) -> QoSProfile:
    """Recorder subscription QoS matching every publisher in ``offered`` (see module doc)."""
    reliable = bool(offered) and all(
        q.reliability == ReliabilityPolicy.RELIABLE for q in offered)
    latched = bool(offered) and all(
        q.durability == DurabilityPolicy.TRANSIENT_LOCAL for q in offered)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


def is_compatible(sub: QoSProfile, offered: list[QoSProfile]) -> bool:
    """True if subscription ``sub`` matches every publisher in ``offered`` (reliability and
    durability only; the recorder never requests deadline or liveliness)."""
    for q in offered:
        if (sub.reliability == ReliabilityPolicy.RELIABLE
                and q.reliability != ReliabilityPolicy.RELIABLE):
            return False
        if (sub.durability == DurabilityPolicy.TRANSIENT_LOCAL
                and q.durability != DurabilityPolicy.TRANSIENT_LOCAL):
            return False
    return True


def playback_qos(offered: list[dict[str, Any]], *, depth: int = 100) -> QoSProfile:
    """Player publisher QoS from the recorded offers.

    Reliable if every recorded publisher was reliable, transient local if every one was (then
    the recorded depth, else 1, so late joiners get the last message as from a latched
    publisher); volatile topics use keep-last ``depth``.  Empty ``offered``: reliable, volatile.
    """
    if not offered:
        return QoSProfile(depth=depth)
    profiles = [dict_to_qos(d, default_depth=1) for d in offered]
    reliable = all(q.reliability == ReliabilityPolicy.RELIABLE for q in profiles)
    latched = all(q.durability == DurabilityPolicy.TRANSIENT_LOCAL for q in profiles)
    if latched:
        qdepth = max(int(d.get('depth', 0)) for d in offered) or 1
    else:
        qdepth = depth
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=qdepth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)
