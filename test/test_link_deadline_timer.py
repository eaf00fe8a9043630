"""The controller's sample-deadline timer on a real node (``AmpcController._schedule`` and
``_deadline_callback``, a real rclpy Timer): the deadline SampleDeadlines gives for a lossy
stream, clamped to [tick, tick + max_wait_s], is what the one-shot timer is armed for. The
stream's stamps and the ``now`` handed to ``_schedule`` are synthetic, so nothing here judges
wall-clock timing (the timer's period is read back from rcl, not waited for)."""

from __future__ import annotations

import random
import time
from collections.abc import Iterator
from contextlib import contextmanager

import pytest

MS = 1_000_000
MAX_WAIT, GUARD = 80 * MS, 2 * MS


@contextmanager
def _controller(*params: str) -> Iterator:
    """An ``ampc_controller`` in this process (default context) with ``params`` (-p)."""
    import rclpy

    from dfls_ros.nodes.ampc_controller import AmpcController

    args = ["--ros-args"]
    for p in ("controller:=linear-mpc", *params):
        args += ["-p", p]
    rclpy.init(args=args)
    node = None
    try:
        node = AmpcController()
        yield node
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()


def _feed(deadlines, base_ns: int, n: int, delay_ms: tuple[float, float], loss: float,
          seed: int) -> int:
    """Every sensor a 20 Hz stream (phase 17 ms, stamps +/-0.3 ms, the delay uniform in
    ``delay_ms``, ``loss`` lost); returns the last stamp."""
    rng = random.Random(seed)
    last = base_ns
    for k in range(n):
        for topic in deadlines.grids:
            if rng.random() < loss:
                continue
            stamp = base_ns + 17 * MS + k * 50 * MS + int(rng.uniform(-0.3, 0.3) * MS)
            deadlines.observe(topic, stamp, stamp + int(rng.uniform(*delay_ms) * MS))
            last = max(last, stamp)
    return last


def test_deadline_timer_is_armed_for_the_clamped_deadline(ros_domain):
    from dfls_ros.drivers.sample_clock import SampleDeadlines

    with _controller() as node:
        timer = node.deadline_timer
        assert timer is not None and timer.is_canceled() and node.deadlines is not None
        # stamps on the node clock's scale, 100 s ahead: the node's own timer sees no tick due
        base = (node.get_clock().now().nanoseconds // (100 * MS) + 1000) * 100 * MS

        def arm(delay_ms, loss=0.1, now_offset=MS, fresh=True):
            """The period at the tick after the stream: (tick, now, the expected deadline)."""
            if fresh:
                node.deadlines = SampleDeadlines(node.sensors)
            ref = SampleDeadlines(node.sensors)
            last = _feed(node.deadlines, base, 200, delay_ms, loss, seed=5)
            _feed(ref, base, 200, delay_ms, loss, seed=5)
            tick = (last // (100 * MS) + 1) * 100 * MS
            node.next_tick_ns = tick
            now = tick + now_offset
            node._schedule(now)
            return tick, now, ref.deadline_ns(tick, GUARD)

        # a lossy stream, 1-21 ms of delay: the deadline inside the wait, the timer at it
        tick, now, d = arm((1.0, 21.0))
        assert d is not None and tick + 30 * MS < d < tick + MAX_WAIT, (d - tick) / MS
        assert node.wait_ns == tick + MAX_WAIT and node.late_ns == d
        assert timer.timer_period_ns == d - now and not timer.is_canceled()
        # delays beyond max_wait_s: the deadline is clamped to tick + max_wait_s
        tick, now, d = arm((90.0, 110.0))
        assert d > tick + MAX_WAIT and node.late_ns == tick + MAX_WAIT
        assert timer.timer_period_ns == tick + MAX_WAIT - now
        # stamps ahead of the host clock (negative delays): clamped to the tick itself
        tick, now, d = arm((-70.0, -60.0), now_offset=-5 * MS)
        assert d < tick and node.late_ns == tick and timer.timer_period_ns == 5 * MS
        # the deadline already passed: the shortest period, 100 us (not 0 or negative)
        tick, now, d = arm((1.0, 21.0), now_offset=60 * MS)
        assert node.late_ns == d < now and timer.timer_period_ns == 100_000
        # no deadline: a lossless stream, or a grid still unknown -> max_wait_s
        tick, now, d = arm((1.0, 21.0), loss=0.0)
        assert d is None and node.late_ns == tick + MAX_WAIT
        assert timer.timer_period_ns == MAX_WAIT - MS
        node.deadlines = SampleDeadlines(node.sensors)
        node._schedule(tick + 2 * MS)
        assert node.late_ns == tick + MAX_WAIT and timer.timer_period_ns == MAX_WAIT - 2 * MS
        # one-shot: armed for 3 ms, it fires once and cancels itself (the tick is 100 s
        # ahead of the node clock, so its period does not run)
        timer.timer_period_ns = 3 * MS
        timer.reset()
        import rclpy

        ex = rclpy.executors.SingleThreadedExecutor()
        ex.add_node(node)
        end = time.monotonic() + 10.0
        while not timer.is_canceled() and time.monotonic() < end:
            ex.spin_once(timeout_sec=0.05)
        ex.remove_node(node)
        assert timer.is_canceled() and node.counts["periods"] == 0
    # sample_deadline_guard_s < 0: no deadline timer, max_wait_s only
    with _controller("sample_deadline_guard_s:=-1.0") as node:
        assert node.deadline_timer is None


@pytest.mark.parametrize("param", ["max_wait_s", "sample_deadline_guard_s"])
@pytest.mark.parametrize("value", [".inf", "-.inf", ".nan"])
def test_deadline_parameters_must_be_finite(ros_domain, param, value):
    """inf passed 'max_wait_s >= 0' and raised OverflowError in the first sensor callback;
    NaN silently turned the deadline off: a parameter error at start-up now."""
    from dfls_ros.nodes.common import ParameterError

    with pytest.raises(ParameterError, match=param), _controller(f"{param}:={value}"):
        pass
